"""Cube preparation, windowed power spectra and noise levels (module conventions: :mod:`mifly.core.dsp`).

A cube is complex ``(..., Q, N)`` (Q blocks of N samples); spectra are ``Σ_q |FFT|²`` over the blocks, float64
``(..., L)`` in FFT order, index ``i`` at ``kappa = i / pad`` bins. Noise levels are powers per FFT bin and block,
turned from a quantile of a Gamma(Q)-distributed block sum into its mean. Also the Gaussian sub-bin peak offset.
"""
from __future__ import annotations

import functools
import math

import numpy as np

__all__ = ["prepare_cube", "centred_index", "block_power_sum", "hann_power_spectrum", "gaussian_peak_offset",
           "gamma_median_factor", "noise_floor", "noise_per_bin"]


def _complex_blocks(x, name: str, ndim: int) -> np.ndarray:
    """``x`` as a finite complex array with ``ndim`` dimensions, else ValueError naming ``name``."""
    try:
        arr = np.asarray(x, dtype=np.complex128)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be numeric: {exc}") from None
    if arr.ndim != ndim or min(arr.shape, default=0) < 1:
        raise ValueError(f"{name} must be a non-empty {ndim}-D array, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or infinite values")
    return arr


def prepare_cube(iq: np.ndarray, iq_sign: int = 1) -> np.ndarray:
    """Remove each chirp's DC (mean over samples) and apply the I/Q sign (−1 → conjugate).

    ``iq``: complex ``(..., samples)``; returns a new complex128 array of the same shape.
    """
    x = np.asarray(iq, dtype=np.complex128)
    x = x - x.mean(axis=-1, keepdims=True)
    return np.conj(x) if iq_sign == -1 else x


def centred_index(n_samples: int) -> np.ndarray:
    """``n − (N − 1)/2`` for ``n = 0 … N−1`` (float)."""
    return np.arange(n_samples) - 0.5 * (n_samples - 1)


def _hann_windowed(x: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
    """``x (..., N)`` times the Hann window, complex64 (into ``out`` if given)."""
    if out is None:
        out = np.empty(x.shape, np.complex64)
    np.multiply(x, _hann_cached(x.shape[-1]), out=out, casting="same_kind")
    return out


def block_power_sum(F: np.ndarray, overwrite: bool = False) -> np.ndarray:
    """``Σ_q |F_q|²`` over the blocks axis of complex ``F (..., Q, L)`` → ``(..., L)`` (float64): the squares of
    the interleaved (re, im) pairs, summed over the blocks first. ``overwrite``: square ``F`` in place, for a
    scratch array the caller does not need again — that is where it pays (an FFT's output: 2.2–2.4× on a CLEAN
    round's spectrum, `benchmarks/bench_dsp_kernels.py`); without it, it is no quicker than ``.real``/``.imag``."""
    F = np.ascontiguousarray(F)
    v = F.view(F.real.dtype)
    sq = np.multiply(v, v, out=v) if overwrite else v * v
    s = np.add.reduce(sq, axis=-2, dtype=np.float64)
    return s[..., 0::2] + s[..., 1::2]


def _power_spectrum(xw: np.ndarray, pad: int) -> np.ndarray:
    """``Σ_blocks |FFT_{N·pad}(xw)|²`` of already windowed blocks ``xw (..., Q, N)`` (complex64) → ``(..., N·pad)``
    float64: :func:`hann_power_spectrum` without the window."""
    import scipy.fft

    return block_power_sum(scipy.fft.fft(xw, n=xw.shape[-1] * pad, axis=-1), overwrite=True)


def _padded_power_spectrum(xp: np.ndarray) -> np.ndarray:
    """:func:`_power_spectrum` of blocks already zero-padded to the FFT length, ``xp (..., Q, L)``."""
    import scipy.fft

    return block_power_sum(scipy.fft.fft(xp, axis=-1), overwrite=True)


def hann_power_spectrum(x: np.ndarray, pad: int) -> np.ndarray:
    """Hann-windowed, ``pad``-times zero-padded power spectrum summed over blocks.

    ``x (..., Q, N)`` → ``(..., N·pad)`` in FFT order; index ``i`` is ``kappa = i / pad`` (wrapped). The Hann
    window's fast sidelobe decay keeps strong near-DC clutter from masking or pulling the detection. Computed in
    single precision: it only locates peaks, every estimate is refined on the exact double-precision data.
    """
    return _power_spectrum(_hann_windowed(x), pad)


@functools.lru_cache(maxsize=16)
def _hann_cached(n_samples: int) -> np.ndarray:
    """The Hann window ``(N,)`` in single precision (what the complex64 spectra use), read-only."""
    w = np.hanning(n_samples).astype(np.float32)
    w.flags.writeable = False
    return w


def gaussian_peak_offset(left, centre, right) -> np.ndarray:
    """Sub-sample offset (−0.5…0.5 samples) of a peak from three log-power samples (Gaussian interpolation)."""
    la, lb, lc = (np.log(np.maximum(v, 1e-300)) for v in (left, centre, right))
    den = la - 2.0 * lb + lc
    off = np.where(den < 0, 0.5 * (la - lc) / np.where(den < 0, den, -1.0), 0.0)
    return np.clip(off, -0.5, 0.5)


def gamma_median_factor(shape_k: float) -> float:
    """Median / mean of a Gamma(k) variable (a sum of k exponential powers), ≈ (k − 1/3 + 0.0198/k) / k."""
    return (shape_k - 1.0 / 3.0 + 0.0198 / shape_k) / shape_k


def noise_floor(power: np.ndarray, n_blocks: int, quantile: float = 0.1) -> np.ndarray:
    """Mean noise level of a power spectrum ``(..., L)`` summed over ``n_blocks`` blocks, from a low quantile.

    A square-wave anchor puts tones every few bins, so the median is not noise; the ``quantile`` point of a
    Gamma(Q) variable, divided out, turns the low quantile into the mean noise power. Returns ``(...)``.
    """
    factor = _gamma_ppf(quantile, n_blocks) / n_blocks
    return _quantile_last_axis(power, quantile) / factor


def _quantile_last_axis(a: np.ndarray, q: float) -> np.ndarray:
    """``np.quantile(a, q, axis=-1)`` (its default linear interpolation) by a partial sort of the two order
    statistics it needs (np.quantile's general machinery costs more than the selection on short rows)."""
    n = a.shape[-1]
    pos = q * (n - 1)
    lo = int(math.floor(pos))
    hi = min(lo + 1, n - 1)
    part = np.partition(a, (lo, hi), axis=-1)
    v_lo, v_hi = part[..., lo], part[..., hi]
    return v_lo + (pos - lo) * (v_hi - v_lo)


@functools.lru_cache(maxsize=64)
def _gamma_ppf(q: float, k: int) -> float:
    """``scipy.stats.gamma.ppf(q, k)``, cached (it costs ~0.1 ms a call, and the arguments repeat): its own function,
    ``scipy.special.gammaincinv(k, q)`` (scipy.stats takes ~1 s to import)."""
    from scipy import special

    return float(special.gammaincinv(k, q))


def chi2_ppf(q: float, dof: float) -> float:
    """``scipy.stats.chi2.ppf(q, dof)`` by the function it calls, ``2·gammaincinv(dof/2, q)`` (bit for bit, cached;
    scipy.stats takes about a second to import, in every process that would load it for this)."""
    return 2.0 * _gamma_ppf(float(q), 0.5 * float(dof))


def noise_per_bin(x: np.ndarray) -> np.ndarray:
    """Noise power per FFT bin and block, from the median over the N bins of ``Σ_q |FFT_N(x_q)|²``.

    ``x (..., Q, N)`` → ``(...)``. The median ignores the few bins holding tones; the Gamma(Q) median factor
    turns it into a mean.
    """
    F = np.fft.fft(x, axis=-1)
    P = (F.real ** 2 + F.imag ** 2).sum(axis=-2)
    Q = x.shape[-2]
    return np.median(P, axis=-1) / (gamma_median_factor(Q) * Q)
