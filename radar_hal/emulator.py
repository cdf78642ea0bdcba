"""Device side of the Position2Go host protocol: a byte-in/byte-out emulator with an injectable clock (no I/O).

It behaves as position2go-protocol.md documents the board: automatic trigger running at power-on (150 ms),
BUSY while triggered, exact payload-length checks, change notifications before the status, the status codes,
the deaf (CONFUSED) state after a framing error, 12-bit packing, frame timing from the chirp configuration and
the min frame interval. Points the fact sheet leaves open (§13) are constructor options; hw_docs/position2go.md
lists them. ``radar_hal.pty_server.PtyServer`` serves an emulator on a pseudo-terminal. A USB-like link
(``link_bytes_per_s``, ``link_latency_s``, ``link_jitter_s``) holds each message back until it would have finished
arriving at the host; by default the link is instantaneous.

Frame timing and get-frame data are described in ``radar_hal.emulator_frames``; the endpoint handlers and the
power-on state are in ``radar_hal.emulator_endpoints``.
"""
from __future__ import annotations

import collections
import math
import struct
import time
from typing import Callable

import numpy as np

from .config import POWER_ON_ADC_RATE_HZ, ChirpConfig
from .emulator_endpoints import OK, PENDING, DeviceState, EndpointHandlers
from .emulator_frames import CHIRP_OVERHEAD_US, Acquisition, FrameSource, FrameTimeline, Overwrite, TestPattern
from .protocol import (PAYLOAD_START, TAIL, AdcConfig, FmcwConfig, FrameFormat, Target, encode_payload_message,
                       encode_status_message)

DESCRIPTION = "Position2Go BGT24MTR12 Demo Radar Board"
LAYOUT_8 = ("RBAS", "RADX", "RFMC", "RDPL", "RIND", "RP2G", "RCAL", "RTDC")
LAYOUT_6 = ("RBAS", "RADX", "RFMC", "RIND", "RP2G", "RCAL")
# TX power level → dB relative to level 7 (BGT24MTR12: 0 = −9 dB, 6 = −0.4 dB); levels 1…5 interpolated.
_TX_REL_DB = (-9.0, -7.3, -5.6, -3.9, -2.5, -1.3, -0.4, 0.0)


class Position2GoEmulator(EndpointHandlers, FrameTimeline):
    """A Position2Go as seen from the USB port.

    Use: ``receive(bytes)`` with what the host wrote, ``poll()`` to let time pass, ``read_output()`` for the
    bytes the device sends; ``next_deadline()`` is the clock time at which ``poll()`` will have work.
    ``process(bytes)`` does all three. ``power_cycle()`` models unplug/replug, ``host_closed()`` a host that closed
    the port (its unread bytes are gone). ``prepare_next_frame()`` (call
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
        boot_adc_rate_hz: ADC rate reported before the first set-frame-format (``radar_hal.config.
            POWER_ON_ADC_RATE_HZ``, 213 675 Hz); a set-frame-format sets ``frame_format_adc_rate_hz``.
        targets: target records the RTDC endpoint reports.
        doppler_build: a Doppler firmware build (set-frame-format requires 1 chirp).
        readout_s: end of a frame's last chirp → the frame is ready to go out, s (not known for the board).
        clock_drift_ppm: this board's crystal error: its trigger interval is T·(1 + ppm·1e-6) on ``clock``.
        link_bytes_per_s: USB-like link throughput: a message takes len/rate to go through (None = no time).
        link_latency_s: fixed delay of every message through the link, s.
        link_jitter_s: extra delay of each message, uniform in [0, link_jitter_s), s (seeded).
        seed: seeds the built-in frame source, the temperature drift and the link jitter.
        prepare_depth: how many of the next frames ``prepare_next_frame`` keeps synthesized ahead (1 … 64). More
            than one lets an emulator that shares its CPU absorb a burst of other work there; only for a frame
            source that may be asked for a frame before its acquisition has happened (a scripted flight).
    """

    def __init__(self, frame_source: FrameSource | None = None, *, clock: Callable[[], float] = time.monotonic,
                 deaf_timeout_s: float = 10.0, firmware: str = "1.1.0", endpoints: int | None = None,
                 temperature_mode: str | None = None, adc_notify_on_frame_format: bool | None = None,
                 fft_info: bool | None = None, rx_mask_selection: bool | None = None,
                 rx_mask_zero: str = "accept", rx_buffer_bytes: int = 512, algorithm_time_us: int = 0,
                 reset_hook: str | None = "empty", boot_trigger_us: int = 150_000,
                 boot_adc_rate_hz: int = POWER_ON_ADC_RATE_HZ, targets: tuple[Target, ...] = (), doppler_build: bool = False,
                 description: str = DESCRIPTION, seed: int = 0, readout_s: float = 0.0,
                 clock_drift_ppm: float = 0.0, link_bytes_per_s: float | None = None, link_latency_s: float = 0.0,
                 link_jitter_s: float = 0.0, prepare_depth: int = 1):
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
        if isinstance(prepare_depth, bool) or not isinstance(prepare_depth, int) or not 1 <= prepare_depth <= 64:
            raise ValueError(f"prepare_depth must be an integer within 1…64, got {prepare_depth!r}")
        self.prepare_depth = prepare_depth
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
        self.s = DeviceState(adc_rate_hz=self.boot_adc_rate_hz, trigger_us=self.boot_trigger_us, trigger_t0=now)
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

    def host_closed(self) -> None:
        """The host closed the port: drop every byte queued for it and not yet delivered (this emulator's output and
        the messages still on their way through the link), as a tty drops unread input at its last close. Requests
        already received are still answered (the board does not see the host's close), to whoever has the port
        open by then."""
        self._out.clear()
        self._link.clear()
        self._link_free_s = -math.inf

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
        if code is not PENDING:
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
