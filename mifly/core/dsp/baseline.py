"""The paper's plain method (zero-padded FFT peak pick on the first chirp) and its Eq. 7 SNR.

:func:`baseline_peak` takes a DC-removed cube ``(B, R ≥ 2, M, N)``; :func:`paper_snr_db` (used by both methods)
works on a power spectrum at the N FFT bins ``(..., N)`` and returns dB.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mifly.core.dsp.spectra import _complex_blocks, gamma_median_factor
from mifly.core.validate import check_range

__all__ = ["paper_snr_db", "BaselinePeak", "baseline_peak"]


def paper_snr_db(power_bins: np.ndarray, peak_power, band_lo, band_hi, peak_kappa, gap_bins: float) -> np.ndarray:
    """The paper's Eq. 7 SNR in dB: ``|FFT(f_peak)|² / Σ_{f ∈ [f_L, f_H], |f − f_peak| > gap} |FFT(f)|²``.

    Args:
        power_bins: ``(..., N)`` power at the N FFT bins (FFT order), summed over whatever blocks the method uses.
        peak_power: ``(...)`` power at the (sub-bin) peak, same block sum.
        band_lo, band_hi: search band in bins (unwrapped; may be negative), scalars.
        peak_kappa: ``(...)`` the peak's frequency, bins.
        gap_bins: half-width of the gap removed around the peak ("due to peak width").
    The denominator sums the integer bins inside the band outside the gap. Returns ``(...)`` dB.
    """
    power_bins = np.asarray(power_bins, dtype=float)
    if power_bins.ndim < 1 or not np.all(np.isfinite(power_bins)):
        raise ValueError("power_bins must be a finite array (..., N)")
    check_range(band_hi, "band_hi", band_lo)
    check_range(gap_bins, "gap_bins", 0.0)
    return _paper_snr_db(power_bins, peak_power, band_lo, band_hi, peak_kappa, gap_bins)


def _paper_snr_db(power_bins: np.ndarray, peak_power, band_lo, band_hi, peak_kappa, gap_bins: float) -> np.ndarray:
    """:func:`paper_snr_db` on inputs the caller has already checked (the estimator's own spectra)."""
    N = power_bins.shape[-1]
    k = np.arange(int(np.ceil(band_lo)), int(np.floor(band_hi)) + 1)
    vals = np.take(power_bins, np.mod(k, N), axis=-1)
    keep = np.abs(k - np.asarray(peak_kappa)[..., None]) > gap_bins
    den = np.where(keep, vals, 0.0).sum(-1)
    return 10.0 * np.log10(np.maximum(np.asarray(peak_power), 1e-300) / np.maximum(den, 1e-300))


@dataclass(frozen=True)
class BaselinePeak:
    """Result of :func:`baseline_peak` for B frames (first chirp only).

    Attributes:
        kappa_rx: (B, 2) zero-padded FFT peak of RX1 and of RX2 in the band, bins (grid values, no interpolation).
        delta_phi_rad: (B,) ``arg(X_RX1 · conj X_RX2)`` at RX1's peak.
        eta: (B,) post-FFT SNR of RX1 at its peak (linear, estimated).
        snr_paper_db: (B,) Eq. 7 on RX1's unpadded spectrum.
    """

    kappa_rx: np.ndarray
    delta_phi_rad: np.ndarray
    eta: np.ndarray
    snr_paper_db: np.ndarray


def baseline_peak(x: np.ndarray, band_lo: float, band_hi: float, *, pad: int = 16,
                  gap_bins: float = 1.5) -> BaselinePeak:
    """Paper method: zero-padded (×``pad``) FFT peak pick in ``[band_lo, band_hi]`` bins on the first chirp.

    ``x``: complex ``(B, R ≥ 2, M, N)`` DC-removed cube; only chirp 0 of RX1 and RX2 is used.
    """
    x = _complex_blocks(x, "x", 4)
    if x.shape[1] < 2:
        raise ValueError(f"x must hold 2 RX antennas on axis 1, got shape {x.shape}")
    check_range(band_hi, "band_hi", band_lo, band_lo + x.shape[-1])
    x0 = x[:, :2, 0, :]  # (B, 2, N)
    B, _, N = x0.shape
    L = N * pad
    F = np.fft.fft(x0, n=L, axis=-1)
    P = F.real ** 2 + F.imag ** 2
    grid = np.arange(int(np.ceil(band_lo * pad)), int(np.floor(band_hi * pad)) + 1)
    idx = np.mod(grid, L)
    best = np.argmax(P[:, :, idx], axis=-1)  # (B, 2)
    kappa_rx = grid[best] / pad
    i1 = idx[best[:, 0]]
    X1 = F[np.arange(B), 0, i1]
    X2 = F[np.arange(B), 1, i1]
    dphi = np.angle(X1 * np.conj(X2))
    Pbins = P[:, :, ::pad]  # unpadded FFT bins
    noise = np.median(Pbins.sum(axis=1), axis=-1) / (gamma_median_factor(2) * 2)
    peak = P[np.arange(B), 0, i1]
    eta = np.maximum(peak / noise - 1.0, 1e-3)
    snr = paper_snr_db(Pbins[:, 0, :], peak, band_lo, band_hi, kappa_rx[:, 0], gap_bins)
    return BaselinePeak(kappa_rx=kappa_rx, delta_phi_rad=dphi, eta=eta, snr_paper_db=snr)
