"""Host driver for the Infineon Position2Go: a pyserial port speaking the board's protocol, robust to USB reality.

``Position2Go(port)`` opens any ``serial.serial_for_url`` string (a device path, ``socket://…``, ``spy://…``),
discovers endpoints by type, reads and configures the radar, and streams frames with the automatic trigger.
It resynchronizes after garbage or a partial message (waiting out the device's deaf state when it stopped
answering) and reconnects after unplug/replug, re-applying its configuration. hw_docs/position2go.md describes
the behaviour; position2go-protocol.md the wire protocol.
"""
from __future__ import annotations

import collections
import logging
import math
import threading
import time
from dataclasses import dataclass, replace
from typing import Callable, Iterator

import serial

from .config import ChirpConfig
from .errors import (DEAFENING_PROTOCOL_CODES, DeviceGone, DeviceStatusError, MalformedReply, NotAPosition2Go,
                     ProtocolError, ProtocolStatusError, ReadTimeout, Truncated, VerificationError, status_error)
from .frame import RadarFrame
from .protocol.frame_message import decode_frame_message
from .protocol.framing import MAX_PAYLOAD, PayloadMessage, StatusMessage, StreamDecoder, encode_payload_message
from .timebase import CHIRP_OVERHEAD_S, FRAME_MESSAGE_OVERHEAD, FrameTimebase, FrameTiming, LinkModel
from .protocol.messages import (SUPPORTED_VERSIONS, AdcConfig, BandwidthPerSecond, ChirpDuration, DeviceInfo,
                                DriverVersion, DspSettings, EndpointList, Ep0, FftInfo, FirmwareInfo, FlagState,
                                FmcwConfig, FrameFormat, MinFrameInterval, PgaLevel, Radx, Rbas, Rfmc, Rind, Rp2g,
                                Rtdc, TargetList, Temperature, TxPower)

BAUDRATE = 115200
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


class Position2Go:
    """One Position2Go board. Thread-safe: every exchange holds the instance lock; one stream at a time.

    Args:
        port: pyserial URL or device path (reopened by the same name after an unplug).
        timeout_s: longest silence accepted while waiting for a reply, s.
        serial_factory: ``(port, **kwargs) -> serial port``; default ``serial.serial_for_url``.
        clock: monotonic clock for deadlines and arrival stamps, s.
        deaf_timeout_s: silence to keep after the device stopped answering (its CONFUSED state lasts until 10 s
            without host bytes), s.
        reconnect: reopen the port after it fails (unplug) instead of raising DeviceGone.
        logger: where resyncs and reconnects are reported; default ``logging.getLogger("radar_hal.driver")``.
        reconnect_timeout_s: how long to wait for the port to come back, s.
        retries: attempts after a framing error or timeout before the error propagates.
        poll_s: read granularity of the port, s.
        max_payload: longest payload accepted from the device.
        link: the board's readout and USB transfer delays the stamps remove (``radar_hal.timebase.LinkModel``; the
            default assumes none — hw_docs/position2go.md §Timing).
        pipeline_depth: get-frame requests ``stream`` keeps queued at the board ahead of the one being answered
            (0 = strictly one request at a time). The board answers them in order, each at its frame's ready time,
            into the host's receive buffer, so a host stall of up to about ``pipeline_depth + 1`` frame intervals
            costs no frame. None: enough for a host stall of ``PIPELINE_STALL_S`` at the stream's interval, while
            the frames queued stay within ``PIPELINE_MAX_BYTES`` (the host's serial receive buffer) and at most
            ``PIPELINE_MAX_DEPTH``. Costs: a query during a stream waits for the queued frames (they are kept and
            yielded next), and closing a stream waits for them (discarded).
    """

    def __init__(self, port: str, *, timeout_s: float = 2.0, serial_factory: Callable = serial.serial_for_url,
                 clock: Callable[[], float] = time.monotonic, deaf_timeout_s: float = 10.5, reconnect: bool = True,
                 logger: logging.Logger | None = None, reconnect_timeout_s: float = 30.0, retries: int = 2,
                 poll_s: float = 0.02, max_payload: int = MAX_PAYLOAD, pipeline_depth: int | None = None,
                 link: LinkModel | None = None):
        for name, v in (("timeout_s", timeout_s), ("deaf_timeout_s", deaf_timeout_s),
                        ("reconnect_timeout_s", reconnect_timeout_s), ("poll_s", poll_s)):
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive number, got {v!r}")
        if not isinstance(retries, int) or retries < 0:
            raise ValueError(f"retries must be a non-negative integer, got {retries!r}")
        if pipeline_depth is not None and (not isinstance(pipeline_depth, int)
                                           or not 0 <= pipeline_depth <= PIPELINE_MAX_DEPTH):
            raise ValueError(f"pipeline_depth must be None or an integer within 0…{PIPELINE_MAX_DEPTH}, "
                             f"got {pipeline_depth!r}")
        self.pipeline_depth = pipeline_depth
        if link is not None and not isinstance(link, LinkModel):
            raise ValueError(f"link must be a radar_hal.timebase.LinkModel or None, got {link!r}")
        self.link = link or LinkModel()
        self.timebase = FrameTimebase()  # stamps every frame delivered, in delivery order
        self._trigger_epoch = 0  # counts trigger starts: each resets the board's frame counter
        self._chirp_s: float | None = None  # the board's chirp (ramp) duration, read when the trigger starts
        self._frame_bytes: int | None = None  # size of the last frame message, for the automatic depth
        self.port = port
        self.timeout_s = float(timeout_s)
        self.deaf_timeout_s = float(deaf_timeout_s)
        self.reconnect_enabled = reconnect
        self.reconnect_timeout_s = float(reconnect_timeout_s)
        self.retries = retries
        self.poll_s = float(poll_s)
        self._factory = serial_factory
        self._clock = clock
        self.log = logger or logging.getLogger("radar_hal.driver")
        self._lock = threading.RLock()
        self._ser = None
        self._dec = StreamDecoder(max_payload=max_payload)
        self._max_payload = max_payload
        self._last_write_t = -math.inf
        self._endpoints: dict[str, int] = {}
        self._endpoint_list: EndpointList | None = None
        self._firmware: FirmwareInfo | None = None
        self._stats = dict(frames=0, dropped=0, resyncs=0, reconnects=0, bad_messages=0)
        self._session = 0
        self._lost_since: float | None = None  # clock time the port failed, while reconnecting
        self._applied: tuple[ChirpConfig | None, int | None, int | None] | None = None
        self._duty_cycle: bool | None = None
        self._trigger_request_s: float | None = None  # requested stream interval (None = min interval)
        self._streaming = False
        self._trigger_us = 0
        self._last_fn: int | None = None
        self._inflight = 0  # get-frame requests written by stream whose status has not been read yet
        self._prefetched: collections.deque[StreamedFrame] = collections.deque()  # fetched, not yet yielded
        self._thread: threading.Thread | None = None
        self._stop_evt = threading.Event()
        self.stream_error: BaseException | None = None
        self.last_temperature_c: float | None = None
        self.notifications: dict[tuple[str, int], object] = {}

    # --- lifecycle -------------------------------------------------------------------------------------------
    def __enter__(self) -> "Position2Go":
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def open(self) -> "Position2Go":
        """Open the port and discover the endpoints; NotAPosition2Go if the device does not answer like one."""
        with self._lock:
            if self._ser is None:
                try:
                    self._open_port()
                except DeviceGone as exc:
                    # the port's own error (no such file, busy, permission) tells the user more
                    raise (exc.__cause__ or exc) from None
                try:
                    self._handshake()
                except BaseException:
                    self._close_port()
                    raise
        return self

    def close(self) -> None:
        if self._thread is not None:
            self.stop()
        with self._lock:
            self._close_port()

    @property
    def is_open(self) -> bool:
        return self._ser is not None

    @property
    def endpoints(self) -> dict[str, int]:
        """Endpoint tag ("RBAS", …) → endpoint number, as discovered."""
        self._ensure_open()
        return dict(self._endpoints)

    @property
    def stats(self) -> StreamStats:
        """Counters so far. While the board is lost during a stream, the frames it would have delivered in the
        outage (at the trigger interval) already count as dropped."""
        st = dict(self._stats)
        st["dropped"] += self._outage_frames(self._clock())
        return StreamStats(**st)

    @property
    def lost_for_s(self) -> float | None:
        """Seconds since the board was lost (its port failed) while the driver reconnects; None when it is not."""
        since = self._lost_since
        return None if since is None else max(0.0, self._clock() - since)

    def _outage_frames(self, now: float) -> int:
        since = self._lost_since
        if since is None or not self._streaming or not self._trigger_us:
            return 0
        return int((now - since) / (self._trigger_us * 1e-6))

    def _ensure_open(self) -> None:
        if self._ser is None:
            self.open()

    def _open_port(self) -> None:
        try:
            self._ser = self._factory(self.port, baudrate=BAUDRATE, timeout=self.poll_s,
                                      write_timeout=self.timeout_s, rtscts=False, dsrdtr=False, exclusive=True)
            self._ser.reset_input_buffer()
        except (serial.SerialException, OSError, ValueError) as exc:
            self._ser = None
            raise DeviceGone(f"cannot open {self.port}: {exc}") from exc
        self._dec.reset()
        self._inflight = 0

    def _close_port(self) -> None:
        self._inflight = 0
        if self._ser is not None:
            try:
                self._ser.close()
            except (serial.SerialException, OSError):
                pass
        self._ser = None

    # --- bytes --------------------------------------------------------------------------------------------------
    def _write(self, data: bytes) -> None:
        try:
            self._ser.write(data)
        except (serial.SerialException, OSError) as exc:
            raise DeviceGone(f"write to {self.port} failed: {exc}") from exc
        self._last_write_t = self._clock()

    def _read_chunk(self) -> bytes:
        try:
            n = self._ser.in_waiting
            return self._ser.read(n if n else 1)
        except (serial.SerialException, OSError) as exc:
            raise DeviceGone(f"read from {self.port} failed: {exc}") from exc

    def _bad(self, exc: ProtocolError) -> None:
        self._stats["bad_messages"] += 1
        self.log.warning("%s: bad bytes from device: %s", self.port, exc)

    def _next_message(self, silence_s: float, deadline: float = math.inf) -> tuple[PayloadMessage | StatusMessage,
                                                                                   float]:
        """Next message and its arrival time; ReadTimeout after ``silence_s`` without a complete message, or at
        ``deadline`` (clock time) even if bytes keep coming."""
        last = self._clock()
        while True:
            if self._clock() > deadline:
                raise ReadTimeout(f"{self.port}: reply still incomplete at its deadline", self._dec.pending())
            try:
                msg = self._dec.pop()
            except ProtocolError as exc:
                self._bad(exc)
                continue
            if msg is not None:
                return msg, self._clock()
            if self._clock() - last > silence_s:
                partial = self._dec.pending()
                if partial:
                    try:
                        self._dec.flush()
                    except Truncated as exc:
                        self._bad(exc)
                        continue
                    self._dec.reset()
                raise ReadTimeout(f"{self.port}: no complete message within {silence_s:.3g} s", partial)
            data = self._read_chunk()
            if data:
                last = self._clock()
                self._dec.feed(data)

    def _drain(self, quiet_s: float | None = None) -> int:
        """Discard input until the line has been quiet for ``quiet_s``; returns the bytes discarded."""
        quiet = max(quiet_s if quiet_s is not None else 2 * self.poll_s, self.poll_s)
        n = self._dec.buffered
        last = start = self._clock()
        while self._clock() - last < quiet and self._clock() - start < self.timeout_s + quiet:
            data = self._read_chunk()
            if data:
                n += len(data)
                last = self._clock()
        self._dec.reset()
        return n

    # --- exchanges ----------------------------------------------------------------------------------------------
    def _transact_once(self, ep: int, payload: bytes, *, silence_s: float, expect_code: int | None = None,
                       what: str = "") -> list[tuple[PayloadMessage, float]]:
        """Send one request; collect payload messages (from any endpoint) until its status. No recovery."""
        self._write(encode_payload_message(ep, payload))
        return self._await_status(ep, silence_s=silence_s, expect_code=expect_code, what=what)

    def _await_status(self, ep: int, *, silence_s: float, expect_code: int | None = None,
                      what: str = "") -> list[tuple[PayloadMessage, float]]:
        """Collect payload messages (from any endpoint) until the status of the request written to ``ep``."""
        # bytes arriving without end (a babbling line) must not keep a request alive forever
        deadline = self._clock() + 2 * silence_s + self.timeout_s
        replies: list[tuple[PayloadMessage, float]] = []
        while True:
            msg, t = self._next_message(silence_s, deadline)
            if isinstance(msg, PayloadMessage):
                self._on_payload(msg)
                replies.append((msg, t))
                continue
            if msg.endpoint != ep:
                if msg.endpoint == 0 and msg.code != 0:
                    raise status_error(0, msg.code, what)
                self.log.debug("%s: stale status %s while waiting for endpoint %d", self.port, msg, ep)
                continue
            if msg.code != 0:
                raise status_error(ep, msg.code, what)
            if expect_code is not None and not any(m.endpoint == ep and m.code == expect_code for m, _ in replies):
                self.log.debug("%s: OK status without reply 0x%02X (stale); waiting on", self.port, expect_code)
                continue
            return replies

    def _ep(self, tag: str | int) -> int:
        if isinstance(tag, int):
            return tag
        if tag not in self._endpoints:
            raise NotAPosition2Go(f"{self.port}: the device has no {tag} endpoint (has {sorted(self._endpoints)})")
        return self._endpoints[tag]

    def _exchange(self, tag: str | int, payload: bytes, *, expect_code: int | None = None,
                  silence_s: float | None = None, what: str = "") -> list[tuple[PayloadMessage, float]]:
        """A request with recovery: resync and retry after framing errors/timeouts, reconnect after unplug."""
        with self._lock:
            if self._inflight:  # the stream's queued get-frame requests are answered first, in order
                self._settle_inflight(keep=True)
            attempt = 0
            while True:
                try:  # DeviceGone may come from the exchange or from the recovery after it
                    try:
                        self._ensure_open()
                        ep = self._ep(tag)
                        return self._transact_once(ep, payload, silence_s=silence_s or self.timeout_s,
                                                   expect_code=expect_code, what=what)
                    except ProtocolStatusError as exc:
                        if exc.code not in DEAFENING_PROTOCOL_CODES and exc.code != 0x0001:
                            raise
                        if attempt >= self.retries:
                            raise
                        attempt += 1
                        self._recover(exc, deaf=exc.code in DEAFENING_PROTOCOL_CODES)
                    except (ProtocolError, ReadTimeout) as exc:
                        if attempt >= self.retries:
                            raise
                        attempt += 1
                        self._recover(exc)
                except DeviceGone as exc:
                    if not self.reconnect_enabled or self._ser is None and not self._endpoints:
                        self._close_port()
                        raise
                    self._reconnect(exc)

    def _query(self, tag: str | int, payload: bytes, reply_code: int, what: str) -> bytes:
        replies = self._exchange(tag, payload, expect_code=reply_code, what=what)
        ep = self._ep(tag)
        return next(m.payload for m, _ in replies if m.endpoint == ep and m.code == reply_code)

    def request(self, tag: str | int, payload: bytes) -> list[PayloadMessage]:
        """Send any payload to an endpoint (tag or number); returns every payload message before the OK status.

        DeviceStatusError for a non-zero status."""
        return [m for m, _ in self._exchange(tag, bytes(payload), what=f"{tag} request {bytes(payload[:1]).hex()}")]

    # --- recovery ---------------------------------------------------------------------------------------------
    def _query_endpoints_once(self) -> EndpointList:
        replies = self._transact_once(0, Ep0.query_endpoints(), silence_s=self.timeout_s, expect_code=0,
                                      what="query endpoints")
        lst = EndpointList.decode(next(m.payload for m, _ in replies if m.endpoint == 0 and m.code == 0))
        if self._endpoint_list is not None and lst != self._endpoint_list:
            raise MalformedReply(f"endpoint list {[e.tag for e in lst.endpoints]} differs from the one discovered")
        return lst

    def _agreed(self, fetch, what: str, attempts: int = 4):
        """Ask until two consecutive answers agree: there is no CRC, and what is learnt here is kept."""
        prev = fetch()
        for _ in range(attempts - 1):
            cur = fetch()
            if cur == prev:
                return cur
            self.log.warning("%s: %s answers disagree (corrupted bytes?); asking again", self.port, what)
            prev = cur
        raise MalformedReply(f"{what}: {attempts} answers without two consecutive equal ones")

    def _firmware_info_once(self) -> FirmwareInfo:
        replies = self._transact_once(0, Ep0.query_firmware_info(), silence_s=self.timeout_s, expect_code=1,
                                      what="query firmware info")
        return FirmwareInfo.decode(next(m.payload for m, _ in replies if m.endpoint == 0 and m.code == 1))

    def _recover(self, reason: BaseException, *, deaf: bool = False) -> None:
        self._stats["resyncs"] += 1
        self.log.warning("%s: resynchronizing after %s: %s", self.port, type(reason).__name__, reason)
        self._drain()
        if not deaf:
            try:
                self._query_endpoints_once()
                self.log.info("%s: back in sync", self.port)
                return
            except (ProtocolError, ReadTimeout, DeviceStatusError) as exc:
                self.log.warning("%s: no valid answer (%s)", self.port, exc)
        self.log.warning("%s: not answering; a board that received foreign bytes ignores input until it has had "
                         "10 s of silence: waiting %.1f s", self.port, self.deaf_timeout_s, extra={"notice": True})
        until = self._last_write_t + self.deaf_timeout_s
        while self._clock() < until:
            self._read_chunk()
        self._dec.reset()
        self._query_endpoints_once()
        self.log.info("%s: back in sync after the deaf period", self.port)

    def _handshake(self) -> None:
        self._endpoint_list = None  # (re)learn it
        t0 = self._clock()
        try:
            try:
                lst = self._agreed(self._query_endpoints_once, "endpoint list")
            except (ProtocolError, ReadTimeout, DeviceStatusError) as exc:
                self._recover(exc)
                lst = self._agreed(self._query_endpoints_once, "endpoint list")
            firmware = self._agreed(self._firmware_info_once, "firmware info")
        except (ProtocolError, ReadTimeout, DeviceStatusError) as exc:
            raise NotAPosition2Go(f"{self.port} does not answer like a Position2Go: no valid reply in "
                                  f"{self._clock() - t0:.1f} s; last: {exc}") from exc
        numbers = lst.numbers()
        for k, e in enumerate(lst.endpoints, start=1):
            if e.tag in SUPPORTED_VERSIONS and e.version not in SUPPORTED_VERSIONS[e.tag]:
                self.log.warning("%s: endpoint %d (%s) has unsupported version %d", self.port, k, e.tag, e.version)
        if "RBAS" not in numbers:
            raise NotAPosition2Go(f"{self.port}: no radar base endpoint among {[e.tag for e in lst.endpoints]}")
        self._endpoint_list, self._endpoints = lst, numbers
        self._dec.max_endpoint = len(lst.endpoints)
        self._firmware = firmware
        self.log.info("%s: Position2Go firmware %s, endpoints %s", self.port, self._firmware.version, numbers)

    def _reconnect(self, reason: BaseException) -> None:
        self._stats["reconnects"] += 1
        self.log.warning("%s: device gone (%s): board lost; reconnecting for up to %g s", self.port, reason,
                         self.reconnect_timeout_s, extra={"notice": True})
        self._close_port()
        self._lost_since = self._clock()
        deadline = self._lost_since + self.reconnect_timeout_s
        while True:
            try:
                self._open_port()
                self._handshake()
                break
            except (DeviceGone, NotAPosition2Go, ReadTimeout, ProtocolError) as exc:
                self._close_port()
                if self._clock() > deadline:
                    self._stats["dropped"] += self._outage_frames(self._clock())
                    self._lost_since = None
                    raise DeviceGone(f"{self.port} did not come back within {self.reconnect_timeout_s} s: {exc}")
                time.sleep(min(0.05, self.reconnect_timeout_s))
        # frames the board would have delivered during the outage are lost (its counter restarts with the trigger)
        self._stats["dropped"] += self._outage_frames(self._clock())
        self._lost_since = None
        self._session += 1
        self.log.warning("%s: reconnected (session %d); restoring configuration", self.port, self._session)
        self._restore_session()

    def _restore_session(self) -> None:
        self._set_trigger_us(0)
        if self._duty_cycle is not None:
            self._exchange("RIND", Rind.set_duty_cycle(self._duty_cycle), what="set duty cycle")
        if self._applied is not None:
            self._configure_locked(*self._applied)
        if self._streaming:
            self._start_trigger_locked(self._trigger_request_s)

    # --- notifications --------------------------------------------------------------------------------------
    _DECODERS = {
        ("RBAS", 0x41): FrameFormat.decode, ("RBAS", 0x35): ChirpDuration.decode,
        ("RBAS", 0x37): MinFrameInterval.decode, ("RBAS", 0x31): Temperature.decode,
        ("RBAS", 0x33): TxPower.decode, ("RADX", 0x01): AdcConfig.decode, ("RFMC", 0x01): FmcwConfig.decode,
        ("RFMC", 0x02): BandwidthPerSecond.decode, ("RTDC", 0x02): TargetList.decode,
    }

    def _on_payload(self, msg: PayloadMessage) -> None:
        """Keep the latest decoded value of every known message from any endpoint (change notifications)."""
        tag = self._endpoint_list.endpoints[msg.endpoint - 1].tag if (
            self._endpoint_list and 1 <= msg.endpoint <= len(self._endpoint_list.endpoints)) else str(msg.endpoint)
        dec = self._DECODERS.get((tag, msg.code))
        if dec is None:
            return
        try:
            value = dec(msg.payload)
        except MalformedReply as exc:
            self._bad(exc)
            return
        self.notifications[(tag, msg.code)] = value
        if isinstance(value, Temperature):
            self.last_temperature_c = value.temp_c

    # --- information -------------------------------------------------------------------------------------------
    def firmware_info(self) -> FirmwareInfo:
        self._firmware = FirmwareInfo.decode(self._query(0, Ep0.query_firmware_info(), 1, "query firmware info"))
        return self._firmware

    def device_info(self) -> DeviceInfo:
        return DeviceInfo.decode(self._query("RBAS", Rbas.get_device_info(), 0x23, "get device info"))

    def driver_version(self) -> DriverVersion:
        return DriverVersion.decode(self._query("RBAS", Rbas.get_driver_version(), 0x21, "get driver version"))

    def temperature_c(self, sensor: int = 0) -> float:
        t = Temperature.decode(self._query("RBAS", Rbas.get_temperature(sensor), 0x31, "get temperature"))
        return t.temp_c

    def tx_power_dbm(self, antenna: int = 0) -> float:
        return TxPower.decode(self._query("RBAS", Rbas.get_tx_power(antenna), 0x33, "get TX power")).power_dbm

    def frame_format(self) -> FrameFormat:
        return FrameFormat.decode(self._query("RBAS", Rbas.get_frame_format(), 0x41, "get frame format"))

    def fft_info(self) -> FftInfo:
        return FftInfo.decode(self._query("RBAS", Rbas.get_fft_info(), 0x43, "get FFT info"))

    def chirp_duration_s(self) -> float:
        d = ChirpDuration.decode(self._query("RBAS", Rbas.get_chirp_duration(), 0x35, "get chirp duration"))
        return d.chirp_duration_ns * 1e-9

    def min_frame_interval_s(self) -> float:
        m = MinFrameInterval.decode(self._query("RBAS", Rbas.get_min_frame_interval(), 0x37,
                                                "get min frame interval"))
        return m.min_interval_us * 1e-6

    def fmcw_config(self) -> FmcwConfig:
        return FmcwConfig.decode(self._query("RFMC", Rfmc.get_config(), 0x01, "get FMCW config"))

    def bandwidth_per_second_mhz(self) -> int:
        return BandwidthPerSecond.decode(self._query("RFMC", Rfmc.get_bandwidth_per_second(), 0x02,
                                                     "get bandwidth per second")).mhz_per_s

    def adc_config(self) -> AdcConfig:
        return AdcConfig.decode(self._query("RADX", Radx.get_config(), 0x01, "get ADC config"))

    def pga_level(self) -> int:
        return PgaLevel.decode(self._query("RP2G", Rp2g.get_pga_level(), 0x01, "get PGA level")).level

    def duty_cycle_enabled(self) -> bool:
        return bool(FlagState.decode(self._query("RIND", Rind.query_duty_cycle(), 0x02, "query duty cycle"), 2).enabled)

    def lna_enabled(self) -> bool:
        return bool(FlagState.decode(self._query("RIND", Rind.query_lna(), 0x05, "query LNA"), 5).enabled)

    def dsp_settings(self) -> DspSettings:
        return DspSettings.decode(self._query("RTDC", Rtdc.get_dsp_settings(), 0x00, "get DSP settings"))

    def targets(self) -> TargetList:
        return TargetList.decode(self._query("RTDC", Rtdc.get_targets(), 0x02, "get targets"))

    def chirp_config(self) -> ChirpConfig:
        """The device's current configuration as a ChirpConfig (SI units), assembled from its replies."""
        with self._lock:
            ff, fm, adc = self.frame_format(), self.fmcw_config(), self.adc_config()
            ramp_s = self.chirp_duration_s()
            num_rx = ff.num_rx if self._newer_firmware() else 2
            return ChirpConfig(f_lower_hz=fm.lower_khz * 1e3, f_upper_hz=fm.upper_khz * 1e3, ramp_time_s=ramp_s,
                               samples_per_chirp=ff.samples_per_chirp, chirps_per_frame=ff.chirps_per_frame,
                               sample_rate_hz=float(adc.sample_rate_hz), num_rx=num_rx)

    def _newer_firmware(self) -> bool:
        fw = self._firmware
        return fw is None or (fw.major, fw.minor, fw.build) >= (1, 1, 0)

    # --- settings ------------------------------------------------------------------------------------------------
    def set_frame_format(self, fmt: FrameFormat) -> None:
        self._exchange("RBAS", Rbas.set_frame_format(fmt), what="set frame format")

    def set_fmcw_config(self, cfg: FmcwConfig) -> None:
        self._exchange("RFMC", Rfmc.set_config(cfg), what="set FMCW config")

    def set_adc_config(self, cfg: AdcConfig) -> None:
        self._exchange("RADX", Radx.set_config(cfg), what="set ADC config")

    def set_pga_level(self, level: int) -> None:
        self._exchange("RP2G", Rp2g.set_pga_level(level), what="set PGA level")

    def set_duty_cycle(self, enabled: bool) -> None:
        """Enable/disable BGT/PLL power-down between frames (changes the min frame interval); remembered."""
        with self._lock:
            self._exchange("RIND", Rind.set_duty_cycle(enabled), what="set duty cycle")
            self._duty_cycle = bool(enabled)

    def set_dsp_settings(self, settings: DspSettings) -> None:
        self._exchange("RTDC", Rtdc.set_dsp_settings(settings), what="set DSP settings")

    def stop_trigger(self) -> None:
        """Stop the automatic trigger (running at power-on; configuration is BUSY while it runs)."""
        with self._lock:
            self._set_trigger_us(0)

    def set_automatic_trigger(self, frame_interval_s: float) -> None:
        """Start the automatic trigger with this interval (0 stops it)."""
        us = int(round(frame_interval_s * 1e6))
        if us < 0 or us > 0xFFFFFFFF:
            raise ValueError(f"frame_interval_s must be within 0…4294 s, got {frame_interval_s!r}")
        with self._lock:
            self._set_trigger_us(us)

    def _set_trigger_us(self, us: int) -> None:
        self._exchange("RBAS", Rbas.set_automatic_trigger(us), what="set automatic trigger")
        self._trigger_us = us
        # starting the trigger resets the frame counter: a first frame k means frames 0…k-1 were overwritten
        self._last_fn = 0xFFFF if us else None
        if us:
            self._trigger_epoch += 1

    def configure(self, config: ChirpConfig | None = None, *, pga_level: int | None = None,
                  tx_power: int | None = None) -> None:
        """Stop the trigger, set frame format, ADC rate, FMCW band and TX power and PGA, read each back and
        verify (VerificationError on a mismatch). Remembered and re-applied after a reconnect."""
        if pga_level is not None and not (isinstance(pga_level, int) and 0 <= pga_level <= 7):
            raise ValueError(f"pga_level must be an integer within 0…7, got {pga_level!r}")
        if tx_power is not None and not (isinstance(tx_power, int) and 0 <= tx_power <= 7):
            raise ValueError(f"tx_power must be an integer within 0…7, got {tx_power!r}")
        with self._lock:
            self._set_trigger_us(0)
            self._configure_locked(config, pga_level, tx_power)
            prev = self._applied or (None, None, None)
            self._applied = (config or prev[0], prev[1] if pga_level is None else pga_level,
                             prev[2] if tx_power is None else tx_power)
            if self._streaming:
                self._start_trigger_locked(self._trigger_request_s)

    def _configure_locked(self, config: ChirpConfig | None, pga_level: int | None, tx_power: int | None) -> None:
        if config is not None:
            want = FrameFormat(config.samples_per_chirp, config.chirps_per_frame, 3 if config.num_rx == 2 else 1, 2)
            self.set_frame_format(want)
            _verify("frame format", want, self.frame_format())
            rate = int(round(config.sample_rate_hz if config.sample_rate_hz is not None
                             else config.samples_per_chirp / config.ramp_time_s))
            adc = self.adc_config()
            if abs(adc.sample_rate_hz - rate) > 1:
                new_adc = replace(adc, sample_rate_hz=rate)
                self.set_adc_config(new_adc)
                _verify("ADC config", new_adc, self.adc_config())
        if config is not None or tx_power is not None:
            fm = self.fmcw_config()
            new = fm if config is None else replace(fm, lower_khz=int(round(config.f_lower_hz / 1e3)),
                                                    upper_khz=int(round(config.f_upper_hz / 1e3)), direction=0)
            if tx_power is not None:
                new = replace(new, tx_power=tx_power)
            if new != fm:
                self.set_fmcw_config(new)
                _verify("FMCW config", new, self.fmcw_config())
        if pga_level is not None:
            self.set_pga_level(pga_level)
            _verify("PGA level", pga_level, self.pga_level())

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

    def reset_firmware(self) -> None:
        """Firmware reset (endpoint 0 command 2). The P2G answers with two OK statuses; the second is consumed
        by re-querying the endpoints."""
        with self._lock:
            self._exchange(0, Ep0.firmware_reset(), what="firmware reset")
            self._exchange(0, Ep0.query_endpoints(), expect_code=0, what="query endpoints")
            self._last_fn = None


def _verify(what: str, wrote, read) -> None:
    if wrote != read:
        raise VerificationError(f"{what}: wrote {wrote}, device reports {read}")
