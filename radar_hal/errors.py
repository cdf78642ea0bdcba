"""Exceptions of the Position2Go device layer: framing errors, device status codes, timeouts, lost devices.

Layers: ``ProtocolError`` (the bytes did not form a valid message), ``DeviceStatusError`` (the device answered
with a non-zero status; one subclass per documented code, carrying code, endpoint and meaning), ``ReadTimeout``
(no complete reply in time; carries the partial bytes), ``NotAPosition2Go`` (the port does not speak the
protocol), ``DeviceGone`` (the port vanished: unplugged) and ``VerificationError`` (a read-back differs from
what was written). The status-code tables below follow the board's host protocol as Infineon's host communication library
(ComLib) documents it; the wire protocol as implemented is in hw_docs/position2go.md §1.
"""
from __future__ import annotations


class RadarHalError(Exception):
    """Base class of every radar_hal error."""


# --- framing -------------------------------------------------------------------------------------------
class ProtocolError(RadarHalError):
    """Bytes that do not form a valid protocol message (framing), or a reply whose payload is malformed."""


class BadStart(ProtocolError):
    """Bytes that are not the start of a message (neither 0x5A nor 0x5B); they were skipped."""

    def __init__(self, skipped: bytes):
        self.skipped = bytes(skipped)
        super().__init__(f"{len(self.skipped)} byte(s) without a start byte skipped: {self.skipped[:16].hex(' ')}")


class BadEnd(ProtocolError):
    """A payload message whose tail is not ``DB E0``."""

    def __init__(self, endpoint: int, length: int, tail: bytes):
        self.endpoint, self.length, self.tail = endpoint, length, bytes(tail)
        super().__init__(f"payload message from endpoint {endpoint} (L={length}) ends with {self.tail.hex(' ')}"
                         ", not DB E0")


class BadLength(ProtocolError):
    """A payload message header announcing an impossible length (0, or more than the receiver accepts)."""

    def __init__(self, endpoint: int, length: int, max_length: int):
        self.endpoint, self.length, self.max_length = endpoint, length, max_length
        super().__init__(f"payload message from endpoint {endpoint} announces L={length}"
                         f" (allowed 1…{max_length})")


class BadEndpoint(ProtocolError):
    """A message from an endpoint number the device does not have."""

    def __init__(self, endpoint: int, max_endpoint: int):
        self.endpoint, self.max_endpoint = endpoint, max_endpoint
        super().__init__(f"message from endpoint {endpoint}, device has endpoints 0…{max_endpoint}")


class Truncated(ProtocolError):
    """A message that stopped before its announced end (the stream went silent or was cut)."""

    def __init__(self, partial: bytes, expected: int):
        self.partial, self.expected = bytes(partial), expected
        super().__init__(f"message truncated after {len(self.partial)} of {expected} bytes:"
                         f" {self.partial[:16].hex(' ')}")


class MalformedReply(ProtocolError):
    """A well-framed payload whose content does not match the documented layout (code or length)."""


class UnsupportedFrameLayout(MalformedReply):
    """A frame message using a sample layout this decoder does not implement (e.g. interleaved RX)."""


# --- device status -------------------------------------------------------------------------------------
PROTOCOL_STATUS_MEANINGS: dict[int, str] = {
    0x0000: "OK",
    0x0001: "timeout inside a host message",
    0x0002: "bad start byte",
    0x0003: "endpoint id does not exist",
    0x0005: "zero-length payload",
    0x0006: "payload too large for device buffer",
    0x0007: "bad end marker",
    0xFFFF: "unknown or invalid protocol command",
}

RADAR_STATUS_MEANINGS: dict[int, str] = {
    0x0000: "OK",
    0x0001: "device does not exist",
    0x0002: "busy (automatic trigger or test mode active)",
    0x0003: "incompatible mode",
    0x0004: "timeout waiting for frame",
    0x0005: "unsupported frame interval",
    0x0006: "antenna does not exist",
    0x0007: "temperature sensor does not exist",
    0x0008: "unsupported frame format",
    0x0009: "frequency out of range",
    0x000A: "TX power out of range",
    0x000B: "unavailable signal part",
    0x000C: "parameter out of range",
    0x0020: "unsupported FMCW direction",
    0x0050: "sample rate out of range",
    0x0051: "unsupported ADC resolution",
    0x0052: "unsupported PGA gain",
    0x0100: "init error (firmware) / unsupported TX mode (other boards)",
    0x8000: "feature unavailable",
    0xFFFF: "invalid payload / unknown command",
}


def status_meaning(endpoint: int, code: int) -> str:
    """The documented meaning of status ``code`` sent by ``endpoint`` (0 = protocol level)."""
    table = PROTOCOL_STATUS_MEANINGS if endpoint == 0 else RADAR_STATUS_MEANINGS
    if code in table:
        return table[code]
    if endpoint != 0 and 0x0101 <= code <= 0x0136:
        return "status code of another Infineon board (HP gain/cutoff, VGA, PLL, shapes, FIFO, SPI…)"
    return "undocumented status code"


class DeviceStatusError(RadarHalError):
    """The device answered a request with a non-zero status.

    Attributes: ``code`` (uint16 status), ``endpoint`` (endpoint that sent the status; 0 = protocol level),
    ``meaning`` (documented meaning of the code), ``request`` (description of the request, may be empty).
    """

    code: int = -1

    def __init__(self, endpoint: int, code: int, request: str = ""):
        self.endpoint, self.code, self.request = endpoint, code, request
        self.meaning = status_meaning(endpoint, code)
        where = f" to {request}" if request else ""
        super().__init__(f"status 0x{code:04X} from endpoint {endpoint}{where}: {self.meaning}")


class ProtocolStatusError(DeviceStatusError):
    """A status from endpoint 0: the device's framing layer rejected a host message."""


class MessageTimeoutError(ProtocolStatusError):
    """0x0001 from endpoint 0: the device timed out inside a partially received host message."""


class BadStartStatus(ProtocolStatusError):
    """0x0002 from endpoint 0: the device saw a bad start byte and is now deaf until the bus is silent."""


class BadEndpointStatus(ProtocolStatusError):
    """0x0003 from endpoint 0: the host addressed an endpoint that does not exist (device now deaf)."""


class NoPayloadStatus(ProtocolStatusError):
    """0x0005 from endpoint 0: zero-length payload (device now deaf)."""


class PayloadTooLargeStatus(ProtocolStatusError):
    """0x0006 from endpoint 0: payload larger than the device's receive buffer (device now deaf)."""


class BadEndStatus(ProtocolStatusError):
    """0x0007 from endpoint 0: the host message did not end with DB E0 (device now deaf)."""


class InvalidProtocolCommand(ProtocolStatusError):
    """0xFFFF from endpoint 0: unknown protocol command or wrong payload length."""


#: Endpoint-0 codes after which the device ignores input until the deaf timeout passed in silence.
DEAFENING_PROTOCOL_CODES = frozenset({0x0002, 0x0003, 0x0005, 0x0006, 0x0007})


class RadarStatusError(DeviceStatusError):
    """A non-zero status from a radar endpoint (≥ 1)."""


class DeviceMissingError(RadarStatusError):
    code = 0x0001


class BusyError(RadarStatusError):
    """0x0002: the automatic trigger (or test mode) is active; stop it before configuring."""
    code = 0x0002


class IncompatibleModeError(RadarStatusError):
    code = 0x0003


class FrameTimeoutError(RadarStatusError):
    """0x0004: get-frame-data with wait=0 and no new frame ready."""
    code = 0x0004


class UnsupportedFrameIntervalError(RadarStatusError):
    """0x0005: automatic-trigger interval below the minimum frame interval."""
    code = 0x0005


class AntennaNotFoundError(RadarStatusError):
    code = 0x0006


class TemperatureSensorNotFoundError(RadarStatusError):
    code = 0x0007


class UnsupportedFrameFormatError(RadarStatusError):
    code = 0x0008


class FrequencyOutOfRangeError(RadarStatusError):
    code = 0x0009


class TxPowerOutOfRangeError(RadarStatusError):
    code = 0x000A


class UnavailableSignalPartError(RadarStatusError):
    code = 0x000B


class ParameterOutOfRangeError(RadarStatusError):
    code = 0x000C


class UnsupportedFmcwDirectionError(RadarStatusError):
    code = 0x0020


class SampleRateOutOfRangeError(RadarStatusError):
    code = 0x0050


class UnsupportedAdcResolutionError(RadarStatusError):
    code = 0x0051


class UnsupportedPgaGainError(RadarStatusError):
    code = 0x0052


class InitError(RadarStatusError):
    code = 0x0100


class FeatureUnavailableError(RadarStatusError):
    code = 0x8000


class InvalidPayloadError(RadarStatusError):
    """0xFFFF from a radar endpoint: unknown command or wrong payload length."""
    code = 0xFFFF


_PROTOCOL_CLASSES: dict[int, type[ProtocolStatusError]] = {
    0x0001: MessageTimeoutError, 0x0002: BadStartStatus, 0x0003: BadEndpointStatus, 0x0005: NoPayloadStatus,
    0x0006: PayloadTooLargeStatus, 0x0007: BadEndStatus, 0xFFFF: InvalidProtocolCommand,
}
_RADAR_CLASSES: dict[int, type[RadarStatusError]] = {
    cls.code: cls for cls in (
        DeviceMissingError, BusyError, IncompatibleModeError, FrameTimeoutError, UnsupportedFrameIntervalError,
        AntennaNotFoundError, TemperatureSensorNotFoundError, UnsupportedFrameFormatError,
        FrequencyOutOfRangeError, TxPowerOutOfRangeError, UnavailableSignalPartError, ParameterOutOfRangeError,
        UnsupportedFmcwDirectionError, SampleRateOutOfRangeError, UnsupportedAdcResolutionError,
        UnsupportedPgaGainError, InitError, FeatureUnavailableError, InvalidPayloadError)
}


def status_error(endpoint: int, code: int, request: str = "") -> DeviceStatusError:
    """The exception instance for a non-zero status ``code`` from ``endpoint``."""
    if code == 0:
        raise ValueError("code 0 is OK, not an error")
    if endpoint == 0:
        return _PROTOCOL_CLASSES.get(code, ProtocolStatusError)(endpoint, code, request)
    return _RADAR_CLASSES.get(code, RadarStatusError)(endpoint, code, request)


# --- link ----------------------------------------------------------------------------------------------
class ReadTimeout(RadarHalError, TimeoutError):
    """No complete reply within the read timeout; ``partial`` holds the bytes that did arrive."""

    def __init__(self, message: str, partial: bytes = b""):
        self.partial = bytes(partial)
        suffix = f" ({len(self.partial)} partial byte(s): {self.partial[:16].hex(' ')})" if self.partial else ""
        super().__init__(message + suffix)


class NotAPosition2Go(RadarHalError):
    """The port does not answer the endpoint query like a Position2Go."""


class DeviceGone(RadarHalError, ConnectionError):
    """The serial port disappeared or failed (board unplugged)."""


class VerificationError(RadarHalError):
    """A configuration read back from the device differs from what was written."""
