"""Anchor detection with a stated false-alarm probability: the scan statistic, its threshold, Pfa and Pd.

The statistic (hw_docs/localizer.md §5.1) integrates everything the estimator uses — all ``Q = rx · chirps``
blocks and both sidebands at the nominal sideband-pair spacing ``2 κ_m`` — and is scanned over the beat window:

    T(κ_b) = Σ_q ( |Y_q(κ_b − κ_m)|² + |Y_q(κ_b + κ_m)|² ) / P_n,        T_max = max over κ_b ∈ [κ_lo, κ_hi]

``Y_q(κ)`` is the DTFT (rectangular window, centred time index) of block q of the data with the modelled
interferers (clutter, leakage trend, other tones) removed, and ``P_n`` the noise power per FFT bin and block.
This is the generalized likelihood ratio for a sideband pair with unknown complex amplitude in every block
(the anchor's modulation phase changes from chirp to chirp) in white Gaussian noise.

Noise only: at one κ_b, ``2T ~ χ²_ν`` with ``ν = 4Q`` (2Q complex Gaussians of unit variance). The scan maximum
is treated as a continuous chi-square process (Rice formula / Euler characteristic heuristic):

    P(T_max > u) ≈ P(χ²_ν > 2u) + W · √(λ₂ / 2π) · f_χ(√(2u)),   λ₂ = (2π/N)² (N² − 1)/12  [per bin²]

with ``W`` the scanned width in bins, ``f_χ`` the chi density with ν degrees of freedom and ``λ₂`` the variance of
the κ-derivative of each unit-variance real component. ``P_n`` is estimated from the residual with
``noise_dof`` real degrees of freedom, so ``P̂_n/P_n ~ χ²_m/m``; the false-alarm probability is averaged over
it (quadrature). The threshold solves ``Pfa(u) = pfa``. With a sideband pair present at post-FFT SNR η per block
and sideband, ``2T ~ χ'²_ν(λ = 4Qη)`` at the true κ_b (``detection_probability``).
All functions are pure; thresholds are cached per argument set.
"""
from __future__ import annotations

import functools
import math

import numpy as np
from scipy import special

from mifly.core.dsp.spectra import block_power_sum
from mifly.core.validate import check_range

__all__ = ["derivative_variance", "false_alarm_probability", "detection_threshold", "detection_probability",
           "pair_outside_scan",
           "scan_statistic"]


def derivative_variance(n_samples: int) -> float:
    """``λ₂ = (2π/N)² (N² − 1)/12``: variance of d/dκ of a unit-variance real component of the DTFT, per bin²."""
    N = int(n_samples)
    return (2.0 * math.pi / N) ** 2 * (N * N - 1.0) / 12.0


def _pfa_known_noise(u, nu: int, lam2: float, width_bins: float):
    u = np.asarray(u, dtype=float)
    r = np.sqrt(2.0 * u)
    log_f_chi = (nu - 1) * np.log(np.maximum(r, 1e-300)) - 0.5 * r * r - (0.5 * nu - 1.0) * math.log(2.0) \
        - special.gammaln(0.5 * nu)
    crossings = width_bins * math.sqrt(lam2 / (2.0 * math.pi)) * np.exp(log_f_chi)
    return special.chdtrc(nu, 2.0 * u) + crossings  # scipy.stats.chi2.sf(2u, ν), its own function


def _chi2_pdf(x, df: float):
    """``scipy.stats.chi2.pdf(x, df)`` for x > 0, by its own formula (scipy.stats takes ~1 s to import)."""
    return np.exp(special.xlogy(df / 2.0 - 1, x) - x / 2.0 - special.gammaln(df / 2.0) - (np.log(2) * df) / 2.0)


def _noise_quadrature(noise_dof: float | None, n: int = 41):
    """Nodes w and weights of E[g(w)], ``w ~ χ²_m/m`` (Gauss–Hermite in the log-Gamma variable is overkill:
    a fine grid over ±7σ suffices at m ≥ 50)."""
    if noise_dof is None or not math.isfinite(noise_dof):
        return np.array([1.0]), np.array([1.0])
    m = float(noise_dof)
    sd = math.sqrt(2.0 / m)
    w = np.linspace(max(1e-3, 1.0 - 7.0 * sd), 1.0 + 9.0 * sd, 4 * n + 1)
    p = _chi2_pdf(w * m, m) * m
    p /= p.sum()
    return w, p


def false_alarm_probability(threshold, n_blocks: int, n_samples: int, width_bins: float,
                            noise_dof: float | None = None) -> np.ndarray:
    """Probability that the noise-only scan maximum ``T_max`` reaches ``threshold`` (module docstring).

    Args:
        threshold: u, in units of the noise power per bin and block (scalar or array).
        n_blocks: Q blocks per sideband (rx · chirps); the statistic sums 2Q complex values.
        n_samples: N samples per block.
        width_bins: scanned width of κ_b, bins.
        noise_dof: real degrees of freedom of the noise-power estimate (None: known noise).
    """
    nu = 4 * int(n_blocks)
    lam2 = derivative_variance(n_samples)
    w, p = _noise_quadrature(noise_dof)
    u = np.asarray(threshold, dtype=float)
    vals = _pfa_known_noise(u[..., None] * w, nu, lam2, float(width_bins))
    return np.minimum((vals * p).sum(axis=-1), 1.0)


@functools.lru_cache(maxsize=256)
def detection_threshold(pfa: float, n_blocks: int, n_samples: int, width_bins: float,
                        noise_dof: float | None = None) -> float:
    """The threshold u with ``false_alarm_probability(u, …) = pfa`` (same units and arguments)."""
    check_range(pfa, "pfa", 0.0, 0.5, lo_open=True)
    if not isinstance(n_blocks, (int, np.integer)) or n_blocks < 1:
        raise ValueError(f"n_blocks must be a positive integer, got {n_blocks!r}")
    if not isinstance(n_samples, (int, np.integer)) or n_samples < 4:
        raise ValueError(f"n_samples must be an integer >= 4, got {n_samples!r}")
    check_range(width_bins, "width_bins", 0.0, 1e4)
    Q = int(n_blocks)
    f = lambda u: math.log(false_alarm_probability(u, Q, n_samples, width_bins, noise_dof)) - math.log(pfa)
    lo, hi = 2.0 * Q, 2.0 * Q + 10.0
    while f(hi) > 0:
        hi = 2.0 * Q + 2.0 * (hi - 2.0 * Q)
    from scipy import optimize

    return float(optimize.brentq(f, lo, hi, xtol=1e-6))


def detection_probability(eta, threshold: float, n_blocks: int) -> np.ndarray:
    """Probability that ``T`` at the anchor's true κ_b reaches ``threshold`` for post-FFT SNR ``eta`` (linear, per
    block and sideband; scalar or array): ``P(χ'²_{4Q}(4Qη) ≥ 2u)``. A lower bound for ``T_max``, which also
    takes the noise maxima next to the anchor (they matter only where Pd is small)."""
    from scipy import stats  # here: ~1 s to import, and only this function needs it

    eta = np.asarray(eta, dtype=float)
    Q = int(n_blocks)
    return stats.ncx2.sf(2.0 * float(threshold), 4 * Q, np.maximum(4.0 * Q * eta, 1e-12))


def scan_statistic(y: np.ndarray, steering: np.ndarray, noise_per_bin: np.ndarray):
    """``T(κ_b)`` on a grid and its interpolated maximum.

    Args:
        y: complex ``(B, Q, N)`` data with the interferers removed.
        steering: complex ``(N, 2, G)`` = ``exp(−j 2π κ n_c / N)`` at the lower (index 0) and upper (1) sideband of
            each of G grid values of κ_b (consecutive, equally spaced); or one per frame, ``(B, N, 2, G)``.
        noise_per_bin: ``(B,)`` noise power per FFT bin and block.
    Returns:
        ``T_max (B,)`` (parabolic interpolation of the grid maximum, never below it), ``index (B,)`` of the grid
        maximum, and ``sides (B, 2)``: the lower and the upper sideband's share of T at that grid point.
    """
    B, Q, N = y.shape
    G = steering.shape[-1]
    # single precision: T is compared with a threshold of ~100 and needs ~1e-6 relative at most
    y = y.astype(np.complex64, copy=False)
    steering = steering.astype(np.complex64, copy=False)
    if steering.ndim == 4:  # one steering per frame
        Y = y @ steering.reshape(B, N, 2 * G)
    else:
        Y = (y.reshape(B * Q, N) @ steering.reshape(N, 2 * G)).reshape(B, Q, 2 * G)
    sides = block_power_sum(Y, overwrite=True).reshape(B, 2, G) / noise_per_bin[:, None, None]  # Y is scratch
    T = sides.sum(axis=1)
    i = np.argmax(T, axis=1)
    rows = np.arange(B)
    c = T[rows, i]
    left = T[rows, np.maximum(i - 1, 0)]
    right = T[rows, np.minimum(i + 1, G - 1)]
    den = left - 2.0 * c + right
    inner = (i > 0) & (i < G - 1) & (den < 0)
    peak = np.where(inner, c - 0.125 * (right - left) ** 2 / np.where(inner, den, -1.0), c)
    return np.maximum(peak, c), i, sides[rows, :, i]


def pair_outside_scan(kappa: np.ndarray, kappa_beat_lo: float, kappa_beat_hi: float,
                      margin_bins: float = 0.5) -> np.ndarray:
    """Whether each refined sideband pair ``kappa (B, 2)`` (bins, lower and upper) is centred more than
    ``margin_bins`` outside the scanned beat window ``[kappa_beat_lo, kappa_beat_hi]``: ``(B,)`` bool.

    The scan statistic looks only inside the window. A pair the estimator settled on outside it is a pair of other
    tones at about this channel's spacing just beyond the window's edge (the other channel's first-order tone and
    its wrapped third harmonic, for instance) whose sidelobes reach the scan — not the anchor, whose beat is inside
    the window by construction of its range and Doppler limits (estimation noise at a detectable SNR is a small
    fraction of a bin).
    """
    k = np.asarray(kappa, dtype=float)
    if k.ndim != 2 or k.shape[1] != 2:
        raise ValueError(f"kappa must have shape (B, 2), got {k.shape}")
    check_range(margin_bins, "margin_bins", 0.0)
    centre = k.mean(axis=1)
    return (centre < kappa_beat_lo - margin_bins) | (centre > kappa_beat_hi + margin_bins)
