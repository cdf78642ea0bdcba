"""The one-fix path's Python-float rotations (mifly.core.rot3 and the scalar branches that use them) against the numpy
functions they stand in for."""
import numpy as np
from hypothesis import given, settings, strategies as st

from mifly.core import geometry, rot3
from mifly.core.frames import euler_to_matrix, matrix_to_euler, matrix_to_quat
from mifly.core.imu import ImuLog
from mifly.core.attitude_motion import _rotvec, _rotvec_matrix, attitude_at, mountings_at_fix_time
from mifly.core.localizer import Localizer
from mifly.sim import Scenario

angle = st.floats(-3.1, 3.1)
pitch = st.floats(-1.55, 1.55)


def mat(t):
    return np.array(t).reshape(3, 3)


@settings(max_examples=200, deadline=None)
@given(angle, pitch, angle)
def test_euler_matrix_angles_and_quaternion_match_frames(r, p, y):
    R = rot3.euler(r, p, y)
    np.testing.assert_allclose(mat(R), euler_to_matrix(r, p, y), atol=1e-14)
    want = np.array(matrix_to_euler(euler_to_matrix(r, p, y))).ravel()
    np.testing.assert_allclose(rot3.to_euler(R), want, atol=1e-12)
    np.testing.assert_allclose(rot3.to_quat(R), matrix_to_quat(mat(R)), atol=1e-12)


@settings(max_examples=200, deadline=None)
@given(st.tuples(st.floats(-1.2, 1.2), st.floats(-1.2, 1.2), st.floats(-1.2, 1.2)), angle, pitch, angle)
def test_rotation_vectors_and_products_match_the_numpy_path(v, r, p, y):
    np.testing.assert_allclose(mat(rot3.exp(v)), _rotvec_matrix(np.array(v)), atol=1e-14)
    small = tuple(0.5 * c for c in v)  # |θ| < 90°: the closed form's range
    got = rot3.rotvec(rot3.exp(small))
    np.testing.assert_allclose(got, _rotvec(_rotvec_matrix(np.array(small))), atol=1e-12)
    np.testing.assert_allclose(got, small, atol=1e-12)
    A, B = rot3.euler(r, p, y), rot3.exp(v)
    np.testing.assert_allclose(mat(rot3.mul(A, B)), mat(A) @ mat(B), atol=1e-14)
    np.testing.assert_allclose(mat(rot3.transpose(A)), mat(A).T)
    np.testing.assert_allclose(rot3.apply(A, v), mat(A) @ np.array(v), atol=1e-14)
    assert rot3.rotvec(rot3.exp((2.0, 0.0, 0.0))) is None  # beyond 90°: the caller's general path


@settings(max_examples=100, deadline=None)
@given(angle, pitch, angle, st.floats(-0.7, 0.7), st.floats(-0.7, 0.7), st.floats(0.5, 5.0))
def test_one_fix_geometry_is_the_batched_geometry(r, p, y, s_h, s_v, rng_m):
    R = np.stack([euler_to_matrix(r, p, y), euler_to_matrix(r, p, y) @ euler_to_matrix(0.0, 0.0, 0.0)
                  @ np.array([[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [-1.0, 0.0, 0.0]])])
    arms = np.array([[0.05, 0.0, 0.01], [-0.05, 0.02, 0.0]])
    rr = np.array([[rng_m, rng_m + 0.01]])
    ss = np.array([[s_h, s_v]])
    vr, vs = np.full((1, 2), 1e-4), np.full((1, 2), 1e-3)
    one = geometry._solve_anchor_position(rr, ss, vr, vs, R, arms)
    two = geometry._solve_anchor_position(np.repeat(rr, 2, 0), np.repeat(ss, 2, 0), np.repeat(vr, 2, 0),
                                          np.repeat(vs, 2, 0), R, arms)  # the vectorized path
    for a, b in zip(one, two):
        np.testing.assert_allclose(a, np.asarray(b)[:1], rtol=1e-9, atol=1e-12)


def test_attitude_and_mountings_on_floats_match_the_vectorized_path():
    sc = Scenario(seed=2)
    loc = Localizer(sc.radar_configs or {"H": sc.radar, "V": sc.radar},
                    {"H": sc.anchor.f_h_hz, "V": sc.anchor.f_v_hz}, sc.true_calibration)
    rng = np.random.default_rng(5)
    t = np.arange(0.0, 2.0, 0.005)
    imu = ImuLog(t_s=t, rpy_rad=np.cumsum(rng.normal(0.0, 0.01, (t.size, 3)), axis=0))
    for _ in range(20):
        times = rng.uniform(0.01, 1.99, 3)
        few = attitude_at(imu, times)  # 3 instants: Python floats
        many = attitude_at(imu, np.concatenate([times, rng.uniform(0.01, 1.99, 5)]))[:3]  # numpy
        np.testing.assert_allclose(few, many, atol=1e-13)
        R01 = attitude_at(imu, times[1:] + [-0.004, 0.004])
        dt = rng.uniform(-0.02, 0.02, (1, 2))
        mount = loc._R_mount, loc._arms, loc.config.rate_window_s
        one = mountings_at_fix_time(imu, times[:1], few[:1], dt, *mount, R01)
        # the vectorized path: the same fix twice
        both = mountings_at_fix_time(imu, np.repeat(times[:1], 2), np.repeat(few[:1], 2, 0), np.repeat(dt, 2, 0),
                                     *mount, R01[[0, 0, 1, 1]])
        for a, b in zip(one, both):
            np.testing.assert_allclose(a, b[:1], atol=1e-13)
