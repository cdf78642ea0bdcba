"""Tones on the centred time index: steering vectors and the DTFT, tone columns and their κ-derivatives, the
joint least-squares fit of several tones with one Gauss–Newton step of their frequencies, Newton refinement of
one tone, the polynomial trend basis, and the Cramér–Rao bound on a tone frequency.

Frequencies are in bins ``kappa`` (float, wrapped modulo N); a unit tone at ``kappa`` is
``exp(+j 2π kappa n_c / N)``, ``n_c = n − (N − 1)/2`` (conventions: :mod:`mifly.core.dsp`).
"""
from __future__ import annotations

import functools

import numpy as np

from mifly.core.dsp.kernels import bmm
from mifly.core.dsp.spectra import _hann_cached, centred_index

__all__ = ["dtft", "newton_refine", "polynomial_basis", "frequency_crb_bins2"]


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


def frequency_crb_bins2(eta, n_samples: int) -> np.ndarray:
    """Cramér–Rao bound on a tone frequency, bins², at post-FFT SNR ``eta`` (linear; integrated over blocks).

    ``var(kappa) ≥ 6 N² / (4π² η (N² − 1))`` ≈ 0.152/η (accuracy-limits.md §1.2).
    """
    N = n_samples
    return 6.0 * N * N / (4.0 * np.pi ** 2 * np.asarray(eta, dtype=float) * (N * N - 1.0))
