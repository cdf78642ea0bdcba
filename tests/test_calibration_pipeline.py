"""End to end on the frame-level simulator: ``mifly calibrate simulate`` → ``solve --json`` → ``show`` → ``check``
(and a bumped radar flagged by ``check``)."""
import json
import math
import os

import numpy as np
import pytest

from calibration.bench import PROCEDURE, draw_truth, simulate_station, TrueErrors
from calibration.file import load_calibration
from mifly.core.calibration_record import Calibration, RadarCalibration
from calibration.recording_io import CLOCK_ORIGIN_S, read_bench_recording, write_bench_recording
from mifly.cli.main import main
from mifly.core.frames import rot_x

NAMES = {"H.rx_phase_offset_rad", "V.rx_phase_offset_rad", "H.range_bias_m", "V.range_bias_m", "imu_time_offset_s",
         "heading_deg", "H.R_body_from_radar", "V.R_body_from_radar", "H.latency_s", "V.latency_s"}


def run(capsys, *argv):
    with pytest.raises(SystemExit) as exc:
        main(list(argv))
    out = capsys.readouterr()
    return exc.value.code, out.out, out.err


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    d = tmp_path_factory.mktemp("bench")
    code = main_noexit(["calibrate", "simulate", "--seed", "3", "-o", str(d), "--rx-order", "H=reversed,V=normal"])
    assert code == 0
    return d


def main_noexit(argv):
    try:
        main(argv)
    except SystemExit as exc:
        return exc.code
    return 0


def test_solve_json_shape_and_truth(session, capsys):
    recs = sorted(str(p) for p in session.glob("*.mcap"))
    assert len(recs) == len(PROCEDURE)
    cal_path = session / "cal.yaml"
    code, out, err = run(capsys, "calibrate", "solve", *recs, "-o", str(cal_path), "--json", "--plot",
                         str(session / "plots"))
    assert code == 0, err
    doc = json.loads(out)
    assert set(doc) == {"parameters", "residuals", "file"}
    assert doc["file"] == str(cal_path)
    assert set(doc["parameters"]) == NAMES
    for name, pv in doc["parameters"].items():
        assert set(pv) == {"value", "sigma"}
        if name.endswith("R_body_from_radar"):
            assert np.asarray(pv["value"]).shape == (3, 3) and isinstance(pv["sigma"], float)
    assert doc["residuals"]["rx_order_reversed"] == {"H": True, "V": False}
    truth = json.loads((session / "truth.json").read_text())["parameters"]
    assert set(truth) == NAMES
    p = doc["parameters"]
    for name in NAMES:
        v, s, t = p[name]["value"], p[name]["sigma"], truth[name]
        if name.endswith("R_body_from_radar"):
            e = math.degrees(math.acos(min(1.0, np.asarray(v)[:, 0] @ np.asarray(t)[:, 0])))
        elif name == "heading_deg":
            e = (v - t + 180) % 360 - 180
        elif name.endswith("_rad"):
            e = (v - t + math.pi) % (2 * math.pi) - math.pi
        else:
            e = v - t
        assert abs(e) <= 4 * s, (name, e, s)
    cal = load_calibration(cal_path)
    assert cal.heading_deg == pytest.approx(p["heading_deg"]["value"])
    assert sorted(os.listdir(session / "plots")) == sorted(
        [f"{st.name}-fit.png" for st in PROCEDURE] + ["residuals.png"])
    code, out, err = run(capsys, "calibrate", "show", str(cal_path))
    assert code == 0 and "heading" in out and "residuals" in out
    code, out, err = run(capsys, "calibrate", "check", str(cal_path), recs[1], "--json")
    assert code == 0, out + err
    assert json.loads(out)["fits"] is True


def test_bumped_radar_is_flagged(session, capsys, tmp_path):
    """Re-record one station with the V radar knocked 3° about the body's x axis: check names V's mounting."""
    truth = draw_truth(3, TrueErrors(rx_order_reversed={"H": True, "V": False}))
    v = truth.radars["V"]
    bumped = Calibration(radars={"H": truth.radars["H"], "V": RadarCalibration(
        rx_phase_offset_rad=v.rx_phase_offset_rad, range_bias_m=v.range_bias_m,
        R_body_from_radar=rot_x(math.radians(3.0)) @ v.R_body_from_radar, lever_arm_m=v.lever_arm_m,
        latency_s=v.latency_s)}, imu_time_offset_s=truth.imu_time_offset_s, heading_deg=truth.heading_deg)
    rec, _ = simulate_station(PROCEDURE[1], bumped, 3, 7)
    path = tmp_path / "after-crash.mcap"
    write_bench_recording(path, rec)
    code, out, err = run(capsys, "calibrate", "check", str(session / "cal.yaml"), str(path), "--json")
    assert code == 3, out + err
    doc = json.loads(out)
    assert doc["fits"] is False
    assert doc["moved"][0]["parameter"] == "V.R_body_from_radar"
    assert doc["moved"][0]["change"] == pytest.approx(3.0, abs=0.6)


def test_recording_round_trip(tmp_path):
    truth = draw_truth(4)
    rec, _ = simulate_station(PROCEDURE[2], truth, 4, 0)
    path = tmp_path / "s.mcap"
    write_bench_recording(path, rec)
    back = read_bench_recording(path)
    assert back.tape_distance_m == rec.tape_distance_m and back.on_axis
    o = CLOCK_ORIGIN_S  # both clocks relabelled on disk (MAVLink's time_boot_ms is unsigned)
    for n in ("H", "V"):
        assert len(back.frames[n]) == len(rec.frames[n])
        assert all(np.array_equal(a.codes, b.codes) and a.timestamp_s == b.timestamp_s + o
                   for a, b in zip(back.frames[n], rec.frames[n]))
    k = np.argsort(back.attitude_t_fc_s, kind="stable")  # the file keeps arrival order
    assert np.allclose(back.attitude_q_frd_ned[k], rec.attitude_q_frd_ned, atol=1e-6)  # MAVLink floats
    assert np.array_equal(back.attitude_t_host_s[k], rec.attitude_t_host_s + o)
    assert np.allclose(back.attitude_t_fc_s[k], np.round((rec.attitude_t_fc_s + o) * 1000) / 1000, atol=1e-12)
    assert back.lever_arm_m == rec.lever_arm_m and back.f_mod_hz == rec.f_mod_hz
    # The TIMESYNC exchanges come back as sent and received (ns resolution), so the mapping replays as recorded.
    assert back.timesync.shape == rec.timesync.shape and len(rec.timesync) > 50
    assert np.allclose(back.timesync, rec.timesync + o, atol=2e-9)


def test_cli_errors_are_one_line(tmp_path, capsys):
    code, out, err = run(capsys, "calibrate", "solve", str(tmp_path / "missing.mcap"), "-o", str(tmp_path / "c.yaml"))
    assert code != 0 and err.count("\n") == 1 and "missing.mcap" in err
    bad = tmp_path / "bad.yaml"
    bad.write_text("version: 7\n")
    code, out, err = run(capsys, "calibrate", "show", str(bad))
    assert code == 2 and "version" in err and err.count("\n") == 1


def test_observe_batch_equals_observe():
    from mifly.core.calibration_record import Calibration
    from mifly.core.localizer import Localizer

    rec, _ = simulate_station(PROCEDURE[1], draw_truth(9), 9, 0)
    loc = Localizer(rec.radar_configs, rec.f_mod_hz, Calibration.identity())
    frames = rec.frames["V"][:5]
    batch = loc.observe_batch("V", frames)
    for f, b in zip(frames, batch):
        o = loc.observe("V", f)
        assert (o.range_m, o.sin_angle, o.t_s) == pytest.approx((b.range_m, b.sin_angle, b.t_s), abs=1e-9)
    with pytest.raises(ValueError, match="radar must be one of"):
        loc.observe_batch("X", frames)


def test_v1_recording_with_sidecar_is_read(tmp_path):
    """A radar recording (format 1) plus its JSON sidecar: the earlier bench format."""
    import json as _json

    from radar_hal.protocol.frame_message import encode_frame_message
    from radar_hal.recording import RecordingWriter
    from mifly.flight_recording import radar_config_from_chirp
    from calibration.recording_io import sidecar_path

    rec, _ = simulate_station(PROCEDURE[2], draw_truth(4), 4, 0)
    path = tmp_path / "v1.mcap"
    with RecordingWriter(path, radars={n: radar_config_from_chirp(rec.radar_configs[n]) for n in ("H", "V")},
                         fsync_interval_s=None) as w:
        for n in ("H", "V"):
            for f in rec.frames[n][:20]:
                w.write_frame(n, encode_frame_message(f.frame_number, f.codes), f.timestamp_s, f.frame_number)
    side = {"format": "mifly-bench-sidecar", "version": 1, "station": "v1", "tape_distance_m": 2.5, "on_axis": True,
            "lever_arm_m": {"H": [0, 0, 0], "V": [0, 0, 0.01]}, "f_mod_hz": {"H": 40e3, "V": 66e3},
            "attitude": {"t_fc_s": rec.attitude_t_fc_s.tolist(), "t_host_s": rec.attitude_t_host_s.tolist(),
                         "q_frd_ned": rec.attitude_q_frd_ned.tolist()},
            "timesync": rec.timesync.tolist()}
    with open(sidecar_path(path), "w") as fh:
        _json.dump(side, fh)
    back = read_bench_recording(path)
    assert len(back.frames["H"]) == 20 and back.tape_distance_m == 2.5 and back.lever_arm_m["V"] == (0, 0, 0.01)
    assert np.array_equal(back.attitude_t_fc_s, rec.attitude_t_fc_s)
    assert np.array_equal(back.timesync, rec.timesync)
    side["version"] = 9
    with open(sidecar_path(path), "w") as fh:
        _json.dump(side, fh)
    with pytest.raises(ValueError, match="not a mifly-bench-sidecar version 1"):
        read_bench_recording(path)


def test_bench_offset_through_the_pipeline_attitude_path_is_not_counted_twice():
    """A calibration solved from simulated bench recordings (FC clock hundreds of seconds ahead of the host's,
    mapped through the recorded TIMESYNC exchanges), applied to a flight's FC stream fed through the live
    pipeline's attitude path (TimeSync mapping, then + imu_time_offset_s): the attitude read for a fix instant
    is the attitude of that instant, to within the offset's σ; without the offset it is late by the residual."""
    import types

    from scipy.spatial.transform import Rotation

    from calibration.bench import fc_attitude, session_fc_clock, simulate_session, timesync_exchanges
    from calibration.observe import bench_step
    from calibration.solve import solve
    from mifly.core.localizer import Localizer
    from mifly.core.timesync import TimeSync
    from mifly.field.pipeline import LivePipeline
    from mifly.sim import trajectory_3d

    seed = 1
    recs, truth = simulate_session(seed)
    assert recs[0].attitude_t_fc_s[0] - recs[0].attitude_t_host_s[0] > 29.0  # a large raw FC − host offset
    res = solve([bench_step(r) for r in recs], {n: recs[0].lever_arm_m[n] for n in ("H", "V")})
    off, off_sigma = res.parameters["imu_time_offset_s"]["value"], res.parameters["imu_time_offset_s"]["sigma"]
    assert abs(truth.imu_time_offset_s) > 1.5e-3 and abs(off - truth.imu_time_offset_s) < 3 * off_sigma

    traj = trajectory_3d(seed, duration_s=6.0)
    t_true = np.arange(0.0, 6.0, 0.005)
    _, R_a = traj.pose(t_true)
    clock = session_fc_clock(seed + 1000, truth.imu_time_offset_s)  # the same FC, another power-up
    rng = np.random.default_rng(5)
    t_fc, t_arr, q = fc_attitude(t_true, R_a, truth.heading_deg, clock, rng)
    sync = timesync_exchanges(clock, -1.0, float(t_arr[-1]), rng)
    ts = TimeSync()
    loc = Localizer({n: recs[0].radar_configs[n] for n in ("H", "V")}, recs[0].f_mod_hz, res.calibration)
    # the true heading: a heading error would turn the attitude by a constant yaw and blur the timing comparison
    pipe = LivePipeline({"H": None, "V": None}, loc, link=types.SimpleNamespace(timesync=ts),
                        heading_deg=truth.heading_deg)
    events = sorted([(float(r), 0, (s, tc, r)) for s, tc, r in sync] + [(float(a), 1, i) for i, a in enumerate(t_arr)])
    t_fix = list(np.arange(2.0, 5.5, 0.02))
    offsets = {"calibrated": off, "none": 0.0}
    delta = {k: [] for k in offsets}

    def query(t):
        """The true instant of the attitude read for instant t, minus t (along the rotation rate), s."""
        _, R_t = traj.pose(np.array([t]))
        _, R_next = traj.pose(np.array([t + 1e-3]))
        rate = Rotation.from_matrix(R_t[0].T @ R_next[0]).as_rotvec() / 1e-3
        if np.linalg.norm(rate) < 0.3:
            return
        for key, o in offsets.items():
            win = pipe.attitude.window(t + o)
            assert not hasattr(win, "reason"), win
            err = Rotation.from_matrix(R_t[0].T @ win.imu.rotation_at(t + o)).as_rotvec()
            delta[key].append(err @ rate / (rate @ rate))

    for t, kind, x in events:
        while t_fix and t > t_fix[0] + 0.05:
            query(t_fix.pop(0))
        if kind == 0:
            ts.add_exchange(*x)
        else:
            w, x1, y1, z1 = q[x]
            pipe.on_mavlink(types.SimpleNamespace(direction="rx", t_host_s=t, msg_type="ATTITUDE_QUATERNION", data=b"",
                                                  fields={"time_boot_ms": int(round(t_fc[x] * 1000.0)), "q1": w,
                                                          "q2": x1, "q3": y1, "q4": z1}))
    assert pipe.attitude_samples > 1000 and len(delta["none"]) > 20
    assert abs(np.median(delta["calibrated"])) < 3 * off_sigma + 0.3e-3
    # without the offset the mapped stream is late by the residual: the attitude read is that much older
    assert abs(np.median(delta["none"]) + truth.imu_time_offset_s) < 0.5e-3
