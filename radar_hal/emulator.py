"""Device side of the Position2Go host protocol: a byte-in/byte-out emulator with an injectable clock (no I/O).

It behaves as position2go-protocol.md documents the board: automatic trigger running at power-on (150 ms),
BUSY while triggered, exact payload-length checks, change notifications before the status, the status codes,
the deaf (CONFUSED) state after a framing error, 12-bit packing, frame timing from the chirp configuration and
the min frame interval. Points the fact sheet leaves open (§13) are constructor options; hw_docs/position2go.md
lists them. ``radar_hal.pty_server.PtyServer`` serves an emulator on a pseudo-terminal.

Frame timing: with the automatic trigger started at t0 with interval T (T·(1 + clock_drift_ppm·1e-6) on this
board's crystal), frame k (k = 0, 1, …; frame number k mod 2^16) is acquired from t0 + (k+1)·T − A to
t0 + (k+1)·T (A = chirps × chirp period) and is ready ``readout_s`` later; ``acquisitions`` logs each sent frame's
true instants. A USB-like link (``link_bytes_per_s``, ``link_latency_s``, ``link_jitter_s``) holds each message
back until it would have finished arriving at the host; by default the link is instantaneous.
"Get frame data" sends the newest ready frame not sent yet; frames not fetched before the next one is ready are
overwritten. With wait=1 and nothing new, the reply waits for the
next frame and sends exactly that one (last sent + 1) even if this emulator wakes up late for it; meanwhile host
bytes are queued (the firmware busy-waits). The emulator's own lateness in sending a frame also delays the host's
next request; that request is judged at the time it would have come from a board without that delay (``_lag_s``),
so the emulator's scheduling never overwrites a frame a real board would have delivered. ``prepare_next_frame()``
synthesizes the next frame ahead of its ready time, so that synthesis time does not delay it.
"""
from __future__ import annotations

import collections
import math
import struct
import time
from dataclasses import dataclass, field
from typing import Callable, NamedTuple

import numpy as np

from .config import ChirpConfig
from .protocol.frame_message import encode_frame_message
from .protocol.framing import PAYLOAD_START, TAIL, encode_payload_message, encode_status_message
from .protocol.messages import (ENDPOINT_TYPES, AdcCalibration, AdcConfig, AlgoCalibration, BandwidthPerSecond,
                                ChirpDuration, DeviceInfo, DopplerConfig, DriverVersion, DspSettings, EndpointInfo,
                                EndpointList, FftInfo, FirmwareInfo, FlagState, FmcwConfig, FrameFormat,
                                MinFrameInterval, PgaLevel, RangeThreshold, Target, TargetList, Temperature,
                                TxPower)

FrameSource = Callable[[ChirpConfig, int, float], np.ndarray]

DESCRIPTION = "Position2Go BGT24MTR12 Demo Radar Board"
LAYOUT_8 = ("RBAS", "RADX", "RFMC", "RDPL", "RIND", "RP2G", "RCAL", "RTDC")
LAYOUT_6 = ("RBAS", "RADX", "RFMC", "RIND", "RP2G", "RCAL")
RF_MIN_KHZ, RF_MAX_KHZ = 24_025_000, 24_225_000
CHIRP_OVERHEAD_US = 200  # PLL ramp-down + steady state per chirp
# TX power level → dB relative to level 7 (BGT24MTR12: 0 = −9 dB, 6 = −0.4 dB); levels 1…5 interpolated.
_TX_REL_DB = (-9.0, -7.3, -5.6, -3.9, -2.5, -1.3, -0.4, 0.0)

OK, BUSY, FRAME_TIMEOUT, BAD_INTERVAL, NO_ANTENNA, NO_SENSOR, BAD_FORMAT = 0, 2, 4, 5, 6, 7, 8
FREQ_RANGE, TX_RANGE, SIGNAL_PART, PARAM_RANGE, BAD_DIRECTION = 9, 0x0A, 0x0B, 0x0C, 0x20
RATE_RANGE, BAD_RESOLUTION, BAD_PGA, UNAVAILABLE, INVALID = 0x50, 0x51, 0x52, 0x8000, 0xFFFF
_PENDING = object()


class Acquisition(NamedTuple):
    """When a frame that was sent was really acquired (this emulator's clock, s): the truth the host estimates."""

    run: int  # trigger run (counts trigger starts and power-ups; -1 for a manual acquisition)
    index: int  # frame index in its run (frame number = index mod 2^16); -1 for a manual acquisition
    frame_number: int
    start_s: float  # first chirp starts
    mid_s: float  # acquisition mid-point: start + chirps × chirp period / 2
    ready_s: float  # last chirp ended + readout: the frame can go out
    sent_s: float  # this emulator put the message out (≥ ready_s: its own scheduling)
    arrival_s: float  # the link delivered the message's last byte (= sent_s on an instantaneous link)


class Overwrite(NamedTuple):
    """Automatic-trigger frames overwritten before the host fetched them, as the emulator saw it (its clock, s)."""

    first: int  # index of the first overwritten frame (frame number = index mod 2^16)
    count: int
    request_s: float  # when the get-frame request that came too late was handled
    lag_s: float  # this emulator's own delay credited to the host (request judged at request_s - lag_s)
    previous_sent_s: float  # when the frame before was sent


class TestPattern:
    """Built-in seeded frame source: one tone per RX (RX2 phase-shifted) around mid-scale, plus a small
    per-frame dither. Cheap: a cached base pattern per frame shape plus an integer dither."""

    __test__ = False  # not a pytest class

    def __init__(self, seed: int = 0, *, tone_bin: int = 5, amplitude: float = 600.0, rx_phase_rad: float = 0.7):
        self.seed, self.tone_bin, self.amplitude, self.rx_phase_rad = seed, tone_bin, amplitude, rx_phase_rad
        self._rng = np.random.default_rng(seed)
        self._base: dict[tuple[int, int], np.ndarray] = {}

    def __call__(self, config: ChirpConfig, frame_number: int, t_s: float) -> np.ndarray:
        key = (config.chirps_per_frame, config.samples_per_chirp)
        base = self._base.get(key)
        if base is None:
            c, n = key
            rng = np.random.default_rng(self.seed)
            ph = 2 * np.pi * self.tone_bin * np.arange(n) / n
            cube = np.empty((c, 2, 2, n))
            for rx in range(2):
                z = self.amplitude * np.exp(1j * (ph + rx * self.rx_phase_rad))
                cube[:, rx, 0, :] = 2048 + z.real
                cube[:, rx, 1, :] = 2048 + z.imag
            cube += rng.normal(0.0, 8.0, cube.shape)
            base = np.clip(np.rint(cube), 0, 4095).astype(np.uint16)
            self._base[key] = base
        return base + self._rng.integers(0, 4, base.shape, dtype=np.uint16)


@dataclass
class _DeviceState:
    """Everything a power cycle resets."""

    samples: int = 64
    chirps: int = 16
    rx_mask: int = 3
    signal_part: int = 2
    chirp_time_us: float = 300.0
    adc_rate_hz: int = 213_675
    adc_resolution: int = 12
    adc_post_cal: int = 0
    lower_khz: int = RF_MIN_KHZ
    upper_khz: int = RF_MAX_KHZ
    direction: int = 0
    tx_power: int = 7
    pga_level: int = 4
    duty_cycle: int = 1
    lna: int = 1
    doppler_khz: int = 24_120_000
    doppler_tx_power: int = 7
    trigger_us: int = 150_000
    trigger_t0: float = 0.0
    last_sent: int = -1
    frame_counter: int = 0
    temp_milli_c: int = 31_000
    last_reported_temp: int | None = None
    adc_cal: dict = field(default_factory=dict)
    algo_cal: dict = field(default_factory=dict)
    dsp: DspSettings = field(default_factory=DspSettings)
    last_codes: np.ndarray | None = None
    prepared: tuple | None = None  # (key, codes, frame payload) synthesized ahead by prepare_next_frame


class Position2GoEmulator:
    """A Position2Go as seen from the USB port.

    Use: ``receive(bytes)`` with what the host wrote, ``poll()`` to let time pass, ``read_output()`` for the
    bytes the device sends; ``next_deadline()`` is the clock time at which ``poll()`` will have work.
    ``process(bytes)`` does all three. ``power_cycle()`` models unplug/replug. ``prepare_next_frame()`` (call
    when idle) synthesizes the next frame ahead. ``frames_sent``, ``frames_overwritten`` (never fetched: the host
    was late) and ``host_late_max_s`` count what the host saw.

    Args:
        frame_source: ``(config, frame_number, t_s) -> uint16 (chirps, 2, 2, samples)`` with both antennas
            (the hardware samples all four channels; the emulator selects by rx_mask). ``t_s`` is the
            emulator-clock time the frame became ready. None → ``TestPattern(seed)``.
        clock: monotonic clock, s.
        deaf_timeout_s: inter-byte / CONFUSED-exit silence timeout (10 s on the board).
        firmware: version string "major.minor.build"; ≥ 1.1.0 selects the newer ("RangeDoppler") generation.
        endpoints: 8 (RangeDoppler layout) or 6 (older layout); None → 8 for the newer generation, 6 otherwise.
        temperature_mode: "on_change" (newer) or "every_frame" (older): when a temperature message follows a
            frame. None → by generation.
        adc_notify_on_frame_format: newer firmware also sends the ADC config after set-frame-format.
        fft_info: whether RBAS 0x42 exists (newer firmware). None → by generation.
        rx_mask_selection: send only the selected antenna for rx_mask 1/2 (newer) or always both (older).
        rx_mask_zero: "accept" (stored; frames then hold both antennas) or "reject" (status 0x0006).
        rx_buffer_bytes: device receive buffer; longer host payloads → status 0x0006 (512 B on 2016-2021 FW).
        algorithm_time_us: added to the min frame interval (12 000 µs when the FMCW-algorithm build flag is set).
        reset_hook: "empty" (two OK statuses, nothing resets: the P2G behaviour), "reboot" (one OK status, then
            the device state returns to power-on) or None (status 0xFFFF).
        boot_trigger_us: automatic-trigger interval at power-on (0 = not running).
        boot_adc_rate_hz: ADC rate reported before the first set-frame-format (213 675 Hz).
        targets: target records the RTDC endpoint reports.
        doppler_build: a Doppler firmware build (set-frame-format requires 1 chirp).
        readout_s: end of a frame's last chirp → the frame is ready to go out, s (not known for the board).
        clock_drift_ppm: this board's crystal error: its trigger interval is T·(1 + ppm·1e-6) on ``clock``.
        link_bytes_per_s: USB-like link throughput: a message takes len/rate to go through (None = no time).
        link_latency_s: fixed delay of every message through the link, s.
        link_jitter_s: extra delay of each message, uniform in [0, link_jitter_s), s (seeded).
        seed: seeds the built-in frame source, the temperature drift and the link jitter.
    """

    def __init__(self, frame_source: FrameSource | None = None, *, clock: Callable[[], float] = time.monotonic,
                 deaf_timeout_s: float = 10.0, firmware: str = "1.1.0", endpoints: int | None = None,
                 temperature_mode: str | None = None, adc_notify_on_frame_format: bool | None = None,
                 fft_info: bool | None = None, rx_mask_selection: bool | None = None,
                 rx_mask_zero: str = "accept", rx_buffer_bytes: int = 512, algorithm_time_us: int = 0,
                 reset_hook: str | None = "empty", boot_trigger_us: int = 150_000,
                 boot_adc_rate_hz: int = 213_675, targets: tuple[Target, ...] = (), doppler_build: bool = False,
                 description: str = DESCRIPTION, seed: int = 0, readout_s: float = 0.0,
                 clock_drift_ppm: float = 0.0, link_bytes_per_s: float | None = None, link_latency_s: float = 0.0,
                 link_jitter_s: float = 0.0):
        try:
            self.version = tuple(int(x) for x in firmware.split("."))
            if len(self.version) != 3:
                raise ValueError
        except ValueError:
            raise ValueError(f"firmware must be 'major.minor.build', got {firmware!r}") from None
        newer = self.version >= (1, 1, 0)
        self.generation = "newer" if newer else "older"
        if endpoints is None:
            endpoints = 8 if newer else 6
        if endpoints not in (6, 8):
            raise ValueError(f"endpoints must be 6 or 8, got {endpoints!r}")
        self.layout = LAYOUT_8 if endpoints == 8 else LAYOUT_6
        if doppler_build and endpoints == 6:
            self.layout = ("RBAS", "RADX", "RDPL", "RIND", "RP2G", "RCAL")
        self.temperature_mode = temperature_mode or ("on_change" if newer else "every_frame")
        if self.temperature_mode not in ("on_change", "every_frame"):
            raise ValueError(f"temperature_mode must be 'on_change' or 'every_frame', got {temperature_mode!r}")
        self.adc_notify_on_frame_format = newer if adc_notify_on_frame_format is None else adc_notify_on_frame_format
        self.fft_info = newer if fft_info is None else fft_info
        self.rx_mask_selection = newer if rx_mask_selection is None else rx_mask_selection
        if rx_mask_zero not in ("accept", "reject"):
            raise ValueError(f"rx_mask_zero must be 'accept' or 'reject', got {rx_mask_zero!r}")
        self.rx_mask_zero = rx_mask_zero
        if reset_hook not in ("empty", "reboot", None):
            raise ValueError(f"reset_hook must be 'empty', 'reboot' or None, got {reset_hook!r}")
        self.reset_hook = reset_hook
        if not (deaf_timeout_s > 0 and math.isfinite(deaf_timeout_s)):
            raise ValueError(f"deaf_timeout_s must be a positive number, got {deaf_timeout_s!r}")
        self.deaf_timeout_s = float(deaf_timeout_s)
        if not 1 <= rx_buffer_bytes <= 0xFFFF:
            raise ValueError(f"rx_buffer_bytes must be within 1…65535, got {rx_buffer_bytes!r}")
        self.rx_buffer_bytes = rx_buffer_bytes
        self.algorithm_time_us = int(algorithm_time_us)
        for name, v, lo, hi in (("readout_s", readout_s, 0.0, 1.0), ("clock_drift_ppm", clock_drift_ppm, -1e4, 1e4),
                                ("link_latency_s", link_latency_s, 0.0, 1.0),
                                ("link_jitter_s", link_jitter_s, 0.0, 1.0)):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and lo <= v <= hi):
                raise ValueError(f"{name} must be a number within {lo}…{hi}, got {v!r}")
        if link_bytes_per_s is not None and (isinstance(link_bytes_per_s, bool)
                                             or not isinstance(link_bytes_per_s, (int, float))
                                             or not (math.isfinite(link_bytes_per_s) and link_bytes_per_s > 0)):
            raise ValueError(f"link_bytes_per_s must be a positive number or None, got {link_bytes_per_s!r}")
        self.readout_s, self.clock_drift_ppm = float(readout_s), float(clock_drift_ppm)
        self.link_bytes_per_s, self.link_latency_s = link_bytes_per_s, float(link_latency_s)
        self.link_jitter_s = float(link_jitter_s)
        self._link_on = link_bytes_per_s is not None or link_latency_s > 0 or link_jitter_s > 0
        self._link_rng = np.random.default_rng([seed, 0x11E])
        self._link: collections.deque[tuple[float, bytes]] = collections.deque()  # (arrival time, message)
        self._link_free_s = -math.inf  # when the link has finished sending what it was given
        self._send_since_s: float | None = None
        self._put_arrival_s = -math.inf
        self.acquisitions: collections.deque[Acquisition] = collections.deque(maxlen=1 << 17)
        self.trigger_runs = 0
        self.boot_trigger_us = int(boot_trigger_us)
        self.boot_adc_rate_hz = int(boot_adc_rate_hz)
        self.targets = tuple(targets)
        self.doppler_build = doppler_build
        self.description = description
        self.clock = clock
        self.frame_source = frame_source if frame_source is not None else TestPattern(seed)
        self._temp_rng = np.random.default_rng(seed + 1)
        self.power_cycles = 0
        self.frames_sent = 0
        self.frames_overwritten = 0  # automatic-trigger frames never sent because the host fetched a newer one
        self.host_late_max_s = 0.0  # longest a get-frame request came after the first frame it let be overwritten
        self.overwrites: collections.deque[Overwrite] = collections.deque(maxlen=1000)  # the latest ones
        self.handlers = {"RBAS": self._rbas, "RADX": self._radx, "RFMC": self._rfmc, "RDPL": self._rdpl,
                         "RIND": self._rind, "RP2G": self._rp2g, "RCAL": self._rcal, "RTDC": self._rtdc}
        self._out = bytearray()
        self.power_cycle(count=False)

    # --- lifecycle ----------------------------------------------------------------------------------------
    def power_cycle(self, *, count: bool = True) -> None:
        """Return to the power-on state (what unplugging a USB-powered board does)."""
        now = self.clock()
        self.s = _DeviceState(adc_rate_hz=self.boot_adc_rate_hz, trigger_us=self.boot_trigger_us, trigger_t0=now)
        self._rx_state = "IDLE"
        self._rx = bytearray()
        self._rx_need = 4
        self._last_rx_t = now
        self._pending: tuple[float, int, str, float] | None = None  # (ready time, endpoint, kind, request time)
        self._lag_s = 0.0
        self._last_sent_s = -math.inf
        self._manual_start_s = now
        self._inbox = bytearray()
        self._out.clear()
        self._link.clear()
        self._link_free_s = -math.inf
        if self.triggered:
            self.trigger_runs += 1
        if count:
            self.power_cycles += 1

    @property
    def state(self) -> str:
        """Receive state: IDLE, HEADER, PAYLOAD, TAIL, CONFUSED, or BUSY_WAIT (blocking get-frame)."""
        return "BUSY_WAIT" if self._pending else self._rx_state

    @property
    def endpoint_numbers(self) -> dict[str, int]:
        return {tag: k for k, tag in enumerate(self.layout, start=1)}

    # --- byte interface -----------------------------------------------------------------------------------
    def process(self, data: bytes = b"") -> bytes:
        if data:
            self.receive(data)
        self.poll()
        return self.read_output()

    def read_output(self) -> bytes:
        """The bytes that have reached the host by now (all of them, on an instantaneous link)."""
        if self._link:
            now = self.clock()
            while self._link and self._link[0][0] <= now:
                self._out += self._link.popleft()[1]
        out = bytes(self._out)
        self._out.clear()
        return out

    def next_deadline(self) -> float | None:
        """Clock time at which ``poll()`` has something to do (frame ready, inter-byte timeout) or ``read_output()``
        has more bytes (the link delivers a message), or None."""
        due = self._link[0][0] if self._link else None
        if self._pending:
            t = self._pending[0]
        elif self._rx_state in ("HEADER", "PAYLOAD", "TAIL", "CONFUSED"):
            t = self._last_rx_t + self.deaf_timeout_s
        else:
            return due
        return t if due is None else min(t, due)

    def poll(self) -> None:
        now = self.clock()
        while self._pending and now >= self._pending[0]:  # queued requests may be due at once
            ready, ep, kind, requested = self._pending
            self._pending = None
            self._complete_frame(ep, kind, now)
            if kind == "auto":  # sent when it did, not when the board would have (the frame ready, the host asking)
                self._lag_s = self._last_sent_s - max(ready, requested)
            self._status(ep, OK)
            if self._inbox:
                data = bytes(self._inbox)
                self._inbox.clear()
                self._consume(data, now)
        if not self._pending:
            self._expire(now)

    def receive(self, data: bytes) -> None:
        """Bytes the host wrote, arriving now."""
        now = self.clock()
        if self._pending:
            self.poll()
        if self._pending:
            self._inbox += data
            return
        self._consume(data, now)

    def _expire(self, now: float) -> None:
        if self._rx_state == "IDLE" or now - self._last_rx_t < self.deaf_timeout_s:
            return
        if self._rx_state != "CONFUSED":
            self._status(0, 0x0001)
        self._rx_state, self._rx, self._rx_need = "IDLE", bytearray(), 4

    def _consume(self, data: bytes, now: float) -> None:
        self._expire(now)
        i, n = 0, len(data)
        while i < n:
            if self._pending:
                self._inbox += data[i:]
                break
            if self._rx_state == "CONFUSED":
                break
            if self._rx_state == "IDLE":
                self._rx_state = "HEADER"
            take = min(self._rx_need - len(self._rx), n - i)
            self._rx += data[i:i + take]
            i += take
            if len(self._rx) == self._rx_need:
                self._advance()
        self._last_rx_t = now

    def _confuse(self, code: int) -> None:
        self._status(0, code)
        self._rx_state, self._rx = "CONFUSED", bytearray()

    def _advance(self) -> None:
        rx = self._rx
        if self._rx_state == "HEADER":
            start, ep, length = struct.unpack("<BBH", rx)
            if start != PAYLOAD_START:
                return self._confuse(0x0002)
            if ep > len(self.layout):
                return self._confuse(0x0003)
            if length == 0:
                return self._confuse(0x0005)
            if length > self.rx_buffer_bytes:
                return self._confuse(0x0006)
            self._rx_state, self._rx_need = "PAYLOAD", 4 + length + 2
            if length + 6 > len(rx):
                return
        if len(rx) < self._rx_need:
            return
        if rx[-2:] != TAIL:
            return self._confuse(0x0007)
        ep = rx[1]
        payload = bytes(rx[4:-2])
        self._rx_state, self._rx, self._rx_need = "IDLE", bytearray(), 4
        self._dispatch(ep, payload)

    # --- output ---------------------------------------------------------------------------------------------
    def _emit(self, tag_or_ep, payload: bytes) -> None:
        ep = tag_or_ep if isinstance(tag_or_ep, int) else self.endpoint_numbers[tag_or_ep]
        self._put(encode_payload_message(ep, payload))

    def _status(self, ep: int, code: int) -> None:
        self._put(encode_status_message(ep, code))

    def _put(self, message: bytes) -> None:
        """Queue a message for the host; ``_put_arrival_s`` = when its last byte reaches the host (this emulator's
        clock). ``_send_since_s`` (set for a frame: its ready time) = when the board would have started sending it,
        if this emulator is late; the link then hides that lateness as far as its own delay allows."""
        now = self.clock()
        since, self._send_since_s = self._send_since_s, None
        if not self._link_on:
            self._out += message
            self._put_arrival_s = now
            return
        start = max(self._link_free_s, now if since is None else min(now, since))
        self._link_free_s = start + (len(message) / self.link_bytes_per_s if self.link_bytes_per_s else 0.0)
        arrival = self._link_free_s + self.link_latency_s + self.link_jitter_s * float(self._link_rng.random())
        arrival = max(arrival, now)  # not before this emulator put it out
        if self._link:
            arrival = max(arrival, self._link[-1][0])  # one pipe: messages arrive in order
        self._link.append((arrival, message))
        self._put_arrival_s = arrival

    def _dispatch(self, ep: int, payload: bytes) -> None:
        if ep == 0:
            return self._ep0(payload)
        code = self.handlers[self.layout[ep - 1]](ep, payload)
        if code is not _PENDING:
            self._status(ep, code)

    # --- derived quantities --------------------------------------------------------------------------------
    @property
    def triggered(self) -> bool:
        return self.s.trigger_us != 0

    def min_frame_interval_us(self) -> int:
        s = self.s
        return int(round(s.chirps * (s.chirp_time_us + CHIRP_OVERHEAD_US) + (3000 if s.duty_cycle else 1000)
                         + self.algorithm_time_us))

    def chirp_duration_ns(self) -> int:
        return int(round(self.s.chirp_time_us * 1000))

    def bandwidth_per_second(self) -> int:
        s = self.s
        return int((s.upper_khz - s.lower_khz) / 1000.0 / (s.samples / s.adc_rate_hz))

    def chirp_config(self) -> ChirpConfig:
        """The configuration frames are synthesized for (both antennas; SI units)."""
        s = self.s
        return ChirpConfig(f_lower_hz=s.lower_khz * 1e3, f_upper_hz=s.upper_khz * 1e3,
                           ramp_time_s=s.chirp_time_us * 1e-6, samples_per_chirp=s.samples,
                           chirps_per_frame=s.chirps, sample_rate_hz=float(s.adc_rate_hz), num_rx=2)

    def _tx_power_milli_dbm(self) -> int:
        return int(round((4.5 + _TX_REL_DB[min(self.s.tx_power, 7)]) * 1000))

    def _frame_format_msg(self) -> bytes:
        s = self.s
        return FrameFormat(s.samples, s.chirps, s.rx_mask, s.signal_part).encode()

    def _adc_msg(self) -> bytes:
        s = self.s
        return AdcConfig(s.adc_rate_hz, s.adc_resolution, s.adc_post_cal).encode()

    def _fmcw_msg(self) -> bytes:
        s = self.s
        return FmcwConfig(s.lower_khz, s.upper_khz, s.direction, s.tx_power).encode()

    # --- endpoint 0 -------------------------------------------------------------------------------------------
    def _ep0(self, payload: bytes) -> None:
        if len(payload) != 1 or payload[0] > 2:
            return self._status(0, INVALID)
        cmd = payload[0]
        if cmd == 0:
            self._emit(0, EndpointList(tuple(EndpointInfo(ENDPOINT_TYPES[t], 1) for t in self.layout)).encode())
            return self._status(0, OK)
        if cmd == 1:
            self._emit(0, FirmwareInfo(*self.version, self.description).encode())
            return self._status(0, OK)
        if self.reset_hook is None:
            return self._status(0, INVALID)
        self._status(0, OK)
        if self.reset_hook == "empty":
            self._status(0, OK)
        else:
            out, link, free = bytes(self._out), list(self._link), self._link_free_s
            self.power_cycle()
            self._out += out
            self._link.extend(link)  # what was on its way still arrives
            self._link_free_s = free

    # --- RBAS ------------------------------------------------------------------------------------------------
    def _rbas(self, ep: int, p: bytes):
        s, cmd, n = self.s, p[0], len(p)
        if cmd == 0x01 and n == 2:
            return self._get_frame(ep, wait=p[1] != 0)
        if cmd == 0x02 and n == 5:
            interval = struct.unpack_from("<I", p, 1)[0]
            # The firmware stops the timer (manual mode) first and only then checks the new interval, so a
            # rejected interval leaves the board stopped.
            s.trigger_us = 0
            if interval == 0:
                return OK
            if interval < self.min_frame_interval_us():
                return BAD_INTERVAL
            s.trigger_us, s.trigger_t0, s.last_sent = interval, self.clock(), -1
            self._lag_s = 0.0
            self.trigger_runs += 1
            return OK
        if cmd == 0x03 and n == 8:
            return UNAVAILABLE
        if cmd == 0x20 and n == 1:
            self._emit(ep, DriverVersion(*(v & 0xFF for v in self.version)).encode())
            return OK
        if cmd == 0x22 and n == 1:
            self._emit(ep, DeviceInfo(RF_MIN_KHZ, RF_MAX_KHZ, 1, 2, 7, 1, 1, 2, 0, 1, self.description).encode())
            return OK
        if cmd == 0x30 and n == 2:
            if p[1] != 0:
                return NO_SENSOR
            self._emit(ep, Temperature(0, s.temp_milli_c).encode())
            return OK
        if cmd == 0x32 and n == 2:
            if p[1] != 0:
                return NO_ANTENNA
            self._emit(ep, TxPower(0, self._tx_power_milli_dbm()).encode())
            return OK
        if cmd == 0x34 and n == 1:
            self._emit(ep, ChirpDuration(self.chirp_duration_ns()).encode())
            return OK
        if cmd == 0x36 and n == 1:
            self._emit(ep, MinFrameInterval(self.min_frame_interval_us()).encode())
            return OK
        if cmd == 0x40 and n == 1:
            self._emit(ep, self._frame_format_msg())
            return OK
        if cmd == 0x41 and n == 11:
            code = self._set_frame_format(FrameFormat.decode(p))
            self._notify_frame_format_changed()
            return code
        if cmd == 0x42 and n == 1 and self.fft_info:
            self._emit(ep, FftInfo(256, 0, 1, 1.0).encode())
            return OK
        return INVALID

    def _set_frame_format(self, f: FrameFormat) -> int:
        s = self.s
        if self.triggered:
            return BUSY
        if f.signal_part != 2:
            return SIGNAL_PART
        if f.rx_mask > 3 or (f.rx_mask == 0 and self.rx_mask_zero == "reject"):
            return NO_ANTENNA
        if not 1 <= f.chirps_per_frame <= 64 or not 1 <= f.samples_per_chirp <= 256:
            return BAD_FORMAT
        if self.doppler_build and f.chirps_per_frame != 1:
            return BAD_FORMAT
        if f.samples_per_chirp not in (32, 64, 128, 256):
            return RATE_RANGE
        s.adc_rate_hz = int(f.samples_per_chirp * 1e6 / s.chirp_time_us)
        if f.chirps_per_frame * f.samples_per_chirp * 2 * 2 * 2 > 32768:
            return BAD_FORMAT
        s.samples, s.chirps, s.rx_mask, s.signal_part = (f.samples_per_chirp, f.chirps_per_frame, f.rx_mask,
                                                         f.signal_part)
        return OK

    def _notify_frame_format_changed(self) -> None:
        for tag in self.layout:
            if tag == "RBAS":
                self._emit(tag, self._frame_format_msg())
                self._emit(tag, ChirpDuration(self.chirp_duration_ns()).encode())
                self._emit(tag, MinFrameInterval(self.min_frame_interval_us()).encode())
            elif tag == "RADX" and self.adc_notify_on_frame_format:
                self._emit(tag, self._adc_msg())
            elif tag == "RFMC":
                self._emit(tag, BandwidthPerSecond(self.bandwidth_per_second()).encode())
            elif tag == "RTDC":
                self._emit(tag, TargetList(self.targets).encode())

    def _get_frame(self, ep: int, *, wait: bool):
        s, now = self.s, self.clock()
        if not self.triggered:
            self._manual_start_s = now
            self._pending = (now + self.acquisition_s() + self.readout_s, ep, "manual", now)
            return _PENDING
        # The host answers a frame when it gets it, so this request comes as late as this emulator sent the last
        # frame (``_lag_s``, its own scheduling delay, which the board does not have): on the board's time line
        # the request arrived that much earlier.
        now -= self._lag_s
        newest = math.floor((now - self.readout_s - s.trigger_t0) / self.trigger_period_s()) - 1
        if newest > s.last_sent:
            # frames between the last one sent and the newest were overwritten: the host came late for them
            self.frames_overwritten += newest - s.last_sent - 1
            if newest > s.last_sent + 1:
                late = now - self._ready_time(s.last_sent + 2)
                self.host_late_max_s = max(self.host_late_max_s, late)
                self.overwrites.append(Overwrite(s.last_sent + 1, newest - s.last_sent - 1, now + self._lag_s,
                                                 self._lag_s, self._last_sent_s))
            s.last_sent = newest
            self._send_frame(ep, newest, self._ready_time(newest))
            self._lag_s = self._last_sent_s - now  # the board would have sent it at once
            return OK
        if not wait:
            return FRAME_TIMEOUT
        self._pending = (self._ready_time(s.last_sent + 1), ep, "auto", now)
        return _PENDING

    def _ready_time(self, index: int) -> float:
        """Emulator-clock time at which automatic-trigger frame ``index`` is ready, s."""
        return self._acquired_time(index) + self.readout_s

    def _acquired_time(self, index: int) -> float:
        """Emulator-clock time at which automatic-trigger frame ``index``'s last chirp ends, s."""
        return self.s.trigger_t0 + (index + 1) * self.trigger_period_s()

    def trigger_period_s(self) -> float:
        """The automatic trigger's interval as this board's crystal makes it, on the emulator clock, s."""
        return self.s.trigger_us * 1e-6 * (1.0 + self.clock_drift_ppm * 1e-6)

    def acquisition_s(self) -> float:
        """First chirp start → last chirp end of a frame with the current configuration, s."""
        s = self.s
        return s.chirps * (s.chirp_time_us + CHIRP_OVERHEAD_US) * 1e-6

    def _complete_frame(self, ep: int, kind: str, now: float) -> None:
        s = self.s
        if kind == "manual":
            self._send_frame(ep, None, now)
            return
        # The host's request was pending before this frame became ready, so the board sends exactly the next
        # frame at its ready time; however late this emulator wakes up, no frame was overwritten meanwhile.
        s.last_sent += 1
        self._send_frame(ep, s.last_sent, self._ready_time(s.last_sent))

    def prepare_next_frame(self) -> bool:
        """Synthesize the next automatic-trigger frame (the one after the last sent) ahead of its ready time, so
        that it goes out the moment it is ready. Call when idle; the frame source gets exactly the arguments it
        would get at send time, and a configuration change, restart or power cycle discards the prepared frame.
        Returns whether a frame was synthesized."""
        s = self.s
        if not self.triggered or self._link:  # not while the link is delivering: that would delay it
            return False
        index = s.last_sent + 1
        key = self._frame_key(index & 0xFFFF, self._ready_time(index))
        if s.prepared is not None and s.prepared[0] == key:
            return False
        s.prepared = (key, *self._synthesize(key))
        return True

    def _frame_key(self, number: int, t_ready: float) -> tuple:
        s = self.s
        return (self.chirp_config(), s.chirps, s.samples, s.rx_mask, number, t_ready)

    def _synthesize(self, key: tuple) -> tuple[np.ndarray, bytes]:
        config, chirps, samples, rx_mask, number, t_ready = key
        codes = np.asarray(self.frame_source(config, number, t_ready))
        want = (chirps, 2, 2, samples)
        if codes.shape != want:
            raise ValueError(f"frame_source returned shape {codes.shape}, expected {want}")
        if self.rx_mask_selection and rx_mask in (1, 2):
            codes = codes[:, rx_mask - 1:rx_mask]
        return codes, encode_frame_message(number, codes, rx_mask=rx_mask)

    def _send_frame(self, ep: int, index: int | None, t_ready: float) -> None:
        s = self.s
        number = s.frame_counter if index is None else index & 0xFFFF
        s.frame_counter = number
        key = self._frame_key(number, t_ready)
        prepared, s.prepared = s.prepared, None
        codes, payload = prepared[1:] if prepared is not None and prepared[0] == key else self._synthesize(key)
        s.last_codes = codes
        self._last_sent_s = self.clock()
        self._send_since_s = t_ready
        self._emit(ep, payload)
        arrival = self._put_arrival_s
        self.frames_sent += 1
        acq = self.acquisition_s()
        if index is None:
            end = self._manual_start_s + acq
            run, idx = -1, -1
        else:
            end = self._acquired_time(index)
            run, idx = self.trigger_runs, index
        self.acquisitions.append(Acquisition(run, idx, number, end - acq, end - acq / 2, end + self.readout_s,
                                             self._last_sent_s, arrival))
        if self._temp_rng.random() < 0.05:
            s.temp_milli_c += int(self._temp_rng.choice((-250, 250)))
        if self.temperature_mode == "every_frame" or s.temp_milli_c != s.last_reported_temp:
            s.last_reported_temp = s.temp_milli_c
            self._emit(ep, Temperature(0, s.temp_milli_c).encode())

    # --- RFMC ------------------------------------------------------------------------------------------------
    def _rfmc(self, ep: int, p: bytes):
        s, cmd, n = self.s, p[0], len(p)
        if cmd == 0x00 and n == 1:
            self._emit(ep, self._fmcw_msg())
            return OK
        if cmd == 0x02 and n == 1:
            self._emit(ep, BandwidthPerSecond(self.bandwidth_per_second()).encode())
            return OK
        if cmd == 0x01 and n == 11:
            c = FmcwConfig.decode(p)
            if self.triggered:
                return BUSY
            if not (RF_MIN_KHZ <= c.lower_khz <= RF_MAX_KHZ and RF_MIN_KHZ <= c.upper_khz <= RF_MAX_KHZ) \
                    or c.lower_khz > c.upper_khz:
                return FREQ_RANGE
            if not 1000 <= c.upper_khz - c.lower_khz <= 200_000:
                return FREQ_RANGE
            if c.tx_power > 7:
                return TX_RANGE
            if c.direction != 0:
                return BAD_DIRECTION
            s.lower_khz, s.upper_khz, s.direction, s.tx_power = c.lower_khz, c.upper_khz, c.direction, c.tx_power
            self._emit("RBAS", TxPower(0, self._tx_power_milli_dbm()).encode())
            self._emit(ep, self._fmcw_msg())
            self._emit(ep, BandwidthPerSecond(self.bandwidth_per_second()).encode())
            return OK
        return INVALID

    # --- RADX ------------------------------------------------------------------------------------------------
    def _radx(self, ep: int, p: bytes):
        s, cmd, n = self.s, p[0], len(p)
        if cmd == 0x00 and n == 1:
            self._emit(ep, self._adc_msg())
            return OK
        if cmd == 0x01 and n == 7:
            c = AdcConfig.decode(p)
            if self.triggered:
                return BUSY
            if c.sample_rate_hz == 0 or c.sample_rate_hz > 1_500_000:
                return RATE_RANGE
            if c.resolution_bits != 12:
                return BAD_RESOLUTION
            chirp_us = s.samples * 1e6 / c.sample_rate_hz
            if not 50 <= chirp_us <= 3000:
                return RATE_RANGE
            s.adc_rate_hz, s.adc_post_cal, s.chirp_time_us = c.sample_rate_hz, c.use_post_calibration, chirp_us
            self._emit("RBAS", ChirpDuration(self.chirp_duration_ns()).encode())
            self._emit("RBAS", MinFrameInterval(self.min_frame_interval_us()).encode())
            if "RFMC" in self.layout:
                self._emit("RFMC", BandwidthPerSecond(self.bandwidth_per_second()).encode())
            self._emit(ep, self._adc_msg())
            return OK
        return INVALID

    # --- RP2G ------------------------------------------------------------------------------------------------
    def _rp2g(self, ep: int, p: bytes):
        if p[0] == 0x00 and len(p) == 1:
            self._emit(ep, PgaLevel(self.s.pga_level).encode())
            return OK
        if p[0] == 0x01 and len(p) == 3:
            level = struct.unpack_from("<H", p, 1)[0]
            if level > 7:
                return BAD_PGA
            self.s.pga_level = level
            return OK
        return INVALID

    # --- RDPL ------------------------------------------------------------------------------------------------
    def _rdpl(self, ep: int, p: bytes):
        s = self.s
        if p[0] == 0x00 and len(p) == 1:
            self._emit(ep, DopplerConfig(s.doppler_khz, s.doppler_tx_power).encode())
            return OK
        if p[0] == 0x01 and len(p) == 6:
            c = DopplerConfig.decode(p)
            if self.triggered:
                return BUSY
            if not RF_MIN_KHZ <= c.frequency_khz <= RF_MAX_KHZ:
                return FREQ_RANGE
            if c.tx_power > 7:
                return TX_RANGE
            s.doppler_khz, s.doppler_tx_power = c.frequency_khz, c.tx_power
            self._emit("RBAS", TxPower(0, self._tx_power_milli_dbm()).encode())
            self._emit(ep, DopplerConfig(s.doppler_khz, s.doppler_tx_power).encode())
            return OK
        return INVALID

    # --- RIND ------------------------------------------------------------------------------------------------
    def _rind(self, ep: int, p: bytes):
        if len(p) != 1 or p[0] > 5:
            return INVALID
        cmd, s = p[0], self.s
        if cmd in (0, 1):
            s.duty_cycle = cmd
        elif cmd in (3, 4):
            s.lna = cmd - 3
        elif cmd == 2:
            self._emit(ep, FlagState(2, s.duty_cycle).encode())
        else:
            self._emit(ep, FlagState(5, s.lna).encode())
        return OK

    # --- RCAL ------------------------------------------------------------------------------------------------
    def _rcal(self, ep: int, p: bytes):
        cmd, n, s = p[0], len(p), self.s
        if cmd in (0x07, 0x0A) and n == 5:
            c = AlgoCalibration.decode(p, cmd)
            if c.distance_offset_cm > 100 or not -30 <= c.angle_offset_deg <= 30:
                return PARAM_RANGE
            s.algo_cal[cmd] = (c.distance_offset_cm, c.angle_offset_deg)
            return OK
        if n != 1:
            return INVALID
        if cmd in (0x01, 0x04):
            codes = s.last_codes if s.last_codes is not None else np.zeros(0, np.uint16)
            s.adc_cal[cmd] = np.asarray(codes, np.uint16).reshape(-1)[:32766].copy()
            return OK
        if cmd in (0x02, 0x05):
            self._emit(ep, AdcCalibration(cmd, s.adc_cal.get(cmd - 1, np.zeros(0, np.uint16))).encode())
            return OK
        if cmd in (0x03, 0x06):
            s.adc_cal.pop(cmd - 2, None)
            return OK
        if cmd in (0x08, 0x0B):
            d, a = s.algo_cal.get(cmd - 1, (0, 0))
            self._emit(ep, AlgoCalibration(cmd, d, a).encode())
            return OK
        if cmd in (0x09, 0x0C):
            s.algo_cal.pop(cmd - 2, None)
            return OK
        return INVALID

    # --- RTDC ------------------------------------------------------------------------------------------------
    def _rtdc(self, ep: int, p: bytes):
        cmd, n, s = p[0], len(p), self.s
        if cmd == 0x00 and n == 1:
            self._emit(ep, s.dsp.encode(0x00))
            return OK
        if cmd == 0x01 and n >= 18:
            raw = bytes(p[:DspSettings.LENGTH]) + s.dsp.encode(0x01)[n:] if n < DspSettings.LENGTH else p
            d = DspSettings.decode(raw, 0x01, min_length=18)
            if not _dsp_valid(d):
                return PARAM_RANGE
            s.dsp = d
            return OK
        if cmd == 0x02 and n == 1:
            self._emit(ep, TargetList(self.targets).encode())
            return OK
        if cmd == 0x03 and n == 1:
            self._emit(ep, RangeThreshold(s.dsp.range_threshold).encode())
            return OK
        return INVALID


def _dsp_valid(d: DspSettings) -> bool:
    return not (d.enable_tracking not in (0, 1) or d.mti_filter_length > 1000 or not 1 <= d.num_of_tracks <= 5
                or d.enable_mti_filter > 1 or not 1 <= d.range_mvg_avg_length <= 10 or d.speed_threshold > 1000
                or d.max_speed_kmh <= d.min_speed_kmh or d.range_threshold > 1000
                or d.max_range_cm < d.min_range_cm or d.max_range_cm > 5000 or d.min_range_cm >= d.max_range_cm)
