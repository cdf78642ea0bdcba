"""ODOMETRY (#331) and VISION_POSITION_ESTIMATE (#102) from a fix, and their bytes (pymavlink, MAVLink 2). Pure.

Inputs are in the toolkit's frames (hw_docs/frames.md §2–4): position and velocity in the anchor frame, attitude
``R_df_a`` (body → anchor), covariances in the anchor frame. The §10 mapping to LOCAL_FRD / BODY_FRD is applied
here and nowhere else.
"""
from __future__ import annotations

import math

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from mifly.field.mavlink.fc_frames import (_TRIU, FRD_FROM_RFU, _quality_from_floats, _quat_from_floats,
                                           anchor_to_local_frd, ned_from_anchor, ned_from_local_frd,
                                           pose_covariance_21, quality_from_covariance, quat_local_frd_from_body_frd)
from mifly.core.validate import as_finite_array

__all__ = ["odometry_message", "vision_position_estimate_message", "encode", "decode", "euler_frd",
           "ESTIMATOR_TYPE", "COMPANION_COMPONENT_ID", "mavlink2"]

#: MAV_ESTIMATOR_TYPE sent in ODOMETRY. PX4 passes VISION (and UNKNOWN, NAIVE, VIO) to EKF2 as external vision
#: (MOCAP goes to a topic EKF2 does not fuse); ArduPilot ignores the field.
ESTIMATOR_TYPE = mavlink2.MAV_ESTIMATOR_TYPE_VISION

#: Our component id: the generic companion computer.
COMPANION_COMPONENT_ID = mavlink2.MAV_COMP_ID_ONBOARD_COMPUTER


def _time_usec(time_usec) -> int:
    if isinstance(time_usec, bool) or not isinstance(time_usec, (int, np.integer)):
        raise ValueError(f"time_usec must be an integer (µs on the flight controller's clock), got {time_usec!r}")
    if not 0 <= int(time_usec) < 2 ** 64:
        raise ValueError(f"time_usec must be in [0, 2^64), got {time_usec}")
    return int(time_usec)


def _reset_counter(reset_counter) -> int:
    if isinstance(reset_counter, bool) or not isinstance(reset_counter, (int, np.integer)) or reset_counter < 0:
        raise ValueError(f"reset_counter must be a non-negative integer, got {reset_counter!r}")
    return int(reset_counter) % 256


def _attitude(R_df_a) -> np.ndarray:
    return as_finite_array(R_df_a, "R_df_a", shape=(3, 3))


def _aero_euler(R: np.ndarray) -> tuple[float, float, float]:
    """Roll, pitch, yaw (rad) with ``R = Rz(yaw) Ry(pitch) Rx(roll)`` (aeronautical, FRD body)."""
    pitch = math.asin(float(np.clip(-R[2, 0], -1.0, 1.0)))
    if math.cos(pitch) < 1e-9:
        return 0.0, pitch, math.atan2(-R[0, 1], R[1, 1])
    return math.atan2(R[2, 1], R[2, 2]), pitch, math.atan2(R[1, 0], R[0, 0])


def euler_frd(R_df_a, heading_deg=None) -> tuple[float, float, float]:
    """Aeronautical roll, pitch, yaw (rad) of body FRD w.r.t. LOCAL_FRD (``heading_deg`` None) or w.r.t. NED
    (a heading: then these are the flight controller's own attitude angles)."""
    R = FRD_FROM_RFU @ _attitude(R_df_a) @ FRD_FROM_RFU
    if heading_deg is not None:
        R = ned_from_local_frd(heading_deg) @ R
    return _aero_euler(R)


def _nan21() -> list[float]:
    return [math.nan] * 21


def odometry_message(time_usec: int, position_m, R_df_a, position_cov_m2=None, *, rotation_cov_rad2=None,
                     cross_cov=None, velocity_m_s=None, velocity_cov_m2_s2=None, angular_velocity_rad_s=None,
                     reset_counter: int = 0, quality: int | None = None,
                     estimator_type: int = ESTIMATOR_TYPE) -> mavlink2.MAVLink_odometry_message:
    """ODOMETRY for one fix.

    Args:
        time_usec: the fix instant on the flight controller's clock, µs (see :mod:`mifly.core.timesync`).
        position_m: (3,) drone position in the anchor frame, m → ``x, y, z`` in LOCAL_FRD.
        R_df_a: (3, 3) attitude, body → anchor → ``q`` (body FRD → LOCAL_FRD, w x y z).
        position_cov_m2, rotation_cov_rad2, cross_cov: anchor-frame covariances (see
            :func:`mifly.field.mavlink.fc_frames.pose_covariance_21`); None = unknown.
        velocity_m_s: (3,) velocity in the anchor frame, m/s, or None (NaN sent) → ``vx, vy, vz`` in BODY_FRD.
        velocity_cov_m2_s2: (3, 3) its covariance (anchor frame) or None.
        angular_velocity_rad_s: (3,) body rates in the body frame ``df`` (right, forward, up), rad/s, or None.
        reset_counter: incremented by the caller at every discontinuity; sent modulo 256.
        quality: 0–100 or None (from the position covariance, :func:`quality_from_covariance`).
    """
    t = _time_usec(time_usec)
    if rotation_cov_rad2 is None and cross_cov is None and angular_velocity_rad_s is None:
        msg = _odometry_fast(t, position_m, R_df_a, position_cov_m2, velocity_m_s, velocity_cov_m2_s2, reset_counter,
                             quality, estimator_type)
        if msg is not None:
            return msg
    R = _attitude(R_df_a)
    p = anchor_to_local_frd(as_finite_array(position_m, "position_m", shape=(3,)))
    q = quat_local_frd_from_body_frd(R)
    pose_cov = pose_covariance_21(position_cov_m2, rotation_cov_rad2, cross_cov)
    F_body = FRD_FROM_RFU @ R.T  # anchor-frame vector → BODY_FRD
    if velocity_m_s is None:
        if velocity_cov_m2_s2 is not None:
            raise ValueError("velocity_cov_m2_s2 needs velocity_m_s")
        v = [math.nan] * 3
        vel_cov = _nan21()
    else:
        v = F_body @ as_finite_array(velocity_m_s, "velocity_m_s", shape=(3,))
        if velocity_cov_m2_s2 is None:
            vel_cov = _nan21()
        else:
            c = as_finite_array(velocity_cov_m2_s2, "velocity_cov_m2_s2", shape=(3, 3))
            # The 3×3 block in BODY_FRD; the rate rows are unknown (NaN).
            cb = F_body @ c @ F_body.T
            full = np.full((6, 6), np.nan)
            full[:3, :3] = cb
            vel_cov = full[_TRIU]
    if angular_velocity_rad_s is None:
        w = [math.nan] * 3
    else:
        w = FRD_FROM_RFU @ as_finite_array(angular_velocity_rad_s, "angular_velocity_rad_s", shape=(3,))
    if quality is None:
        quality = quality_from_covariance(position_cov_m2)
    if isinstance(quality, bool) or not isinstance(quality, (int, np.integer)) or not -1 <= quality <= 100:
        raise ValueError(f"quality must be an integer in [-1, 100], got {quality!r}")
    return mavlink2.MAVLink_odometry_message(
        time_usec=t, frame_id=mavlink2.MAV_FRAME_LOCAL_FRD, child_frame_id=mavlink2.MAV_FRAME_BODY_FRD,
        x=float(p[0]), y=float(p[1]), z=float(p[2]), q=[float(x) for x in q],
        vx=float(v[0]), vy=float(v[1]), vz=float(v[2]),
        rollspeed=float(w[0]), pitchspeed=float(w[1]), yawspeed=float(w[2]),
        pose_covariance=[float(x) for x in pose_cov], velocity_covariance=[float(x) for x in vel_cov],
        reset_counter=_reset_counter(reset_counter), estimator_type=int(estimator_type), quality=int(quality))


_NAN = math.nan
_NAN21 = (_NAN,) * 21
_F64 = np.dtype(np.float64)


def _float_array(a, shape) -> bool:
    return type(a) is np.ndarray and a.dtype == _F64 and a.shape == shape


def _odometry_fast(t: int, position_m, R_df_a, position_cov_m2, velocity_m_s, velocity_cov_m2_s2, reset_counter,
                   quality, estimator_type):
    """:func:`odometry_message` for the live loop's usual inputs (float64 arrays, position and velocity only) on
    Python floats — the same numbers and message, bit for bit — or None for anything else (a check that would fail,
    an exact zero whose sign the matrix products decide, another input type): then the general path, which also
    raises the errors."""
    if not (_float_array(R_df_a, (3, 3)) and _float_array(position_m, (3,))
            and (position_cov_m2 is None or _float_array(position_cov_m2, (3, 3)))):
        return None
    if type(reset_counter) is not int or reset_counter < 0 or type(estimator_type) is not int:
        return None
    if quality is not None and (type(quality) is not int or not -1 <= quality <= 100):
        return None
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = Rl = R_df_a.ravel().tolist()
    p0, p1, p2 = pl = position_m.tolist()
    if not math.isfinite(sum(Rl) + sum(pl)) or 0.0 in Rl or 0.0 in pl:
        return None
    # _rotations' test (|RᵀR − I| ≤ 1e-6, det > 0), well inside its limit (else the general path decides)
    dev = max(abs(r00 * r00 + r10 * r10 + r20 * r20 - 1.0), abs(r01 * r01 + r11 * r11 + r21 * r21 - 1.0),
              abs(r02 * r02 + r12 * r12 + r22 * r22 - 1.0), abs(r00 * r01 + r10 * r11 + r20 * r21),
              abs(r00 * r02 + r10 * r12 + r20 * r22), abs(r01 * r02 + r11 * r12 + r21 * r22))
    det = r00 * (r11 * r22 - r12 * r21) - r01 * (r10 * r22 - r12 * r20) + r02 * (r10 * r21 - r11 * r20)
    if not (dev <= 1e-7 and det > 0):
        return None
    # FRD_FROM_RFU · R · FRD_FROM_RFU and FRD_FROM_RFU · p: the permutation and signs they are (no zero entries)
    q = _quat_from_floats(r11, r10, -r12, r01, r00, -r02, -r21, -r20, r22).tolist()
    if position_cov_m2 is None:
        pose_cov = _NAN21
        qual = 0
    else:
        cl = position_cov_m2.ravel().tolist()
        if not math.isfinite(sum(cl)):
            return None
        c00, c01, c02, c10, c11, c12, c20, c21, c22 = cl
        # _cov's checks and symmetrization, then _frd (permutation, signs, +0.0), on floats
        if max(abs(c01 - c10), abs(c02 - c20), abs(c12 - c21)) > 1e-9 * max(max(abs(v) for v in cl), 1e-12) \
                or min(c00, c11, c22) < 0:
            return None
        s01, s02, s12 = 0.5 * (c01 + c10), 0.5 * (c02 + c20), 0.5 * (c12 + c21)
        s00, s11, s22 = 0.5 * (c00 + c00), 0.5 * (c11 + c11), 0.5 * (c22 + c22)
        pose_cov = (s11 + 0.0, s01 + 0.0, -s12 + 0.0, _NAN, _NAN, _NAN, s00 + 0.0, -s02 + 0.0, _NAN, _NAN, _NAN,
                    s22 + 0.0) + _NAN21[:9]
        qual = None if quality is not None else _quality_from_floats(s00, s01, s02, s11, s12, s22)
        if qual is None and quality is None:
            qual = quality_from_covariance(position_cov_m2)
    if quality is not None:
        qual = quality
    if velocity_m_s is None:
        if velocity_cov_m2_s2 is not None:
            return None
        vx = vy = vz = _NAN
        vel_cov = _NAN21
    else:
        if not (_float_array(velocity_m_s, (3,)) and np.isfinite(velocity_m_s).all()):
            return None
        F_body = FRD_FROM_RFU @ R_df_a.T  # anchor-frame vector → BODY_FRD (numpy: its rounding, as before)
        vx, vy, vz = (F_body @ velocity_m_s).tolist()
        if velocity_cov_m2_s2 is None:
            vel_cov = _NAN21
        else:
            if not (_float_array(velocity_cov_m2_s2, (3, 3)) and np.isfinite(velocity_cov_m2_s2).all()):
                return None
            b00, b01, b02, _b10, b11, b12, _b20, _b21, b22 = (F_body @ velocity_cov_m2_s2 @ F_body.T).ravel().tolist()
            vel_cov = (b00, b01, b02, _NAN, _NAN, _NAN, b11, b12, _NAN, _NAN, _NAN, b22) + _NAN21[:9]
    return mavlink2.MAVLink_odometry_message(
        time_usec=t, frame_id=mavlink2.MAV_FRAME_LOCAL_FRD, child_frame_id=mavlink2.MAV_FRAME_BODY_FRD,
        x=p1, y=p0, z=-p2, q=q, vx=vx, vy=vy, vz=vz, rollspeed=_NAN, pitchspeed=_NAN, yawspeed=_NAN,
        pose_covariance=list(pose_cov), velocity_covariance=list(vel_cov), reset_counter=reset_counter % 256,
        estimator_type=estimator_type, quality=qual)


def vision_position_estimate_message(time_usec: int, position_m, R_df_a, position_cov_m2=None, *,
                                     heading_deg: float, rotation_cov_rad2=None, cross_cov=None,
                                     reset_counter: int = 0) -> mavlink2.MAVLink_vision_position_estimate_message:
    """VISION_POSITION_ESTIMATE for one fix (older stacks).

    The message has no frame field and flight stacks read it as local **NED** (PX4 maps it to its NED pose frame;
    ArduPilot's MAVLink visual-odometry backend likewise), so it is sent in the NED frame centred on the anchor:
    position ``Rz(heading) · F · p^a``, aeronautical angles of body FRD w.r.t. NED (the flight controller's own
    attitude, referred back through the same heading), covariance rotated alike. Other arguments as
    :func:`odometry_message`.
    """
    t = _time_usec(time_usec)
    p = ned_from_anchor(heading_deg) @ as_finite_array(position_m, "position_m", shape=(3,))
    roll, pitch, yaw = euler_frd(R_df_a, heading_deg)
    cov = pose_covariance_21(position_cov_m2, rotation_cov_rad2, cross_cov, heading_deg=heading_deg)
    return mavlink2.MAVLink_vision_position_estimate_message(
        usec=t, x=float(p[0]), y=float(p[1]), z=float(p[2]), roll=roll, pitch=pitch, yaw=yaw,
        covariance=[float(x) for x in cov], reset_counter=_reset_counter(reset_counter))


def encode(msg, system_id: int = 1, component_id: int = COMPANION_COMPONENT_ID, seq: int = 0) -> bytes:
    """The MAVLink 2 frame of ``msg`` (unsigned) from ``system_id``/``component_id`` with sequence ``seq``."""
    mav = mavlink2.MAVLink(None, srcSystem=int(system_id), srcComponent=int(component_id))
    mav.seq = int(seq) % 256
    return bytes(msg.pack(mav))


def decode(data: bytes) -> list:
    """Every message pymavlink's parser finds in ``data`` (bad bytes come back as ``BAD_DATA`` messages)."""
    mav = mavlink2.MAVLink(None)
    mav.robust_parsing = True
    return list(mav.parse_buffer(bytes(data)) or [])
