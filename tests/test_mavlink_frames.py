"""hw_docs/frames.md §10: anchor ↔ LOCAL_FRD, body ↔ BODY_FRD, the anchor heading, the 21-element covariance."""
import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mifly.core.frames import euler_to_matrix, quat_to_matrix
from mifly.field.mavlink.fc_frames import (COVARIANCE_21_INDEX, FRD_FROM_RFU, anchor_to_local_frd, attitude_from_fc,
                                  body_frd_to_body, body_to_body_frd, covariance_6x6_from_21,
                                  fc_attitude_from_anchor, local_frd_to_anchor, ned_from_local_frd,
                                  pose_covariance_21, quality_from_covariance, quat_local_frd_from_body_frd)

DEG = math.pi / 180


def test_permutation_is_a_proper_rotation_and_its_own_inverse():
    assert np.linalg.det(FRD_FROM_RFU) == pytest.approx(1.0)
    np.testing.assert_array_equal(FRD_FROM_RFU @ FRD_FROM_RFU, np.eye(3))


def test_axis_mapping_as_issue_states():
    # LOCAL_FRD x = anchor +y, y = anchor +x, z = anchor −z; BODY_FRD likewise from the body frame.
    np.testing.assert_array_equal(anchor_to_local_frd([0, 1, 0]), [1, 0, 0])
    np.testing.assert_array_equal(anchor_to_local_frd([1, 0, 0]), [0, 1, 0])
    np.testing.assert_array_equal(anchor_to_local_frd([0, 0, 1]), [0, 0, -1])
    np.testing.assert_array_equal(body_to_body_frd([0, 1, 0]), [1, 0, 0])   # forward
    np.testing.assert_array_equal(body_to_body_frd([1, 0, 0]), [0, 1, 0])   # right
    np.testing.assert_array_equal(body_to_body_frd([0, 0, 1]), [0, 0, -1])  # up → −down


# Worked example of hw_docs/frames.md §10.
HEADING_DEG = 90.0                      # the anchor's +y axis (into its face) points east
P_ANCHOR = np.array([0.5, -2.0, 0.3])   # 0.5 m right of, 2 m in front of, 0.3 m above the anchor
YAW_DEG = 10.0                          # nose 10° left of "facing the anchor"
Q_FC = np.array([math.cos(40 * DEG), 0.0, 0.0, math.sin(40 * DEG)])  # FC: yaw 80° (body FRD → NED)


def test_worked_example_position():
    np.testing.assert_allclose(anchor_to_local_frd(P_ANCHOR), [-2.0, 0.5, -0.3])
    # In NED the drone is 0.5 m south, 2 m west and 0.3 m above the anchor.
    np.testing.assert_allclose(ned_from_local_frd(HEADING_DEG) @ anchor_to_local_frd(P_ANCHOR),
                               [-0.5, -2.0, -0.3], atol=1e-12)


def test_worked_example_attitude():
    R = attitude_from_fc(Q_FC, HEADING_DEG)
    np.testing.assert_allclose(R, euler_to_matrix(0.0, 0.0, YAW_DEG * DEG), atol=1e-12)
    q = quat_local_frd_from_body_frd(R)
    np.testing.assert_allclose(q, [math.cos(5 * DEG), 0.0, 0.0, -math.sin(5 * DEG)], atol=1e-12)
    np.testing.assert_allclose(q, [0.9961947, 0.0, 0.0, -0.0871557], atol=1e-7)
    np.testing.assert_allclose(fc_attitude_from_anchor(R, HEADING_DEG), Q_FC, atol=1e-12)


def test_facing_the_anchor_means_fc_yaw_equals_heading():
    for h in (0.0, 35.0, -120.0, 270.0):
        q = fc_attitude_from_anchor(np.eye(3), h)
        R_ned = quat_to_matrix(q)
        fwd = R_ned @ [1, 0, 0]
        assert math.degrees(math.atan2(fwd[1], fwd[0])) % 360 == pytest.approx(h % 360)


def test_nose_up_and_right_wing_down_keep_their_signs():
    # Nose up (pitch > 0, frames.md §4) is positive pitch in FRD; right wing down is positive roll.
    R = euler_to_matrix(0.0, 5 * DEG, 0.0)
    R_frd = quat_to_matrix(quat_local_frd_from_body_frd(R))
    assert (R_frd @ [1, 0, 0])[2] < 0  # forward axis points up = negative down
    R = euler_to_matrix(5 * DEG, 0.0, 0.0)
    R_frd = quat_to_matrix(quat_local_frd_from_body_frd(R))
    assert (R_frd @ [0, 1, 0])[2] > 0  # right wing goes down


unit_quats = st.lists(st.floats(-1, 1, allow_nan=False), min_size=4, max_size=4).filter(
    lambda v: np.linalg.norm(v) > 0.1).map(lambda v: np.asarray(v) / np.linalg.norm(v))
headings = st.floats(-359.0, 359.0, allow_nan=False)


@settings(max_examples=200)
@given(unit_quats, headings)
def test_fc_attitude_round_trip(q, h):
    R = quat_to_matrix(q)
    back = attitude_from_fc(fc_attitude_from_anchor(R, h), h)
    np.testing.assert_allclose(back, R, atol=1e-9)


@settings(max_examples=200)
@given(unit_quats, st.lists(st.floats(-10, 10, allow_nan=False), min_size=3, max_size=3))
def test_vectors_map_consistently_with_the_attitude(q, v):
    R = quat_to_matrix(q)
    v = np.asarray(v)
    R_frd = quat_to_matrix(quat_local_frd_from_body_frd(R))
    # A body vector mapped to BODY_FRD then rotated by the ODOMETRY quaternion = the anchor-frame vector in LOCAL_FRD.
    np.testing.assert_allclose(R_frd @ body_to_body_frd(v), anchor_to_local_frd(R @ v), atol=1e-9)
    np.testing.assert_allclose(local_frd_to_anchor(anchor_to_local_frd(v)), v)
    np.testing.assert_allclose(body_frd_to_body(body_to_body_frd(v)), v)


def test_heading_only_rotates_about_the_vertical():
    R = euler_to_matrix(2 * DEG, -3 * DEG, 12 * DEG)
    for h in (0.0, 90.0, 200.0):
        R_ned = quat_to_matrix(fc_attitude_from_anchor(R, h))
        # The down axis is untouched by the heading: the body's "down" component is the same.
        np.testing.assert_allclose(R_ned[2], (FRD_FROM_RFU @ R @ FRD_FROM_RFU)[2], atol=1e-12)


def test_covariance_index_order_is_mavlink_row_major_upper_triangle():
    assert [COVARIANCE_21_INDEX[0, j] for j in range(6)] == [0, 1, 2, 3, 4, 5]
    assert [COVARIANCE_21_INDEX[1, j] for j in range(1, 6)] == [6, 7, 8, 9, 10]
    assert (COVARIANCE_21_INDEX[2, 2], COVARIANCE_21_INDEX[3, 3], COVARIANCE_21_INDEX[4, 4],
            COVARIANCE_21_INDEX[5, 5]) == (11, 15, 18, 20)  # PX4 reads variances at 0, 6, 11, 15, 18, 20


def test_covariance_worked_example():
    # anchor frame: σx = 1 cm, σy = 2 cm, σz = 3 cm; cov(x, y) = 5e-5, cov(y, z) = 2e-5
    C = np.array([[1e-4, 5e-5, 0.0], [5e-5, 4e-4, 2e-5], [0.0, 2e-5, 9e-4]])
    c = pose_covariance_21(C)
    assert c[0] == pytest.approx(4e-4)   # LOCAL x = anchor y
    assert c[6] == pytest.approx(1e-4)   # LOCAL y = anchor x
    assert c[11] == pytest.approx(9e-4)  # LOCAL z = −anchor z
    assert c[1] == pytest.approx(5e-5)   # (x, y) ↔ (anchor y, anchor x)
    assert c[2] == pytest.approx(-2e-5)  # (x, z) ↔ (anchor y, −anchor z)
    assert c[7] == pytest.approx(0.0)
    rot = [3, 4, 5, 8, 9, 10, 12, 13, 14, 15, 16, 17, 18, 19, 20]
    assert np.all(np.isnan(c[rot]))      # rotation unknown
    c = pose_covariance_21(C, np.diag([1e-4, 4e-4, 9e-4]))
    assert (c[15], c[18], c[20]) == pytest.approx((4e-4, 1e-4, 9e-4))
    assert np.all(c[[3, 4, 5, 8, 9, 10, 12, 13, 14]] == 0.0)
    assert np.all(np.isnan(pose_covariance_21(None)))
    assert quality_from_covariance(C) == 76      # σ_max = 3.0 cm


@settings(max_examples=100)
@given(st.lists(st.floats(-1, 1, allow_nan=False), min_size=36, max_size=36))
def test_covariance_21_round_trip(values):
    A = np.asarray(values).reshape(6, 6)
    S = A @ A.T + 1e-6 * np.eye(6)
    T = np.zeros((6, 6))
    T[:3, :3] = T[3:, 3:] = FRD_FROM_RFU
    c = pose_covariance_21(S[:3, :3], S[3:, 3:], S[:3, 3:])
    np.testing.assert_allclose(covariance_6x6_from_21(c), T @ S @ T.T, atol=1e-12)


def test_quality():
    assert quality_from_covariance(np.eye(3) * 0.005 ** 2) == 100
    assert quality_from_covariance(np.eye(3) * 0.01 ** 2) == 100
    assert quality_from_covariance(np.diag([1e-6, 0.1 ** 2, 1e-6])) == 50
    assert quality_from_covariance(np.eye(3)) == 1
    assert quality_from_covariance(np.eye(3) * 100.0) == 1
    assert quality_from_covariance(None) == 0
    assert quality_from_covariance(np.full((3, 3), np.nan)) == 0


def test_bad_input_names_the_parameter():
    with pytest.raises(ValueError, match="p_anchor"):
        anchor_to_local_frd([np.nan, 0, 0])
    with pytest.raises(ValueError, match="q_ned_frd"):
        attitude_from_fc([2.0, 0, 0, 0], 0.0)
    with pytest.raises(ValueError, match="heading_deg"):
        attitude_from_fc([1.0, 0, 0, 0], np.nan)
    with pytest.raises(ValueError, match="R_df_a"):
        quat_local_frd_from_body_frd(np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(ValueError, match="position_cov_m2"):
        pose_covariance_21(np.array([[1.0, 2.0, 0], [0, 1.0, 0], [0, 0, 1.0]]))
