"""Which received MAVLink messages the link trusts, and the names of the reasons it refuses the others. Pure.

The link (``mifly.field.mavlink.link``) refuses, before anything is fused:

* with a signing key, every message that fails :class:`mifly.field.mavlink.signing.SignatureCheck` (``unsigned``,
  ``bad_signature``, ``replayed``, ``other_link_id``);
* on UDP, once the autopilot is known, every datagram from another source address (``other_address``);
* a heartbeat claiming to be an autopilot from another system/component while the autopilot is heard
  (``second_autopilot``), or after it went silent, or the autopilot's own heartbeat naming another autopilot type
  (``autopilot_id_changed``) — the link never switches to another autopilot by itself;
* attitude (ATTITUDE_QUATERNION, or ATTITUDE) or clock (TIMESYNC) messages from any system other than the autopilot
  (``other_system``);
* an attitude sample that turned further from the last accepted one than its body rates allow
  (``attitude_jump``, :class:`AttitudeContinuity`).

Refused messages never reach the pipeline, the recording's MAVLink channel or the attitude history; they are counted
by cause (``FlightControllerLink.trust_status()``) and the status shows the counts.
"""
from __future__ import annotations

import math

from mifly.core.validate import check_range

__all__ = ["AttitudeContinuity", "quat_from_euler_wxyz", "CAUSE_TEXT", "refusal_text"]

#: every refusal cause → the words the status uses.
CAUSE_TEXT = {
    "unsigned": "unsigned",
    "bad_signature": "bad signature",
    "replayed": "replayed timestamp",
    "other_link_id": "other link id",
    "other_address": "from another address",
    "second_autopilot": "second autopilot",
    "autopilot_id_changed": "autopilot id changed",
    "other_system": "from another system",
    "attitude_jump": "attitude jump",
}


def refusal_text(counts: dict) -> str:
    """``"unsigned ×3, bad signature ×1"`` for the nonzero counts, in :data:`CAUSE_TEXT` order ('' if none)."""
    return ", ".join(f"{CAUSE_TEXT[k]} ×{counts[k]}" for k in CAUSE_TEXT if counts.get(k))


def quat_from_euler_wxyz(roll_rad: float, pitch_rad: float, yaw_rad: float) -> tuple:
    """MAVLink ATTITUDE's angles (yaw–pitch–roll, body FRD → NED) as a Hamilton quaternion (w, x, y, z)."""
    cr, sr = math.cos(roll_rad / 2), math.sin(roll_rad / 2)
    cp, sp = math.cos(pitch_rad / 2), math.sin(pitch_rad / 2)
    cy, sy = math.cos(yaw_rad / 2), math.sin(yaw_rad / 2)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy)


def _angle_rad(q0, q1) -> float:
    n0 = math.sqrt(sum(v * v for v in q0))
    n1 = math.sqrt(sum(v * v for v in q1))
    d = abs(sum(a * b for a, b in zip(q0, q1))) / (n0 * n1)
    return 2.0 * math.acos(min(1.0, d))


class AttitudeContinuity:
    """Refuses an attitude sample that turned further from the last accepted one than the body rates allow.

    Between the last accepted sample (FC time ``t0``, body rate ``ω0``) and a new one at ``t1`` the body can turn
    at most ``|ω0|·dt + ½·α·dt² + tolerance`` (``dt = t1 − t0``, ``α`` the largest angular acceleration flown, the
    tolerance the estimator's noise between two samples). Only the accepted sample's rate is used: a forged sample
    cannot widen its own allowance by claiming a fast rate. A sample whose FC time advanced more than its arrival
    time did (plus ``time_slack_s``) is refused too (a forged stamp in the future would otherwise make every genuine
    sample look old).

    A genuine jump (an autopilot's estimator resetting its heading) is accepted once the refused samples form one
    consistent stream for ``settle_s`` during which nothing was accepted — the stream trusted before has stopped.
    While genuine samples keep arriving, a second, interleaved stream is refused for as long as it lasts.

    Samples not newer than the last accepted one are passed without judgement (the attitude history drops them; an
    FC time that went back by more than ``reboot_s`` is a rebooted autopilot and restarts the check).
    """

    def __init__(self, *, tolerance_rad: float = 0.035, max_accel_rad_s2: float = 100.0, time_slack_s: float = 0.25,
                 settle_s: float = 0.5, reboot_s: float = 1.0):
        self.tolerance_rad = float(check_range(tolerance_rad, "tolerance_rad", 0.0, math.pi, lo_open=True))
        self.max_accel_rad_s2 = float(check_range(max_accel_rad_s2, "max_accel_rad_s2", 0.0, 1e4))
        self.time_slack_s = float(check_range(time_slack_s, "time_slack_s", 0.0, 60.0))
        self.settle_s = float(check_range(settle_s, "settle_s", 0.0, 60.0, lo_open=True))
        self.reboot_s = float(check_range(reboot_s, "reboot_s", 0.0, None, lo_open=True))
        self._last = None       # (t_fc_s, arrival_s, q, |ω|)
        self._candidate = None  # (first arrival_s, last sample)
        self.refused = 0
        self.jumps_accepted = 0

    def _fits(self, ref, t_fc_s, arrival_s, q) -> bool:
        t0, a0, q0, w0 = ref
        dt = t_fc_s - t0
        if dt > (arrival_s - a0) + self.time_slack_s:
            return False
        allowed = w0 * dt + 0.5 * self.max_accel_rad_s2 * dt * dt + self.tolerance_rad
        return _angle_rad(q0, q) <= allowed

    def check(self, t_fc_s: float, arrival_s: float, q_wxyz, rate_rad_s=None) -> bool:
        """True if the sample (FC time, host arrival time, quaternion w x y z, body rates rad/s or None) may be
        fused; False (counted in :attr:`refused`) if it is refused."""
        q = tuple(float(v) for v in q_wxyz)
        w = 0.0
        if rate_rad_s is not None:
            r = [float(v) for v in rate_rad_s]
            if all(math.isfinite(v) for v in r):
                w = math.sqrt(sum(v * v for v in r))
        sample = (float(t_fc_s), float(arrival_s), q, w)
        if self._last is None or t_fc_s < self._last[0] - self.reboot_s:
            self._last, self._candidate = sample, None
            return True
        if t_fc_s <= self._last[0]:
            return True
        if self._fits(self._last, t_fc_s, arrival_s, q):
            self._last, self._candidate = sample, None
            return True
        if self._candidate is not None and t_fc_s > self._candidate[1][0] \
                and self._fits(self._candidate[1], t_fc_s, arrival_s, q):
            self._candidate = (self._candidate[0], sample)
            if arrival_s - self._candidate[0] >= self.settle_s:
                self._last, self._candidate = sample, None
                self.jumps_accepted += 1
                return True
        else:
            self._candidate = (float(arrival_s), sample)
        self.refused += 1
        return False
