"""The live loop never waits for the autopilot: attitude past the newest sample is propagated with its body rate
(mifly.field.attitude), its error enters the covariance, and ATTITUDE (Euler) works where the quaternion is not sent."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from mifly.core.fix import NoFix
from mifly.core.frames import euler_to_matrix
from mifly.field.attitude import (AttitudeHistory, attitude_sample, inflate_position_covariance, propagate_attitude,
                                  propagation_sigma_rad)
from mifly.field.pipeline import _quat_from_euler_ned

finite = st.floats(-3.0, 3.0, allow_nan=False)


@settings(max_examples=60, deadline=None)
@given(st.tuples(finite, st.floats(-1.2, 1.2), finite), st.tuples(finite, finite, finite),
       st.floats(0.001, 0.2))
def test_propagation_is_the_constant_rate_rotation(rpy, w, span):
    """R(t_N + τ) = R_N · exp([ω]× τ) at every appended sample, to rounding."""
    t = np.array([0.0, 0.01])
    rpy0 = np.array([rpy, rpy])
    tt, rr = propagate_attitude(t, rpy0, w, 0.01 + span)
    assert tt[-1] == pytest.approx(0.01 + span) and np.all(np.diff(tt) > 0) and np.all(np.diff(tt[1:]) <= 0.005 + 1e-12)
    R0 = euler_to_matrix(*rpy)
    for tk, rk in zip(tt[2:], rr[2:]):
        want = R0 @ Rotation.from_rotvec(np.asarray(w) * (tk - 0.01)).as_matrix()
        assert np.allclose(euler_to_matrix(*rk), want, atol=1e-9)


def test_propagation_refuses_bad_input():
    with pytest.raises(ValueError, match="until_s"):
        propagate_attitude(np.array([0.0, 1.0]), np.zeros((2, 3)), [0, 0, 0], 0.5)
    with pytest.raises(ValueError, match="rate_rad_s"):
        propagate_attitude(np.array([0.0, 1.0]), np.zeros((2, 3)), [0, np.nan, 0], 1.5)


def _history(rate=(0.0, 0.0, 0.5), n=20, dt=0.01, horizon=0.1):
    h = AttitudeHistory(horizon_s=horizon, max_gap_s=0.25)
    for i in range(n):
        R = Rotation.from_rotvec(np.asarray(rate) * i * dt).as_matrix()
        h.add(i * dt, attitude_sample(R), i, rate)
    return h


def test_a_fix_past_the_newest_sample_is_propagated_not_waited_for():
    h = _history()
    t_newest = 0.19
    win = h.window(t_newest + 0.03)
    assert not isinstance(win, NoFix)
    assert win.propagated_s == pytest.approx(0.03) and win.last == 19 and win.until_s == pytest.approx(0.24)
    R = win.imu.rotation_at(np.array([t_newest + 0.03]))[0]
    assert np.allclose(R, Rotation.from_rotvec([0, 0, 0.5 * 0.22]).as_matrix(), atol=1e-9)


def test_beyond_the_horizon_or_without_rates_is_a_nofix_that_says_so():
    h = _history(horizon=0.1)
    nf = h.window(0.19 + 0.15)
    assert isinstance(nf, NoFix) and "horizon" in nf.reason and "0.150" in nf.reason
    h = AttitudeHistory(horizon_s=0.1)
    h.add(0.0, [0, 0, 0], 0)
    h.add(0.01, [0, 0, 0], 1)
    nf = h.window(0.02)
    assert isinstance(nf, NoFix) and "no body rate" in nf.reason
    h = AttitudeHistory()  # no horizon: the old rule
    h.add(0.0, [0, 0, 0], 0, [0, 0, 0])
    h.add(0.01, [0, 0, 0], 1, [0, 0, 0])
    assert "none yet" in h.window(0.02).reason


def test_a_bracketed_fix_is_not_propagated():
    h = _history()
    win = h.window(0.105)
    assert win.propagated_s == 0.0 and win.until_s is None and win.imu.t_s[-1] <= 0.19


def test_the_propagation_error_enters_the_covariance():
    assert propagation_sigma_rad(0.0, 0.02, 5.0) == 0.0
    assert propagation_sigma_rad(0.02, 0.02, 5.0) == pytest.approx(0.02 * 0.02 + 0.5 * 5.0 * 0.02 ** 2)
    p = np.array([0.3, -2.0, 0.5])
    cov = np.diag([1e-4, 2e-4, 3e-4])
    out = inflate_position_covariance(cov, p, 0.01)
    assert np.allclose(out - cov, 1e-4 * (p @ p * np.eye(3) - np.outer(p, p)))
    assert np.allclose((out - cov) @ p, 0.0)  # no extra error along the line of sight: the range is measured
    assert np.all(np.linalg.eigvalsh(out) > 0)


@settings(max_examples=60, deadline=None)
@given(st.floats(-3.1, 3.1), st.floats(-1.5, 1.5), st.floats(-3.1, 3.1))
def test_attitude_euler_is_the_same_quaternion(roll, pitch, yaw):
    """MAVLink ATTITUDE (yaw–pitch–roll, body FRD → NED) gives the quaternion ATTITUDE_QUATERNION would carry."""
    q = np.array(_quat_from_euler_ned(roll, pitch, yaw))
    want = Rotation.from_euler("ZYX", [yaw, pitch, roll]).as_quat()  # x, y, z, w
    want = np.array([want[3], *want[:3]])
    assert math.isclose(abs(float(q @ want)), 1.0, abs_tol=1e-12)


def test_attitude_euler_refuses_nan():
    with pytest.raises(ValueError):
        _quat_from_euler_ned(0.0, math.nan, 0.0)
