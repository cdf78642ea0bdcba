"""The worked examples of hw_docs/frames.md §4–5, pinned."""
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from mifly.core.frames import (DEFAULT_MOUNTING, angle_error, euler_to_matrix, matrix_to_euler, matrix_to_quat,
                          quat_to_matrix, wrap_angle)

D90 = np.pi / 2


def test_yaw_positive_turns_nose_left():
    assert np.allclose(euler_to_matrix(0, 0, D90) @ [0, 1, 0], [-1, 0, 0])


def test_pitch_positive_is_nose_up():
    assert np.allclose(euler_to_matrix(0, D90, 0) @ [0, 1, 0], [0, 0, 1])


def test_roll_positive_is_right_wing_down():
    R = euler_to_matrix(D90, 0, 0)
    assert np.allclose(R @ [0, 0, 1], [1, 0, 0])
    assert np.allclose(R @ [1, 0, 0], [0, 0, -1])


def test_v_radar_baseline_is_body_up():
    R, arm = DEFAULT_MOUNTING["V"]
    assert np.allclose(R @ [1, 0, 0], [0, 0, 1])
    assert np.allclose(R @ [0, 1, 0], [0, 1, 0])
    assert np.allclose(R @ [0, 0, 1], [-1, 0, 0])
    assert np.allclose(arm, 0)


@settings(max_examples=200, deadline=None)
@given(st.floats(-3.1, 3.1), st.floats(-1.5, 1.5), st.floats(-3.1, 3.1))
def test_euler_round_trip(roll, pitch, yaw):
    r, p, y = matrix_to_euler(euler_to_matrix(roll, pitch, yaw))
    assert angle_error(r, roll) < 1e-9 and abs(p - pitch) < 1e-9 and angle_error(y, yaw) < 1e-9


@settings(max_examples=100, deadline=None)
@given(st.floats(-3.1, 3.1), st.floats(-1.5, 1.5), st.floats(-3.1, 3.1))
def test_quaternion_round_trip_scalar_first(roll, pitch, yaw):
    R = euler_to_matrix(roll, pitch, yaw)
    q = matrix_to_quat(R)
    assert q[0] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-12
    assert np.allclose(quat_to_matrix(q), R, atol=1e-12)


def test_quaternion_of_yaw_is_about_z():
    q = matrix_to_quat(euler_to_matrix(0, 0, 0.5))
    assert np.allclose(q, [np.cos(0.25), 0, 0, np.sin(0.25)])


def test_wrap_angle():
    assert wrap_angle(np.pi) == pytest.approx(np.pi)
    assert wrap_angle(-np.pi) == pytest.approx(np.pi)
    assert wrap_angle(3 * np.pi / 2) == pytest.approx(-np.pi / 2)


def test_bad_input_names_parameter():
    with pytest.raises(ValueError, match="pitch_rad"):
        euler_to_matrix(0, float("nan"), 0)
    with pytest.raises(ValueError, match="R must have shape"):
        matrix_to_euler(np.eye(2))


def test_quaternion_matches_scipy_including_half_turns():
    """matrix_to_quat is Shepperd's method in numpy; it must agree with scipy's from_matrix (w ≥ 0), also for
    rotations by π about each axis, where the trace branch is not the one used."""
    from scipy.spatial.transform import Rotation

    R = Rotation.random(500, random_state=3).as_matrix()
    R = np.concatenate([R, np.eye(3)[None], np.diag([1.0, -1.0, -1.0])[None], np.diag([-1.0, 1.0, -1.0])[None],
                        np.diag([-1.0, -1.0, 1.0])[None]])
    q = Rotation.from_matrix(R).as_quat()
    q = np.concatenate([q[:, 3:], q[:, :3]], axis=1)
    q *= np.where(q[:, :1] < 0, -1.0, 1.0)
    assert np.allclose(matrix_to_quat(R), q, rtol=0, atol=1e-14)
    assert matrix_to_quat(R[:6].reshape(2, 3, 3, 3)).shape == (2, 3, 4)
