"""ODOMETRY / VISION_POSITION_ESTIMATE: built from a fix, encoded, and decoded by pymavlink's own parser."""
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mifly.core.frames import euler_to_matrix, quat_to_matrix
from mifly.field.mavlink.odometry import (ESTIMATOR_TYPE, decode, encode, euler_frd, odometry_message,
                                    vision_position_estimate_message)

DEG = math.pi / 180
P = np.array([0.5, -2.0, 0.3])
R = euler_to_matrix(0.0, 0.0, 10 * DEG)
C = np.array([[1e-4, 5e-5, 0.0], [5e-5, 4e-4, 2e-5], [0.0, 2e-5, 9e-4]])


def _one(data):
    msgs = decode(data)
    assert len(msgs) == 1
    return msgs[0]


def test_odometry_worked_example_through_the_decoder():
    data = encode(odometry_message(1_234_567_890, P, R, C, reset_counter=3), system_id=1, component_id=191, seq=7)
    assert data[0] == 0xFD                                      # MAVLink 2
    assert int.from_bytes(data[7:10], "little") == 331          # message id
    assert (data[4], data[5], data[6]) == (7, 1, 191)           # seq, system, component
    m = _one(data)
    assert m.get_type() == "ODOMETRY"
    assert m.time_usec == 1_234_567_890
    assert (m.frame_id, m.child_frame_id) == (20, 12)           # MAV_FRAME_LOCAL_FRD, MAV_FRAME_BODY_FRD
    np.testing.assert_allclose([m.x, m.y, m.z], [-2.0, 0.5, -0.3], rtol=1e-6)
    np.testing.assert_allclose(m.q, [math.cos(5 * DEG), 0, 0, -math.sin(5 * DEG)], atol=1e-7)
    assert m.pose_covariance[0] == pytest.approx(4e-4)
    assert m.pose_covariance[6] == pytest.approx(1e-4)
    assert m.pose_covariance[11] == pytest.approx(9e-4)
    assert m.pose_covariance[2] == pytest.approx(-2e-5)
    assert math.isnan(m.pose_covariance[15])                    # rotation covariance unknown
    assert all(math.isnan(v) for v in (m.vx, m.vy, m.vz, m.rollspeed, m.pitchspeed, m.yawspeed))
    assert math.isnan(m.velocity_covariance[0])
    assert m.reset_counter == 3
    assert m.estimator_type == ESTIMATOR_TYPE == 2              # MAV_ESTIMATOR_TYPE_VISION
    assert m.quality == 76                                      # σ_max ≈ 3 cm


def test_odometry_unknown_covariance_and_counter_wrap():
    m = _one(encode(odometry_message(5, P, R, None, reset_counter=257)))
    assert math.isnan(m.pose_covariance[0])
    assert m.quality == 0
    assert m.reset_counter == 1


def test_odometry_velocity_is_in_body_frd():
    # Nose turned 90° left (yaw +90°): the body's forward axis is anchor −x. Flying forward at 0.5 m/s.
    R90 = euler_to_matrix(0.0, 0.0, 90 * DEG)
    m = _one(encode(odometry_message(10, P, R90, C, velocity_m_s=[-0.5, 0.0, 0.1],
                                     velocity_cov_m2_s2=np.diag([1e-2, 4e-2, 9e-2]), reset_counter=0)))
    np.testing.assert_allclose([m.vx, m.vy, m.vz], [0.5, 0.0, -0.1], atol=1e-7)
    # body forward = anchor −x, so the forward variance is the anchor-x one; down = −anchor z
    assert m.velocity_covariance[0] == pytest.approx(1e-2)
    assert m.velocity_covariance[6] == pytest.approx(4e-2)
    assert m.velocity_covariance[11] == pytest.approx(9e-2)
    assert math.isnan(m.velocity_covariance[15])


def test_vision_position_estimate_worked_example():
    # frames.md §10 example (heading 90°: the anchor's +y points east), with a little roll and pitch.
    Rt = euler_to_matrix(2 * DEG, 5 * DEG, 10 * DEG)
    m = _one(encode(vision_position_estimate_message(99, P, Rt, C, heading_deg=90.0, reset_counter=2)))
    assert m.get_type() == "VISION_POSITION_ESTIMATE"
    assert m.usec == 99
    # NED, centred on the anchor: 0.5 m south, 2 m west, 0.3 m up
    np.testing.assert_allclose([m.x, m.y, m.z], [-0.5, -2.0, -0.3], rtol=1e-6, atol=1e-7)
    # right wing down, nose up; the compass yaw of a nose 10° left of east is 80°
    assert m.roll > 0 and m.pitch > 0
    assert m.yaw == pytest.approx(80 * DEG, abs=1e-6)
    roll, pitch, yaw = euler_frd(Rt, 90.0)
    assert (m.roll, m.pitch, m.yaw) == pytest.approx((roll, pitch, yaw), abs=1e-7)
    assert euler_frd(Rt)[2] == pytest.approx(-10 * DEG, abs=1e-9)   # w.r.t. LOCAL_FRD: clockwise positive
    # covariance in NED: north = −anchor x (σ 1 cm), east = anchor y (σ 2 cm), cov(N, E) = −5e-5
    assert m.covariance[0] == pytest.approx(1e-4)
    assert m.covariance[6] == pytest.approx(4e-4)
    assert m.covariance[1] == pytest.approx(-5e-5)
    assert m.covariance[11] == pytest.approx(9e-4)
    assert m.reset_counter == 2


unit_quats = st.lists(st.floats(-1, 1, allow_nan=False), min_size=4, max_size=4).filter(
    lambda v: np.linalg.norm(v) > 0.1).map(lambda v: np.asarray(v) / np.linalg.norm(v))
coords = st.lists(st.floats(-50, 50, allow_nan=False), min_size=3, max_size=3)


def _aero(roll, pitch, yaw):
    cr, sr, cp, sp, cy, sy = (math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch), math.cos(yaw),
                              math.sin(yaw))
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    return Rz @ Ry @ Rx


@settings(max_examples=150)
@given(unit_quats, coords, st.integers(0, 2 ** 63), st.integers(0, 1000))
def test_decoded_fields_match_the_fix(q, p, t_us, reset):
    Rq = quat_to_matrix(q)
    F = np.array([[0, 1, 0], [1, 0, 0], [0, 0, -1.0]])
    m = _one(encode(odometry_message(t_us, p, Rq, C, reset_counter=reset)))
    assert m.time_usec == t_us and m.reset_counter == reset % 256
    np.testing.assert_allclose([m.x, m.y, m.z], F @ np.asarray(p), atol=1e-4)
    np.testing.assert_allclose(quat_to_matrix(np.asarray(m.q) / np.linalg.norm(m.q)), F @ Rq @ F, atol=1e-6)
    v = _one(encode(vision_position_estimate_message(t_us, p, Rq, C, heading_deg=0.0, reset_counter=reset)))
    np.testing.assert_allclose(_aero(v.roll, v.pitch, v.yaw), F @ Rq @ F, atol=1e-5)  # heading 0: NED = LOCAL_FRD
    np.testing.assert_allclose([v.x, v.y, v.z], F @ np.asarray(p), atol=1e-4)


def test_decoder_survives_garbage_and_finds_the_message_after_it():
    good = encode(odometry_message(1, P, R, C))
    corrupted = bytearray(good)
    corrupted[20] ^= 0xFF                                       # payload byte → CRC mismatch
    msgs = decode(b"\x00\xfd\x01garbage" + bytes(corrupted) + good)
    types = [m.get_type() for m in msgs]
    assert types[-1] == "ODOMETRY"
    assert "BAD_DATA" in types


def test_bad_input_names_the_parameter():
    with pytest.raises(ValueError, match="time_usec"):
        odometry_message(1.5, P, R, C)
    with pytest.raises(ValueError, match="time_usec"):
        odometry_message(-1, P, R, C)
    with pytest.raises(ValueError, match="position_m"):
        odometry_message(1, [0, np.nan, 0], R, C)
    with pytest.raises(ValueError, match="reset_counter"):
        odometry_message(1, P, R, C, reset_counter=-1)
    with pytest.raises(ValueError, match="quality"):
        odometry_message(1, P, R, C, quality=101)


def _general(*args, **kwargs):
    """odometry_message with its fast path off (the general numpy path)."""
    import mifly.field.mavlink.odometry as od

    fast = od._odometry_fast
    od._odometry_fast = lambda *a, **k: None
    try:
        return odometry_message(*args, **kwargs)
    finally:
        od._odometry_fast = fast


def _fields_bits(msg):
    import struct

    def b(v):
        if isinstance(v, float):
            return struct.pack("<d", v)
        if isinstance(v, list):
            return tuple(b(x) for x in v)
        return v
    return {k: b(v) for k, v in msg.to_dict().items()}


def test_odometry_fast_path_is_the_general_path_bit_for_bit():
    """The live loop's fast path (float64 arrays on Python floats): every field's double and the bytes equal the
    general path's, over random attitudes, covariances (some at a quality step, some diagonal), velocities and the
    cases it hands over (exact zeros, unknown covariance, a non-rotation, a given quality)."""
    import mifly.field.mavlink.odometry as od
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(7)
    taken = 0
    for k in range(400):
        Rk = Rotation.random(random_state=int(rng.integers(1 << 31))).as_matrix()
        if k % 40 == 0:
            Rk = np.eye(3)
        p = rng.normal(size=3) * 3
        if k % 23 == 0:
            p[2] = -0.0
        A = rng.normal(size=(3, 3)) * 10 ** rng.uniform(-3, 0.5)
        Ck = A @ A.T
        if k % 7 == 0:
            Ck = np.diag(rng.uniform(0, 1e-3, 3))
        if k % 5 == 0:  # σ at a half-step of the quality
            lam = (0.01 * 10 ** ((100 - int(rng.integers(2, 99)) - 0.5) / 50)) ** 2
            Ck = Ck * (lam / np.linalg.eigvalsh(Ck)[-1])
        kw = dict(velocity_m_s=rng.normal(size=3), velocity_cov_m2_s2=np.eye(3) * 1e-3) if k % 3 else {}
        if k % 11 == 0:
            kw["quality"] = int(rng.integers(-1, 101))
        cov = None if k % 17 == 0 else Ck
        args = (1000 + k, p, Rk, cov)
        taken += od._odometry_fast(1000 + k, p, Rk, cov, kw.get("velocity_m_s"), kw.get("velocity_cov_m2_s2"), k,
                                   kw.get("quality"), ESTIMATOR_TYPE) is not None
        a, b = _general(*args, reset_counter=k, **kw), odometry_message(*args, reset_counter=k, **kw)
        assert _fields_bits(a) == _fields_bits(b)
        assert encode(a, seq=k) == encode(b, seq=k)
    assert taken > 300


def test_quality_closed_form_is_lapacks_or_hands_over():
    from mifly.field.mavlink.fc_frames import _quality_from_floats, quality_from_covariance

    rng = np.random.default_rng(3)
    for k in range(2000):
        A = rng.normal(size=(3, 3)) * 10 ** rng.uniform(-4, 1)
        Ck = A @ A.T if k % 4 else np.diag(rng.uniform(-1e-4, 1e-2, 3))
        q = _quality_from_floats(Ck[0, 0], Ck[0, 1], Ck[0, 2], Ck[1, 1], Ck[1, 2], Ck[2, 2])
        assert q is None or q == quality_from_covariance(Ck)
