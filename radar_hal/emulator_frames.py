"""The emulated board's automatic trigger time line and frame synthesis: the frame source, the frames' true
acquisition instants and the ``FrameTimeline`` part of ``radar_hal.emulator.Position2GoEmulator`` (state in its
``DeviceState``, ``radar_hal.emulator_endpoints``).

Frame timing: with the automatic trigger started at t0 with interval T (T·(1 + clock_drift_ppm·1e-6) on this
board's crystal), frame k (k = 0, 1, …; frame number k mod 2^16) is acquired from t0 + (k+1)·T − A to
t0 + (k+1)·T (A = chirps × chirp period) and is ready ``readout_s`` later; ``acquisitions`` logs each sent frame's
true instants.
"Get frame data" sends the newest ready frame not sent yet; frames not fetched before the next one is ready are
overwritten. With wait=1 and nothing new, the reply waits for the
next frame and sends exactly that one (last sent + 1) even if this emulator wakes up late for it; meanwhile host
bytes are queued (the firmware busy-waits). The emulator's own lateness in sending a frame also delays the host's
next request; that request is judged at the time it would have come from a board without that delay (``_lag_s``),
so the emulator's scheduling never overwrites a frame a real board would have delivered. ``prepare_next_frame()``
synthesizes the next frames (up to ``prepare_depth`` of them) ahead of their ready times, so that synthesis time
does not delay them, and a burst of work elsewhere on the emulator's CPU is absorbed by the frames already made.
"""
from __future__ import annotations

import math
from typing import Callable, NamedTuple

import numpy as np

from .config import ChirpConfig
from .emulator_endpoints import FRAME_TIMEOUT, OK, PENDING
from .protocol import Temperature, encode_frame_message

FrameSource = Callable[[ChirpConfig, int, float], np.ndarray]
CHIRP_OVERHEAD_US = 200  # PLL ramp-down + steady state per chirp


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


class FrameTimeline:
    """Get-frame requests, the trigger's time line and sending frames, for ``Position2GoEmulator`` (whose
    ``__init__`` and ``power_cycle`` set the state used here)."""

    def _get_frame(self, ep: int, *, wait: bool):
        s, now = self.s, self.clock()
        if not self.triggered:
            self._manual_start_s = now
            self._pending = (now + self.acquisition_s() + self.readout_s, ep, "manual", now)
            return PENDING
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
        return PENDING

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
        """Synthesize one automatic-trigger frame ahead of its ready time, so that it goes out the moment it is
        ready: the first of the next ``prepare_depth`` frames (after the last sent) not yet prepared. Call when
        idle (one frame per call, so the caller stays responsive); the frame source gets exactly the arguments it
        would get at send time, in frame order, and a configuration change, restart or power cycle discards what
        was prepared. Returns whether a frame was synthesized."""
        s = self.s
        if not self.triggered or self._link:  # not while the link is delivering: that would delay it
            return False
        first, held = s.last_sent + 1, 0
        while held < min(len(s.prepared), self.prepare_depth):
            if s.prepared[held][0] != self._frame_key((first + held) & 0xFFFF, self._ready_time(first + held)):
                break
            held += 1
        del s.prepared[held:]  # anything after a mismatch was made for another time line (a change, a restart)
        if held >= self.prepare_depth:
            return False
        key = self._frame_key((first + held) & 0xFFFF, self._ready_time(first + held))
        s.prepared.append((key, *self._synthesize(key)))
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
        hit = next((i for i, p in enumerate(s.prepared) if p[0] == key), None)
        if hit is None:
            s.prepared.clear()  # frames prepared for another time line (a change, a restart) are stale
            codes, payload = self._synthesize(key)
        else:
            codes, payload = s.prepared[hit][1:]
            del s.prepared[:hit + 1]  # this frame and any skipped before it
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
