"""Message framing of the Position2Go host protocol: payload and status messages, and an incremental decoder.

Wire format (position2go-protocol.md §2): payload message ``5A ep L(u16 LE) payload[L] DB E0``; status
message (device → host only) ``5B ep code(u16 LE)``. No checksum. The stream decoder turns arbitrary byte
chunks into messages, reports each invalid stretch as one documented ``ProtocolError`` and resumes at the next
0x5A/0x5B after it.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass

from ..errors import BadEnd, BadEndpoint, BadLength, BadStart, ProtocolError, Truncated

PAYLOAD_START = 0x5A
STATUS_START = 0x5B
TAIL = b"\xDB\xE0"
MAX_PAYLOAD = 0xFFFF
HEADER_LEN = 4
_HDR = struct.Struct("<BBH")


@dataclass(frozen=True)
class PayloadMessage:
    """A payload message: ``endpoint`` (0…255) and ``payload`` (1…65535 bytes, byte 0 = message code)."""

    endpoint: int
    payload: bytes

    @property
    def code(self) -> int:
        return self.payload[0]

    def encode(self) -> bytes:
        return encode_payload_message(self.endpoint, self.payload)


@dataclass(frozen=True)
class StatusMessage:
    """A status message: ``endpoint`` that produced it and the uint16 status ``code`` (0 = OK)."""

    endpoint: int
    code: int

    @property
    def ok(self) -> bool:
        return self.code == 0

    def encode(self) -> bytes:
        return encode_status_message(self.endpoint, self.code)


Message = PayloadMessage | StatusMessage


def encode_payload_message(endpoint: int, payload: bytes) -> bytes:
    """Frame ``payload`` for ``endpoint``; ValueError for an endpoint outside 0…255 or a length outside 1…65535."""
    if not isinstance(endpoint, int) or not 0 <= endpoint <= 255:
        raise ValueError(f"endpoint must be an integer within 0…255, got {endpoint!r}")
    n = len(payload)
    if not 1 <= n <= MAX_PAYLOAD:
        raise ValueError(f"payload length must be within 1…{MAX_PAYLOAD}, got {n}")
    return b"".join((_HDR.pack(PAYLOAD_START, endpoint, n), bytes(payload), TAIL))


def encode_status_message(endpoint: int, code: int) -> bytes:
    """The 4-byte status message ``5B ep code``."""
    if not isinstance(endpoint, int) or not 0 <= endpoint <= 255:
        raise ValueError(f"endpoint must be an integer within 0…255, got {endpoint!r}")
    if not isinstance(code, int) or not 0 <= code <= 0xFFFF:
        raise ValueError(f"code must be an integer within 0…65535, got {code!r}")
    return _HDR.pack(STATUS_START, endpoint, code)


class StreamDecoder:
    """Incremental decoder: bytes in (``feed``), messages out (``pop``).

    ``pop()`` returns the next complete message, ``None`` if more bytes are needed, or raises one
    ``ProtocolError`` (BadStart, BadLength, BadEndpoint, BadEnd) describing an invalid stretch, which has
    already been skipped: the next ``pop()`` continues with the byte after the bad start byte, so a valid
    message embedded in garbage is still found. ``flush()`` declares the stream silent: a pending partial
    message raises ``Truncated`` and is rescanned from its second byte.

    Args:
        max_payload: longest payload accepted (longer announced lengths raise BadLength at once instead of
            waiting for up to 64 KiB of bytes that will never come).
        max_endpoint: highest endpoint number accepted (None = any).
    """

    def __init__(self, *, max_payload: int = MAX_PAYLOAD, max_endpoint: int | None = None):
        if not 1 <= max_payload <= MAX_PAYLOAD:
            raise ValueError(f"max_payload must be within 1…{MAX_PAYLOAD}, got {max_payload!r}")
        self.max_payload = max_payload
        self.max_endpoint = max_endpoint
        self._buf = bytearray()
        self._pos = 0

    def feed(self, data: bytes) -> None:
        if self._pos > 65536 and self._pos * 2 > len(self._buf):
            del self._buf[:self._pos]
            self._pos = 0
        self._buf += data

    @property
    def buffered(self) -> int:
        """Bytes received but not yet returned as a message."""
        return len(self._buf) - self._pos

    def pending(self) -> bytes:
        return bytes(self._buf[self._pos:])

    def reset(self) -> None:
        """Discard everything buffered."""
        self._buf.clear()
        self._pos = 0

    def pop(self) -> Message | None:
        buf, pos = self._buf, self._pos
        end = len(buf)
        if pos >= end:
            return None
        first = buf[pos]
        if first != PAYLOAD_START and first != STATUS_START:
            nxt = _next_start(buf, pos + 1)
            stop = end if nxt < 0 else nxt
            skipped = bytes(buf[pos:stop])
            self._pos = stop
            raise BadStart(skipped)
        if end - pos < HEADER_LEN:
            return None
        _, ep, n = _HDR.unpack_from(buf, pos)
        if self.max_endpoint is not None and ep > self.max_endpoint:
            self._pos = pos + 1
            raise BadEndpoint(ep, self.max_endpoint)
        if first == STATUS_START:
            self._pos = pos + HEADER_LEN
            return StatusMessage(ep, n)
        if n == 0 or n > self.max_payload:
            self._pos = pos + 1
            raise BadLength(ep, n, self.max_payload)
        total = HEADER_LEN + n + 2
        if end - pos < total:
            return None
        tail = buf[pos + HEADER_LEN + n: pos + total]
        if tail != TAIL:
            self._pos = pos + 1
            raise BadEnd(ep, n, bytes(tail))
        self._pos = pos + total
        return PayloadMessage(ep, bytes(buf[pos + HEADER_LEN: pos + HEADER_LEN + n]))

    def flush(self) -> None:
        """The stream went silent: raise Truncated for a partial message at the front (then rescan after it)."""
        if self._pos >= len(self._buf):
            return
        buf, pos = self._buf, self._pos
        if buf[pos] not in (PAYLOAD_START, STATUS_START):
            return
        partial = bytes(buf[pos:])
        expected = HEADER_LEN
        if buf[pos] == PAYLOAD_START and len(partial) >= HEADER_LEN:
            expected = HEADER_LEN + _HDR.unpack_from(buf, pos)[2] + 2
        self._pos = pos + 1
        raise Truncated(partial, expected)

    def messages(self) -> list[Message | ProtocolError]:
        """Everything decodable now, errors included in stream order (convenience for tests and tools)."""
        out: list[Message | ProtocolError] = []
        while True:
            try:
                m = self.pop()
            except ProtocolError as exc:
                out.append(exc)
                continue
            if m is None:
                return out
            out.append(m)


def _next_start(buf: bytearray, start: int) -> int:
    a = buf.find(PAYLOAD_START, start)
    b = buf.find(STATUS_START, start)
    if a < 0:
        return b
    if b < 0:
        return a
    return min(a, b)


def decode_message(data: bytes) -> Message:
    """Decode exactly one complete message; ProtocolError if ``data`` is not exactly one valid message."""
    dec = StreamDecoder()
    dec.feed(data)
    msg = dec.pop()
    if msg is None:
        dec.flush()
        raise Truncated(bytes(data), HEADER_LEN)
    if dec.buffered:
        raise ProtocolError(f"{dec.buffered} trailing byte(s) after one message")
    return msg
