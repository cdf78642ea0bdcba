"""The estimator compiled: :func:`sideband_pair` is :func:`mifly.core.dsp.sideband._sideband_pair` (the numpy
reference) as one numba kernel that runs every frame of a batch through all its steps without returning to Python;
:func:`prepare_frames` is ``prepare_cube`` from the ADC codes and :func:`record_numbers` the numbers of the
observation records (``FrameObserver._ours_numbers``). The localizer's fast path (``LocalizerConfig.kernels``,
hw_docs/localizer.md §8.4).

Why: one frame pair at a time the numpy path is about 1500 Python and numpy calls a fix (cProfile) on arrays of a
few thousand elements, and their per-call overhead is most of its cost. Compiled, the same steps run as loops over
each frame's own arrays, in the same precision as the reference: complex64 / float32 for the products on the data,
float64 for the small systems. Most of a frame's time is its joint fits (a relaxation pass per CLEAN round and
the final fit), then the detection scan's product and the FFTs. The fits' two large products (data products,
CLEAN residual) and the scan go through BLAS; everything small is loops — the Gram matrix, and the float64 systems
(≤ 14 unknowns) by one elimination (:func:`_solve_inplace`) instead of LAPACK's inverse, whose per-call copies
and workspace cost more than the arithmetic at these sizes. The FFTs are a radix-2 kernel on one float32 array
``(L, 2·rows)`` (each row the transforms' real parts, then their imaginary parts: the butterflies vectorize
across the transforms); data come to it transposed (the CLEAN residual is produced in that layout), and with at
most half the length in data its loader does the first butterfly stage. The few loops that are sums of products
(detrend, trend projection, Gram matrix, spectrum powers, each sideband's own spectrum) are compiled with
reassociation allowed (:func:`_jit_reduce`: ``fastmath`` ``reassoc``/``contract`` only, no NaN / inf
assumptions) so they vectorize; only the order of their rounding changes. The numbers agree with the reference to
rounding (the FFTs, products, sums and exponentials round differently); ``tests/test_fast_fix.py`` holds every
fix to the numpy path within 0.1 mm and 0.01° and the NoFix decisions identical, and each kernel to its numpy
counterpart.

numba is optional: :data:`AVAILABLE` is False when it cannot be imported (then :data:`STATUS` says why and the
localizer runs the numpy path). The kernels are compiled with ``cache=True`` (the machine code is kept on disk
next to this file, or in ``NUMBA_CACHE_DIR``); :func:`warm_up` compiles or loads them so the first live frame does
not pay for it. Supported shapes: samples per chirp N and the detection spectrum's length N·pad both powers of
two (:func:`supports`); other configurations take the numpy path.

Array shapes (B frames, Q = R·M blocks of N samples, L = N·pad): see :func:`sideband_pair`.

This file is longer than the project's ~600-line guide (≈ 1250 lines) because it is the compiled counterpart of
three numpy modules at once (``sideband``, ``tones``, and the numbers of ``observations``' records) and numba
compiles and caches per module: one file keeps the kernels that call one another in one compile and one cache
entry set, beside the wrappers that hold their numpy references' signatures.
"""
from __future__ import annotations

import math
import time

import numpy as np

try:  # optional dependency: without it the numpy path runs
    import numba as _numba

    AVAILABLE = True
    STATUS = f"numba {_numba.__version__}"
except ImportError as _exc:  # pragma: no cover - exercised only where numba is absent
    _numba = None
    AVAILABLE = False
    STATUS = f"numba not importable ({_exc}); the numpy path runs"

__all__ = ["AVAILABLE", "STATUS", "supports", "resolve", "prepare_frames", "prepare_pair", "sideband_pair",
           "power_spectrum",
           "record_numbers",
           "RECORD_CONSTANTS", "RECORD_NUMBERS", "warm_up"]

#: The environment variable that picks the implementation when the localizer's ``kernels`` is "auto".
ENV_VAR = "MIFLY_KERNELS"


def _jit(fn):
    """``numba.njit(cache=True)`` where numba is importable, else the plain Python function (never used by the
    localizer then, but importable)."""
    if _numba is None:
        return fn
    return _numba.njit(cache=True, nogil=True)(fn)


def _jit_reduce(fn):
    """:func:`_jit` with the float sums allowed to be reassociated (and multiply-adds fused), so that the
    reductions of the inner loops vectorize: for the few loops that are sums of products, where only the order of
    the rounding changes (``fastmath`` without the no-NaN / no-inf assumptions)."""
    if _numba is None:
        return fn
    return _numba.njit(cache=True, nogil=True, fastmath={"reassoc", "contract"})(fn)


def supports(n_samples: int, pad: int) -> bool:
    """Whether the compiled estimator handles ``n_samples`` per chirp at ``pad``-times zero padding (both FFT
    lengths powers of two, N ≥ 8)."""
    L = n_samples * pad
    return AVAILABLE and n_samples >= 8 and (n_samples & (n_samples - 1)) == 0 and (L & (L - 1)) == 0


def resolve(requested: str, n_samples: int, pad: int) -> tuple:
    """The estimator implementation that runs for ``requested`` ("auto", "numpy" or "numba"; "auto" reads
    :data:`ENV_VAR`) on chirps of ``n_samples`` at ``pad``-times zero padding: ``("numba" | "numpy", status)``,
    the status a sentence saying which and, when numba was asked for and cannot run, why."""
    import os

    want = requested
    if want == "auto":
        env = os.environ.get(ENV_VAR, "").strip().lower()
        if env and env not in ("auto", "numpy", "numba"):
            raise ValueError(f"{ENV_VAR} must be auto, numpy or numba, got {env!r}")
        want = env if env in ("numpy", "numba") else "auto"
    if want == "numpy":
        return "numpy", "numpy estimator (selected)"
    if not AVAILABLE:
        return "numpy", f"numpy estimator: {STATUS}"
    if not supports(n_samples, pad):
        return "numpy", (f"numpy estimator: the compiled one needs N and N·pad powers of two "
                         f"(N = {n_samples}, pad = {pad})")
    return "numba", f"compiled estimator ({STATUS})"


# --------------------------------------------------------------------------------------------------------------
# small scalar helpers


@_jit
def _fmod_np(a, b):
    """``np.mod(a, b)`` for floats (the result takes the sign of ``b``)."""
    m = np.fmod(a, b)
    if m != 0.0 and ((b < 0.0) != (m < 0.0)):
        m += b
    return m


@_jit
def _mod_pow2(a, n):
    """``np.mod(a, n)`` for ``n`` a power of two, bit for bit :func:`_fmod_np`'s: ``a − n·trunc(a / n)`` is exact
    then (dividing and multiplying by a power of two is, and the difference is representable, as fmod's result
    always is), without the call into libm's fmod."""
    m = a - n * np.trunc(a / n)
    if m != 0.0 and ((n < 0.0) != (m < 0.0)):
        m += n
    return m


@_jit
def _circ_dist(a, b, n):
    """Circular distance of ``a`` and ``b`` on a circle of ``n`` (a power of two: the samples per chirp)."""
    return abs(_mod_pow2(a - b + 0.5 * n, n) - 0.5 * n)


@_jit
def _interp_peak(S, idx, pad, N):
    """Gaussian-interpolated κ of grid peak ``idx`` of spectrum ``S (L,)``, wrapped to [−N/2, N/2)."""
    L = S.shape[0]
    la = math.log(max(S[(idx - 1) % L], 1e-300))
    lb = math.log(max(S[idx % L], 1e-300))
    lc = math.log(max(S[(idx + 1) % L], 1e-300))
    den = la - 2.0 * lb + lc
    off = 0.5 * (la - lc) / den if den < 0 else 0.0
    off = min(max(off, -0.5), 0.5)
    k = (idx + off) / pad
    return _mod_pow2(k + 0.5 * N, N) - 0.5 * N


@_jit
def _select(a, k):
    """The ``k``-th smallest element (0-based) of the 1-D float array ``a``, by quickselect (``a`` reordered: on
    return everything after position ``k`` is ≥ it)."""
    lo = 0
    hi = a.shape[0] - 1
    while lo < hi:
        pivot = a[(lo + hi) // 2]
        i = lo
        j = hi
        while i <= j:
            while a[i] < pivot:
                i += 1
            while a[j] > pivot:
                j -= 1
            if i <= j:
                a[i], a[j] = a[j], a[i]
                i += 1
                j -= 1
        if k <= j:
            hi = j
        elif k >= i:
            lo = i
        else:
            break
    return a[k]


@_jit
def _quantile(a, q):
    """``np.quantile(a, q)`` (linear interpolation) of a 1-D array, from its two order statistics by selection
    (the same values as sorting)."""
    s = a.copy()
    n = s.shape[0]
    pos = q * (n - 1)
    lo = int(math.floor(pos))
    hi = min(lo + 1, n - 1)
    v_lo = _select(s, lo)
    v_hi = v_lo
    if hi > lo:
        v_hi = s[hi]
        for i in range(hi + 1, n):
            v_hi = min(v_hi, s[i])
    return v_lo + (pos - lo) * (v_hi - v_lo)


# --------------------------------------------------------------------------------------------------------------
# FFT: radix-2 decimation in time on float32 arrays laid out (L, 2·rows): each row the transforms' real parts, then
# their imaginary parts (the transforms innermost, so the butterflies vectorize across them)


def _fft_tables(L: int):
    """Bit-reversal permutation ``(L,)`` int64 and twiddles ``exp(−2πj k / L)``, ``k < L/2``, as float32 re, im."""
    bits = L.bit_length() - 1
    rev = np.array([int(format(i, f"0{bits}b")[::-1], 2) if bits else 0 for i in range(L)], dtype=np.int64)
    tw = np.exp(-2j * np.pi * np.arange(max(L // 2, 1)) / L)
    return rev, tw.real.astype(np.float32), tw.imag.astype(np.float32)


@_jit
def _fft_inplace(z, twr, twi, h0):
    """In-place FFT along axis 0 of ``z (L, 2R)`` (each row: R real parts then R imaginary parts, the R
    transforms side by side) whose rows were loaded in bit-reversed order, from butterfly span ``h0`` on (1; 2
    when the loader already did the first stage)."""
    L = z.shape[0]
    R = z.shape[1] // 2
    h = h0
    while h < L:
        step = L // (2 * h)
        for s in range(0, L, 2 * h):
            for k in range(h):
                wr = twr[k * step]
                wi = twi[k * step]
                a = z[s + k]
                b = z[s + k + h]
                for q in range(R):
                    br = b[q] * wr - b[R + q] * wi
                    bi = b[q] * wi + b[R + q] * wr
                    ar = a[q]
                    ai = a[R + q]
                    a[q] = ar + br
                    a[R + q] = ai + bi
                    b[q] = ar - br
                    b[R + q] = ai - bi
        h *= 2


@_jit
def _fft_cols(xT, rev, twr, twi, z):
    """FFT of length ``L = len(rev)`` of each of the R transforms held by ``xT (n ≤ L, 2R)`` float32 (row n:
    sample n of the R real parts, then of the R imaginary parts; zero-padded) into ``z (L, 2R)`` float32, same
    layout. With at most half the length in data, the first butterfly stage pairs each sample with a zero: the
    loader writes its outputs (the sample twice), exactly what the stage would compute."""
    n = xT.shape[0]
    L = rev.shape[0]
    R2 = z.shape[1]
    if L >= 2 and 2 * n <= L:
        for i in range(0, L, 2):
            j = rev[i]  # rev[i + 1] = j + L/2 ≥ n: a zero
            if j < n:
                for q in range(R2):
                    v = xT[j, q]
                    z[i, q] = v
                    z[i + 1, q] = v
            else:
                for q in range(R2):
                    z[i, q] = 0.0
                    z[i + 1, q] = 0.0
        _fft_inplace(z, twr, twi, 2)
        return
    for i in range(L):
        j = rev[i]
        if j < n:
            for q in range(R2):
                z[i, q] = xT[j, q]
        else:
            for q in range(R2):
                z[i, q] = 0.0
    _fft_inplace(z, twr, twi, 1)


@_jit
def _fft_rows(x, rev, twr, twi, z):
    """FFT of length ``L = len(rev)`` of each row of complex ``x (R, n ≤ L)`` (zero-padded) into ``z (L, 2R)``
    float32 (:func:`_fft_inplace`'s layout)."""
    R, n = x.shape
    xT = np.empty((n, 2 * R), np.float32)
    for q in range(R):
        for j in range(n):
            v = x[q, j]
            xT[j, q] = v.real
            xT[j, R + q] = v.imag
    _fft_cols(xT, rev, twr, twi, z)


@_jit_reduce
def _row_power(z, out):
    """``out[i] = Σ |z[i]|²`` over the row ``z[i] (2R)`` (R real parts, R imaginary parts), float32 squares summed
    in float64 (as :func:`mifly.core.dsp.spectra.block_power_sum`)."""
    for i in range(z.shape[0]):
        s = 0.0
        for q in range(z.shape[1]):
            s += z[i, q] * z[i, q]
        out[i] = s


@_jit
def _power_cols(xT, rev, twr, twi, z, out):
    """``Σ_rows |FFT_L|²`` of the transforms held by ``xT (n ≤ L, 2R)`` (:func:`_fft_cols`) → ``out (L,)``
    float64."""
    _fft_cols(xT, rev, twr, twi, z)
    _row_power(z, out)


def power_spectrum(x: np.ndarray, L: int) -> np.ndarray:
    """``Σ_q |FFT_L(x_q)|²`` of complex ``x (Q, n)``, ``n ≤ L`` (zero-padded), ``L`` a power of two → ``(L,)``
    float64: the compiled counterpart of :func:`mifly.core.dsp.spectra._power_spectrum` without the window (its
    property test compares the two)."""
    x = np.ascontiguousarray(x, dtype=np.complex64)
    if x.ndim != 2 or not 1 <= x.shape[1] <= L or L < 1 or L & (L - 1):
        raise ValueError(f"x must be (Q, n ≤ L) with L a power of two, got shape {x.shape} and L = {L}")
    rev, twr, twi = _fft_tables(L)
    xT = np.ascontiguousarray(np.concatenate([x.real, x.imag]).T, dtype=np.float32)  # (n, 2Q)
    z = np.empty((L, 2 * x.shape[0]), np.float32)
    out = np.empty(L)
    _power_cols(xT, rev, twr, twi, z, out)
    return out


# --------------------------------------------------------------------------------------------------------------
# the joint fit of tones (tones._joint_fit) for one frame


@_jit_reduce
def _trend_project(Mt, trT):
    """``Mt (W, 2N)`` float32 rows (re then im) minus their projection on the trend basis ``trT (T, N)``, in
    place (the coefficients summed in float64; reassociated so the sums vectorize)."""
    W = Mt.shape[0]
    N = Mt.shape[1] // 2
    T = trT.shape[0]
    for w in range(W):
        for t in range(T):
            cr = 0.0
            ci = 0.0
            for n in range(N):
                cr += trT[t, n] * Mt[w, n]
                ci += trT[t, n] * Mt[w, N + n]
            for n in range(N):
                Mt[w, n] -= trT[t, n] * cr
                Mt[w, N + n] -= trT[t, n] * ci


@_jit_reduce
def _gram(Mt, out):
    """``out = Mt · Mtᵀ`` for ``Mt (W, K)`` float32, summed in float32 as BLAS does (reassociated: vectorized;
    quicker than sgemm's packing at W ≤ 28)."""
    W, K = Mt.shape
    for i in range(W):
        for j in range(i + 1):
            acc = np.float32(0.0)
            for k in range(K):
                acc += Mt[i, k] * Mt[j, k]
            out[i, j] = acc
            out[j, i] = acc


@_jit
def _solve_inplace(A, B):
    """Solve ``A X = B`` for ``A (n, n)``, ``B (n, m)`` float64 by Gaussian elimination with partial pivoting
    (LAPACK getrf's choice of pivots): ``X`` into ``B``, ``A`` overwritten. The small systems of the fit (n ≤ 14),
    without LAPACK's per-call copies and workspace queries; singular → LinAlgError, as ``np.linalg.inv``."""
    n = A.shape[0]
    m = B.shape[1]
    for k in range(n):
        p = k
        pv = abs(A[k, k])
        for i in range(k + 1, n):
            v = abs(A[i, k])
            if v > pv:
                pv = v
                p = i
        if pv == 0.0:
            raise np.linalg.LinAlgError("Singular matrix")
        if p != k:
            for j in range(k, n):
                A[k, j], A[p, j] = A[p, j], A[k, j]
            for j in range(m):
                B[k, j], B[p, j] = B[p, j], B[k, j]
        piv = A[k, k]
        for i in range(k + 1, n):
            f = A[i, k] / piv
            if f != 0.0:
                for j in range(k + 1, n):
                    A[i, j] -= f * A[k, j]
                for j in range(m):
                    B[i, j] -= f * B[k, j]
    for k in range(n - 1, -1, -1):
        d = A[k, k]
        for j in range(m):
            B[k, j] /= d
        for i in range(k):
            f = A[i, k]
            if f != 0.0:
                for j in range(m):
                    B[i, j] -= f * B[k, j]


@_jit
def _joint_fit(XsT, xs_split, kappa_all, col_mask, nd, trT, g, hann, max_step, mode, groups, res_out):
    """:func:`mifly.core.dsp.tones._joint_fit` for one frame, on split real/imaginary arrays.

    ``XsT (2Q, 2N)`` float32 the detrended data as ``[[re, im], [im, −re]]`` (rows: the blocks' real parts,
    then their imaginary parts; one real product gives ``x · conj(columns)``), ``xs_split`` float32 the data the residual is taken from: for ``mode`` 1 Hann-windowed
    and transposed, ``(N, 2Q)`` (row n: the blocks' real parts, then their imaginary parts), for 2 plain,
    ``(2Q, N)`` (rows: re then im), tones ``kappa_all (C,)`` bins with ``col_mask (C,)``, derivative
    columns of the first ``nd`` tones, ``trT (T, N)`` the trend basis transposed, ``g (N,)`` ``2π n_c / N``,
    ``hann (N,)`` float32. ``mode`` 0: no residual; 1: the Hann-windowed residual into ``res_out (N, 2Q)``
    float32 (the layout of ``xs_split`` and of the FFT, :func:`_fft_cols`); 2: the plain one into
    ``res_out (2Q, N)`` float32.

    Returns ``(Mt (C + nd, 2N) float32, amp (C, 2Q) float64, dk (C,), dk_groups (2, groups))``: the trend-projected
    columns as rows (re then im), the amplitudes (re then im per tone), the joint step (zeros when ``groups`` > 0)
    and the per-group steps of the first two tones (zeros unless ``groups`` > 0).

    The two large products (Gram matrix, data products) and the residual go through BLAS; the small float64
    systems (C ≤ 14 unknowns) are solved and multiplied by loops (:func:`_solve_inplace`): at these sizes BLAS and
    LAPACK calls cost more in their own overhead than in arithmetic."""
    Q2, N2 = XsT.shape
    N = N2 // 2
    Q = Q2 // 2
    C = kappa_all.shape[0]
    W = C + nd
    T = trT.shape[0]
    half = 0.5 * (N - 1)
    Mt = np.empty((W, 2 * N), np.float32)
    # exp(jθ n_c) by running products from exp(−jθ (N−1)/2) (double precision: ~N ulp, far below complex64's);
    # the C recurrences advanced side by side (independent chains: they overlap in the pipeline)
    wr = np.empty(C)
    wi = np.empty(C)
    zr = np.empty(C)
    zi = np.empty(C)
    for c in range(C):
        th = 2.0 * math.pi / N * kappa_all[c]
        m = col_mask[c]
        wr[c], wi[c] = math.cos(th), math.sin(th)
        zr[c], zi[c] = m * math.cos(th * half), -m * math.sin(th * half)
    for n in range(N):
        for c in range(C):
            a, b = zr[c], zi[c]
            Mt[c, n] = a
            Mt[c, N + n] = b
            zr[c], zi[c] = a * wr[c] - b * wi[c], a * wi[c] + b * wr[c]
    for d in range(nd):  # d/dκ: times j g_n
        for n in range(N):
            Mt[C + d, n] = -g[n] * Mt[d, N + n]
            Mt[C + d, N + n] = g[n] * Mt[d, n]
    if T:
        _trend_project(Mt, trT)  # on re and im alike
    gram32 = np.empty((W, W), np.float32)
    _gram(Mt, gram32)  # Re([A D]ᴴ[A D]) (real: tones.py)
    XAT = np.dot(XsT, Mt.T)  # (2Q, W): x · conj(columns), re then im (this orientation: sgemm's quicker one)
    # the amplitudes G⁻¹ Aᴴx and (for the joint step) G⁻¹ AᴴD from one elimination: right-hand sides side by side
    n_rhs = 2 * Q + (nd if groups == 0 else 0)
    G = np.empty((C, C))
    rhs = np.empty((C, n_rhs))
    for i in range(C):
        for j in range(C):
            G[i, j] = gram32[i, j]
        G[i, i] += 1e-9 * N
        for q in range(2 * Q):
            rhs[i, q] = XAT[q, i]
        if groups == 0:
            for d in range(nd):
                rhs[i, 2 * Q + d] = gram32[i, C + d]
    _solve_inplace(G, rhs)
    amp = np.empty((C, 2 * Q))
    for i in range(C):
        for q in range(2 * Q):
            amp[i, q] = rhs[i, q]
    if mode == 1:
        # the Hann-windowed residual, transposed (the FFT's layout): data − columnsᵀ · amp as one real product
        RhT = np.empty((N, 2 * C), np.float32)
        for n in range(N):
            h = hann[n]
            for c in range(C):
                RhT[n, c] = Mt[c, n] * h
                RhT[n, C + c] = Mt[c, N + n] * h
        LT = np.empty((2 * C, 2 * Q), np.float32)
        for c in range(C):
            for q in range(Q):
                ar = np.float32(amp[c, q])
                ai = np.float32(amp[c, Q + q])
                LT[c, q] = ar
                LT[C + c, q] = -ai
                LT[c, Q + q] = ai
                LT[C + c, Q + q] = ar
        fitT = np.dot(RhT, LT)  # (N, 2Q)
        for n in range(N):
            for q in range(2 * Q):
                res_out[n, q] = xs_split[n, q] - fitT[n, q]
    elif mode == 2:
        # the plain residual = data − ampᵀ · columns, as one real product
        L = np.empty((2 * Q, 2 * C), np.float32)
        for q in range(Q):
            for c in range(C):
                ar = np.float32(amp[c, q])
                ai = np.float32(amp[c, Q + q])
                L[q, c] = ar
                L[q, C + c] = -ai
                L[Q + q, c] = ai
                L[Q + q, C + c] = ar
        Rh = np.empty((2 * C, N), np.float32)
        for c in range(C):
            for n in range(N):
                Rh[c, n] = Mt[c, n]
                Rh[C + c, n] = Mt[c, N + n]
        fit = np.dot(L, Rh)
        for q in range(2 * Q):
            for n in range(N):
                res_out[q, n] = xs_split[q, n] - fit[q, n]
    # gradient of the residual power: DHR = Dᴴx − DᴴA·amp; gq = Re(DHR · conj(amp))
    gq = np.empty((nd, Q))
    DHR = np.empty(2 * Q)
    for d in range(nd):
        for q in range(2 * Q):
            DHR[q] = XAT[q, C + d]
        for c in range(C):
            f = np.float64(gram32[C + d, c])
            for q in range(2 * Q):
                DHR[q] -= f * amp[c, q]
        for q in range(Q):
            gq[d, q] = DHR[q] * amp[d, q] + DHR[Q + q] * amp[d, Q + q]
    dk = np.zeros(C)
    dkg = np.zeros((2, max(groups, 1)))
    if groups > 0:
        per = Q // groups
        for d in range(nd):
            aa = np.float64(gram32[d, d])
            ad = np.float64(gram32[d, C + d])
            dd = np.float64(gram32[C + d, C + d])
            own = dd - ad * ad / max(aa, 1e-300)
            for gi in range(groups):
                a2 = 0.0
                gs = 0.0
                for q in range(gi * per, (gi + 1) * per):
                    a2 += amp[d, q] ** 2 + amp[d, Q + q] ** 2
                    gs += gq[d, q]
                h2 = 2.0 * own * a2
                gg = -2.0 * gs
                step = -gg / h2 if h2 > 0 else 0.0
                dkg[d, gi] = min(max(step, -max_step), max_step)
        return Mt, amp, dk, dkg
    # Kaufman's curvature H = (DᴴD − DᴴA G⁻¹ AᴴD) ⊙ Re(amp ampᴴ), the products accumulated row by row
    AA = np.zeros((C, C))
    for q in range(2 * Q):
        for i in range(C):
            ai = amp[i, q]
            for j in range(C):
                AA[i, j] += ai * amp[j, q]
    H = np.empty((C, C))
    for i in range(C):
        for j in range(C):
            H[i, j] = gram32[C + i, C + j]
    for i in range(C):
        for c in range(C):
            f = np.float64(gram32[C + i, c])
            for j in range(C):
                H[i, j] -= f * rhs[c, 2 * Q + j]
    for i in range(C):
        for j in range(C):
            H[i, j] *= AA[i, j]
    dmax = H[0, 0]
    for i in range(1, C):
        dmax = max(dmax, H[i, i])
    for i in range(C):
        H[i, i] += (1.0 - col_mask[i]) + (1e-12 * dmax + 1e-300)
    gh = np.zeros((C, 1))
    for c in range(C):
        for q in range(Q):
            gh[c, 0] += gq[c, q]
    _solve_inplace(H, gh)
    for i in range(C):
        dk[i] = min(max(gh[i, 0], -max_step), max_step) * col_mask[i]
    return Mt, amp, dk, dkg


# --------------------------------------------------------------------------------------------------------------
# one frame through the whole estimator


@_jit_reduce
def _detrend_rows(xs, trT):
    """Rows ``xs (R, N)`` float32 minus their projection on the trend basis ``trT (T, N)`` (orthonormal), one
    basis vector after the other, in place; the coefficients summed in float64 (reassociated: vectorized)."""
    R, N = xs.shape
    for r in range(R):
        for t in range(trT.shape[0]):
            c = 0.0
            for n in range(N):
                c += xs[r, n] * trT[t, n]
            for n in range(N):
                xs[r, n] = xs[r, n] - c * trT[t, n]


@_jit
def _relax_pass(XsT, xwT, kappa, kappa0, kappa_int, kappa_det, valid, nk, newton_steps, trT, g, hann,
                max_step, wresid, need_resid):
    """:meth:`mifly.core.dsp.sideband._FitState.relax_pass` for one frame, in place; the windowed residual of
    its first step into ``wresid (N, 2Q)`` (:func:`_joint_fit`'s mode 1, from the windowed data ``xwT (N, 2Q)``)
    when ``need_resid`` (a next CLEAN round will look at it)."""
    N = XsT.shape[1] // 2
    # Only the valid tones are columns: an invalid slot's column would be masked to zero, and a zero column adds
    # exact zeros to every product, nothing to the amplitudes and no step (tones._joint_fit's col_mask), so leaving
    # it out gives the same fit for less work (5–8 of the 12 slots are valid in a typical frame).
    slots = np.empty(nk, np.int64)
    n_on = 0
    for j in range(nk):
        if valid[j]:
            slots[n_on] = j
            n_on += 1
    C = 2 + n_on
    k_all = np.empty(C)
    k_all[:2] = kappa
    for i in range(n_on):
        k_all[2 + i] = kappa_int[slots[i]]
    mask = np.ones(C)
    for i in range(newton_steps):
        mode = 1 if (i == 0 and need_resid) else 0
        _, _, dk, _ = _joint_fit(XsT, xwT, k_all, mask, C, trT, g, hann, max_step, mode, 0, wresid)
        k_all = k_all + dk
    for s in range(2):
        kappa[s] = min(max(k_all[s], kappa0[s] - 0.5), kappa0[s] + 0.5)
    T = trT.shape[0]
    for i in range(n_on):
        j = slots[i]
        ki = k_all[2 + i]
        drift = abs(ki - kappa_det[j]) > 0.75
        into_trend = T > 0 and _circ_dist(ki, 0.0, N) < 0.5
        v = valid[j] and not (drift or into_trend)
        valid[j] = v
        if v:
            kappa_int[j] = ki


@_jit
def _frame(x, km, kb_lo, kb_hi, tol_bins, pad, n_rx, K_max, rounds, per_round, interferer_min_db, exclusion_bins,
           relax_iters, newton_steps, trend, trend_zone_bins, max_step, steering, hann, gfac, g_floor, g_signif,
           g_median, revL, twrL, twiL, revN, twrN, twiN,
           o_kappa, o_kappa_rx, o_amp, o_eta, o_noise, o_own_bins, o_own_peak, o_nint, o_mirror, o_tscan,
           o_noise_scan, o_sides):
    """One frame ``x (Q, N)`` complex128 (DC removed) through :func:`mifly.core.dsp.sideband._sideband_pair`;
    the results are written into row views ``o_*`` (shapes of :class:`~mifly.core.dsp.sideband.SidebandPair`
    without the batch axis, the amplitudes ``(2, Q)``)."""
    Q, N = x.shape
    L = N * pad
    T = trend.shape[1]
    # ---- detrended data (complex64), Hann-windowed copy zero-padded, its spectrum
    trT = trend.T.copy()
    # the detrended data in complex64's precision, split: xs_split (2Q, N) rows re then im
    xs_split = np.empty((2 * Q, N), np.float32)
    for q in range(Q):
        for n in range(N):
            v = np.complex64(x[q, n])
            xs_split[q, n] = v.real
            xs_split[Q + q, n] = v.imag
    if T:
        _detrend_rows(xs_split, trT)
    # the split forms the fits use: XsT = [[re, im], [im, −re]] (rows from xs_split's); the Hann-windowed data
    # transposed (N, 2Q), the FFT's layout
    XsT = np.empty((2 * Q, 2 * N), np.float32)
    for q in range(Q):
        for n in range(N):
            vr = xs_split[q, n]
            vi = xs_split[Q + q, n]
            XsT[q, n] = vr
            XsT[q, N + n] = vi
            XsT[Q + q, n] = vi
            XsT[Q + q, N + n] = -vr
    xwT = np.empty((N, 2 * Q), np.float32)
    for n in range(N):
        h = hann[n]
        for q in range(2 * Q):
            xwT[n, q] = xs_split[q, n] * h
    zL = np.empty((L, 2 * Q), np.float32)
    S = np.empty(L)
    _power_cols(xwT, revL, twrL, twiL, zL, S)

    # ---- (1) joint detection over the beat window, (2) each sideband's own peak
    g0 = int(math.ceil(kb_lo * pad))
    g1 = int(math.floor(kb_hi * pad))
    best_J = -1.0
    best_Jm = -1.0
    kb0 = 0.0
    for g in range(g0, g1 + 1):
        kb = g / pad
        v_lo = S[int(np.rint((kb - km) * pad)) % L]
        v_up = S[int(np.rint((kb + km) * pad)) % L]
        J = min(v_lo, v_up)
        if J > best_J:
            best_J = J
            kb0 = kb
        m_lo = S[int(np.rint((-kb - km) * pad)) % L]
        m_up = S[int(np.rint((-kb + km) * pad)) % L]
        best_Jm = max(best_Jm, min(m_lo, m_up))
    tiny = 2.2250738585072014e-308
    o_mirror[0] = 10.0 * math.log10((best_Jm + tiny) / (best_J + tiny))
    half = int(math.ceil(tol_bins * pad)) + 1
    kappa0 = np.empty(2)
    for s in range(2):
        pred = kb0 + (2 * s - 1) * km
        base = int(np.rint(pred * pad))
        best = (base - half) % L
        for o in range(-half + 1, half + 1):
            c = (base + o) % L
            if S[c] > S[best]:
                best = c
        k0 = _interp_peak(S, best, pad, N)
        kappa0[s] = pred + (_mod_pow2(k0 - pred + 0.5 * N, N) - 0.5 * N)

    # ---- (3)+(4) CLEAN rounds, each followed by a relaxation pass
    K = per_round * rounds
    kappa = kappa0.copy()
    kappa_int = np.zeros(max(K, 1))
    kappa_det = np.zeros(max(K, 1))
    valid = np.zeros(max(K, 1), np.bool_)
    wresid = np.zeros((N, 2 * Q), np.float32)
    used = 0
    if K:
        floor = _quantile(S, 0.1) / g_floor
        threshold = floor * max(10.0 ** (interferer_min_db / 10.0), g_signif)
        allowed0 = np.empty(L, np.bool_)
        allowed1 = np.empty(L, np.bool_)
        for i in range(L):
            gk = i / pad
            far = _circ_dist(gk, kappa0[0], N) > exclusion_bins and _circ_dist(gk, kappa0[1], N) > exclusion_bins
            near_dc = _circ_dist(gk, 0.0, N)
            if T:
                allowed0[i] = far and near_dc > trend_zone_bins
                allowed1[i] = far and near_dc > 0.75
            else:
                allowed0[i] = far
                allowed1[i] = far
        Sr = S
        score = np.empty(L)
        near = np.zeros(L, np.bool_)
        reach = int(math.ceil(0.75 * pad)) + 1
        top = np.empty(per_round, np.int64)
        sc_top = np.empty(per_round)
        for r in range(rounds):
            if r:
                Sr = np.empty(L)
                _power_cols(wresid, revL, twrL, twiL, zL, Sr)
                near[:] = False
                for j in range(r * per_round):
                    if valid[j]:
                        k = kappa_int[j]
                        base = int(math.floor(k * pad))
                        for o in range(-reach, reach + 1):
                            c = base + o
                            if _circ_dist(c / pad, k, N) <= 0.75:
                                near[c % L] = True
            allowed = allowed0 if r == 0 else allowed1
            for i in range(L):
                v = Sr[i]
                left = Sr[i - 1] if i > 0 else Sr[L - 1]  # circular neighbours
                right = Sr[i + 1] if i + 1 < L else Sr[0]
                ok = (v > left) & (v >= right) & allowed[i] & (v > threshold)
                if r:
                    ok = ok & (not near[i])
                score[i] = v if ok else -1.0
            # the round's per_round largest scores, strongest first
            for j in range(per_round):
                bi = 0
                bv = -np.inf
                for i in range(L):
                    if score[i] > bv:
                        bv = score[i]
                        bi = i
                top[j] = bi
                sc_top[j] = bv
                score[bi] = -np.inf
            n_valid = 0
            for j in range(K):
                if valid[j]:
                    n_valid += 1
            budget = K_max - n_valid
            any_found = False
            for j in range(per_round):
                found = sc_top[j] > 0 and j < budget
                slot = r * per_round + j
                valid[slot] = found
                ki = _interp_peak(Sr, top[j], pad, N)
                kappa_int[slot] = ki
                kappa_det[slot] = ki
                any_found = any_found or found
            if r and not any_found:
                break
            used = (r + 1) * per_round
            _relax_pass(XsT, xwT, kappa, kappa0, kappa_int, kappa_det, valid, used, newton_steps, trT, gfac, hann,
                        max_step, wresid, r < rounds - 1)
    for _ in range(relax_iters + (0 if K else 2)):
        _relax_pass(XsT, xwT, kappa, kappa0, kappa_int, kappa_det, valid, used, newton_steps, trT, gfac, hann,
                    max_step, wresid, False)

    # ---- the final fit: amplitudes, residual and each sideband's step on each RX alone
    n_valid = 0
    for j in range(K):
        if valid[j]:
            n_valid += 1
    n_on = 0  # the valid tones only (as in _relax_pass)
    for j in range(used):
        if valid[j]:
            n_on += 1
    C = 2 + n_on
    k_all = np.empty(C)
    k_all[:2] = kappa
    i = 2
    for j in range(used):
        if valid[j]:
            k_all[i] = kappa_int[j]
            i += 1
    mask = np.ones(C)
    res_split = np.empty((2 * Q, N), np.float32)
    Mt, amp_s, _, dk_rx = _joint_fit(XsT, xs_split, k_all, mask, 2, trT, gfac, hann, max_step, 2, n_rx, res_split)
    A = np.empty((2, N), np.complex64)  # the sidebands' (trend-projected) columns
    for s in range(2):
        for n in range(N):
            A[s, n] = complex(Mt[s, n], Mt[s, N + n])
    amp = np.empty((C, Q), np.complex128)
    for c in range(C):
        for q in range(Q):
            amp[c, q] = complex(amp_s[c, q], amp_s[c, Q + q])

    # ---- outputs (sideband._pair_outputs)
    for s in range(2):
        o_kappa[s] = kappa[s]
        for g in range(n_rx):
            o_kappa_rx[s, g] = kappa[s] + dk_rx[s, g]
    o_nint[0] = n_valid
    rT = np.empty((N, 2 * Q), np.float32)  # the residual transposed, the FFT's layout
    for q in range(2 * Q):
        for n in range(N):
            rT[n, q] = res_split[q, n]
    zN = np.empty((N, 2 * Q), np.float32)
    _fft_cols(rT, revN, twrN, twiN, zN)  # Fr, (N, 2Q) split
    Pr = np.empty(N)
    _row_power(zN, Pr)
    noise = _quantile(Pr, 0.5) / (g_median * Q)
    o_noise[0] = noise
    # detection statistic on the data with the interferers and trend removed
    n_cols = T + 2 + n_valid
    rsq = 0.0
    for q in range(Q):
        for n in range(N):
            vr = res_split[q, n]
            vi = res_split[Q + q, n]
            rsq += vr * vr + vi * vi
    noise_scan = N * rsq / (Q * (N - n_cols))
    o_noise_scan[0] = noise_scan
    y = np.empty((Q, N), np.complex64)  # the residual plus the sidebands
    for q in range(Q):
        a0 = np.complex64(amp[0, q])
        a1 = np.complex64(amp[1, q])
        for n in range(N):
            y[q, n] = np.complex64(complex(res_split[q, n], res_split[Q + q, n])) + (A[0, n] * a0 + A[1, n] * a1)
    Y = np.dot(y, steering)  # (Q, 2G)
    G2 = steering.shape[1]
    G = G2 // 2
    Tsc = np.zeros(G)
    side = np.zeros(G2)
    for g in range(G2):
        s_ = 0.0
        for q in range(Q):
            v = Y[q, g]
            s_ += v.real * v.real + v.imag * v.imag
        s_ /= noise_scan
        Tsc[g % G] += s_
        side[g] = s_
    ib = 0
    for g in range(1, G):
        if Tsc[g] > Tsc[ib]:
            ib = g
    c0 = Tsc[ib]
    left = Tsc[max(ib - 1, 0)]
    right = Tsc[min(ib + 1, G - 1)]
    den = left - 2.0 * c0 + right
    peak = c0 - 0.125 * (right - left) ** 2 / den if (ib > 0 and ib < G - 1 and den < 0) else c0
    o_tscan[0] = max(peak, c0)
    o_sides[0] = side[ib]
    o_sides[1] = side[G + ib]
    # SNR per sideband
    a2 = np.zeros(2)
    for s in range(2):
        for q in range(Q):
            o_amp[s, q] = amp[s, q]
            a2[s] += amp[s, q].real ** 2 + amp[s, q].imag ** 2
        o_eta[s] = max((N * N / Q) * a2[s] / noise - 1.0, 1e-3)
    # each sideband's own spectrum (residual + that sideband), by linearity from the residual's FFT
    Ac = np.empty((2, N), np.complex64)
    for s in range(2):
        for n in range(N):
            Ac[s, n] = A[s, n]
    zC = np.empty((N, 4), np.float32)
    _fft_rows(Ac, revN, twrN, twiN, zC)
    _own_spectra(zN, zC, amp_s, a2, Pr, res_split, Mt, kappa, o_own_bins, o_own_peak)


@_jit_reduce
def _own_spectra(zN, zC, amp_s, a2, Pr, res_split, Mt, kappa, o_own_bins, o_own_peak):
    """Each sideband's own spectrum (residual + that sideband) → ``o_own_bins (2, N)`` and its power at the
    refined sideband → ``o_own_peak (2,)``, by linearity from the residual's FFT ``zN (N, 2Q)`` (:func:`_fft_cols`
    layout), its bin powers ``Pr (N,)``, the sidebands' columns (rows 0, 1 of ``Mt (·, 2N)`` float32: re then im)
    and their FFT ``zC (N, 4)``, the amplitudes ``amp_s (C, 2Q)`` float64 (re then im) with ``a2 (2,)``
    ``Σ_q |amp|²``, the residual ``res_split (2Q, N)`` float32 (rows re then im) and ``kappa (2,)`` bins
    (sideband._pair_outputs). Split real arithmetic, the sums reassociated: they vectorize."""
    N = zN.shape[0]
    Q = zN.shape[1] // 2
    half_n = 0.5 * (N - 1)
    er = np.empty(N, np.float32)
    ei = np.empty(N, np.float32)
    for s in range(2):
        for n in range(N):
            cr = 0.0
            ci = 0.0
            for q in range(Q):
                ar = amp_s[s, q]
                ai = amp_s[s, Q + q]
                # conj(a) · Fr
                cr += ar * zN[n, q] + ai * zN[n, Q + q]
                ci += ar * zN[n, Q + q] - ai * zN[n, q]
            fr = zC[n, s]
            fi = zC[n, 2 + s]
            v = Pr[n] + (fr * fr + fi * fi) * a2[s] + 2.0 * (fr * cr + fi * ci)
            o_own_bins[s, n] = max(v, 0.0)
        # the residual and the sideband's column at the refined κ: exp(−j 2π κ n_c / N) in complex64
        th = -2.0 * math.pi / N * kappa[s]
        aer = 0.0
        aei = 0.0
        # exp(jθ n_c) by running products from exp(−jθ (N−1)/2), in double precision (as the columns)
        wr, wi = math.cos(th), math.sin(th)
        zr, zi = math.cos(th * half_n), -math.sin(th * half_n)
        for n in range(N):
            er[n] = zr
            ei[n] = zi
            zr, zi = zr * wr - zi * wi, zr * wi + zi * wr
            mr = Mt[s, n]
            mi = Mt[s, N + n]
            aer += mr * er[n] - mi * ei[n]
            aei += mr * ei[n] + mi * er[n]
        pk = 0.0
        for q in range(Q):
            xr = 0.0
            xi = 0.0
            for n in range(N):
                rr = res_split[q, n]
                ri = res_split[Q + q, n]
                xr += rr * er[n] - ri * ei[n]
                xi += rr * ei[n] + ri * er[n]
            ar = amp_s[s, q]
            ai = amp_s[s, Q + q]
            vr = xr + (ar * aer - ai * aei)
            vi = xi + (ar * aei + ai * aer)
            pk += vr * vr + vi * vi
        o_own_peak[s] = pk


@_jit
def _frames(x, km, steer_idx, steerings, kb_lo, kb_hi, tol_bins, pad, n_rx, K_max, rounds, per_round,
            interferer_min_db, exclusion_bins, relax_iters, newton_steps, trend, trend_zone_bins, max_step, hann, g,
            g_floor, g_signif, g_median, revL, twrL, twiL, revN, twrN, twiN,
            o_kappa, o_kappa_rx, o_amp, o_eta, o_noise, o_own_bins, o_own_peak, o_nint, o_mirror, o_tscan,
            o_noise_scan, o_sides):
    """:func:`_frame` for every frame of ``x (B, Q, N)``, frame b with ``km[b]`` and ``steerings[steer_idx[b]]``."""
    for b in range(x.shape[0]):
        _frame(x[b], km[b], kb_lo, kb_hi, tol_bins, pad, n_rx, K_max, rounds, per_round, interferer_min_db,
               exclusion_bins, relax_iters, newton_steps, trend, trend_zone_bins, max_step, steerings[steer_idx[b]],
               hann, g, g_floor, g_signif, g_median, revL, twrL, twiL, revN, twrN, twiN,
               o_kappa[b], o_kappa_rx[b], o_amp[b], o_eta[b], o_noise[b:b + 1], o_own_bins[b], o_own_peak[b],
               o_nint[b:b + 1], o_mirror[b:b + 1], o_tscan[b:b + 1], o_noise_scan[b:b + 1], o_sides[b])


@_jit
def _prepare(codes, iq_sign, out, b):
    """Frame ``codes (chirps, rx, 2, samples)`` (I, Q ADC codes) → ``out[b] (rx, chirps, samples)`` complex, each
    chirp's mean removed, conjugated for ``iq_sign`` −1; returns whether every chirp was constant (a dead frame).
    The sums are integer (exact, as the float sums of integer codes are) and the loops branch-free."""
    M, R, _, N = codes.shape
    live = False
    sgn = -1.0 if iq_sign == -1 else 1.0
    for m in range(M):
        for r in range(R):
            si = 0
            sq = 0
            for n in range(N):
                si += codes[m, r, 0, n]
                sq += codes[m, r, 1, n]
            mi = si / N
            mq = sq / N
            nz = False
            for n in range(N):
                vi = codes[m, r, 0, n] - mi
                vq = codes[m, r, 1, n] - mq
                nz |= (vi != 0.0) | (vq != 0.0)
                out[b, r, m, n] = complex(vi, sgn * vq)
            live |= nz
    return not live


@_jit
def _prepare_all(codes, iq_sign, out, dead):
    """:func:`_prepare` of every frame of ``codes (B, chirps, rx, 2, samples)`` into ``out (B, rx, chirps,
    samples)``, whether each is dead into ``dead (B,)``."""
    for b in range(codes.shape[0]):
        dead[b] = _prepare(codes[b], iq_sign, out, b)


#: The code types the compiled preparation is specialised for (:func:`warm_up` compiles each); others are
#: widened to int64 first (the codes are integers: exact).
CODE_DTYPES = (np.dtype(np.uint16), np.dtype(np.int16), np.dtype(np.int32), np.dtype(np.int64))


def prepare_frames(codes: list, iq_sign: int):
    """:func:`mifly.core.dsp.spectra.prepare_cube` of frames' ``codes (chirps, rx, 2, samples)`` (all of one
    shape) straight from the ADC codes: ``(x (B, rx, chirps, samples) complex128, dead (B,) bool)`` — ``dead``
    where a frame's every chirp is constant (``prepare_cube``'s all-zero test). The codes are integers, so the
    means and differences are exact and the cube is ``prepare_cube``'s bit for bit. One compiled call for the
    batch (the codes stacked: mixed integer types widen, exactly)."""
    M, R, _, N = codes[0].shape
    stacked = np.stack(codes)
    if stacked.dtype not in CODE_DTYPES:
        stacked = stacked.astype(np.int64)
    out = np.empty((len(codes), R, M, N), np.complex128)
    dead = np.empty(len(codes), dtype=np.bool_)
    _prepare_all(stacked, int(iq_sign), out, dead)
    return out, dead


def prepare_pair(codes_h: np.ndarray, codes_v: np.ndarray, iq_sign: int):
    """:func:`prepare_frames` of an H and a V frame of one shape: ``(x (2, rx, chirps, samples), dead)``, ``dead``
    True when either frame is."""
    M, R, _, N = codes_h.shape
    out = np.empty((2, R, M, N), np.complex128)
    ch, cv = (np.ascontiguousarray(c if c.dtype in CODE_DTYPES else c.astype(np.int64)) for c in (codes_h, codes_v))
    dead_h = _prepare(ch, int(iq_sign), out, 0)
    dead_v = _prepare(cv, int(iq_sign), out, 1)
    return out, bool(dead_h or dead_v)


#: The per-frame constants :func:`record_numbers` takes, in column order (radar_setup / ChirpConfig names).
RECORD_CONSTANTS = ("bin_hz", "chirp_period_s", "center_hz", "beat_hz_per_m", "range_per_bin_m", "range_bias_m",
                    "sin_per_rad", "rx_phase_offset_rad", "kappa_mod", "f_mod_hz", "threshold")
#: The per-frame numbers :func:`record_numbers` returns, in column order (observations._ours_numbers' names).
RECORD_NUMBERS = ("f_mod_meas", "velocity", "rng", "s", "snr", "var_range", "var_sin", "snr_post", "stat", "u",
                  "imbalance_db", "outside")


@_jit
def _paper_snr(P, peak, lo, hi, kappa, gap):
    """:func:`mifly.core.dsp.baseline._paper_snr_db` of one spectrum ``P (N,)``."""
    N = P.shape[0]
    den = 0.0
    for k in range(int(math.ceil(lo)), int(math.floor(hi)) + 1):
        if abs(k - kappa) > gap:
            den += P[k % N]
    return 10.0 * math.log10(max(peak, 1e-300) / max(den, 1e-300))


@_jit
def _record_numbers(kappa, kappa_rx, amp, eta, own_bins, own_peak, tscan, sides, consts, kb_lo, kb_hi, tol, gap,
                    doppler_correction, light, out, out_rx):
    B = kappa.shape[0]
    R = amp.shape[2]
    M = amp.shape[3]
    N = own_bins.shape[2]
    for b in range(B):
        cb = consts[b]
        bin_hz, T_chirp, f_c, beat_per_m, rpb, bias = cb[0], cb[1], cb[2], cb[3], cb[4], cb[5]
        sin_per_rad, rx_off, km, u = cb[6], cb[7], cb[8], cb[10]
        k0, k1 = kappa[b, 0], kappa[b, 1]
        f_mod_meas = 0.5 * (k1 - k0) * bin_hz
        # Doppler from the progression of the sidebands' product across chirps (sideband.doppler_hz_from_sidebands)
        if M < 2:
            f_d = np.nan
        else:
            rho = 0.0 + 0.0j
            for r in range(R):
                for m in range(1, M):
                    z1 = amp[b, 0, r, m] * amp[b, 1, r, m]
                    z0 = amp[b, 0, r, m - 1] * amp[b, 1, r, m - 1]
                    rho += z1 * np.conj(z0)
            f_d = math.atan2(rho.imag, rho.real) / (4.0 * math.pi * T_chirp)
        velocity = f_d * light / (2.0 * f_c)
        corr = (f_d if (math.isfinite(f_d) and doppler_correction) else 0.0) / beat_per_m
        rng = 0.5 * (k0 + k1) * rpb - corr - bias
        for g in range(R):
            out_rx[b, g] = 0.5 * (kappa_rx[b, 0, g] + kappa_rx[b, 1, g]) * rpb - corr - bias
        # RX phase difference over both sidebands and every chirp (sideband.phase_difference), wrapped
        acc = 0.0 + 0.0j
        for sb in range(2):
            for m in range(M):
                acc += amp[b, sb, 0, m] * np.conj(amp[b, sb, 1, m])
        dphi = math.atan2(acc.imag, acc.real) - rx_off
        w = _fmod_np(dphi + math.pi, 2.0 * math.pi) - math.pi
        if w == -math.pi:
            w = math.pi
        s = sin_per_rad * w
        snr = min(_paper_snr(own_bins[b, 0], own_peak[b, 0], kb_lo - km - tol, kb_hi - km + tol, k0, gap),
                  _paper_snr(own_bins[b, 1], own_peak[b, 1], kb_lo + km - tol, kb_hi + km + tol, k1, gap))
        crb = 0.0
        for i in range(2):
            crb += 6.0 * N * N / (4.0 * math.pi ** 2 * (eta[b, i] * (R * M)) * (N * N - 1.0))
        var_range = rpb ** 2 / 4.0 * crb
        e_sum = eta[b, 0] + eta[b, 1]
        var_sin = sin_per_rad ** 2 / (M * e_sum)
        snr_post = 10.0 * math.log10(0.5 * e_sum)
        lo_up_max = max(sides[b, 0], sides[b, 1])
        lo_up_min = min(sides[b, 0], sides[b, 1])
        imbalance_db = 10.0 * math.log10(max(lo_up_max, 1e-300) / max(lo_up_min, 1e-300))
        centre = 0.5 * (k0 + k1)
        outside = 1.0 if (centre < kb_lo - 0.5 or centre > kb_hi + 0.5) else 0.0
        out[b, 0] = f_mod_meas
        out[b, 1] = velocity
        out[b, 2] = rng
        out[b, 3] = s
        out[b, 4] = snr
        out[b, 5] = var_range
        out[b, 6] = var_sin
        out[b, 7] = snr_post
        out[b, 8] = tscan[b]
        out[b, 9] = u
        out[b, 10] = imbalance_db
        out[b, 11] = outside


def record_numbers(sp, consts: np.ndarray, kappa_beat_lo: float, kappa_beat_hi: float, tol_bins: float,
                   snr_gap_bins: float, doppler_correction: bool, speed_of_light_m_s: float) -> dict:
    """The numbers of ours' observation records of a batch, compiled: the counterpart of
    :meth:`mifly.core.observations.FrameObserver._ours_numbers` (same names, ``(B,)`` arrays; ``rng_rx (B, R)``),
    from a :class:`~mifly.core.dsp.sideband.SidebandPair` and ``consts (B, 11)`` (:data:`RECORD_CONSTANTS`)."""
    B = sp.kappa.shape[0]
    R = sp.amplitude.shape[2]
    out = np.empty((B, len(RECORD_NUMBERS)))
    out_rx = np.empty((B, R))
    _record_numbers(np.ascontiguousarray(sp.kappa, dtype=float), np.ascontiguousarray(sp.kappa_rx, dtype=float),
                    np.ascontiguousarray(sp.amplitude, dtype=np.complex128), np.ascontiguousarray(sp.eta, dtype=float),
                    np.ascontiguousarray(sp.own_power_bins, dtype=float),
                    np.ascontiguousarray(sp.own_peak_power, dtype=float),
                    np.ascontiguousarray(sp.detection_statistic, dtype=float),
                    np.ascontiguousarray(sp.detection_sides, dtype=float),
                    np.array(consts, dtype=float, order="C"),  # a copy: writeable (numba compiles a read-only
                    # array apart: the single-radar constants come broadcast, read-only)
                    float(kappa_beat_lo), float(kappa_beat_hi), float(tol_bins), float(snr_gap_bins),
                    bool(doppler_correction), float(speed_of_light_m_s), out, out_rx)
    res = {k: out[:, i] for i, k in enumerate(RECORD_NUMBERS)}
    res["outside"] = res["outside"] > 0.5
    res["rng_rx"] = out_rx
    return res


_TABLES: dict = {}


def _tables(N: int, pad: int, trend_order: int):
    """The per-configuration constants of the kernel (FFT tables, trend basis, Hann window, derivative factor),
    computed once per ``(N, pad, trend_order)``."""
    key = (N, pad, trend_order)
    if key not in _TABLES:
        from mifly.core.dsp.spectra import _hann_cached, centred_index
        from mifly.core.dsp.tones import _polynomial_basis_cached

        trend = np.ascontiguousarray(_polynomial_basis_cached(N, trend_order), dtype=np.float64)
        if trend.shape[1] == 0:
            trend = np.zeros((N, 0))
        hann = np.ascontiguousarray(_hann_cached(N), dtype=np.float32)
        g = 2.0 * np.pi / N * centred_index(N)  # the κ-derivative factor j·g of exp(+j 2π κ n_c / N)
        _TABLES[key] = (trend, hann, g) + _fft_tables(N * pad) + _fft_tables(N)
    return _TABLES[key]


def sideband_pair(x: np.ndarray, kappa_mod: np.ndarray, kappa_beat_lo: float, kappa_beat_hi: float, n_rx: int,
                  tol_bins: float, pad: int, max_interferers: int, interferer_min_db: float, exclusion_bins: float,
                  relax_iters: int, newton_steps: int, trend_order: int, interferer_rounds: int,
                  trend_zone_bins: float, max_step_bins: float, scan_steering=None):
    """:func:`mifly.core.dsp.sideband._sideband_pair` compiled (same arguments, same checked inputs: ``x`` finite
    complex ``(B, Q, N)`` DC removed, ``kappa_mod (B,)`` bins; ``scan_steering (N, 2, G)`` or ``(B, N, 2, G)``
    complex64, required here). Returns the same :class:`~mifly.core.dsp.sideband.SidebandPair`; its
    ``amplitude`` is ``(B, 2, R, M)``. Only where :func:`supports` ``(N, pad)``."""
    from mifly.core.dsp.sideband import SidebandPair
    from mifly.core.dsp.spectra import _gamma_ppf, gamma_median_factor

    if not AVAILABLE:
        raise RuntimeError(STATUS)
    if scan_steering is None:
        raise ValueError("scan_steering is required by the compiled estimator")
    x = np.ascontiguousarray(x, dtype=np.complex128)
    B, Q, N = x.shape
    if not supports(N, pad):
        raise ValueError(f"the compiled estimator needs N and N·pad powers of two, got N = {N}, pad = {pad}")
    st = np.asarray(scan_steering)
    if st.ndim == 3:
        steerings = np.ascontiguousarray(st.reshape(1, N, -1), dtype=np.complex64)
        idx = np.zeros(B, np.int64)
    else:
        steerings = np.ascontiguousarray(st.reshape(B, N, -1), dtype=np.complex64)
        idx = np.arange(B, dtype=np.int64)
    km = np.ascontiguousarray(np.broadcast_to(np.asarray(kappa_mod, dtype=float), (B,)))
    K_max = max(0, int(max_interferers))
    rounds = max(1, int(interferer_rounds)) if K_max else 0
    per_round = -(-K_max // rounds) if K_max else 0
    trend, hann, g, revL, twrL, twiL, revN, twrN, twiN = _tables(N, int(pad), int(trend_order))
    R = int(n_rx)
    o = dict(kappa=np.empty((B, 2)), kappa_rx=np.empty((B, 2, R)), amp=np.empty((B, 2, Q), np.complex128),
             eta=np.empty((B, 2)), noise=np.empty(B), own_bins=np.empty((B, 2, N)), own_peak=np.empty((B, 2)),
             nint=np.empty(B, np.int64), mirror=np.empty(B), tscan=np.empty(B), noise_scan=np.empty(B),
             sides=np.empty((B, 2)))
    _frames(x, km, idx, steerings, float(kappa_beat_lo), float(kappa_beat_hi), float(tol_bins), int(pad), R, K_max,
            rounds, per_round, float(interferer_min_db), float(exclusion_bins), int(relax_iters), int(newton_steps),
            trend, float(trend_zone_bins), float(max_step_bins), hann, g, _gamma_ppf(0.1, Q) / Q,
            _gamma_ppf(1.0 - 1e-3, Q) / Q, gamma_median_factor(Q), revL, twrL, twiL, revN, twrN, twiN,
            o["kappa"], o["kappa_rx"], o["amp"], o["eta"], o["noise"], o["own_bins"], o["own_peak"], o["nint"],
            o["mirror"], o["tscan"], o["noise_scan"], o["sides"])
    return SidebandPair(kappa=o["kappa"], kappa_rx=o["kappa_rx"], amplitude=o["amp"].reshape(B, 2, R, Q // R),
                        eta=o["eta"], noise_bin=o["noise"], own_power_bins=o["own_bins"], own_peak_power=o["own_peak"],
                        n_interferers=o["nint"], mirror_ratio_db=o["mirror"], detection_statistic=o["tscan"],
                        detection_noise_bin=o["noise_scan"], detection_sides=o["sides"])


def warm_up() -> float:
    """Compile the kernels (or load them from numba's on-disk cache) by running them once on a small synthetic
    frame; returns the seconds it took (0.0 without numba). Call it before the first live frame."""
    if not AVAILABLE:
        return 0.0
    t0 = time.perf_counter()
    N, Q, pad = 16, 4, 2
    rng = np.random.default_rng(0)
    x = rng.standard_normal((1, Q, N)) + 1j * rng.standard_normal((1, Q, N))
    x -= x.mean(axis=-1, keepdims=True)
    nc = np.arange(N) - 0.5 * (N - 1)
    kap = np.array([[-1.0], [1.0]]) * 3.0 + np.linspace(0.5, 2.0, 7)
    steering = np.exp(-2j * np.pi / N * nc[:, None, None] * kap[None]).astype(np.complex64)
    sp = sideband_pair(x, np.array([3.0]), 0.5, 2.0, 2, 0.5, pad, 4, 3.0, 2.0, 0, 1, 2, 2, 2.0, 0.3, steering)
    record_numbers(sp, np.ones((1, len(RECORD_CONSTANTS))), 0.5, 2.0, 0.5, 1.5, True, 3e8)
    for dtype in CODE_DTYPES:  # the code types a RadarFrame may carry (others are widened to int64)
        prepare_pair(np.zeros((2, 2, 2, N), dtype), np.zeros((2, 2, 2, N), dtype), 1)
        prepare_frames([np.zeros((2, 2, 2, N), dtype)], 1)
    power_spectrum(x[0], N * pad)
    return time.perf_counter() - t0
