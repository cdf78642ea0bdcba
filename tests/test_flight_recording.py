"""Flight recording format version 2: writer → reader round trip, version 1 still readable, a cut file, the mcap
library's own reader, and the pose channels against the Foxglove schemas."""
from __future__ import annotations

import json

import numpy as np
import pytest
from mcap.reader import make_reader

from mifly.flight_recording import (FRAME_TRANSFORM_SCHEMA, POSE_IN_FRAME_SCHEMA, FlightRecordingReader,
                                    FlightRecordingWriter, RecordingError, radar_config_from_chirp)
from radar_hal.config import ChirpConfig
from radar_hal.protocol.frame_message import encode_frame_message
from radar_hal.recording import RecordingWriter


# The published definitions of foxglove.PoseInFrame and foxglove.FrameTransform (foxglove/foxglove-sdk,
# schemas/jsonschema/PoseInFrame.json and FrameTransform.json), restated here independently of the module's copy:
# field names, JSON types, required keys, time bounds.
def _time_ok(t):
    return (isinstance(t, dict) and set(t) >= {"sec", "nsec"} and all(isinstance(t[k], int) for k in ("sec", "nsec"))
            and t["sec"] >= 0 and 0 <= t["nsec"] <= 999_999_999)


def _vec_ok(v, keys):
    return isinstance(v, dict) and all(k in v and isinstance(v[k], (int, float)) and not isinstance(v[k], bool)
                                       for k in keys)


def check_pose_in_frame(m):
    assert _time_ok(m["timestamp"]) and isinstance(m["frame_id"], str)
    assert _vec_ok(m["pose"]["position"], "xyz") and _vec_ok(m["pose"]["orientation"], "xyzw")


def check_frame_transform(m):
    assert _time_ok(m["timestamp"]) and isinstance(m["parent_frame_id"], str) and isinstance(m["child_frame_id"], str)
    assert _vec_ok(m["translation"], "xyz") and _vec_ok(m["rotation"], "xyzw")


def validate(instance, schema):
    """A small JSON-schema (draft 2020-12 subset) validator: type, properties, required, minimum, maximum, enum."""
    t = schema.get("type")
    types = {"object": dict, "array": list, "string": str, "integer": int, "number": (int, float), "boolean": bool,
             "null": type(None)}
    if t is not None:
        allowed = t if isinstance(t, list) else [t]
        ok = any(isinstance(instance, types[a]) and not (a in ("integer", "number") and isinstance(instance, bool))
                 for a in allowed)
        assert ok, f"{instance!r} is not of type {t}"
    if "enum" in schema:
        assert instance in schema["enum"]
    if isinstance(instance, dict):
        for k in schema.get("required", []):
            assert k in instance, f"missing required {k!r}"
        for k, sub in schema.get("properties", {}).items():
            if k in instance:
                validate(instance[k], sub)
    if isinstance(instance, (int, float)) and not isinstance(instance, bool):
        if "minimum" in schema:
            assert instance >= schema["minimum"]
        if "maximum" in schema:
            assert instance <= schema["maximum"]


def _codes(seed, cfg):
    return np.random.default_rng(seed).integers(0, 4096, (cfg.chirps_per_frame, 2, 2, cfg.samples_per_chirp),
                                                dtype=np.uint16)


def _write(path, n=5, **kw):
    cfg = ChirpConfig()
    settings = {"calibration": {"imu_time_offset_s": 0.0}, "f_mod_hz": {"H": 40000.0, "V": 66000.0},
                "heading_deg": 30.0, "heading_source": "--anchor-heading-deg", "command": ["mifly", "run"]}
    clock = iter(np.arange(0, 1000, 0.001) + 100.0)
    w = FlightRecordingWriter(path, radars={"H": radar_config_from_chirp(cfg), "V": radar_config_from_chirp(cfg)},
                              settings=settings, monotonic_s=lambda: next(clock), wall_clock_ns=lambda: 10 ** 18, **kw)
    payloads = []
    for k in range(n):
        for i, r in enumerate("HV"):
            p = encode_frame_message(k, _codes(k * 2 + i, cfg))
            payloads.append(p)
            w.write_frame(r, p, 100.0 + 0.02 * k + 0.001 * i + 1 / 3, k, timestamp_s=100.0 + 0.02 * k - 0.004)
        w.write_mavlink("rx", 100.0 + 0.02 * k, b"\xfd\x09\x00\x00\x00\x01\x01\x1f\x00\x00" + bytes(34),
                        {"mavpackettype": "ATTITUDE_QUATERNION", "time_boot_ms": 1000 + 20 * k, "q1": 1.0,
                         "q2": 0.0, "q3": 0.0, "q4": 0.0, "repr_offset_q": [0.0] * 4})
        w.write_attitude({"t_s": 100.0 + 0.02 * k, "t_fc_s": 1.0 + 0.02 * k, "rpy_rad": [0.0, 0.1, -0.2]})
        w.write_fix({"status": "fix", "t_s": 100.0 + 0.02 * k, "position_m": [0.1, -2.0, 0.3 + k / 7],
                     "quat_wxyz": [1.0, 0.0, 0.0, 0.0], "covariance_m2": [1e-4] * 9, "sent": True,
                     "reset_counter": 1})
        w.write_fix({"status": "nofix", "t_s": 100.01 + 0.02 * k, "reason": "H: anchor sideband SNR 1.0 dB",
                     "sent": False})
        w.write_mavlink("tx", 100.0 + 0.02 * k + 0.003, b"\xfd\x01\x00\x00\x00\x01\xc5\x4b\x01\x00" + bytes(3))
    w.write_event(101.0, "link-lost", "no heartbeat for 1.5 s", 1)
    return w, payloads


def test_round_trip(tmp_path):
    path = tmp_path / "f.mcap"
    w, payloads = _write(path)
    w.close(stats={"H": {"frames": 5}})
    r = FlightRecordingReader(path)
    assert r.version == 2 and set(r.radar_configs()) == {"H", "V"}
    assert r.chirp_configs()["H"] == ChirpConfig()
    frames = list(r.recorded_frames())
    assert [f.payload for f in frames] == payloads
    assert frames[0].arrival_s == 100.0 + 1 / 3 and frames[0].timestamp_s == 100.0 - 0.004
    h = list(r.frames("H"))
    assert len(h) == 5 and h[2].frame_number == 2 and np.array_equal(h[2].codes, _codes(4, ChirpConfig()))
    assert h[0].timestamp_s == 100.0 - 0.004
    md = r.metadata()
    assert md["heading_deg"] == 30.0 and md["f_mod_hz"] == {"H": 40000.0, "V": 66000.0}
    assert md["command"] == ["mifly", "run"] and md["heading_source"] == "--anchor-heading-deg"
    rx, tx = r.mavlink("rx"), r.mavlink("tx")
    assert len(rx) == 5 and len(tx) == 5 and len(r.mavlink()) == 10
    assert rx[0].decoded["mavpackettype"] == "ATTITUDE_QUATERNION" and rx[0].raw.startswith(b"\xfd\x09")
    att = r.attitude_samples()
    assert att.q_frd_ned_wxyz.shape == (5, 4) and att.t_fc_s[1] == 1.02 and att.t_host_s[0] == 100.0
    assert [s["seq"] for s in r.imu_samples()] == list(range(5))
    fixes = r.fixes()
    assert len(fixes) == 10 and [f["seq"] for f in fixes] == list(range(10))
    assert fixes[2]["position_m"] == [0.1, -2.0, 0.3 + 1 / 7]  # bit-exact floats
    assert fixes[1]["status"] == "nofix" and fixes[1]["reason"].startswith("H:")
    assert r.events()[0]["kind"] == "link-lost"
    s = r.summary()
    assert s["complete"] and not s["truncated"] and s["topics"]["/pose"] == 5


def test_the_io_thread_writes_the_same_bytes(tmp_path):
    """``io_thread``: every system call in the writer's I/O thread — the file is byte for byte the one written in
    the caller's thread, and fsync requests (the periodic thread's) change nothing in it."""
    files = []
    for io_thread, fsync in ((False, None), (True, None), (True, 0.001)):
        path = tmp_path / f"f_{io_thread}_{fsync}.mcap"
        w, _ = _write(path, io_thread=io_thread, fsync_interval_s=fsync)
        w.close(stats={"H": {"frames": 5}})
        files.append(path.read_bytes())
    assert files[0] == files[1] == files[2]
    with pytest.raises(ValueError, match="io_thread"):
        _write(tmp_path / "g.mcap", io_thread=True, fsync_interval_s=0)


def test_the_io_thread_fsyncs_periodically_itself(tmp_path, monkeypatch):
    """The opening fsync is asked for once; a second one comes only from the I/O thread's own period, after the
    messages written since."""
    import threading

    import radar_hal.recording.mcap_io as mcap_io

    calls = []
    twice = threading.Event()
    real = mcap_io.os.fsync

    def counting(fd):
        if threading.current_thread().name == "mifly-recording-io":
            calls.append(fd)
            if len(calls) >= 2:
                twice.set()
        return real(fd)

    monkeypatch.setattr(mcap_io.os, "fsync", counting)
    w, _ = _write(tmp_path / "f.mcap", io_thread=True, fsync_interval_s=0.01)
    assert w._fsync_thread is None  # no second thread: the I/O thread does it
    assert twice.wait(5.0)
    w.close()


def test_a_failing_disk_is_raised_by_the_next_write(tmp_path):
    from radar_hal.recording.mcap_io import ChunkedMcapWriter

    w = ChunkedMcapWriter(tmp_path / "d.mcap", profile="p", library="l", background=True)
    ch = w.json_channel("/t", w.register_json_schemas({"s": {"title": "s", "type": "object"}})["s"])

    def full(data):
        raise OSError(28, "No space left on device")

    w._file.write = full
    with w.appending():
        w.append(ch, 1, b"{}", 0)  # queued; the I/O thread meets the full disk
    w._io_thread.join(5.0)
    assert not w._io_thread.is_alive()
    with pytest.raises(OSError, match="No space left"), w.appending():
        w.append(ch, 2, b"{}", 1)
    with pytest.raises(OSError, match="No space left"):
        w.close(lambda: None)
    assert w._file.closed


def test_pose_channels_validate_against_foxglove_schemas(tmp_path):
    path = tmp_path / "f.mcap"
    w, _ = _write(path)
    w.close()
    seen = {"foxglove.PoseInFrame": 0, "foxglove.FrameTransform": 0}
    with open(path, "rb") as fh:  # the mcap library's own reader: summary, schemas, every message
        reader = make_reader(fh)
        assert reader.get_header().profile == "mifly-radar"
        for schema, channel, message in reader.iter_messages():
            obj = json.loads(message.data)
            assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
            validate(obj, json.loads(schema.data))
            if schema.name == "foxglove.PoseInFrame":
                check_pose_in_frame(obj)
                validate(obj, POSE_IN_FRAME_SCHEMA)
                assert obj["frame_id"] == "anchor" and channel.topic == "/pose"
                seen[schema.name] += 1
            elif schema.name == "foxglove.FrameTransform":
                check_frame_transform(obj)
                validate(obj, FRAME_TRANSFORM_SCHEMA)
                assert (obj["parent_frame_id"], obj["child_frame_id"]) == ("anchor", "body")
                seen[schema.name] += 1
    assert seen == {"foxglove.PoseInFrame": 5, "foxglove.FrameTransform": 5}


def test_cut_recording_keeps_every_complete_message(tmp_path):
    path = tmp_path / "f.mcap"
    w, payloads = _write(path)  # not closed: a crash
    size = path.stat().st_size
    data = path.read_bytes()
    for cut in (size, size - 1, size - 200, size // 2):
        p = tmp_path / f"cut{cut}.mcap"
        p.write_bytes(data[:cut])
        r = FlightRecordingReader(p)
        got = [f.payload for f in r.recorded_frames()]
        assert got == payloads[:len(got)]
        s = r.summary()
        assert not s["complete"]
    assert len(list(FlightRecordingReader(path).recorded_frames())) == len(payloads)
    w.close()


def test_version_1_recording_is_readable(tmp_path):
    path = tmp_path / "v1.mcap"
    cfg = ChirpConfig()
    w = RecordingWriter(path, radars={"H": radar_config_from_chirp(cfg)})
    p = encode_frame_message(3, _codes(0, cfg))
    w.write_frame("H", p, 12.5, 3)
    w.close()
    r = FlightRecordingReader(path)
    assert r.version == 1 and r.fixes() == [] and r.mavlink() == [] and r.metadata()["calibration"] is None
    (f,) = r.frames("H")
    assert f.timestamp_s == 12.5 and f.frame_number == 3


def test_writer_rejects_bad_input(tmp_path):
    w, _ = _write(tmp_path / "f.mcap", n=1)
    with pytest.raises(ValueError, match="radar"):
        w.write_frame("X", b"\x00", 1.0, 0)
    with pytest.raises(ValueError, match="arrival_s"):
        w.write_frame("H", b"\x00", float("nan"), 0)
    with pytest.raises(ValueError, match="direction"):
        w.write_mavlink("up", 1.0, b"")
    with pytest.raises(ValueError, match="status"):
        w.write_fix({"status": "maybe", "t_s": 1.0})
    w.close()
    with pytest.raises(ValueError, match="closed"):
        w.write_event(1.0, "x")


def test_not_a_recording(tmp_path):
    p = tmp_path / "x.mcap"
    p.write_bytes(b"hello")
    with pytest.raises(RecordingError):
        FlightRecordingReader(p)
    with pytest.raises(RecordingError, match="no such"):
        FlightRecordingReader(tmp_path / "missing.mcap")
