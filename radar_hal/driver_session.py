"""The session with one Position2Go: its serial port, byte I/O, request/status exchanges, resync and the handshake.

``Position2GoSession`` is the base of ``radar_hal.driver.Position2Go`` (whose ``__init__`` sets the state used here):
opening and closing the port (``BAUDRATE``; claimed for this program by ``radar_hal.port_claim``), one request's exchange (the payload messages from any endpoint until the
status of its endpoint), recovery after garbage, a partial message or a timeout (resync; waiting out the board's deaf
state when it stopped answering), bounded retries, the handshake (endpoint list and firmware info, each asked until
two answers agree: there is no CRC) and the cache of change notifications. hw_docs/position2go.md §1-§2.
"""
from __future__ import annotations

import math

import serial

from .errors import (DEAFENING_PROTOCOL_CODES, DeviceGone, DeviceStatusError, MalformedReply, NotAPosition2Go,
                     ProtocolError, ProtocolStatusError, ReadTimeout, Truncated, status_error)
from .port_claim import claim
from .protocol import (SUPPORTED_VERSIONS, AdcConfig, BandwidthPerSecond, ChirpDuration, EndpointList, Ep0,
                       FirmwareInfo, FmcwConfig, FrameFormat, MinFrameInterval, PayloadMessage, StatusMessage,
                       TargetList, Temperature, TxPower, encode_payload_message)

BAUDRATE = 115200


class Position2GoSession:
    """Port, exchanges with recovery, handshake and notifications of ``Position2Go`` (see there for the arguments).
    Streaming (``radar_hal.streaming``) and reconnecting (``radar_hal.reconnect``) are the other bases; ``close``
    stops a background stream and ``_exchange`` reconnects after an unplug through them."""

    # --- lifecycle -------------------------------------------------------------------------------------------
    def __enter__(self) -> "Position2GoSession":
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def open(self) -> "Position2GoSession":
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

    def _ensure_open(self) -> None:
        if self._ser is None:
            self.open()

    def _open_port(self) -> None:
        try:
            # the lock is taken by claim() (pyserial's exclusive=True would refuse a holder that is just closing)
            self._ser = self._factory(self.port, baudrate=BAUDRATE, timeout=self.poll_s,
                                      write_timeout=self.timeout_s, rtscts=False, dsrdtr=False)
            claim(self._ser, self.port)
            self._ser.reset_input_buffer()
        except (serial.SerialException, OSError, ValueError) as exc:
            self._close_port()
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
