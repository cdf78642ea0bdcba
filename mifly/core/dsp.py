"""Pure DSP for the localizer: spectra, sub-bin frequency estimation, anchor sideband search, SNR, phase, Doppler.

Conventions (hw_docs/frames.md §6): a frame is a complex cube ``(rx, chirps, samples)``; batches add a leading
axis ``B``. Frequencies are expressed in FFT **bins** ``kappa = f / (fs / N)`` (float, may be fractional or negative;
everything wraps modulo ``N``). Complex amplitudes and DTFT values use the **centred** time index
``n_c = n − (N − 1)/2``, which decouples phase from frequency errors. A unit-amplitude tone at ``kappa`` is
``exp(+j 2π kappa n_c / N)``; its DTFT at ``kappa`` is ``N``.

"Blocks" ``Q = rx · chirps`` are the independent rows of one frame, ordered ``q = rx_index · chirps + chirp``.
Nothing here knows about radars, anchors or calibration; see :mod:`mifly.core.localizer` for that.
"""
from __future__ import annotations

import contextlib
import functools
import inspect
import math
import os
import sys
import threading
from dataclasses import dataclass

import numpy as np

from mifly.core.validate import check_range

__all__ = [
    "bmm", "prepare_cube", "centred_index", "polynomial_basis", "single_thread_blas", "heap_headroom", "dtft", "newton_refine", "hann_power_spectrum", "gaussian_peak_offset",
    "gamma_median_factor", "noise_floor", "noise_per_bin", "paper_snr_db", "phase_difference", "doppler_hz_from_sidebands",
    "frequency_crb_bins2", "SidebandPair", "find_sideband_pair", "BaselinePeak", "baseline_peak",
]


# --------------------------------------------------------------------------------------------------------------
# Basic building blocks
# --------------------------------------------------------------------------------------------------------------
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


def _steering(kappa: np.ndarray, n_samples: int) -> np.ndarray:
    """``exp(−j 2π kappa n_c / N)``, shape ``kappa.shape + (N,)``."""
    nc = centred_index(n_samples)
    return np.exp(-2j * np.pi / n_samples * np.asarray(kappa)[..., None] * nc)


def dtft(x: np.ndarray, kappa) -> np.ndarray:
    """DTFT (centred time reference) of rows ``x (..., Q, N)`` at one frequency per leading index.

    ``kappa`` has shape ``x.shape[:-2]``; returns ``(..., Q)``.
    """
    E = _steering(kappa, x.shape[-1])
    return np.einsum("...qn,...n->...q", x, E)


_BLAS_THREADS = None  # [(get, set), …] of every loaded OpenBLAS (numpy's, scipy's own), [] if none found


def _openblas_thread_controls(rescan: bool = False) -> list:
    """``(get, set)`` thread-count functions of every OpenBLAS loaded in the process (Linux), found once and
    cached; ``rescan`` looks again (a library loaded since, e.g. scipy's own when scipy.linalg was imported later)."""
    global _BLAS_THREADS
    if _BLAS_THREADS is None or rescan:
        found = []
        try:
            import ctypes

            with open("/proc/self/maps") as fh:  # the BLAS libraries actually loaded
                libs = sorted({ln.split()[-1] for ln in fh if "openblas" in ln.lower() and ".so" in ln})
            for path in libs:
                lib = ctypes.CDLL(path)
                for prefix, suffix in (("scipy_openblas", "64_"), ("scipy_openblas", ""), ("openblas", "64_"),
                                       ("openblas", "")):
                    get = getattr(lib, f"{prefix}_get_num_threads{suffix}", None)
                    put = getattr(lib, f"{prefix}_set_num_threads{suffix}", None)
                    if get is not None and put is not None:
                        get.restype = ctypes.c_int
                        put.argtypes = [ctypes.c_int]
                        found.append((get, put))
                        break
        except (OSError, AttributeError, ValueError):
            pass
        _BLAS_THREADS = found
    return _BLAS_THREADS


def _openblas_thread_control():
    """The first loaded OpenBLAS's ``(get, set)``, or False if none is loaded."""
    controls = _openblas_thread_controls()
    return controls[0] if controls else False


@contextlib.contextmanager
def single_thread_blas(rescan: bool = False):
    """Run the block with every loaded OpenBLAS limited to one thread (restored afterwards); a no-op without one.

    The estimator makes many small batched products, and the calibration solve small dense SVDs; a threaded BLAS on
    a busy machine makes them 10–100× slower than single-threaded (measured), which is also what "one core"
    throughput means. Process-global while active. ``rescan``: see :func:`_openblas_thread_controls`.
    """
    saved = []
    for get, put in _openblas_thread_controls(rescan):
        n = get()
        if n > 1:
            put(1)
            saved.append((put, n))
    try:
        yield
    finally:
        for put, n in saved:
            put(n)


_M_TOP_PAD = -2  # glibc mallopt parameter
_GLIBC_TOP_PAD_DEFAULT = 128 * 1024  # glibc's documented default of M_TOP_PAD (mallopt(3))
HEAP_HEADROOM_BYTES = 16 * 1024 * 1024
_heap = {"depth": 0, "mallopt": None}
_heap_lock = threading.Lock()


def _glibc_mallopt():
    """glibc's ``mallopt`` (ctypes), or False where there is none (another C library, another OS) or the user set
    ``MALLOC_TOP_PAD_`` (then their choice stands)."""
    if _heap["mallopt"] is None:
        fn = False
        if sys.platform.startswith("linux") and "MALLOC_TOP_PAD_" not in os.environ:
            try:
                import ctypes

                libc = ctypes.CDLL(None)
                if hasattr(libc, "gnu_get_libc_version"):
                    fn = libc.mallopt
                    fn.argtypes = [ctypes.c_int, ctypes.c_int]
                    fn.restype = ctypes.c_int
            except (OSError, AttributeError):
                fn = False
        _heap["mallopt"] = fn
    return _heap["mallopt"]


@contextlib.contextmanager
def heap_headroom(pad_bytes: int = HEAP_HEADROOM_BYTES):
    """Run the block with glibc keeping ``pad_bytes`` of freed heap instead of returning it to the OS at once
    (``mallopt(M_TOP_PAD)``; restored to glibc's default when the outermost block ends); a no-op elsewhere.

    A batch of frames makes temporaries of a few MB. With glibc's default 128 KiB top pad the heap is trimmed
    after nearly every one and grown again for the next, and each regrowth page-faults the memory in afresh: about
    a quarter of ``Localizer.run``'s time on a 32-frame batch went to that (`benchmarks/bench_localizer.py` runs
    the batch with and without it). Process-global while active, like :func:`single_thread_blas`.
    """
    fn = _glibc_mallopt()
    with _heap_lock:
        if fn and _heap["depth"] == 0:
            fn(_M_TOP_PAD, int(pad_bytes))
        _heap["depth"] += 1
    try:
        yield
    finally:
        with _heap_lock:
            _heap["depth"] -= 1
            if fn and _heap["depth"] == 0:
                fn(_M_TOP_PAD, _GLIBC_TOP_PAD_DEFAULT)


def bmm(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Batched matrix product ``a @ b`` over leading axes (broadcasting).

    numpy's stacked ``matmul`` calls BLAS once per small matrix; with a *threaded* BLAS on a busy machine that is
    100× slower than the arithmetic, so the localizer runs with BLAS pinned to one thread
    (:func:`single_thread_blas`), where ``matmul`` measured 1.3–2× faster than the batched einsum this used
    before (hw_docs/localizer.md §8).
    """
    return np.matmul(a, b)




def _weights(kappa: np.ndarray, n_samples: int) -> np.ndarray:
    """``[E, gE, g²E]`` with ``E = exp(−j 2π kappa n_c / N)``, ``g = −j 2π n_c / N``: shape ``kappa.shape + (N, 3)``.

    ``x @ W`` gives the DTFT and its first two derivatives with respect to kappa.
    """
    N = n_samples
    nc = centred_index(N)
    g = -2j * np.pi / N * nc
    E = _steering(kappa, N)
    return np.stack([E, E * g, E * (g * g)], axis=-1)


def _newton_step(D: np.ndarray, max_step_bins: float, C: np.ndarray | None = None,
                 n_samples: int | None = None) -> np.ndarray:
    """One Newton step maximising ``J = Σ_q |X_q|² / ‖P⊥ e‖²`` from DTFT derivatives ``D (..., Q, 3)``.

    Without ``C`` the denominator is the constant N (plain periodogram ML). With the trend projection ``P⊥``
    (data and tone both orthogonal to slow trends), ``C (..., T, 3)`` holds ``Tᵀe`` and its derivatives and the
    denominator is ``N − ‖Tᵀ e‖²``; the step is Newton on ``log J``. Returns ``(...)`` bins.
    """
    X0, X1, X2 = D[..., 0], D[..., 1], D[..., 2]
    P0 = np.real(X0 * np.conj(X0)).sum(-1)
    P1 = 2.0 * np.real(X1 * np.conj(X0)).sum(-1)
    P2 = 2.0 * np.real(X2 * np.conj(X0) + X1 * np.conj(X1)).sum(-1)
    P0 = np.maximum(P0, 1e-300)
    g1 = P1 / P0
    g2 = P2 / P0 - g1 * g1
    if C is not None and C.shape[-2]:
        c0, c1, c2 = C[..., 0], C[..., 1], C[..., 2]
        D0 = n_samples - np.real(c0 * np.conj(c0)).sum(-1)
        D1 = -2.0 * np.real(c1 * np.conj(c0)).sum(-1)
        D2 = -2.0 * np.real(c2 * np.conj(c0) + c1 * np.conj(c1)).sum(-1)
        D0 = np.maximum(D0, 1e-9 * n_samples)
        h1 = D1 / D0
        g1 = g1 - h1
        g2 = g2 - (D2 / D0 - h1 * h1)
    concave = g2 < 0
    step = np.where(concave, -g1 / np.where(concave, g2, -1.0), np.sign(g1) * 0.05)
    return np.clip(step, -max_step_bins, max_step_bins)


def newton_refine(x: np.ndarray, kappa, steps: int = 2, max_step_bins: float = 0.3,
                  groups: int | None = None) -> np.ndarray:
    """Maximise ``P(kappa) = Σ_q |X_q(kappa)|²`` by Newton steps on the exact DTFT.

    This is the maximum-likelihood frequency for a tone with an unknown complex amplitude in every block (the
    chirps' modulation phases are unknown), so it reaches the Cramér–Rao bound once started inside the main lobe.

    Args:
        x: complex ``(..., Q, N)``.
        kappa: start frequencies ``x.shape[:-2]``, bins.
        steps: Newton iterations.
        max_step_bins: clip of each step (keeps a poor start from jumping to another lobe).
        groups: if given, split the Q blocks into this many equal consecutive groups (e.g. the RX antennas) and
            refine one frequency per group; the result then has shape ``x.shape[:-2] + (groups,)``.
    """
    k = np.asarray(kappa, dtype=float)
    if groups is not None:
        k = np.repeat(k[..., None], groups, axis=-1)
    if groups is not None:
        Q = x.shape[-2]
        if Q % groups:
            raise ValueError(f"groups must divide the number of blocks {Q}, got {groups}")
        x = x.reshape(x.shape[:-2] + (groups, Q // groups, x.shape[-1]))
    for _ in range(steps):
        k = k + _newton_step(bmm(x, _weights(k, x.shape[-1])), max_step_bins)
    return k


def _tone_columns(kappa: np.ndarray, col_mask: np.ndarray, n_samples: int, derivatives: int, dtype) -> np.ndarray:
    """``col_mask · exp(+j 2π κ n_c / N)`` for tones ``kappa (B, C)`` as ``(B, N, C)`` of ``dtype``, and the
    κ-derivatives (times ``j 2π n_c / N``) of the first ``derivatives`` tones alongside: ``(B, N, C + derivatives)``.
    :func:`_tone_exp`'s coarse × fine factorization, with the mask on the fine factor and the products written in
    place."""
    N = n_samples
    B, C = kappa.shape
    W = C + derivatives
    hi, lo = _tone_factors(kappa, N, 1.0)
    m = lo.shape[2]
    out = np.empty((B, N // m, m, W), dtype)
    # the small factors in the working precision first, so the large product runs in it
    np.multiply(hi.astype(dtype), (lo * col_mask[:, None, None, :]).astype(dtype), out=out[..., :C])
    if derivatives:
        np.multiply(out[..., :derivatives], _jg_cached(N, dtype).reshape(1, N // m, m, 1), out=out[..., C:])
    return out.reshape(B, N, W)


def _tone_exp(kappa: np.ndarray, n_samples: int, sign: float) -> np.ndarray:
    """``exp(sign · j 2π κ n_c / N)`` for tones ``kappa (B, C)``: ``(B, N, C)``.

    With ``n = m·p + q`` the exponential is the product of one over the coarse index p and one over the fine
    index q: N/m + m complex exponentials per tone instead of N (a few ulp from the direct form).
    """
    hi, lo = _tone_factors(kappa, n_samples, sign)
    B, C = np.shape(kappa)
    return (hi * lo).reshape(B, n_samples, C)


def _tone_factors(kappa: np.ndarray, n_samples: int, sign: float):
    """The coarse and fine factors of ``exp(sign · j 2π κ n_c / N)`` with ``n = m·p + q``: ``hi (B, N/m, 1, C)``
    over p (the centring included) and ``lo (B, 1, m, C)`` over q; their product reshaped to ``(B, N, C)`` is the
    exponential (m = 8 when N allows it, else 1)."""
    N = n_samples
    m = 8 if N % 8 == 0 and N >= 32 else 1
    th = (sign * 2.0 * np.pi / N) * np.asarray(kappa, dtype=float)  # (B, C)
    # the path depends on the tones per frame, not on the batch size: a frame gets the same numbers in any batch
    if th.shape[-1] < 4 or m == 1:
        hi = np.exp(1j * ((np.arange(N // m) * m - 0.5 * (N - 1))[None, :, None, None] * th[:, None, None, :]))
        lo = np.exp(1j * (np.arange(m)[None, None, :, None] * th[:, None, None, :]))
        return hi, lo
    # several tones: two complex exponentials per tone, w = e^{jθ} and the centring e^{−jθ(N−1)/2}, and the
    # powers by running products (m and N/m factors: a few ulp, like the direct form; 2.7× quicker at 32 × 14
    # tones, benchmarks/bench_dsp_kernels.py)
    B, C = th.shape
    z = np.exp(1j * (th[..., None] * np.array([1.0, -0.5 * (N - 1)])))  # (B, C, 2)
    lo = np.empty((B, 1, m, C), complex)
    lo[:, 0, 0] = 1.0
    lo[:, 0, 1:] = z[:, None, :, 0]
    np.cumprod(lo[:, 0], axis=1, out=lo[:, 0])
    hi = np.empty((B, N // m, 1, C), complex)
    hi[:, 0, 0] = z[..., 1]
    hi[:, 1:, 0] = (lo[:, 0, m - 1] * z[..., 0])[:, None, :]  # w^m
    np.cumprod(hi[:, :, 0], axis=1, out=hi[:, :, 0])
    return hi, lo


def _joint_fit(xb: np.ndarray, kappa_all: np.ndarray, col_mask: np.ndarray, trend: np.ndarray,
               max_step_bins: float, xw: np.ndarray | None = None, groups: int | None = None):
    """Joint least squares of tones ``kappa_all (b, C)`` (bins; ``col_mask (b, C)`` 0 for an empty slot, a zero
    column) on trend-projected data ``xb (b, Q, N)`` with trend-projected columns (by the Frisch–Waugh theorem the
    same as fitting the trend columns ``trend (N, T)``, the basis of :func:`polynomial_basis` of order T − 1,
    alongside), and one joint Gauss–Newton step of all the frequencies (variable projection with Kaufman's
    approximation of the Jacobian).

    Returns ``(A, amp, resid, dkappa, dkappa_groups)``: columns ``(b, N, C)``, amplitudes ``(b, C, Q)``, residual
    ``(b, Q, N)``, the step ``(b, C)`` bins clipped to ``±max_step_bins``. With ``xw`` (the
    same data Hann-windowed, complex64, :func:`_hann_windowed`) ``resid`` is instead the Hann-windowed residual in
    complex64, all a CLEAN round's spectrum needs (:func:`_power_spectrum`). With ``groups``,
    ``dkappa_groups (b, C, groups)`` is each tone's own Gauss–Newton step on each of ``groups`` equal consecutive
    groups of blocks alone (the RX antennas), the other tones held (a RELAX step), from the same products — for
    the first two tones (the sidebands) only: ``(b, 2, groups)``; the joint step is not formed then (``dkappa``
    None). ``dkappa_groups`` is None without ``groups``.

    Complex64 ``xb`` runs the large products (columns, Gram matrix, data products, residual) in single precision
    — to ~1e-7 relative, far below any noise the data carry; the small systems are solved in double either way.
    """
    b, Q, N = xb.shape
    Cb = kappa_all.shape[1]
    T = trend.shape[1]
    ctype, ftype = (np.complex64, np.float32) if xb.dtype == np.complex64 else (np.complex128, np.float64)
    # the columns E (empty slots zero) and their κ-derivatives alongside: d/dκ exp(+j 2π κ n_c / N) =
    # j 2π n_c / N · exp(…); built in place in the working precision. A relaxation pass steps every tone; the
    # final fit (``groups``) needs only the sidebands' derivatives
    nd = 2 if groups is not None else Cb
    AD = _tone_columns(kappa_all, col_mask, N, nd, ctype)  # (b, N, C + nd)
    if T:
        f = AD.view(ftype)  # the real trend basis acts on re and im alike
        tr = trend if trend.dtype == ftype else _polynomial_basis_as(N, T - 1, ftype)
        f -= tr @ (tr.T @ f)
    ADc = np.conj(AD)
    # (b, 2C, 2C): AᴴA, AᴴD, DᴴA, DᴴD in one product; (b, Q, 2C): (Aᴴxᵀ)ᵀ and (Dᴴxᵀ)ᵀ
    # The Gram matrix [A D]ᴴ[A D] is real: with the centred time index, Σ_n e^{j2πΔn_c/N} (n_c)^p is real for
    # even p (AᴴA, DᴴD) and imaginary for odd p, where D's factor j makes AᴴD real; the trend basis is even or odd
    # in n_c, so its part (TᵀA)ᴴ(TᵀD) is real too. Only rounding makes the imaginary part nonzero (~1e-7 of the
    # real part in complex64), so it is dropped, and every small system below is real.
    gram = bmm(ADc.swapaxes(1, 2), AD).real.astype(np.float64)  # (b, C', C'), C' = C or 2C
    XA = bmm(xb, ADc).astype(np.complex128, copy=False)
    A = AD[:, :, :Cb]
    # C ≤ 14: the explicit (real) inverse is 1.7× quicker than solve here (same accuracy); it acts on the (re, im)
    # pairs of the complex right-hand side
    Ginv = np.linalg.inv(gram[:, :Cb, :Cb] + _ridge_cached(Cb, N))
    rhs = np.ascontiguousarray(XA[:, :, :Cb].swapaxes(1, 2))  # (b, C, Q): Aᴴxᵀ
    amp = (Ginv @ rhs.view(np.float64)).view(np.complex128)  # (b, C, Q)
    if xw is None:
        res = bmm(amp.swapaxes(1, 2).astype(ctype), A.swapaxes(1, 2))  # (b, Q, N)
        np.subtract(xb, res, out=res)
    else:
        # the window rides on the columns
        hA = A * _hann_cached(N)[None, :, None]
        res = bmm(amp.swapaxes(1, 2).astype(np.complex64), hA.swapaxes(1, 2))
        np.subtract(xw, res, out=res)
    # cost Σ_q ‖r_q‖²: gradient −2 Re Σ_q conj(a_kq) (Dᴴ r_q)_k with Dᴴr = Dᴴx − DᴴA·amp; Gauss–Newton matrix
    # 2 Re[(Dᴴ P⊥ D) ⊙ conj(amp ampᴴ)] with Dᴴ P⊥ D = DᴴD − (AᴴD)ᵀ G⁻¹ AᴴD (real)
    DA = np.ascontiguousarray(gram[:, Cb:, :Cb])  # DᴴA (nd, C)
    DHR = XA[:, :, Cb:].swapaxes(1, 2) - (DA @ amp.view(np.float64)).view(np.complex128)  # (b, nd, Q)
    gq = (DHR * np.conj(amp[:, :nd])).real  # (b, nd, Q)
    if groups is not None:
        # one tone alone on one group's blocks, the others held (RELAX): the same gradient summed over the group;
        # Kaufman's curvature with only the tone's own column (and the trend) projected out
        kk = np.arange(nd)
        aa, ad, dd = gram[:, kk, kk], gram[:, kk, Cb + kk], gram[:, Cb + kk, Cb + kk]
        own = dd - ad * ad / np.maximum(aa, 1e-300)  # (b, nd)
        a2 = (amp[:, :nd].real ** 2 + amp[:, :nd].imag ** 2).reshape(b, nd, groups, Q // groups).sum(axis=-1)
        h = 2.0 * own[..., None] * a2
        g = -2.0 * gq.reshape(b, nd, groups, Q // groups).sum(axis=-1)
        dk_groups = np.minimum(np.maximum(-g / np.where(h > 0, h, np.inf), -max_step_bins), max_step_bins)
        return A, amp, res, None, dk_groups  # the per-group steps are what this fit is for
    # the step −H⁻¹g with g and H both halved (the factors 2 cancel): g/2 = −Σ_q gq, H/2 as below
    g_half = gq.sum(axis=-1)[..., None]  # (b, C, 1), the sign folded into the step below
    DPD = gram[:, Cb:, Cb:] - DA @ (Ginv @ gram[:, :Cb, Cb:])
    av = amp.view(np.float64)  # (b, C, 2Q): Re conj(amp ampᴴ) = Σ_q (re re + im im)
    H = DPD * (av @ av.swapaxes(1, 2))
    # an empty slot has a zero row and column: a unit diagonal there (its step is 0); a tiny ridge keeps two
    # nearly coincident tones from a singular matrix
    d = H.reshape(b, Cb * Cb)[:, ::Cb + 1]  # the diagonal, a view into H
    d += (1.0 - col_mask) + (1e-12 * d.max(axis=1, keepdims=True) + 1e-300)
    dk = (np.linalg.inv(H) @ g_half)[..., 0]  # inv: as quick as solve's overhead alone at these sizes
    return A, amp, res, np.minimum(np.maximum(dk, -max_step_bins), max_step_bins) * col_mask, None


@functools.lru_cache(maxsize=64)
def _ridge_cached(n_cols: int, n_samples: int) -> np.ndarray:
    """The least squares' tiny ridge ``1e-9·N·I`` ``(C, C)``: an empty (zero) column gets amplitude 0."""
    r = np.eye(n_cols) * (1e-9 * n_samples)
    r.flags.writeable = False
    return r


@functools.lru_cache(maxsize=16)
def _jg_cached(n_samples: int, dtype=np.complex128) -> np.ndarray:
    """``j 2π n_c / N``, ``(N,)``: the κ-derivative factor of ``exp(+j 2π κ n_c / N)``."""
    c = (2j * np.pi / n_samples * centred_index(n_samples)).astype(dtype)
    c.flags.writeable = False
    return c


def polynomial_basis(n_samples: int, order: int) -> np.ndarray:
    """Orthonormal basis ``(N, order + 1)`` of polynomials of degree ≤ ``order`` in the sample index."""
    return _polynomial_basis_cached(int(n_samples), int(order)).copy()


@functools.lru_cache(maxsize=16)
def _polynomial_basis_cached(n_samples: int, order: int) -> np.ndarray:
    if order < 0:
        q = np.zeros((n_samples, 0))
    else:
        nc = centred_index(n_samples) / max(1.0, 0.5 * n_samples)
        q, _ = np.linalg.qr(np.vander(nc, order + 1, increasing=True))
    q.flags.writeable = False
    return q


@functools.lru_cache(maxsize=16)
def _polynomial_basis_as(n_samples: int, order: int, dtype) -> np.ndarray:
    """:func:`polynomial_basis` in ``dtype`` (read-only, cached)."""
    q = _polynomial_basis_cached(n_samples, order).astype(dtype)
    q.flags.writeable = False
    return q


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
    """``scipy.stats.gamma.ppf(q, k)``, cached (it costs ~0.1 ms a call, and the arguments repeat)."""
    from scipy.stats import gamma

    return float(gamma.ppf(q, k))


def noise_per_bin(x: np.ndarray) -> np.ndarray:
    """Noise power per FFT bin and block, from the median over the N bins of ``Σ_q |FFT_N(x_q)|²``.

    ``x (..., Q, N)`` → ``(...)``. The median ignores the few bins holding tones; the Gamma(Q) median factor
    turns it into a mean.
    """
    F = np.fft.fft(x, axis=-1)
    P = (F.real ** 2 + F.imag ** 2).sum(axis=-2)
    Q = x.shape[-2]
    return np.median(P, axis=-1) / (gamma_median_factor(Q) * Q)


def frequency_crb_bins2(eta, n_samples: int) -> np.ndarray:
    """Cramér–Rao bound on a tone frequency, bins², at post-FFT SNR ``eta`` (linear; integrated over blocks).

    ``var(kappa) ≥ 6 N² / (4π² η (N² − 1))`` ≈ 0.152/η (accuracy-limits.md §1.2).
    """
    N = n_samples
    return 6.0 * N * N / (4.0 * np.pi ** 2 * np.asarray(eta, dtype=float) * (N * N - 1.0))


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


def phase_difference(a_rx1: np.ndarray, a_rx2: np.ndarray, axis=None) -> np.ndarray:
    """``arg Σ a_rx1 · conj(a_rx2)`` over ``axis`` (frames.md §5.2), wrapped to (−π, π]."""
    return np.angle(np.sum(a_rx1 * np.conj(a_rx2), axis=axis))


def doppler_hz_from_sidebands(a_lower: np.ndarray, a_upper: np.ndarray, chirp_period_s: float) -> np.ndarray:
    """Doppler frequency from the progression across chirps of the product of the two sidebands.

    ``a_lower, a_upper``: complex amplitudes ``(..., rx, chirps)``. The product cancels the anchor's (unknown,
    chirp-to-chirp varying) modulation phase and keeps twice the carrier phase ``2·2π f0 τ``, which advances by
    ``4π f_D T_chirp`` per chirp. Unambiguous for ``|f_D| < 1 / (4 T_chirp)``. Returns ``(...)`` Hz; NaN when
    there is a single chirp.
    """
    z = a_lower * a_upper
    if z.shape[-1] < 2:
        return np.full(z.shape[:-2], np.nan)
    rho = np.sum(z[..., 1:] * np.conj(z[..., :-1]), axis=(-2, -1))
    return np.angle(rho) / (4.0 * np.pi * chirp_period_s)


# --------------------------------------------------------------------------------------------------------------
# The estimator: a sideband pair with interferer subtraction (RELAX-style)
# --------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SidebandPair:
    """Result of :func:`find_sideband_pair` for a batch of B frames. Index 0 = lower sideband, 1 = upper.

    Attributes:
        kappa: (B, 2) refined sideband frequencies, bins.
        kappa_rx: (B, 2, R) the same refined on each RX alone (one Gauss–Newton step from ``kappa`` on that RX's
            blocks, the other tones held), bins.
        amplitude: (B, 2, R, M) complex amplitudes per sideband, RX and chirp (joint least squares), ADC codes.
        eta: (B, 2) post-FFT SNR per chirp and RX of each sideband (linear, estimated).
        noise_bin: (B,) noise power per FFT bin and block.
        own_power_bins: (B, 2, N) ``Σ_q |FFT_N|²`` of each sideband's own signal (residual of the full model plus
            that sideband), for the paper's SNR.
        own_peak_power: (B, 2) ``Σ_q |DTFT|²`` of the same at the refined sideband.
        n_interferers: (B,) number of other tones that were modelled and subtracted.
        mirror_ratio_db: (B,) best detection statistic of the mirrored hypothesis (sidebands at −κ_b ∓ κ_m, i.e. a
            conjugated spectrum) over the best one of the expected hypothesis, dB. Well above 0 means the I/Q sign
            is the other way round (near 0 only when the beat is within about a bin of DC).
        detection_statistic: (B,) scan maximum ``T_max`` of :mod:`mifly.core.detection` on the data with the
            interferers removed (NaN if no ``scan_steering`` was given).
        detection_noise_bin: (B,) the noise power per bin and block it was normalized by (from the residual).
        detection_sides: (B, 2) the lower and upper sideband's parts of the statistic at its maximum.
    """

    kappa: np.ndarray
    kappa_rx: np.ndarray
    amplitude: np.ndarray
    eta: np.ndarray
    noise_bin: np.ndarray
    own_power_bins: np.ndarray
    own_peak_power: np.ndarray
    n_interferers: np.ndarray
    mirror_ratio_db: np.ndarray
    detection_statistic: np.ndarray = None
    detection_noise_bin: np.ndarray = None
    detection_sides: np.ndarray = None


def _circ_dist(a, b, N):
    d = np.mod(a - b + 0.5 * N, N) - 0.5 * N
    return np.abs(d)


_NEIGHBOURS = np.array([-1, 0, 1])


def _near_tones(kappa: np.ndarray, valid: np.ndarray, pad: int, n_samples: int, within_bins: float) -> np.ndarray:
    """``(b, N·pad)`` bool: the grid points (κ = i / pad, circular) within ``within_bins`` of a valid tone of
    ``kappa (b, J)`` — the same set as comparing every grid point with every tone, built from the few grid points
    around each tone."""
    b, J = kappa.shape
    L = n_samples * pad
    reach = int(np.ceil(within_bins * pad)) + 1
    cand = np.floor(kappa * pad).astype(int)[..., None] + np.arange(-reach, reach + 1)  # (b, J, n)
    hit = (_circ_dist(cand / pad, kappa[..., None], n_samples) <= within_bins) & valid[..., None]
    out = np.zeros((b, L), dtype=bool)
    rows = np.broadcast_to(np.arange(b)[:, None, None], cand.shape)
    out[rows[hit], np.mod(cand[hit], L)] = True
    return out


def _interp_peak(S: np.ndarray, idx: np.ndarray, pad: int) -> np.ndarray:
    """Gaussian-interpolated kappa of grid peaks ``idx (B, K)`` of ``S (B, L)``, wrapped to [−N/2, N/2)."""
    L = S.shape[-1]
    # the three samples around each peak in one gather, their logs in one call (gaussian_peak_offset's numbers)
    v = np.log(np.maximum(S[np.arange(S.shape[0])[:, None, None], np.mod(idx[..., None] + _NEIGHBOURS, L)], 1e-300))
    la, lb, lc = v[..., 0], v[..., 1], v[..., 2]
    den = la - 2.0 * lb + lc
    off = np.minimum(np.maximum(np.where(den < 0, 0.5 * (la - lc) / np.where(den < 0, den, -1.0), 0.0), -0.5), 0.5)
    k = (idx + off) / pad
    N = L // pad
    return np.mod(k + 0.5 * N, N) - 0.5 * N


def _with_single_thread_blas(fn):
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        with single_thread_blas():
            return fn(*args, **kwargs)

    return wrapper


@_with_single_thread_blas
def find_sideband_pair(x: np.ndarray, kappa_mod: float, kappa_beat_lo: float, kappa_beat_hi: float, *,
                       n_rx: int, tol_bins: float, pad: int = 2, max_interferers: int = 12,
                       interferer_min_db: float = 3.0, exclusion_bins: float = 2.0, relax_iters: int = 0,
                       newton_steps: int = 1, trend_order: int = 2, interferer_rounds: int = 3,
                       trend_zone_bins: float = 2.0, max_step_bins: float = 0.3,
                       scan_steering: np.ndarray | None = None) -> SidebandPair:
    """Find and refine the anchor's sidebands at ``kappa_beat ∓ kappa_mod`` in a batch of frames.

    Steps: (1) detection on the Hann spectrum summed over all blocks, jointly over both sidebands with the
    nominal modulation frequency (``J(kb) = min(S(kb − km), S(kb + km))``, kb in the beat window); (2) each sideband's
    own peak within ``tol_bins`` of its predicted place, Gaussian-interpolated; (3) the strongest other peaks
    (clutter, leakage, harmonics, cross-pol tones) more than ``interferer_min_db`` above the noise floor (per
    block, and significant at the 10⁻³ level for the Q-block average) and more than ``exclusion_bins`` from both
    sidebands are modelled, found in up to ``interferer_rounds`` CLEAN rounds on the residual; (4) after every
    round a relaxation pass: joint least-squares amplitudes of all tones per block on the unwindowed data, then
    ``newton_steps`` joint Gauss–Newton steps of all tone frequencies at once (variable projection: the exact
    gradient of the residual power with the amplitudes eliminated, Kaufman's approximation of its curvature), so
    clutter sidelobes do not bias the sidebands and close tones converge together. A frame stops after the first
    round from the second on that finds nothing new (``relax_iters`` further passes for all frames after that);
    its numbers do not depend on the other frames of the batch.
    TX→RX leakage and the nearest clutter sit within a fraction of a bin of DC, where a tone cannot be told from a
    slow trend: they are modelled by polynomial columns ``1, n, …, n^trend_order`` in the same least squares (and
    removed before detection), which needs no frequency estimate and leaves tones a few bins away untouched.

    Args:
        x: complex ``(B, R·M, N)``, DC removed, blocks ordered RX-major (``q = rx · M + chirp``).
        kappa_mod: nominal modulation frequency, bins (positive); a scalar or one per frame ``(B,)`` (the H and V
            frames of one pair go through together).
        kappa_beat_lo, kappa_beat_hi: beat-frequency window (anchor range window, Doppler margin included), bins.
        n_rx: R, number of RX antennas in the blocks.
        tol_bins: allowed deviation of each sideband from its nominal place (modulation-frequency tolerance).
        scan_steering: ``(N, 2, G)`` (or per frame ``(B, N, 2, G)``) steering of the detection scan
            (:func:`mifly.core.detection.scan_statistic`); None skips the detection statistic.
        max_step_bins: clip of each tone's Gauss–Newton step (keeps a poor start from jumping to another lobe).
    """
    x = _complex_blocks(x, "x", 3)
    B, Q, N = x.shape
    if not isinstance(n_rx, (int, np.integer)) or n_rx < 1 or Q % n_rx:
        raise ValueError(f"n_rx must be a positive integer dividing the {Q} blocks of x, got {n_rx!r}")
    try:
        km = np.broadcast_to(np.asarray(kappa_mod, dtype=float), (B,))
    except ValueError:
        raise ValueError(f"kappa_mod must be a scalar or one value per frame ({B}), got shape "
                         f"{np.shape(kappa_mod)}") from None
    if not np.all(np.isfinite(km)) or np.any(km <= 0.0) or np.any(km > N / 2):
        raise ValueError(f"kappa_mod must be within (0, {N / 2}] bins, got {kappa_mod!r}")
    kappa_mod = km  # (B,)
    check_range(kappa_beat_lo, "kappa_beat_lo", -N / 2, N / 2)
    check_range(kappa_beat_hi, "kappa_beat_hi", kappa_beat_lo, N / 2)
    check_range(tol_bins, "tol_bins", 0.0, N / 4)
    check_range(max_step_bins, "max_step_bins", 1e-6, 1.0)
    for name, v, lo in (("pad", pad, 1), ("max_interferers", max_interferers, 0), ("relax_iters", relax_iters, 0),
                        ("newton_steps", newton_steps, 1), ("trend_order", trend_order, -1),
                        ("interferer_rounds", interferer_rounds, 1)):
        if not isinstance(v, (int, np.integer)) or v < lo:
            raise ValueError(f"{name} must be an integer >= {lo}, got {v!r}")
    return _sideband_pair(x, kappa_mod, kappa_beat_lo, kappa_beat_hi, n_rx, tol_bins, pad, max_interferers,
                          interferer_min_db, exclusion_bins, relax_iters, newton_steps, trend_order,
                          interferer_rounds, trend_zone_bins, max_step_bins, scan_steering)


def _sideband_pair(x: np.ndarray, kappa_mod: np.ndarray, kappa_beat_lo: float, kappa_beat_hi: float, n_rx: int,
                   tol_bins: float, pad: int, max_interferers: int, interferer_min_db: float, exclusion_bins: float,
                   relax_iters: int, newton_steps: int, trend_order: int, interferer_rounds: int,
                   trend_zone_bins: float, max_step_bins: float, scan_steering=None) -> SidebandPair:
    """:func:`find_sideband_pair` on inputs the caller has already checked: ``x`` a finite complex128
    ``(B, Q, N)``, ``kappa_mod`` a float ``(B,)`` within (0, N/2], the rest as documented there (the localizer
    checks its configuration once, not on every frame). Call it with single-threaded BLAS
    (:func:`single_thread_blas`)."""
    B, Q, N = x.shape
    L = N * pad
    trend = _polynomial_basis_cached(N, trend_order)  # (N, T) orthonormal (read-only, computed once per N)
    # every product downstream runs in single precision (see _joint_fit), so the trend is removed in it too: its
    # rounding (~1e-7 of the TX leakage, 60 dB above the noise) is 1e-4 of the noise
    x_single = x.astype(np.complex64)  # (B, Q, N)
    if trend.shape[1]:
        # complex @ complex goes to BLAS; complex @ float does not (4× slower here, bench_dsp_kernels)
        tc = _polynomial_basis_as(N, trend_order, np.complex64)  # (N, T)
        flat = x_single.reshape(-1, N)
        proj = (flat @ tc) @ tc.T
        x_single = np.subtract(flat, proj, out=proj).reshape(x.shape)
    # the Hann-windowed data, zero-padded to L in place (an FFT of the padded array needs no copy): the CLEAN
    # rounds' residuals are formed windowed, in a buffer of the same layout
    x_win_padded = np.zeros((B, Q, L), np.complex64)
    x_win = x_win_padded[..., :N]  # (B, Q, N) view
    _hann_windowed(x_single, out=x_win)
    S = _padded_power_spectrum(x_win_padded)  # (B, L): hann_power_spectrum of the detrended data

    # (1) joint detection over the beat window
    kb_grid = np.arange(int(np.ceil(kappa_beat_lo * pad)), int(np.floor(kappa_beat_hi * pad)) + 1) / pad
    rows_all = np.arange(B)[:, None]
    # S at κ_b ∓ κ_m and, for the conjugated-spectrum check, at −κ_b ∓ κ_m: one gather (B, 4, G)
    places = np.array([1.0, 1.0, -1.0, -1.0])[:, None, None] * kb_grid \
        + np.array([-1.0, 1.0, -1.0, 1.0])[:, None, None] * kappa_mod[None, :, None]  # (4, B, G)
    vals = S[rows_all[None], np.mod(np.rint(places * pad).astype(int), L)]
    # both sidebands must be there: a single strong tone (cross-pol, harmonic, clutter) cannot win on its own
    J = np.minimum(vals[0], vals[1])
    kb0 = kb_grid[np.argmax(J, axis=-1)]  # (B,)
    # the same statistic if the spectrum were conjugated (wrong iq_sign): tones at −κ_b − κ_m and −κ_b + κ_m
    J_mirror = np.minimum(vals[2], vals[3])
    tiny = np.finfo(float).tiny
    mirror_ratio_db = 10.0 * np.log10((J_mirror.max(axis=-1) + tiny) / (J.max(axis=-1) + tiny))

    # (2) each sideband's own peak near its predicted place
    half = int(np.ceil(tol_bins * pad)) + 1
    offs = np.arange(-half, half + 1)
    predicted = kb0[:, None] + np.array([-1.0, 1.0]) * kappa_mod[:, None]  # (B, 2): lower, upper
    cand = np.mod(np.rint(predicted * pad).astype(int)[..., None] + offs, L)  # (B, 2, n)
    best = np.take_along_axis(cand, np.argmax(S[rows_all[..., None], cand], axis=-1)[..., None], axis=-1)[..., 0]
    k0 = _interp_peak(S, best, pad)
    kappa0 = predicted + (np.mod(k0 - predicted + 0.5 * N, N) - 0.5 * N)  # unwrapped (may exceed N/2)

    # (3)+(4) interferers found in rounds on the residual (CLEAN), every round followed by a RELAX pass. The Hann
    # main lobe (±2 bins) cannot split tones closer than that; once the strong one is modelled, the weaker
    # neighbour shows in the residual of the next round.
    floor = noise_floor(S, Q)[:, None]
    # a tone is modelled if it is both interferer_min_db above the floor and significant for Q-block averaging
    significant = _gamma_ppf(1.0 - 1e-3, Q) / Q
    threshold = floor * max(10.0 ** (interferer_min_db / 10.0), significant)
    grid_k = np.arange(L) / pad
    far_sb = (_circ_dist(grid_k[None, :, None], kappa0[:, None, :], N) > exclusion_bins).all(axis=-1)  # (B, L)
    K_max = K = max(0, int(max_interferers))
    rounds = max(1, int(interferer_rounds)) if K else 0
    per_round = -(-K // rounds) if K else 0
    K = per_round * rounds  # slots; the ones past max_interferers are never filled
    valid = np.zeros((B, K), dtype=bool)
    kappa_int = np.zeros((B, K))

    T = trend.shape[1]
    def fit(rows_b, kappa_all, final: bool = False):
        nk = kappa_all.shape[1] - 2  # interferer slots in use (the later rounds' slots are still empty)
        col_mask = np.ones(kappa_all.shape)
        col_mask[:, 2:] = valid[rows_b, :nk]
        if final:
            return _joint_fit(x_single[rows_b], kappa_all, col_mask, trend, max_step_bins, groups=n_rx)
        return _joint_fit(x_single[rows_b], kappa_all, col_mask, trend, max_step_bins, x_win[rows_b])

    def relax_pass(rows_b, nk):
        """One relaxation pass on frames ``rows_b`` with the first ``nk`` interferer slots (the others are empty:
        an empty slot is a zero column, decoupled from the rest, so leaving it out changes nothing): joint fit,
        then ``newton_steps`` joint Gauss–Newton steps of every tone's frequency; updates kappa, kappa_int,
        valid and resid there."""
        k_all = np.concatenate([kappa[rows_b], kappa_int[rows_b, :nk]], axis=1)
        for i in range(newton_steps):
            _, _, res, dk, _ = fit(rows_b, k_all)
            if i == 0:
                # the windowed residual at the pass's starting frequencies, for the next round
                wresid[rows_b, :, :N] = res
            k_all = k_all + dk
        kap, ki = k_all[:, :2], k_all[:, 2:]
        # the ML peak is within a fraction of a bin of the Hann detection; never let a bad fit walk away
        k0 = kappa0[rows_b]
        kappa[rows_b] = np.minimum(np.maximum(kap, k0 - 0.5), k0 + 0.5)
        if nk:
            # an interferer that wanders off its detection or into the trend zone is collinear with other
            # columns: drop it rather than let an ill-conditioned fit leak into the sidebands
            drift = np.abs(ki - kappa_detected[rows_b, :nk]) > 0.75
            into_trend = (T > 0) & (_circ_dist(ki, 0.0, N) < 0.5)
            v = valid[rows_b, :nk] & ~(drift | into_trend)
            valid[rows_b, :nk] = v
            kappa_int[rows_b, :nk] = np.where(v, ki, kappa_int[rows_b, :nk])

    kappa = kappa0.copy()
    wresid = np.zeros_like(x_win_padded)  # (B, Q, L), the padding stays zero
    kappa_detected = np.zeros((B, K))
    # CLEAN rounds, each followed by a relaxation pass, per frame: a frame stops after the first round (from the
    # second on) that finds nothing new above the threshold. Round 0 looks at the detrended spectrum with the
    # trend zone excluded, where a strong tone just outside the zone can hide its neighbours, so every frame gets
    # at least two rounds. A frame's numbers do not depend on the others in the batch.
    active = np.ones(B, dtype=bool)
    used = 0
    # where a round may pick a tone: away from both sidebands and, with a trend, from DC — detrending leaves
    # ghost peaks within ~2 bins of DC in the first spectrum; later rounds look at the residual of the joint
    # model (trend columns included), where they are gone
    near_dc = _circ_dist(grid_k, 0.0, N)[None, :]
    allowed = [far_sb & (near_dc > trend_zone_bins), far_sb & (near_dc > 0.75)] if T else [far_sb, far_sb]
    around = np.concatenate(([L - 1], np.arange(L), [0]))  # each grid point's circular neighbours
    for r in range(rounds):
        fb = np.flatnonzero(active)
        rows = slice(None) if len(fb) == B else fb  # all frames: views instead of copies
        Sr = S if r == 0 else _padded_power_spectrum(wresid[rows])
        # local maxima (circular): greater than the left neighbour, not less than the right one
        ext = Sr[:, around]
        ok = (Sr > ext[:, :-2]) & (Sr >= ext[:, 2:]) & allowed[min(r, 1)][rows] & (Sr > threshold[rows])
        if r:
            # not within 0.75 bins of an interferer already modelled
            j = r * per_round
            ok &= ~_near_tones(kappa_int[rows, :j], valid[rows, :j], pad, N, 0.75)
        score = np.where(ok, Sr, -1.0)
        top = np.argpartition(-score, per_round - 1, axis=-1)[:, :per_round]
        sl = slice(r * per_round, (r + 1) * per_round)
        sc_top = score[np.arange(len(fb))[:, None], top]
        # at most max_interferers modelled at a time: the round's strongest picks first (the ranks are needed only
        # when a frame has fewer free slots than a round's picks)
        found = sc_top > 0
        budget = K_max - valid[rows].sum(axis=1)
        if budget.min() < per_round:
            found &= np.argsort(np.argsort(-sc_top, axis=1), axis=1) < budget[:, None]
        valid[rows, sl] = found
        ki = _interp_peak(Sr, top, pad)
        kappa_int[rows, sl] = ki
        kappa_detected[rows, sl] = ki
        if r:
            active[fb] = found.any(axis=1)
            fb = fb[active[fb]]
            if not len(fb):
                break  # nothing left above the threshold in any frame
            rows = slice(None) if len(fb) == B else fb
        used = (r + 1) * per_round
        relax_pass(rows, used)
        # the next round looks for weaker tones in this pass's residual (frequencies one step stale)
    everything = slice(None)
    # without interferer slots there are no CLEAN rounds: the two passes every frame gets otherwise
    for _ in range(relax_iters + (0 if K else 2)):
        relax_pass(everything, used)
    # the final fit: amplitudes and residual at the final frequencies, and each sideband's RELAX step on each RX
    # alone from the same products (the RX ranges' consistency check); the joint step is not taken
    A, amp, resid, _, dk_rx = fit(everything, np.concatenate([kappa, kappa_int[:, :used]], axis=1), final=True)
    kappa_rx = kappa[..., None] + dk_rx  # (B, 2, R)

    # the residual and the columns are complex64 (the final fit's products); the amplitudes are complex128
    import scipy.fft  # ≈ 7× quicker than numpy's on these complex64 blocks (bench_dsp_kernels)

    Fr = scipy.fft.fft(resid, axis=-1)  # (B, Q, N): shared by the noise estimate and the sidebands' own spectra
    Pr = block_power_sum(Fr)  # (B, N); Fr is needed again below
    noise = _quantile_last_axis(Pr, 0.5) / (gamma_median_factor(Q) * Q)  # noise_per_bin (the median)
    if scan_steering is not None:
        from mifly.core.detection import scan_statistic

        # the detection statistic sees the data with every modelled interferer (and the trend) removed; its
        # noise normalization is the residual's mean power per remaining degree of freedom
        n_cols = T + 2 + valid.sum(axis=1)
        rv = resid.reshape(B, -1).view(resid.real.dtype)
        noise_scan = N * np.add.reduce(rv * rv, axis=1, dtype=np.float64) / (Q * (N - n_cols))
        y = resid + np.swapaxes(bmm(A[:, :, :2], amp[:, :2].astype(resid.dtype)), 1, 2)
        t_scan, _, t_sides = scan_statistic(y, scan_steering, noise_scan)
    else:
        t_scan = noise_scan = np.full(B, np.nan)
        t_sides = np.full((B, 2), np.nan)
    a_sb = amp[:, :2, :]  # (B, 2, Q)
    a2 = (a_sb.real ** 2 + a_sb.imag ** 2).sum(axis=-1)  # (B, 2): Σ_q |a_q|²
    eta = np.maximum((N * N / Q) * a2 / noise[:, None] - 1.0, 1e-3)

    # the spectrum the estimator sees for each sideband: residual + that sideband (clutter, leakage and other
    # modelled tones removed); the paper's SNR is evaluated on it
    # (B, 2, Q, N), by linearity from the residual's FFT and the sideband columns' FFT
    Fc = scipy.fft.fft(A[:, :, :2], axis=1).swapaxes(1, 2)  # (B, 2, N)
    # Σ_q |Fr_q + a_q Fc|² = Σ_q |Fr_q|² + |Fc|² Σ_q |a_q|² + 2 Re(conj(Fc) Σ_q conj(a_q) Fr_q), without forming
    # the (B, 2, Q, N) spectra
    cross = np.conj(a_sb).astype(Fr.dtype) @ Fr  # (B, 2, N)
    raw_bins = Pr[:, None, :] + (Fc.real ** 2 + Fc.imag ** 2) * a2[..., None] + \
        2.0 * (Fc.real * cross.real + Fc.imag * cross.imag)
    raw_bins = np.maximum(raw_bins, 0.0)  # (B, 2, N); rounding cannot make a power negative
    E_sb = _tone_exp(kappa, N, -1.0).astype(resid.dtype)  # (B, N, 2)
    X_sb = np.swapaxes(resid @ E_sb, 1, 2) + a_sb * (A[:, :, :2] * E_sb).sum(axis=1)[..., None]  # (B, 2, Q)
    raw_peak = (X_sb.real ** 2 + X_sb.imag ** 2).sum(axis=-1)  # (B, 2)
    return SidebandPair(kappa=kappa, kappa_rx=kappa_rx, amplitude=a_sb.reshape(B, 2, n_rx, Q // n_rx), eta=eta,
                        noise_bin=noise, own_power_bins=raw_bins, own_peak_power=raw_peak,
                        n_interferers=valid.sum(axis=1), mirror_ratio_db=mirror_ratio_db,
                        detection_statistic=t_scan, detection_noise_bin=noise_scan, detection_sides=t_sides)


# find_sideband_pair's keyword defaults, for callers of _sideband_pair (one place for them)
SEARCH_DEFAULTS = {k: p.default for k, p in inspect.signature(find_sideband_pair).parameters.items()
                   if p.kind is inspect.Parameter.KEYWORD_ONLY and p.default is not inspect.Parameter.empty}


# --------------------------------------------------------------------------------------------------------------
# The paper's plain method (baseline)
# --------------------------------------------------------------------------------------------------------------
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
