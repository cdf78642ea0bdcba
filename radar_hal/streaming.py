"""Frame delivery of a ``Position2Go``: single get-frame exchanges, the automatic-trigger stream with pipelined
get-frame requests, and background streaming with a callback.

``FrameStreaming`` is a base of ``radar_hal.driver.Position2Go``. A frame is delivered as a ``StreamedFrame``
(decoded ``RadarFrame`` stamped at its estimated acquisition mid-point by ``radar_hal.timebase``, plus the raw
payload); frame-number gaps count as dropped in ``StreamStats``. ``stream`` keeps ``effective_pipeline_depth()``
get-frame requests queued at the board (at most ``PIPELINE_MAX_DEPTH``, within ``PIPELINE_MAX_BYTES`` of queued
frames) so that a host stall of about ``PIPELINE_STALL_S`` costs no frame. hw_docs/position2go.md §2, §6, §7.
"""
from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Callable, Iterator

from .config import ChirpConfig
from .errors import (DEAFENING_PROTOCOL_CODES, DeviceGone, DeviceStatusError, MalformedReply, ProtocolError,
                     ProtocolStatusError, ReadTimeout)
from .frame import RadarFrame
from .protocol import PayloadMessage, Rbas, decode_frame_message, encode_payload_message
from .timebase import CHIRP_OVERHEAD_S, FRAME_MESSAGE_OVERHEAD, FrameTiming

PIPELINE_STALL_S = 0.3  # host stall the automatic pipeline depth rides through
# Frames queued for the host at most: well within Linux's tty flip-buffer limit (640 KiB; 64 KiB on old kernels, where
# the board would merely be throttled, never confused), so a stalled host does not hold the board up.
PIPELINE_MAX_BYTES = 256 * 1024
PIPELINE_MAX_DEPTH = 32


@dataclass(frozen=True, eq=False)
class StreamedFrame:
    """A frame as delivered by ``stream``.

    ``frame``: decoded RadarFrame (``timestamp_s`` = estimated acquisition mid-point, ``arrival_s`` as here);
    ``payload``: the raw frame-message payload exactly as received; ``arrival_s``: host clock when the message
    finished arriving, s; ``session``: reconnect count at reception (frame numbers restart after a reconnect because
    the board powered up again); ``timing``: the stamp's other inputs (trigger run, interval, acquisition time,
    link model), which a recording keeps so that replay recomputes the same stamp (``radar_hal.timebase``).
    """

    frame: RadarFrame
    payload: bytes
    arrival_s: float
    session: int = 0
    timing: FrameTiming | None = None


@dataclass(frozen=True)
class StreamStats:
    """Counters: frames delivered, frames dropped (frame-number gaps), resyncs, reconnects, bad messages."""

    frames: int = 0
    dropped: int = 0
    resyncs: int = 0
    reconnects: int = 0
    bad_messages: int = 0


class FrameStreaming:
    """Frames and streams of ``Position2Go`` (state set by its ``__init__``; exchanges from
    ``radar_hal.driver_session``, reconnecting from ``radar_hal.reconnect``)."""

    @property
    def stats(self) -> StreamStats:
        """Counters so far. While the board is lost during a stream, the frames it would have delivered in the
        outage (at the trigger interval) already count as dropped."""
        st = dict(self._stats)
        st["dropped"] += self._outage_frames(self._clock())
        return StreamStats(**st)

    # --- frames ---------------------------------------------------------------------------------------------------
    def _start_trigger_locked(self, frame_interval_s: float | None) -> None:
        # no CRC: a corrupted answer would set a wrong trigger interval for the whole stream
        min_us = int(round(self._agreed(self.min_frame_interval_s, "min frame interval") * 1e6))
        self._chirp_s = self._agreed(self.chirp_duration_s, "chirp duration")
        us = min_us if frame_interval_s is None else max(min_us, int(round(frame_interval_s * 1e6)))
        if frame_interval_s is not None and us > int(round(frame_interval_s * 1e6)):
            self.log.info("%s: frame interval raised to the device minimum %d µs", self.port, us)
        self._set_trigger_us(us)

    def get_frame(self, *, wait: bool = True) -> StreamedFrame | None:
        """Fetch one frame (automatic-trigger or manual mode); None if ``wait`` is False and none is ready."""
        with self._lock:
            frame = self._fetch_frame(wait)
            if frame is not None:
                self._stats["frames"] += 1
            return frame

    def _fetch_frame(self, wait: bool) -> StreamedFrame | None:
        """One get-frame exchange with recovery (repeated while a fetched frame is unusable and ``wait``)."""
        with self._lock:
            while True:
                try:
                    replies = self._exchange("RBAS", Rbas.get_frame_data(wait), expect_code=0x00,
                                             silence_s=self._frame_silence_s(), what="get frame data")
                except DeviceStatusError as exc:
                    if exc.code == 0x0004 and not wait:
                        return None
                    raise
                frame = self._frame_from(replies)
                if frame is not None or not wait:
                    return frame

    def _frame_silence_s(self) -> float:
        return self.timeout_s + self._trigger_us * 1e-6

    def _frame_from(self, replies: list[tuple[PayloadMessage, float]]) -> StreamedFrame | None:
        """The frame in a get-frame reply, with the drop count updated; None (counted as bad) if it does not
        decode or repeats the previous frame. ``stats.frames`` is counted by whoever hands the frame out."""
        ep = self._ep("RBAS")
        msg, arrival = next((m, t) for m, t in replies if m.endpoint == ep and m.code == 0x00)
        self._frame_bytes = len(msg.payload) + 6
        try:
            hdr, codes = decode_frame_message(msg.payload)
            if hdr.signal_parts != 2:
                raise MalformedReply(f"frame message: data_format {hdr.data_format} has no I/Q pairs")
        except MalformedReply as exc:
            self._bad(exc)
            return None
        fn = hdr.frame_number & 0xFFFF
        if self._last_fn is not None and self._trigger_us:
            gap = (fn - self._last_fn - 1) & 0xFFFF
            if gap == 0xFFFF:
                self.log.warning("%s: frame %d received twice; dropping the copy", self.port, fn)
                return None
            if gap:
                self._stats["dropped"] += gap
        self._last_fn = fn
        timing = self._frame_timing(hdr.num_chirps)
        stamp = self.timebase.stamp(fn, arrival, len(msg.payload) + FRAME_MESSAGE_OVERHEAD, timing)
        frame = RadarFrame(frame_number=fn, timestamp_s=stamp, codes=codes, rx_mask=hdr.rx_mask, arrival_s=arrival)
        return StreamedFrame(frame, msg.payload, arrival, self._session, timing)

    def _frame_timing(self, chirps: int) -> FrameTiming:
        """The stamp inputs of a frame received now (hw_docs/frames.md §8)."""
        chirp_s = self._chirp_s
        if chirp_s is None:  # never streamed: the last reported chirp duration, else the board's default
            d = self.notifications.get(("RBAS", 0x35))
            chirp_s = d.chirp_duration_ns * 1e-9 if d is not None else ChirpConfig().ramp_time_s
        triggered = bool(self._trigger_us)
        return FrameTiming(epoch=self._trigger_epoch if triggered else None,
                           frame_interval_s=self._trigger_us * 1e-6 if triggered else None,
                           acquisition_s=chirps * (chirp_s + CHIRP_OVERHEAD_S), link=self.link)

    # --- pipelined streaming -------------------------------------------------------------------------------------
    def _next_stream_frame(self) -> StreamedFrame:
        """The next frame of a stream: keeps ``pipeline_depth`` get-frame (wait=1) requests queued at the board
        ahead of the one being answered. The board answers requests in order, one status each (notifications
        may come in between); any error falls back to the one-request path with its recovery."""
        with self._lock:
            while True:
                if self._prefetched:
                    return self._prefetched.popleft()
                depth = self.effective_pipeline_depth()
                if not depth or not self._trigger_us:
                    return self._fetch_frame(True)
                try:
                    self._ensure_open()
                    ep = self._ep("RBAS")
                    while self._inflight < 1 + depth:
                        self._write(encode_payload_message(ep, Rbas.get_frame_data(True)))
                        self._inflight += 1
                    replies = self._await_status(ep, silence_s=self._frame_silence_s(), expect_code=0x00,
                                                 what="get frame data")
                    self._inflight -= 1
                except (ProtocolError, ReadTimeout, DeviceStatusError, DeviceGone) as exc:
                    self._recover_pipeline(exc)
                    return self._fetch_frame(True)  # with its bounded retries; pipelining resumes after it
                frame = self._frame_from(replies)
                if frame is not None:
                    return frame

    def effective_pipeline_depth(self) -> int:
        """Get-frame requests a stream keeps queued ahead now (``pipeline_depth``, or the automatic choice for the
        current trigger interval and frame size)."""
        if self.pipeline_depth is not None:
            return self.pipeline_depth
        if not self._trigger_us:
            return 0
        depth = -(-round(PIPELINE_STALL_S * 1e6) // self._trigger_us) - 1  # integer µs: no float ceil surprise
        if self._frame_bytes:
            depth = min(depth, PIPELINE_MAX_BYTES // self._frame_bytes - 1)
        return max(1, min(depth, PIPELINE_MAX_DEPTH))

    def _settle_inflight(self, *, keep: bool) -> None:
        """Read the replies to the stream's queued get-frame requests (before another request, or when the stream
        ends). ``keep``: their frames are yielded next by the stream; otherwise discarded (never delivered, so not
        counted in ``stats.frames``)."""
        ep = self._ep("RBAS")
        while self._inflight:
            try:
                replies = self._await_status(ep, silence_s=self._frame_silence_s(), expect_code=0x00,
                                             what="get frame data")
            except (ProtocolError, ReadTimeout, DeviceStatusError, DeviceGone) as exc:
                self._recover_pipeline(exc)
                return
            self._inflight -= 1
            if keep:
                frame = self._frame_from(replies)
                if frame is not None:
                    self._prefetched.append(frame)

    def _recover_pipeline(self, exc: BaseException) -> None:
        """After an error with requests queued: reconnect (unplug) or let the queued replies arrive, then resync
        as ``_exchange`` does; errors that are the board's answer (not the line's) are raised."""
        self._inflight = 0
        if isinstance(exc, DeviceGone):
            if not self.reconnect_enabled:
                self._close_port()
                raise exc
            self._reconnect(exc)
            return
        deaf = isinstance(exc, ProtocolStatusError) and exc.code in DEAFENING_PROTOCOL_CODES
        # the requests still queued at the board are answered within one frame interval each
        self._drain(quiet_s=(1 + self.effective_pipeline_depth()) * self._trigger_us * 1e-6 + 2 * self.poll_s)
        if isinstance(exc, DeviceStatusError) and not deaf and exc.code != 0x0001:
            raise exc
        try:
            self._recover(exc, deaf=deaf)
        except DeviceGone as gone:
            if not self.reconnect_enabled:
                self._close_port()
                raise
            self._reconnect(gone)

    def stream(self, frame_interval_s: float | None = None) -> Iterator[StreamedFrame]:
        """Start the automatic trigger (interval ≥ the device's minimum; None = the minimum) and yield every
        frame fetched with blocking get-frame-data, ``effective_pipeline_depth()`` requests ahead. Closing the iterator
        reads out the requests still queued (their frames are discarded) and stops the trigger."""
        with self._lock:
            self._ensure_open()
            self._trigger_request_s = frame_interval_s
            self._prefetched.clear()
            self._start_trigger_locked(frame_interval_s)
            self._streaming = True
        try:
            while True:
                frame = self._next_stream_frame()
                with self._lock:
                    self._stats["frames"] += 1
                yield frame
        finally:
            with self._lock:
                self._trigger_request_s, self._streaming = None, False
                self._prefetched.clear()
                if self._ser is not None:
                    try:
                        if self._inflight:
                            self._settle_inflight(keep=False)
                        self._set_trigger_us(0)
                    except (DeviceGone, ProtocolError, ReadTimeout, DeviceStatusError) as exc:
                        self.log.warning("%s: could not stop the trigger: %s", self.port, exc)

    def start(self, callback: Callable[[StreamedFrame], None], frame_interval_s: float | None = None) -> None:
        """Stream in a background thread, calling ``callback(frame)`` for each; ``stop()`` ends it. An exception
        (from the device or the callback) ends streaming and is kept in ``stream_error``."""
        if self._thread is not None:
            raise RuntimeError("already streaming; call stop() first")
        self._ensure_open()
        self._stop_evt.clear()
        self.stream_error = None

        def run():
            it = self.stream(frame_interval_s)
            try:
                for f in it:
                    if self._stop_evt.is_set():
                        with self._lock:
                            self._stats["frames"] -= 1  # fetched after stop(): discarded, not delivered
                        break
                    callback(f)
                    if self._stop_evt.is_set():
                        break
            except BaseException as exc:  # noqa: BLE001 — handed to the owner through stream_error
                self.stream_error = exc
                self.log.error("%s: streaming stopped: %s", self.port, exc)
            finally:
                it.close()
                if self._thread is threading.current_thread():
                    self._thread = None

        self._thread = threading.Thread(target=run, name=f"p2g-stream-{self.port}", daemon=True)
        self._thread.start()

    @property
    def stream_native_id(self) -> int | None:
        """The OS thread id of the background stream started by ``start`` (None when not streaming)."""
        t = self._thread
        return t.native_id if t is not None and t.is_alive() else None

    def stop(self) -> None:
        """End background streaming started by ``start`` (waits for the thread)."""
        t = self._thread
        if t is None:
            return
        self._stop_evt.set()
        if t is threading.current_thread():  # called from the callback: the loop ends after it returns
            return
        t.join()
        self._thread = None
