"""Frame and rotation conventions of hw_docs/frames.md, implemented once.

Rotation matrices map body coordinates to anchor coordinates (``v_a = R @ v_b``). Euler angles are
``R = Rz(yaw) @ Rx(pitch) @ Ry(roll)`` (right-forward-up body frame). Quaternions are Hamilton, scalar first.
All functions accept a single value or a batch along the leading axes.
"""
from __future__ import annotations

import numpy as np

from mifly.core.validate import as_finite_array

__all__ = [
    "rot_x", "rot_y", "rot_z", "euler_to_matrix", "matrix_to_euler", "matrix_to_quat", "quat_to_matrix",
    "wrap_angle", "angle_error", "DEFAULT_MOUNTING", "RADAR_NAMES",
]

RADAR_NAMES = ("H", "V")


def _elementary(angle_rad, axis: int) -> np.ndarray:
    a = np.asarray(angle_rad, dtype=float)
    c, s = np.cos(a), np.sin(a)
    out = np.zeros(a.shape + (3, 3))
    i, j = [(1, 2), (2, 0), (0, 1)][axis]
    out[..., axis, axis] = 1.0
    out[..., i, i] = c
    out[..., j, j] = c
    out[..., i, j] = -s
    out[..., j, i] = s
    return out


def rot_x(angle_rad) -> np.ndarray:
    """Right-handed rotation about x; shape ``angle.shape + (3, 3)``."""
    return _elementary(angle_rad, 0)


def rot_y(angle_rad) -> np.ndarray:
    """Right-handed rotation about y; shape ``angle.shape + (3, 3)``."""
    return _elementary(angle_rad, 1)


def rot_z(angle_rad) -> np.ndarray:
    """Right-handed rotation about z; shape ``angle.shape + (3, 3)``."""
    return _elementary(angle_rad, 2)


def euler_to_matrix(roll_rad, pitch_rad, yaw_rad) -> np.ndarray:
    """``R_df^a = Rz(yaw) Rx(pitch) Ry(roll)``; broadcasts; returns ``shape + (3, 3)``."""
    roll = as_finite_array(roll_rad, "roll_rad")
    pitch = as_finite_array(pitch_rad, "pitch_rad")
    yaw = as_finite_array(yaw_rad, "yaw_rad")
    return rot_z(yaw) @ rot_x(pitch) @ rot_y(roll)


def matrix_to_euler(R) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inverse of :func:`euler_to_matrix`: ``(roll, pitch, yaw)`` in radians for ``R`` of shape ``(..., 3, 3)``.

    With ``R = Rz(y) Rx(p) Ry(r)``: ``R[2,1] = sin p``, ``R[2,0] = -cos p sin r``, ``R[2,2] = cos p cos r``,
    ``R[0,1] = -sin y cos p``, ``R[1,1] = cos y cos p``.
    """
    R = as_finite_array(R, "R")
    if R.shape[-2:] != (3, 3):
        raise ValueError(f"R must have shape (..., 3, 3), got {R.shape}")
    pitch = np.arcsin(np.clip(R[..., 2, 1], -1.0, 1.0))
    cp = np.cos(pitch)
    lock = cp < 1e-9
    roll = np.where(lock, 0.0, np.arctan2(-R[..., 2, 0], R[..., 2, 2]))
    yaw = np.where(lock, np.arctan2(R[..., 1, 0], R[..., 0, 0]), np.arctan2(-R[..., 0, 1], R[..., 1, 1]))
    return roll, pitch, yaw


def matrix_to_quat(R) -> np.ndarray:
    """Rotation matrix ``(..., 3, 3)`` → Hamilton quaternion ``(..., 4)`` as ``(w, x, y, z)`` with ``w >= 0``."""
    R = as_finite_array(R, "R")
    if R.ndim < 2 or R.shape[-2:] != (3, 3):
        raise ValueError(f"R must have shape (..., 3, 3), got {R.shape}")
    flat = R.reshape(-1, 3, 3)
    # Shepperd's method (the one scipy's Rotation.from_matrix uses), vectorized without scipy's per-call
    # overhead (~0.3 ms): build the quaternion from the largest of trace, R00, R11, R22, then normalize
    d = np.stack([flat[:, 0, 0], flat[:, 1, 1], flat[:, 2, 2]], axis=1)
    tr = d.sum(axis=1)
    choice = np.argmax(np.concatenate([d, tr[:, None]], axis=1), axis=1)
    q = np.empty((flat.shape[0], 4))  # (w, x, y, z)
    q[:, 0] = 1.0 + tr
    q[:, 1] = flat[:, 2, 1] - flat[:, 1, 2]
    q[:, 2] = flat[:, 0, 2] - flat[:, 2, 0]
    q[:, 3] = flat[:, 1, 0] - flat[:, 0, 1]
    for i in range(3):
        sel = choice == i
        if np.any(sel):
            j, k = (i + 1) % 3, (i + 2) % 3
            Rs = flat[sel]
            qs = np.empty((Rs.shape[0], 4))
            qs[:, 1 + i] = 1.0 - tr[sel] + 2.0 * Rs[:, i, i]
            qs[:, 1 + j] = Rs[:, j, i] + Rs[:, i, j]
            qs[:, 1 + k] = Rs[:, k, i] + Rs[:, i, k]
            qs[:, 0] = Rs[:, k, j] - Rs[:, j, k]
            q[sel] = qs
    q /= np.sqrt((q * q).sum(axis=1, keepdims=True))
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    return q.reshape(R.shape[:-2] + (4,))


def quat_to_matrix(q) -> np.ndarray:
    """Hamilton quaternion ``(..., 4)`` ``(w, x, y, z)`` → rotation matrix ``(..., 3, 3)``."""
    q = as_finite_array(q, "q")
    if q.shape[-1] != 4:
        raise ValueError(f"q must have shape (..., 4), got {q.shape}")
    from scipy.spatial.transform import Rotation

    flat = q.reshape(-1, 4)
    return Rotation.from_quat(np.concatenate([flat[:, 1:], flat[:, :1]], axis=1)).as_matrix().reshape(
        q.shape[:-1] + (3, 3))


def wrap_angle(angle_rad) -> np.ndarray:
    """Wrap to (−π, π]."""
    a = np.asarray(angle_rad, dtype=float)
    w = np.mod(a + np.pi, 2 * np.pi) - np.pi
    return np.where(w == -np.pi, np.pi, w)


def angle_error(a_rad, b_rad) -> np.ndarray:
    """Absolute wrapped difference |a − b| in (0, π]."""
    return np.abs(wrap_angle(np.asarray(a_rad) - np.asarray(b_rad)))


#: Nominal radar mounting (hw_docs/frames.md §5): name → (R_body_from_radar, lever_arm_m).
DEFAULT_MOUNTING: dict[str, tuple[np.ndarray, np.ndarray]] = {
    "H": (np.eye(3), np.zeros(3)),
    "V": (rot_y(-np.pi / 2), np.zeros(3)),
}
