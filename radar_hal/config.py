"""Chirp configuration of a Position2Go and the metrics derived from it (SI units).

The configuration is what is set on (or read back from) the device; the properties are derived metrics.
``ChirpConfig()`` holds the board's power-on chirp with the sample rate a set-frame-format gives it
(``sample_rate_hz=None``: samples / ramp time); :data:`POWER_ON_CHIRP` is the power-on chirp exactly as a fresh
board reports it, sample rate included (:data:`POWER_ON_ADC_RATE_HZ`). Those, and
:func:`frame_format_adc_rate_hz` (the rate a set-frame-format sets), are the one definition the emulator, the
anchor planner and the CLI use (hw_docs/position2go.md §3, hw_docs/anchor-planning.md §5).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

SPEED_OF_LIGHT_M_S = 299_792_458.0

RF_MIN_HZ = 24.025e9
RF_MAX_HZ = 24.225e9
ALLOWED_SAMPLES = (32, 64, 128, 256)

#: The ADC rate a Position2Go reports from power-on until its first set-frame-format, Hz: the firmware's sampling
#: constant, 10^8 / ((300 µs × 100) / 64) in integer arithmetic (Infineon's Position2Go firmware configuration).
POWER_ON_ADC_RATE_HZ = 10**8 // ((300 * 100) // 64)  # 213 675


def frame_format_adc_rate_hz(samples_per_chirp: int, chirp_time_us: float) -> int:
    """The ADC rate a set-frame-format gives the board, Hz: samples × 10^6 / chirp time (µs), which stays at its
    value (300 µs at power-on) — 213 333 Hz for 64 samples. Reported as a whole number of Hz; that it is truncated
    (not rounded, nor quantised by the ADC timer) is an assumption to check on a board."""
    return int(samples_per_chirp * 1e6 / round(float(chirp_time_us), 6))


@dataclass(frozen=True)
class ChirpConfig:
    """FMCW chirp and frame configuration of one radar.

    Attributes:
        f_lower_hz, f_upper_hz: chirp start and stop frequency (up-chirp), Hz.
        ramp_time_s: duration of the sampled up-ramp, s (300 µs on the board).
        samples_per_chirp: complex samples per chirp and RX (32, 64, 128 or 256).
        chirps_per_frame: chirps per frame (1…64).
        sample_rate_hz: ADC sample rate; ``None`` means ``samples_per_chirp / ramp_time_s`` as the firmware sets it.
        chirp_overhead_s: ramp-down plus steady-state time after each ramp (100 µs + 100 µs).
        rx_spacing_m: RX1–RX2 antenna spacing (6.22 mm on HW 1.2).
        num_rx: receive antennas in each frame (2 with rx_mask 3).
    """

    f_lower_hz: float = RF_MIN_HZ
    f_upper_hz: float = RF_MAX_HZ
    ramp_time_s: float = 300e-6
    samples_per_chirp: int = 64
    chirps_per_frame: int = 16
    sample_rate_hz: float | None = None
    chirp_overhead_s: float = 200e-6
    rx_spacing_m: float = 6.22e-3
    num_rx: int = 2
    adc_bits: int = field(default=12, repr=False)

    def __post_init__(self):
        def bad(name, msg):
            raise ValueError(f"{name} {msg}, got {getattr(self, name)!r}")

        for name in ("f_lower_hz", "f_upper_hz", "ramp_time_s", "chirp_overhead_s", "rx_spacing_m"):
            v = getattr(self, name)
            if not isinstance(v, (int, float)) or not math.isfinite(v):
                bad(name, "must be a finite number")
        if not (RF_MIN_HZ <= self.f_lower_hz < self.f_upper_hz <= RF_MAX_HZ):
            bad("f_lower_hz", f"and f_upper_hz must satisfy {RF_MIN_HZ:.0f} <= lower < upper <= {RF_MAX_HZ:.0f} Hz"
                f" (upper={self.f_upper_hz!r})")
        if not (50e-6 <= self.ramp_time_s <= 3000e-6):
            bad("ramp_time_s", "must be within 50e-6…3000e-6 s")
        if not (0 <= self.chirp_overhead_s <= 1e-2):
            bad("chirp_overhead_s", "must be within 0…0.01 s")
        if not (1e-4 <= self.rx_spacing_m <= 0.1):
            bad("rx_spacing_m", "must be within 1e-4…0.1 m")
        if not isinstance(self.samples_per_chirp, int) or self.samples_per_chirp not in ALLOWED_SAMPLES:
            bad("samples_per_chirp", f"must be one of {ALLOWED_SAMPLES}")
        if not isinstance(self.chirps_per_frame, int) or not (1 <= self.chirps_per_frame <= 64):
            bad("chirps_per_frame", "must be an integer within 1…64")
        if self.num_rx not in (1, 2):
            bad("num_rx", "must be 1 or 2")
        if self.sample_rate_hz is not None:
            if not isinstance(self.sample_rate_hz, (int, float)) or not (0 < self.sample_rate_hz <= 1.5e6):
                bad("sample_rate_hz", "must be within (0, 1.5e6] Hz")

    # --- derived metrics -------------------------------------------------------------------------------
    @property
    def fs_hz(self) -> float:
        """Complex sample rate actually used, Hz."""
        return float(self.sample_rate_hz) if self.sample_rate_hz is not None else self.samples_per_chirp / self.ramp_time_s

    @property
    def bandwidth_hz(self) -> float:
        """Swept bandwidth of the ramp, Hz."""
        return self.f_upper_hz - self.f_lower_hz

    @property
    def slope_hz_per_s(self) -> float:
        """Chirp slope k = B / T_ramp, Hz/s."""
        return self.bandwidth_hz / self.ramp_time_s

    @property
    def center_hz(self) -> float:
        return 0.5 * (self.f_lower_hz + self.f_upper_hz)

    @property
    def wavelength_m(self) -> float:
        """Wavelength at the centre frequency, m."""
        return SPEED_OF_LIGHT_M_S / self.center_hz

    @property
    def sampled_time_s(self) -> float:
        """Duration of the sampled part of the ramp, N / fs, s."""
        return self.samples_per_chirp / self.fs_hz

    @property
    def bin_hz(self) -> float:
        """FFT bin width fs / N, Hz."""
        return self.fs_hz / self.samples_per_chirp

    @property
    def beat_hz_per_m(self) -> float:
        """Beat frequency per metre of one-way range, 2k/c, Hz/m."""
        return 2.0 * self.slope_hz_per_s / SPEED_OF_LIGHT_M_S

    @property
    def range_resolution_m(self) -> float:
        """Range per FFT bin, c / (2 k N / fs), m."""
        return self.bin_hz / self.beat_hz_per_m

    @property
    def chirp_period_s(self) -> float:
        """Time from one chirp start to the next, s."""
        return self.ramp_time_s + self.chirp_overhead_s

    @property
    def sampling_centroid_offset_s(self) -> float:
        """``t_mid − t_c`` (hw_docs/frames.md §8): how far the mean instant of a frame's ADC samples lies before
        its acquisition mid-point, s. Each chirp samples its ramp from the chirp's start (sample n at ``n / fs``)
        and the chirp overhead follows, so every chirp's samples are centred ``T_chirp/2 − (N − 1)/(2 fs)`` before
        its period's centre (0.102 ms for 64 samples over 300 µs in a 500 µs period)."""
        return self.chirp_period_s / 2.0 - (self.samples_per_chirp - 1) / (2.0 * self.fs_hz)

    @property
    def frame_duration_s(self) -> float:
        """Time the chirps of one frame take, s."""
        return self.chirps_per_frame * self.chirp_period_s

    @property
    def frame_bytes(self) -> int:
        """Packed sample bytes of one frame (12-bit samples, I and Q)."""
        total = self.chirps_per_frame * self.samples_per_chirp * self.num_rx * 2
        return (total * self.adc_bits + 7) // 8

    def with_(self, **changes) -> "ChirpConfig":
        """A copy with some fields changed (validated)."""
        return replace(self, **changes)


#: The chirp a Position2Go reports from power-on until it is configured (what ``mifly run`` flies with on a board
#: nobody configured): ``ChirpConfig()`` with the power-on ADC rate.
POWER_ON_CHIRP = ChirpConfig(sample_rate_hz=float(POWER_ON_ADC_RATE_HZ))


def as_configured(cfg: ChirpConfig) -> ChirpConfig:
    """``cfg`` as the board reports it once configured with it: a sample rate left to the firmware (None) becomes
    what a set-frame-format sets (:func:`frame_format_adc_rate_hz`)."""
    if cfg.sample_rate_hz is not None:
        return cfg
    return cfg.with_(sample_rate_hz=float(frame_format_adc_rate_hz(cfg.samples_per_chirp, cfg.ramp_time_s * 1e6)))
