"""Per-radar constants of the localizer, derived once: :class:`RadarSetup` from a radar's chirp configuration, the
anchor's modulation frequency for it, the calibration and the :class:`LocalizerConfig` (all checked here, so the
per-frame path does not check them again); the frame checks and ours' detection threshold that depend on them.

Frequencies in the setup are in FFT bins (``kappa_*``) unless the name says Hz; the scan steering is
``(N, 2, G)`` complex64 (samples × lower/upper sideband × grid of beat frequencies ``SCAN_STEP_BINS`` apart).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mifly.core.calibration_record import Calibration
from mifly.core import detection, dsp
from mifly.core.localizer_config import LocalizerConfig
from radar_hal.config import SPEED_OF_LIGHT_M_S, ChirpConfig
from radar_hal.frame import RadarFrame

__all__ = ["RadarSetup", "make_radar_setup", "detection_threshold", "check_frame", "SCAN_STEP_BINS", "ADC_MAX_CODE"]

#: Grid step of ours' detection scan over the beat window, bins (the maximum is interpolated between).
SCAN_STEP_BINS = 0.25
ADC_MAX_CODE = 4095


@dataclass(frozen=True)
class RadarSetup:
    """Per-radar constants derived once from config, f_mod and calibration."""

    name: str
    cfg: ChirpConfig
    f_mod_hz: float
    kappa_mod: float
    kappa_beat_lo: float
    kappa_beat_hi: float
    tol_bins: float
    range_per_bin_m: float
    wavelength_m: float
    sin_per_rad: float
    rx_phase_offset_rad: float
    range_bias_m: float
    stamp_to_obs_s: float  # stamp − observation time: the calibration's latency_s plus the sampling-centroid offset
    scan_steering: np.ndarray
    scan_width_bins: float


def make_radar_setup(name: str, cfg, f_mod, config: LocalizerConfig, calibration: Calibration) -> RadarSetup:
    """The setup of radar ``name`` (``cfg``: its ChirpConfig, ``f_mod``: the anchor's nominal modulation frequency
    for it, Hz); ValueError naming the parameter when they do not fit the configuration."""
    c = config
    if not isinstance(cfg, ChirpConfig):
        raise ValueError(f"radar_configs[{name!r}] must be a ChirpConfig, got {type(cfg).__name__}")
    if cfg.num_rx != 2:
        raise ValueError(f"radar_configs[{name!r}].num_rx must be 2 (angle needs both RX), got {cfg.num_rx}")
    if isinstance(f_mod, bool) or not isinstance(f_mod, (int, float)) or not math.isfinite(f_mod):
        raise ValueError(f"f_mod_hz[{name!r}] must be a finite number, got {f_mod!r}")
    bin_hz = cfg.bin_hz
    range_per_bin = cfg.range_resolution_m
    doppler_bins = 2.0 * c.max_speed_m_s * cfg.center_hz / SPEED_OF_LIGHT_M_S / bin_hz
    kb_lo = c.min_range_m / range_per_bin - doppler_bins
    kb_hi = c.max_range_m / range_per_bin + doppler_bins
    km = float(f_mod) / bin_hz
    tol = c.f_mod_tolerance_hz / bin_hz
    if not 0.0 < f_mod < 0.5 * cfg.fs_hz:
        raise ValueError(f"f_mod_hz[{name!r}] must be within (0, fs/2 = {0.5 * cfg.fs_hz:.0f}) Hz, got {f_mod!r}")
    kb_max = c.max_range_m / range_per_bin
    if km - kb_max <= 0.5:
        raise ValueError(
            f"f_mod_hz[{name!r}] = {f_mod!r} Hz puts the lower sideband on DC for max_range_m = {c.max_range_m}:"
            f" it must exceed the beat frequency at max range by half a bin ({(kb_max + 0.5) * bin_hz:.0f} Hz)")
    if (kb_hi - kb_lo) < 2.0 * c.snr_gap_bins + 1.0:
        raise ValueError(f"max_range_m - min_range_m must span more than 2·snr_gap_bins + 1 FFT bins "
                        f"({(2 * c.snr_gap_bins + 1) * range_per_bin:.2f} m) for the paper's SNR")
    N = cfg.samples_per_chirp
    # the estimator's search limits, checked here once (the per-frame path does not check them again)
    if not (-N / 2 <= kb_lo <= kb_hi <= N / 2):
        raise ValueError(f"radar_configs[{name!r}]: the beat window {kb_lo:.2f}–{kb_hi:.2f} bins (min_range_m, "
                        f"max_range_m, max_speed_m_s) must lie within ±{N / 2:g} bins")
    if not 0.0 < km <= N / 2 or not 0.0 <= tol <= N / 4:
        raise ValueError(f"f_mod_hz[{name!r}] / f_mod_tolerance_hz: {km:.2f} ± {tol:.2f} bins must lie within "
                        f"(0, {N / 2:g}] ± [0, {N / 4:g}] bins")
    cal = calibration.radars[name]
    lam = cfg.wavelength_m
    n_grid = int(np.ceil((kb_hi - kb_lo) / SCAN_STEP_BINS)) + 1
    kb_grid = kb_lo + SCAN_STEP_BINS * np.arange(n_grid)
    kap = np.stack([kb_grid - km, kb_grid + km])  # (2, G)
    # (N, 2, G), single precision as the scan uses it
    steering = np.exp(-2j * np.pi / N * dsp.centred_index(N)[:, None, None] * kap[None]).astype(np.complex64)
    return RadarSetup(name=name, cfg=cfg, f_mod_hz=float(f_mod), kappa_mod=km, kappa_beat_lo=kb_lo,
                      kappa_beat_hi=kb_hi, tol_bins=tol, range_per_bin_m=range_per_bin, wavelength_m=lam,
                      sin_per_rad=lam / (2.0 * np.pi * cfg.rx_spacing_m),
                      rx_phase_offset_rad=float(cal.rx_phase_offset_rad), range_bias_m=float(cal.range_bias_m),
                      # observations refer to the frame's sampling centroid t_c = t_mid − Δ (frames.md §8)
                      stamp_to_obs_s=float(getattr(cal, "latency_s", 0.0)) + cfg.sampling_centroid_offset_s,
                      scan_steering=steering,
                      scan_width_bins=float(kb_grid[-1] - kb_grid[0]))


def detection_threshold(st: RadarSetup, config: LocalizerConfig, num_chirps: int) -> float:
    """Ours' detection threshold on ``T_max`` for a frame of radar ``st`` with ``num_chirps`` chirps
    (:func:`mifly.core.detection.detection_threshold` at ``false_alarm_probability``)."""
    c = config
    Q, N = 2 * int(num_chirps), st.cfg.samples_per_chirp
    n_cols = (c.trend_order + 1) + 2 + c.max_interferers
    return detection.detection_threshold(c.false_alarm_probability, Q, N, st.scan_width_bins,
                                        float(2 * Q * max(N - n_cols, 1)))


def check_frame(st: RadarSetup, frame, where: str) -> None:
    """ValueError naming ``where`` unless ``frame`` is a RadarFrame of radar ``st``'s shape with finite time stamp
    and 12-bit codes."""
    if not isinstance(frame, RadarFrame):
        raise ValueError(f"{where} must be a RadarFrame, got {type(frame).__name__}")
    cfg = st.cfg
    if frame.num_rx != 2:
        raise ValueError(f"{where}.codes must hold 2 RX antennas, got {frame.num_rx} (rx_mask={frame.rx_mask})")
    if frame.num_samples != cfg.samples_per_chirp:
        raise ValueError(f"{where}.codes must have {cfg.samples_per_chirp} samples per chirp as configured, "
                        f"got {frame.num_samples}")
    if frame.num_chirps < 1:
        raise ValueError(f"{where}.codes must hold at least one chirp")
    t = frame.timestamp_s
    if isinstance(t, bool) or not isinstance(t, (int, float, np.floating)) or not math.isfinite(t):
        raise ValueError(f"{where}.timestamp_s must be a finite number, got {t!r}")
    codes = frame.codes
    if codes.size and ((codes.dtype.kind != "u" and codes.min() < 0) or codes.max() > ADC_MAX_CODE):
        raise ValueError(f"{where}.codes must be 12-bit ADC codes 0…{ADC_MAX_CODE}")
