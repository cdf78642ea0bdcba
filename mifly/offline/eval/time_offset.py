"""The clock offset ``τ`` (``t_poses = t_mocap + τ``) between MiFly's poses and a motion-capture track, coarsely, from
the motion alone (hw_docs/evaluation.md §5): speed (m/s) and rotation-rate magnitude (rad/s) of both tracks on a
uniform grid, their normalized cross-correlation over every lag, the best few peaks as candidates (the joint fit of
:mod:`mifly.offline.eval.align` tells them apart and refines the winner).

Also here, as the coarse search is the first to use them: :class:`MocapInterpolator` (the mocap pose at any
instant, never across a tracking gap), the alignment's refusal thresholds :data:`LIMITS` and its refusal
:class:`AlignmentError`.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["AlignmentError", "MocapInterpolator", "CoarseResult", "coarse_time_offset", "LIMITS",
           "COARSE_GRID_DT_S"]


#: Refusal thresholds and the coarse search's parameters (hw_docs/evaluation.md §5).
LIMITS = {
    "min_pairs": 50,               # fixes with mocap truth needed for any estimate
    "min_duration_s": 3.0,         # poses span needed to estimate the time offset
    "max_sigma_time_s": 0.005,     # σ(τ) above this: too static to time-align
    "max_sigma_rot_deg": 0.5,      # σ of the anchor ↔ mocap rotation (any axis)
    "max_sigma_t_m": 0.01,         # σ of the anchor ↔ mocap translation (any axis)
    "max_sigma_lever_m": 0.005,    # σ of an estimated lever arm (any axis)
    "min_speed_std_m_s": 0.02,     # motion needed by the coarse search (either signal)
    "min_rate_std_deg_s": 0.5,
    "distinct_ratio": 0.5,         # best offset's fit RMS / median RMS elsewhere must be below this
}
#: Step of the uniform grid the coarse search resamples both tracks on, s.
COARSE_GRID_DT_S = 0.02
_SMOOTH_S = 0.15
_POSE_MAX_GAP_S = 0.25


class AlignmentError(ValueError):
    """The flight cannot be aligned (too short, too static, no overlap); the message says why and what to do."""


def _continuous(q: np.ndarray) -> np.ndarray:
    """Flip quaternion signs so consecutive samples are in the same hemisphere (for interpolation)."""
    q = q.copy()
    flip = np.sum(q[1:] * q[:-1], axis=1) < 0
    sign = np.concatenate([[1.0], np.where(np.cumsum(flip) % 2 == 1, -1.0, 1.0)])
    return q * sign[:, None]


class MocapInterpolator:
    """Mocap pose at any instant: linear in position, normalized-linear in quaternion, never across a gap.

    Args:
        t_s: (M,) sample times; position_m: (M, 3); quat_wxyz: (M, 4).
        max_gap_s: two samples further apart than this bracket a gap (a tracking loss): no pose inside it.
    """

    def __init__(self, t_s, position_m, quat_wxyz, max_gap_s: float):
        self.t = np.asarray(t_s, dtype=float)
        self.p = np.asarray(position_m, dtype=float)
        self.q = _continuous(np.asarray(quat_wxyz, dtype=float))
        self.max_gap_s = float(max_gap_s)

    @classmethod
    def of(cls, track, max_gap_s: float | None = None) -> "MocapInterpolator":
        if max_gap_s is None:
            dt = np.median(np.diff(track.t_s)) if len(track) > 1 else 0.01
            max_gap_s = 2.5 * (1.0 / track.frame_rate_hz if track.frame_rate_hz else dt)
        return cls(track.t_s, track.position_m, track.quat_wxyz, max_gap_s)

    def valid(self, t_s, margin_s: float = 0.0) -> np.ndarray:
        """(n,) bool: a pose exists at every instant within ±margin_s of each t."""
        t = np.asarray(t_s, dtype=float)
        ok = (t - margin_s >= self.t[0]) & (t + margin_s <= self.t[-1])
        big = np.nonzero(np.diff(self.t) > self.max_gap_s)[0]
        if big.size:
            # the window [t − m, t + m] meets gap (start, end) iff start < t + m and end > t − m; gaps are disjoint
            # and sorted, so only the last gap starting before t + m can meet it
            starts, ends = self.t[big], self.t[big + 1]
            g = np.searchsorted(starts, t + margin_s, side="left") - 1
            ok &= ~((g >= 0) & (ends[np.clip(g, 0, None)] > t - margin_s))
        return ok

    def __call__(self, t_s) -> tuple[np.ndarray, np.ndarray]:
        """``(position (n, 3), quat_wxyz (n, 4))`` at ``t_s`` (clamped at the ends; check :meth:`valid`)."""
        t = np.asarray(t_s, dtype=float)
        i = np.clip(np.searchsorted(self.t, t, side="right") - 1, 0, len(self.t) - 2)
        f = np.clip((t - self.t[i]) / (self.t[i + 1] - self.t[i]), 0.0, 1.0)[:, None]
        p = self.p[i] * (1 - f) + self.p[i + 1] * f
        q = self.q[i] * (1 - f) + self.q[i + 1] * f
        return p, q / np.linalg.norm(q, axis=1, keepdims=True)


# --- coarse time offset -------------------------------------------------------------------------------------------

def _smooth(x: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian smoothing along axis 0 with zero padding (σ in samples); shape kept."""
    half = int(np.ceil(4 * sigma))
    k = np.exp(-0.5 * (np.arange(-half, half + 1) / sigma) ** 2)
    k /= k.sum()
    if x.ndim == 1:
        return np.convolve(x, k, mode="same") if x.size >= k.size else _smooth(x[:, None], sigma)[:, 0]
    pad = np.zeros((half, x.shape[1]))
    xp = np.concatenate([pad, x, pad])
    out = np.zeros_like(x, dtype=float)
    for j, w in enumerate(k):
        out += w * xp[j:j + x.shape[0]]
    return out


def _correlate(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """``c[k + len(x) − 1] = Σ_i x[i] y[i + k]`` for k = −(len(x) − 1) … len(y) − 1 (FFT)."""
    n = x.size + y.size - 1
    size = 1 << int(np.ceil(np.log2(max(n, 1))))
    c = np.fft.irfft(np.fft.rfft(y, size) * np.conj(np.fft.rfft(x, size)), size)
    return np.concatenate([c[size - (x.size - 1):], c[:y.size]]) if x.size > 1 else c[:y.size]


def _grid_signals(t, p, q, max_gap_s):
    """Speed (m/s) and rotation-rate magnitude (rad/s) on a uniform grid of step COARSE_GRID_DT_S, with validity.

    Positions and quaternions are resampled (not across gaps), Gaussian-smoothed (σ = _SMOOTH_S, normalized
    convolution so gaps do not pull values towards zero) and differentiated centrally.
    """
    g = np.arange(t[0], t[-1], COARSE_GRID_DT_S)
    interp = MocapInterpolator(t, p, q, max_gap_s)
    ok = interp.valid(g)
    pg, qg = interp(g)
    s = _SMOOTH_S / COARSE_GRID_DT_S
    w = _smooth(ok.astype(float), s)
    good = w > 0.9 * _smooth(np.ones_like(w), s)
    good &= ok
    ps = _smooth(pg * ok[:, None], s) / np.maximum(w, 1e-9)[:, None]
    qs = _smooth(qg * ok[:, None], s)
    qs /= np.maximum(np.linalg.norm(qs, axis=1, keepdims=True), 1e-12)
    speed = np.zeros(g.size)
    rate = np.zeros(g.size)
    speed[1:-1] = np.linalg.norm(ps[2:] - ps[:-2], axis=1) / (2 * COARSE_GRID_DT_S)
    dot = np.clip(np.abs(np.sum(qs[2:] * qs[:-2], axis=1)), 0.0, 1.0)
    rate[1:-1] = 2 * np.arccos(dot) / (2 * COARSE_GRID_DT_S)
    valid = np.zeros(g.size, dtype=bool)
    valid[1:-1] = good[2:] & good[:-2] & good[1:-1]
    return g, speed, rate, valid


def _masked_ncc(a, ma, b, mb):
    """Pearson correlation of a[i] with b[i + k] over the samples valid in both, for every lag k.

    Returns ``(k (L,), r (L,), n (L,))`` with k from −(len(a) − 1) to len(b) − 1.
    """
    a = np.where(ma, a, 0.0)
    b = np.where(mb, b, 0.0)
    fa, fb = ma.astype(float), mb.astype(float)

    def c(x, y):  # Σ_i x[i] y[i + k]
        return _correlate(x, y)

    n = np.rint(c(fa, fb))
    sa, sb = c(a, fb), c(fa, b)
    sab, saa, sbb = c(a, b), c(a * a, fb), c(fa, b * b)
    num = n * sab - sa * sb
    den = np.sqrt(np.clip(n * saa - sa ** 2, 0, None) * np.clip(n * sbb - sb ** 2, 0, None))
    r = np.where(den > 1e-12, num / np.maximum(den, 1e-300), 0.0)
    k = np.arange(-(a.size - 1), b.size)
    return k, r, n


@dataclass
class CoarseResult:
    """Candidates of the coarse search, best score first: ``[(tau_s, score)]``; the signals used."""

    candidates: list
    signals: tuple


def coarse_time_offset(t_p, p_p, q_p, t_m, p_m, q_m, max_offset_s: float = 60.0,
                       n_candidates: int = 5) -> CoarseResult:
    """Coarse ``τ`` (``t_poses = t_mocap + τ``) from the motion itself.

    The search covers ``τ = (t_p[0] − t_m[0]) + δ`` for ``|δ| ≤ max_offset_s``: the two recordings were started
    within that long of each other, whatever their clocks' origins (a host's monotonic clock, a take's start).

    Args:
        t_p, p_p, q_p: (N,), (N, 3), (N, 4) the fixes (poses clock, anchor frame).
        t_m, p_m, q_m: (M,), (M, 3), (M, 4) the mocap track (mocap clock, mocap frame).
    Returns:
        the best ``n_candidates`` local maxima of the mean normalized cross-correlation of speed and rotation rate.
    Raises:
        AlignmentError when the poses are too short or too static.
    """
    span = float(t_p[-1] - t_p[0]) if len(t_p) else 0.0
    if span < LIMITS["min_duration_s"]:
        raise AlignmentError(f"flight too short to estimate the time offset ({span:.1f} s of fixes, at least "
                             f"{LIMITS['min_duration_s']:.0f} s needed): give --time-offset")
    gp, sp, rp, vp = _grid_signals(t_p, p_p, q_p, _POSE_MAX_GAP_S)
    mocap_dt = float(np.median(np.diff(t_m)))
    gm, sm, rm, vm = _grid_signals(t_m, p_m, q_m, max(2.5 * mocap_dt, 0.05))
    signals = []
    if vp.sum() > 10 and np.std(sp[vp]) >= LIMITS["min_speed_std_m_s"]:
        signals.append(("speed", sp, sm))
    if vp.sum() > 10 and np.degrees(np.std(rp[vp])) >= LIMITS["min_rate_std_deg_s"]:
        signals.append(("rotation rate", rp, rm))
    if not signals:
        sd = np.std(sp[vp]) if vp.any() else 0.0
        rd = np.degrees(np.std(rp[vp])) if vp.any() else 0.0
        raise AlignmentError(f"flight too static to estimate the time offset (speed varies by {sd:.3f} m/s, "
                             f"rotation rate by {rd:.2f} deg/s): move the drone, or give --time-offset")
    score = None
    n_ok = None
    for _name, a, b in signals:
        k, r, n = _masked_ncc(a, vp, b, vm)
        score = r if score is None else score + r
        n_ok = n
    score = score / len(signals)
    tau = gp[0] - gm[0] - k * COARSE_GRID_DT_S
    start = float(t_p[0] - t_m[0])
    allowed = (np.abs(tau - start) <= max_offset_s) & (n_ok >= max(50, 0.5 * vp.sum()))
    if not allowed.any():
        raise AlignmentError(f"the poses and the motion capture do not overlap for any start difference within "
                             f"±{max_offset_s:g} s (poses {t_p[0]:.1f}…{t_p[-1]:.1f} s, mocap "
                             f"{t_m[0]:.1f}…{t_m[-1]:.1f} s): give --time-offset")
    s = np.where(allowed, score, -np.inf)
    peak = np.zeros(s.size, dtype=bool)
    peak[1:-1] = (s[1:-1] >= s[:-2]) & (s[1:-1] >= s[2:]) & np.isfinite(s[1:-1])
    if np.isfinite(s[0]) and (s.size == 1 or s[0] >= s[1]):
        peak[0] = True
    if s.size > 1 and np.isfinite(s[-1]) and s[-1] >= s[-2]:
        peak[-1] = True
    order = np.nonzero(peak)[0][np.argsort(-s[peak])]
    chosen: list = []
    for i in order:
        if all(abs(tau[i] - c) >= 0.5 for c, _ in chosen):
            chosen.append((float(tau[i]), float(s[i])))
        if len(chosen) >= n_candidates:
            break
    return CoarseResult(candidates=chosen, signals=tuple(name for name, _, _ in signals))
