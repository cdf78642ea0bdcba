"""The estimator: the anchor's sideband pair with interferer subtraction (RELAX-style), and what follows from the
pair's amplitudes (RX phase difference, Doppler).

:func:`find_sideband_pair` takes a DC-removed batch ``(B, Q, N)`` (blocks RX-major) and returns a
:class:`SidebandPair` (frequencies in bins, amplitudes in ADC codes, SNRs linear). Its detection statistic comes
from :func:`mifly.core.detection.scan_statistic` (the only arrow from here to detection; detection itself needs
only :mod:`mifly.core.dsp.spectra`).
"""
from __future__ import annotations

import inspect
from dataclasses import dataclass

import numpy as np

from mifly.core.dsp.kernels import _with_single_thread_blas, bmm
from mifly.core.dsp.spectra import (_complex_blocks, _gamma_ppf, _hann_windowed, _padded_power_spectrum,
                                    _quantile_last_axis, block_power_sum, gamma_median_factor, noise_floor)
from mifly.core.dsp.tones import _joint_fit, _polynomial_basis_as, _polynomial_basis_cached, _tone_exp
from mifly.core.validate import check_range

__all__ = ["phase_difference", "doppler_hz_from_sidebands", "SidebandPair", "find_sideband_pair", "SEARCH_DEFAULTS"]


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
    (:func:`single_thread_blas`).

    The steps, in order: :func:`_detrended_spectra`, :func:`_detect_pair` (steps 1–2), :func:`_clean_rounds`
    (steps 3–4, on a :class:`_FitState`), the remaining relaxation passes and the final fit, then
    :func:`_pair_outputs`."""
    B, Q, N = x.shape
    trend, x_single, x_win_padded, x_win, S = _detrended_spectra(x, trend_order, pad)
    kappa0, mirror_ratio_db = _detect_pair(S, kappa_mod, kappa_beat_lo, kappa_beat_hi, tol_bins, pad, N)

    K_max = K = max(0, int(max_interferers))
    rounds = max(1, int(interferer_rounds)) if K else 0
    per_round = -(-K // rounds) if K else 0
    K = per_round * rounds  # slots; the ones past max_interferers are never filled
    st = _FitState(x_single=x_single, x_win=x_win, trend=trend, n_rx=n_rx, max_step_bins=max_step_bins,
                   newton_steps=newton_steps, kappa0=kappa0, kappa=kappa0.copy(), kappa_int=np.zeros((B, K)),
                   kappa_detected=np.zeros((B, K)), valid=np.zeros((B, K), dtype=bool),
                   wresid=np.zeros_like(x_win_padded))  # (B, Q, L), the padding stays zero
    used = _clean_rounds(st, S, pad, K_max, rounds, per_round, interferer_min_db, exclusion_bins, trend_zone_bins)
    everything = slice(None)
    # without interferer slots there are no CLEAN rounds: the two passes every frame gets otherwise
    for _ in range(relax_iters + (0 if K else 2)):
        st.relax_pass(everything, used)
    # the final fit: amplitudes and residual at the final frequencies, and each sideband's RELAX step on each RX
    # alone from the same products (the RX ranges' consistency check); the joint step is not taken
    A, amp, resid, _, dk_rx = st.fit(everything, np.concatenate([st.kappa, st.kappa_int[:, :used]], axis=1),
                                     final=True)
    return _pair_outputs(st, A, amp, resid, dk_rx, mirror_ratio_db, scan_steering)


def _detrended_spectra(x: np.ndarray, trend_order: int, pad: int):
    """The data with the polynomial trend removed, in single precision, and its Hann spectrum.

    Returns ``trend (N, T)`` (the orthonormal basis, read-only), ``x_single (B, Q, N)`` complex64 detrended,
    ``x_win_padded (B, Q, L)`` its Hann-windowed copy zero-padded to ``L = N·pad``, ``x_win (B, Q, N)`` the
    windowed part of it (a view) and ``S (B, L)``: :func:`hann_power_spectrum` of the detrended data."""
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
    return trend, x_single, x_win_padded, x_win, S


def _detect_pair(S: np.ndarray, kappa_mod: np.ndarray, kappa_beat_lo: float, kappa_beat_hi: float,
                 tol_bins: float, pad: int, n_samples: int):
    """Steps (1) and (2) of :func:`find_sideband_pair` on the Hann spectrum ``S (B, L)``: the joint detection
    of both sidebands over the beat window, then each sideband's own peak near its predicted place.

    Returns ``kappa0 (B, 2)`` (lower, upper; bins, unwrapped: may exceed N/2) and ``mirror_ratio_db (B,)``."""
    B, L = S.shape
    N = n_samples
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
    return kappa0, mirror_ratio_db


@dataclass
class _FitState:
    """What the CLEAN rounds and the relaxation passes carry for a batch of B frames with K interferer slots
    (updated in place, row by row: a frame's numbers do not depend on the other frames).

    Attributes:
        x_single: (B, Q, N) complex64 detrended data; x_win: (B, Q, N) complex64, the same Hann-windowed.
        trend: (N, T) the trend basis. n_rx, max_step_bins, newton_steps: as in :func:`find_sideband_pair`.
        kappa0: (B, 2) the sidebands as detected; kappa: (B, 2) as refined so far, bins.
        kappa_int: (B, K) interferer frequencies, bins; kappa_detected: (B, K) where each was detected.
        valid: (B, K) which slots hold a modelled interferer.
        wresid: (B, Q, L) complex64 Hann-windowed residual of the last pass, zero-padded (the padding stays 0).
    """

    x_single: np.ndarray
    x_win: np.ndarray
    trend: np.ndarray
    n_rx: int
    max_step_bins: float
    newton_steps: int
    kappa0: np.ndarray
    kappa: np.ndarray
    kappa_int: np.ndarray
    kappa_detected: np.ndarray
    valid: np.ndarray
    wresid: np.ndarray

    def fit(self, rows_b, kappa_all, final: bool = False):
        """:func:`_joint_fit` on frames ``rows_b`` with the sidebands and interferers ``kappa_all (b, 2 + nk)``:
        the windowed residual for a CLEAN round, or (``final``) the per-RX steps of the final fit."""
        nk = kappa_all.shape[1] - 2  # interferer slots in use (the later rounds' slots are still empty)
        col_mask = np.ones(kappa_all.shape)
        col_mask[:, 2:] = self.valid[rows_b, :nk]
        if final:
            return _joint_fit(self.x_single[rows_b], kappa_all, col_mask, self.trend, self.max_step_bins,
                              groups=self.n_rx)
        return _joint_fit(self.x_single[rows_b], kappa_all, col_mask, self.trend, self.max_step_bins,
                          self.x_win[rows_b])

    def relax_pass(self, rows_b, nk):
        """One relaxation pass on frames ``rows_b`` with the first ``nk`` interferer slots (the others are empty:
        an empty slot is a zero column, decoupled from the rest, so leaving it out changes nothing): joint fit,
        then ``newton_steps`` joint Gauss–Newton steps of every tone's frequency; updates kappa, kappa_int,
        valid and wresid there."""
        N = self.x_single.shape[-1]
        T = self.trend.shape[1]
        k_all = np.concatenate([self.kappa[rows_b], self.kappa_int[rows_b, :nk]], axis=1)
        for i in range(self.newton_steps):
            _, _, res, dk, _ = self.fit(rows_b, k_all)
            if i == 0:
                # the windowed residual at the pass's starting frequencies, for the next round
                self.wresid[rows_b, :, :N] = res
            k_all = k_all + dk
        kap, ki = k_all[:, :2], k_all[:, 2:]
        # the ML peak is within a fraction of a bin of the Hann detection; never let a bad fit walk away
        k0 = self.kappa0[rows_b]
        self.kappa[rows_b] = np.minimum(np.maximum(kap, k0 - 0.5), k0 + 0.5)
        if nk:
            # an interferer that wanders off its detection or into the trend zone is collinear with other
            # columns: drop it rather than let an ill-conditioned fit leak into the sidebands
            drift = np.abs(ki - self.kappa_detected[rows_b, :nk]) > 0.75
            into_trend = (T > 0) & (_circ_dist(ki, 0.0, N) < 0.5)
            v = self.valid[rows_b, :nk] & ~(drift | into_trend)
            self.valid[rows_b, :nk] = v
            self.kappa_int[rows_b, :nk] = np.where(v, ki, self.kappa_int[rows_b, :nk])


def _clean_rounds(st: _FitState, S: np.ndarray, pad: int, K_max: int, rounds: int, per_round: int,
                  interferer_min_db: float, exclusion_bins: float, trend_zone_bins: float) -> int:
    """Steps (3)+(4) of :func:`find_sideband_pair`: interferers found in up to ``rounds`` rounds of ``per_round``
    picks on the residual (CLEAN), every round followed by a relaxation pass on ``st``; at most ``K_max``
    modelled at a time. ``S (B, L)`` is the detrended data's Hann spectrum. Returns the interferer slots in use.

    The Hann main lobe (±2 bins) cannot split tones closer than that; once the strong one is modelled, the weaker
    neighbour shows in the residual of the next round."""
    B, Q, N = st.x_single.shape
    L = S.shape[-1]
    T = st.trend.shape[1]
    kappa_int, valid = st.kappa_int, st.valid
    floor = noise_floor(S, Q)[:, None]
    # a tone is modelled if it is both interferer_min_db above the floor and significant for Q-block averaging
    significant = _gamma_ppf(1.0 - 1e-3, Q) / Q
    threshold = floor * max(10.0 ** (interferer_min_db / 10.0), significant)
    grid_k = np.arange(L) / pad
    far_sb = (_circ_dist(grid_k[None, :, None], st.kappa0[:, None, :], N) > exclusion_bins).all(axis=-1)  # (B, L)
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
        Sr = S if r == 0 else _padded_power_spectrum(st.wresid[rows])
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
        st.kappa_detected[rows, sl] = ki
        if r:
            active[fb] = found.any(axis=1)
            fb = fb[active[fb]]
            if not len(fb):
                break  # nothing left above the threshold in any frame
            rows = slice(None) if len(fb) == B else fb
        used = (r + 1) * per_round
        st.relax_pass(rows, used)
        # the next round looks for weaker tones in this pass's residual (frequencies one step stale)
    return used


def _pair_outputs(st: _FitState, A: np.ndarray, amp: np.ndarray, resid: np.ndarray, dk_rx: np.ndarray,
                  mirror_ratio_db: np.ndarray, scan_steering) -> SidebandPair:
    """The :class:`SidebandPair` from the final fit (``A (B, N, C)`` columns, ``amp (B, C, Q)`` amplitudes,
    ``resid (B, Q, N)`` residual, ``dk_rx (B, 2, R)`` per-RX steps): noise, SNRs, the detection statistic and
    each sideband's own spectrum."""
    B, Q, N = resid.shape
    T = st.trend.shape[1]
    kappa, valid, n_rx = st.kappa, st.valid, st.n_rx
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
