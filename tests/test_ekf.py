"""Method "ekf" (mifly.core.ekf) and the simulated gyro/accelerometer (mifly.sim.imu.simulate_inertial).

Synthetic radar observations here are computed from the trajectory independently of the filter's model: the
anchor's direction is rotated into each radar's own frame (frames.md §5) and its x component taken; the range rate
is a finite difference of the range.
"""
from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from mifly.core import geometry
from mifly.core.ekf import (STATE_DIM, FilterConfig, ImuRadarFilter, InertialSamples, UpdateResult,
                            radar_measurement, yaw_measurement)
from mifly.core.ekf.state import _exp
from mifly.core.fix import NoFix, RadarObservation
from mifly.core.frames import euler_to_matrix
from mifly.sim import Scenario, realistic_calibration, simulate_flight, trajectory_3d, trajectory_static
from mifly.sim.imu import InertialModel, simulate_imu, simulate_inertial

SIGMA_R_M = 0.005
SIGMA_S = 0.003


def _measure(traj, cal, radar: str, t_true: np.ndarray):
    """True range (n,), direction cosine (n,) of ``radar`` at trajectory times ``t_true`` (radar-frame route)."""
    p, R = traj.pose(t_true)
    rc = cal.radars[radar]
    radar_pos_a = p + np.einsum("nij,j->ni", R, rc.lever_arm_m)
    to_anchor_a = -radar_pos_a
    in_radar = np.einsum("ji,nkj,nk->ni", rc.R_body_from_radar, R, to_anchor_a)  # R_mountᵀ Rᵀ (−p − R l)
    r = np.linalg.norm(in_radar, axis=1)
    return r, in_radar[:, 0] / r


def synthetic_observations(scenario, traj, seed: int, periods=(0.020, 0.021), drop=None, outlier_at=None):
    """RadarObservations of both radars over the flight, stamped like simulate_flight's frames."""
    rng = np.random.default_rng(seed)
    cal = scenario.true_calibration
    out = []
    for radar, period in zip(("H", "V"), periods):
        stamps = np.arange(0.005, traj.duration_s - 0.01, period)
        t_true = stamps - scenario.frame_latency_s
        r, s = _measure(traj, cal, radar, t_true)
        r1, _ = _measure(traj, cal, radar, t_true + 1e-4)
        r0, _ = _measure(traj, cal, radar, t_true - 1e-4)
        vr = (r1 - r0) / 2e-4
        for k, t in enumerate(stamps):
            if drop is not None and drop[0] <= t < drop[1]:
                continue
            rk = r[k] + SIGMA_R_M * rng.standard_normal()
            if outlier_at is not None and radar == "H" and abs(t - outlier_at) < period / 2:
                rk += 0.5
            sk = s[k] + SIGMA_S * rng.standard_normal()
            out.append(RadarObservation(
                radar=radar, t_s=float(t), range_m=float(rk), sin_angle=float(sk), angle_rad=float(np.arcsin(sk)),
                snr_db=20.0, snr_post_fft_db=20.0, f_mod_measured_hz=float("nan"), range_rx_m=np.array([rk, rk]),
                radial_velocity_m_s=float(vr[k] + 0.02 * rng.standard_normal()), var_range_m2=SIGMA_R_M ** 2,
                var_sin=SIGMA_S ** 2))
    return out


def simulated_world():
    """The seeded 5 s flight the filter tests share (tests/test_ekf_consistency.py too): (scenario, trajectory,
    inertial samples, attitude samples)."""
    cal = realistic_calibration(1)
    scenario = Scenario(true_calibration=cal, seed=5)
    traj = trajectory_3d(2, duration_s=5.0)
    inertial = simulate_inertial(scenario, traj, -0.05, traj.duration_s + 0.05)
    attitude = simulate_imu(scenario, traj, -0.05, traj.duration_s + 0.05)
    return scenario, traj, inertial, attitude


@pytest.fixture(scope="module")
def world():
    return simulated_world()


def _errors(scenario, traj, track, t_from=None, t_to=None):
    off = scenario.imu_clock_offset_s
    m = track.valid.copy()
    if t_from is not None:
        m &= track.t_s >= t_from
    if t_to is not None:
        m &= track.t_s <= t_to
    p, R = traj.pose(track.t_s[m] - off)
    e = np.linalg.norm(track.position_m[m] - p, axis=1)
    rot = np.degrees(np.linalg.norm(Rotation.from_matrix(np.einsum("nji,njk->nik", R, track.R_df_a[m])).as_rotvec(),
                                    axis=1))
    return m, e, rot


# -- simulated inertial samples ---------------------------------------------------------------------------------
def test_hover_reads_plus_g_on_body_z():
    sc = Scenario(noise_free=True)
    s = simulate_inertial(sc, trajectory_static((0.0, -2.0, 0.0)), 0.0, 0.5).samples
    np.testing.assert_allclose(s.accel_m_s2, np.tile([0.0, 0.0, 9.81], (len(s), 1)), atol=1e-12)
    np.testing.assert_allclose(s.gyro_rad_s, 0.0, atol=1e-12)
    # Rolled 90° right wing down: body +x points down, so gravity's reaction reads −g on body x.
    s = simulate_inertial(sc, trajectory_static((0.0, -2.0, 0.0), (np.pi / 2, 0.0, 0.0)), 0.0, 0.1).samples
    np.testing.assert_allclose(s.accel_m_s2[0], [-9.81, 0.0, 0.0], atol=1e-12)


def test_inertial_truth_matches_trajectory_derivatives():
    traj = trajectory_3d(4, duration_s=5.0)
    t = np.array([0.4, 1.9, 3.3])
    h = 1e-5
    _, R0 = traj.pose(t - h)
    _, R1 = traj.pose(t + h)
    w_num = Rotation.from_matrix(np.einsum("nji,njk->nik", R0, R1)).as_rotvec() / (2 * h)
    np.testing.assert_allclose(traj.angular_velocity_body(t), w_num, atol=1e-8)
    a_num = (traj.velocity(t + h) - traj.velocity(t - h)) / (2 * h)
    np.testing.assert_allclose(traj.acceleration(t), a_num, atol=1e-7)


def test_inertial_noise_is_seeded_and_on_the_imu_grid():
    sc = Scenario(seed=3)
    traj = trajectory_static((0.0, -2.0, 0.0), duration_s=2.0)
    model = InertialModel(rate_hz=250.0)
    a = simulate_inertial(sc, traj, 0.0, 2.0, model)
    b = simulate_inertial(sc, traj, 0.0, 2.0, model)
    np.testing.assert_array_equal(a.samples.gyro_rad_s, b.samples.gyro_rad_s)
    np.testing.assert_allclose(a.samples.t_s * 250.0, np.round(a.samples.t_s * 250.0), atol=1e-6)
    # White noise at density·√rate per sample around the bias.
    resid = a.samples.accel_m_s2 - np.array([0.0, 0.0, 9.81]) - a.accel_bias_m_s2  # level hover: f = g e_z + bias
    assert np.std(resid) == pytest.approx(model.accel_noise_density * np.sqrt(250.0), rel=0.1)
    with pytest.raises(ValueError, match="model"):
        simulate_inertial(sc, traj, 0.0, 1.0, model="x")
    with pytest.raises(ValueError, match="gyro_noise_density"):
        InertialModel(gyro_noise_density=-1.0)


# -- propagation and measurement model --------------------------------------------------------------------------
def test_noise_free_propagation_follows_the_trajectory():
    sc = Scenario(noise_free=True)
    traj = trajectory_3d(1, duration_s=4.0)
    s = simulate_inertial(sc, traj, 0.0, 4.0).samples
    off = sc.imu_clock_offset_s
    f = ImuRadarFilter()
    p0, R0 = traj.pose(s.t_s[0] - off)
    f.initialize(s.t_s[0], p0, traj.velocity(s.t_s[0] - off), R0)
    for k in range(len(s)):
        state = f.propagate(s.t_s[k], s.gyro_rad_s[k], s.accel_m_s2[k])
    p1, R1 = traj.pose(s.t_s[-1] - off)
    assert np.linalg.norm(state.position_m - p1) < 1e-3  # 4 s of pure inertial navigation, 400 Hz
    assert np.linalg.norm(state.velocity_m_s - traj.velocity(s.t_s[-1] - off)) < 1e-3
    assert np.degrees(np.linalg.norm(Rotation.from_matrix(R1.T @ state.R_df_a).as_rotvec())) < 1e-3
    # The covariance grew (no measurement) and stays symmetric.
    assert np.all(np.diag(state.covariance)[:6] > np.diag(f._initial_covariance())[:6])
    np.testing.assert_allclose(state.covariance, state.covariance.T)


def _inject(p, v, R, bg, dx):
    return p + dx[0:3], v + dx[3:6], R @ _exp(dx[6:9]), bg + dx[9:12]


def test_radar_jacobian_matches_finite_differences():
    rng = np.random.default_rng(11)
    for _ in range(5):
        p = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-3.0, -1.5), rng.uniform(-0.4, 0.4)])
        v = rng.normal(0.0, 1.0, 3)
        R = euler_to_matrix(*rng.uniform(-0.3, 0.3, 3))
        w_m = rng.normal(0.0, 0.5, 3)
        bg = rng.normal(0.0, 0.01, 3)
        R_mount = euler_to_matrix(*rng.uniform(-np.pi, np.pi, 3))
        lever = rng.uniform(-0.05, 0.05, 3)
        b = R_mount[:, 0]

        def h(dx):
            pp, vv, RR, bb = _inject(p, v, R, bg, dx)
            return radar_measurement(pp, vv, RR, w_m - bb, b, lever)[0]

        _, H = radar_measurement(p, v, R, w_m - bg, b, lever)
        eps = 1e-6
        num = np.stack([(h(eps * e) - h(-eps * e)) / (2 * eps) for e in np.eye(STATE_DIM)], axis=1)
        np.testing.assert_allclose(H, num, atol=1e-6, rtol=1e-5)


def test_radar_model_agrees_with_geometry_and_the_radar_frame():
    cal = realistic_calibration(2)
    traj = trajectory_3d(0, duration_s=2.0)
    t = np.array([0.3, 1.1])
    p, R = traj.pose(t)
    R_mount = np.stack([cal.radars[n].R_body_from_radar for n in ("H", "V")])
    arms = np.stack([cal.radars[n].lever_arm_m for n in ("H", "V")])
    rs = {n: _measure(traj, cal, n, t) for n in ("H", "V")}
    for k in range(len(t)):
        for i, n in enumerate(("H", "V")):
            h, _ = radar_measurement(p[k], np.zeros(3), R[k], np.zeros(3), R_mount[i][:, 0], arms[i])
            assert h[0] == pytest.approx(rs[n][0][k], abs=1e-12)
            assert h[1] == pytest.approx(rs[n][1][k], abs=1e-12)
    r = np.stack([rs["H"][0], rs["V"][0]], axis=1)
    s = np.stack([rs["H"][1], rs["V"][1]], axis=1)
    p_df, _, _, _ = geometry.solve_anchor_position(r, s, np.full((2, 2), 1e-6), np.full((2, 2), 1e-6), R_mount, arms)
    np.testing.assert_allclose(p_df, -np.einsum("nji,nj->ni", R, p), atol=1e-9)


def test_yaw_jacobian_matches_finite_differences():
    R = euler_to_matrix(0.2, -0.15, 2.0)
    _, H = yaw_measurement(R)
    eps = 1e-6
    num = [(yaw_measurement(R @ _exp(eps * e))[0] - yaw_measurement(R @ _exp(-eps * e))[0]) / (2 * eps)
           for e in np.eye(3)]
    np.testing.assert_allclose(H[6:9], num, atol=1e-8)
    assert yaw_measurement(R)[0] == pytest.approx(2.0)


# -- whole runs --------------------------------------------------------------------------------------------------
def test_filter_tracks_a_flight_at_the_imu_rate(world):
    scenario, traj, inertial, attitude = world
    obs = synthetic_observations(scenario, traj, seed=1)
    track = ImuRadarFilter(scenario.true_calibration).run(obs, inertial.samples, attitude)
    assert track.position_m.shape == (len(inertial.samples), 3)
    assert track.covariance.shape == (len(inertial.samples), STATE_DIM, STATE_DIM)
    m, e, rot = _errors(scenario, traj, track, t_from=1.0)
    assert m[track.t_s >= 1.0].all()  # valid at every IMU sample once running
    assert np.percentile(e, 90) < 0.03
    assert np.percentile(rot, 90) < 1.0
    radar = [u for u in track.updates if u.source in ("H", "V") and not u.initialized]
    assert np.mean([u.accepted for u in radar]) > 0.99
    # The gyro bias is estimated (true turn-on bias ~0.5°/s per axis).
    assert np.linalg.norm(track.gyro_bias_rad_s[-1] - inertial.gyro_bias_rad_s[-1]) < np.deg2rad(0.1)
    # The position covariance is consistent with the errors (within a factor ~3 either way).
    sigma = track.position_sigma_m()[m]
    assert 0.3 < np.sqrt(np.mean(e ** 2)) / np.sqrt(np.mean(sigma ** 2)) < 3.0
    # The heading bias of the attitude source is unobservable: its σ stays at its prior (nothing invents it).
    prior = FilterConfig().attitude_bias_sigma_rad[2]
    assert np.sqrt(track.covariance[-1, 17, 17]) > 0.8 * prior
    # Before the first H/V pair there is no pose (NaN, invalid), never an invented one.
    assert not track.valid[0] and np.isnan(track.position_m[0]).all()


def test_gating_rejects_an_outlier(world):
    scenario, traj, inertial, attitude = world
    obs = synthetic_observations(scenario, traj, seed=2, outlier_at=3.0)
    track = ImuRadarFilter(scenario.true_calibration).run(obs, inertial.samples, attitude)
    bad = [u for u in track.updates if u.source == "H" and abs(u.t_s - 3.0 - scenario.true_calibration.imu_time_offset_s)
           < 0.01]
    assert len(bad) == 1 and not bad[0].accepted and bad[0].reason.startswith("gated")
    others = [u for u in track.updates if u.source in ("H", "V") and u is not bad[0] and not u.initialized
              and not u.reason.startswith("not initialized")]
    assert all(u.accepted for u in others)
    _, e, _ = _errors(scenario, traj, track, t_from=1.0)
    assert e.max() < 0.05


def test_a_wild_doppler_is_dropped_alone_not_the_observation(world):
    """Doppler tails at low SNR: a 1 m/s error in one observation's radial velocity drops only that row; its range
    and angle are still used (before, the whole observation was gated)."""
    scenario, traj, inertial, attitude = world
    obs = synthetic_observations(scenario, traj, seed=2)
    k = next(i for i, o in enumerate(obs) if o.radar == "H" and abs(o.t_s - 3.0) < 0.011)
    o = obs[k]
    obs[k] = RadarObservation(**{**o.__dict__, "radial_velocity_m_s": o.radial_velocity_m_s + 1.0})
    filt = ImuRadarFilter(scenario.true_calibration)
    track = filt.run(obs, inertial.samples, attitude)
    t_k = o.t_s + scenario.true_calibration.imu_time_offset_s
    upd = [u for u in track.updates if u.source == "H" and abs(u.t_s - t_k) < 1e-6]
    assert len(upd) == 1 and upd[0].accepted
    assert filt.doppler_rejected == 1
    _, e, _ = _errors(scenario, traj, track, t_from=1.0)
    assert e.max() < 0.05


def test_recovers_after_a_gap(world):
    scenario, traj, inertial, attitude = world
    off = scenario.true_calibration.imu_time_offset_s
    cal = scenario.true_calibration
    # 1 s without radar: coasts on the IMU (valid, covariance grows), then re-converges.
    track = ImuRadarFilter(cal).run(synthetic_observations(scenario, traj, 3, drop=(2.5, 3.5)), inertial.samples,
                                    attitude)
    _, e_before, _ = _errors(scenario, traj, track, 1.5, 2.5 + off)
    k_end = np.searchsorted(track.t_s, 3.5 + off) - 1
    sig = track.position_sigma_m()
    k_start = np.searchsorted(track.t_s, 2.5 + off)
    assert track.valid[k_end] and sig[k_end] > 1.3 * sig[k_start]  # the covariance grew while coasting
    _, e_end, _ = _errors(scenario, traj, track, 3.45 + off, 3.5 + off)
    assert e_end.max() < 3 * sig[k_end]
    _, e_after, _ = _errors(scenario, traj, track, 3.8 + off, None)
    assert np.percentile(e_after, 90) < 1.5 * np.percentile(e_before, 90) + 0.005
    # 2.5 s without radar (beyond max_coast_s = 2 s): flagged invalid, then re-initialized from the next pair.
    track = ImuRadarFilter(cal, FilterConfig(max_coast_s=2.0)).run(
        synthetic_observations(scenario, traj, 4, drop=(1.0, 3.5)), inertial.samples, attitude)
    t = track.t_s
    assert track.valid[(t > 1.0 + off) & (t < 2.9 + off)].all()
    assert not track.valid[(t > 3.1 + off) & (t < 3.5 + off)].any()
    assert sum(u.initialized for u in track.updates) == 2
    _, e_after, _ = _errors(scenario, traj, track, 4.0 + off, None)
    assert np.percentile(e_after, 90) < 0.03


def test_incremental_api_initializes_from_a_pair_once_an_attitude_is_known(world):
    scenario, traj, inertial, attitude = world
    cal = scenario.true_calibration
    f = ImuRadarFilter(cal)
    obs = sorted(synthetic_observations(scenario, traj, seed=6), key=f.observation_time_s)[:6]
    s = inertial.samples
    k = 0
    results = []
    for o in obs:
        while s.t_s[k] <= f.observation_time_s(o):
            f.propagate(s.t_s[k], s.gyro_rad_s[k], s.accel_m_s2[k])
            k += 1
        if o is obs[2]:
            f.update_attitude(f.time_s, attitude.rotation_at(f.time_s))
        results.append(f.update(o))
    assert not results[0].accepted and "not initialized" in results[0].reason
    assert not results[1].accepted and "no attitude" in results[1].reason
    assert any(r.initialized for r in results[2:4]) and f.initialized and f.valid()
    assert isinstance(f.update(NoFix(1.0, "H: no anchor", "H")), UpdateResult)
    # An observation older than max_lag_s is refused, not applied to the present.
    old = obs[0]
    res = f.update(old) if f.time_s - f.observation_time_s(old) > f.config.max_lag_s else None
    if res is None:
        t_target = f.time_s + 0.2
        while s.t_s[k] < t_target:
            f.propagate(s.t_s[k], s.gyro_rad_s[k], s.accel_m_s2[k])
            k += 1
        res = f.update(old)
    assert not res.accepted and res.reason.startswith("stale")
    # An IMU gap longer than max_imu_dt_s cannot be integrated: the filter starts over.
    f.propagate(s.t_s[k] + 1.0, s.gyro_rad_s[k], s.accel_m_s2[k])
    assert not f.initialized and f.state() is None


def test_on_simulated_radar_frames_through_the_localizer():
    from mifly.core.localizer import Localizer, LocalizerConfig

    cal = realistic_calibration(0)
    scenario = Scenario(true_calibration=cal, snr_db_at_1m=35.0, seed=7)
    traj = trajectory_3d(7, duration_s=1.0)
    flight = simulate_flight(scenario, traj)
    inertial = simulate_inertial(scenario, traj, -0.05, traj.duration_s + 0.05)
    loc = Localizer({"H": scenario.radar, "V": scenario.radar}, {"H": scenario.anchor.f_h_hz,
                                                                 "V": scenario.anchor.f_v_hz}, cal,
                    LocalizerConfig(iq_sign=scenario.iq_sign))
    obs = [loc.observe(n, f) for n in ("H", "V") for f in flight.frames[n]]
    track = ImuRadarFilter(cal).run(obs, inertial.samples, flight.imu)
    _, e, _ = _errors(scenario, traj, track, t_from=0.4)
    assert len(e) > 200 and np.percentile(e, 90) < 0.05


# -- bad input ---------------------------------------------------------------------------------------------------
def test_bad_input_names_the_parameter(world):
    scenario, traj, inertial, attitude = world
    t = np.arange(4) * 0.01
    with pytest.raises(ValueError, match="gyro_rad_s"):
        InertialSamples(t, np.full((4, 3), np.nan), np.zeros((4, 3)))
    with pytest.raises(ValueError, match="accel_m_s2"):
        InertialSamples(t, np.zeros((4, 3)), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="t_s"):
        InertialSamples(t[::-1], np.zeros((4, 3)), np.zeros((4, 3)))
    with pytest.raises(ValueError, match="gate_probability"):
        FilterConfig(gate_probability=1.0)
    with pytest.raises(ValueError, match="attitude_axes"):
        FilterConfig(attitude_axes="roll")
    with pytest.raises(ValueError, match="reinit_after_rejections"):
        FilterConfig(reinit_after_rejections=0)
    with pytest.raises(ValueError, match="config"):
        ImuRadarFilter(config={"gate_probability": 0.9})
    f = ImuRadarFilter(scenario.true_calibration)
    with pytest.raises(ValueError, match="attitude"):
        f.run([], inertial.samples)
    with pytest.raises(ValueError, match="imu"):
        f.run([], "imu", attitude)
    with pytest.raises(ValueError, match=r"observations\[0\]"):
        f.run([1.0], inertial.samples, attitude)
    with pytest.raises(ValueError, match="R_df_a"):
        f.initialize(0.0, np.zeros(3), np.zeros(3), 2 * np.eye(3))
    with pytest.raises(ValueError, match="covariance"):
        f.initialize(0.0, np.zeros(3), np.zeros(3), np.eye(3), covariance=-np.eye(STATE_DIM))
    f.initialize(0.0, np.array([0.0, -2.0, 0.0]), np.zeros(3), np.eye(3))
    f.propagate(0.01, np.zeros(3), [0.0, 0.0, 9.81])
    with pytest.raises(ValueError, match="before the filter time"):
        f.propagate(0.0, np.zeros(3), [0.0, 0.0, 9.81])
    with pytest.raises(ValueError, match="accel_m_s2"):
        f.propagate(0.02, np.zeros(3), [0.0, 9.81])
    with pytest.raises(ValueError, match="observation"):
        f.update("H")
    good = synthetic_observations(scenario, traj, seed=0)[0]
    with pytest.raises(ValueError, match="observation.range_m"):
        f.update(RadarObservation(**{**good.__dict__, "range_m": float("nan")}))
    with pytest.raises(ValueError, match="observation.radar"):
        f.update(RadarObservation(**{**good.__dict__, "radar": "X"}))


def test_runs_from_an_initial_fix_without_an_attitude_source(world):
    """Gyro-only heading after a single-shot-style fix: no output before the fix, tracking right after it. (Over
    longer times the heading drifts with the gyro's z bias: hw_docs/fusion.md §5.)"""
    from mifly.core.fix import PoseFix
    from mifly.core.frames import matrix_to_euler, matrix_to_quat

    scenario, traj, inertial, attitude = world
    cal = scenario.true_calibration
    t_fix = 0.3  # host clock; the truth at the acquisition mid-points
    p, R = traj.pose(t_fix - scenario.frame_latency_s)
    fix = PoseFix(t_s=t_fix, position_m=p, R_df_a=R, rpy_rad=np.array(matrix_to_euler(R)), quat_wxyz=matrix_to_quat(R),
                  anchor_in_body_m=-R.T @ p, covariance_m2=np.eye(3) * 1e-4)
    obs = synthetic_observations(scenario, traj, seed=8)
    track = ImuRadarFilter(cal).run(obs, inertial.samples, None, initial_fix=fix)
    off = cal.imu_time_offset_s
    assert not track.valid[track.t_s < t_fix + off - 0.01].any() and track.valid[-1]
    _, e, rot = _errors(scenario, traj, track, t_from=t_fix + off, t_to=t_fix + off + 1.0)
    assert np.percentile(e, 90) < 0.03 and np.percentile(rot, 90) < 1.0
    yaw_sigma = np.sqrt(track.covariance[:, 8, 8])
    k0 = np.searchsorted(track.t_s, t_fix + off)
    assert yaw_sigma[k0 + 400] > yaw_sigma[k0]  # nothing observes the heading: its σ grows at first
    # The heading-only attitude mode runs the same flight.
    track = ImuRadarFilter(cal, FilterConfig(attitude_axes="yaw")).run(obs, inertial.samples, attitude)
    _, e, _ = _errors(scenario, traj, track, t_from=1.0)
    assert np.percentile(e, 90) < 0.04
