"""End to end: `mifly rehearse` / `mifly run` against the radar emulators (ptys, one process each) and the emulated
flight controller (loopback UDP); the recording → `mifly localize` → the same fixes, bit for bit; faults."""
from __future__ import annotations

import json
import math
import time

import pytest
import yaml
from mcap.reader import make_reader

from mifly.cli.run import late_pairs
from mifly.flight_recording import FlightRecordingReader
from mifly.offline.poses_csv import POSE_COLUMNS, read_poses_csv
from test_cli_radar import run
from test_flight_recording import check_frame_transform, check_pose_in_frame, validate

# Low frame rate keeps the real-time rehearsal within a shared, loaded CI machine's means.
INTERVAL_MS = "100"


def _one_line_error(code, out, err, pattern, expected):
    assert code == expected, (code, err)
    lines = err.strip().splitlines()
    assert out == "" and len(lines) == 1 and "Traceback" not in err and pattern in lines[0], err


def _live_by_pair(reader):
    return {(f["frames"]["H"]["index"], f["frames"]["V"]["index"]): f for f in reader.fixes()
            if f["frames"].get("H") and f["frames"].get("V")}


def test_rehearse_record_localize_identical(tmp_path, capsys):
    rec, csv_path = tmp_path / "flight.mcap", tmp_path / "poses.csv"
    code, out, err = run(["rehearse", "--seconds", "6", "--seed", "1", "--frame-interval-ms", INTERVAL_MS,
                          "--record", str(rec), "--json"], capsys)
    assert code in (0, 12), err
    assert "compiling the localizer" not in err  # the kernels were loaded (conftest), not compiled: no note
    s = json.loads(out)
    assert (code == 12) == (late_pairs(s) > 0), (code, s)
    assert set(s) == {"seconds", "pairs", "fixes", "sent", "stale_sent", "resets", "errors", "latency_ms", "record",
                      "stages_ms", "attitude", "behind", "nofix", "mavlink", "velocity", "output", "priority", "gc",
                      "cpus"}
    assert set(s["errors"]["3d"]) == {"p10", "p50", "p90"} and set(s["latency_ms"]) == {"p50", "p99"}
    # the emulators on CPUs of their own where this machine has two or more (rehearse --split-cpus, the default)
    import os
    allowed = sorted(os.sched_getaffinity(0))
    assert s["cpus"] == (None if len(allowed) < 2 else {"pipeline": allowed[:1], "emulators": allowed[1:]})
    # the default real-time priority is asked for; granted where the OS allows it (root, CAP_SYS_NICE), else 0
    assert s["priority"]["asked"] == 20 and s["priority"]["granted"] in (0, 20)
    assert set(s["stages_ms"]) == {"pairing", "wait", "attitude", "fix", "send", "total", "from_ready",
                                  "from_acquisition"}
    # (a busy host may make the run fall behind — exit 12, counted; what is checked here does not depend on it)
    assert s["stages_ms"]["total"] == s["latency_ms"] and s["attitude"]["rate_hz"] > 50
    assert s["stale_sent"] == 0 and s["fixes"] >= 10 and s["sent"] >= 1, s
    assert s["errors"]["3d"]["p50"] < 0.1 and s["resets"] >= 1 and s["record"] == str(rec)

    code, out, err = run(["localize", str(rec), "-o", str(csv_path), "--json"], capsys)
    assert code == 0, err
    o = json.loads(out)
    # "live" only when the counts differ from the live run's (pairs it skipped as late): said, never silent
    assert set(o) - {"live"} == {"pairs", "fixes", "nofix", "poses"} and o["poses"] == str(csv_path)
    assert ("live" in o) == (o["fixes"] != s["fixes"]), (o, s["fixes"])
    reader = FlightRecordingReader(rec)
    live = _live_by_pair(reader)
    rows = read_poses_csv(csv_path)
    assert tuple(open(csv_path).readline().strip().split(",")[:9]) == POSE_COLUMNS
    # every pose the live run made (and localized) comes out of the offline run identically, bit for bit
    from mifly.cli.localize import localize_file

    records, _ = localize_file(str(rec))
    offline = {(r["frames"]["H"]["index"], r["frames"]["V"]["index"]): r for r in records
               if r["frames"].get("H") and r["frames"].get("V")}
    made = [k for k, f in live.items() if f["status"] == "fix"]
    assert len(made) == s["fixes"]
    # sent = fixes made, except a fix that became too old while it was localized on a loaded machine (the gate
    # refuses it: never a stale pose)
    unsent = [live[k] for k in made if not live[k]["sent"]]
    assert s["sent"] == s["fixes"] - len(unsent), unsent
    for f in unsent:
        assert f["not_sent_reason"].startswith("stale: ") and int(f["not_sent_reason"].split()[1]) > 200, f
    for k in made:
        a, b = live[k], offline[k]
        assert (a["t_s"], a["position_m"], a["quat_wxyz"], a["covariance_m2"]) == \
               (b["t_s"], b["position_m"], b["quat_wxyz"], b["covariance_m2"])
    assert sum(r["ok"] for r in rows) >= len(made)
    # what was sent is in the recording: decodable ODOMETRY, one per sent fix
    tx = [m for m in reader.mavlink("tx") if m.decoded and m.decoded["mavpackettype"] == "ODOMETRY"]
    assert len(tx) == s["sent"]
    from mifly.field.mavlink.odometry import decode

    for m in tx:
        (msg,) = decode(m.raw)
        assert msg.get_type() == "ODOMETRY" and msg.frame_id == 20 and msg.child_frame_id == 12
    assert reader.metadata()["heading_source"] == "rehearsal"
    # the mcap library opens it; the pose channels validate against the Foxglove schemas
    n = 0
    with open(rec, "rb") as fh:
        for schema, _channel, message in make_reader(fh).iter_messages():
            if schema.name == "foxglove.PoseInFrame":
                obj = json.loads(message.data)
                check_pose_in_frame(obj)
                validate(obj, json.loads(schema.data))
                n += 1
            elif schema.name == "foxglove.FrameTransform":
                check_frame_transform(json.loads(message.data))
    assert n == s["fixes"]
    # the live path loses no accuracy: the flight controller's p50 is within 1.2× of the offline fixes' p50
    import numpy as np

    from mifly.field.rehearsal import flight_for

    info = reader.metadata()["info"]["rehearsal"]
    _, trajectory, _ = flight_for(info["seed"], info["seconds"])
    fixes = [offline[k] for k in made]
    truth, _ = trajectory.pose(np.array([f["t_s"] for f in fixes]) - info["flight_t0_s"])
    offline_p50 = float(np.median(np.linalg.norm(np.array([f["position_m"] for f in fixes]) - truth, axis=1)))
    assert s["errors"]["3d"]["p50"] <= 1.2 * offline_p50 + 1e-3, (s["errors"], offline_p50)


def test_rehearse_faults_stop_and_resume_with_reset():
    from mifly.cli.run import cli_board_access
    from mifly.field.rehearsal import rehearse

    r = rehearse(8.0, seed=2, unplug_at=1.5, attitude_gap_at=3.7, link_drop_at=5.9, outage_s=0.8,
                 frame_interval_s=float(INTERVAL_MS) / 1e3, board_access=cli_board_access())
    s = r.to_json()
    assert s["stale_sent"] == 0 and s["sent"] > 0
    for kind, o in r.outages.items():
        assert o["during"] == 0, (kind, o)
        assert o["resume_s"] is not None and o["resume_s"] <= 1.0, (kind, o)
        assert o["reset_after"] > o["reset_before"], (kind, o)
    kinds = {e["kind"] for e in r.summary.events}
    assert "radar-reconnected" in kinds and "link-lost" in kinds
    assert any(k.startswith("attitude") for k in r.summary.nofix)


def start_emulators(tmp_path):
    """Both radar boards (a process each) and the emulated flight controller (heading −20°) on one seeded 4 s flight,
    and that flight's anchor file: (calibration, boards, fc, anchor path). Stop them with ``stop_emulators``."""
    from mifly.field.mavlink.emulated_fc import EmulatedFlightController
    from mifly.field.rehearsal import BoardProcess, flight_for

    t0 = time.monotonic()
    scenario, trajectory, cal = flight_for(3, 4.0)
    boards = {n: BoardProcess(n, 3, 4.0, t0) for n in ("H", "V")}
    fc = EmulatedFlightController(trajectory, heading_deg=-20.0, seed=3, flight_t0_host_s=t0).start()
    anchor = tmp_path / "anchor.yaml"
    anchor.write_text(yaml.safe_dump({"anchor_protocol_version": 1, "settings": {"anchor_id": 1, "channels": {
        "H": {"f_hz": scenario.anchor.f_h_hz, "duty": 0.5, "enabled": True},
        "V": {"f_hz": scenario.anchor.f_v_hz, "duty": 0.5, "enabled": True}}}}))
    return cal, boards, fc, anchor


def stop_emulators(boards, fc):
    fc.stop()
    for b in boards.values():
        b.close()


def test_run_cli_against_emulators(tmp_path, capsys):
    cal, boards, fc, anchor = start_emulators(tmp_path)
    calib = tmp_path / "cal.yaml"
    d = cal.to_dict()
    d.update(imu_time_offset_s=0.0, heading_deg=-20.0)
    calib.write_text(yaml.safe_dump({"version": 1, **d}))
    rec = tmp_path / "run.mcap"
    try:
        ports = [b.wait_ready(60.0) for b in boards.values()]
        code, out, err = run(["run", "--radar-h", ports[0], "--radar-v", ports[1], "--mavlink",
                              fc.url_for_companion, "--anchor", str(anchor), "--calibration", str(calib),
                              "--record", str(rec), "--seconds", "3", "--frame-interval-ms", INTERVAL_MS, "--json"],
                             capsys)
    finally:
        stop_emulators(boards, fc)
    assert code == 0, err
    s = json.loads(out)
    assert list(s) == ["seconds", "pairs", "fixes", "sent", "nofix", "resets", "stale_sent", "latency_ms", "record",
                       "stages_ms", "attitude", "behind", "velocity", "output", "priority", "gc", "mavlink",
                       "ekf2_ev_delay_ms"]
    assert s["velocity"]["sent"] <= s["sent"]
    assert s["pairs"] > 0 and s["stale_sent"] == 0 and s["sent"] == len(fc.received())
    assert "anchor heading -20° (from calibration heading_deg)" in err
    if s["sent"]:
        assert all(math.isfinite(v) for v in s["latency_ms"].values())
        assert max(p.position_error_m for p in fc.received()) < 0.5
    md = FlightRecordingReader(rec).metadata()
    assert md["heading_deg"] == -20.0 and md["anchor_source"].startswith("--anchor") and md["command"][1] == "run"


def test_run_usage_errors_are_one_line(tmp_path, capsys):
    code, out, err = run(["run", "--radar-h", "/dev/null-x", "--radar-v", "/dev/null-y", "--mavlink", "udpin:x",
                          "--anchor-h-hz", "40000", "--anchor-v-hz", "66000"], capsys)
    _one_line_error(code, out, err, "anchor heading", 2)
    code, out, err = run(["run", "--radar-h", "/dev/null-x", "--radar-v", "/dev/null-y", "--mavlink", "udpin:x",
                          "--anchor-heading-deg", "10"], capsys)
    _one_line_error(code, out, err, "--anchor-h-hz", 2)
    code, out, err = run(["run", "--radar-h", str(tmp_path / "nope"), "--radar-v", str(tmp_path / "nope2"),
                          "--mavlink", "udpin:127.0.0.1:0", "--anchor-h-hz", "40000", "--anchor-v-hz", "66000",
                          "--anchor-heading-deg", "10"], capsys)
    _one_line_error(code, out, err, "no such port", 3)
    bad = tmp_path / "anchor.yaml"
    bad.write_text("settings: {channels: {H: {f_hz: 40000}}}\n")
    code, out, err = run(["run", "--radar-h", "a", "--radar-v", "b", "--mavlink", "udpin:x", "--anchor", str(bad),
                          "--anchor-heading-deg", "10"], capsys)
    _one_line_error(code, out, err, "V", 2)


def test_localize_errors_are_one_line(tmp_path, capsys):
    p = tmp_path / "x.mcap"
    p.write_bytes(b"not an mcap")
    code, out, err = run(["localize", str(p)], capsys)
    _one_line_error(code, out, err, "cannot read recording", 9)
    from radar_hal.config import ChirpConfig
    from radar_hal.recording import RecordingWriter
    from mifly.flight_recording import radar_config_from_chirp

    v1 = tmp_path / "v1.mcap"
    RecordingWriter(v1, radars={"H": radar_config_from_chirp(ChirpConfig()),
                                "V": radar_config_from_chirp(ChirpConfig())}).close()
    code, out, err = run(["localize", str(v1)], capsys)
    _one_line_error(code, out, err, "no anchor modulation", 9)


def test_rehearse_bad_fault_time_is_one_line(capsys):
    code, out, err = run(["rehearse", "--seconds", "3", "--unplug-at", "2.5"], capsys)
    _one_line_error(code, out, err, "unplug-at", 2)


@pytest.mark.parametrize("value, what", [("91,0,0", "latitude must be within"), ("1,2", "three numbers"),
                                         ("a,b,c", "three numbers"), ("0,0,nan", "altitude must be within")])
def test_set_origin_is_checked_before_anything_starts(value, what, capsys, tmp_path):
    code, out, err = run(["run", "--radar-h", str(tmp_path / "h"), "--radar-v", str(tmp_path / "v"), "--mavlink",
                          "udpin:127.0.0.1:0", "--anchor-h-hz", "40000", "--anchor-v-hz", "66000",
                          "--anchor-heading-deg", "0", "--set-origin", value], capsys)
    assert code == 2 and "--set-origin" in err and what in err and err.count("\n") == 1


def test_a_long_warm_up_is_announced(monkeypatch, capsys):
    """A warm-up that outlasts COMPILE_NOTICE_AFTER_S (the first compile after an install: about a minute) is told
    on stderr without -v, as one note, before streaming (a quick one says nothing: the rehearse test above)."""
    import mifly.field.session as session
    from mifly.core.localizer import Localizer

    done = []
    original = Localizer.warm_up

    def slow(self):
        out = original(self)
        time.sleep(0.3)
        done.append(True)
        return out

    monkeypatch.setattr(session, "COMPILE_NOTICE_AFTER_S", 0.05)
    monkeypatch.setattr(Localizer, "warm_up", slow)
    code, out, err = run(["rehearse", "--seconds", "1", "--json"], capsys)
    assert code in (0, 12) and done, err
    notes = [ln for ln in err.splitlines() if ln.startswith("mifly: note: compiling the localizer's estimator")]
    assert len(notes) == 1, err
