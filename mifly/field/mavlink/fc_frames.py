"""Anchor/body frames ↔ the MAVLink frames a flight controller speaks (hw_docs/frames.md §10). Pure functions.

* ``MAV_FRAME_LOCAL_FRD`` ("local"), origin at the anchor: ``x`` = anchor ``+y`` (horizontal, toward the anchor),
  ``y`` = anchor ``+x``, ``z`` = anchor ``−z`` (down).
* ``MAV_FRAME_BODY_FRD``: ``x`` = body ``+y`` (forward), ``y`` = body ``+x`` (right), ``z`` = body ``−z`` (down).

Both are the same fixed axis permutation ``FRD_FROM_RFU`` (a proper rotation: 180° about ``(1, 1, 0)/√2``), so
``v_local = FRD_FROM_RFU @ v_anchor`` and ``v_body_frd = FRD_FROM_RFU @ v_body``; it is its own inverse.

The flight controller's attitude (ATTITUDE_QUATERNION, body FRD → NED) is referred to the anchor frame by the
anchor heading ``heading_deg`` — the compass heading (clockwise from north) of the anchor frame's ``+y`` axis,
i.e. of LOCAL_FRD's ``x`` axis: ``R_ned_local = Rz_down(heading)``, ``R_df^a = F · R_ned_local^T · R_ned_frd · F``.

Quaternions are Hamilton, scalar first ``(w, x, y, z)``, as MAVLink sends them.
"""
from __future__ import annotations

import math

import numpy as np

from mifly.core.frames import matrix_to_quat, quat_to_matrix
from mifly.core.validate import as_finite_array, check_range

__all__ = [
    "FRD_FROM_RFU", "anchor_to_local_frd", "local_frd_to_anchor", "body_to_body_frd", "body_frd_to_body",
    "ned_from_local_frd", "ned_from_anchor", "quat_local_frd_from_body_frd", "attitude_from_fc", "attitude_from_fc_one",
    "body_frd_to_body_one", "fc_attitude_from_anchor",
    "pose_covariance_21", "covariance_6x6_from_21", "quality_from_covariance", "COVARIANCE_21_INDEX",
    "QUALITY_BEST_SIGMA_M",
]

#: Right–forward–up (anchor frame, body frame ``df``) → forward–right–down (LOCAL_FRD, BODY_FRD).
FRD_FROM_RFU = np.array([[0.0, 1.0, 0.0],
                         [1.0, 0.0, 0.0],
                         [0.0, 0.0, -1.0]])
FRD_FROM_RFU.setflags(write=False)

#: ``COVARIANCE_21_INDEX[i, j]`` is the position of the 6×6 element (i, j) (either triangle) in MAVLink's
#: 21-element row-major upper triangle over ``(x, y, z, roll, pitch, yaw)``.
COVARIANCE_21_INDEX = np.zeros((6, 6), dtype=int)
_k = 0
for _i in range(6):
    for _j in range(_i, 6):
        COVARIANCE_21_INDEX[_i, _j] = COVARIANCE_21_INDEX[_j, _i] = _k
        _k += 1
COVARIANCE_21_INDEX.setflags(write=False)
del _i, _j, _k

_TRIU = np.triu_indices(6)

#: Worst-axis position standard deviation that maps to quality 100, m.
QUALITY_BEST_SIGMA_M = 0.01


def _quat_from_matrix(R: np.ndarray) -> np.ndarray:
    """(w, x, y, z), w ≥ 0, of one rotation matrix (Shepperd's method; ~µs, no scipy), or batches via scipy."""
    if R.ndim != 2:
        return matrix_to_quat(R)
    return _quat_from_floats(float(R[0, 0]), float(R[0, 1]), float(R[0, 2]), float(R[1, 0]), float(R[1, 1]),
                             float(R[1, 2]), float(R[2, 0]), float(R[2, 1]), float(R[2, 2]))


def _quat_from_floats(m00: float, m01: float, m02: float, m10: float, m11: float, m12: float, m20: float,
                      m21: float, m22: float) -> np.ndarray:
    """:func:`_quat_from_matrix` of one matrix given as its 9 entries (row-major Python floats)."""
    tr = m00 + m11 + m22
    if tr >= max(m00, m11, m22):
        s = 2.0 * math.sqrt(max(1.0 + tr, 0.0))
        q = (0.25 * s, (m21 - m12) / s, (m02 - m20) / s, (m10 - m01) / s)
    elif m00 >= m11 and m00 >= m22:
        s = 2.0 * math.sqrt(max(1.0 + m00 - m11 - m22, 0.0))
        q = ((m21 - m12) / s, 0.25 * s, (m01 + m10) / s, (m02 + m20) / s)
    elif m11 >= m22:
        s = 2.0 * math.sqrt(max(1.0 + m11 - m00 - m22, 0.0))
        q = ((m02 - m20) / s, (m01 + m10) / s, 0.25 * s, (m12 + m21) / s)
    else:
        s = 2.0 * math.sqrt(max(1.0 + m22 - m00 - m11, 0.0))
        q = ((m10 - m01) / s, (m02 + m20) / s, (m12 + m21) / s, 0.25 * s)
    out = np.array(q)
    out /= math.sqrt(float(out @ out))
    return -out if out[0] < 0 else out


def _matrix_from_quat(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of one unit quaternion (w, x, y, z), or batches via scipy."""
    if q.ndim != 1:
        return quat_to_matrix(q)
    w, x, y, z = (float(v) for v in q)
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def _vectors(v, name: str) -> np.ndarray:
    return as_finite_array(v, name, shape=(..., 3))


def anchor_to_local_frd(p_anchor) -> np.ndarray:
    """Anchor-frame position or vector ``(..., 3)`` → MAV_FRAME_LOCAL_FRD coordinates ``(..., 3)``."""
    return _vectors(p_anchor, "p_anchor") @ FRD_FROM_RFU.T


def local_frd_to_anchor(p_local) -> np.ndarray:
    """MAV_FRAME_LOCAL_FRD ``(..., 3)`` → anchor frame ``(..., 3)``."""
    return _vectors(p_local, "p_local") @ FRD_FROM_RFU


def body_to_body_frd(v_body) -> np.ndarray:
    """Body-frame (``df``, right–forward–up) vector ``(..., 3)`` → MAV_FRAME_BODY_FRD ``(..., 3)``."""
    return _vectors(v_body, "v_body") @ FRD_FROM_RFU.T


def body_frd_to_body(v_body_frd) -> np.ndarray:
    """MAV_FRAME_BODY_FRD ``(..., 3)`` → body frame ``df`` ``(..., 3)``."""
    return _vectors(v_body_frd, "v_body_frd") @ FRD_FROM_RFU


def _heading_rad(heading_deg) -> float:
    check_range(heading_deg, "heading_deg", -720.0, 720.0)
    return math.radians(float(heading_deg))


def ned_from_local_frd(heading_deg) -> np.ndarray:
    """``R_ned_local`` (3, 3): LOCAL_FRD coordinates → NED, a rotation by the heading about the down axis."""
    h = _heading_rad(heading_deg)
    c, s = math.cos(h), math.sin(h)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def ned_from_anchor(heading_deg) -> np.ndarray:
    """(3, 3) anchor-frame coordinates → NED (axes only; origin stays at the anchor): ``Rz(heading) · F``."""
    return ned_from_local_frd(heading_deg) @ FRD_FROM_RFU


_EYE3 = np.eye(3)
_EYE3.setflags(write=False)


def _rotations(R, name: str) -> np.ndarray:
    R = as_finite_array(R, name, shape=(..., 3, 3))
    if R.ndim == 2:  # one matrix (every pose sent): the same test without the batch machinery
        (a, b, c), (d, e, f), (g, h, i) = R.tolist()
        det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)
        ok = float(np.abs(R.T @ R - _EYE3).max()) <= 1e-6 and det > 0
    else:
        RtR = np.swapaxes(R, -1, -2) @ R
        ok = float(np.abs(RtR - _EYE3).max()) <= 1e-6 and bool(np.all(np.linalg.det(R) > 0))
    if not ok:
        raise ValueError(f"{name} must be a rotation matrix (orthonormal, det +1)")
    return R


def quat_local_frd_from_body_frd(R_df_a) -> np.ndarray:
    """ODOMETRY ``q`` ``(..., 4)`` (w, x, y, z): body FRD → LOCAL_FRD, for the attitude ``R_df_a`` (body → anchor)."""
    R = _rotations(R_df_a, "R_df_a")
    return _quat_from_matrix(FRD_FROM_RFU @ R @ FRD_FROM_RFU)


def _unit_quat(q, name: str) -> np.ndarray:
    q = as_finite_array(q, name, shape=(..., 4))
    n = np.linalg.norm(q, axis=-1)
    if np.any(np.abs(n - 1.0) > 1e-3):
        raise ValueError(f"{name} must be a unit quaternion (|q| = 1 ± 1e-3), got |q| = {n}")
    return q / n[..., None]


def attitude_from_fc(q_ned_frd, heading_deg) -> np.ndarray:
    """``R_df_a`` ``(..., 3, 3)`` (body → anchor) from the FC attitude quaternion ``(..., 4)`` (body FRD → NED)."""
    R_ned_frd = _matrix_from_quat(_unit_quat(q_ned_frd, "q_ned_frd"))
    R_local_frd = ned_from_local_frd(heading_deg).T @ R_ned_frd
    return FRD_FROM_RFU @ R_local_frd @ FRD_FROM_RFU


def attitude_from_fc_one(q_ned_frd, heading_deg) -> np.ndarray:
    """:func:`attitude_from_fc` of one quaternion ``(w, x, y, z)`` (any sequence of 4 numbers) — the per-message
    path of the live loop, which receives one attitude every few ms: the checks on Python floats, then the same
    matrix steps without the batch machinery. The same result to rounding; the same ValueError for a non-finite or
    non-unit quaternion."""
    try:
        w, x, y, z = (float(v) for v in q_ned_frd)
    except (TypeError, ValueError):
        raise ValueError(f"q_ned_frd must be 4 numbers, got {q_ned_frd!r}") from None
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if not math.isfinite(n):
        raise ValueError("q_ned_frd contains NaN or infinite values")
    if abs(n - 1.0) > 1e-3:
        raise ValueError(f"q_ned_frd must be a unit quaternion (|q| = 1 ± 1e-3), got |q| = {n}")
    R_ned_frd = _matrix_from_quat(np.array((w, x, y, z)) / n)  # as attitude_from_fc, on one sample
    return _frd(ned_from_local_frd(heading_deg).T @ R_ned_frd)


def body_frd_to_body_one(v_body_frd) -> np.ndarray | None:
    """:func:`body_frd_to_body` of one vector of 3 numbers; None when any is not finite."""
    a, b, c = (float(v) for v in v_body_frd)
    if not (math.isfinite(a) and math.isfinite(b) and math.isfinite(c)):
        return None
    return np.array([b, a, -c]) + 0.0


def fc_attitude_from_anchor(R_df_a, heading_deg) -> np.ndarray:
    """Inverse of :func:`attitude_from_fc`: the FC quaternion ``(..., 4)`` (body FRD → NED) for ``R_df_a``."""
    R = _rotations(R_df_a, "R_df_a")
    return _quat_from_matrix(ned_from_local_frd(heading_deg) @ FRD_FROM_RFU @ R @ FRD_FROM_RFU)


def _cov(c, name: str, shape=(3, 3)) -> np.ndarray:
    c = as_finite_array(c, name, shape=shape)
    if float(np.abs(c - c.T).max()) > 1e-9 * max(float(np.abs(c).max()), 1e-12):
        raise ValueError(f"{name} must be symmetric")
    if float(c.diagonal().min()) < 0:
        raise ValueError(f"{name} must have a non-negative diagonal")
    return 0.5 * (c + c.T)


def _frd(c: np.ndarray) -> np.ndarray:
    """``FRD_FROM_RFU @ c @ FRD_FROM_RFU.T`` of a (3, 3) matrix, as the permutation and sign it is (exact)."""
    out = c[_FRD_PERM][:, _FRD_PERM]
    out *= _FRD_SIGNS
    out += 0.0  # −0.0 → +0.0, as the matrix product gives it
    return out


_FRD_PERM = np.array([1, 0, 2])
_FRD_SIGNS = np.array([[1.0, 1.0, -1.0], [1.0, 1.0, -1.0], [-1.0, -1.0, 1.0]])


def pose_covariance_21(position_cov_m2, rotation_cov_rad2=None, cross_cov=None, *, heading_deg=None) -> np.ndarray:
    """MAVLink's 21-element pose covariance (states x, y, z, roll, pitch, yaw) from anchor-frame parts.

    Args:
        position_cov_m2: (3, 3) covariance of the position in the anchor frame, m², or None (unknown).
        rotation_cov_rad2: (3, 3) covariance of the small rotation error about the anchor-frame axes, rad², or
            None (unknown: the rotation rows and columns are NaN).
        cross_cov: (3, 3) position–rotation cross-covariance ``E[δp δθᵀ]`` (anchor frame), m·rad, or None (0 when
            both blocks are known, else NaN).
        heading_deg: None → the axes of LOCAL_FRD (ODOMETRY); a heading → the axes of NED
            (VISION_POSITION_ESTIMATE, see :func:`ned_from_anchor`).

    Returns:
        (21,) float64, row-major upper triangle of the 6×6 matrix (``COVARIANCE_21_INDEX``); all NaN when the
        position covariance is unknown (MAVLink: "NaN in the first element if unknown").
    """
    if position_cov_m2 is None:
        return np.full(21, np.nan)
    if rotation_cov_rad2 is None and cross_cov is None and heading_deg is None:  # ODOMETRY's case: position only
        full = np.full((6, 6), np.nan)
        full[:3, :3] = _frd(_cov(position_cov_m2, "position_cov_m2"))
        return full[_TRIU]
    full = np.full((6, 6), np.nan)
    F = FRD_FROM_RFU if heading_deg is None else ned_from_anchor(heading_deg)
    full[:3, :3] = F @ _cov(position_cov_m2, "position_cov_m2") @ F.T
    if rotation_cov_rad2 is not None:
        full[3:, 3:] = F @ _cov(rotation_cov_rad2, "rotation_cov_rad2") @ F.T
        if cross_cov is None:
            full[:3, 3:] = 0.0
        else:
            full[:3, 3:] = F @ as_finite_array(cross_cov, "cross_cov", shape=(3, 3)) @ F.T
        full[3:, :3] = full[:3, 3:].T
    elif cross_cov is not None:
        raise ValueError("cross_cov needs rotation_cov_rad2")
    return full[_TRIU]


def covariance_6x6_from_21(c21) -> np.ndarray:
    """The symmetric 6×6 matrix (MAVLink order x, y, z, roll, pitch, yaw) from its 21-element upper triangle."""
    c = np.asarray(c21, dtype=float)
    if c.shape != (21,):
        raise ValueError(f"c21 must have shape (21,), got {c.shape}")
    return c[COVARIANCE_21_INDEX]


def _quality_of_eigenvalue(lam: float) -> int:
    """:func:`quality_from_covariance` of a largest eigenvalue ``lam`` (m²)."""
    sigma = math.sqrt(max(lam, 0.0))
    if sigma <= QUALITY_BEST_SIGMA_M:
        return 100
    return int(min(max(round(100.0 - 50.0 * math.log10(sigma / QUALITY_BEST_SIGMA_M)), 1), 100))


def _quality_from_floats(a00: float, a01: float, a02: float, a11: float, a12: float, a22: float) -> int | None:
    """:func:`quality_from_covariance` of the finite symmetric matrix with these upper-triangle entries, from the
    closed-form largest eigenvalue (no LAPACK call), or None when that eigenvalue is too near a step of the quality
    (then ask :func:`quality_from_covariance`). The closed form is within far less than ``e`` (below) of LAPACK's
    eigenvalue and the quality is monotone in it, so an equal quality at both ends of ``λ ± e`` is LAPACK's."""
    p1 = a01 * a01 + a02 * a02 + a12 * a12
    q = (a00 + a11 + a22) / 3.0
    if p1 == 0.0:
        lam, p = max(a00, a11, a22), 0.0
    else:
        d0, d1, d2 = a00 - q, a11 - q, a22 - q
        p = math.sqrt((d0 * d0 + d1 * d1 + d2 * d2 + 2.0 * p1) / 6.0)
        if not p > 0.0:
            return None
        b00, b11, b22, b01, b02, b12 = d0 / p, d1 / p, d2 / p, a01 / p, a02 / p, a12 / p
        r = 0.5 * (b00 * (b11 * b22 - b12 * b12) - b01 * (b01 * b22 - b12 * b02) + b02 * (b01 * b12 - b11 * b02))
        lam = q + 2.0 * p * math.cos(math.acos(min(max(r, -1.0), 1.0)) / 3.0)
    e = 1e-7 * (abs(q) + p + abs(a00) + abs(a11) + abs(a22)) + 1e-300
    lo, hi = _quality_of_eigenvalue(lam + e), _quality_of_eigenvalue(lam - e)
    return lo if lo == hi else None


def quality_from_covariance(position_cov_m2) -> int:
    """ODOMETRY ``quality`` (%) from the position covariance (any frame: it uses the worst-axis σ).

    ``σ = sqrt(largest eigenvalue)``; quality = ``round(100 − 50·log10(σ / 1 cm))`` clipped to [1, 100]: 1 cm or
    better → 100, 10 cm → 50, 1 m or worse → 1. Unknown covariance (None or NaN) → 0 ("unknown" in MAVLink).
    """
    if position_cov_m2 is None:
        return 0
    c = np.asarray(position_cov_m2, dtype=float)
    if c.shape != (3, 3):
        raise ValueError(f"position_cov_m2 must have shape (3, 3), got {c.shape}")
    if not np.all(np.isfinite(c)):
        return 0
    return _quality_of_eigenvalue(float(np.linalg.eigvalsh(0.5 * (c + c.T))[-1]))
