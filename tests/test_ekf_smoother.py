"""The RTS smoother (mifly.core.ekf.smoother), the per-observation Doppler variance and the IMU noise settings."""
import math
import sys
from pathlib import Path

import numpy as np
import pytest

from mifly.core.ekf import FilterConfig, ImuRadarFilter, doppler_velocity_crb, doppler_velocity_variance, \
    imu_noise_config, with_doppler_variance
from mifly.core.ekf.smoother import error_state_difference, error_state_retract, pack_nominal, rts_smooth, \
    smooth_track
from radar_hal.config import ChirpConfig

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))


def _linear_problem(seed=3, K=40):
    """A constant-velocity 2-state model with position measurements: the KF forward pass by hand."""
    rng = np.random.default_rng(seed)
    dt, q, r = 0.1, 0.05, 0.2
    F = np.array([[1.0, dt], [0.0, 1.0]])
    Q = q * np.array([[dt ** 3 / 3, dt ** 2 / 2], [dt ** 2 / 2, dt]])
    H = np.array([[1.0, 0.0]])
    x0, P0 = np.array([0.0, 1.0]), np.diag([0.5, 0.3])
    x = rng.multivariate_normal(x0, P0)
    z = []
    for k in range(K):
        if k:
            x = F @ x + rng.multivariate_normal(np.zeros(2), Q)
        z.append(H @ x + r * rng.standard_normal(1))
    xp, Pp, xu, Pu, Fs = [], [], [], [], []
    m, P = x0.copy(), P0.copy()
    for k in range(K):
        if k:
            m, P = F @ m, F @ P @ F.T + Q
        xp.append(m.copy()), Pp.append(P.copy()), Fs.append(F if k else np.eye(2))
        S = H @ P @ H.T + r * r
        Kg = P @ H.T / S
        m = m + (Kg * (z[k] - H @ m)).ravel()
        P = (np.eye(2) - Kg @ H) @ P
        xu.append(m.copy()), Pu.append(P.copy())
    batch = dict(F=F, Q=Q, H=H, r=r, x0=x0, P0=P0, z=np.array(z).ravel())
    return tuple(map(np.array, (xu, Pu, xp, Pp, Fs))), batch


def _batch_posterior(b, K):
    """The Gaussian posterior of all K states given all measurements (information form): what RTS must equal."""
    n = 2
    A = np.zeros((K * n, K * n))
    y = np.zeros(K * n)
    P0i, Qi = np.linalg.inv(b["P0"]), np.linalg.inv(b["Q"])
    A[:n, :n] += P0i
    y[:n] += P0i @ b["x0"]
    for k in range(K):
        s = slice(k * n, k * n + n)
        A[s, s] += b["H"].T @ b["H"] / b["r"] ** 2
        y[s] += b["H"].ravel() * b["z"][k] / b["r"] ** 2
        if k:
            sp = slice((k - 1) * n, k * n)
            M = np.hstack([-b["F"], np.eye(n)])  # x_k − F x_{k−1} ~ N(0, Q)
            blk = M.T @ Qi @ M
            idx = np.r_[sp, s]
            A[np.ix_(idx, idx)] += blk
    cov = np.linalg.inv(A)
    return (cov @ y).reshape(K, n), np.array([cov[k * n:k * n + n, k * n:k * n + n] for k in range(K)])


def test_rts_equals_the_batch_posterior_on_a_linear_gaussian_problem():
    (xu, Pu, xp, Pp, F), b = _linear_problem()
    xs, Ps = rts_smooth(xu, Pu, xp, Pp, F)
    mean, cov = _batch_posterior(b, len(xu))
    assert np.allclose(xs, mean, atol=1e-9) and np.allclose(Ps, cov, atol=1e-10)
    assert np.allclose(xs[-1], xu[-1]) and np.all(np.trace(Ps, axis1=1, axis2=2) <= np.trace(Pu, axis1=1, axis2=2)
                                                  + 1e-12)


def test_segments_are_smoothed_separately():
    (xu, Pu, xp, Pp, F), _ = _linear_problem(K=30)
    seg = np.zeros(30, dtype=bool)
    seg[[0, 12]] = True
    xs, Ps = rts_smooth(xu, Pu, xp, Pp, F, seg)
    first, _ = rts_smooth(xu[:12], Pu[:12], xp[:12], Pp[:12], F[:12])
    assert np.allclose(xs[:12], first) and np.allclose(xs[11], xu[11])
    with pytest.raises(ValueError, match="segment_start"):
        rts_smooth(xu, Pu, xp, Pp, F, seg[:5])


def test_error_state_difference_and_retract_are_inverse():
    rng = np.random.default_rng(1)
    from scipy.spatial.transform import Rotation
    x = pack_nominal(rng.normal(size=3), rng.normal(size=3), Rotation.random(random_state=2).as_matrix(),
                     rng.normal(size=3), rng.normal(size=3), rng.normal(size=3))
    d = 0.1 * rng.normal(size=18)
    assert np.allclose(error_state_difference(error_state_retract(x, d), x), d, atol=1e-12)


def test_doppler_variance_formula_and_attachment():
    cfg = ChirpConfig()
    M, R, T, f0 = cfg.chirps_per_frame, cfg.num_rx, cfg.chirp_period_s, cfg.center_hz
    eta = 10 ** 2.0
    k = 299792458.0 / f0 / (8 * math.pi * T)
    want = k * k * (2 / eta / (R * (M - 1) ** 2) + (2 / eta) ** 2 / (2 * R * (M - 1)))
    assert doppler_velocity_variance(20.0, M, R, T, f0) == pytest.approx(want)
    # high SNR: pulse-pair / CRB → M (M + 1) / (6 (M − 1))
    ratio = doppler_velocity_variance(60.0, M, R, T, f0) / doppler_velocity_crb(60.0, M, R, T, f0)
    assert ratio == pytest.approx(M * (M + 1) / (6 * (M - 1)), rel=1e-3)
    assert np.isnan(doppler_velocity_variance(20.0, 1, R, T, f0))
    with pytest.raises(ValueError, match="chirp_period_s"):
        doppler_velocity_variance(20.0, M, R, -1.0, f0)
    from mifly.core.fix import RadarObservation
    o = RadarObservation("H", 1.0, 2.5, 0.1, 0.1, 10.0, 20.0, 40e3, np.array([2.5, 2.5]), 0.3, 1e-6, 1e-5)
    assert math.isnan(o.var_radial_velocity_m2_s2)
    o2 = with_doppler_variance(o, cfg)
    assert o2.var_radial_velocity_m2_s2 == pytest.approx(want)
    filt = ImuRadarFilter(config=FilterConfig())
    assert filt.doppler_variance(o) == pytest.approx(0.05 ** 2)  # none of its own: the fixed σ
    assert filt.doppler_variance(o2) == pytest.approx(1.5 * want + 0.05 ** 2)


def test_doppler_variance_matches_the_simulated_errors():
    """The error of each simulated observation's radial velocity over its own σ has a std near 1."""
    from bench_ekf import make_flight, localizer_for, observation_check, observations_of
    flight, _ = make_flight(1.0, 0.01, 1.5, 0)
    oc = observation_check(flight, observations_of(flight, localizer_for(flight)))
    assert 0.8 < oc["radial_velocity_z_std"] < 1.3, oc


IMU = {"gyro_noise_density": 2.4e-4, "accel_noise_density": 1.8e-3, "gyro_bias_walk": 2e-5, "accel_bias_walk": 2e-4}


def test_imu_noise_config_and_its_errors_name_the_parameter():
    c = imu_noise_config({"imu": dict(IMU, source="datasheet")})
    assert c.gyro_noise_density == 2.4e-4 and c.accel_bias_walk == 2e-4 and c.gate_probability == 0.9999
    assert imu_noise_config(IMU).accel_noise_density == 1.8e-3  # the imu: level may be left out
    for doc, name in (({"imu": {**IMU, "gyro_noise_density": -1.0}}, "imu.gyro_noise_density"),
                      ({"imu": {**IMU, "accel_noise_density": "big"}}, "imu.accel_noise_density"),
                      ({"imu": {**IMU, "gyro_bias_walk": float("nan")}}, "imu.gyro_bias_walk"),
                      ({"imu": {k: v for k, v in IMU.items() if k != "accel_bias_walk"}}, "imu.accel_bias_walk"),
                      ({"imu": {**IMU, "gyro_noise": 1e-3}}, "imu.gyro_noise"),
                      ({"imu": IMU, "extra": 1}, "extra"), ({"imu": [1, 2]}, "imu")):
        with pytest.raises(ValueError, match=name):
            imu_noise_config(doc, where="f.yaml")
    with pytest.raises(ValueError, match="radial_velocity_sigma_floor_m_s"):
        FilterConfig(radial_velocity_sigma_floor_m_s=-0.1)


@pytest.fixture(scope="module")
def flight_run():
    from bench_ekf import chirps_of, localizer_for, make_flight, observations_of
    flight, inertial = make_flight(1.0, 0.01, 4.0, 1)
    obs = observations_of(flight, localizer_for(flight))
    filt = ImuRadarFilter(flight.scenario.true_calibration, FilterConfig(), chirps_of(flight))
    track = filt.run(obs, inertial.samples, flight.imu, keep_smoother_data=True)
    return flight, track, smooth_track(track)


def _errors(flight, track):
    m = track.valid & (track.t_s > track.t_s[0] + 0.6) & (track.t_s < track.t_s[-1] - 0.2)
    p_true, _ = flight.trajectory.pose(track.t_s[m] - flight.scenario.imu_clock_offset_s)
    d = track.position_m[m] - p_true
    nees = np.einsum("ni,nij,nj->n", d, np.linalg.inv(track.covariance[m][:, :3, :3]), d)
    return np.linalg.norm(d, axis=1), nees


def test_smoothed_error_is_at_most_the_filtered_on_a_seeded_flight(flight_run):
    flight, track, sm = flight_run
    e_f, nees_f = _errors(flight, track)
    e_s, nees_s = _errors(flight, sm)
    # p90 and worst case (the filter's transients, which the future measurements remove); the p50 of both is held
    # by the attitude source's unobservable heading bias (hw_docs/fusion.md §5, §8)
    assert np.percentile(e_s, 90) <= np.percentile(e_f, 90) and e_s.max() <= e_f.max()
    # smoothed covariance never above the filtered one; the last row is the filter's
    tr_f = np.trace(track.covariance[track.valid][:, :3, :3], axis1=1, axis2=2)
    tr_s = np.trace(sm.covariance[track.valid][:, :3, :3], axis1=1, axis2=2)
    assert np.all(tr_s <= tr_f * (1 + 1e-9) + 1e-15)
    assert np.allclose(sm.position_m[-1], track.position_m[-1])
    assert len(track.nodes) > len(track.t_s) and track.node_index[-1] == len(track.nodes) - 1


def test_nees_near_3_on_the_simulators_imu_with_the_matched_config(flight_run):
    """FilterConfig's IMU noise equals the simulator's: the position NEES is at most about 3 (conservative is
    allowed: the attitude source's unobservable heading bias keeps its prior σ) — filtered and smoothed."""
    flight, track, sm = flight_run
    for t in (track, sm):
        _, nees = _errors(flight, t)
        assert 0.3 < np.mean(nees) < 4.0, np.mean(nees)


def test_smooth_track_needs_the_nodes(flight_run):
    _, track, _ = flight_run
    from dataclasses import replace
    with pytest.raises(ValueError, match="keep_smoother_data"):
        smooth_track(replace(track, nodes=None))
