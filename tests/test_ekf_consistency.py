"""The consistency monitor (mifly.core.ekf.consistency): windowed NIS against its chi-square bounds, NEES against the
truth, the filter's tracks carrying the verdicts, and the offline fallback to single-shot fixes.

The synthetic system: a 2D constant-velocity target (white-acceleration process noise) with its position measured
every 20 ms, filtered by a linear Kalman filter whose model is exactly the simulation's ("tuned") or whose
measurement variance is 5× (or 25×) too small or too large, or whose process noise is too small. Many seeded runs at
once (the covariance recursion does not depend on the data, so every run shares P, S and K); each update gives the
monitor its NIS and its whitened innovation.
"""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from mifly.core.ekf import CONSISTENCY_STATES, ConsistencyMonitor, FilterConfig, ImuRadarFilter
from mifly.core.ekf.consistency import (consistency_verdict, effective_sample_count, mean_chi2_bounds, nees,
                                        nees_verdict)
from mifly.core.ekf.smoother import smooth_track
from mifly.core.fix import NoFix, PoseFix, RadarObservation
from mifly.core.frames import matrix_to_euler, matrix_to_quat
from mifly.offline.smoothing import consistency_summary, track_rows
from mifly.sim.imu import InertialModel, simulate_inertial
from test_ekf import _measure, simulated_world

DT = 0.02
SIGMA_Z = 0.05  # m, the true measurement noise
ACCEL = 0.5  # m/s², white acceleration
WINDOW, PROBABILITY, MIN_SAMPLES = 100, 0.99, 20


def linear_runs(runs: int, steps: int, seed: int, variance_factor: float = 1.0, noise_change=None,
                process_factor: float = 1.0, bias_test: bool = True):
    """``runs`` seeded runs of the linear system: per step the monitor verdicts (runs, steps) as state names, the
    position errors (runs, steps, 2) and their covariance (steps, 2, 2). The filter assumes the measurement variance
    ``variance_factor × SIGMA_Z²`` and the process noise ``process_factor × Q``; ``noise_change = (step, factor)``
    multiplies the true measurement variance from that step; ``bias_test`` False gives the monitor the NIS alone."""
    rng = np.random.default_rng(seed)
    F = np.eye(4)
    F[0, 2] = F[1, 3] = DT
    G = np.array([[0.5 * DT * DT, 0.0], [0.0, 0.5 * DT * DT], [DT, 0.0], [0.0, DT]])
    Q = G @ G.T * ACCEL ** 2
    H = np.hstack([np.eye(2), np.zeros((2, 2))])
    R_filter = np.eye(2) * SIGMA_Z ** 2 * variance_factor
    P = np.diag([0.1, 0.1, 0.1, 0.1])
    x_hat = np.zeros((runs, 4))
    x = rng.multivariate_normal(np.zeros(4), P, size=runs)
    monitors = [ConsistencyMonitor(WINDOW, PROBABILITY, MIN_SAMPLES) for _ in range(runs)]
    states = np.empty((runs, steps), dtype=object)
    errors = np.empty((runs, steps, 2))
    covs = np.empty((steps, 2, 2))
    for k in range(steps):
        x = x @ F.T + (ACCEL * rng.standard_normal((runs, 2))) @ G.T
        x_hat = x_hat @ F.T
        P = F @ P @ F.T + Q * process_factor
        var = SIGMA_Z ** 2 * (noise_change[1] if noise_change is not None and k >= noise_change[0] else 1.0)
        z = x[:, :2] + math.sqrt(var) * rng.standard_normal((runs, 2))
        y = z - x_hat[:, :2]
        S = H @ P @ H.T + R_filter
        w = np.linalg.solve(np.linalg.cholesky(S), y.T).T  # whitened innovations, (runs, 2)
        q = np.einsum("ni,ni->n", w, w)
        for i, m in enumerate(monitors):
            states[i, k] = m.add(float(q[i]), 2, whitened=w[i] if bias_test else None, channel="xy").state
        K = P @ H.T @ np.linalg.inv(S)
        x_hat = x_hat + y @ K.T
        P = (np.eye(4) - K @ H) @ P
        errors[:, k] = x_hat[:, :2] - x[:, :2]
        covs[k] = P[:2, :2]
    return states, errors, covs


def test_bounds_are_the_chi_square_quantiles_of_the_window_dof():
    lo, hi = mean_chi2_bounds(2, 0.95)  # χ²₂: 0.0506 and 7.378 at 2.5 % and 97.5 %
    assert lo == pytest.approx(0.050636 / 2, rel=1e-4) and hi == pytest.approx(7.377759 / 2, rel=1e-6)
    lo, hi = mean_chi2_bounds(300, 0.99)  # ≈ 1 ± 2.576 √(2/300) = 0.790 / 1.210, skewed to the right
    half = 2.576 * math.sqrt(2 / 300)
    assert lo == pytest.approx(1 - half, abs=0.015) and hi == pytest.approx(1 + half, abs=0.015)
    assert hi - 1 > 1 - lo
    with pytest.raises(ValueError, match="probability"):
        mean_chi2_bounds(10, 1.0)
    with pytest.raises(ValueError, match="dof_total"):
        mean_chi2_bounds(0, 0.9)


def test_a_correctly_tuned_filter_is_consistent():
    """The tuned filter is "consistent" at ≥ 97 % of its updates on average (the NIS bounds' 99 % and the bias
    test's 99.5 %) and in every run at ≥ 85 % (a run's windows overlap, so its share scatters); never "unknown" once
    the window holds 20."""
    states, errors, covs = linear_runs(20, 1000, seed=1)
    share = np.mean(states[:, MIN_SAMPLES - 1:] == "consistent", axis=1)
    assert np.mean(share) >= 0.97 and share.min() >= 0.85, share
    assert np.all(states[:, :MIN_SAMPLES - 1] == "unknown") and not np.any(states[:, MIN_SAMPLES - 1:] == "unknown")
    # NEES against the truth: the 20 runs at one instant are independent samples
    v = nees_verdict(errors[:, -1], np.broadcast_to(covs[-1], (20, 2, 2)), effective_samples=20)
    assert v.state == "consistent" and v.statistic == "NEES"
    # one run's NEES series, correlated in time: bounds from its effective sample count
    verdicts = [nees_verdict(errors[i, 100:], covs[100:]).state for i in range(20)]
    assert verdicts.count("consistent") >= 18, verdicts


@pytest.mark.parametrize("variance_factor", [1 / 5, 1 / 25])
def test_measurement_noise_five_times_too_small_is_flagged_overconfident_within_20_updates(variance_factor):
    """Measurement variance 5× (σ √5×) or 25× (σ 5×) too small: "overconfident" at the monitor's first verdict —
    the 20th update (``min_samples``) — in every run, and it stays so; the NEES agrees."""
    states, errors, covs = linear_runs(20, 400, seed=2, variance_factor=variance_factor)
    assert np.all(states[:, MIN_SAMPLES - 1] == "overconfident")
    assert np.mean(states[:, MIN_SAMPLES - 1:] == "overconfident") > 0.99
    assert all(nees_verdict(errors[i, 100:], covs[100:]).state == "overconfident" for i in range(20))


def test_a_noise_increase_mid_flight_is_flagged_within_25_updates():
    """The true measurement variance rises 5× at update 1000 (a degraded sensor): every run is flagged within 25
    updates of the change (a quarter of the window; half of them within 10)."""
    change = 1000
    states, _, _ = linear_runs(20, change + 60, seed=3, noise_change=(change, 5.0))
    after = states[:, change:] == "overconfident"
    first = np.argmax(after, axis=1)
    assert after.any(axis=1).all() and first.max() <= 25 and np.median(first) <= 10, first
    assert np.all(after[:, 30:])  # and it stays flagged


def test_process_noise_too_small_is_flagged_even_where_a_measurement_margin_hides_it_from_the_nis():
    """The filter's process noise 10× too small (an IMU noisier than configured) and its measurement variance 2×
    too large (a conservative margin): the NIS alone calls it underconfident (H P Hᵀ is 5 % of S: the state's part
    barely shows); the innovation-bias test sees the errors it keeps and flags 30–60 % of the windows overconfident.
    The NEES agrees that the covariance is too small."""
    kw = dict(runs=20, steps=1000, seed=7, variance_factor=2.0, process_factor=0.1)
    nis_only, _, _ = linear_runs(**kw, bias_test=False)
    states, errors, covs = linear_runs(**kw)
    assert np.mean(nis_only[:, MIN_SAMPLES:] == "overconfident") < 0.01
    assert np.mean(nis_only[:, MIN_SAMPLES:] == "underconfident") > 0.9
    assert 0.3 < np.mean(states[:, MIN_SAMPLES:] == "overconfident") < 0.6
    assert sum(nees_verdict(errors[i, 100:], covs[100:]).state == "overconfident" for i in range(20)) >= 15
    m = ConsistencyMonitor(WINDOW, PROBABILITY, MIN_SAMPLES)  # a constant offset of 0.5 σ in one channel
    rng = np.random.default_rng(8)
    for _ in range(100):
        v = m.add(2.0, 2, whitened=[0.5 + rng.standard_normal(), rng.standard_normal()], channel="H")
    assert v.state == "overconfident" and v.bias_dof == 2 and v.bias_statistic > v.bias_bound
    assert v.reason.startswith("overconfident: innovation bias") and "persistent error" in v.reason


def test_measurement_noise_five_times_too_large_is_underconfident_and_still_trusted():
    states, _, _ = linear_runs(5, 300, seed=4, variance_factor=5.0)
    assert np.mean(states[:, MIN_SAMPLES - 1:] == "underconfident") > 0.99
    m = ConsistencyMonitor(WINDOW, PROBABILITY, MIN_SAMPLES)
    for q in np.random.default_rng(0).chisquare(2, 50) / 5.0:
        v = m.add(float(q), 2)
    assert v.state == "underconfident" and v.trusted and "below" in v.reason


def test_one_wild_rejection_does_not_condemn_a_window_but_a_run_of_them_does():
    """A rejected update counts at its gate value: one outlier of NIS 10⁶ leaves a consistent window consistent,
    ten rejections in 100 make it overconfident, and the reason says how many were gated out."""
    q = np.random.default_rng(5).chisquare(2, 99)
    gate = 18.42  # χ²₂ at 0.9999
    m = ConsistencyMonitor(WINDOW, PROBABILITY, MIN_SAMPLES)
    for x in q:
        m.add(float(x), 2, True, gate)
    v = m.add(1e6, 2, False, gate)
    assert v.state == "consistent" and v.rejected == 1 and v.samples == 100 and v.dof == 200
    for _ in range(9):
        v = m.add(1e6, 2, False, gate)
    assert v.state == "overconfident" and not v.trusted and v.rejected == 10
    assert "10 of them gated out" in v.reason and "fall back to single-shot fixes" in v.reason
    m2 = ConsistencyMonitor(WINDOW, PROBABILITY, MIN_SAMPLES)  # without the clip one outlier would condemn it
    for x in q:
        m2.add(float(x), 2)
    assert m2.add(1e6, 2, False).state == "overconfident"
    m.reset()
    assert len(m) == 0 and m.verdict.state == "unknown" and "needs 20" in m.verdict.reason


def test_bad_inputs_raise_naming_the_parameter():
    m = ConsistencyMonitor()
    for kwargs, name in (({"nis": float("nan"), "dof": 2}, "nis"), ({"nis": -1.0, "dof": 2}, "nis"),
                         ({"nis": 1.0, "dof": 0}, "dof"), ({"nis": 1.0, "dof": 2.0}, "dof"),
                         ({"nis": 1.0, "dof": 2, "accepted": "yes"}, "accepted"),
                         ({"nis": 1.0, "dof": 2, "gate": 0.0}, "gate"),
                         ({"nis": 1.0, "dof": 2, "whitened": [0.0, 1.0, 2.0]}, "whitened"),
                         ({"nis": 1.0, "dof": 2, "whitened": [np.nan]}, "whitened"),
                         ({"nis": 1.0, "dof": 2, "whitened": [0.0], "channel": 3}, "channel")):
        with pytest.raises(ValueError, match=name):
            m.add(**kwargs)
    for kwargs, name in (({"window": 0}, "window"), ({"min_samples": 0}, "min_samples"),
                         ({"window": 10, "min_samples": 11}, "min_samples"), ({"probability": 1.0}, "probability")):
        with pytest.raises(ValueError, match=name):
            ConsistencyMonitor(**kwargs)
    with pytest.raises(ValueError, match="covariances"):
        nees(np.zeros((2, 3)), np.zeros((2, 3, 3)))
    with pytest.raises(ValueError, match="errors"):
        nees(np.full((2, 3), np.nan), np.broadcast_to(np.eye(3), (2, 3, 3)))
    with pytest.raises(ValueError, match="dofs"):
        consistency_verdict([1.0, 2.0], [2, 0])
    with pytest.raises(ValueError, match="values"):
        consistency_verdict([-1.0], 2)
    with pytest.raises(ValueError, match="x"):
        effective_sample_count([1.0])
    for name, value in (("consistency_window", 0), ("consistency_min_updates", 101),
                        ("consistency_probability", 1.0), ("consistency_window", True), ("consistency_bias_test", 1)):
        with pytest.raises(ValueError, match=name):
            FilterConfig(**{name: value})


def test_effective_sample_count_of_white_and_correlated_series():
    rng = np.random.default_rng(6)
    white = rng.standard_normal(4000)
    assert 0.8 * 4000 < effective_sample_count(white) <= 4000
    phi = 0.9  # AR(1): τ = (1 + φ) / (1 − φ) = 19
    ar = np.zeros(20000)
    for k in range(1, ar.size):
        ar[k] = phi * ar[k - 1] + rng.standard_normal()
    assert effective_sample_count(ar) == pytest.approx(20000 / 19, rel=0.3)


# -- the filter carries the monitor ------------------------------------------------------------------------------
def _observations(scenario, traj, seed: int, sigma_r=0.005, sigma_s=0.003, sigma_v=0.02):
    """Both radars' observations with white noise of the given σ (stated as their variances), the range rate a
    finite difference (the model-independent route of tests/test_ekf.py)."""
    rng = np.random.default_rng(seed)
    cal = scenario.true_calibration
    out = []

    for radar, period in (("H", 0.020), ("V", 0.021)):
        stamps = np.arange(0.005, traj.duration_s - 0.01, period)
        t = stamps - scenario.frame_latency_s
        r, s = _measure(traj, cal, radar, t)
        vr = (_measure(traj, cal, radar, t + 1e-4)[0] - _measure(traj, cal, radar, t - 1e-4)[0]) / 2e-4
        for k, stamp in enumerate(stamps):
            rk = r[k] + sigma_r * rng.standard_normal()
            sk = s[k] + sigma_s * rng.standard_normal()
            out.append(RadarObservation(
                radar=radar, t_s=float(stamp), range_m=float(rk), sin_angle=float(sk), angle_rad=float(np.arcsin(sk)),
                snr_db=20.0, snr_post_fft_db=20.0, f_mod_measured_hz=float("nan"), range_rx_m=np.array([rk, rk]),
                radial_velocity_m_s=float(vr[k] + sigma_v * rng.standard_normal()), var_range_m2=sigma_r ** 2,
                var_sin=sigma_s ** 2, var_radial_velocity_m2_s2=sigma_v ** 2))
    return out


@pytest.fixture(scope="module")
def world():
    return simulated_world()


#: the observations' own variances as they are (no margin, no floor): the model the simulation draws from
TUNED = FilterConfig(measurement_variance_scale=1.0, range_sigma_floor_m=1e-6, sin_sigma_floor=1e-6,
                     radial_velocity_sigma_floor_m_s=1e-6)


def _fixes(scenario, traj, t_s):
    """Single-shot stand-ins: the truth plus 3 cm noise at times ``t_s`` (host clock, acquisition instants)."""
    rng = np.random.default_rng(9)
    p, R = traj.pose(np.asarray(t_s) - scenario.frame_latency_s)
    return [PoseFix(t_s=float(t), position_m=p[k] + 0.03 * rng.standard_normal(3), R_df_a=R[k],
                    rpy_rad=np.array(matrix_to_euler(R[k])), quat_wxyz=matrix_to_quat(R[k]), anchor_in_body_m=np.zeros(3),
                    covariance_m2=np.eye(3) * 0.03 ** 2) for k, t in enumerate(t_s)]


def test_the_filter_is_consistent_on_observations_drawn_from_its_model(world):
    scenario, traj, inertial, attitude = world
    shares = []
    for seed in (1, 2, 3):
        track = ImuRadarFilter(scenario.true_calibration, TUNED).run(_observations(scenario, traj, seed),
                                                                     inertial.samples, attitude)
        states = [v.state for v in track.verdicts]
        assert states[:MIN_SAMPLES - 1] == ["unknown"] * (MIN_SAMPLES - 1)
        shares.append(states[MIN_SAMPLES - 1:].count("consistent") / len(states[MIN_SAMPLES - 1:]))
        radar = [u for u in track.updates if u.source in ("H", "V") and u.dof]
        for name in ("range", "sin", "doppler"):  # each row's own normalised innovation is right on average
            assert 0.8 < np.mean([u.row_nis[u.rows.index(name)] for u in radar if name in u.rows]) < 1.25
    assert min(shares) >= 0.85 and np.mean(shares) >= 0.95, shares


def test_an_imu_noisier_than_configured_is_flagged_through_the_innovation_bias(world):
    """The shipped settings (measurement margins, the simulator's quiet IMU) on an IMU whose white noise and bias
    walks are 10× the configured ones: the position NEES is ≈ 13 (a covariance 4× too small) while the NIS, its
    measurement part overstated, stays below 1; the innovation-bias test flags ≥ 30 % of the windows overconfident.
    With the IMU as configured the same settings are never flagged overconfident (they are conservative)."""
    scenario, traj, _, attitude = world
    obs = _observations(scenario, traj, 1)
    m = InertialModel()
    noisy = replace(m, gyro_noise_density=10 * m.gyro_noise_density, accel_noise_density=10 * m.accel_noise_density,
                    gyro_bias_walk=10 * m.gyro_bias_walk, accel_bias_walk=10 * m.accel_bias_walk)
    states = {}
    for name, model in (("as configured", m), ("10x noisier", noisy)):
        inertial = simulate_inertial(scenario, traj, -0.05, traj.duration_s + 0.05, model=model)
        track = ImuRadarFilter(scenario.true_calibration).run(obs, inertial.samples, attitude)
        states[name] = track.verdicts[MIN_SAMPLES - 1:]
    assert not any(v.state == "overconfident" for v in states["as configured"])
    over = [v for v in states["10x noisier"] if v.state == "overconfident"]
    assert len(over) >= 0.3 * len(states["10x noisier"])
    assert sum(v.mean_per_dof <= v.upper for v in over) >= 0.8 * len(over)  # the NIS alone would not say so
    assert all(v.bias_statistic > v.bias_bound for v in over if v.mean_per_dof <= v.upper)


def test_the_filter_with_variances_five_times_too_small_is_flagged_and_the_offline_rows_fall_back(world):
    """Stated variances 5× too small (``measurement_variance_scale`` 0.2): overconfident at the monitor's first
    verdict (20 radar updates after initialization), the track says so row by row, and the offline rows put the
    single-shot fixes in place of the filter's there."""
    scenario, traj, inertial, attitude = world
    obs = _observations(scenario, traj, 1)
    filt = ImuRadarFilter(scenario.true_calibration, replace(TUNED, measurement_variance_scale=0.2))
    track = filt.run(obs, inertial.samples, attitude, keep_smoother_data=True)
    first = next(i for i, v in enumerate(track.verdicts) if v.state != "unknown")
    assert first == MIN_SAMPLES - 1 and track.verdicts[first].state == "overconfident"
    assert all(v.state == "overconfident" for v in track.verdicts[first:])
    late = track.t_s > track.t_s[0] + 1.0
    assert track.valid[late].all() and not track.trusted()[late].any()
    assert np.all(track.consistency[late] == CONSISTENCY_STATES.index("overconfident"))
    assert np.all(track.nis_window[late] > 2.0)
    assert track.consistency_reason(int(np.argmax(late))).startswith("overconfident: mean NIS")
    assert filt.consistency().state == "overconfident" and not filt.trusted()
    assert filt.state().valid and not filt.state().trusted
    sm = smooth_track(track)
    assert np.array_equal(sm.consistency, track.consistency) and not sm.trusted()[late].any()
    off = scenario.true_calibration.imu_time_offset_s
    rows = track_rows(track, off, 50.0, "ekf")  # no fallback given: the filter's rows, flagged
    flagged = [r for r in rows if r["status"] == "fix"]
    assert flagged and all(r["consistency"] == "overconfident" for r in flagged[MIN_SAMPLES:])
    t_fix = np.arange(0.5, 4.5, 0.02)
    fixes = _fixes(scenario, traj, t_fix) + [NoFix(2.0, "pair: anchor direction inconsistent")]
    out = track_rows(track, off, 50.0, "ekf", fallback=lambda: fixes)
    single = [r for r in out if r["method"] == "single"]
    assert len(single) >= 0.9 * len(t_fix)  # every fix within the overconfident span, once
    assert {r["t_s"] for r in single} <= {float(t) for t in t_fix}
    assert all(r["status"] == "fix" and r["consistency"] == "overconfident" and r["cov_xx_m2"] == 0.03 ** 2
               for r in single)
    assert [r["t_s"] for r in out] == sorted(r["t_s"] for r in out)
    summary = consistency_summary(track)
    assert summary["untrusted"] == summary["rows"]["overconfident"] > 0 and summary["worst"].startswith("overconf")


def test_a_trusted_track_keeps_its_rows_and_never_asks_for_the_fallback(world):
    scenario, traj, inertial, attitude = world
    track = ImuRadarFilter(scenario.true_calibration, TUNED).run(_observations(scenario, traj, 2), inertial.samples,
                                                                 attitude)
    assert track.trusted()[track.t_s > track.t_s[0] + 1.0].all()

    def never():
        raise AssertionError("the fallback was asked for")

    off = scenario.true_calibration.imu_time_offset_s
    rows = track_rows(track, off, 50.0, "ekf", fallback=never)
    assert repr(rows) == repr(track_rows(track, off, 50.0, "ekf"))  # (NaN nis_window before the first update)
    assert all(r["method"] == "ekf" and r["consistency"] in CONSISTENCY_STATES for r in rows)
    with pytest.raises(ValueError, match="fallback"):
        bad = replace(track, consistency=np.full_like(track.consistency, CONSISTENCY_STATES.index("overconfident")))
        track_rows(bad, off, 50.0, "ekf", fallback="fixes.csv")
