"""The emulated board's power-on state, its status codes and its endpoint command handlers: endpoint 0 (endpoint
list, firmware info, reset), RBAS (trigger, info, frame format; get-frame data is ``radar_hal.emulator_frames``),
RFMC, RADX, RP2G, RDPL, RIND, RCAL and RTDC, with the range checks and change notifications position2go-protocol.md
documents. ``EndpointHandlers`` is a base of ``radar_hal.emulator.Position2GoEmulator``.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass, field

import numpy as np

from .config import POWER_ON_ADC_RATE_HZ, POWER_ON_CHIRP, frame_format_adc_rate_hz
from .protocol import (ENDPOINT_TYPES, AdcCalibration, AdcConfig, AlgoCalibration, BandwidthPerSecond, ChirpDuration,
                       DeviceInfo, DopplerConfig, DriverVersion, DspSettings, EndpointInfo, EndpointList, FftInfo,
                       FirmwareInfo, FlagState, FmcwConfig, FrameFormat, MinFrameInterval, PgaLevel, RangeThreshold,
                       TargetList, Temperature, TxPower)

RF_MIN_KHZ, RF_MAX_KHZ = 24_025_000, 24_225_000
_BOOT = POWER_ON_CHIRP  # the power-on chirp, from its one definition

OK, BUSY, FRAME_TIMEOUT, BAD_INTERVAL, NO_ANTENNA, NO_SENSOR, BAD_FORMAT = 0, 2, 4, 5, 6, 7, 8
FREQ_RANGE, TX_RANGE, SIGNAL_PART, PARAM_RANGE, BAD_DIRECTION = 9, 0x0A, 0x0B, 0x0C, 0x20
RATE_RANGE, BAD_RESOLUTION, BAD_PGA, UNAVAILABLE, INVALID = 0x50, 0x51, 0x52, 0x8000, 0xFFFF
PENDING = object()


@dataclass
class DeviceState:
    """Everything a power cycle resets."""

    samples: int = _BOOT.samples_per_chirp
    chirps: int = _BOOT.chirps_per_frame
    rx_mask: int = 3
    signal_part: int = 2
    chirp_time_us: float = round(_BOOT.ramp_time_s * 1e6, 6)
    adc_rate_hz: int = POWER_ON_ADC_RATE_HZ
    adc_resolution: int = 12
    adc_post_cal: int = 0
    lower_khz: int = int(round(_BOOT.f_lower_hz / 1e3))
    upper_khz: int = int(round(_BOOT.f_upper_hz / 1e3))
    direction: int = 0
    tx_power: int = 7
    pga_level: int = 4
    duty_cycle: int = 1
    lna: int = 1
    doppler_khz: int = 24_120_000
    doppler_tx_power: int = 7
    trigger_us: int = 150_000
    trigger_t0: float = 0.0
    last_sent: int = -1
    frame_counter: int = 0
    temp_milli_c: int = 31_000
    last_reported_temp: int | None = None
    adc_cal: dict = field(default_factory=dict)
    algo_cal: dict = field(default_factory=dict)
    dsp: DspSettings = field(default_factory=DspSettings)
    last_codes: np.ndarray | None = None
    # (key, codes, frame payload) of frames synthesized ahead by prepare_next_frame, in frame order
    prepared: list = field(default_factory=list)


class EndpointHandlers:
    """Endpoint 0 and the endpoint handlers of ``Position2GoEmulator`` (each returns the status code, or
    ``PENDING`` when the status follows later)."""

    def _ep0(self, payload: bytes) -> None:
        if len(payload) != 1 or payload[0] > 2:
            return self._status(0, INVALID)
        cmd = payload[0]
        if cmd == 0:
            self._emit(0, EndpointList(tuple(EndpointInfo(ENDPOINT_TYPES[t], 1) for t in self.layout)).encode())
            return self._status(0, OK)
        if cmd == 1:
            self._emit(0, FirmwareInfo(*self.version, self.description).encode())
            return self._status(0, OK)
        if self.reset_hook is None:
            return self._status(0, INVALID)
        self._status(0, OK)
        if self.reset_hook == "empty":
            self._status(0, OK)
        else:
            out, link, free = bytes(self._out), list(self._link), self._link_free_s
            self.power_cycle()
            self._out += out
            self._link.extend(link)  # what was on its way still arrives
            self._link_free_s = free

    # --- RBAS ------------------------------------------------------------------------------------------------
    def _rbas(self, ep: int, p: bytes):
        s, cmd, n = self.s, p[0], len(p)
        if cmd == 0x01 and n == 2:
            return self._get_frame(ep, wait=p[1] != 0)
        if cmd == 0x02 and n == 5:
            interval = struct.unpack_from("<I", p, 1)[0]
            # The firmware stops the timer (manual mode) first and only then checks the new interval, so a
            # rejected interval leaves the board stopped.
            s.trigger_us = 0
            if interval == 0:
                return OK
            if interval < self.min_frame_interval_us():
                return BAD_INTERVAL
            s.trigger_us, s.trigger_t0, s.last_sent = interval, self.clock(), -1
            self._lag_s = 0.0
            self.trigger_runs += 1
            return OK
        if cmd == 0x03 and n == 8:
            return UNAVAILABLE
        if cmd == 0x20 and n == 1:
            self._emit(ep, DriverVersion(*(v & 0xFF for v in self.version)).encode())
            return OK
        if cmd == 0x22 and n == 1:
            self._emit(ep, DeviceInfo(RF_MIN_KHZ, RF_MAX_KHZ, 1, 2, 7, 1, 1, 2, 0, 1, self.description).encode())
            return OK
        if cmd == 0x30 and n == 2:
            if p[1] != 0:
                return NO_SENSOR
            self._emit(ep, Temperature(0, s.temp_milli_c).encode())
            return OK
        if cmd == 0x32 and n == 2:
            if p[1] != 0:
                return NO_ANTENNA
            self._emit(ep, TxPower(0, self._tx_power_milli_dbm()).encode())
            return OK
        if cmd == 0x34 and n == 1:
            self._emit(ep, ChirpDuration(self.chirp_duration_ns()).encode())
            return OK
        if cmd == 0x36 and n == 1:
            self._emit(ep, MinFrameInterval(self.min_frame_interval_us()).encode())
            return OK
        if cmd == 0x40 and n == 1:
            self._emit(ep, self._frame_format_msg())
            return OK
        if cmd == 0x41 and n == 11:
            code = self._set_frame_format(FrameFormat.decode(p))
            self._notify_frame_format_changed()
            return code
        if cmd == 0x42 and n == 1 and self.fft_info:
            self._emit(ep, FftInfo(256, 0, 1, 1.0).encode())
            return OK
        return INVALID

    def _set_frame_format(self, f: FrameFormat) -> int:
        s = self.s
        if self.triggered:
            return BUSY
        if f.signal_part != 2:
            return SIGNAL_PART
        if f.rx_mask > 3 or (f.rx_mask == 0 and self.rx_mask_zero == "reject"):
            return NO_ANTENNA
        if not 1 <= f.chirps_per_frame <= 64 or not 1 <= f.samples_per_chirp <= 256:
            return BAD_FORMAT
        if self.doppler_build and f.chirps_per_frame != 1:
            return BAD_FORMAT
        if f.samples_per_chirp not in (32, 64, 128, 256):
            return RATE_RANGE
        s.adc_rate_hz = frame_format_adc_rate_hz(f.samples_per_chirp, s.chirp_time_us)
        if f.chirps_per_frame * f.samples_per_chirp * 2 * 2 * 2 > 32768:
            return BAD_FORMAT
        s.samples, s.chirps, s.rx_mask, s.signal_part = (f.samples_per_chirp, f.chirps_per_frame, f.rx_mask,
                                                         f.signal_part)
        return OK

    def _notify_frame_format_changed(self) -> None:
        for tag in self.layout:
            if tag == "RBAS":
                self._emit(tag, self._frame_format_msg())
                self._emit(tag, ChirpDuration(self.chirp_duration_ns()).encode())
                self._emit(tag, MinFrameInterval(self.min_frame_interval_us()).encode())
            elif tag == "RADX" and self.adc_notify_on_frame_format:
                self._emit(tag, self._adc_msg())
            elif tag == "RFMC":
                self._emit(tag, BandwidthPerSecond(self.bandwidth_per_second()).encode())
            elif tag == "RTDC":
                self._emit(tag, TargetList(self.targets).encode())

    # --- RFMC ------------------------------------------------------------------------------------------------
    def _rfmc(self, ep: int, p: bytes):
        s, cmd, n = self.s, p[0], len(p)
        if cmd == 0x00 and n == 1:
            self._emit(ep, self._fmcw_msg())
            return OK
        if cmd == 0x02 and n == 1:
            self._emit(ep, BandwidthPerSecond(self.bandwidth_per_second()).encode())
            return OK
        if cmd == 0x01 and n == 11:
            c = FmcwConfig.decode(p)
            if self.triggered:
                return BUSY
            if not (RF_MIN_KHZ <= c.lower_khz <= RF_MAX_KHZ and RF_MIN_KHZ <= c.upper_khz <= RF_MAX_KHZ) \
                    or c.lower_khz > c.upper_khz:
                return FREQ_RANGE
            if not 1000 <= c.upper_khz - c.lower_khz <= 200_000:
                return FREQ_RANGE
            if c.tx_power > 7:
                return TX_RANGE
            if c.direction != 0:
                return BAD_DIRECTION
            s.lower_khz, s.upper_khz, s.direction, s.tx_power = c.lower_khz, c.upper_khz, c.direction, c.tx_power
            self._emit("RBAS", TxPower(0, self._tx_power_milli_dbm()).encode())
            self._emit(ep, self._fmcw_msg())
            self._emit(ep, BandwidthPerSecond(self.bandwidth_per_second()).encode())
            return OK
        return INVALID

    # --- RADX ------------------------------------------------------------------------------------------------
    def _radx(self, ep: int, p: bytes):
        s, cmd, n = self.s, p[0], len(p)
        if cmd == 0x00 and n == 1:
            self._emit(ep, self._adc_msg())
            return OK
        if cmd == 0x01 and n == 7:
            c = AdcConfig.decode(p)
            if self.triggered:
                return BUSY
            if c.sample_rate_hz == 0 or c.sample_rate_hz > 1_500_000:
                return RATE_RANGE
            if c.resolution_bits != 12:
                return BAD_RESOLUTION
            chirp_us = s.samples * 1e6 / c.sample_rate_hz
            if not 50 <= chirp_us <= 3000:
                return RATE_RANGE
            s.adc_rate_hz, s.adc_post_cal, s.chirp_time_us = c.sample_rate_hz, c.use_post_calibration, chirp_us
            self._emit("RBAS", ChirpDuration(self.chirp_duration_ns()).encode())
            self._emit("RBAS", MinFrameInterval(self.min_frame_interval_us()).encode())
            if "RFMC" in self.layout:
                self._emit("RFMC", BandwidthPerSecond(self.bandwidth_per_second()).encode())
            self._emit(ep, self._adc_msg())
            return OK
        return INVALID

    # --- RP2G ------------------------------------------------------------------------------------------------
    def _rp2g(self, ep: int, p: bytes):
        if p[0] == 0x00 and len(p) == 1:
            self._emit(ep, PgaLevel(self.s.pga_level).encode())
            return OK
        if p[0] == 0x01 and len(p) == 3:
            level = struct.unpack_from("<H", p, 1)[0]
            if level > 7:
                return BAD_PGA
            self.s.pga_level = level
            return OK
        return INVALID

    # --- RDPL ------------------------------------------------------------------------------------------------
    def _rdpl(self, ep: int, p: bytes):
        s = self.s
        if p[0] == 0x00 and len(p) == 1:
            self._emit(ep, DopplerConfig(s.doppler_khz, s.doppler_tx_power).encode())
            return OK
        if p[0] == 0x01 and len(p) == 6:
            c = DopplerConfig.decode(p)
            if self.triggered:
                return BUSY
            if not RF_MIN_KHZ <= c.frequency_khz <= RF_MAX_KHZ:
                return FREQ_RANGE
            if c.tx_power > 7:
                return TX_RANGE
            s.doppler_khz, s.doppler_tx_power = c.frequency_khz, c.tx_power
            self._emit("RBAS", TxPower(0, self._tx_power_milli_dbm()).encode())
            self._emit(ep, DopplerConfig(s.doppler_khz, s.doppler_tx_power).encode())
            return OK
        return INVALID

    # --- RIND ------------------------------------------------------------------------------------------------
    def _rind(self, ep: int, p: bytes):
        if len(p) != 1 or p[0] > 5:
            return INVALID
        cmd, s = p[0], self.s
        if cmd in (0, 1):
            s.duty_cycle = cmd
        elif cmd in (3, 4):
            s.lna = cmd - 3
        elif cmd == 2:
            self._emit(ep, FlagState(2, s.duty_cycle).encode())
        else:
            self._emit(ep, FlagState(5, s.lna).encode())
        return OK

    # --- RCAL ------------------------------------------------------------------------------------------------
    def _rcal(self, ep: int, p: bytes):
        cmd, n, s = p[0], len(p), self.s
        if cmd in (0x07, 0x0A) and n == 5:
            c = AlgoCalibration.decode(p, cmd)
            if c.distance_offset_cm > 100 or not -30 <= c.angle_offset_deg <= 30:
                return PARAM_RANGE
            s.algo_cal[cmd] = (c.distance_offset_cm, c.angle_offset_deg)
            return OK
        if n != 1:
            return INVALID
        if cmd in (0x01, 0x04):
            codes = s.last_codes if s.last_codes is not None else np.zeros(0, np.uint16)
            s.adc_cal[cmd] = np.asarray(codes, np.uint16).reshape(-1)[:32766].copy()
            return OK
        if cmd in (0x02, 0x05):
            self._emit(ep, AdcCalibration(cmd, s.adc_cal.get(cmd - 1, np.zeros(0, np.uint16))).encode())
            return OK
        if cmd in (0x03, 0x06):
            s.adc_cal.pop(cmd - 2, None)
            return OK
        if cmd in (0x08, 0x0B):
            d, a = s.algo_cal.get(cmd - 1, (0, 0))
            self._emit(ep, AlgoCalibration(cmd, d, a).encode())
            return OK
        if cmd in (0x09, 0x0C):
            s.algo_cal.pop(cmd - 2, None)
            return OK
        return INVALID

    # --- RTDC ------------------------------------------------------------------------------------------------
    def _rtdc(self, ep: int, p: bytes):
        cmd, n, s = p[0], len(p), self.s
        if cmd == 0x00 and n == 1:
            self._emit(ep, s.dsp.encode(0x00))
            return OK
        if cmd == 0x01 and n >= 18:
            raw = bytes(p[:DspSettings.LENGTH]) + s.dsp.encode(0x01)[n:] if n < DspSettings.LENGTH else p
            d = DspSettings.decode(raw, 0x01, min_length=18)
            if not _dsp_valid(d):
                return PARAM_RANGE
            s.dsp = d
            return OK
        if cmd == 0x02 and n == 1:
            self._emit(ep, TargetList(self.targets).encode())
            return OK
        if cmd == 0x03 and n == 1:
            self._emit(ep, RangeThreshold(s.dsp.range_threshold).encode())
            return OK
        return INVALID


def _dsp_valid(d: DspSettings) -> bool:
    return not (d.enable_tracking not in (0, 1) or d.mti_filter_length > 1000 or not 1 <= d.num_of_tracks <= 5
                or d.enable_mti_filter > 1 or not 1 <= d.range_mvg_avg_length <= 10 or d.speed_threshold > 1000
                or d.max_speed_kmh <= d.min_speed_kmh or d.range_threshold > 1000
                or d.max_range_cm < d.min_range_cm or d.max_range_cm > 5000 or d.min_range_cm >= d.max_range_cm)
