"""The RF-front-end endpoints of the Position2Go: FMCW band and TX power (RFMC), ADC rate (RADX), PGA gain (RP2G),
Doppler-mode frequency (RDPL) and the industrial duty-cycle / LNA flags (RIND) — reply dataclasses and request
encoders. Frequencies in kHz, bandwidth per second in MHz/s, ADC rate in Hz.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass

from .payload_fields import check_payload, check_uint


# --- RFMC ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class FmcwConfig:
    """FMCW configuration (reply 0x01; set 0x01 same layout). ``direction`` 0 = up-chirp (only value on P2G)."""

    CODE = 0x01
    lower_khz: int
    upper_khz: int
    direction: int = 0
    tx_power: int = 7
    _S = struct.Struct("<BIIBB")

    @classmethod
    def decode(cls, payload: bytes) -> "FmcwConfig":
        check_payload(payload, cls.CODE, "FMCW config", length=11)
        return cls(*cls._S.unpack(payload)[1:])

    def encode(self) -> bytes:
        return self._S.pack(self.CODE, check_uint(self.lower_khz, 32, "lower_khz"),
                            check_uint(self.upper_khz, 32, "upper_khz"),
                            check_uint(self.direction, 8, "direction"), check_uint(self.tx_power, 8, "tx_power"))


@dataclass(frozen=True)
class BandwidthPerSecond:
    """Reply 0x02 of RFMC (same code as the request): swept bandwidth per second, MHz/s."""

    CODE = 0x02
    mhz_per_s: int

    @classmethod
    def decode(cls, payload: bytes) -> "BandwidthPerSecond":
        check_payload(payload, cls.CODE, "bandwidth per second", length=5)
        return cls(struct.unpack_from("<I", payload, 1)[0])

    def encode(self) -> bytes:
        return struct.pack("<BI", self.CODE, self.mhz_per_s)


class Rfmc:
    GET_CONFIG, SET_CONFIG, GET_BANDWIDTH_PER_SECOND = 0x00, 0x01, 0x02

    @staticmethod
    def get_config() -> bytes:
        return b"\x00"

    @staticmethod
    def set_config(cfg: FmcwConfig) -> bytes:
        return cfg.encode()

    @staticmethod
    def get_bandwidth_per_second() -> bytes:
        return b"\x02"


# --- RADX ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class AdcConfig:
    """ADC configuration (reply 0x01; set 0x01 same layout)."""

    CODE = 0x01
    sample_rate_hz: int
    resolution_bits: int = 12
    use_post_calibration: int = 0
    _S = struct.Struct("<BIBB")

    @classmethod
    def decode(cls, payload: bytes) -> "AdcConfig":
        check_payload(payload, cls.CODE, "ADC config", length=7)
        return cls(*cls._S.unpack(payload)[1:])

    def encode(self) -> bytes:
        return self._S.pack(self.CODE, check_uint(self.sample_rate_hz, 32, "sample_rate_hz"),
                            check_uint(self.resolution_bits, 8, "resolution_bits"),
                            check_uint(self.use_post_calibration, 8, "use_post_calibration"))


class Radx:
    GET_CONFIG, SET_CONFIG = 0x00, 0x01

    @staticmethod
    def get_config() -> bytes:
        return b"\x00"

    @staticmethod
    def set_config(cfg: AdcConfig) -> bytes:
        return cfg.encode()


# --- RP2G ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class PgaLevel:
    """Reply 0x01 of RP2G (to request 0x00): PGA112 gain level 0…7."""

    CODE = 0x01
    level: int

    @classmethod
    def decode(cls, payload: bytes) -> "PgaLevel":
        check_payload(payload, cls.CODE, "PGA level", length=3)
        return cls(struct.unpack_from("<H", payload, 1)[0])

    def encode(self) -> bytes:
        return struct.pack("<BH", self.CODE, self.level)


class Rp2g:
    GET_PGA_LEVEL, SET_PGA_LEVEL = 0x00, 0x01

    @staticmethod
    def get_pga_level() -> bytes:
        return b"\x00"

    @staticmethod
    def set_pga_level(level: int) -> bytes:
        return struct.pack("<BH", 0x01, check_uint(level, 16, "level"))


# --- RDPL ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class DopplerConfig:
    CODE = 0x01
    frequency_khz: int
    tx_power: int
    _S = struct.Struct("<BIB")

    @classmethod
    def decode(cls, payload: bytes) -> "DopplerConfig":
        check_payload(payload, cls.CODE, "Doppler config", length=6)
        return cls(*cls._S.unpack(payload)[1:])

    def encode(self) -> bytes:
        return self._S.pack(self.CODE, check_uint(self.frequency_khz, 32, "frequency_khz"),
                            check_uint(self.tx_power, 8, "tx_power"))


class Rdpl:
    GET_CONFIG, SET_CONFIG = 0x00, 0x01

    @staticmethod
    def get_config() -> bytes:
        return b"\x00"

    @staticmethod
    def set_config(cfg: DopplerConfig) -> bytes:
        return cfg.encode()


# --- RIND ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class FlagState:
    """Reply 0x02 (duty cycle) or 0x05 (LNA gain) of RIND: ``enabled`` 0/1."""

    code: int
    enabled: int

    @classmethod
    def decode(cls, payload: bytes, code: int) -> "FlagState":
        check_payload(payload, code, "industrial flag", length=2)
        return cls(code, payload[1])

    def encode(self) -> bytes:
        return bytes([self.code, self.enabled])


class Rind:
    DISABLE_DUTY_CYCLE, ENABLE_DUTY_CYCLE, QUERY_DUTY_CYCLE = 0x00, 0x01, 0x02
    DISABLE_LNA, ENABLE_LNA, QUERY_LNA = 0x03, 0x04, 0x05

    @staticmethod
    def set_duty_cycle(enabled: bool) -> bytes:
        return bytes([0x01 if enabled else 0x00])

    @staticmethod
    def query_duty_cycle() -> bytes:
        return b"\x02"

    @staticmethod
    def set_lna(enabled: bool) -> bytes:
        return bytes([0x04 if enabled else 0x03])

    @staticmethod
    def query_lna() -> bytes:
        return b"\x05"
