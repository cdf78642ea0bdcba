"""3×3 rotations on Python floats, for the one-fix-at-a-time path.

A fix from one pair of frames needs a handful of rotations: the attitude at three instants, the two mountings
turned by the body's rotation over the pair's time gap, the pose's Euler angles and quaternion. numpy spends a few
microseconds on every call whatever the array size; on nine floats plain Python is several times quicker. The
conventions are those of :mod:`mifly.core.frames` (hw_docs/frames.md): ``R_df^a = Rz(yaw) Rx(pitch) Ry(roll)``,
rotation vectors are axis × angle, quaternions Hamilton ``(w, x, y, z)`` with ``w ≥ 0``. The tests hold every
function here to its numpy counterpart.

A matrix is a tuple of 9 floats, row-major; a vector a tuple of 3.
"""
from __future__ import annotations

import math


def euler(roll: float, pitch: float, yaw: float) -> tuple:
    """``Rz(yaw) Rx(pitch) Ry(roll)`` (:func:`mifly.core.frames.euler_to_matrix`)."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    return (cy * cr - sy * sp * sr, -sy * cp, cy * sr + sy * sp * cr,
            sy * cr + cy * sp * sr, cy * cp, sy * sr - cy * sp * cr,
            -cp * sr, sp, cp * cr)


def mul(a: tuple, b: tuple) -> tuple:
    """``a @ b``."""
    a0, a1, a2, a3, a4, a5, a6, a7, a8 = a
    b0, b1, b2, b3, b4, b5, b6, b7, b8 = b
    return (a0 * b0 + a1 * b3 + a2 * b6, a0 * b1 + a1 * b4 + a2 * b7, a0 * b2 + a1 * b5 + a2 * b8,
            a3 * b0 + a4 * b3 + a5 * b6, a3 * b1 + a4 * b4 + a5 * b7, a3 * b2 + a4 * b5 + a5 * b8,
            a6 * b0 + a7 * b3 + a8 * b6, a6 * b1 + a7 * b4 + a8 * b7, a6 * b2 + a7 * b5 + a8 * b8)


def transpose(a: tuple) -> tuple:
    """``aᵀ``."""
    return (a[0], a[3], a[6], a[1], a[4], a[7], a[2], a[5], a[8])


def apply(a: tuple, v) -> tuple:
    """``a @ v``."""
    return (a[0] * v[0] + a[1] * v[1] + a[2] * v[2], a[3] * v[0] + a[4] * v[1] + a[5] * v[2],
            a[6] * v[0] + a[7] * v[1] + a[8] * v[2])


def rotvec(R: tuple) -> tuple | None:
    """Rotation vector (axis × angle, rad) of ``R`` for angles below π/2, else None (the caller then takes the
    general path: near π the skew part no longer fixes the axis)."""
    x, y, z = 0.5 * (R[7] - R[5]), 0.5 * (R[2] - R[6]), 0.5 * (R[3] - R[1])
    sin_t = math.sqrt(x * x + y * y + z * z)
    cos_t = 0.5 * (R[0] + R[4] + R[8] - 1.0)
    if cos_t <= 0.0:
        return None
    theta = math.atan2(sin_t, cos_t)
    scale = 1.0 + theta * theta / 6.0 if sin_t < 1e-8 else theta / sin_t
    return (x * scale, y * scale, z * scale)


def exp(v) -> tuple:
    """Rotation matrix of the rotation vector ``v`` (Rodrigues' formula)."""
    x, y, z = v
    t2 = x * x + y * y + z * z
    if t2 < 1e-8:  # θ < 1e-4: the series to the same order as the numpy path's
        a, b = 1.0 - t2 / 6.0, 0.5 - t2 / 24.0
    else:
        t = math.sqrt(t2)
        a, b = math.sin(t) / t, (1.0 - math.cos(t)) / t2
    xx, yy, zz, xy, xz, yz = x * x, y * y, z * z, x * y, x * z, y * z
    # I + a K + b K², K the cross-product matrix of v (K² = v vᵀ − θ² I)
    return (1.0 - b * (yy + zz), -a * z + b * xy, a * y + b * xz,
            a * z + b * xy, 1.0 - b * (xx + zz), -a * x + b * yz,
            -a * y + b * xz, a * x + b * yz, 1.0 - b * (xx + yy))


def to_euler(R: tuple) -> tuple:
    """``(roll, pitch, yaw)`` of ``R`` (:func:`mifly.core.frames.matrix_to_euler`)."""
    pitch = math.asin(min(1.0, max(-1.0, R[7])))
    if math.cos(pitch) < 1e-9:  # gimbal lock: roll folded into yaw
        return 0.0, pitch, math.atan2(R[3], R[0])
    return math.atan2(-R[6], R[8]), pitch, math.atan2(-R[1], R[4])


def to_quat(R: tuple) -> tuple:
    """Hamilton quaternion ``(w, x, y, z)``, ``w ≥ 0``, of ``R`` (:func:`mifly.core.frames.matrix_to_quat`: Shepperd's
    method, from the largest of the trace and the diagonal)."""
    d = (R[0], R[4], R[8])
    tr = d[0] + d[1] + d[2]
    if tr > max(d):  # ties go to the diagonal, as numpy's argmax does there
        q = [1.0 + tr, R[7] - R[5], R[2] - R[6], R[3] - R[1]]
    else:
        i = 0 if d[0] >= d[1] and d[0] >= d[2] else (1 if d[1] >= d[2] else 2)
        j, k = (i + 1) % 3, (i + 2) % 3
        q = [0.0, 0.0, 0.0, 0.0]
        q[1 + i] = 1.0 - tr + 2.0 * R[4 * i]
        q[1 + j] = R[3 * j + i] + R[3 * i + j]
        q[1 + k] = R[3 * k + i] + R[3 * i + k]
        q[0] = R[3 * k + j] - R[3 * j + k]
    n = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    s = -1.0 / n if q[0] < 0 else 1.0 / n
    return (q[0] * s, q[1] * s, q[2] * s, q[3] * s)
