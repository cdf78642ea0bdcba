"""The ODOMETRY velocity (mifly.field.velocity): the line fit, its covariance, and the run-of-poses rules."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mifly.field.velocity import VelocityConfig, VelocityTrack, fit_velocity

finite = st.floats(-5.0, 5.0, allow_nan=False)


@settings(max_examples=60, deadline=None)
@given(v=st.tuples(finite, finite, finite), p0=st.tuples(finite, finite, finite),
       n=st.integers(2, 30), dt=st.floats(1e-3, 0.05), seed=st.integers(0, 2**16))
def test_a_noise_free_line_gives_its_velocity(v, p0, n, dt, seed):
    rng = np.random.default_rng(seed)
    t = 100.0 + np.cumsum(rng.uniform(0.5, 1.5, n) * dt)
    p = np.asarray(p0) + (t - t[0])[:, None] * np.asarray(v)
    est, cov = fit_velocity(t, p, np.tile(np.eye(3) * 1e-4, (n, 1, 1)), accel_m_s2=0.0)
    np.testing.assert_allclose(est, v, atol=1e-6 * (1 + np.abs(v).max()) / dt)
    assert np.allclose(cov, cov.T) and (np.linalg.eigvalsh(cov) > 0).all()


def test_the_covariance_is_the_spread_of_the_estimate():
    """Monte Carlo: fixes with correlated, unequal noise; the stated covariance matches the estimates' spread."""
    rng = np.random.default_rng(7)
    n = 18
    t = np.arange(n) * 0.011
    A = np.array([[0.02, 0.005, 0.0], [0.0, 0.01, 0.003], [0.0, 0.0, 0.03]])
    covs = np.stack([(1 + 0.5 * (i % 3)) * A @ A.T for i in range(n)])
    L = np.linalg.cholesky(covs)
    ests = []
    for _ in range(4000):
        p = np.einsum("nij,nj->ni", L, rng.standard_normal((n, 3))) + t[:, None] * np.array([0.3, -0.2, 0.1])
        ests.append(fit_velocity(t, p, covs, 0.0)[0])
    ests = np.array(ests)
    _, cov = fit_velocity(t, np.zeros((n, 3)), covs, 0.0)
    assert (np.abs(ests.mean(axis=0) - [0.3, -0.2, 0.1]) < 4 * np.sqrt(np.diag(cov) / 4000)).all()
    np.testing.assert_allclose(np.cov(ests.T), cov, rtol=0.1, atol=0.05 * np.abs(cov).max())


def test_the_unmodelled_acceleration_is_in_the_covariance():
    """Under constant acceleration the slope is the velocity at the window's mean instant: the error at the newest
    fix is a·(t_n − t̄), and the stated covariance covers it."""
    t = np.arange(19) * 0.011
    a = np.array([1.0, 0.0, 0.0])
    p = 0.5 * t[:, None] ** 2 * a
    covs = np.tile(np.eye(3) * 1e-8, (19, 1, 1))
    v, cov = fit_velocity(t, p, covs, accel_m_s2=1.0)
    true_v = a * t[-1]
    lag = t[-1] - t.mean()
    np.testing.assert_allclose(v, a * t.mean(), atol=1e-9)
    assert abs(v[0] - true_v[0]) == pytest.approx(lag, rel=1e-9)
    assert np.sqrt(cov[0, 0]) >= abs(v[0] - true_v[0])
    _, cov0 = fit_velocity(t, p, covs, accel_m_s2=0.0)
    assert np.sqrt(cov0[0, 0]) < 0.01 * abs(v[0] - true_v[0])  # without it the error would be ~100 σ


@pytest.mark.parametrize("kw, name", [
    (dict(t_s=np.zeros((3, 1))), "t_s"), (dict(t_s=np.array([1.0])), "t_s"),
    (dict(position_m=np.zeros((4, 2))), "position_m"), (dict(covariance_m2=np.zeros((4, 3))), "covariance_m2"),
    (dict(position_m=np.full((4, 3), np.nan)), "position_m"), (dict(accel_m_s2=float("nan")), "accel_m_s2"),
    (dict(t_s=np.ones(4)), "t_s"),
])
def test_bad_input_names_the_parameter(kw, name):
    args = dict(t_s=np.arange(4.0), position_m=np.zeros((4, 3)), covariance_m2=np.tile(np.eye(3), (4, 1, 1)),
                accel_m_s2=1.0)
    args.update(kw)
    with pytest.raises(ValueError, match=name):
        fit_velocity(**args)


def _feed(track, t, v=(0.5, 0.0, 0.0), restart_at=()):
    out = []
    for i, ti in enumerate(t):
        out.append(track.update(ti, np.asarray(v) * ti, np.eye(3) * 1e-4, restart=i in restart_at))
    return out


def test_track_needs_enough_fixes_and_restarts_at_a_discontinuity():
    track = VelocityTrack(VelocityConfig(window_s=0.2, min_fixes=5))
    t = np.arange(60) * 0.011
    out = _feed(track, t, restart_at={30})
    first = [i for i, r in enumerate(out) if r is not None]
    # at 11 ms, five fixes are there after 44 ms but they span less than half the window until the 11th
    assert first[0] == 10 and all(out[i] is None for i in range(30, 40)) and out[40] is not None
    for r in (x for x in out if x is not None):
        np.testing.assert_allclose(r[0], [0.5, 0, 0], atol=1e-9)
    assert track.estimates == sum(r is not None for r in out)


def test_track_forgets_when_time_goes_backwards_and_drops_outliers():
    track = VelocityTrack(VelocityConfig(window_s=0.2, min_fixes=5, max_speed_m_s=2.0))
    t = np.arange(30) * 0.011
    assert _feed(track, t)[-1] is not None
    assert track.update(0.0, np.zeros(3), np.eye(3) * 1e-4) is None  # time went back: a new run
    fast = VelocityTrack(VelocityConfig(window_s=0.2, min_fixes=5, max_speed_m_s=2.0))
    out = _feed(fast, t, v=(3.0, 0.0, 0.0))
    assert all(r is None for r in out) and fast.outliers > 0


@pytest.mark.parametrize("kw, name", [(dict(window_s=0.0), "window_s"), (dict(min_fixes=2), "min_fixes"),
                                      (dict(accel_m_s2=float("inf")), "accel_m_s2"),
                                      (dict(max_speed_m_s=True), "max_speed_m_s")])
def test_config_refuses_bad_values(kw, name):
    with pytest.raises(ValueError, match=name):
        VelocityConfig(**kw)
