"""The on-board target detection of the Position2Go: its calibration stores (RCAL: ADC samples, distance/angle
offsets) and the target-detection endpoint (RTDC: DSP settings, target list, range threshold) — reply dataclasses
and request encoders. Ranges in cm, angles in degrees, speeds in km/h.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

from ..errors import MalformedReply
from .payload_fields import check_payload, check_int, check_uint


# --- RCAL ----------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class AdcCalibration:
    """Reply 0x02 (flash) or 0x05 (SRAM) of RCAL: u16 byte count then that many bytes of u16 samples."""

    code: int
    samples: np.ndarray

    @classmethod
    def decode(cls, payload: bytes, code: int) -> "AdcCalibration":
        check_payload(payload, code, "ADC calibration", min_length=3)
        n = struct.unpack_from("<H", payload, 1)[0]
        if len(payload) != 3 + n or n % 2:
            raise MalformedReply(f"ADC calibration: {len(payload)} bytes for a count of {n}")
        return cls(code, np.frombuffer(payload, "<u2", n // 2, 3).astype(np.uint16))

    def encode(self) -> bytes:
        data = np.asarray(self.samples, "<u2").tobytes()
        return struct.pack("<BH", self.code, len(data)) + data


@dataclass(frozen=True)
class AlgoCalibration:
    """Reply 0x08 (flash) or 0x0B (SRAM) of RCAL; also the body of store commands 0x07 / 0x0A."""

    code: int
    distance_offset_cm: int
    angle_offset_deg: int

    @classmethod
    def decode(cls, payload: bytes, code: int) -> "AlgoCalibration":
        check_payload(payload, code, "algorithm calibration", length=5)
        d, a = struct.unpack_from("<Hh", payload, 1)
        return cls(code, d, a)

    def encode(self) -> bytes:
        return struct.pack("<BHh", self.code, check_uint(self.distance_offset_cm, 16, "distance_offset_cm"),
                           check_int(self.angle_offset_deg, 16, "angle_offset_deg"))


class Rcal:
    STORE_ADC_FLASH, READ_ADC_FLASH, CLEAR_ADC_FLASH = 0x01, 0x02, 0x03
    STORE_ADC_SRAM, READ_ADC_SRAM, CLEAR_ADC_SRAM = 0x04, 0x05, 0x06
    STORE_ALGO_FLASH, READ_ALGO_FLASH, CLEAR_ALGO_FLASH = 0x07, 0x08, 0x09
    STORE_ALGO_SRAM, READ_ALGO_SRAM, CLEAR_ALGO_SRAM = 0x0A, 0x0B, 0x0C

    @staticmethod
    def command(code: int) -> bytes:
        """A 1-byte calibration command (store/read/clear ADC calibration, read/clear algorithm calibration)."""
        if code not in (1, 2, 3, 4, 5, 6, 8, 9, 0x0B, 0x0C):
            raise ValueError(f"code must be a 1-byte RCAL command, got {code!r}")
        return bytes([code])

    @staticmethod
    def store_algo(distance_offset_cm: int, angle_offset_deg: int, *, flash: bool = True) -> bytes:
        return AlgoCalibration(0x07 if flash else 0x0A, distance_offset_cm, angle_offset_deg).encode()


# --- RTDC ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class DspSettings:
    """Target-detection DSP settings (reply code 0x00, set code 0x01; 27 bytes on the wire)."""

    range_mvg_avg_length: int = 2
    min_range_cm: int = 90
    max_range_cm: int = 1000
    min_speed_kmh: int = 0
    max_speed_kmh: int = 4
    min_angle_deg: int = 0
    max_angle_deg: int = 0
    range_threshold: int = 100
    speed_threshold: int = 50
    enable_tracking: int = 0
    num_of_tracks: int = 5
    median_filter_length: int = 5
    enable_mti_filter: int = 0
    mti_filter_length: int = 100
    _S = struct.Struct("<BBHHHHHHHHHBBBBHB")
    LENGTH = 27

    @classmethod
    def decode(cls, payload: bytes, code: int = 0x00, *, min_length: int | None = None) -> "DspSettings":
        if min_length is None:
            check_payload(payload, code, "DSP settings", length=cls.LENGTH)
        else:
            check_payload(payload, code, "DSP settings", min_length=min_length)
        buf = bytes(payload[:cls.LENGTH]).ljust(cls.LENGTH, b"\x00")
        f = cls._S.unpack(buf)
        return cls(f[1], f[2], f[3], f[4], f[5], f[6], f[7], f[8], f[9], f[11], f[12], f[13], f[14], f[15])

    def encode(self, code: int = 0x00) -> bytes:
        return self._S.pack(code, self.range_mvg_avg_length, self.min_range_cm, self.max_range_cm,
                            self.min_speed_kmh, self.max_speed_kmh, self.min_angle_deg, self.max_angle_deg,
                            self.range_threshold, self.speed_threshold, 0, self.enable_tracking,
                            self.num_of_tracks, self.median_filter_length, self.enable_mti_filter,
                            self.mti_filter_length, 0)


@dataclass(frozen=True)
class Target:
    """One 32-byte target record (radius cm, azimuth degrees positive right, speed km/h)."""

    target_id: int
    level_db: float
    radius_cm: float
    azimuth_deg: float
    elevation_deg: float
    radial_speed_kmh: float
    azimuth_speed: float
    elevation_speed: float
    _S = struct.Struct("<I7f")


@dataclass(frozen=True)
class TargetList:
    CODE = 0x02
    targets: tuple[Target, ...]

    @classmethod
    def decode(cls, payload: bytes) -> "TargetList":
        check_payload(payload, cls.CODE, "target list", min_length=2)
        n = payload[1]
        if len(payload) != 2 + 32 * n:
            raise MalformedReply(f"target list: payload length {len(payload)}, expected {2 + 32 * n}")
        return cls(tuple(Target(*Target._S.unpack_from(payload, 2 + 32 * k)) for k in range(n)))

    def encode(self) -> bytes:
        return bytes([self.CODE, len(self.targets)]) + b"".join(
            Target._S.pack(t.target_id, t.level_db, t.radius_cm, t.azimuth_deg, t.elevation_deg,
                           t.radial_speed_kmh, t.azimuth_speed, t.elevation_speed) for t in self.targets)


@dataclass(frozen=True)
class RangeThreshold:
    CODE = 0x03
    threshold: int

    @classmethod
    def decode(cls, payload: bytes) -> "RangeThreshold":
        check_payload(payload, cls.CODE, "range threshold", length=3)
        return cls(struct.unpack_from("<H", payload, 1)[0])

    def encode(self) -> bytes:
        return struct.pack("<BH", self.CODE, self.threshold)


class Rtdc:
    GET_DSP_SETTINGS, SET_DSP_SETTINGS, GET_TARGETS, GET_RANGE_THRESHOLD = 0x00, 0x01, 0x02, 0x03

    @staticmethod
    def get_dsp_settings() -> bytes:
        return b"\x00"

    @staticmethod
    def set_dsp_settings(settings: DspSettings) -> bytes:
        return settings.encode(0x01)

    @staticmethod
    def get_targets() -> bytes:
        return b"\x02"

    @staticmethod
    def get_range_threshold() -> bytes:
        return b"\x03"
