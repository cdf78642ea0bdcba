"""Commands and replies of every Position2Go endpoint as payload encoders and typed frozen dataclasses.

Units are the wire's (kHz, µs, ns, m°C, m dBm, cm, km/h); field names carry them. Each reply dataclass has
``CODE`` (its message code), ``decode(payload)`` (MalformedReply unless code and exact length match) and
``encode()`` (the payload as the device sends it; the emulator uses it). Request encoders live on one class
per endpoint type (``Ep0``, ``Rbas``, ``Rfmc``, ``Radx``, ``Rp2g``, ``Rdpl``, ``Rind``, ``Rcal``, ``Rtdc``)
and return payload bytes; framing with the endpoint number is done by ``framing.encode_payload_message``.
Reference: position2go-protocol.md §3-§9.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

from ..errors import MalformedReply


def _need(payload: bytes, code: int, name: str, *, length: int | None = None, min_length: int | None = None):
    if not payload:
        raise MalformedReply(f"{name}: empty payload")
    if payload[0] != code:
        raise MalformedReply(f"{name}: message code 0x{payload[0]:02X}, expected 0x{code:02X}")
    if length is not None and len(payload) != length:
        raise MalformedReply(f"{name}: payload length {len(payload)}, expected {length}")
    if min_length is not None and len(payload) < min_length:
        raise MalformedReply(f"{name}: payload length {len(payload)}, expected at least {min_length}")


def _u(value, bits: int, name: str) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not 0 <= value < (1 << bits):
        raise ValueError(f"{name} must be an integer within 0…{(1 << bits) - 1}, got {value!r}")
    return int(value)


def _i(value, bits: int, name: str) -> int:
    lim = 1 << (bits - 1)
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not -lim <= value < lim:
        raise ValueError(f"{name} must be an integer within {-lim}…{lim - 1}, got {value!r}")
    return int(value)


def _cstring(raw: bytes) -> str:
    return raw.split(b"\x00", 1)[0].decode("latin-1")


# --- endpoint types -----------------------------------------------------------------------------------------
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
        _need(payload, cls.CODE, "endpoint list", min_length=2)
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
        _need(payload, cls.CODE, "firmware info", min_length=7)
        major, minor, build = struct.unpack_from("<HHH", payload, 1)
        return cls(major, minor, build, _cstring(payload[7:]))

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


# --- RBAS ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class DriverVersion:
    CODE = 0x21
    major: int
    minor: int
    revision: int

    @classmethod
    def decode(cls, payload: bytes) -> "DriverVersion":
        _need(payload, cls.CODE, "driver version", length=4)
        return cls(payload[1], payload[2], payload[3])

    def encode(self) -> bytes:
        return bytes([self.CODE, self.major, self.minor, self.revision])


@dataclass(frozen=True)
class DeviceInfo:
    """Reply 0x23 of RBAS. ``data_format``: 0 real, 1 complex I/Q in blocks, 2 complex interleaved."""

    CODE = 0x23
    min_rf_khz: int
    max_rf_khz: int
    num_tx: int
    num_rx: int
    max_tx_power: int
    num_temp_sensors: int
    hw_major: int
    hw_minor: int
    interleaved_rx: int
    data_format: int
    description: str

    _S = struct.Struct("<BIIBBBBBBBB")

    @classmethod
    def decode(cls, payload: bytes) -> "DeviceInfo":
        _need(payload, cls.CODE, "device info", min_length=17)
        fields = cls._S.unpack_from(payload, 0)[1:]
        return cls(*fields, _cstring(payload[17:]))

    def encode(self) -> bytes:
        return self._S.pack(self.CODE, self.min_rf_khz, self.max_rf_khz, self.num_tx, self.num_rx,
                            self.max_tx_power, self.num_temp_sensors, self.hw_major, self.hw_minor,
                            self.interleaved_rx, self.data_format) + self.description.encode("latin-1") + b"\x00"


@dataclass(frozen=True)
class Temperature:
    CODE = 0x31
    sensor: int
    temp_milli_c: int

    @property
    def temp_c(self) -> float:
        return self.temp_milli_c / 1000.0

    @classmethod
    def decode(cls, payload: bytes) -> "Temperature":
        _need(payload, cls.CODE, "temperature", length=6)
        return cls(payload[1], struct.unpack_from("<i", payload, 2)[0])

    def encode(self) -> bytes:
        return struct.pack("<BBi", self.CODE, self.sensor, self.temp_milli_c)


@dataclass(frozen=True)
class TxPower:
    CODE = 0x33
    antenna: int
    power_milli_dbm: int

    @property
    def power_dbm(self) -> float:
        return self.power_milli_dbm / 1000.0

    @classmethod
    def decode(cls, payload: bytes) -> "TxPower":
        _need(payload, cls.CODE, "TX power", length=6)
        return cls(payload[1], struct.unpack_from("<i", payload, 2)[0])

    def encode(self) -> bytes:
        return struct.pack("<BBi", self.CODE, self.antenna, self.power_milli_dbm)


@dataclass(frozen=True)
class ChirpDuration:
    CODE = 0x35
    chirp_duration_ns: int

    @classmethod
    def decode(cls, payload: bytes) -> "ChirpDuration":
        _need(payload, cls.CODE, "chirp duration", length=5)
        return cls(struct.unpack_from("<I", payload, 1)[0])

    def encode(self) -> bytes:
        return struct.pack("<BI", self.CODE, self.chirp_duration_ns)


@dataclass(frozen=True)
class MinFrameInterval:
    CODE = 0x37
    min_interval_us: int

    @classmethod
    def decode(cls, payload: bytes) -> "MinFrameInterval":
        _need(payload, cls.CODE, "min frame interval", length=5)
        return cls(struct.unpack_from("<I", payload, 1)[0])

    def encode(self) -> bytes:
        return struct.pack("<BI", self.CODE, self.min_interval_us)


@dataclass(frozen=True)
class FrameFormat:
    """Frame format (reply 0x41; the set command 0x41 has the same layout). ``signal_part`` 2 = I and Q."""

    CODE = 0x41
    samples_per_chirp: int
    chirps_per_frame: int
    rx_mask: int
    signal_part: int = 2
    _S = struct.Struct("<BIIBB")

    @classmethod
    def decode(cls, payload: bytes) -> "FrameFormat":
        _need(payload, cls.CODE, "frame format", length=11)
        return cls(*cls._S.unpack(payload)[1:])

    def encode(self) -> bytes:
        return self._S.pack(self.CODE, _u(self.samples_per_chirp, 32, "samples_per_chirp"),
                            _u(self.chirps_per_frame, 32, "chirps_per_frame"), _u(self.rx_mask, 8, "rx_mask"),
                            _u(self.signal_part, 8, "signal_part"))

    @property
    def num_rx(self) -> int:
        """Antennas contained in a frame of the newer firmware (rx_mask 1 or 2 → 1, otherwise 2)."""
        return 1 if self.rx_mask in (1, 2) else 2


@dataclass(frozen=True)
class FftInfo:
    """Reply 0x43 of RBAS (newer firmware only). ``window_type`` enum values are undocumented."""

    CODE = 0x43
    fft_window_size: int
    window_type: int
    mean_removed: int
    scaling_factor: float
    _S = struct.Struct("<BIBBf")

    @classmethod
    def decode(cls, payload: bytes) -> "FftInfo":
        _need(payload, cls.CODE, "FFT info", length=11)
        return cls(*cls._S.unpack(payload)[1:])

    def encode(self) -> bytes:
        return self._S.pack(self.CODE, self.fft_window_size, self.window_type, self.mean_removed,
                            self.scaling_factor)


class Rbas:
    """Radar base endpoint requests."""

    FRAME_DATA, GET_FRAME_DATA, SET_AUTO_TRIGGER, ENABLE_TEST_MODE = 0x00, 0x01, 0x02, 0x03
    GET_DRIVER_VERSION, GET_DEVICE_INFO, GET_TEMPERATURE, GET_TX_POWER = 0x20, 0x22, 0x30, 0x32
    GET_CHIRP_DURATION, GET_MIN_FRAME_INTERVAL = 0x34, 0x36
    GET_FRAME_FORMAT, SET_FRAME_FORMAT, GET_FFT_INFO = 0x40, 0x41, 0x42

    @staticmethod
    def get_frame_data(wait: bool = True) -> bytes:
        return bytes([0x01, 1 if wait else 0])

    @staticmethod
    def set_automatic_trigger(frame_interval_us: int) -> bytes:
        """Start the automatic trigger with this interval (µs); 0 stops it."""
        return struct.pack("<BI", 0x02, _u(frame_interval_us, 32, "frame_interval_us"))

    @staticmethod
    def enable_test_mode(tx_mask: int, rx_mask: int, freq_khz: int, tx_power: int) -> bytes:
        return struct.pack("<BBBIB", 0x03, _u(tx_mask, 8, "tx_mask"), _u(rx_mask, 8, "rx_mask"),
                           _u(freq_khz, 32, "freq_khz"), _u(tx_power, 8, "tx_power"))

    @staticmethod
    def get_driver_version() -> bytes:
        return b"\x20"

    @staticmethod
    def get_device_info() -> bytes:
        return b"\x22"

    @staticmethod
    def get_temperature(sensor: int = 0) -> bytes:
        return bytes([0x30, _u(sensor, 8, "sensor")])

    @staticmethod
    def get_tx_power(antenna: int = 0) -> bytes:
        return bytes([0x32, _u(antenna, 8, "antenna")])

    @staticmethod
    def get_chirp_duration() -> bytes:
        return b"\x34"

    @staticmethod
    def get_min_frame_interval() -> bytes:
        return b"\x36"

    @staticmethod
    def get_frame_format() -> bytes:
        return b"\x40"

    @staticmethod
    def set_frame_format(fmt: FrameFormat) -> bytes:
        return fmt.encode()

    @staticmethod
    def get_fft_info() -> bytes:
        return b"\x42"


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
        _need(payload, cls.CODE, "FMCW config", length=11)
        return cls(*cls._S.unpack(payload)[1:])

    def encode(self) -> bytes:
        return self._S.pack(self.CODE, _u(self.lower_khz, 32, "lower_khz"), _u(self.upper_khz, 32, "upper_khz"),
                            _u(self.direction, 8, "direction"), _u(self.tx_power, 8, "tx_power"))


@dataclass(frozen=True)
class BandwidthPerSecond:
    """Reply 0x02 of RFMC (same code as the request): swept bandwidth per second, MHz/s."""

    CODE = 0x02
    mhz_per_s: int

    @classmethod
    def decode(cls, payload: bytes) -> "BandwidthPerSecond":
        _need(payload, cls.CODE, "bandwidth per second", length=5)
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
        _need(payload, cls.CODE, "ADC config", length=7)
        return cls(*cls._S.unpack(payload)[1:])

    def encode(self) -> bytes:
        return self._S.pack(self.CODE, _u(self.sample_rate_hz, 32, "sample_rate_hz"),
                            _u(self.resolution_bits, 8, "resolution_bits"),
                            _u(self.use_post_calibration, 8, "use_post_calibration"))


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
        _need(payload, cls.CODE, "PGA level", length=3)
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
        return struct.pack("<BH", 0x01, _u(level, 16, "level"))


# --- RDPL ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class DopplerConfig:
    CODE = 0x01
    frequency_khz: int
    tx_power: int
    _S = struct.Struct("<BIB")

    @classmethod
    def decode(cls, payload: bytes) -> "DopplerConfig":
        _need(payload, cls.CODE, "Doppler config", length=6)
        return cls(*cls._S.unpack(payload)[1:])

    def encode(self) -> bytes:
        return self._S.pack(self.CODE, _u(self.frequency_khz, 32, "frequency_khz"), _u(self.tx_power, 8, "tx_power"))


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
        _need(payload, code, "industrial flag", length=2)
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


# --- RCAL ----------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class AdcCalibration:
    """Reply 0x02 (flash) or 0x05 (SRAM) of RCAL: u16 byte count then that many bytes of u16 samples."""

    code: int
    samples: np.ndarray

    @classmethod
    def decode(cls, payload: bytes, code: int) -> "AdcCalibration":
        _need(payload, code, "ADC calibration", min_length=3)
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
        _need(payload, code, "algorithm calibration", length=5)
        d, a = struct.unpack_from("<Hh", payload, 1)
        return cls(code, d, a)

    def encode(self) -> bytes:
        return struct.pack("<BHh", self.code, _u(self.distance_offset_cm, 16, "distance_offset_cm"),
                           _i(self.angle_offset_deg, 16, "angle_offset_deg"))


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
            _need(payload, code, "DSP settings", length=cls.LENGTH)
        else:
            _need(payload, code, "DSP settings", min_length=min_length)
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
        _need(payload, cls.CODE, "target list", min_length=2)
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
        _need(payload, cls.CODE, "range threshold", length=3)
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
