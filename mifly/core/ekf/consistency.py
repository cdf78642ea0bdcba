"""Is the filter's covariance to be trusted? The consistency monitor (hw_docs/fusion.md §9).

**NIS over a sliding window.** For a filter whose model is right, each radar update's normalised innovation squared
``q = yᵀ S⁻¹ y`` (``y`` the innovation, ``S`` its predicted covariance) is chi-square with as many degrees of freedom
``m`` as rows, and the innovations of successive updates are independent (the innovation sequence of a consistent
filter is white). So over a window of the last ``n`` updates the sum ``Σ q`` is chi-square with ``D = Σ m`` degrees
of freedom, and the **mean NIS per degree of freedom** ``q̄ = Σ q / D`` lies, with probability ``p``, within

    [χ²_D⁻¹((1 − p)/2) / D,  χ²_D⁻¹((1 + p)/2) / D]        (about 1 ± 2.58 √(2/D) for p = 0.99)

Above the upper bound the innovations are larger than the filter predicts: its covariance is too small —
**overconfident**, not to be trusted (a consumer falls back to single-shot fixes). Below the lower bound they are
smaller: **underconfident**, a covariance larger than the errors — conservative, still safe to send. Within:
**consistent**. With fewer than ``min_samples`` updates in the window: **unknown**.

Rejected (gated-out) updates are in the window too, each counted at its gate value (``min(q, gate)``): it is known
to exceed the gate, and the clip keeps one wild outlier (a measurement error, not a covariance error) from
condemning a whole window, while a run of rejections still does. Under the model the clip changes nothing
measurable (a gate at probability 0.9999 is crossed once in 10⁴ updates).

**Innovation bias over the same window.** The NIS is blind to a state covariance that is too small wherever the
measurement noise dominates the innovation (``H P Hᵀ ≪ R``: on the simulator's nominal flights the state's part
of a range row's ``S`` is ≈ 5 %, 1.7 mm σ along the line of sight under a 7 mm range σ, so a covariance 4× too small
adds 15 % to it — less than the margin the measurement variances carry). Such a filter does not correct errors it believes it does not have, so they persist and its innovations
stop being white: successive ones share a sign. The test: each accepted update's innovation whitened,
``w = L⁻¹ y`` with ``S = L Lᵀ`` (Cholesky; the rows in a fixed order, so component ``j`` of radar ``c`` is one
channel: range, then angle given range, then Doppler given both), is ``N(0, I)`` and white under the model, so per
channel the window's ``n_c`` components sum to ``N(0, n_c)`` and

    T = Σ_c (Σ_k w_c,k)² / n_c  ~  χ²(C)      (C channels with samples in the window)

Above its ``(1 + p)/2`` quantile the innovations carry a persistent error the covariance does not admit — an
understated process noise (an IMU noisier than configured), an uncalibrated bias (range, lever arm, time offset) —
and the verdict is **overconfident** too. Rejected updates do not enter ``T`` (their NIS does).

**NEES where the truth is known** (offline evaluation): ``ε = eᵀ P⁻¹ e`` of the estimation error ``e`` is chi-square
with ``dim e`` degrees of freedom. Unlike innovations, the errors of one run are correlated in time (the error is a
slowly varying process), so their mean's bounds take the *effective* number of independent samples: Monte Carlo runs,
or one run's length over the error's integrated autocorrelation time (:func:`effective_sample_count`).

Everything here is pure (numpy/scipy); shapes and units in each docstring.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from mifly.core.dsp.spectra import chi2_ppf
from mifly.core.validate import as_finite_array, check_range

__all__ = ["CONSISTENCY_STATES", "CONSISTENT", "OVERCONFIDENT", "UNDERCONFIDENT", "UNKNOWN", "ConsistencyVerdict",
           "ConsistencyMonitor", "mean_chi2_bounds", "consistency_verdict", "nees", "effective_sample_count",
           "nees_verdict"]

#: The monitor's states; their index is the code stored per row in a filter track (``FilterTrack.consistency``).
CONSISTENCY_STATES = ("consistent", "overconfident", "underconfident", "unknown")
CONSISTENT, OVERCONFIDENT, UNDERCONFIDENT, UNKNOWN = range(4)


def _check_probability(probability) -> float:
    check_range(probability, "probability", 0.0, 1.0, lo_open=True, hi_open=True)
    return float(probability)


def mean_chi2_bounds(dof_total: float, probability: float) -> tuple[float, float]:
    """Two-sided ``probability`` interval of ``X / D`` for ``X ~ χ²(D)``, ``D = dof_total`` (> 0, may be
    fractional: an effective count): ``(χ²_D⁻¹((1 − p)/2) / D, χ²_D⁻¹((1 + p)/2) / D)``, dimensionless."""
    check_range(dof_total, "dof_total", 0.0, 1e9, lo_open=True)
    p = _check_probability(probability)
    d = float(dof_total)
    return float(chi2_ppf(0.5 * (1.0 - p), d) / d), float(chi2_ppf(0.5 * (1.0 + p), d) / d)


@dataclass(frozen=True)
class ConsistencyVerdict:
    """One verdict of the monitor.

    Attributes:
        state: one of :data:`CONSISTENCY_STATES`.
        statistic: "NIS" (radar innovations) or "NEES" (errors against the truth).
        mean_per_dof: the window's ``Σ q / D`` (1 when consistent; NaN with no samples).
        dof: ``D``, the window's total degrees of freedom (effective for NEES; may be fractional).
        samples: updates (NIS) or samples (NEES) in the window.
        rejected: gated-out updates among them (NIS; 0 for NEES).
        lower, upper: the bounds of ``mean_per_dof`` at ``probability`` (NaN while unknown).
        probability: the two-sided probability of the bounds.
        min_samples: the fewest samples a verdict other than "unknown" needs.
        bias_statistic: the window's innovation-bias statistic ``T`` (NIS only; NaN when not computed).
        bias_dof: its channels ``C``; bias_bound: its ``(1 + p)/2`` chi-square quantile (NaN when not computed).
    """

    state: str
    statistic: str
    mean_per_dof: float
    dof: float
    samples: int
    rejected: int
    lower: float
    upper: float
    probability: float
    min_samples: int = 1
    bias_statistic: float = float("nan")
    bias_dof: int = 0
    bias_bound: float = float("nan")

    @property
    def code(self) -> int:
        """Index of ``state`` in :data:`CONSISTENCY_STATES`."""
        return CONSISTENCY_STATES.index(self.state)

    @property
    def trusted(self) -> bool:
        """False when overconfident: the covariance is smaller than the errors it describes (fall back to
        single-shot fixes); an underconfident covariance is conservative and stays usable; unknown is trusted as the
        filter's own covariance is until evidence says otherwise."""
        return self.state != "overconfident"

    @property
    def reason(self) -> str:
        """The verdict in words."""
        what = "radar updates" if self.statistic == "NIS" else "samples"
        dof = f"{self.dof:.0f}" if float(self.dof).is_integer() else f"{self.dof:.1f} effective"
        gated = f", {self.rejected} of them gated out" if self.rejected else ""
        if self.state == "unknown":
            return (f"unknown: {self.samples} {what} in the window, a verdict needs {self.min_samples}")
        head = (f"mean {self.statistic} {self.mean_per_dof:.2f} per degree of freedom over the last {self.samples} "
                f"{what} ({dof} dof{gated})")
        pct = f"{100 * self.probability:g} %"
        biased = self.bias_statistic > self.bias_bound  # False when NaN
        bias = (f"innovation bias {self.bias_statistic:.1f} over {self.bias_dof} channels "
                f"({'above' if biased else 'within'} {self.bias_bound:.1f}, its {100 * (1 + self.probability) / 2:g} % "
                "chi-square bound)") if math.isfinite(self.bias_statistic) else ""
        if self.state == "overconfident":
            if self.mean_per_dof > self.upper:
                why = f"{head} is above {self.upper:.2f}, the {pct} chi-square bound" + (f", and {bias}" if biased
                                                                                          else "")
            else:
                why = (f"{bias}: the innovations keep a persistent error ({head}, within or below its bounds "
                       f"[{self.lower:.2f}, {self.upper:.2f}])")
            return (f"overconfident: {why} — the errors are larger than the covariance says: do not trust it (fall "
                    "back to single-shot fixes)")
        if self.state == "underconfident":
            return (f"underconfident: {head} is below {self.lower:.2f}, the {pct} chi-square bound — the covariance "
                    "is larger than the errors (conservative)")
        return (f"consistent: {head} is within [{self.lower:.2f}, {self.upper:.2f}] ({pct} chi-square bounds)"
                + (f"; {bias}" if bias else ""))


def _verdict(total: float, dof: float, samples: int, rejected: int, probability: float, min_samples: int,
             statistic: str, bounds=None, bias=(float("nan"), 0, float("nan"))) -> ConsistencyVerdict:
    mean = total / dof if dof > 0 else float("nan")
    if samples < min_samples or dof <= 0:
        return ConsistencyVerdict("unknown", statistic, mean, dof, samples, rejected, float("nan"), float("nan"),
                                  probability, min_samples, *bias)
    lo, hi = bounds if bounds is not None else mean_chi2_bounds(dof, probability)
    biased = bias[0] > bias[2]  # False when not computed (NaN)
    state = "overconfident" if mean > hi or biased else "underconfident" if mean < lo else "consistent"
    return ConsistencyVerdict(state, statistic, mean, dof, samples, rejected, lo, hi, probability, min_samples, *bias)


def consistency_verdict(values, dofs, probability: float = 0.99, *, statistic: str = "NIS",
                        min_samples: int = 1, effective_dof: float | None = None) -> ConsistencyVerdict:
    """The verdict on a set of **independent** chi-square samples.

    Args:
        values: (n,) NIS or NEES values, each ≥ 0.
        dofs: (n,) their degrees of freedom (positive integers), or one integer for all.
        probability: two-sided probability of the bounds.
        statistic: "NIS" or "NEES" (for the words).
        min_samples: fewer samples give "unknown".
        effective_dof: the total degrees of freedom the bounds use when the samples are not independent (e.g.
            ``dim × effective_sample_count``), default ``Σ dofs``.
    """
    q = as_finite_array(values, "values", shape=(None,))
    if np.any(q < 0):
        raise ValueError("values must be ≥ 0 (NIS/NEES are quadratic forms)")
    d = np.broadcast_to(np.asarray(dofs), q.shape) if np.ndim(dofs) == 0 else np.asarray(dofs)
    if d.shape != q.shape or not np.issubdtype(d.dtype, np.integer) or np.any(d < 1):
        raise ValueError(f"dofs must be positive integers, one per value ({q.shape[0]}), got {np.asarray(dofs)!r}")
    if statistic not in ("NIS", "NEES"):
        raise ValueError(f"statistic must be 'NIS' or 'NEES', got {statistic!r}")
    if isinstance(min_samples, bool) or not isinstance(min_samples, (int, np.integer)) or min_samples < 1:
        raise ValueError(f"min_samples must be a positive integer, got {min_samples!r}")
    p = _check_probability(probability)
    total_dof = float(d.sum())
    if effective_dof is not None:
        check_range(effective_dof, "effective_dof", 0.0, total_dof, lo_open=True)
    dof_bounds = total_dof if effective_dof is None else float(effective_dof)
    mean = float(q.sum()) / total_dof if total_dof > 0 else float("nan")
    if q.shape[0] < min_samples:
        return _verdict(float(q.sum()), total_dof, q.shape[0], 0, p, int(min_samples), statistic)
    # the mean is over the actual dof; the bounds' width is that of the effective dof
    return _verdict(mean * dof_bounds, dof_bounds, q.shape[0], 0, p, int(min_samples), statistic)


class ConsistencyMonitor:
    """Windowed NIS and innovation bias of a filter's radar updates (module docstring).

    Args:
        window: the last this many updates (accepted and rejected) are judged together.
        probability: two-sided probability of the chi-square bounds.
        min_samples: a verdict needs at least this many updates in the window (before: "unknown").

    Use: :meth:`add` each radar update's NIS (computed before the update, with the covariance the filter had) and
    its whitened innovation, read :attr:`verdict`; :meth:`reset` when the filter forgets everything.
    """

    def __init__(self, window: int = 100, probability: float = 0.99, min_samples: int = 20):
        for name, v, lo in (("window", window, 1), ("min_samples", min_samples, 1)):
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
                raise ValueError(f"{name} must be a positive integer, got {v!r}")
        if min_samples > window:
            raise ValueError(f"min_samples ({min_samples}) must not exceed window ({window})")
        self.window = int(window)
        self.probability = _check_probability(probability)
        self.min_samples = int(min_samples)
        self._bounds: dict[int, tuple[float, float]] = {}
        self._bias_bounds: dict[int, float] = {}
        self.reset()

    def reset(self) -> None:
        """Empty the window."""
        self._q: deque = deque()
        self._sum = 0.0
        self._dof = 0
        self._rejected = 0
        self._wsum: dict = {}  # (channel, component) → [Σ w, count] over the window's accepted updates
        self.verdict = _verdict(0.0, 0, 0, 0, self.probability, self.min_samples, "NIS")

    def add(self, nis: float, dof: int, accepted: bool = True, gate: float | None = None, *, whitened=None,
            channel: str = "") -> ConsistencyVerdict:
        """Take one radar update and return the new verdict.

        Args:
            nis: its normalised innovation squared (≥ 0, finite).
            dof: its rows (positive integer).
            accepted: False for an update the gate rejected.
            gate: the gate it was tested against (same units as ``nis``); ``nis`` is counted as ``min(nis, gate)``.
            whitened: (m,) its whitened innovation ``L⁻¹ y`` (rows in a fixed order, m ≤ dof), or None: it enters the
                innovation-bias test (accepted updates only).
            channel: which measurement source it came from (e.g. the radar's name): component ``j`` of each
                channel is one channel of the bias test.
        """
        if isinstance(nis, bool) or not isinstance(nis, (int, float, np.floating)) or not math.isfinite(nis) \
                or nis < 0:
            raise ValueError(f"nis must be a finite number ≥ 0, got {nis!r}")
        if isinstance(dof, bool) or not isinstance(dof, (int, np.integer)) or dof < 1:
            raise ValueError(f"dof must be a positive integer, got {dof!r}")
        if not isinstance(accepted, (bool, np.bool_)):
            raise ValueError(f"accepted must be a bool, got {accepted!r}")
        q = float(nis)
        if gate is not None:
            check_range(gate, "gate", 0.0, None, lo_open=True)
            q = min(q, float(gate))
        w = None
        if whitened is not None:
            w = as_finite_array(whitened, "whitened", shape=(None,))
            if w.shape[0] > dof:
                raise ValueError(f"whitened must have at most dof ({dof}) components, got {w.shape[0]}")
            if not isinstance(channel, str):
                raise ValueError(f"channel must be a string, got {channel!r}")
            w = tuple(float(x) for x in w) if accepted else None
        item = (q, int(dof), not bool(accepted), channel, w)
        self._q.append(item)
        self._account(item, +1)
        if len(self._q) > self.window:
            self._account(self._q.popleft(), -1)
        b = self._bounds.get(self._dof)
        if b is None and len(self._q) >= self.min_samples:
            b = self._bounds[self._dof] = mean_chi2_bounds(self._dof, self.probability)
        total = max(self._sum, 0.0)  # running sums: no negative rounding residue
        self.verdict = _verdict(total, self._dof, len(self._q), self._rejected, self.probability, self.min_samples,
                                "NIS", b, self._bias())
        return self.verdict

    def _account(self, item, sign: int) -> None:
        q, dof, rejected, channel, w = item
        self._sum += sign * q
        self._dof += sign * dof
        self._rejected += sign * rejected
        for j, x in enumerate(w or ()):
            acc = self._wsum.setdefault((channel, j), [0.0, 0])
            acc[0] += sign * x
            acc[1] += sign
            if acc[1] == 0:
                del self._wsum[(channel, j)]

    def _bias(self) -> tuple:
        """``(T, C, bound)`` of the innovation-bias test over the window (NaN, 0, NaN without samples)."""
        if not self._wsum:
            return float("nan"), 0, float("nan")
        t = sum(s * s / n for s, n in self._wsum.values())
        c = len(self._wsum)
        bound = self._bias_bounds.get(c)
        if bound is None:
            bound = self._bias_bounds[c] = float(chi2_ppf(0.5 * (1.0 + self.probability), c))
        return float(t), c, bound

    def __len__(self) -> int:
        return len(self._q)


def nees(errors, covariances) -> np.ndarray:
    """Normalised estimation error squared ``eᵀ P⁻¹ e`` per sample.

    Args:
        errors: (n, d) estimate − truth (any unit, the covariances' square root's).
        covariances: (n, d, d) symmetric positive definite.
    Returns:
        (n,) NEES, each chi-square with ``d`` degrees of freedom when the covariance is right.
    """
    e = as_finite_array(errors, "errors", shape=(None, None))
    P = as_finite_array(covariances, "covariances", shape=(e.shape[0], e.shape[1], e.shape[1]))
    try:
        L = np.linalg.cholesky(P)
    except np.linalg.LinAlgError:
        raise ValueError("covariances must be positive definite") from None
    z = np.linalg.solve(L, e[..., None])[..., 0]
    return np.einsum("ni,ni->n", z, z)


def effective_sample_count(x) -> float:
    """The number of independent samples a correlated series ``x`` (n,) is worth: ``n / τ`` with the integrated
    autocorrelation time ``τ = 1 + 2 Σ_k ρ_k``, summed over lags while the autocorrelation of successive lag pairs
    stays positive (Geyer's initial positive sequence); between 1 and n."""
    v = as_finite_array(x, "x", shape=(None,))
    n = v.shape[0]
    if n < 2:
        raise ValueError(f"x must hold at least 2 samples, got {n}")
    d = v - v.mean()
    var = float(d @ d)
    if var <= 0:
        return float(n)
    m = 1 << int(math.ceil(math.log2(2 * n)))
    f = np.fft.rfft(d, m)
    rho = np.fft.irfft(f * np.conj(f), m)[:n] / var
    tau = -1.0  # 1 + 2 Σ_{k≥1} ρ_k = −1 + 2 Σ_{pairs} (ρ_2j + ρ_2j+1)
    for j in range(0, n - 1, 2):
        pair = rho[j] + rho[j + 1]
        if pair <= 0:
            break
        tau += 2.0 * pair
    tau = max(tau, 1.0)
    return float(min(max(n / tau, 1.0), n))


def nees_verdict(errors, covariances, probability: float = 0.99, *, effective_samples: float | None = None,
                 min_samples: int = 1) -> ConsistencyVerdict:
    """The NEES verdict over samples of one run or of Monte Carlo runs.

    Args:
        errors: (n, d) estimate − truth; covariances: (n, d, d) (as :func:`nees`).
        probability: two-sided probability of the bounds.
        effective_samples: how many independent samples the ``n`` are worth (``n`` for independent Monte Carlo runs
            at one instant); default :func:`effective_sample_count` of the NEES series (one run, in time order).
        min_samples: fewer samples give "unknown".
    """
    q = nees(errors, covariances)
    d = int(np.shape(errors)[1])
    if effective_samples is None:
        n_eff = effective_sample_count(q) if q.shape[0] >= 2 else float(q.shape[0])
    else:
        n_eff = float(check_range(effective_samples, "effective_samples", 0.0, float(q.shape[0]), lo_open=True))
    return consistency_verdict(q, d, probability, statistic="NEES", min_samples=min_samples,
                               effective_dof=d * float(n_eff))
