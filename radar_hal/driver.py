"""Host driver for the Infineon Position2Go: a pyserial port speaking the board's protocol, robust to USB reality.

``Position2Go(port)`` opens any ``serial.serial_for_url`` string (a device path, ``socket://…``, ``spy://…``),
discovers endpoints by type, reads and configures the radar, and streams frames with the automatic trigger.
It resynchronizes after garbage or a partial message (waiting out the device's deaf state when it stopped
answering) and reconnects after unplug/replug, re-applying its configuration. hw_docs/position2go.md describes
the behaviour; position2go-protocol.md the wire protocol.

This module holds the public requests (information, settings, ``configure``); ``Position2Go`` gets the port and
exchanges from ``radar_hal.driver_session``, frames and streams from ``radar_hal.streaming`` and reconnecting
from ``radar_hal.reconnect``.
"""
from __future__ import annotations

import collections
import logging
import math
import threading
import time
from dataclasses import replace
from typing import Callable

import serial

from .config import ChirpConfig
from .driver_session import Position2GoSession
from .errors import VerificationError
from .protocol import (MAX_PAYLOAD, AdcConfig, BandwidthPerSecond, ChirpDuration, DeviceInfo, DriverVersion,
                       DspSettings, EndpointList, Ep0, FftInfo, FirmwareInfo, FlagState, FmcwConfig, FrameFormat,
                       MinFrameInterval, PgaLevel, Radx, Rbas, Rfmc, Rind, Rp2g, Rtdc, StreamDecoder, TargetList,
                       Temperature, TxPower)
from .reconnect import Reconnection
from .streaming import PIPELINE_MAX_DEPTH, FrameStreaming, StreamedFrame
from .timebase import FrameTimebase, LinkModel


class Position2Go(FrameStreaming, Reconnection, Position2GoSession):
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
