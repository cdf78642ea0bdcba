"""The other radar's chirps in this radar's IF: via the anchor (cross-polarized) and by direct radar-to-radar coupling.

The two radars free-run, so the aggressor's chirps sit at arbitrary times relative to the victim's. The victim's IF
of the aggressor's signal has the instantaneous frequency

    f_d(t) = f_victim(t) − f_aggressor(t − τ) − δf              (δf: the aggressor's carrier offset)

Both sweeps are piecewise linear (up-ramp, ramp-down, steady at the start frequency, TX off between frames), so
f_d is piecewise linear. It lies inside the anti-alias passband only where it crosses zero, for a few tens of ns
(|df_d/dt| ≈ 10¹² Hz/s against a ~100 kHz passband); the filter turns each crossing into its impulse response.
By stationary phase, a crossing at t_c with rate α contributes

    y(t) = A · e^{jψ} · e^{j sgn(α) π/4} / sqrt(|α|) · h(t − t_c)

(h: the low-pass impulse response, ψ: the unsynchronized carriers' phase, uniform; A: the amplitude the tone would
have). Parallel up-ramps with an offset inside the passband give a steady tone at ``f_d`` for their overlap,
filtered by ``H(f_d)``. Crossings before the victim's first sample of a chirp, and the victim's own ramp-down, are
not modelled (the ADC samples only the up-ramp). The model needs the anti-alias low-pass (IfChain.lowpass_hz):
without a filter the ADC would fold the whole sweep, which no real receiver does.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mifly.sim.ifchain import IfChain
from mifly.core.validate import check_range
from radar_hal.config import ChirpConfig

__all__ = ["RadarInterference", "crossing_bursts", "burst_samples"]


@dataclass(frozen=True)
class RadarInterference:
    """How much of the other radar reaches this one.

    Attributes:
        via_anchor: model the other radar's chirps re-emitted by the anchor (both antenna sets, each with its
            switching and polarization coupling).
        direct_coupling_db: post-FFT SNR (same definition as ``Scenario.leakage_db``) that a CW tone from the other
            radar's TX would have in this radar's RX over the direct path on the drone; None: no direct path.
        carrier_offset_hz: the other radar's carrier minus this radar's, Hz (the two boards' reference crystals
            differ by tens of ppm: ±0.5 MHz at 24 GHz).
        ramp_down_fraction: share of ``chirp_overhead_s`` the ramp back to the start frequency takes; the rest is
            steady at the start frequency.
    """

    via_anchor: bool = True
    direct_coupling_db: float | None = 30.0
    carrier_offset_hz: float = 150e3
    ramp_down_fraction: float = 0.5

    def __post_init__(self):
        if not isinstance(self.via_anchor, bool):
            raise ValueError(f"via_anchor must be a bool, got {self.via_anchor!r}")
        if self.direct_coupling_db is not None:
            check_range(self.direct_coupling_db, "direct_coupling_db", -50.0, 150.0)
        check_range(self.carrier_offset_hz, "carrier_offset_hz", -1e8, 1e8)
        check_range(self.ramp_down_fraction, "ramp_down_fraction", 0.0, 1.0, lo_open=True)


def _segments(cfg: ChirpConfig, ramp_down_fraction: float):
    """Aggressor sweep segments relative to its chirp start: (start_s, duration_s, start_freq_rel_hz, slope)."""
    t_down = cfg.chirp_overhead_s * ramp_down_fraction
    out = [(0.0, cfg.ramp_time_s, 0.0, cfg.slope_hz_per_s)]
    if t_down > 0:
        out.append((cfg.ramp_time_s, t_down, cfg.bandwidth_hz, -cfg.bandwidth_hz / t_down))
    rest = cfg.chirp_overhead_s - t_down
    if rest > 0:
        out.append((cfg.ramp_time_s + t_down, rest, 0.0, 0.0))
    return out


def crossing_bursts(victim: ChirpConfig, victim_chirp_start_s: np.ndarray, aggressor: ChirpConfig,
                    aggressor_frame_start_s: np.ndarray, delay_s: float, model: RadarInterference,
                    steady_band_hz: float):
    """Where the aggressor's sweep crosses the victim's within the victim's sampled up-ramps.

    Args:
        victim_chirp_start_s: (C,) the victim's chirp starts (host clock), s.
        aggressor_frame_start_s: (F,) the aggressor's frame starts, s.
        delay_s: propagation delay aggressor TX → victim RX, s.
        steady_band_hz: parallel ramps whose constant offset is within ±this give a steady tone.

    Returns:
        ``(crossings, tones)``: crossings = list of ``(chirp_index, t_c_s, alpha_hz_per_s)``; tones = list of
        ``(chirp_index, t_from_s, t_to_s, f_d_hz)`` for parallel sweeps inside the band.
    """
    v = np.asarray(victim_chirp_start_s, dtype=float)
    F = np.asarray(aggressor_frame_start_s, dtype=float)
    ta = aggressor.chirp_period_s
    t_lo, t_hi = v[0], v[-1] + victim.ramp_time_s
    F = F[(F + aggressor.frame_duration_s + delay_s > t_lo) & (F + delay_s < t_hi)]
    crossings, tones = [], []
    if F.size == 0:
        return crossings, tones
    s = (F[:, None] + np.arange(aggressor.chirps_per_frame) * ta).reshape(-1) + delay_s  # (J,) delayed chirp starts
    df0 = aggressor.f_lower_hz + model.carrier_offset_hz - victim.f_lower_hz
    kv = victim.slope_hz_per_s
    for b, d, f_rel, slope in _segments(aggressor, model.ramp_down_fraction):
        lo = np.maximum(v[:, None], s[None, :] + b)
        hi = np.minimum(v[:, None] + victim.ramp_time_s, s[None, :] + b + d)
        ok = hi > lo
        if not ok.any():
            continue
        ci, ji = np.nonzero(ok)
        lo, hi = lo[ci, ji], hi[ci, ji]
        fd_lo = kv * (lo - v[ci]) - (df0 + f_rel + slope * (lo - s[ji] - b))
        alpha = kv - slope
        if alpha == 0.0:
            for c, a0, a1, f in zip(ci, lo, hi, fd_lo):
                if abs(f) <= steady_band_hz:
                    tones.append((int(c), float(a0), float(a1), float(f)))
            continue
        tc = lo - fd_lo / alpha
        hit = (tc >= lo) & (tc < hi)
        crossings += [(int(c), float(t), float(alpha)) for c, t in zip(ci[hit], tc[hit])]
    return crossings, tones


def burst_samples(chain: IfChain, t_samples_s: np.ndarray, t_c_s: float, alpha_hz_per_s: float) -> np.ndarray:
    """Unit-amplitude filtered response of one crossing at the victim's sample times (N,), complex."""
    h = chain.lowpass_impulse_response(t_samples_s - t_c_s)
    return h * (np.exp(1j * math.copysign(math.pi / 4, alpha_hz_per_s)) / math.sqrt(abs(alpha_hz_per_s)))
