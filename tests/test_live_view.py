"""The live view (mifly.field.live_view, `--foxglove PORT`): a real WebSocket client (the module's ViewClient, a plain
socket speaking the Foxglove WebSocket protocol) subscribes and decodes what the view publishes — a pose and a
status to the values sent, the transforms, a spectrum and detections from a simulated pair — and an end-to-end
`mifly rehearse --foxglove 0` delivers poses and status to it. Every read has a deadline; the test waits on events
(a subscription seen by the server, a message received), never on sleeps."""
from __future__ import annotations

import json
import math
import socket
import struct
import threading

import numpy as np
import pytest

from mifly.field import live_view as lv
from mifly.field.live_view import (FoxgloveView, LiveViewError, ViewClient, anchor_spectrum, detection_topic,
                                   detections_of, spectrum_topic)

TIMEOUT_S = 20.0


# --- a minimal protobuf wire-format reader (the well-known schemas are published as protobuf) -----------------------
def _varint(b: bytes, i: int) -> tuple[int, int]:
    v = shift = 0
    while True:
        c = b[i]
        i += 1
        v |= (c & 0x7F) << shift
        shift += 7
        if not c & 0x80:
            return v, i


def pb_fields(b: bytes) -> dict:
    """``{field number: [values]}``: varints as int, 64-bit as float (double), length-delimited as bytes."""
    out, i = {}, 0
    while i < len(b):
        key, i = _varint(b, i)
        num, wire = key >> 3, key & 7
        if wire == 0:
            v, i = _varint(b, i)
        elif wire == 1:
            v, i = struct.unpack_from("<d", b, i)[0], i + 8
        elif wire == 2:
            n, i = _varint(b, i)
            v, i = b[i:i + n], i + n
        elif wire == 5:
            v, i = struct.unpack_from("<f", b, i)[0], i + 4
        else:
            raise ValueError(f"wire type {wire}")
        out.setdefault(num, []).append(v)
    return out


def pb_vec(b: bytes, names: str) -> dict:
    f = pb_fields(b)
    return {k: f.get(i + 1, [0.0])[0] for i, k in enumerate(names)}  # proto3: a zero is left out


def pb_time(b: bytes) -> int:
    f = pb_fields(b)
    return f.get(1, [0])[0] * 1_000_000_000 + f.get(2, [0])[0]


def decode_pose_in_frame(b: bytes) -> dict:
    """foxglove.PoseInFrame: 1 timestamp {1 sec, 2 nsec}, 2 frame_id, 3 pose {1 position xyz, 2 orientation xyzw}."""
    f = pb_fields(b)
    pose = pb_fields(f[3][0])
    return {"ns": pb_time(f[1][0]), "frame_id": f[2][0].decode(), "position": pb_vec(pose[1][0], "xyz"),
            "orientation": pb_vec(pose[2][0], "xyzw")}


def decode_frame_transforms(b: bytes) -> list:
    """foxglove.FrameTransforms: 1 transforms [1 timestamp, 2 parent, 3 child, 4 translation, 5 rotation]."""
    out = []
    for t in pb_fields(b).get(1, []):
        f = pb_fields(t)
        out.append({"parent": f[2][0].decode(), "child": f[3][0].decode(),
                    "translation": pb_vec(f.get(4, [b""])[0], "xyz"), "rotation": pb_vec(f.get(5, [b""])[0], "xyzw")})
    return out


def receive(client: ViewClient, wanted: set, timeout_s: float = TIMEOUT_S) -> dict:
    """Messages until one of each topic in ``wanted`` has arrived: ``{topic: [(log_ns, payload), …]}``."""
    got: dict = {}
    while not wanted <= set(got):
        topic, ns, payload = client.next_message(timeout_s)
        got.setdefault(topic, []).append((ns, payload))
    return got


# --- the view on its own ----------------------------------------------------------------------------------------------
def test_pose_and_status_reach_a_client_as_sent():
    with FoxgloveView(0) as view, ViewClient("127.0.0.1", view.port, timeout_s=TIMEOUT_S) as client:
        assert view.port > 0 and view.url == f"ws://127.0.0.1:{view.port}"
        assert client.subprotocol in lv.SUBPROTOCOLS
        chans = client.wait_advertised([lv.POSE_TOPIC, lv.STATUS_TOPIC, lv.TRUTH_TOPIC, lv.SETPOINT_TOPIC])
        assert chans[lv.POSE_TOPIC]["schemaName"] == "foxglove.PoseInFrame"
        assert chans[lv.POSE_TOPIC]["encoding"] == "protobuf"
        assert chans[lv.STATUS_TOPIC]["encoding"] == "json"
        client.subscribe([lv.POSE_TOPIC, lv.STATUS_TOPIC, lv.TRUTH_TOPIC, lv.SETPOINT_TOPIC])
        for t in (lv.POSE_TOPIC, lv.STATUS_TOPIC, lv.TRUTH_TOPIC, lv.SETPOINT_TOPIC):
            assert view.wait_subscribed(t, TIMEOUT_S)
        t_s = 1234.5678
        view.publish_pose(lv.POSE_TOPIC, t_s, [0.25, -2.0, 0.5], [0.9, 0.1, -0.2, 0.3742])
        view.publish_truth_pose(t_s, [0.26, -2.01, 0.49], [1.0, 0.0, 0.0, 0.0])
        view.publish_setpoint_pose(t_s, [0.0, -1.5, 0.5], [1.0, 0.0, 0.0, 0.0], frame_id="site")
        status = {"pairs": 7, "fixes": 5, "nofix": {"H: anchor not detected": 2}, "latency_ms": {"p50": 3.25,
                                                                                              "p99": float("nan")}}
        view.publish_status(status)
        got = receive(client, {lv.POSE_TOPIC, lv.STATUS_TOPIC, lv.TRUTH_TOPIC, lv.SETPOINT_TOPIC})
    pose = decode_pose_in_frame(got[lv.POSE_TOPIC][0][1])
    assert pose["frame_id"] == "anchor"
    assert pose["position"] == {"x": 0.25, "y": -2.0, "z": 0.5}
    assert pose["orientation"] == {"x": 0.1, "y": -0.2, "z": 0.3742, "w": 0.9}
    assert pose["ns"] == view._ns(t_s)  # the pose's own time, as UTC
    truth = decode_pose_in_frame(got[lv.TRUTH_TOPIC][0][1])
    assert truth["position"] == {"x": 0.26, "y": -2.01, "z": 0.49} and truth["orientation"]["w"] == 1.0
    setpoint = decode_pose_in_frame(got[lv.SETPOINT_TOPIC][0][1])
    assert setpoint["frame_id"] == "site" and setpoint["position"]["y"] == -1.5
    s = json.loads(got[lv.STATUS_TOPIC][0][1])
    assert s["pairs"] == 7 and s["nofix"] == {"H: anchor not detected": 2}
    assert s["latency_ms"] == {"p50": 3.25, "p99": None}  # NaN is not JSON: null
    assert s["live_view"]["dropped"] == 0
    assert view.stats()["published"] == 4 and view.stats()["errors"] == 0


def test_bad_arguments_and_a_busy_port():
    with pytest.raises(ValueError, match="port"):
        FoxgloveView(70000)
    with pytest.raises(ValueError, match="spectrum_hz"):
        FoxgloveView(0, spectrum_hz=0)
    taken = socket.socket()
    taken.bind(("127.0.0.1", 0))
    taken.listen()
    try:
        with pytest.raises(LiveViewError, match="in use"):
            FoxgloveView(taken.getsockname()[1])
    finally:
        taken.close()
    with FoxgloveView(0) as view:
        with pytest.raises(ValueError, match="topic"):
            view.publish_pose("/elsewhere", 1.0, [0, 0, 0], [1, 0, 0, 0])
        with pytest.raises(ValueError, match="position_m"):
            view.publish_truth_pose(1.0, [0, math.nan, 0], [1, 0, 0, 0])


def test_a_full_queue_drops_and_counts_never_blocks():
    with FoxgloveView(0, queue_size=1) as view:
        gate = threading.Event()
        view._do_status = lambda *a: gate.wait(TIMEOUT_S)  # the view's thread is stuck on the first item
        view.publish_status({"n": 0})
        for i in range(50):
            view.publish_status({"n": i})
        dropped = view.dropped
        gate.set()
    assert 48 <= dropped <= 50  # the first item may or may not have left the queue


# --- a simulated pair through the view: transforms, spectrum, detections, error ----------------------------------
@pytest.fixture(scope="module")
def simulated_pair():
    from mifly.core.imu import ImuLog
    from mifly.core.localizer import Localizer
    from mifly.sim import Scenario, simulate_flight, trajectory_linear

    scenario = Scenario(noise_free=False, seed=3, frame_period_s={"H": 0.05, "V": 0.052})
    trajectory = trajectory_linear((0.1, -2.0, 0.1), (0.2, 0.0, 0.0), duration_s=0.3)
    flight = simulate_flight(scenario, trajectory)
    f_mod = {"H": scenario.anchor.f_h_hz, "V": scenario.anchor.f_v_hz}
    chirp = {n: scenario.config_for(n) for n in "HV"}
    loc = Localizer(chirp, f_mod, scenario.true_calibration)
    imu = ImuLog(flight.imu.t_s - scenario.imu_clock_offset_s, flight.imu.rpy_rad)
    fix = loc.fix(flight.frames["H"][2], flight.frames["V"][2], imu)
    assert fix.ok, fix
    return {"scenario": scenario, "trajectory": trajectory, "flight": flight, "fix": fix, "chirp": chirp,
            "f_mod": f_mod, "localizer": loc}


def test_spectrum_peaks_at_the_anchors_range(simulated_pair):
    sp = simulated_pair
    frame = sp["flight"].frames["H"][2]
    s = anchor_spectrum(frame, sp["chirp"]["H"], f_mod_hz=sp["f_mod"]["H"], max_range_m=6.0)
    r = np.array(s["range_m"])
    assert r[0] == 0.0 and r[-1] <= 6.0 and len(s["profile_db"]) == len(r) == len(s["lower_db"])
    true_range = float(np.linalg.norm(sp["fix"].position_m))
    both = np.array(s["lower_db"]) + np.array(s["upper_db"])
    assert abs(r[int(np.argmax(both))] - true_range) < 2 * sp["chirp"]["H"].range_resolution_m / 4 + 0.05
    with pytest.raises(ValueError, match="pad"):
        anchor_spectrum(frame, sp["chirp"]["H"], pad=0)


def test_detections_of_a_fix_and_of_a_nofix(simulated_pair):
    from mifly.core.fix import NoFix

    d = detections_of(simulated_pair["fix"])
    obs = simulated_pair["fix"].observations["H"]
    assert d["H"]["found"] and d["H"]["detections"][0]["range_m"] == pytest.approx(obs.range_m)
    assert d["V"]["detections"][0]["snr_db"] == pytest.approx(simulated_pair["fix"].observations["V"].snr_db)
    n = detections_of(NoFix.of(1.0, "V", "anchor not detected", "T 3.1 below 9.0"))
    assert n["V"] == {"found": False, "reason": "anchor not detected: T 3.1 below 9.0", "detections": []}
    assert n["H"]["found"] is None
    with pytest.raises(ValueError, match="outcome"):
        detections_of("a pose")


def test_a_pair_through_the_observer_hook(simulated_pair):
    from mifly.field.records import fix_record, frame_ref

    sp = simulated_pair
    fix = sp["fix"]
    cal = sp["scenario"].true_calibration
    topics = [lv.POSE_TOPIC, lv.TF_TOPIC, lv.TRUTH_TOPIC, lv.ERROR_TOPIC, spectrum_topic("H"), spectrum_topic("V"),
              detection_topic("H"), detection_topic("V")]
    with FoxgloveView(0) as view, ViewClient("127.0.0.1", view.port, timeout_s=TIMEOUT_S) as client:
        client.subscribe(topics)
        for t in topics:
            assert view.wait_subscribed(t, TIMEOUT_S)
        view.on_start({"calibration": cal, "chirp": sp["chirp"], "f_mod_hz": sp["f_mod"], "site": None,
                       "localizer_config": sp["localizer"].config})
        view.set_truth(lambda t: sp["trajectory"].pose(t))
        for n in "HV":
            view.on_frame(n, sp["flight"].frames[n][2])
            view.on_frame(n, sp["flight"].frames[n][3])  # within 1 / spectrum_hz: decimated
        refs = {n: frame_ref(2, 2, sp["flight"].frames[n][2].timestamp_s, None) for n in "HV"}
        view.on_outcome(fix, fix_record(fix, frames=refs, sent=True))
        got = receive(client, set(topics))
    assert view.decimated == 2
    pose = decode_pose_in_frame(got[lv.POSE_TOPIC][0][1])
    assert [pose["position"][k] for k in "xyz"] == [float(v) for v in fix.position_m]
    tfs = {t["child"]: t for t in decode_frame_transforms(got[lv.TF_TOPIC][0][1])}
    assert set(tfs) == {"body", "radar_H", "radar_V"} and tfs["body"]["parent"] == "anchor"
    assert tfs["radar_V"]["parent"] == "body"
    assert [tfs["radar_V"]["translation"][k] for k in "xyz"] == [float(v) for v in cal.radars["V"].lever_arm_m]
    q = fix.quat_wxyz
    assert [tfs["body"]["rotation"][k] for k in "wxyz"] == [float(v) for v in q]
    err = json.loads(got[lv.ERROR_TOPIC][0][1])
    p_true, _ = sp["trajectory"].pose(fix.t_s)
    assert err["error_m"] == pytest.approx(float(np.linalg.norm(fix.position_m - p_true))) and err["sent"] is True
    det = json.loads(got[detection_topic("H")][0][1])
    assert det["found"] is True and det["range_m"] == pytest.approx(fix.observations["H"].range_m)
    assert det["angle_deg"] == pytest.approx(math.degrees(fix.observations["H"].angle_rad))
    spec = json.loads(got[spectrum_topic("V")][0][1])
    assert spec["radar"] == "V" and spec["f_mod_hz"] == sp["f_mod"]["V"] and len(spec["range_m"]) > 10
    assert spec["frame_number"] == sp["flight"].frames["V"][2].frame_number


def test_a_failing_observer_never_ends_the_pipeline(simulated_pair):
    """LivePipeline's hook: an observer that raises is logged; the outcome is still counted."""
    from mifly.core.fix import NoFix
    from mifly.field.pipeline import LivePipeline

    class Broken:
        calls = 0

        def on_outcome(self, outcome, record):
            Broken.calls += 1
            raise RuntimeError("boom")

    p = LivePipeline({"H": object(), "V": object()}, simulated_pair["localizer"], observers=[Broken()])
    p._nofix(NoFix.of(1.0, "H", "anchor not detected"), frames={"H": None, "V": None})
    assert Broken.calls == 1 and sum(p.nofix.values()) == 1


# --- end to end: mifly rehearse --foxglove 0 --------------------------------------------------------------------------
def test_rehearse_streams_poses_and_status(monkeypatch, capsys):
    from mifly.cli.main import main

    started = threading.Event()
    views = []

    class Recorded(FoxgloveView):
        def __init__(self, *a, **kw):
            super().__init__(*a, **kw)
            views.append(self)
            started.set()

    monkeypatch.setattr(lv, "FoxgloveView", Recorded)
    result = {}

    def cli():
        try:
            main(["rehearse", "--seconds", "3", "--seed", "1", "--frame-interval-ms", "100", "--foxglove", "0",
                  "--json"])
        except SystemExit as exc:
            result["code"] = exc.code

    th = threading.Thread(target=cli, daemon=True)
    th.start()
    try:
        assert started.wait(60.0), "the live view did not start"
        view = views[0]
        with ViewClient("127.0.0.1", view.port, timeout_s=TIMEOUT_S) as client:
            client.subscribe([lv.POSE_TOPIC, lv.STATUS_TOPIC, lv.TF_TOPIC])
            got = receive(client, {lv.POSE_TOPIC, lv.STATUS_TOPIC}, timeout_s=120.0)
    finally:
        th.join(180.0)
    assert not th.is_alive()
    out = capsys.readouterr()
    assert result["code"] in (0, 12), out.err  # 12: a busy host made the run fall behind (counted, not ours)
    assert f"live view on ws://127.0.0.1:{view.port}" in out.err
    pose = decode_pose_in_frame(got[lv.POSE_TOPIC][0][1])
    assert pose["frame_id"] == "anchor" and -4.0 < pose["position"]["y"] < 0.0  # in front of the anchor
    status = json.loads(got[lv.STATUS_TOPIC][0][1])
    assert {"pairs", "fixes", "nofix", "latency_ms", "attitude_hz", "radars", "mavlink_trust"} <= set(status)
    s = json.loads(out.out)
    assert s["live_view"]["port"] == view.port and s["live_view"]["published"] >= 2
    assert s["live_view"]["dropped"] == 0 and s["live_view"]["errors"] == 0


def test_cli_refuses_a_bad_or_busy_port_in_one_line(capsys):
    from mifly.cli.main import main

    def run(argv):
        with pytest.raises(SystemExit) as exc:
            main(argv)
        o = capsys.readouterr()
        return exc.value.code, o.out, o.err

    code, out, err = run(["rehearse", "--seconds", "3", "--foxglove", "70000"])
    assert code == 2 and out == "" and err.count("\n") == 1 and "--foxglove" in err and "Traceback" not in err
    taken = socket.socket()
    taken.bind(("127.0.0.1", 0))
    taken.listen()
    try:
        port = taken.getsockname()[1]
        code, out, err = run(["rehearse", "--seconds", "3", "--foxglove", str(port)])
        assert code == 2 and out == "" and err.count("\n") == 1 and "Traceback" not in err
        assert "--foxglove" in err and "in use" in err
        code, out, err = run(["run", "--radar-h", "/nonexistent-h", "--radar-v", "/nonexistent-v", "--mavlink",
                              "udpin:127.0.0.1:0", "--anchor-h-hz", "40000", "--anchor-v-hz", "66000",
                              "--anchor-heading-deg", "0", "--foxglove", f"127.0.0.1:{port}"])
        assert code == 2 and err.count("\n") == 1 and "in use" in err  # before any radar port is looked at
    finally:
        taken.close()


def test_the_layout_file_names_only_channels_the_view_advertises():
    import re
    from pathlib import Path

    layout = json.loads((Path(__file__).resolve().parents[1] / "hw_docs" / "foxglove-layout.json").read_text())
    text = json.dumps(layout["configById"])
    used = set(re.findall(r'"(/[a-z_]+(?:/[A-Za-z_]+)*)[.\[]?', text))
    with FoxgloveView(0) as view, ViewClient("127.0.0.1", view.port, timeout_s=TIMEOUT_S) as client:
        advertised = set(client.wait_advertised(used))  # a topic the view does not have: TimeoutError
    assert {lv.POSE_TOPIC, lv.STATUS_TOPIC, spectrum_topic("H"), lv.ERROR_TOPIC} <= used == advertised
    panels = {k.split("!")[0] for k in layout["configById"]}
    assert {"3D", "Plot", "RawMessages"} <= panels


def test_filter_poses_on_their_topic_with_the_body_transform_following_them(simulated_pair):
    """``--method ekf``'s hook: /filter/pose, /tf from the filter's pose from then on (a single-shot outcome no longer
    moves the body), and /pose/error with source "filter"."""
    from mifly.field.records import fix_record, frame_ref

    sp = simulated_pair
    fix = sp["fix"]
    topics = [lv.FILTER_TOPIC, lv.TF_TOPIC, lv.ERROR_TOPIC, lv.POSE_TOPIC]
    R = np.asarray(fix.R_df_a, dtype=float)
    p_filter = np.asarray(fix.position_m, dtype=float) + [0.01, -0.02, 0.005]
    with FoxgloveView(0) as view, ViewClient("127.0.0.1", view.port, timeout_s=TIMEOUT_S) as client:
        client.subscribe(topics)
        for t in topics:
            assert view.wait_subscribed(t, TIMEOUT_S)
        view.on_start({"calibration": sp["scenario"].true_calibration, "chirp": sp["chirp"], "f_mod_hz": sp["f_mod"],
                       "site": None, "localizer_config": sp["localizer"].config})
        view.set_truth(lambda t: sp["trajectory"].pose(t))
        view.on_filter_pose(fix.t_s, p_filter, R, True)
        refs = {n: frame_ref(2, 2, sp["flight"].frames[n][2].timestamp_s, None) for n in "HV"}
        view.on_outcome(fix, fix_record(fix, frames=refs, sent=False))  # the fallback's fix: /pose only
        got: dict = {}  # one worker publishes in order: filter pose, /tf, error; then /pose, error (no /tf)
        while not ({lv.FILTER_TOPIC, lv.TF_TOPIC, lv.POSE_TOPIC} <= set(got) and len(got.get(lv.ERROR_TOPIC, [])) == 2):
            topic, ns, payload = client.next_message(TIMEOUT_S)
            got.setdefault(topic, []).append((ns, payload))
    pose = decode_pose_in_frame(got[lv.FILTER_TOPIC][0][1])
    assert [pose["position"][k] for k in "xyz"] == [float(v) for v in p_filter] and pose["frame_id"] == "anchor"
    bodies = [t for _, m in got[lv.TF_TOPIC] for t in decode_frame_transforms(m) if t["child"] == "body"]
    assert len(bodies) == 1 and [bodies[0]["translation"][k] for k in "xyz"] == [float(v) for v in p_filter]
    errs = sorted((json.loads(m) for _, m in got[lv.ERROR_TOPIC]), key=lambda e: e["source"])
    p_true, _ = sp["trajectory"].pose(fix.t_s)
    assert [e["source"] for e in errs] == ["filter", "single"]
    assert errs[0]["error_m"] == pytest.approx(float(np.linalg.norm(p_filter - p_true))) and errs[0]["sent"] is True
    assert errs[1]["sent"] is False
