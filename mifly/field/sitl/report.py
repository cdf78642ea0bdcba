"""The figures of a ``mifly sitl`` flight, from what was logged. Pure functions on arrays.

Positions are in the anchor frame (hw_docs/frames.md §2: x right along the anchor face, y towards the anchor, z
up), metres; times on the host monotonic clock, seconds. Each error table is ``{"3d"|"x"|"y"|"z": {"p50", "p90",
"max"}}`` in metres (:func:`error_table`). hw_docs/sitl.md §5 says what each figure means.
"""
from __future__ import annotations

import math

import numpy as np

from mifly.core.validate import as_finite_array

__all__ = ["error_table", "TruthLog", "ev_fusion", "field_of_view", "leg_directions", "outage_recovery",
           "ESTIMATOR_POS_HORIZ", "ESTIMATOR_POS_VERT"]

#: ESTIMATOR_STATUS flags: horizontal position (relative or absolute) and vertical position valid.
ESTIMATOR_POS_HORIZ = 8 | 16
ESTIMATOR_POS_VERT = 32


def _r(x: float) -> float | None:
    return None if x is None or not math.isfinite(x) else round(float(x), 4)


def error_table(errors_m) -> dict:
    """``errors_m`` (n, 3) per-axis errors → p50 / p90 / max of |error| per axis and of the 3D norm (None if n = 0)."""
    e = as_finite_array(errors_m, "errors_m", shape=(None, 3))
    cols = {"3d": np.linalg.norm(e, axis=1), "x": np.abs(e[:, 0]), "y": np.abs(e[:, 1]), "z": np.abs(e[:, 2])}
    return {k: ({"p50": _r(np.percentile(v, 50)), "p90": _r(np.percentile(v, 90)), "max": _r(v.max())}
                if v.size else {"p50": None, "p90": None, "max": None}) for k, v in cols.items()}


class TruthLog:
    """The vehicle's true track: times ``t_s`` (n,), positions ``position_m`` (n, 3), attitudes ``R_df_a``
    (n, 3, 3), in time order. :meth:`at` interpolates the position linearly."""

    def __init__(self, t_s, position_m, R_df_a):
        self.t_s = as_finite_array(t_s, "t_s", shape=(None,))
        self.position_m = as_finite_array(position_m, "position_m", shape=(self.t_s.size, 3))
        self.R_df_a = as_finite_array(R_df_a, "R_df_a", shape=(self.t_s.size, 3, 3))
        if self.t_s.size and np.any(np.diff(self.t_s) <= 0):
            raise ValueError("t_s must be strictly increasing")

    def __len__(self) -> int:
        return int(self.t_s.size)

    def covers(self, t_s) -> np.ndarray:
        t = np.asarray(t_s, dtype=float)
        return (t >= self.t_s[0]) & (t <= self.t_s[-1]) if self.t_s.size else np.zeros(t.shape, bool)

    def at(self, t_s) -> np.ndarray:
        """Position (..., 3) at ``t_s`` (...), m; clamped at the ends (check :meth:`covers`)."""
        t = np.asarray(t_s, dtype=float)
        return np.stack([np.interp(t, self.t_s, self.position_m[:, i]) for i in range(3)], axis=-1)

    def window(self, t0_s: float, t1_s: float) -> np.ndarray:
        """Boolean mask of the samples in ``[t0, t1]``."""
        return (self.t_s >= t0_s) & (self.t_s <= t1_s)


def ev_fusion(t_s, flags, t_first_pose_s: float | None, t_from_s: float, t_to_s: float) -> dict:
    """When the autopilot's estimator used our poses, from its ESTIMATOR_STATUS ``flags`` at times ``t_s``.

    "Fused" = horizontal and vertical position valid (flags :data:`ESTIMATOR_POS_HORIZ` and
    :data:`ESTIMATOR_POS_VERT`): with GPS, barometer and range finder off, only external vision provides them.
    Returns ``first_fusion_s`` (first fused status after the first pose − that pose's time, None if never),
    ``share`` (fused statuses / all in ``[t_from, t_to]``) and ``statuses`` (how many there were)."""
    t = as_finite_array(t_s, "t_s", shape=(None,))
    f = np.asarray(flags, dtype=np.int64).reshape(-1)
    if f.size != t.size:
        raise ValueError("flags must have one entry per time in t_s")
    fused = ((f & ESTIMATOR_POS_HORIZ) != 0) & ((f & ESTIMATOR_POS_VERT) != 0)
    first = None
    if t_first_pose_s is not None:
        after = np.nonzero(fused & (t >= t_first_pose_s))[0]
        first = _r(t[after[0]] - t_first_pose_s) if after.size else None
    w = (t >= t_from_s) & (t <= t_to_s)
    return {"first_fusion_s": first, "share": _r(float(fused[w].mean())) if w.any() else None,
            "statuses": int(w.sum())}


def field_of_view(truth: TruthLog, mask, *, radar_half_angle_deg: float, anchor_half_angle_deg: float) -> dict:
    """Whether the vehicle kept the anchor in view over the samples ``mask``: the largest angle between the
    radars' boresight (body +y) and the anchor, and between the anchor's boresight (−y_a) and the vehicle, deg;
    ``left`` = either exceeded its half-angle (the half-power half-beamwidths the simulator's antennas have)."""
    m = np.asarray(mask, bool)
    if not m.any():
        return {"radar_max_deg": None, "anchor_max_deg": None, "left": None}
    p = truth.position_m[m]
    R = truth.R_df_a[m]
    r = np.linalg.norm(p, axis=1)
    to_anchor_body = np.einsum("nji,nj->ni", R, -p) / r[:, None]  # Rᵀ (0 − p) / |p|
    radar = np.degrees(np.arccos(np.clip(to_anchor_body[:, 1], -1.0, 1.0)))
    anchor = np.degrees(np.arccos(np.clip(-p[:, 1] / r, -1.0, 1.0)))
    return {"radar_max_deg": _r(radar.max()), "anchor_max_deg": _r(anchor.max()),
            "left": bool(radar.max() > radar_half_angle_deg or anchor.max() > anchor_half_angle_deg)}


def leg_directions(legs, truth: TruthLog, t_pattern0_s: float, *, min_cos: float = 0.5) -> dict:
    """For each straight leg of a pattern: the vehicle's true displacement over the leg's time window against the
    setpoint's. ``wrong_way`` counts legs whose true move points more than acos(min_cos) (60°) away from the
    commanded one or covers less than half of it — a mirrored or rotated frame shows here; ``cos`` lists them."""
    cosines, ratios = [], []
    for leg in legs:
        a, b = t_pattern0_s + leg.t0_s, t_pattern0_s + leg.t1_s + 1.0  # give the vehicle 1 s to finish
        if not (truth.covers(a) and truth.covers(b)):
            continue
        want = leg.end_m - leg.start_m
        got = truth.at(b) - truth.at(a)
        nw = float(np.linalg.norm(want))
        if nw < 1e-6:
            continue
        cosines.append(float(np.dot(want, got) / (nw * max(float(np.linalg.norm(got)), 1e-9))))
        ratios.append(float(np.dot(want, got)) / nw ** 2)
    bad = sum(1 for c, q in zip(cosines, ratios) if c < min_cos or q < 0.5)
    return {"legs": len(cosines), "wrong_way": bad, "cos": [round(c, 3) for c in cosines],
            "progress": [round(q, 3) for q in ratios]}


def outage_recovery(truth: TruthLog, setpoint_at, t_out_s: float, t_back_s: float, *, within_m: float = 0.10,
                    settle_s: float = 1.0) -> dict:
    """A radar outage from ``t_out`` to ``t_back`` (host s): ``drift_m`` (the largest distance of the true position
    from the setpoint during the outage), ``error_at_return_m``, and ``recovery_s`` (time after ``t_back`` until
    the error is within ``within_m`` and stays so for ``settle_s``; None if it never is). ``setpoint_at(t)`` gives
    the setpoint (3,) at host time t."""
    during = truth.window(t_out_s, t_back_s)
    err = np.array([np.linalg.norm(truth.position_m[i] - setpoint_at(truth.t_s[i])) for i in range(len(truth))])
    drift = _r(err[during].max()) if during.any() else None
    after = np.nonzero(truth.t_s >= t_back_s)[0]
    at_return = _r(err[after[0]]) if after.size else None
    recovery = None
    for i in after:
        t = truth.t_s[i]
        hold = (truth.t_s >= t) & (truth.t_s <= t + settle_s)
        if truth.t_s[-1] >= t + settle_s and np.all(err[hold] <= within_m):
            recovery = _r(t - t_back_s)
            break
    return {"drift_m": drift, "error_at_return_m": at_return, "recovery_s": recovery}
