"""The IMU attitude at the localizer's instants and both radars' mountings referred to the fix time.

:func:`attitude_at` interpolates the IMU log's ``R_df^a`` (body → anchor) at given times;
:func:`mountings_at_fix_time` rotates each radar's mounting ``(3, 3)`` and lever arm ``(3,)`` (m, body frame) by the
body's attitude change between that radar's frame and the fix instant, from the angular rate over a window of the
log (ours' motion compensation, hw_docs/localizer.md). One fix runs on Python floats (:mod:`mifly.core.rot3`),
batches on numpy.
"""
from __future__ import annotations

import bisect

import numpy as np
from scipy.spatial.transform import Rotation

from mifly.core import rot3
from mifly.core.frames import euler_to_matrix
from mifly.core.imu import ImuLog

__all__ = ["attitude_at", "attitude_floats", "rate_window", "mountings_at_fix_time", "mountings_floats",
           "SCALAR_PATH_MAX"]

#: At most this many attitude instants are interpolated on Python floats (mifly.core.rot3): the one-fix path needs three,
#: where numpy's per-call overhead outweighs the arithmetic; batches take the vectorized path.
SCALAR_PATH_MAX = 4


def attitude_at(imu: ImuLog, t_imu_s: np.ndarray) -> np.ndarray:
    """``imu.rotation_at`` (spherical interpolation of the ``R_df^a`` samples) for times inside the log,
    computed only for the intervals the times fall in: ``R_i · exp(α log(R_iᵀ R_{i+1}))``, the same slerp
    as scipy's ``Slerp`` to rounding, without building an interpolator over the whole log (the live path
    gets a new IMU window with every pair). Returns ``(K, 3, 3)``."""
    t = np.asarray(t_imu_s, dtype=float).reshape(-1)
    ts = imu.t_s
    if ts.shape[0] < 2:
        i = np.zeros(t.shape, dtype=int)
        return euler_to_matrix(*imu.rpy_rad[i].T)
    i = np.clip(np.searchsorted(ts, t, side="right") - 1, 0, ts.shape[0] - 2)
    if t.shape[0] <= SCALAR_PATH_MAX:
        out = _slerp_floats(imu, t, i)
        if out is not None:
            return np.array(out).reshape(-1, 3, 3)
    span = ts[i + 1] - ts[i]
    alpha = np.where(span > 0, (t - ts[i]) / np.where(span > 0, span, 1.0), 0.0)
    ends = euler_to_matrix(*imu.rpy_rad[np.concatenate([i, i + 1])].T)  # (2K, 3, 3)
    R0, R1 = ends[:t.shape[0]], ends[t.shape[0]:]
    rel = _rotvec(np.swapaxes(R0, 1, 2) @ R1)  # (K, 3) rotation vector of each interval, body frame
    return R0 @ _rotvec_matrix(alpha[:, None] * rel)


def attitude_floats(imu: ImuLog, t_imu_s: list):
    """:func:`attitude_at` for a few times (at most :data:`SCALAR_PATH_MAX`) on Python floats: a list of row-major
    9-tuples, or None where an interval turns by more than 90° or the log has one sample (then call
    :func:`attitude_at`)."""
    ts = imu.t_s
    n = ts.shape[0]
    if n < 2 or len(t_imu_s) > SCALAR_PATH_MAX:
        return None
    tl = [float(x) for x in t_imu_s]
    if not all(x == x for x in tl):  # a NaN: numpy's search order for it (the general steps)
        t = np.array(tl)
        return _slerp_floats(imu, t, np.clip(np.searchsorted(ts, t, side="right") - 1, 0, n - 2))
    tsl = ts.tolist()
    # searchsorted(side="right") − 1, clipped to the intervals, on the list (the same comparisons)
    il = [min(max(bisect.bisect_right(tsl, x) - 1, 0), n - 2) for x in tl]
    rpy = imu.rpy_rad
    return _slerp_float_lists(tl, [tsl[k] for k in il], [tsl[k + 1] for k in il], [rpy[k].tolist() for k in il],
                              [rpy[k + 1].tolist() for k in il])


def _slerp_floats(imu: ImuLog, t: np.ndarray, i: np.ndarray):
    """The slerp of :func:`attitude_at` at times ``t (K,)`` in intervals ``i (K,)`` on Python floats
    (:mod:`mifly.core.rot3`): K row-major 9-tuples, or None when an interval turns by more than 90°."""
    ts = imu.t_s
    return _slerp_float_lists(t.tolist(), ts[i].tolist(), ts[i + 1].tolist(), imu.rpy_rad[i].tolist(),
                              imu.rpy_rad[i + 1].tolist())


def _slerp_float_lists(t: list, t_lo: list, t_hi: list, rpy_lo: list, rpy_hi: list):
    """:func:`_slerp_floats` on lists: the times, their intervals' ends and the attitudes there (roll, pitch, yaw)."""
    out = []
    for tk, t_lo, t_hi, r0, r1 in zip(t, t_lo, t_hi, rpy_lo, rpy_hi):
        alpha = (tk - t_lo) / (t_hi - t_lo) if t_hi > t_lo else 0.0
        R0 = rot3.euler(*r0)
        rel = rot3.rotvec(rot3.mul(rot3.transpose(R0), rot3.euler(*r1)))
        if rel is None:  # an interval turning by more than 90°: the general path
            return None
        out.append(rot3.mul(R0, rot3.exp((alpha * rel[0], alpha * rel[1], alpha * rel[2]))))
    return out


def rate_window(imu: ImuLog, t_imu: np.ndarray, rate_window_s: float):
    """The IMU times ``t_imu ∓ rate_window_s`` (clipped to the log) of :func:`mountings_at_fix_time`."""
    h = rate_window_s
    return np.clip(t_imu - h, imu.t_s[0], imu.t_s[-1]), np.clip(t_imu + h, imu.t_s[0], imu.t_s[-1])


def mountings_at_fix_time(imu: ImuLog, t_imu: np.ndarray, R_fix: np.ndarray, dt_frames: np.ndarray,
                          R_mount: np.ndarray, lever_arms: np.ndarray, rate_window_s: float,
                          R01: np.ndarray | None = None):
    """Both radars' mountings and lever arms as seen from the body at the fix time.

    The two radars free-run, so each frame saw the anchor at its own time ``t_fix + dt``. Rotating each
    mounting by the body's attitude change over ``dt`` refers both measurements to the fix time. The change
    comes from the angular rate over ±``rate_window_s`` of the IMU log — differencing two noisy samples a few
    ms apart would add more error than it removes. ``R_mount (2, 3, 3)``, ``lever_arms (2, 3)``: the mountings and
    lever arms of the calibration (H, V). ``R01``: the attitudes at the :func:`rate_window` times
    (``(2B, 3, 3)``, start times first) if the caller has them. Returns ``(B, 2, 3, 3)`` and ``(B, 2, 3)``.
    """
    t0, t1 = rate_window(imu, t_imu, rate_window_s)
    if R01 is None:
        R01 = attitude_at(imu, np.concatenate([t0, t1]))
    if len(t0) == 1:
        one = _mountings_one(float(t1[0] - t0[0]), R01, R_fix[0], dt_frames[0], R_mount, lever_arms)
        if one is not None:
            return one
    R0, R1 = R01[:len(t0)], R01[len(t0):]
    w_anchor = _rotvec(R1 @ np.swapaxes(R0, 1, 2)) / np.maximum(t1 - t0, 1e-9)[:, None]
    w_body = np.einsum("bji,bj->bi", R_fix, w_anchor)
    R_rel = _rotvec_matrix(w_body[:, None, :] * dt_frames[:, :, None])  # (B, 2, 3, 3): body(t_i) → body(t_fix)
    mounts = R_rel @ R_mount[None]
    arms = (R_rel @ lever_arms[None, :, :, None])[..., 0]
    return mounts, arms


def _mountings_one(span_s: float, R01: np.ndarray, R_fix: np.ndarray, dt_frames: np.ndarray, R_mount: np.ndarray,
                   lever_arms: np.ndarray):
    """:func:`mountings_at_fix_time` for one fix on Python floats (:mod:`mifly.core.rot3`); None when the rate
    window turned by more than 90° (then the general path)."""
    R0, R1 = (tuple(m) for m in R01.reshape(2, 9).tolist())
    one = mountings_floats(span_s, R0, R1, tuple(R_fix.reshape(9).tolist()), dt_frames.tolist(),
                           R_mount.reshape(2, 9).tolist(), lever_arms.tolist())
    if one is None:
        return None
    return np.array(one[0]).reshape(1, 2, 3, 3), np.array(one[1]).reshape(1, 2, 3)


def mountings_floats(span_s: float, R0: tuple, R1: tuple, R_fix: tuple, dt_frames: list, R_mount: list,
                     lever_arms: list):
    """:func:`mountings_at_fix_time` for one fix on Python floats: the attitudes ``R0, R1`` at the rate window's
    ends ``span_s`` apart and ``R_fix`` at the fix (row-major 9-tuples), each radar's ``dt_frames`` (2, s), its
    mounting (2 row-major 9-sequences) and lever arm (2 × 3, m). Returns ``(mounts, arms)`` (2 9-tuples, 2
    3-tuples), or None when the rate window turned by more than 90°."""
    w = rot3.rotvec(rot3.mul(R1, rot3.transpose(R0)))
    if w is None:
        return None
    k = 1.0 / max(span_s, 1e-9)
    w_body = rot3.apply(rot3.transpose(R_fix), (w[0] * k, w[1] * k, w[2] * k))
    mounts, arms = [], []
    for dt, Rm, arm in zip(dt_frames, R_mount, lever_arms):
        R_rel = rot3.exp((w_body[0] * dt, w_body[1] * dt, w_body[2] * dt))
        mounts.append(rot3.mul(R_rel, tuple(Rm)))
        arms.append(rot3.apply(R_rel, arm))
    return mounts, arms


def _rotvec(R: np.ndarray) -> np.ndarray:
    """Rotation vectors (axis × angle, rad) of rotation matrices ``(..., 3, 3)`` → ``(..., 3)``.

    Closed form (the skew part of R is sin θ [k]×) for angles below π/2 — the attitude changes over the rate
    window are a few degrees at most; larger ones go through scipy (stable near π).
    """
    skew = 0.5 * np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    sin_t = np.linalg.norm(skew, axis=-1)
    cos_t = 0.5 * (R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0)
    theta = np.arctan2(sin_t, cos_t)
    small = sin_t < 1e-8
    scale = np.where(small, 1.0 + theta * theta / 6.0, theta / np.where(small, 1.0, sin_t))
    out = skew * scale[..., None]
    big = cos_t <= 0.0
    if np.any(big):
        out[big] = Rotation.from_matrix(R[big]).as_rotvec()
    return out


def _rotvec_matrix(v: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` of rotation vectors ``v (..., 3)`` (rad): Rodrigues' formula."""
    theta2 = np.einsum("...i,...i->...", v, v)
    theta = np.sqrt(theta2)
    small = theta < 1e-4
    ts = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta2 / 6.0, np.sin(ts) / ts)  # sin θ / θ
    b = np.where(small, 0.5 - theta2 / 24.0, (1.0 - np.cos(ts)) / (ts * ts))  # (1 − cos θ) / θ²
    K = np.zeros(v.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = v[..., 2], -v[..., 1], v[..., 0]
    return np.eye(3) + a[..., None, None] * K + b[..., None, None] * (K @ K)
