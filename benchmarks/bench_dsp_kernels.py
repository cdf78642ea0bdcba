"""Two small kernels of the estimator against the plain numpy forms they replace, in one process (ratios):

* a CLEAN round's spectrum (32 frames × 32 blocks, ×2 zero-padded FFT of 64 samples, complex64):
  ``spectra._power_spectrum`` (the FFT's interleaved re/im floats squared in place, summed over the blocks first) against
  the FFT followed by ``P = F.real * F.real; P += F.imag * F.imag; P.sum(axis=-2)`` (the form it replaced), and
  ``dsp.block_power_sum`` alone against ``(F.real**2 + F.imag**2).sum(axis=-2)``;
* the explicit inverse ``inv(G) @ rhs`` against ``solve(G, rhs)`` for the amplitudes of a relaxation pass (32 Gram
  matrices 14 × 14 with 32 + 14 right-hand sides);
* for the estimator's Gram matrices of tone columns, which are real with the centred time index, the real inverse
  acting on the (re, im) pairs of the right-hand side against the complex inverse;
* the tone columns' coarse × fine factors for 32 frames × 14 tones: the running products ``tones._tone_factors`` uses
  from 4 tones a frame on, against one complex exponential per factor entry;
* the detrending of 32 frames' blocks: complex128 data × the real basis (numpy's mixed-type loop, the form before)
  against complex64 data × the complex64 basis (BLAS);
* numpy's FFT against scipy's on the same complex64 blocks (the residual spectra).

    .venv/bin/python benchmarks/bench_dsp_kernels.py [--repeats 200]
"""
from __future__ import annotations

import argparse
import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import timeit  # noqa: E402

import numpy as np  # noqa: E402

from mifly.core import dsp  # noqa: E402
from mifly.core.dsp import spectra, tones  # noqa: E402


def best_us(fn, repeats: int) -> float:
    return min(timeit.repeat(fn, number=repeats, repeat=5)) / repeats * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=200)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    import scipy.fft

    xw = (rng.standard_normal((32, 32, 64)) + 1j * rng.standard_normal((32, 32, 64))).astype(np.complex64)

    def before():
        F = scipy.fft.fft(xw, n=128, axis=-1)
        P = F.real * F.real
        P += F.imag * F.imag
        return P.sum(axis=-2, dtype=np.float64)

    t_before = best_us(before, args.repeats)
    t_after = best_us(lambda: spectra._power_spectrum(xw, 2), args.repeats)
    t_fft = best_us(lambda: scipy.fft.fft(xw, n=128, axis=-1), args.repeats)
    assert np.allclose(before(), spectra._power_spectrum(xw, 2), rtol=1e-5)
    print(f"CLEAN spectrum: before {t_before:.0f} us, ours {t_after:.0f} us (x{t_before / t_after:.2f}); "
          f"the FFT alone {t_fft:.0f} us")
    F = scipy.fft.fft(xw, n=128, axis=-1)
    plain = best_us(lambda: (F.real ** 2 + F.imag ** 2).sum(axis=-2, dtype=np.float64), args.repeats)
    ours = best_us(lambda: dsp.block_power_sum(F), args.repeats)
    inplace = best_us(lambda: dsp.block_power_sum(F.copy(), overwrite=True), args.repeats)
    copy = best_us(lambda: F.copy(), args.repeats)
    assert np.allclose(dsp.block_power_sum(F), (F.real.astype(float) ** 2 + F.imag.astype(float) ** 2).sum(axis=-2),
                       rtol=1e-5)
    print(f"block power sum: plain {plain:.0f} us, ours {ours:.0f} us (x{plain / ours:.2f}), "
          f"in place {inplace - copy:.0f} us (x{plain / (inplace - copy):.2f}, the input copy excluded)")

    A = rng.standard_normal((32, 64, 14)) + 1j * rng.standard_normal((32, 64, 14))
    G = np.conj(np.swapaxes(A, 1, 2)) @ A
    rhs = rng.standard_normal((32, 14, 46)) + 1j * rng.standard_normal((32, 14, 46))
    t_solve = best_us(lambda: np.linalg.solve(G, rhs), args.repeats)
    t_inv = best_us(lambda: np.linalg.inv(G) @ rhs, args.repeats)
    rel = np.abs(np.linalg.inv(G) @ rhs - np.linalg.solve(G, rhs)).max() / np.abs(np.linalg.solve(G, rhs)).max()
    print(f"amplitudes: solve {t_solve:.0f} us, inv @ {t_inv:.0f} us (x{t_solve / t_inv:.2f}; largest relative "
          f"difference {rel:.1e})")

    # the estimator's Gram matrices are real (centred time index): the real inverse on the (re, im) pairs of the
    # right-hand side against the complex inverse of the same matrices
    nc = dsp.centred_index(64)
    kap = rng.uniform(-30, 30, (32, 14))
    Ac = np.exp(2j * np.pi / 64 * nc[None, :, None] * kap[:, None, :])
    Gc = np.conj(np.swapaxes(Ac, 1, 2)) @ Ac + 1e-6 * np.eye(14)
    Gr = np.ascontiguousarray(Gc.real)
    rc = np.ascontiguousarray(rhs)
    t_cplx = best_us(lambda: np.linalg.inv(Gc) @ rc, args.repeats)
    t_real = best_us(lambda: (np.linalg.inv(Gr) @ rc.view(np.float64)).view(np.complex128), args.repeats)
    want = np.linalg.inv(Gc) @ rc
    rel = np.abs((np.linalg.inv(Gr) @ rc.view(np.float64)).view(np.complex128) - want).max() / np.abs(want).max()
    print(f"real Gram: complex inv @ {t_cplx:.0f} us, real inv on (re, im) {t_real:.0f} us (x{t_cplx / t_real:.2f}; "
          f"imaginary part of the Gram matrix {np.abs(Gc.imag).max() / np.abs(Gc.real).max():.1e} of its real part, "
          f"largest relative difference {rel:.1e})")


    kap14 = rng.uniform(-30, 30, (32, 14))
    N, m = 64, 8

    def direct_factors():
        th = (2.0 * np.pi / N) * kap14
        hi = np.exp(1j * ((np.arange(N // m) * m - 0.5 * (N - 1))[None, :, None, None] * th[:, None, None, :]))
        lo = np.exp(1j * (np.arange(m)[None, None, :, None] * th[:, None, None, :]))
        return hi, lo

    t_direct = best_us(direct_factors, args.repeats)
    t_running = best_us(lambda: tones._tone_factors(kap14, N, 1.0), args.repeats)
    err = max(np.abs(a - b).max() for a, b in zip(direct_factors(), tones._tone_factors(kap14, N, 1.0)))
    print(f"tone factors (32 x 14 tones): direct {t_direct:.0f} us, running products {t_running:.0f} us "
          f"(x{t_direct / t_running:.2f}; largest difference {err:.1e})")

    x = (rng.standard_normal((32, 32, 64)) + 1j * rng.standard_normal((32, 32, 64))).astype(np.complex64)
    flat = x.reshape(-1, 64)
    flat128 = flat.astype(np.complex128)  # the data as the detrending had them before: complex128
    T = dsp.polynomial_basis(64, 2)
    Tc = tones._polynomial_basis_as(64, 2, np.complex64)
    t_mixed = best_us(lambda: flat128 - (flat128 @ T) @ T.T, args.repeats)
    t_blas = best_us(lambda: flat - (flat @ Tc) @ Tc.T, args.repeats)
    print(f"detrend (32 x 32 blocks): complex128 @ float {t_mixed:.0f} us, complex64 @ complex64 {t_blas:.0f} us "
          f"(x{t_mixed / t_blas:.2f})")

    t_np = best_us(lambda: np.fft.fft(x, axis=-1), args.repeats)
    t_sp = best_us(lambda: scipy.fft.fft(x, axis=-1), args.repeats)
    assert np.fft.fft(x, axis=-1).dtype == scipy.fft.fft(x, axis=-1).dtype
    print(f"FFT of 32 x 32 complex64 blocks: numpy {t_np:.0f} us, scipy {t_sp:.0f} us (x{t_np / t_sp:.2f})")


if __name__ == "__main__":
    main()
