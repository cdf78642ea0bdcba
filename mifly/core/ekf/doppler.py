"""The variance of an observation's Doppler radial velocity at its own SNR (hw_docs/fusion.md §3, "Doppler row").

How the radial velocity is estimated (``mifly.core.dsp.doppler_hz_from_sidebands``, method "mifly"): per RX ``r`` and
chirp ``m`` the product of the two sidebands' complex amplitudes ``z_rm = a₋(r, m) · a₊(r, m)`` cancels the anchor's
modulation phase and keeps twice the carrier phase, which advances by ``Δψ = 4π f_D T_c`` per chirp; the estimate
is the lag-one ("pulse-pair") phase ``Δψ̂ = arg Σ_r Σ_{m=1}^{M−1} z_rm z*_r(m−1)``, and
``v = f_D c / (2 f₀) = Δψ̂ λ / (8π T_c)`` (``T_c`` the chirp period, ``λ = c / f₀`` at the centre frequency).

Its variance at the amplitudes' SNR: each amplitude ``a = A e^{iφ} (1 + n)`` has a relative complex noise ``n`` with
``E|n|² = 1/η``, ``η`` the post-FFT SNR per chirp and RX of that sideband (the observation's ``snr_post_fft_db`` is
``10 log₁₀`` of the two sidebands' mean ``η̄``; a real anchor's two sidebands carry equal power, which the
localizer's sideband-balance check enforces, so ``η₋ = η₊ = η̄`` here). The product ``z`` then carries
``σ_n² = 1/η₋ + 1/η₊ = 2/η̄`` and, to first order, a phase error ``ε_rm`` of variance ``σ_n²/2``, white over chirps
and RX. With equal amplitudes over the chirps the lag-one sum telescopes: ``Δψ̂ − Δψ ≈ Σ_r (ε_r(M−1) − ε_r0) /
(R (M−1))``, of variance ``σ_n² / (R (M−1)²)``; the second-order products ``n_m n*_{m−1}`` add
``σ_n⁴ / (2 R (M−1))``, which matters only near the detection threshold. So

    var(v) = (λ / (8π T_c))² · [ σ_n² / (R (M−1)²) + σ_n⁴ / (2 R (M−1)) ],   σ_n² = 2 / η̄.

For comparison, the Cramér–Rao bound for the frequency of a tone over ``M`` samples (phase-slope fit) is
``var(Δψ) = 12 (σ_n²/2) / (R M (M² − 1))``; the pulse-pair estimator used is ``M (M + 1) / (6 (M − 1))`` times that
at high SNR (3.0 for the 16-chirp frame). Beyond this formula the estimate has heavy tails at low SNR (a phase slip
of the lag product); the filter's own one-row gate drops those rows (hw_docs/fusion.md §4).
"""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from mifly.core.fix import RadarObservation
from mifly.core.validate import check_range
from radar_hal.config import SPEED_OF_LIGHT_M_S

__all__ = ["doppler_velocity_variance", "doppler_velocity_crb", "with_doppler_variance"]


def _check_chirp(num_chirps, num_rx, chirp_period_s, center_hz) -> None:
    for name, v in (("num_chirps", num_chirps), ("num_rx", num_rx)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise ValueError(f"{name} must be a positive integer, got {v!r}")
    check_range(chirp_period_s, "chirp_period_s", 0.0, 1.0, lo_open=True)
    check_range(center_hz, "center_hz", 0.0, 1e12, lo_open=True)


def doppler_velocity_variance(snr_post_fft_db, num_chirps: int, num_rx: int, chirp_period_s: float,
                              center_hz: float) -> np.ndarray:
    """Variance of the sideband-product Doppler radial velocity (module docstring), (m/s)².

    Args:
        snr_post_fft_db: scalar or (...,) the observation's post-FFT SNR per chirp and RX (mean of the two
            sidebands), dB; NaN allowed (gives NaN).
        num_chirps: chirps per frame ``M`` (< 2: no Doppler, NaN); num_rx: receive channels ``R``.
        chirp_period_s: chirp start to chirp start ``T_c``, s; center_hz: the ramp's centre frequency ``f₀``, Hz.
    Returns:
        same shape as ``snr_post_fft_db``, (m/s)².
    """
    _check_chirp(num_chirps, num_rx, chirp_period_s, center_hz)
    snr = np.asarray(snr_post_fft_db, dtype=float)
    if num_chirps < 2:
        return np.full(snr.shape, np.nan)
    eta = 10.0 ** (snr / 10.0)
    sn2 = 2.0 / eta
    m1 = num_chirps - 1
    var_psi = sn2 / (num_rx * m1 * m1) + sn2 * sn2 / (2.0 * num_rx * m1)
    k = SPEED_OF_LIGHT_M_S / center_hz / (8.0 * math.pi * chirp_period_s)
    return k * k * var_psi


def doppler_velocity_crb(snr_post_fft_db, num_chirps: int, num_rx: int, chirp_period_s: float,
                         center_hz: float) -> np.ndarray:
    """The Cramér–Rao bound on the same radial velocity (a tone's frequency over ``M`` chirps and ``R`` RX at the
    same per-sample phase noise ``1/η̄``), (m/s)² — a reference for :func:`doppler_velocity_variance`, not what the
    estimator reaches. Same arguments."""
    _check_chirp(num_chirps, num_rx, chirp_period_s, center_hz)
    snr = np.asarray(snr_post_fft_db, dtype=float)
    if num_chirps < 2:
        return np.full(snr.shape, np.nan)
    M = num_chirps
    var_psi = 12.0 * (1.0 / 10.0 ** (snr / 10.0)) / (num_rx * M * (M * M - 1))
    k = SPEED_OF_LIGHT_M_S / center_hz / (8.0 * math.pi * chirp_period_s)
    return k * k * var_psi


def with_doppler_variance(observation, chirp) -> RadarObservation:
    """The observation with ``var_radial_velocity_m2_s2`` set from its ``snr_post_fft_db`` and its radar's chirp
    (a ``radar_hal.config.ChirpConfig``: ``chirps_per_frame``, ``num_rx``, ``chirp_period_s``, ``center_hz``).

    Unchanged: anything that is not a RadarObservation (a NoFix), an observation without a finite radial velocity
    or SNR, and one that already carries a finite variance.
    """
    if not isinstance(observation, RadarObservation):
        return observation
    if math.isfinite(observation.var_radial_velocity_m2_s2):
        return observation
    vr, snr = observation.radial_velocity_m_s, observation.snr_post_fft_db
    if not (isinstance(vr, (int, float, np.floating)) and math.isfinite(vr)
            and isinstance(snr, (int, float, np.floating)) and math.isfinite(snr)):
        return observation
    for name in ("chirps_per_frame", "num_rx", "chirp_period_s", "center_hz"):
        if not hasattr(chirp, name):
            raise ValueError(f"chirp must be a ChirpConfig (no {name}), got {type(chirp).__name__}")
    var = float(doppler_velocity_variance(snr, int(chirp.chirps_per_frame), int(chirp.num_rx),
                                          float(chirp.chirp_period_s), float(chirp.center_hz)))
    return replace(observation, var_radial_velocity_m2_s2=var)
