"""``mifly localize --method ekf`` / ``--smooth`` over a simulated flight recording that carries the IMU
(HIGHRES_IMU in /mavlink/rx), and the one-line refusals."""
import json
import sys
from pathlib import Path

import numpy as np
import pytest

from mifly.offline.poses_csv import read_poses_csv

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))


def run(args, capsys):
    from mifly.cli.main import main
    try:
        main(args)
        code = 0
    except SystemExit as e:
        code = e.code
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture(scope="module")
def recordings(tmp_path_factory):
    from bench_ekf import make_flight
    from mifly.offline.sim_recording import write_simulated_recording
    d = tmp_path_factory.mktemp("rec")
    flight, inertial = make_flight(1.0, 0.01, 2.5, 2)
    with_imu = write_simulated_recording(d / "imu.mcap", flight, inertial.samples)
    without = write_simulated_recording(d / "noimu.mcap", flight)
    return flight, with_imu, without, d


def test_ekf_and_smoothed_poses_from_a_recording_with_the_imu(recordings, capsys, tmp_path):
    flight, rec, _, _ = recordings
    noise = tmp_path / "imu.yaml"
    noise.write_text("imu:\n  gyro_noise_density: 5e-4\n  accel_noise_density: 4e-3\n  gyro_bias_walk: 2e-5\n"
                     "  accel_bias_walk: 2e-4\n  source: the simulator's IMU\n")
    errs = {}
    for extra, method in (([], "ekf"), (["--smooth"], "ekf-smoothed")):
        out_csv = tmp_path / f"{method}.csv"
        code, out, err = run(["localize", rec, "--method", "ekf", "--imu-noise", str(noise), "-o", str(out_csv),
                              "--json"] + extra, capsys)
        assert code == 0, err
        d = json.loads(out)
        assert d["method"] == "ekf" and d["smoothed"] == (method != "ekf") and d["imu_samples"] > 900
        assert d["accepted"] >= 0.95 * d["observations"] and d["valid"] >= 0.9 * d["rows"]
        rows = read_poses_csv(out_csv)
        ok = [r for r in rows if r["ok"]]
        assert len(rows) == d["rows"] and all(r["method"] == method for r in rows)
        assert all(np.isfinite(r[k]) for r in ok for k in ("vx_m_s", "cov_xx_m2", "cov_vzz_m2_s2"))
        t = np.array([r["t_s"] for r in ok])
        p = np.array([[r["x_m"], r["y_m"], r["z_m"]] for r in ok])
        cal = flight.scenario.true_calibration
        p_true, _ = flight.trajectory.pose(t + cal.imu_time_offset_s - flight.scenario.imu_clock_offset_s)
        late = t > t[0] + 0.5
        errs[method] = np.linalg.norm(p - p_true, axis=1)[late]
        assert np.percentile(errs[method], 90) < 0.05
    assert np.percentile(errs["ekf-smoothed"], 90) <= np.percentile(errs["ekf"], 90) + 1e-3
    code, out, err = run(["localize", rec, "--smooth"], capsys)  # --smooth alone implies the filter
    assert code == 0 and "smoothed ekf:" in out and "--imu-noise" in err  # the default IMU is said out loud


def test_a_recording_without_the_imu_is_refused_in_one_line(recordings, capsys):
    _, _, without, _ = recordings
    code, out, err = run(["localize", without, "--method", "ekf"], capsys)
    assert code == 15 and err.count("\n") == 1 and "HIGHRES_IMU" in err and "Traceback" not in err, err
    code, out, err = run(["localize", without], capsys)  # single-shot still works
    assert code == 0, err


def test_bad_imu_noise_and_option_mixes_are_refused(recordings, capsys, tmp_path):
    _, rec, _, _ = recordings
    bad = tmp_path / "bad.yaml"
    bad.write_text("imu:\n  gyro_noise_density: -1\n")
    code, _, err = run(["localize", rec, "--method", "ekf", "--imu-noise", str(bad)], capsys)
    assert code == 2 and "imu.gyro_noise_density" in err and err.count("\n") == 1, err
    code, _, err = run(["localize", rec, "--method", "single", "--smooth"], capsys)
    assert code == 2 and "--smooth" in err
