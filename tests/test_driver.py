"""Driver ↔ emulator over a real pseudo-terminal: full session, quirks, resync, unplug/replug, two radars."""
import logging
import threading
import time
from contextlib import contextmanager

import numpy as np
import pytest

from radar_hal import errors as E
from radar_hal.config import ChirpConfig
from radar_hal.driver import Position2Go
from radar_hal.emulator import Position2GoEmulator
from radar_hal.protocol import (AdcConfig, BandwidthPerSecond, FrameFormat, PayloadMessage, StatusMessage,
                                TargetList, decode_frame_message)
from radar_hal.streaming import StreamedFrame

FAST = ChirpConfig(chirps_per_frame=1, samples_per_chirp=32)


class CountingSource:
    """Frame source embedding a global acquisition counter in the first three codes (12 bits each)."""

    def __init__(self):
        self.count = 0

    def __call__(self, config, frame_number, t_s):
        c = self.count
        self.count += 1
        codes = np.full((config.chirps_per_frame, 2, 2, config.samples_per_chirp), 2048, np.uint16)
        codes[0, 0, 0, :3] = [c & 0xFFF, (c >> 12) & 0xFFF, (c >> 24) & 0xFFF]
        codes[0, 1, 1, -1] = frame_number & 0xFFF
        return codes

    @staticmethod
    def counter(frame: StreamedFrame) -> int:
        a, b, c = (int(x) for x in frame.frame.codes[0, 0, 0, :3])
        return a | b << 12 | c << 24


class EventLog(logging.Handler):
    """Sets an event when a log message containing ``text`` is emitted."""

    def __init__(self, text):
        super().__init__()
        self.text, self.event, self.lines = text, threading.Event(), []

    def emit(self, record):
        msg = record.getMessage()
        self.lines.append(msg)
        if self.text in msg:
            self.event.set()


@contextmanager
def rig(emu_kw=None, drv_kw=None, watch="device gone"):
    from radar_hal.pty_server import PtyServer

    src = CountingSource()
    emu = Position2GoEmulator(src, deaf_timeout_s=0.2, **(emu_kw or {}))
    log = logging.getLogger(f"test.p2g.{id(src)}")
    log.setLevel(logging.DEBUG)
    events = EventLog(watch)
    log.addHandler(events)
    with PtyServer(emu) as srv:
        kw = dict(timeout_s=0.5, deaf_timeout_s=0.3, reconnect_timeout_s=5.0, logger=log)
        kw.update(drv_kw or {})
        p = Position2Go(srv.device_path, **kw)
        try:
            yield srv, p, src, events
        finally:
            p.close()
            log.removeHandler(events)
        assert srv.error is None


def test_full_session_discover_info_configure_stream_1000_reset():
    with rig() as (srv, p, src, _):
        p.open()
        assert p.endpoints == {"RBAS": 1, "RADX": 2, "RFMC": 3, "RDPL": 4, "RIND": 5, "RP2G": 6, "RCAL": 7,
                               "RTDC": 8}
        fw = p.firmware_info()
        assert (fw.major, fw.minor, fw.build) == (1, 1, 0) and fw.description.startswith("Position2Go")
        info = p.device_info()
        assert (info.min_rf_khz, info.max_rf_khz, info.num_rx, info.hw_major, info.hw_minor) == \
            (24025000, 24225000, 2, 1, 2)
        assert p.frame_format() == FrameFormat(64, 16, 3, 2)
        assert p.pga_level() == 4 and p.chirp_duration_s() == pytest.approx(300e-6)
        assert p.min_frame_interval_s() == pytest.approx(0.011)
        assert p.fmcw_config().tx_power == 7 and p.adc_config().sample_rate_hz == 213_675
        assert p.driver_version().major == 1 and 20 < p.temperature_c() < 45 and p.tx_power_dbm() > 0

        p.set_duty_cycle(False)
        p.configure(FAST.with_(f_lower_hz=24.05e9, f_upper_hz=24.2e9), pga_level=5, tx_power=6)
        cfg = p.chirp_config()
        assert (cfg.samples_per_chirp, cfg.chirps_per_frame, cfg.num_rx) == (32, 1, 2)
        assert (cfg.f_lower_hz, cfg.f_upper_hz) == (24.05e9, 24.2e9)
        assert cfg.ramp_time_s == pytest.approx(300e-6) and cfg.fs_hz == pytest.approx(106_666)
        assert p.pga_level() == 5 and p.fmcw_config().tx_power == 6 and not p.duty_cycle_enabled()
        assert p.min_frame_interval_s() == pytest.approx(0.0015)

        frames = []
        for f in p.stream():
            frames.append(f)
            if len(frames) == 1000:
                break
        st = p.stats
        assert st.frames == 1000 and st.resyncs == 0 and st.bad_messages == 0 and st.reconnects == 0
        counters = [CountingSource.counter(f) for f in frames]
        assert all(b > a for a, b in zip(counters, counters[1:]))
        numbers = [f.frame.frame_number for f in frames]
        # Frames overwritten before the first fetch count as dropped too (the counter restarts at 0 with the
        # trigger); on a loaded machine the first 1.5 ms frame can be gone before the first request arrives.
        assert numbers[0] + sum(((b - a - 1) & 0xFFFF) for a, b in zip(numbers, numbers[1:])) == st.dropped
        arrivals = [f.arrival_s for f in frames]
        assert all(b >= a for a, b in zip(arrivals, arrivals[1:]))
        for f in frames[:50]:
            hdr, codes = decode_frame_message(f.payload)
            assert np.array_equal(codes, f.frame.codes) and f.frame.arrival_s == f.arrival_s
            assert f.frame.timestamp_s <= f.arrival_s - f.timing.acquisition_s / 2
            assert int(codes[0, 1, 1, -1]) == f.frame.frame_number & 0xFFF
        assert frames[0].frame.iq().shape == (2, 1, 32)

        p.reset_firmware()  # two OK statuses (quirk 5); the driver stays in sync
        assert p.frame_format() == FrameFormat(32, 1, 3, 2)
        assert p.stats.bad_messages == 0 and p.stats.resyncs == 0


def test_quirk6_fresh_board_is_busy_and_configure_stops_the_trigger():
    with rig() as (srv, p, src, _):
        with pytest.raises(E.BusyError) as info:
            p.set_frame_format(FrameFormat(32, 1, 3))
        assert info.value.code == 2 and info.value.endpoint == 1 and "busy" in str(info.value)
        p.configure(FAST)
        assert p.frame_format() == FrameFormat(32, 1, 3)


def test_quirk1_notifications_from_other_endpoints_are_accepted():
    with rig() as (srv, p, src, _):
        p.stop_trigger()
        p.set_frame_format(FrameFormat(128, 8, 3))
        assert p.notifications[("RADX", 0x01)] == AdcConfig(426_666, 12, 0)
        assert isinstance(p.notifications[("RFMC", 0x02)], BandwidthPerSecond)
        assert p.notifications[("RTDC", 0x02)] == TargetList(())
        assert p.notifications[("RBAS", 0x41)] == FrameFormat(128, 8, 3)
        msgs = p.request("RBAS", b"\x40")
        assert msgs == [PayloadMessage(1, FrameFormat(128, 8, 3).encode())]


def test_quirk11_failed_set_still_updates_notifications_and_raises():
    with rig() as (srv, p, src, _):
        p.stop_trigger()
        with pytest.raises(E.SampleRateOutOfRangeError):
            p.set_frame_format(FrameFormat(100, 8, 3))
        assert p.notifications[("RBAS", 0x41)] == FrameFormat(64, 16, 3)


def test_quirk12_endpoints_found_by_type_on_older_firmware():
    with rig(emu_kw={"firmware": "1.0.3"}) as (srv, p, src, _):
        assert p.endpoints == {"RBAS": 1, "RADX": 2, "RFMC": 3, "RIND": 4, "RP2G": 5, "RCAL": 6}
        p.configure(FAST.with_(num_rx=1), pga_level=2)
        assert p.pga_level() == 2
        assert p.chirp_config().num_rx == 2  # older firmware sends both antennas whatever the mask
        with pytest.raises(E.NotAPosition2Go, match="RTDC"):
            p.targets()
        with pytest.raises(E.InvalidPayloadError):
            p.fft_info()


def test_device_status_errors_carry_code_and_meaning():
    with rig() as (srv, p, src, _):
        p.stop_trigger()
        with pytest.raises(E.UnsupportedPgaGainError) as info:
            p.set_pga_level(9)
        assert info.value.endpoint == 6 and info.value.meaning == "unsupported PGA gain"
        with pytest.raises(E.UnsupportedFrameIntervalError):
            p.set_automatic_trigger(0.001)
        assert p.get_frame(wait=False) is not None  # manual mode: one acquisition
        with pytest.raises(E.InvalidPayloadError):  # quirk 3: exact lengths
            p.request("RBAS", b"\x40\x00")


def test_configure_verification_error_on_readback_mismatch():
    class Liar(Position2GoEmulator):
        def _frame_format_msg(self):
            return FrameFormat(256, 1, 3).encode()

    from radar_hal.pty_server import PtyServer
    with PtyServer(Liar(deaf_timeout_s=0.2)) as srv, Position2Go(srv.device_path, timeout_s=0.5) as p:
        with pytest.raises(E.VerificationError, match="frame format"):
            p.configure(FAST)


def test_garbage_and_partial_messages_to_host_mid_stream():
    rng = np.random.default_rng(7)
    # no 0x5B in the noise: without a CRC a random "5B ep code" is indistinguishable from a real status
    garbage = bytes(b for b in rng.integers(0, 256, 300, dtype=np.uint8).tobytes() if b != 0x5B)
    with rig() as (srv, p, src, _):
        p.configure(FAST)
        frames = []
        for f in p.stream():
            frames.append(f)
            if len(frames) == 20:
                srv.inject_to_host(garbage)
            if len(frames) == 40:
                srv.inject_to_host(bytes.fromhex("5A 01 10 00 AB CD"))
            if len(frames) == 60:
                srv.inject_to_host(bytes.fromhex("5A 01 FF FF 00"))
            if len(frames) == 100:
                break
        assert p.stats.bad_messages >= 3
        counters = [CountingSource.counter(f) for f in frames]
        assert all(b > a for a, b in zip(counters, counters[1:]))
        for f in frames:
            hdr, codes = decode_frame_message(f.payload)
            assert np.array_equal(codes, f.frame.codes)


@pytest.mark.parametrize("noise", [bytes.fromhex("00 01 02 03"), bytes.fromhex("5A 01")],
                         ids=["bad-start-deafens", "partial-header"])
def test_device_side_garbage_resync(noise):
    with rig() as (srv, p, src, _):
        p.open()
        srv.inject_to_device(noise)
        t0 = time.monotonic()
        assert p.frame_format() == FrameFormat(64, 16, 3)
        assert p.stats.resyncs >= 1
        assert time.monotonic() - t0 < 5


def test_unplug_mid_stream_reconnects_without_losing_or_duplicating_delivered_frames():
    with rig() as (srv, p, src, events):
        p.configure(ChirpConfig(chirps_per_frame=2, samples_per_chirp=32), pga_level=3)
        frames, before, after = [], threading.Event(), threading.Event()

        def on_frame(f):
            frames.append(f)
            if len(frames) == 30:
                before.set()
            if sum(1 for x in frames if x.session == 1) >= 30:
                after.set()

        p.start(on_frame)
        assert before.wait(10)
        srv.unplug()
        assert events.event.wait(10), events.lines
        srv.replug()
        assert after.wait(20), (p.stream_error, events.lines[-5:])
        assert srv.emulator.triggered  # streaming resumed with the automatic trigger, not manual fetches
        p.stop()
        assert p.stream_error is None
        assert p.stats.reconnects == 1 and srv.emulator.power_cycles == 1
        counters = [CountingSource.counter(f) for f in frames]
        assert all(b > a for a, b in zip(counters, counters[1:]))  # nothing re-delivered, order kept
        sessions = [f.session for f in frames]
        assert sessions == sorted(sessions) and set(sessions) == {0, 1}
        for f in frames:
            hdr, codes = decode_frame_message(f.payload)
            assert np.array_equal(codes, f.frame.codes)
        # the configuration was re-applied to the freshly powered board
        assert p.frame_format() == FrameFormat(32, 2, 3) and p.pga_level() == 3
        # the board's counter restarted with the new trigger run: the stamps follow (a new epoch of the time base)
        # (a stamp of the old run's fit would be off by the reconnect's whole duration, ≥ tens of ms)
        err = stamp_errors_s(srv.emulator, frames)
        after = np.array([f.session == 1 for f in frames])
        assert np.median(np.abs(err[after])) < 2e-3 and len({f.timing.epoch for f in frames}) >= 2
        settled = err[after][10:]  # the first frames of a run come late (and are stamped no earlier than that)
        assert np.percentile(np.abs(settled - np.median(settled)), 90) < 0.5e-3


def test_two_radars_stream_at_once():
    with rig() as (srv_h, h, _, _), rig() as (srv_v, v, _, _):
        h.configure(FAST)
        v.configure(FAST)
        got = {"H": [], "V": []}
        done = {k: threading.Event() for k in got}

        def collector(name):
            def cb(f):
                got[name].append(f)
                if len(got[name]) >= 100:
                    done[name].set()
            return cb

        h.start(collector("H"))
        v.start(collector("V"))
        assert done["H"].wait(10) and done["V"].wait(10)
        h.stop()
        v.stop()
        assert h.stream_error is None and v.stream_error is None
        assert h.stats.frames >= 100 and v.stats.frames >= 100
        # stopped streams leave the trigger off: a set command is accepted
        h.set_frame_format(FrameFormat(64, 1, 3))


def test_stream_interval_is_raised_to_the_device_minimum():
    with rig() as (srv, p, src, _):
        p.configure(FAST)
        it = p.stream(frame_interval_s=1e-4)
        next(it)
        assert srv.emulator.s.trigger_us == srv.emulator.min_frame_interval_us()
        it.close()
        assert srv.emulator.s.trigger_us == 0


def test_not_a_position2go():
    # loop:// echoes the request back: a payload message but never a status
    p = Position2Go("loop://", timeout_s=0.1, deaf_timeout_s=0.1, reconnect=False)
    t0 = time.monotonic()
    with pytest.raises(E.NotAPosition2Go):
        p.open()
    assert time.monotonic() - t0 < 3 and not p.is_open


def test_missing_port_raises_the_port_error():
    import serial
    with pytest.raises(serial.SerialException):
        Position2Go("/nonexistent/ttyACM9", timeout_s=0.1).open()


def test_device_that_never_returns_gives_device_gone():
    with rig(drv_kw={"reconnect_timeout_s": 0.3}) as (srv, p, src, events):
        p.open()
        srv.unplug()
        t0 = time.monotonic()
        with pytest.raises(E.DeviceGone):
            p.frame_format()
        assert time.monotonic() - t0 < 3


def test_constructor_validates():
    with pytest.raises(ValueError, match="timeout_s"):
        Position2Go("loop://", timeout_s=0)
    with pytest.raises(ValueError, match="retries"):
        Position2Go("loop://", retries=-1)
    with pytest.raises(ValueError, match="pga_level"):
        Position2Go("loop://").configure(pga_level=9)


def test_status_message_type_is_exported():
    assert StatusMessage(1, 0).ok


def test_configure_during_a_stream_restarts_the_trigger():
    with rig() as (srv, p, src, _):
        p.configure(FAST)
        it = p.stream()
        next(it)
        p.configure(FAST, pga_level=2)
        assert srv.emulator.triggered and srv.emulator.s.pga_level == 2
        assert next(it).frame.num_samples == 32
        it.close()
        assert not srv.emulator.triggered


def test_quirk7_frame_with_wrong_length_is_counted_and_skipped():
    class ShortFrames(Position2GoEmulator):
        def _emit(self, tag_or_ep, payload):
            if payload[0] == 0x00 and len(payload) > 18 and self.frames_sent % 3 == 1:
                payload = payload[:-1]  # length no longer matches the header
            super()._emit(tag_or_ep, payload)

    from radar_hal.pty_server import PtyServer
    with PtyServer(ShortFrames(deaf_timeout_s=0.2)) as srv, Position2Go(srv.device_path, timeout_s=0.5) as p:
        p.configure(FAST)
        frames = []
        for f in p.stream():
            frames.append(f)
            if len(frames) == 20:
                break
        assert p.stats.bad_messages >= 9 and p.stats.resyncs == 0
        assert all(len(f.payload) == 18 + 2 * 2 * 32 * 3 // 2 for f in frames)


def test_stop_from_the_callback_and_restart():
    with rig() as (srv, p, src, _):
        p.configure(FAST)
        seen, ended = [], threading.Event()

        def cb(f):
            seen.append(f)
            if len(seen) == 5:
                p.stop()
                ended.set()

        p.start(cb)
        assert ended.wait(10)
        p.stop()  # joins if still running; no deadlock from the callback's own stop()
        assert len(seen) == 5 and p.stream_error is None
        again = threading.Event()
        p.start(lambda f: again.set())
        assert again.wait(10)
        p.stop()


@pytest.mark.parametrize("depth", [0, 1])
def test_pipelined_request_rides_through_a_host_stall_of_2_5_frame_intervals(depth):
    """At a 200 ms interval one consumer stall of 500 ms after a frame: with a request queued ahead the board
    still holds the next request when the frames become ready, so nothing is lost; one request at a time loses
    a frame (the stall outlasts the two intervals until the next-but-one frame overwrites it)."""
    with rig(drv_kw={"pipeline_depth": depth}) as (srv, p, src, _):
        p.configure(FAST)
        it = p.stream(frame_interval_s=0.2)
        numbers = []
        for k in range(6):
            numbers.append(next(it).frame.frame_number)
            if k == 2:
                time.sleep(0.5)
        it.close()
        lost = sum((b - a - 1) & 0xFFFF for a, b in zip(numbers, numbers[1:]))
        assert p.stats.dropped == lost and p.stats.frames == 6
        assert (lost == 0) if depth else (lost >= 1), numbers
        assert srv.emulator.frames_overwritten == lost
        # the queued request was read out when the stream closed: the next exchange gets its own reply
        assert not srv.emulator.triggered and p.frame_format() == FrameFormat(32, 1, 3)


def test_stats_count_only_delivered_frames_when_stop_discards_one():
    with rig() as (srv, p, src, _):
        p.configure(FAST)
        seen, enough = [], threading.Event()

        def cb(f):
            seen.append(f)
            if len(seen) >= 10:
                enough.set()

        p.start(cb)
        assert enough.wait(10)
        p.stop()  # the stream thread is usually waiting for a frame here: that one is fetched and discarded
        assert p.stream_error is None and p.stats.frames == len(seen)


def test_queries_while_streaming_keep_frames_in_order():
    with rig() as (srv, p, src, _):
        p.configure(FAST)
        it = p.stream()
        frames = [next(it)]
        for _ in range(20):
            assert p.pga_level() == 4  # answered after the stream's queued get-frame requests
            frames.append(next(it))
        it.close()
        counters = [CountingSource.counter(f) for f in frames]
        assert all(b > a for a, b in zip(counters, counters[1:]))
        assert p.stats.frames == len(frames) and p.stats.bad_messages == 0


def test_automatic_pipeline_depth_covers_a_300ms_stall_within_the_byte_budget():
    from radar_hal.streaming import PIPELINE_MAX_BYTES, PIPELINE_MAX_DEPTH

    p = Position2Go("/nonexistent")  # never opened
    assert p.effective_pipeline_depth() == 0  # no trigger running
    p._trigger_us = 25_000
    assert p.effective_pipeline_depth() == 11  # (11 + 1) × 25 ms ≥ 300 ms
    p._trigger_us = 11_000
    assert p.effective_pipeline_depth() == 27
    p._trigger_us = 1_000
    assert p.effective_pipeline_depth() == PIPELINE_MAX_DEPTH == 32
    p._trigger_us, p._frame_bytes = 11_000, 24_600  # the largest frame: within the byte budget
    assert p.effective_pipeline_depth() == PIPELINE_MAX_BYTES // 24_600 - 1 == 9
    p._trigger_us = 1_000_000
    assert p.effective_pipeline_depth() == 1
    assert Position2Go("/nonexistent", pipeline_depth=0).effective_pipeline_depth() == 0
    with pytest.raises(ValueError, match="pipeline_depth"):
        Position2Go("/nonexistent", pipeline_depth=-1)


def test_frames_overwritten_before_the_first_fetch_count_as_dropped():
    with rig(drv_kw={"pipeline_depth": 0}) as (srv, p, src, _):
        p.configure(FAST)
        p.set_automatic_trigger(0.05)
        srv.emulator.clock = lambda: time.monotonic() + 0.12  # the host asks 120 ms after the start: frame 1 due
        f = p.get_frame(wait=True)
        assert f.frame.frame_number >= 1 and p.stats.dropped == f.frame.frame_number


def test_bytes_queued_before_the_host_closed_do_not_reach_the_next_open():
    """A real /dev/ttyACM* flushes on last close: a reply the host never read must not greet the next open."""
    import serial
    from radar_hal.pty_server import PtyServer
    from radar_hal.protocol import Rbas, encode_payload_message
    emu = Position2GoEmulator(deaf_timeout_s=0.2)
    with PtyServer(emu) as srv:
        with serial.Serial(srv.device_path, timeout=2.0) as port:
            sent = srv.bytes_to_host
            port.write(encode_payload_message(0, b"\x00"))  # query endpoints; never read the reply
            deadline = time.monotonic() + 2.0
            while srv.bytes_to_host == sent and time.monotonic() < deadline:  # until it sits in the pty
                threading.Event().wait(0.001)
            assert srv.bytes_to_host > sent
            closes = srv.host_closes
        deadline = time.monotonic() + 2.0
        while srv.host_closes == closes and time.monotonic() < deadline:  # the server saw the close
            threading.Event().wait(0.001)
        assert srv.host_closes == closes + 1
        with serial.Serial(srv.device_path, timeout=0.3) as port:
            assert port.read(64) == b""  # nothing stale
            port.write(encode_payload_message(1, Rbas.set_automatic_trigger(0)))
            reply = port.read(4)
            assert reply == bytes([0x5B, 0x01, 0x00, 0x00])  # the reply to *this* request, in step


def test_frames_missed_while_a_board_is_lost_count_as_dropped_and_the_loss_is_visible():
    with rig(watch="board lost") as (srv, p, src, events):
        p.configure(ChirpConfig(chirps_per_frame=1, samples_per_chirp=32))
        interval = 0.02
        got, resumed = threading.Event(), threading.Event()
        frames = []

        def on_frame(f):
            frames.append(f)
            if len(frames) == 10:
                got.set()
            if f.session == 1:
                resumed.set()
        p.start(on_frame, frame_interval_s=interval)
        assert got.wait(10)
        assert p.lost_for_s is None
        dropped_before = p.stats.dropped
        srv.unplug()
        assert events.event.wait(10), events.lines
        # while the board is away its frames are being missed: the count grows and the loss is visible
        deadline = time.monotonic() + 5
        while (p.stats.dropped - dropped_before) < 5 and time.monotonic() < deadline:
            threading.Event().wait(0.01)
        lost = p.lost_for_s
        assert lost is not None and lost > 0
        assert p.stats.dropped - dropped_before >= 5
        missed_while_lost = p.stats.dropped - dropped_before
        srv.replug()
        assert resumed.wait(20), events.lines[-5:]
        p.stop()
        assert p.lost_for_s is None
        # the outage stays counted after the reconnect (about outage / interval frames), and never shrinks
        assert p.stats.dropped - dropped_before >= missed_while_lost


def test_progress_line_says_which_board_is_lost():
    import io
    from mifly.cli.radar_capture import _Progress
    out = io.StringIO()
    prog = _Progress(10.0, stream=out, clock=iter([0.0, 2.0, 3.0]).__next__)
    prog.update({"H": 100, "V": 90}, {"H": 0, "V": 12}, lost={"H": None, "V": 1.5})
    line = out.getvalue()
    assert "V: 90 frames" in line and "12 dropped  BOARD LOST 1.5 s, reconnecting" in line
    assert "H: 100 frames" in line and line.count("BOARD LOST") == 1


# --- time base: stamps against the emulator's true acquisition instants -------------------------------------------
def stamp_errors_s(emu, frames):
    """timestamp_s − true acquisition mid-point of each delivered frame: its acquisition is the latest one sent
    with its frame number before the frame arrived."""
    sent = {}
    for a in emu.acquisitions:
        sent.setdefault(a.frame_number, []).append(a)
    out = []
    for f in frames:
        acq = [a for a in sent[f.frame.frame_number] if a.sent_s <= f.arrival_s][-1]
        out.append(f.frame.timestamp_s - acq.mid_s)
    return np.array(out)


def test_stamps_are_the_acquisition_mid_points_through_a_jittery_link_and_a_stall():
    from radar_hal.timebase import LinkModel

    link = dict(link_bytes_per_s=600_000.0, link_latency_s=0.5e-3)
    emu_kw = dict(readout_s=0.3e-3, clock_drift_ppm=40.0, link_jitter_s=1e-3, seed=3, **link)
    model = LinkModel(readout_s=0.3e-3, latency_s=0.5e-3, bytes_per_s=600_000.0)
    with rig(emu_kw=emu_kw, drv_kw={"link": model}) as (srv, p, src, _):
        p.configure(ChirpConfig(chirps_per_frame=4, samples_per_chirp=64))
        frames = []
        for f in p.stream():
            frames.append(f)
            if len(frames) == 150:
                time.sleep(0.1)  # the host stalls: frames queue up in the pty and arrive late, in a burst
            if len(frames) == 400:
                break
    # This test's emulator shares the interpreter (and 2 busy cores) with the driver, so the quickest path from
    # board to stamp has a floor of a few tenths of a ms that no link model knows (hw_docs/frames.md §8: what
    # RadarCalibration.latency_s calibrates); benchmarks/bench_timebase.py measures with the boards in their own
    # processes. Here: the stall and the link's jitter are gone, apart from the first frames of the stream.
    err = stamp_errors_s(srv.emulator, frames)
    naive = np.array([f.arrival_s - f.timing.offset_s(len(f.payload) + 6) for f in frames]) - (
        np.array([f.frame.timestamp_s for f in frames]) - err)
    assert np.percentile(naive, 99) > 0.05  # the stall was there
    assert 0 <= np.median(err) < 1e-3 and np.percentile(np.abs(err[20:]), 95) < 1.5e-3, np.percentile(err, [50, 95])
    assert np.percentile(np.abs(err[20:] - np.median(err)), 90) < 0.5e-3 < np.percentile(naive - np.median(err), 90)
    assert {f.timing.epoch for f in frames} == {frames[0].timing.epoch} and frames[0].timing.link == model
