"""Recording format: bit-exact round trip, crash safety under truncation at any byte, standard-MCAP readability."""
from __future__ import annotations

import json
import os
import re

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st
from mcap.reader import make_reader

from radar_hal import recording as rec

CONFIG = {"firmware_info": {"major": 1, "minor": 1, "build": 0, "description": "Position2Go BGT24MTR12 Demo Radar"},
          "frame_format": {"samples_per_chirp": 64, "chirps_per_frame": 16, "rx_mask": 3, "signal_part": 2},
          "min_frame_interval_s": 0.011}


class Clock:
    def __init__(self, t=100.0):
        self.t = t

    def __call__(self):
        return self.t


def write(path, frames, radars=("H", "V"), close=True, **kw):
    """frames: list of (radar, payload, arrival_s, frame_number). Returns file size after each frame."""
    sizes = []
    w = rec.RecordingWriter(path, radars={r: dict(CONFIG, name=r) for r in radars},
                            wall_clock_ns=lambda: 1_700_000_000_000_000_000, monotonic_s=Clock(), **kw)
    for f in frames:
        w.write_frame(*f)
        sizes.append(os.path.getsize(path))
    if close:
        w.close(stats={"H": {"dropped": 1}})
    return sizes


def make_frames(n, seed=0, size=300):
    rng = np.random.default_rng(seed)
    return [("HV"[i % 2], rng.integers(0, 256, size + i % 7, dtype=np.uint8).tobytes(),
             100.0 + i * 0.0111 + float(rng.random()) * 1e-9, i // 2) for i in range(n)]


def as_tuples(reader, radar=None):
    return [(f.radar, f.payload, f.arrival_s, f.frame_number) for f in reader.frames(radar)]


def test_round_trip_is_bit_exact_and_ordered(tmp_path):
    path = tmp_path / "cap.mcap"
    frames = make_frames(20)
    write(path, frames)
    r = rec.RecordingReader(path)
    assert r.radars == {"H": dict(CONFIG, name="H"), "V": dict(CONFIG, name="V")}
    assert r.info["format"] == rec.FORMAT_NAME and r.info["radars"] == ["H", "V"]
    assert as_tuples(r) == frames
    assert as_tuples(r, "V") == [f for f in frames if f[0] == "V"]
    assert [f.index for f in r.frames("H")] == list(range(10))
    s = r.summary()
    assert s.frames == {"H": 10, "V": 10} and s.complete and not s.truncated
    assert s.end["frames"] == {"H": 10, "V": 10} and s.end["stats"] == {"H": {"dropped": 1}}
    assert s.first_arrival_s["H"] == frames[0][2] and s.last_arrival_s["V"] == frames[-1][2]
    with pytest.raises(ValueError, match="radar must be one of"):
        list(r.frames("X"))


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(payload=st.binary(min_size=1, max_size=2000), arrival=st.floats(-1e6, 1e9, allow_nan=False),
       number=st.integers(-2**40, 2**40))
def test_any_payload_time_and_number_round_trip(tmp_path, payload, arrival, number):
    path = tmp_path / "one.mcap"
    write(path, [("H", payload, arrival, number)], radars=("H",))
    (f,) = rec.RecordingReader(path).frames()
    assert (f.payload, f.arrival_s, f.frame_number) == (payload, arrival, number)


def test_cut_at_every_byte_keeps_every_complete_frame(tmp_path):
    path = tmp_path / "cap.mcap"
    frames = make_frames(6, size=40)
    sizes = write(path, frames)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data)
    # every byte from the config messages to past the last frame; in the frame-free schema preamble and the
    # summary every 7th byte. Cut from the end backwards with truncate(), as a crash leaves a prefix.
    dense = set(range(max(0, sizes[0] - 600), sizes[-1] + 200))
    offsets = sorted(dense | set(range(0, len(data), 7)) | {len(data)}, reverse=True)
    recovered = {}
    for offset in offsets:
        os.truncate(cut, offset)
        try:
            r = rec.RecordingReader(cut)
        except rec.RecordingError as exc:  # cut before the info message: not a recording at all
            assert offset < sizes[0] and "holds no recording" in str(exc), offset
            recovered[offset] = 0
            continue
        got = as_tuples(r)
        # a frame is usable once its chunk is complete, which is a little before its message index is written
        flushed = sum(1 for s in sizes if s <= offset)
        assert got == frames[:len(got)], offset
        assert flushed <= len(got) <= flushed + 1, offset
        recovered[offset] = len(got)
        if offset >= sizes[0]:
            assert set(r.radars) == {"H", "V"}
        if offset % 5 == 0 or offset == len(data):  # the summary pass re-reads the file: sample it
            s = r.summary()
            assert s.complete == (offset == len(data))
            assert s.truncated == (offset != len(data))
    counts = [recovered[o] for o in sorted(recovered)]
    assert counts == sorted(counts) and counts[-1] == len(frames)  # a longer prefix never recovers fewer frames


def test_unclosed_recording_keeps_all_frames(tmp_path):
    path = tmp_path / "cap.mcap"
    frames = make_frames(9)
    write(path, frames, close=False)  # process killed: no close(), no summary
    r = rec.RecordingReader(path)
    assert as_tuples(r) == frames
    s = r.summary()
    assert s.end is None and not s.complete and s.truncated


@pytest.mark.parametrize("filler", [b"\x00" * 4096, bytes(range(256)) * 8])
def test_garbage_tail_after_power_loss_is_ignored(tmp_path, filler):
    path = tmp_path / "cap.mcap"
    frames = make_frames(5)
    sizes = write(path, frames, close=False)
    data = path.read_bytes()
    # the last frame's record half-written, then junk (unwritten blocks read back as zeros or stale data)
    cut = data[:sizes[3] + (sizes[4] - sizes[3]) // 2] + filler
    path.write_bytes(cut)
    assert as_tuples(rec.RecordingReader(path)) == frames[:4]


def test_corrupted_chunk_is_skipped_and_the_frames_after_it_recovered(tmp_path):
    path = tmp_path / "cap.mcap"
    frames = make_frames(5)
    sizes = write(path, frames)
    data = bytearray(path.read_bytes())
    data[sizes[2] + 60] ^= 0xFF  # inside frame 3's chunk
    path.write_bytes(bytes(data))
    r = rec.RecordingReader(path)
    s = r.summary()
    assert as_tuples(r) == frames[:3] + frames[4:] and s.corrupt and not s.truncated


def test_standard_mcap_reader_sees_json_schema_channels(tmp_path):
    path = tmp_path / "cap.mcap"
    frames = make_frames(4)
    write(path, frames)
    with open(path, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        topics = {c.topic: c for c in summary.channels.values()}
        assert set(topics) == {"/recording/info", "/recording/end", "/radar/H/config", "/radar/V/config",
                               "/radar/H/frame", "/radar/V/frame"}
        for ch in topics.values():
            schema = summary.schemas[ch.schema_id]
            assert ch.message_encoding == "json" and schema.encoding == "jsonschema"
            json.loads(schema.data)
        assert summary.statistics.message_count == 4 + 1 + 2 + 1
        msgs = list(reader.iter_messages(topics=["/radar/H/frame"]))
    assert [json.loads(m.data)["frame_number"] for _, _, m in msgs] == [0, 1]
    # log time = wall clock at open + (arrival - monotonic at open)
    assert msgs[0][2].log_time == 1_700_000_000_000_000_000 + round((frames[0][2] - 100.0) * 1e9)


def test_writer_validates_input(tmp_path):
    path = tmp_path / "x.mcap"
    with pytest.raises(ValueError, match="radars"):
        rec.RecordingWriter(path, radars={})
    with pytest.raises(ValueError, match="name"):
        rec.RecordingWriter(path, radars={"a/b": {}})
    with pytest.raises(ValueError, match="plain JSON"):
        rec.RecordingWriter(path, radars={"H": {"x": object()}})
    with pytest.raises(ValueError, match="fsync_interval_s"):
        rec.RecordingWriter(path, radars={"H": {}}, fsync_interval_s=-1)
    with rec.RecordingWriter(path, radars={"H": {}}, fsync_interval_s=0) as w:
        for args, pattern in [(("V", b"x", 1.0, 0), "radar must be"), (("H", b"", 1.0, 0), "payload"),
                              (("H", b"x", float("nan"), 0), "arrival_s"), (("H", b"x", 1.0, 1.5), "frame_number")]:
            with pytest.raises(ValueError, match=pattern):
                w.write_frame(*args)
        w.write_frame("H", b"ok", 1.0, 0)
    with pytest.raises(ValueError, match="closed"):
        w.write_frame("H", b"x", 1.0, 0)
    w.close()  # idempotent
    assert [f.payload for f in rec.RecordingReader(path).frames()] == [b"ok"]


def test_reader_rejects_what_is_not_a_recording(tmp_path):
    with pytest.raises(rec.RecordingError, match="no such recording"):
        rec.RecordingReader(tmp_path / "missing.mcap")
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"hello world, not mcap")
    with pytest.raises(rec.RecordingError, match="not an MCAP"):
        rec.RecordingReader(bad)
    from mcap.writer import Writer
    other = tmp_path / "other.mcap"
    with open(other, "wb") as fh:
        w = Writer(fh)
        w.start()
        sid = w.register_schema("x", "jsonschema", b"{}")
        cid = w.register_channel("/foo", "json", sid)
        w.add_message(cid, 1, b"{}", 1)
        w.finish()
    with pytest.raises(rec.RecordingError, match="not a mifly-radar-recording"):
        rec.RecordingReader(other)


def test_concurrent_writers_threads_lose_nothing(tmp_path):
    import threading
    path = tmp_path / "cap.mcap"
    w = rec.RecordingWriter(path, radars={"H": {}, "V": {}}, fsync_interval_s=None)

    def pump(name):
        for i in range(200):
            w.write_frame(name, bytes([i % 256]) * 50, float(i), i)
    threads = [threading.Thread(target=pump, args=(n,)) for n in "HV"]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=30)
    w.close()
    r = rec.RecordingReader(path)
    for name in "HV":
        assert [f.frame_number for f in r.frames(name)] == list(range(200))


def test_recorded_frame_decodes_with_the_codec(tmp_path):
    from radar_hal.protocol import encode_frame_message

    rng = np.random.default_rng(3)
    codes = rng.integers(0, 4096, (16, 2, 2, 64), dtype=np.uint16)
    payload = encode_frame_message(65535, codes)
    path = tmp_path / "cap.mcap"
    write(path, [("V", payload, 123.25, 65536 + 65535)])
    (f,) = rec.RecordingReader(path).frames()
    assert f.payload == payload
    frame = f.frame
    assert frame.frame_number == 65536 + 65535 and frame.rx_mask == 3 and frame.arrival_s == 123.25
    # recorded without timing (an older recording): the stamp is the arrival less half of 16 chirps of 500 µs
    assert f.timing is None and frame.timestamp_s == pytest.approx(123.25 - 16 * 500e-6 / 2, abs=1e-12)
    assert frame.codes.dtype == np.uint16 and np.array_equal(frame.codes, codes)


# --- record(): driver threads → writer ---------------------------------------------------------------------------------
class FakeDriver:
    """Duck-typed Position2Go: start() spawns a thread delivering ``n`` frames, then optionally fails."""

    def __init__(self, n, *, fail=None, tag=0):
        import threading
        from types import SimpleNamespace
        self.n, self.fail, self.tag = n, fail, tag
        self.stream_error = None
        self.stats = SimpleNamespace(frames=0, dropped=0)
        self._stop = threading.Event()
        self._thread = None
        self.frame_interval_s = "unset"
        self.SimpleNamespace = SimpleNamespace

    def start(self, callback, frame_interval_s=None):
        import threading
        self.frame_interval_s = frame_interval_s

        def run():
            for i in range(self.n):
                if self._stop.is_set():
                    return
                sf = self.SimpleNamespace(payload=bytes([self.tag, i % 256]), arrival_s=float(i),
                                          frame=self.SimpleNamespace(frame_number=i))
                callback(sf)
                self.stats.frames += 1
            if self.fail is not None:
                self.stream_error = self.fail
            else:
                self._stop.wait()
        self._thread = threading.Thread(target=run, daemon=True)
        self._thread.start()

    def stop(self):
        self._stop.set()
        self._thread.join(timeout=10)


def test_record_writes_every_delivered_frame_of_every_radar(tmp_path):
    import threading
    path = tmp_path / "r.mcap"
    drivers = {"H": FakeDriver(50, tag=1), "V": FakeDriver(30, tag=2)}
    stop = threading.Event()
    seen = []

    def progress(frames, stats):
        seen.append(dict(frames))
        if frames["H"] == 50 and frames["V"] == 30:
            stop.set()  # everything delivered: end early instead of waiting for the deadline
    with rec.RecordingWriter(path, radars={"H": {}, "V": {}}) as w:
        result = rec.record(w, drivers, seconds=30, frame_interval_s={"H": 0.02, "V": None}, stop=stop,
                            on_progress=progress, progress_period_s=0.0)
    assert result.frames == {"H": 50, "V": 30} and result.interrupted and result.seconds < 30
    assert drivers["H"].frame_interval_s == 0.02 and drivers["V"].frame_interval_s is None
    r = rec.RecordingReader(path)
    assert [f.payload for f in r.frames("V")] == [bytes([2, i]) for i in range(30)]
    assert seen and seen[-1] == {"H": 50, "V": 30}


def test_record_stops_at_deadline(tmp_path):
    path = tmp_path / "r.mcap"
    with rec.RecordingWriter(path, radars={"H": {}}) as w:
        result = rec.record(w, {"H": FakeDriver(5)}, seconds=0.2)
    assert result.frames == {"H": 5} and not result.interrupted and 0.2 <= result.seconds < 5


def test_record_reraises_a_stream_failure_after_writing_queued_frames(tmp_path):
    path = tmp_path / "r.mcap"
    boom = ConnectionError("board unplugged")
    with rec.RecordingWriter(path, radars={"H": {}, "V": {}}) as w:
        with pytest.raises(ConnectionError, match="unplugged"):
            rec.record(w, {"H": FakeDriver(7, fail=boom), "V": FakeDriver(3)}, seconds=30)
    r = rec.RecordingReader(path)
    assert len(list(r.frames("H"))) == 7 and len(list(r.frames("V"))) == 3


def test_record_validates(tmp_path):
    with rec.RecordingWriter(tmp_path / "r.mcap", radars={"H": {}}) as w:
        with pytest.raises(ValueError, match="seconds"):
            rec.record(w, {"H": FakeDriver(1)}, seconds=0)
        with pytest.raises(ValueError, match="radars"):
            rec.record(w, {}, seconds=1)


def test_malformed_frame_message_is_a_recording_error(tmp_path):
    path = tmp_path / "r.mcap"
    w = rec.RecordingWriter(path, radars={"H": {}})
    w._mcap.append(w._frame_channels["H"], 1, b'{"radar": "H", "frame_number": 1}', 0)  # a writer bug / foreign tool
    w.close()
    with pytest.raises(rec.RecordingError, match="malformed frame message"):
        list(rec.RecordingReader(path).frames())


def _frame_chunk_offsets(data: bytes) -> list[int]:
    """Start offsets of the chunks holding frame messages (each frame is one chunk)."""
    out, pos = [], 8
    import struct
    while pos + 9 <= len(data):
        opcode, length = struct.unpack_from("<BQ", data, pos)
        if opcode == 0x06 and re.search(rb'"payload": ?"', data[pos:pos + 9 + length]):
            out.append(pos)
        if opcode == 0x02:
            break
        pos += 9 + length
    return out


def test_a_flipped_bit_mid_file_loses_one_frame_and_keeps_every_other(tmp_path):
    path = tmp_path / "cap.mcap"
    frames = make_frames(30, size=200)
    write(path, frames)
    data = bytearray(path.read_bytes())
    chunks = _frame_chunk_offsets(bytes(data))
    victim = chunks[len(chunks) // 3]
    data[victim + 120] ^= 0x10  # inside the payload of frame 10: its CRC no longer matches
    path.write_bytes(bytes(data))
    r = rec.RecordingReader(path)
    got = as_tuples(r)
    assert got == frames[:10] + frames[11:]  # everything after the damage too
    s = r.summary()
    assert s.corrupt and s.complete and not s.truncated
    assert len(s.damaged) == 1 and s.damaged[0].offset == victim and s.damaged[0].reason == "chunk CRC mismatch"
    assert s.frames_lost == {"H": 1}  # frame 10 is an H frame (even index)


def test_a_smashed_record_header_is_skipped_to_the_next_intact_chunk(tmp_path):
    path = tmp_path / "cap.mcap"
    frames = make_frames(20, size=100)
    write(path, frames)
    data = bytearray(path.read_bytes())
    chunks = _frame_chunk_offsets(bytes(data))
    data[chunks[5]:chunks[5] + 9] = b"\xff" * 9  # opcode and length destroyed
    path.write_bytes(bytes(data))
    r = rec.RecordingReader(path)
    assert as_tuples(r) == frames[:5] + frames[6:]
    s = r.summary()
    assert s.corrupt and s.damaged[0].reason == "corrupt record header" and s.frames_lost == {"V": 1}


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(where=st.floats(0.0, 1.0, exclude_max=True), bit=st.integers(0, 7))
def test_any_single_flipped_bit_never_crashes_and_loses_at_most_one_frame(tmp_path, where, bit):
    path = tmp_path / "flip.mcap"
    frames = make_frames(8, size=60)
    write(path, frames)
    data = bytearray(path.read_bytes())
    first = _frame_chunk_offsets(bytes(data))[0]
    pos = first + int(where * (len(data) - first))
    data[pos] ^= 1 << bit
    path.write_bytes(bytes(data))
    r = rec.RecordingReader(path)
    got = as_tuples(r)
    missing = [f for f in frames if f not in got]
    assert len(missing) <= 1 and [f for f in frames if f in got] == got
    s = r.summary()
    if missing:
        assert s.corrupt or s.truncated
        if s.corrupt:
            assert sum(s.frames_lost.values()) == 1


@pytest.mark.parametrize("content", [b"", rec.MCAP_MAGIC if hasattr(rec, "MCAP_MAGIC") else b"\x89MCAP0\r\n"])
def test_empty_and_magic_only_files_are_not_recordings(tmp_path, content):
    path = tmp_path / "empty.mcap"
    path.write_bytes(content)
    with pytest.raises(rec.RecordingError, match="holds no recording"):
        rec.RecordingReader(path)


# --- stamps: replay recomputes what the driver computed live ------------------------------------------------------
def test_replay_recomputes_the_live_stamps_bit_for_bit_per_radar(tmp_path):
    from radar_hal.protocol import encode_frame_message
    from radar_hal.timebase import FrameTimebase, FrameTiming, LinkModel

    rng = np.random.default_rng(5)
    payload = encode_frame_message(0, np.full((2, 2, 2, 32), 2048, np.uint16))
    link = LinkModel(readout_s=1e-4, latency_s=5e-4, bytes_per_s=1e6)
    live = {"H": FrameTimebase(), "V": FrameTimebase()}
    frames, stamps = [], []
    t = {"H": 10.0, "V": 10.004}
    for i in range(600):
        name = "HV"[i % 2]
        k = i // 2
        epoch = 1 if k < 200 else 2  # a trigger restart: the counter starts again
        number = (k if k < 200 else k - 200 + 3) % 65536
        timing = FrameTiming(epoch=epoch, frame_interval_s=0.011, acquisition_s=1e-3, link=link)
        arrival = t[name] + k * 0.011 + float(rng.exponential(4e-4)) + (0.2 if k == 100 else 0.0)
        frames.append((name, payload, arrival, number, timing))
        stamps.append(live[name].stamp(number, arrival, len(payload) + 6, timing))
    path = tmp_path / "t.mcap"
    with rec.RecordingWriter(path, radars={"H": {}, "V": {}}) as w:
        for name, p, arrival, number, timing in frames:
            w.write_frame(name, p, arrival, number, timing)
    replay = list(rec.RecordingReader(path).frames())
    assert [f.timestamp_s for f in replay] == stamps and [f.timing for f in replay] == [f[4] for f in frames]
    assert [f.frame.timestamp_s for f in replay] == stamps and [f.frame.arrival_s for f in replay] == \
        [f[2] for f in frames]
    only_v = list(rec.RecordingReader(path).frames("V"))  # one radar alone gets the same stamps
    assert [f.timestamp_s for f in only_v] == stamps[1::2]
    with pytest.raises(ValueError, match="timing"):
        with rec.RecordingWriter(tmp_path / "u.mcap", radars={"H": {}}) as w:
            w.write_frame("H", payload, 1.0, 0, {"epoch": 1})
