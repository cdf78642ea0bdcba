"""The radar base endpoint (RBAS) of the Position2Go: driver version, device info, temperature, TX power, chirp
duration, min frame interval, frame format and FFT info replies, and the ``Rbas`` request encoders (get frame data,
automatic trigger, …). Units are the wire's (kHz, µs, ns, m°C, m dBm); field names carry them.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass

from .payload_fields import check_payload, check_uint, cstring


@dataclass(frozen=True)
class DriverVersion:
    CODE = 0x21
    major: int
    minor: int
    revision: int

    @classmethod
    def decode(cls, payload: bytes) -> "DriverVersion":
        check_payload(payload, cls.CODE, "driver version", length=4)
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
        check_payload(payload, cls.CODE, "device info", min_length=17)
        fields = cls._S.unpack_from(payload, 0)[1:]
        return cls(*fields, cstring(payload[17:]))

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
        check_payload(payload, cls.CODE, "temperature", length=6)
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
        check_payload(payload, cls.CODE, "TX power", length=6)
        return cls(payload[1], struct.unpack_from("<i", payload, 2)[0])

    def encode(self) -> bytes:
        return struct.pack("<BBi", self.CODE, self.antenna, self.power_milli_dbm)


@dataclass(frozen=True)
class ChirpDuration:
    CODE = 0x35
    chirp_duration_ns: int

    @classmethod
    def decode(cls, payload: bytes) -> "ChirpDuration":
        check_payload(payload, cls.CODE, "chirp duration", length=5)
        return cls(struct.unpack_from("<I", payload, 1)[0])

    def encode(self) -> bytes:
        return struct.pack("<BI", self.CODE, self.chirp_duration_ns)


@dataclass(frozen=True)
class MinFrameInterval:
    CODE = 0x37
    min_interval_us: int

    @classmethod
    def decode(cls, payload: bytes) -> "MinFrameInterval":
        check_payload(payload, cls.CODE, "min frame interval", length=5)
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
        check_payload(payload, cls.CODE, "frame format", length=11)
        return cls(*cls._S.unpack(payload)[1:])

    def encode(self) -> bytes:
        return self._S.pack(self.CODE, check_uint(self.samples_per_chirp, 32, "samples_per_chirp"),
                            check_uint(self.chirps_per_frame, 32, "chirps_per_frame"),
                            check_uint(self.rx_mask, 8, "rx_mask"),
                            check_uint(self.signal_part, 8, "signal_part"))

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
        check_payload(payload, cls.CODE, "FFT info", length=11)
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
        return struct.pack("<BI", 0x02, check_uint(frame_interval_us, 32, "frame_interval_us"))

    @staticmethod
    def enable_test_mode(tx_mask: int, rx_mask: int, freq_khz: int, tx_power: int) -> bytes:
        return struct.pack("<BBBIB", 0x03, check_uint(tx_mask, 8, "tx_mask"), check_uint(rx_mask, 8, "rx_mask"),
                           check_uint(freq_khz, 32, "freq_khz"), check_uint(tx_power, 8, "tx_power"))

    @staticmethod
    def get_driver_version() -> bytes:
        return b"\x20"

    @staticmethod
    def get_device_info() -> bytes:
        return b"\x22"

    @staticmethod
    def get_temperature(sensor: int = 0) -> bytes:
        return bytes([0x30, check_uint(sensor, 8, "sensor")])

    @staticmethod
    def get_tx_power(antenna: int = 0) -> bytes:
        return bytes([0x32, check_uint(antenna, 8, "antenna")])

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
