"""Flights: trajectories within the field of view, unsynchronized radar timing, IMU clock/noise/bias, demo size."""
import numpy as np
import pytest

from mifly.core.frames import DEFAULT_MOUNTING, RADAR_NAMES, angle_error, matrix_to_euler
from mifly.sim import (FLIGHT_LIMITS, Scenario, demo_scenarios, flight_envelope, frame_start_times_s,
                       realistic_calibration, simulate_flight, trajectory_1d, trajectory_2d, trajectory_3d,
                       trajectory_static)


@pytest.mark.parametrize("gen", [trajectory_1d, trajectory_2d, trajectory_3d])
@pytest.mark.parametrize("seed", range(6))
def test_generated_flights_stay_in_the_field_of_view(gen, seed):
    tr = gen(seed, duration_s=12.0)
    env = flight_envelope(tr, dt_s=0.02)
    assert FLIGHT_LIMITS["range_m"][0] <= env["range_m"][0] and env["range_m"][1] <= FLIGHT_LIMITS["range_m"][1]
    assert 0.15 < env["speed_m_s"] <= 1.0
    assert env["roll_pitch_rad"] <= np.deg2rad(5) and env["yaw_rad"] <= np.deg2rad(20)
    t = np.linspace(0, tr.duration_s, 400)
    p, R = tr.pose(t)
    assert np.all(p[:, 1] < -0.5)  # always in front of the anchor
    for name in RADAR_NAMES:  # anchor within 45° of each radar's boresight
        R_br, _ = DEFAULT_MOUNTING[name]
        u_r = np.einsum("ji,tj->ti", R_br, np.einsum("tji,tj->ti", R, -p)) / np.linalg.norm(p, axis=1)[:, None]
        assert np.all(u_r[:, 1] >= np.cos(np.deg2rad(45)))


def test_flight_dimensions_match_their_names():
    spans = {}
    for gen in (trajectory_1d, trajectory_2d, trajectory_3d):
        p = gen(2, duration_s=20.0).position(np.linspace(0, 20, 500))
        spans[gen.__name__] = np.ptp(p, axis=0)
    assert spans["trajectory_1d"][1] > 0.8 and max(spans["trajectory_1d"][[0, 2]]) < 0.1
    assert min(spans["trajectory_2d"][:2]) > 0.5 and spans["trajectory_2d"][2] < 0.1
    assert min(spans["trajectory_3d"]) > 0.25


def test_trajectory_velocity_is_the_derivative_of_position():
    tr = trajectory_3d(4)
    t = np.linspace(0.5, 9.5, 50)
    h = 1e-5
    numeric = (tr.position(t + h) - tr.position(t - h)) / (2 * h)
    assert np.allclose(tr.velocity(t), numeric, atol=1e-7)


@pytest.fixture(scope="module")
def flight():
    sc = Scenario(true_calibration=realistic_calibration(5), seed=11)
    return simulate_flight(sc, trajectory_2d(5, duration_s=2.0))


def test_radars_are_unsynchronized_with_their_own_clocks(flight):
    sc = flight.scenario
    stamps = {n: np.array([f.timestamp_s for f in flight.frames[n]]) for n in RADAR_NAMES}
    for n in RADAR_NAMES:
        period = sc.frame_period_s[n] * (1 + sc.clock_drift_ppm[n] * 1e-6)
        assert np.allclose(np.diff(stamps[n]), period, rtol=0, atol=1e-12)
        mid = flight.acquisition_start_s[n] + sc.config_for(n).frame_duration_s / 2
        assert np.allclose(stamps[n], mid + sc.frame_latency_s, atol=1e-12)
        numbers = [f.frame_number for f in flight.frames[n]]
        assert numbers == list(range(sc.first_frame_number[n], sc.first_frame_number[n] + len(numbers)))
        assert stamps[n][-1] - sc.frame_latency_s + sc.config_for(n).frame_duration_s / 2 <= 2.0
    assert abs(len(stamps["H"]) - 2.0 / 0.020) <= 1 and abs(len(stamps["V"]) - 2.0 / 0.021) <= 1
    # The offset between the two streams wanders: they are not locked to each other.
    n = min(len(stamps["H"]), len(stamps["V"]))
    lag = stamps["V"][:n] - stamps["H"][:n]
    assert np.ptp(lag) > 0.05


def test_frames_have_wire_shape(flight):
    f = flight.frames["H"][0]
    assert f.codes.shape == (16, 2, 2, 64) and f.codes.dtype == np.uint16 and f.rx_mask == 3


def test_frame_numbers_wrap_at_16_bits():
    sc = Scenario(first_frame_number={"H": 65534, "V": 0}, seed=1)
    fl = simulate_flight(sc, trajectory_static((0, -2.0, 0), duration_s=0.1))
    assert [f.frame_number for f in fl.frames["H"]][:4] == [65534, 65535, 0, 1]


def test_imu_noise_and_bias_statistics(flight):
    sc, imu = flight.scenario, flight.imu
    _, R = flight.trajectory.pose(imu.t_s - sc.imu_clock_offset_s)
    truth = np.stack(matrix_to_euler(R), axis=-1)
    err = np.angle(np.exp(1j * (imu.rpy_rad - truth)))
    n = err.shape[0]
    assert np.allclose(np.diff(imu.t_s), 1 / sc.imu.rate_hz)
    assert np.all(np.abs(err.mean(axis=0) - np.asarray(sc.imu.bias_rad)) < 4 * sc.imu.noise_rad / np.sqrt(n))
    assert np.allclose(err.std(axis=0), sc.imu.noise_rad, rtol=0.12)


def test_imu_time_offset_matches_calibration_meaning():
    cal = realistic_calibration(2)
    sc = Scenario(true_calibration=cal, noise_free=True, frame_latency_s=0.006)
    fl = simulate_flight(sc, trajectory_3d(1, duration_s=1.0))
    stamps = np.array([f.timestamp_s for f in fl.frames["V"]])
    R_imu = fl.imu.rotation_at(stamps + cal.imu_time_offset_s)
    mid = fl.acquisition_start_s["V"] + sc.radar.frame_duration_s / 2
    _, R_true = fl.trajectory.pose(mid)
    _, R_truth_at = fl.truth_at(stamps)
    assert np.allclose(R_imu, R_true, atol=2e-4)  # slerp between 5 ms samples of a slow rotation
    assert np.allclose(R_truth_at, R_true, atol=1e-12)
    rpy_imu = np.stack(matrix_to_euler(R_imu), -1)
    rpy_wrong = np.stack(matrix_to_euler(fl.trajectory.pose(stamps)[1]), -1)
    assert np.max(angle_error(rpy_imu, np.stack(matrix_to_euler(R_true), -1))) < \
        np.max(angle_error(rpy_wrong, np.stack(matrix_to_euler(R_true), -1)))


def test_demo_flights_cover_paper_conditions_and_size():
    demo = demo_scenarios(0)
    names = [n for n, _, _ in demo]
    assert names == ["1d-los", "1d-nlos", "2d-los", "2d-nlos", "3d-los", "3d-nlos"]
    fixes = 0
    for name, sc, tr in demo:
        assert (sc.occlusion_db > 0) == name.endswith("nlos") and sc.occlusion_db <= 4.0
        fixes += min(len(frame_start_times_s(sc, r, tr.duration_s)) for r in RADAR_NAMES)
    assert 1500 <= fixes <= 2500
    assert demo[0][1].true_calibration is demo[-1][1].true_calibration
    assert len({sc.seed for _, sc, _ in demo}) == len(demo)
