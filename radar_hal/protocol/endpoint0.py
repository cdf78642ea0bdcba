"""Endpoint 0 (protocol) of the Position2Go: the endpoint table (type codes, descriptions, supported versions),
the endpoint-list and firmware-info replies and the ``Ep0`` request encoders (position2go-protocol.md §3).
"""
from __future__ import annotations

import struct
from dataclasses import dataclass

from ..errors import MalformedReply
from .payload_fields import check_payload, cstring


ENDPOINT_TYPES: dict[str, int] = {
    "RBAS": 0x52424153, "RADX": 0x52414458, "RFMC": 0x52464D43, "RDPL": 0x5244504C,
    "RIND": 0x52494E44, "RP2G": 0x52503247, "RCAL": 0x5243414C, "RTDC": 0x52544443,
}
ENDPOINT_DESCRIPTIONS: dict[str, str] = {
    "RBAS": "ifxRadarBase", "RADX": "ifxRadar ADC (XMC)", "RFMC": "ifxRadar FMCW", "RDPL": "ifxRadar Doppler",
    "RIND": "ifxRadar Industrial", "RP2G": "ifxRadar Position2Go", "RCAL": "ifxRadar Calibration",
    "RTDC": "ifxRadar Target Detection",
}
#: Endpoint versions this host code understands (the Infineon host library accepts only 1).
SUPPORTED_VERSIONS: dict[str, tuple[int, ...]] = {tag: (1,) for tag in ENDPOINT_TYPES}


def type_tag(type_code: int) -> str:
    """ASCII tag of an endpoint type code (big-endian reading of the u32), e.g. 0x52424153 → 'RBAS'."""
    return type_code.to_bytes(4, "big").decode("latin-1")


@dataclass(frozen=True)
class EndpointInfo:
    """One entry of the endpoint list: ``type_code`` (u32) and ``version`` (u16)."""

    type_code: int
    version: int

    @property
    def tag(self) -> str:
        return type_tag(self.type_code)


@dataclass(frozen=True)
class EndpointList:
    """Reply 0x00 of endpoint 0: endpoint k+1 is ``endpoints[k]``."""

    CODE = 0x00
    endpoints: tuple[EndpointInfo, ...]

    @classmethod
    def decode(cls, payload: bytes) -> "EndpointList":
        check_payload(payload, cls.CODE, "endpoint list", min_length=2)
        n = payload[1]
        if n == 0:
            raise MalformedReply("endpoint list: zero endpoints")
        if len(payload) != 2 + 6 * n:
            raise MalformedReply(f"endpoint list: payload length {len(payload)}, expected {2 + 6 * n} for {n}")
        return cls(tuple(EndpointInfo(*struct.unpack_from("<IH", payload, 2 + 6 * k)) for k in range(n)))

    def encode(self) -> bytes:
        return bytes([self.CODE, len(self.endpoints)]) + b"".join(
            struct.pack("<IH", e.type_code, e.version) for e in self.endpoints)

    def numbers(self) -> dict[str, int]:
        """Tag → endpoint number (first occurrence of each tag)."""
        out: dict[str, int] = {}
        for k, e in enumerate(self.endpoints, start=1):
            out.setdefault(e.tag, k)
        return out


@dataclass(frozen=True)
class FirmwareInfo:
    """Reply 0x01 of endpoint 0."""

    CODE = 0x01
    major: int
    minor: int
    build: int
    description: str

    @property
    def version(self) -> str:
        return f"{self.major}.{self.minor}.{self.build}"

    @classmethod
    def decode(cls, payload: bytes) -> "FirmwareInfo":
        check_payload(payload, cls.CODE, "firmware info", min_length=7)
        major, minor, build = struct.unpack_from("<HHH", payload, 1)
        return cls(major, minor, build, cstring(payload[7:]))

    def encode(self) -> bytes:
        return struct.pack("<BHHH", self.CODE, self.major, self.minor, self.build) + \
            self.description.encode("latin-1") + b"\x00"


class Ep0:
    """Endpoint 0 (protocol) requests."""

    QUERY_ENDPOINTS, QUERY_FIRMWARE_INFO, FIRMWARE_RESET = 0x00, 0x01, 0x02

    @staticmethod
    def query_endpoints() -> bytes:
        return b"\x00"

    @staticmethod
    def query_firmware_info() -> bytes:
        return b"\x01"

    @staticmethod
    def firmware_reset() -> bytes:
        return b"\x02"
