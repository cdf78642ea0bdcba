"""``mifly calibrate imu``: the Allan deviation and the identification of the IMU's noise (calibration.imu_noise),
the still-recording readers (calibration.imu_still), the calibration file's imu_noise block, and
``mifly localize --method ekf`` taking the IMU noise from the calibration.

Tolerances (all seeded): the Allan deviation at τ has relative 1-σ error δ = 1/√(2(T/τ − 1)) (IEEE 952's
conservative figure), so a point is checked to 3δ. The white-noise density from a 30-min recording has a 1-σ of
0.26–0.31 % (benchmarks/bench_calibrate_imu.py --seeds 16: 48 axes per sensor), checked to 3 of the tool's own σ
and to 1.5 %; the bias walk's 1-σ is 14–18 % there (the tool's z-scores have a standard deviation of 1.04–1.18:
its σ is honest), checked to 3 of the tool's own σ and to 55 % (3 × 18 %).
"""
import json
import math
import re
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from calibration.imu_noise import AXES, allan_deviation, check_samples, identify_axis, identify_imu_noise
from calibration.imu_still import CSV_COLUMNS, parse_still_csv, write_still_csv
from test_localize_ekf import run

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))

#: the simulator's IMU (mifly.sim.imu.InertialModel defaults): gyro N, K; accelerometer N, K
SIM = {"gyro_noise_density": 5e-4, "gyro_bias_walk": 2e-5, "accel_noise_density": 4e-3, "accel_bias_walk": 2e-4}


def reference_adev(y: np.ndarray, m: int, tau0: float) -> float:
    """The overlapping Allan deviation from its definition: means over m samples, every start."""
    c = np.convolve(y, np.ones(m) / m, mode="valid")          # ȳ_k over [k, k + m)
    d = c[m:] - c[:-m]
    return float(np.sqrt(0.5 * np.mean(d ** 2)))


def still_samples(seconds: float, scale: float, seed: int, rate_hz: float = 200.0):
    """A still IMU from the simulator (mifly.sim.imu.simulate_inertial, a static pose), its noise × ``scale``."""
    from bench_ekf import scaled_imu
    from mifly.sim import Scenario
    from mifly.sim.imu import simulate_inertial
    from mifly.sim.trajectory import trajectory_static

    model = replace(scaled_imu(scale), rate_hz=rate_hz)
    traj = trajectory_static((0.0, -2.0, 0.0), (0.02, -0.01, 0.3), duration_s=seconds)
    s = simulate_inertial(Scenario(seed=seed), traj, 0.0, seconds, model).samples
    return s.t_s, s.gyro_rad_s, s.accel_m_s2


# --- the Allan deviation -------------------------------------------------------------------------------------------

def test_the_allan_deviation_is_the_textbook_overlapping_estimator():
    rng = np.random.default_rng(1)
    tau0 = 0.01
    t = 50.0 + tau0 * np.arange(3001)
    y = rng.standard_normal(3001) + np.cumsum(0.05 * rng.standard_normal(3001))
    c = allan_deviation(t, y)
    assert np.all(np.diff(c.tau_s) > 0) and c.adev.shape == (len(c.tau_s), 1)
    for tau, s in zip(c.tau_s, c.adev[:, 0]):
        m = int(round(tau / tau0))
        assert s == pytest.approx(reference_adev(y[:-1], m, tau0), rel=1e-9)   # the last sample closes an interval


def test_white_noise_gives_the_minus_half_line_and_its_density():
    rng = np.random.default_rng(2)
    rate, N = 100.0, 1e-3                                      # u/√Hz: per-sample σ = N √rate
    t = np.arange(int(600 * rate)) / rate
    y = N * math.sqrt(rate) * rng.standard_normal(t.size)
    c = allan_deviation(t, y)
    ok = c.clusters >= 9
    assert np.all(np.abs(c.adev[ok, 0] / (N / np.sqrt(c.tau_s[ok])) - 1) < 3 * c.rel_sigma[ok])
    a = identify_axis(c.tau_s, c.adev[:, 0], c.rel_sigma, c.clusters, c.sample_interval_s)
    assert a.noise_density_resolved and abs(a.noise_density / N - 1) < 3 * a.noise_density_sigma / N < 0.03
    # no bias walk in the data: not "seen", and the value given is the data's upper bound, above the fit's
    assert not a.bias_walk_resolved and a.bias_walk_sigma is None and a.bias_walk >= a.bias_walk_fit
    assert a.bias_walk <= 1.5 * N * math.sqrt(3.0) / c.tau_s[ok][-1]   # K ≤ √(3/τ)·σ(τ) at the longest τ, +2δ
    assert a.fit_ok


def test_a_random_walk_gives_the_plus_half_line_and_its_density():
    rng = np.random.default_rng(3)
    rate, K = 50.0, 2e-4                                       # u/s/√Hz: step σ = K √dt
    t = np.arange(int(3600 * rate)) / rate
    y = np.cumsum(K / math.sqrt(rate) * rng.standard_normal(t.size))
    c = allan_deviation(t, y)
    ok = (c.clusters >= 9) & (c.tau_s >= 10 / rate)
    assert np.all(np.abs(c.adev[ok, 0] / (K * np.sqrt(c.tau_s[ok] / 3)) - 1) < 3 * c.rel_sigma[ok])
    a = identify_axis(c.tau_s, c.adev[:, 0], c.rel_sigma, c.clusters, c.sample_interval_s)
    assert a.bias_walk_resolved and abs(a.bias_walk - K) < 3 * a.bias_walk_sigma and abs(a.bias_walk / K - 1) < 0.55


def test_both_terms_and_the_bias_instability_from_one_curve():
    rng = np.random.default_rng(4)
    rate, N, K = 200.0, 5e-4, 2e-5
    n = int(1800 * rate)
    t = np.arange(n) / rate
    y = N * math.sqrt(rate) * rng.standard_normal(n) + np.cumsum(K / math.sqrt(rate) * rng.standard_normal(n))
    c = allan_deviation(t, y)
    a = identify_axis(c.tau_s, c.adev[:, 0], c.rel_sigma, c.clusters, c.sample_interval_s)
    assert abs(a.noise_density / N - 1) < 0.015 and abs(a.bias_walk - K) < 3 * a.bias_walk_sigma
    # the flat bottom where the two lines cross (τ = √3 N/K ≈ 43 s): σ_min ≥ the sum there, B = σ_min/0.664
    tau_x = math.sqrt(3) * N / K
    assert 0.3 * tau_x < a.bias_instability_tau_s < 3 * tau_x and a.bias_instability_resolved
    assert a.bias_instability == pytest.approx(np.min(c.adev[c.clusters >= 9, 0]) / 0.6643, rel=1e-3)


def test_irregular_stamps_are_integrated_over_their_own_intervals():
    rng = np.random.default_rng(5)
    rate, N = 100.0, 2e-3
    t = np.arange(int(600 * rate)) / rate + rng.uniform(-0.2, 0.2, int(600 * rate)) / rate   # ±20 % jitter
    t = np.sort(t)
    y = N * math.sqrt(rate) * rng.standard_normal(t.size)
    c = allan_deviation(t, y)
    a = identify_axis(c.tau_s, c.adev[:, 0], c.rel_sigma, c.clusters, c.sample_interval_s)
    assert abs(a.noise_density / N - 1) < 0.03


def test_a_sinusoid_is_a_poor_fit_and_said_so():
    rng = np.random.default_rng(6)
    rate = 100.0
    t = np.arange(int(1800 * rate)) / rate
    g = 1e-3 * math.sqrt(rate) * rng.standard_normal((t.size, 3))
    g[:, 1] += 2e-3 * np.sin(2 * np.pi * t / 60.0)              # a 60-s oscillation (a heater cycling)
    acc = 4e-3 * math.sqrt(rate) * rng.standard_normal((t.size, 3))
    r = identify_imu_noise(t, g, acc)
    assert not r.axes["gyro"]["y"].fit_ok and r.axes["gyro"]["x"].fit_ok
    assert any("gyro y" in n and "does not describe" in n for n in r.notes)


# --- validation ---------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("t, x, words", [
    ([0, 1, 2, 2, 4, 5, 6, 7, 8], np.zeros(9), ("t_s", "not increasing at sample 3")),
    ([0, 1, 2, 3, 4, 5, 6, 7, 8], [0, 1, 2, np.nan, 4, 5, 6, 7, 8], ("x", "NaN", "sample 3")),
    ([0, 1, 2, np.inf, 4, 5, 6, 7, 8], np.zeros(9), ("t_s", "NaN or infinite", "sample 3")),
    ([0, 1, 2], [0, 1, 2], ("t_s", "too short")),
    ([0, 1, 2, 3, 4, 5, 6, 7, 8], np.zeros(8), ("x", "shape")),
    (list(range(20)) + [100] + list(range(101, 120)), np.zeros(40), ("t_s", "gap")),
])
def test_bad_samples_are_refused_naming_the_parameter(t, x, words):
    with pytest.raises(ValueError) as e:
        allan_deviation(np.asarray(t, dtype=float), x)
    assert all(w in str(e.value) for w in words), str(e.value)


def test_identification_refuses_a_short_a_slow_or_a_stuck_recording():
    t = np.arange(0, 30, 0.01)
    z = np.random.default_rng(0).standard_normal((t.size, 3))
    with pytest.raises(ValueError, match=r"^t_s: too short: 30\.0 s"):
        identify_imu_noise(t, z, z)
    t = np.arange(0, 300, 0.1)                                 # 10 Hz
    z = np.random.default_rng(0).standard_normal((t.size, 3))
    with pytest.raises(ValueError, match="too slow"):
        identify_imu_noise(t, z, z)
    t = np.arange(0, 100, 0.01)
    z = np.random.default_rng(0).standard_normal((t.size, 3))
    stuck = z.copy()
    stuck[:, 2] = 0.125
    with pytest.raises(ValueError, match="accel_m_s2: axis z is constant"):
        identify_imu_noise(t, z, stuck)


finite = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.integers(9, 300), st.floats(1e-4, 10.0), st.floats(-1e6, 1e6), st.integers(0, 2 ** 32 - 1),
       st.floats(0.01, 100.0), finite)
def test_the_allan_deviation_scales_with_the_signal_and_ignores_constants(n, tau0, t0, seed, gain, offset):
    y = np.random.default_rng(seed).standard_normal(n)
    t = t0 + tau0 * np.arange(n)
    a = allan_deviation(t, y).adev
    b = allan_deviation(t, gain * y + offset).adev
    assert np.all(np.isfinite(a)) and np.all(a >= 0)
    assert np.allclose(b, gain * a, rtol=1e-6, atol=1e-9 * gain * (1 + abs(offset)))


@settings(max_examples=80, deadline=None)
@given(st.integers(9, 60), st.integers(0, 10_000), st.data())
def test_a_nan_or_a_step_back_anywhere_is_a_value_error_naming_it(n, seed, data):
    rng = np.random.default_rng(seed)
    t = np.cumsum(rng.uniform(0.9, 1.1, n))
    y = rng.standard_normal((n, 3))
    i = data.draw(st.integers(0, n - 1))
    kind = data.draw(st.sampled_from(["nan-x", "nan-t", "back"]))
    if kind == "nan-x":
        y[i, data.draw(st.integers(0, 2))] = data.draw(st.sampled_from([np.nan, np.inf, -np.inf]))
        want = ("gyro", f"sample {i}")
    elif kind == "nan-t":
        t[i] = np.nan
        want = ("t_s", f"sample {i}")
    else:
        i = max(i, 1)
        t[i] = t[i - 1] - data.draw(st.floats(0.0, 5.0))
        want = ("t_s", "not increasing", f"sample {i}")
    with pytest.raises(ValueError) as e:
        check_samples(t, y, x_name="gyro")
    assert all(w in str(e.value) for w in want), str(e.value)


rows = st.lists(st.tuples(*[st.floats(-1e4, 1e4, allow_nan=False, allow_infinity=False)] * 6),
                min_size=1, max_size=40)


@settings(max_examples=60, deadline=None)
@given(rows, st.floats(-1e5, 1e5), st.permutations(list(range(7))), st.booleans())
def test_the_csv_reads_back_what_was_written_in_any_column_order(values, t0, order, bare):
    a = np.column_stack([t0 + 0.005 * np.arange(len(values)), np.asarray(values, dtype=float)])
    names = ["t_s", "gx", "gy", "gz", "ax", "ay", "az"] if bare else list(CSV_COLUMNS)
    lines = ["# a comment", ",".join(names[j] for j in order) + ",temperature_c"]
    lines += [",".join(repr(float(r[j])) for j in order) + ",25.0" for r in a]
    rec = parse_still_csv(lines)
    assert np.array_equal(rec.t_s, a[:, 0]) and np.array_equal(rec.gyro_rad_s, a[:, 1:4])
    assert np.array_equal(rec.accel_m_s2, a[:, 4:7])


@settings(max_examples=100, deadline=None)
@given(st.integers(2, 20), st.integers(0, 6), st.data())
def test_a_bad_cell_is_refused_naming_its_line_and_column(n, col, data):
    a = np.column_stack([np.arange(n) * 0.01, np.zeros((n, 6))])
    cells = [[repr(float(v)) for v in r] for r in a]
    i = data.draw(st.integers(0, n - 1))
    bad = data.draw(st.sampled_from(["nan", "inf", "-Infinity", "abc", "", "1,5"[:1] + "x"]))
    cells[i][col] = bad
    lines = [",".join(CSV_COLUMNS)] + [",".join(r) for r in cells]
    with pytest.raises(ValueError) as e:
        parse_still_csv(lines, "f.csv")
    msg = str(e.value)
    assert msg.startswith(f"f.csv: line {i + 2}: {CSV_COLUMNS[col]}: "), msg


@settings(max_examples=150, deadline=None)
@given(st.text(max_size=300))
def test_any_text_is_parsed_or_refused_with_a_value_error(text):
    try:
        rec = parse_still_csv(text.splitlines(), "f.csv")
    except ValueError as exc:
        assert str(exc).startswith("f.csv: ")
    else:
        assert rec.t_s.ndim == 1 and np.all(np.diff(rec.t_s) > 0)


def test_the_csv_header_and_times_are_checked():
    good = ",".join(CSV_COLUMNS)
    for lines, words in ((["t_s,gx,gy,gz,ax,ay"], "missing column(s) az_m_s2"), ([], "empty"),
                         ([good], "no samples"), ([good + ",gx"], "appears twice"),
                         ([good, "0,0,0,0,0,0,0", "0,0,0,0,0,0,0"], "line 3: t_s: not increasing"),
                         ([good, "0,0,0"], "line 2: 3 cells")):
        with pytest.raises(ValueError, match=re.escape(words)):
            parse_still_csv(lines, "f.csv")


# --- the calibration file -----------------------------------------------------------------------------------------

OLD_FILE = """# MiFly calibration (hw_docs/calibration.md); values in SI units, sigma = 1-σ (rotations: one angle in degrees)
version: 1
radars:
  H: {rx_phase_offset_rad: -0.205, range_bias_m: -0.2055, R_body_from_radar: [[1, 0, 0], [0, 1, 0], [0, 0, 1]],
      lever_arm_m: [0.03, 0.04, 0.01], latency_s: 0.0075}
  V: {rx_phase_offset_rad: 0.1, range_bias_m: 0.01, R_body_from_radar: [[0, -1, 0], [1, 0, 0], [0, 0, 1]],
      lever_arm_m: [-0.03, 0.04, -0.01], latency_s: 0.007}
imu_time_offset_s: -0.0012
heading_deg: 264.107
sigma: {H.rx_phase_offset_rad: 0.0143, heading_deg: 0.13}
provenance: {recordings: [a.mcap], date: "2026-12-15T10:00:00+00:00", tool_version: "0.1.0", residuals: {}}
"""


def test_an_old_calibration_file_still_loads_and_round_trips_without_the_block(tmp_path):
    from calibration.file import calibration_text, load_calibration_file
    from mifly.core.calibration_record import Calibration

    p = tmp_path / "old.yaml"
    p.write_text(OLD_FILE)
    f = load_calibration_file(p)
    assert f.calibration.imu_noise is None and "imu_noise" not in f.calibration.to_dict()
    assert f.calibration.heading_deg == 264.107 and f.sigma["heading_deg"] == 0.13
    assert "imu_noise" not in calibration_text(f.calibration, f.sigma, f.provenance)
    old_record = {k: v for k, v in f.calibration.to_dict().items()}          # as recorded before the block existed
    assert Calibration.from_dict(old_record).imu_noise is None


def test_the_imu_noise_block_round_trips_and_its_errors_name_the_field(tmp_path):
    from calibration.file import CalibrationFileError, calibration_text, load_calibration_file
    from mifly.core.calibration_record import IMU_NOISE_NAMES, Calibration
    from mifly.core.ekf import IMU_NOISE_FIELDS

    assert tuple(IMU_NOISE_FIELDS) == IMU_NOISE_NAMES
    p = tmp_path / "old.yaml"
    p.write_text(OLD_FILE)
    f = load_calibration_file(p)
    cal = replace(f.calibration, imu_noise=dict(SIM))
    q = tmp_path / "new.yaml"
    q.write_text(calibration_text(cal, f.sigma, {**f.provenance, "imu_noise": {"recording": "still.csv"}}))
    g = load_calibration_file(q)
    assert g.calibration.imu_noise == SIM and g.provenance["imu_noise"]["recording"] == "still.csv"
    assert Calibration.from_dict(g.calibration.to_dict()).imu_noise == SIM   # what a recording's settings keep
    base = OLD_FILE + "imu_noise: {gyro_noise_density: 5e-4, accel_noise_density: 4e-3, gyro_bias_walk: 2e-5, %s}\n"
    for extra, words in (("accel_bias_walk: 2e-4, gain: 1", "imu_noise.gain: unknown field"),
                         ("", "imu_noise.accel_bias_walk: missing"),
                         ("accel_bias_walk: -2e-4", "imu_noise.accel_bias_walk: must be > 0"),
                         ("accel_bias_walk: 20", "imu_noise.accel_bias_walk: must be > 0 and <= 10"),
                         ("accel_bias_walk: '2e-4'", "imu_noise.accel_bias_walk: must be a number")):
        r = tmp_path / "bad.yaml"
        r.write_text(base % extra)
        with pytest.raises(CalibrationFileError, match=words):
            load_calibration_file(r)
    with pytest.raises(ValueError, match="imu_noise must hold exactly"):
        Calibration(imu_noise={"gyro_noise_density": 1e-3})


# --- the command line, end to end ---------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def base_calibration(tmp_path_factory):
    p = tmp_path_factory.mktemp("cal") / "cal.yaml"
    p.write_text(OLD_FILE)
    return p


@pytest.mark.parametrize("scale", [3.0, 10.0])
def test_calibrate_imu_recovers_a_noisier_simulated_imu(scale, base_calibration, tmp_path, capsys):
    from calibration.file import load_calibration_file

    t, g, a = still_samples(1800.0, scale, seed=int(scale))
    csv_path = write_still_csv(tmp_path / "still.csv", t, g, a)
    cal = tmp_path / "cal.yaml"
    cal.write_text(base_calibration.read_text())
    code, out, err = run(["calibrate", "imu", csv_path, "-o", str(cal), "--json", "--plot",
                          str(tmp_path / "allan.png")], capsys)
    assert code == 0, err
    d = json.loads(out)
    for sensor in ("gyro", "accel"):
        N, K = SIM[f"{sensor}_noise_density"] * scale, SIM[f"{sensor}_bias_walk"] * scale
        for ax in AXES:
            r = d["axes"][sensor][ax]
            assert r["noise_density_resolved"] and r["bias_walk_resolved"] and r["fit_ok"], (sensor, ax, r)
            assert abs(r["noise_density"] - N) < 3 * r["noise_density_sigma"] and abs(r["noise_density"] / N - 1) < .015
            assert abs(r["bias_walk"] - K) < 3 * r["bias_walk_sigma"] and abs(r["bias_walk"] / K - 1) < 0.55
        used = d["imu_noise"]
        assert used[f"{sensor}_noise_density"] == max(d["axes"][sensor][ax]["noise_density"] for ax in AXES)
        assert abs(used[f"{sensor}_noise_density"] / N - 1) < 0.015
        assert 0.6 < used[f"{sensor}_bias_walk"] / K < 1.65                 # the largest of three 18 % estimates
    assert d["notes"] == [] and d["samples"] == t.size and d["file"] == str(cal)
    assert (tmp_path / "allan.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    f = load_calibration_file(cal)
    assert f.calibration.imu_noise == pytest.approx(d["imu_noise"], rel=1e-12)
    old = load_calibration_file(base_calibration)
    assert f.calibration.radars["V"].to_dict() == old.calibration.radars["V"].to_dict() and f.sigma == old.sigma
    assert f.provenance["date"] == old.provenance["date"]                       # the radar solve's provenance stays
    assert f.provenance["imu_noise"]["samples"] == t.size


def write_still_flight_recording(path, t, g, a, time_back_at=None):
    """A flight recording holding only HIGHRES_IMU (body FRD as sent; here simply the samples' axes)."""
    from pymavlink.dialects.v20 import common as mavlink2

    from mifly.flight_recording import FlightRecordingWriter, radar_config_from_chirp
    from radar_hal.config import ChirpConfig

    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    radars = {n: radar_config_from_chirp(ChirpConfig()) for n in ("H", "V")}
    with FlightRecordingWriter(path, radars=radars, settings={"calibration": None, "command": ["test"]},
                               fsync_interval_s=None) as w:
        for k in range(len(t)):
            t_us = int(round((t[k] + 1000.0) * 1e6))
            if time_back_at is not None and k >= time_back_at:
                t_us -= 10_000_000
            msg = mavlink2.MAVLink_highres_imu_message(t_us, *map(float, a[k]), *map(float, g[k]), 0.0, 0.0, 0.0,
                                                       1013.0, 0.0, 0.0, 25.0, 0x003F, 0)
            w.write_mavlink("rx", float(t[k]), msg.pack(mav), msg.to_dict())
    return str(path)


def test_a_short_flight_recording_gives_the_csv_numbers_and_says_the_bias_walk_is_only_a_bound(tmp_path, capsys,
                                                                                              base_calibration):
    t, g, a = still_samples(120.0, 3.0, seed=7)
    rec = write_still_flight_recording(tmp_path / "still.mcap", t, g, a)
    csv_path = write_still_csv(tmp_path / "still.csv", t, g, a)
    code, out, err = run(["calibrate", "imu", rec, "--json"], capsys)
    assert code == 0, err
    d = json.loads(out)
    code, out, err = run(["calibrate", "imu", csv_path, "--json"], capsys)
    assert code == 0, err
    c = json.loads(out)
    assert d["kind"] == "flight-recording" and c["kind"] == "csv" and d["samples"] == c["samples"] == t.size
    for k, v in c["imu_noise"].items():      # HIGHRES_IMU carries float32: the same numbers to 1e-4
        assert d["imu_noise"][k] == pytest.approx(v, rel=1e-4)
    for sensor in ("gyro", "accel"):
        K = SIM[f"{sensor}_bias_walk"] * 3.0
        for ax in AXES:
            r = d["axes"][sensor][ax]
            assert not r["bias_walk_resolved"] and r["bias_walk_sigma"] is None
            assert r["bias_walk"] >= K                                     # the bound is conservative
    assert sum("too short to see the +½ slope" in n for n in d["notes"]) == 6
    cal = tmp_path / "cal.yaml"
    cal.write_text(base_calibration.read_text())
    code, out, err = run(["calibrate", "imu", rec, "-o", str(cal)], capsys)
    assert code == 0 and "(+½ not seen)" in out and "note: gyro x: recording too short" in out, err
    # the bound is what the file keeps; a second run without --overwrite is refused (the block would be lost)
    code, out, _ = run(["calibrate", "show", str(cal)], capsys)
    assert code == 0 and f"gyro_bias_walk {d['imu_noise']['gyro_bias_walk']:.3e}" in out
    code, _, err = run(["calibrate", "imu", csv_path, "-o", str(cal)], capsys)
    assert code == 2 and "already holds an imu_noise block" in err and err.count("\n") == 1
    code, out, err = run(["calibrate", "imu", csv_path, "-o", str(cal), "--overwrite"], capsys)
    assert code == 0 and "IMU noise written" in out, err


def test_bad_input_is_one_line_and_a_nonzero_exit(tmp_path, capsys, base_calibration):
    t, g, a = still_samples(90.0, 1.0, seed=1)
    good = write_still_csv(tmp_path / "good.csv", t, g, a)
    lines = Path(good).read_text().splitlines()
    cases = {}
    cases["short.csv"] = "\n".join(lines[:2000])
    cells = lines[50].split(",")
    cells[2] = "nan"
    cases["nan.csv"] = "\n".join(lines[:50] + [",".join(cells)] + lines[51:])
    cases["back.csv"] = "\n".join(lines[:60] + [lines[58]] + lines[61:])
    cases["header.csv"] = "\n".join(["t,gx,gy,gz,ax,ay,az"] + lines[1:])
    cases["garbage.csv"] = "\x00\x01\x02binary"
    expected = {"short.csv": (2, "too short"), "nan.csv": (2, "line 51: gy_rad_s"), "back.csv": (2, "not increasing"),
                "header.csv": (2, "missing column(s) t_s"), "garbage.csv": (2, "missing column")}
    for name, text in cases.items():
        p = tmp_path / name
        p.write_text(text)
        code, out, err = run(["calibrate", "imu", str(p), "--json"], capsys)
        want_code, words = expected[name]
        assert code == want_code and out == "" and err.count("\n") == 1 and words in err, (name, err)
        assert "Traceback" not in err
    noimu = write_still_flight_recording(tmp_path / "noimu.mcap", t[:0], g[:0], a[:0])
    back = write_still_flight_recording(tmp_path / "back.mcap", t[:3000], g[:3000], a[:3000], time_back_at=2000)
    broken = tmp_path / "broken.mcap"
    broken.write_bytes(b"\x89MCAP0\r\n" + b"\x00" * 64)
    for path, want_code, words in ((noimu, 15, "no HIGHRES_IMU"), (back, 2, "time_usec: not increasing at message"),
                                   (str(broken), 9, "cannot read the recording"),
                                   (str(tmp_path / "none.csv"), 2, "no such file")):
        code, out, err = run(["calibrate", "imu", path], capsys)
        assert code == want_code and err.count("\n") == 1 and words in err and "Traceback" not in err, (path, err)
    # -o must be a calibration file this tool reads: refused before any work
    not_cal = tmp_path / "notcal.yaml"
    not_cal.write_text("imu: {}\n")
    for out_path, words in ((tmp_path / "missing.yaml", "no such calibration file"), (not_cal, "imu: unknown field")):
        code, out, err = run(["calibrate", "imu", good, "-o", str(out_path)], capsys)
        assert code == 2 and err.count("\n") == 1 and words in err, err
    code, out, err = run(["calibrate", "imu", good, "-o", good], capsys)
    assert code == 2 and err.count("\n") == 1


def test_calibrate_solve_keeps_the_imu_noise_of_the_file_it_replaces(tmp_path, capsys):
    from types import SimpleNamespace

    from calibration.file import calibration_text, load_calibration_file
    from mifly.cli.calibrate import _save_result
    from mifly.core.calibration_record import Calibration

    p = tmp_path / "cal.yaml"
    p.write_text(calibration_text(Calibration(imu_noise=dict(SIM)), provenance={"imu_noise": {"recording": "s.csv"}}))
    result = SimpleNamespace(calibration=Calibration(imu_time_offset_s=0.002), residuals={}, rx_order_reversed={},
                             parameters={"imu_time_offset_s": {"value": 0.002, "sigma": 1e-4}})
    _save_result(str(p), result, ["a.mcap"])
    f = load_calibration_file(p)
    assert f.calibration.imu_time_offset_s == 0.002 and f.calibration.imu_noise == SIM
    assert f.provenance["imu_noise"] == {"recording": "s.csv"} and f.provenance["recordings"][0].endswith("a.mcap")
    assert "imu_noise block" in capsys.readouterr().err


# --- localize --method ekf takes the calibration's IMU noise -----------------------------------------------------

@pytest.fixture(scope="module")
def flight_recordings(tmp_path_factory):
    from bench_ekf import make_flight
    from mifly.offline.sim_recording import write_simulated_recording

    d = tmp_path_factory.mktemp("rec")
    flight, inertial = make_flight(1.0, 0.01, 2.0, 2)
    plain = write_simulated_recording(d / "plain.mcap", flight, inertial.samples)
    noise = {k: v * 3.0 for k, v in SIM.items()}
    sc = replace(flight.scenario, true_calibration=replace(flight.scenario.true_calibration, imu_noise=noise))
    with_noise = write_simulated_recording(d / "noise.mcap", replace(flight, scenario=sc), inertial.samples)
    return flight, plain, with_noise, noise, d


def test_localize_ekf_uses_the_calibration_s_imu_noise_and_says_where_it_came_from(flight_recordings, capsys,
                                                                                   tmp_path):
    from calibration.file import calibration_text

    flight, plain, with_noise, noise, _ = flight_recordings
    cal = tmp_path / "cal.yaml"
    cal.write_text(calibration_text(replace(flight.scenario.true_calibration, imu_noise=noise)))
    yaml_file = tmp_path / "imu.yaml"
    yaml_file.write_text("imu:\n" + "".join(f"  {k}: {v!r}\n" for k, v in noise.items()))
    other = tmp_path / "other.yaml"
    other.write_text("imu:\n" + "".join(f"  {k}: {v * 2!r}\n" for k, v in noise.items()))
    poses = {}
    for name, args, source in (
            ("calibration", [plain, "--calibration", str(cal)], "calibration-file"),
            ("recorded", [with_noise], "recording"),
            ("file", [plain, "--imu-noise", str(yaml_file)], "imu-noise-file"),
            ("file wins", [plain, "--calibration", str(cal), "--imu-noise", str(other)], "imu-noise-file"),
            ("default", [plain], "default")):
        out_csv = tmp_path / f"{name}.csv"
        code, out, err = run(["localize", *args, "--method", "ekf", "--json", "-o", str(out_csv)], capsys)
        assert code == 0, err
        d = json.loads(out)
        assert d["imu_noise"]["source"] == source, name
        want = {"default": SIM, "file wins": {k: 2 * v for k, v in noise.items()}}.get(name, noise)
        assert {k: d["imu_noise"][k] for k in SIM} == pytest.approx(want, rel=1e-12), name
        assert ("warning" in err) == (source == "default"), (name, err)
        poses[name] = out_csv.read_text()
    # the same four numbers from the calibration file, the recording or an --imu-noise file: the same poses
    assert poses["calibration"] == poses["file"] == poses["recorded"]
    assert poses["calibration"] != poses["default"] and poses["file wins"] != poses["file"]
    code, out, err = run(["localize", with_noise, "--method", "ekf"], capsys)
    assert code == 0 and "IMU noise from the calibration recorded with the flight" in out, err
