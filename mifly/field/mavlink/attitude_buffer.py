"""Recent attitude samples of the flight controller on its own clock, and interpolation between them. Pure.

Samples are the FC's quaternions as sent (ATTITUDE_QUATERNION: body FRD → NED, w x y z) at their FC times (s).
:meth:`AttitudeBuffer.lookup` interpolates (spherically) between the two samples around the asked instant and
never extrapolates: an instant after the newest sample is "not yet", one between samples further apart than
``max_gap_s`` is a "gap", one before the oldest kept sample is "too old".
"""
from __future__ import annotations

import bisect
import math

import numpy as np

from mifly.core.validate import check_range

__all__ = ["AttitudeBuffer", "slerp_wxyz", "NOT_YET", "GAP", "TOO_OLD"]

NOT_YET = "not yet"
GAP = "gap"
TOO_OLD = "too old"


def slerp_wxyz(q0: np.ndarray, q1: np.ndarray, u: float) -> np.ndarray:
    """Spherical interpolation between unit quaternions (w x y z), ``u`` ∈ [0, 1]; shortest path, unit result."""
    q0 = np.asarray(q0, dtype=float)
    q1 = np.asarray(q1, dtype=float)
    d = float(np.dot(q0, q1))
    if d < 0.0:
        q1, d = -q1, -d
    if d > 0.9995:
        q = q0 + u * (q1 - q0)
    else:
        theta = math.acos(min(d, 1.0))
        s = math.sin(theta)
        q = (math.sin((1.0 - u) * theta) / s) * q0 + (math.sin(u * theta) / s) * q1
    return q / np.linalg.norm(q)


class AttitudeBuffer:
    """Time-ordered quaternion samples (FC clock, s), at most ``capacity_s`` of history.

    Args:
        capacity_s: history kept behind the newest sample, s.
        max_gap_s: two neighbouring samples further apart than this are a gap (no interpolation across), s.
        reboot_s: a sample this much older than the newest means the FC clock restarted: the buffer is cleared.
    """

    def __init__(self, capacity_s: float = 5.0, max_gap_s: float = 0.05, reboot_s: float = 1.0):
        self.capacity_s = float(check_range(capacity_s, "capacity_s", 0.0, None, lo_open=True))
        self.max_gap_s = float(check_range(max_gap_s, "max_gap_s", 0.0, None, lo_open=True))
        self.reboot_s = float(check_range(reboot_s, "reboot_s", 0.0, None, lo_open=True))
        self._t: list[float] = []
        self._q: list[np.ndarray] = []
        self.dropped_out_of_order = 0
        self.restarts = 0

    def __len__(self) -> int:
        return len(self._t)

    @property
    def newest_s(self) -> float:
        return self._t[-1] if self._t else math.nan

    @property
    def oldest_s(self) -> float:
        return self._t[0] if self._t else math.nan

    def clear(self) -> None:
        self._t.clear()
        self._q.clear()

    def add(self, t_fc_s: float, q_wxyz) -> bool:
        """Append a sample. Returns False (and counts it) if it is not newer than the newest one."""
        t = float(t_fc_s)
        if not math.isfinite(t):
            raise ValueError(f"t_fc_s must be finite, got {t_fc_s!r}")
        q = np.asarray(q_wxyz, dtype=float).reshape(4)
        n = float(np.linalg.norm(q))
        if not np.all(np.isfinite(q)) or abs(n - 1.0) > 1e-2:
            raise ValueError(f"q_wxyz must be a finite unit quaternion, got {q_wxyz!r}")
        if self._t and t <= self._t[-1]:
            if t < self._t[-1] - self.reboot_s:
                self.clear()
                self.restarts += 1
            else:
                self.dropped_out_of_order += 1
                return False
        self._t.append(t)
        self._q.append(q / n)
        cut = bisect.bisect_left(self._t, t - self.capacity_s)
        if cut > 256 or (cut and len(self._t) > 4096):
            del self._t[:cut]
            del self._q[:cut]
        return True

    def lookup(self, t_fc_s: float) -> tuple[np.ndarray | None, str | None]:
        """``(q_wxyz (4,), None)`` at FC time ``t_fc_s``, or ``(None, reason)`` with reason
        :data:`NOT_YET`, :data:`GAP` or :data:`TOO_OLD`."""
        t = float(t_fc_s)
        if not self._t or t > self._t[-1]:
            return None, NOT_YET
        oldest = max(self._t[0], self._t[-1] - self.capacity_s)
        if t < oldest:
            return None, TOO_OLD
        i = bisect.bisect_left(self._t, t)
        if self._t[i] == t:
            return self._q[i].copy(), None
        t0, t1 = self._t[i - 1], self._t[i]
        if t1 - t0 > self.max_gap_s:
            return None, GAP
        return slerp_wxyz(self._q[i - 1], self._q[i], (t - t0) / (t1 - t0)), None
