"""The IMU's noise identified from a still recording by Allan deviation (``mifly calibrate imu``; hw_docs/fusion.md
§3.2). Pure: arrays in, arrays and records out; no file I/O (the readers are :mod:`calibration.imu_still`).

The overlapping Allan deviation of a rate signal ``y`` (gyro rad/s or accelerometer m/s², any unit ``u``) sampled
every ``τ0``: with ``θ`` its running integral (``θ_0 = 0``, ``θ_{k+1} = θ_k + y_k τ0``) and ``τ = m τ0``,

    σ²(τ) = 1 / (2 τ² (n − 2m + 1)) · Σ_k (θ_{k+2m} − 2 θ_{k+m} + θ_k)²,    k = 0 … n − 2m

(IEEE Std 952-1997, Annex C; the "overlapping" estimator uses every start ``k``, not only multiples of ``m``).
Independent noise processes add in σ², each with its own slope in log σ against log τ:

* white rate noise (angle / velocity random walk) of density ``N`` (u/√Hz = u·√s): ``σ² = N² / τ`` — slope −½,
  and the line's value at τ = 1 s is ``N``;
* bias instability (flicker) of coefficient ``B`` (u): ``σ² = (2 ln 2 / π) B²`` near the curve's flat bottom —
  slope 0, ``B = σ_min / 0.664``;
* rate random walk (bias random walk) of density ``K`` (u/s/√Hz = u/√s): ``σ² = K² τ / 3`` — slope +½, and the
  line's value at τ = 3 s is ``K``.

:func:`identify_axis` fits ``σ²(τ) = N²/τ + C + K² τ/3`` (``C ≥ 0`` the flat part) with non-negative least squares
to the reliable part of the curve, so the −½ and +½ lines are the fit's two end terms; the line read at 1 s and at
3 s gives ``N`` and ``K`` (IEEE 952's least-squares route). A slope the recording does not show is not invented:
each term is **resolved** only when it dominates the curve somewhere within the fitted range and is at least three
of its own σ above zero. An unresolved term is replaced by the largest value the data allow: every term is
non-negative, so at every τ ``K² τ/3 ≤ σ²(τ)`` and ``N²/τ ≤ σ²(τ)`` — ``K ≤ √(3/τ) σ(τ)``, ``N ≤ √τ σ(τ)``, taken
at the τ where the bound is tightest with ``σ(τ)`` raised by two of its own σ. The filter told that upper bound
weighs the IMU a little less than it could, but is never over-confident.

Uncertainty: the Allan deviation at τ has relative 1-σ error ``δ ≈ 1 / √(2 (T/τ − 1))`` (``T/τ`` independent
clusters; IEEE 952, conservative for the overlapping estimator), and neighbouring τ share their data. The fit
weighs the points with that error and an approximate correlation between them (:data:`POINT_CORRELATION`); the
σ it returns were checked against repeated simulated recordings (benchmarks/bench_calibrate_imu.py: the z-scores'
standard deviation 0.74–1.18 over 48 axes per number; hw_docs/fusion.md §3.2).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = ["AllanCurve", "AxisNoise", "ImuNoiseResult", "allan_deviation", "identify_axis", "identify_imu_noise",
           "check_samples", "WHITE_NOISE_TAU_S", "BIAS_WALK_TAU_S", "MIN_DURATION_S", "MIN_RATE_HZ",
           "MIN_FIT_CLUSTERS", "FLICKER_FACTOR", "AXES", "SENSORS", "UNITS"]

#: The −½ line is read at this τ (its value there is the white-noise density), s.
WHITE_NOISE_TAU_S = 1.0
#: The +½ line is read at this τ (its value there is the rate random walk), s.
BIAS_WALK_TAU_S = 3.0
#: A still recording shorter than this is refused: the −½ line must be seen well beyond τ = 1 s, s.
MIN_DURATION_S = 60.0
#: A slower stream is refused: the −½ line must be seen well below τ = 1 s, Hz.
MIN_RATE_HZ = 20.0
#: Only points with at least this many independent clusters (T/τ) enter the fit and the bounds (δ ≤ 0.25).
MIN_FIT_CLUSTERS = 9
#: Points below this many sample intervals are left out of the fit (the IMU's own low-pass filter correlates
#: neighbouring samples and pulls the curve below the −½ line there).
MIN_FIT_TAU_SAMPLES = 10
#: σ_min = FLICKER_FACTOR · B for bias instability B (√(2 ln 2 / π)).
FLICKER_FACTOR = math.sqrt(2.0 * math.log(2.0) / math.pi)
#: Correlation of the Allan-variance estimates at τ_i < τ_j taken as (τ_i / τ_j)^POINT_CORRELATION.
POINT_CORRELATION = 1.0
#: A fit whose weighted χ² per degree of freedom exceeds this does not describe the curve (warm-up drift,
#: vibration, a correlated noise the three terms do not hold).
MAX_FIT_CHI2_PER_DOF = 4.0
#: Passes of the fit, each weighing the points by the previous pass's model.
FIT_PASSES = 4
#: The flat (flicker) term is kept only when at least this many of its σ above zero.
FLAT_TERM_SIGNIFICANCE = 2.0
#: Largest allowed sample interval as a multiple of the median one, and the largest share of the recording that
#: may lie in intervals longer than 1.5× the median (dropped samples).
MAX_GAP_INTERVALS = 10.0
MAX_GAP_FRACTION = 0.01

AXES = ("x", "y", "z")
SENSORS = ("gyro", "accel")
#: Units of each sensor's numbers: the sample, the white-noise density N, the bias walk K, the bias instability B.
UNITS = {"gyro": {"sample": "rad/s", "noise_density": "rad/s/√Hz", "bias_walk": "rad/s²/√Hz",
                  "bias_instability": "rad/s"},
         "accel": {"sample": "m/s²", "noise_density": "m/s²/√Hz", "bias_walk": "m/s³/√Hz",
                   "bias_instability": "m/s²"}}


@dataclass(frozen=True, eq=False)
class AllanCurve:
    """An overlapping Allan deviation.

    Attributes:
        tau_s: (M,) averaging times τ = m·τ0, increasing, s.
        adev: (M, C) the Allan deviation of each of the C channels at each τ, in the channels' unit.
        clusters: (M,) independent clusters T/τ at each τ (T: the recording's span).
        rel_sigma: (M,) relative 1-σ error of each point, ``1 / √(2 (T/τ − 1))``.
        sample_interval_s: τ0, the median sample interval, s.
        duration_s: T = n·τ0, the span the curve was computed over, s.
    """

    tau_s: np.ndarray
    adev: np.ndarray
    clusters: np.ndarray
    rel_sigma: np.ndarray
    sample_interval_s: float
    duration_s: float


@dataclass(frozen=True)
class AxisNoise:
    """One axis's noise (units: :data:`UNITS` of its sensor).

    Attributes:
        noise_density: N, the value used (the fitted −½ line at τ = 1 s, or its upper bound when not resolved).
        noise_density_sigma: 1-σ of the fitted N (None when only a bound is known).
        noise_density_resolved: the −½ slope dominates the curve's short end.
        bias_walk: K, the value used (the fitted +½ line at τ = 3 s, or the data's upper bound).
        bias_walk_sigma: 1-σ of the fitted K (None when only a bound is known).
        bias_walk_resolved: the +½ slope dominates the curve's long end; False: ``bias_walk`` is an upper bound.
        bias_walk_fit: the fitted K (0 when the fit found none), for information.
        bias_instability: B = σ_min / 0.664 (information; an upper bound when the curve's minimum is its last point).
        bias_instability_tau_s: τ at the curve's minimum, s.
        bias_instability_resolved: the minimum lies inside the reliable curve, not at its long end.
        fit_chi2_per_dof: the fit's weighted χ² per degree of freedom (≈ 1 or less for a curve the model holds).
        fit_tau_range_s: (τ_lo, τ_hi) the fitted range, s.
    """

    noise_density: float
    noise_density_sigma: float | None
    noise_density_resolved: bool
    bias_walk: float
    bias_walk_sigma: float | None
    bias_walk_resolved: bool
    bias_walk_fit: float
    bias_instability: float
    bias_instability_tau_s: float
    bias_instability_resolved: bool
    fit_chi2_per_dof: float
    fit_tau_range_s: tuple

    @property
    def fit_ok(self) -> bool:
        return bool(self.fit_chi2_per_dof <= MAX_FIT_CHI2_PER_DOF)

    def to_json(self) -> dict:
        return {"noise_density": self.noise_density, "noise_density_sigma": self.noise_density_sigma,
                "noise_density_resolved": self.noise_density_resolved, "bias_walk": self.bias_walk,
                "bias_walk_sigma": self.bias_walk_sigma, "bias_walk_resolved": self.bias_walk_resolved,
                "bias_walk_fit": self.bias_walk_fit, "bias_instability": self.bias_instability,
                "bias_instability_tau_s": self.bias_instability_tau_s,
                "bias_instability_resolved": self.bias_instability_resolved,
                "fit_chi2_per_dof": self.fit_chi2_per_dof, "fit_ok": self.fit_ok,
                "fit_tau_range_s": list(self.fit_tau_range_s)}


@dataclass(frozen=True, eq=False)
class ImuNoiseResult:
    """Both sensors' noise per axis, their Allan curves, and the four numbers the filter takes.

    Attributes:
        axes: {"gyro": {"x": AxisNoise, "y": …, "z": …}, "accel": {…}}.
        curves: {"gyro": AllanCurve (3 channels x, y, z), "accel": AllanCurve}.
        samples: number of samples; duration_s: their span, s; sample_interval_s: the median interval, s.
        notes: plain sentences on what was not resolved and what was used instead (empty when all was).
    """

    axes: dict
    curves: dict
    samples: int
    duration_s: float
    sample_interval_s: float
    notes: list = field(default_factory=list)

    def filter_values(self) -> dict:
        """``{gyro_noise_density, accel_noise_density, gyro_bias_walk, accel_bias_walk}``: the largest axis of
        each (the filter takes one number per sensor for all three axes; a filter told less noise than an axis has
        is over-confident on it, one told more only weighs the radars a little more)."""
        out = {}
        for sensor in SENSORS:
            out[f"{sensor}_noise_density"] = max(a.noise_density for a in self.axes[sensor].values())
        for sensor in SENSORS:
            out[f"{sensor}_bias_walk"] = max(a.bias_walk for a in self.axes[sensor].values())
        return {k: float(out[k]) for k in ("gyro_noise_density", "accel_noise_density", "gyro_bias_walk",
                                           "accel_bias_walk")}

    def to_json(self) -> dict:
        """The result as plain JSON: ``imu_noise`` (the four filter numbers), ``axes`` {sensor: {axis: …}},
        ``units``, ``allan`` {sensor: {tau_s, clusters, x, y, z}}, ``samples``, ``duration_s``,
        ``sample_interval_s``, ``notes``."""
        allan = {}
        for sensor, c in self.curves.items():
            allan[sensor] = {"tau_s": c.tau_s.tolist(), "clusters": c.clusters.tolist(),
                             **{ax: c.adev[:, i].tolist() for i, ax in enumerate(AXES)}}
        return {"imu_noise": self.filter_values(),
                "axes": {s: {ax: a.to_json() for ax, a in d.items()} for s, d in self.axes.items()},
                "units": UNITS, "allan": allan, "samples": self.samples, "duration_s": self.duration_s,
                "sample_interval_s": self.sample_interval_s, "notes": list(self.notes)}


def check_samples(t_s, x, *, t_name: str = "t_s", x_name: str = "x", min_samples: int = 8) -> tuple:
    """``(t, x2d)`` validated: ``t_s`` (N,) finite and strictly increasing, ``x`` (N,) or (N, C) finite, N ≥
    ``min_samples``, no sampling gap longer than :data:`MAX_GAP_INTERVALS` median intervals and at most
    :data:`MAX_GAP_FRACTION` of the span in intervals longer than 1.5 median intervals. Raises ValueError naming
    the parameter (``t_name`` / ``x_name``) and the first offending sample."""
    try:
        t = np.asarray(t_s, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{t_name}: must be numbers") from None
    if t.ndim != 1:
        raise ValueError(f"{t_name}: must be one-dimensional (N,), got shape {t.shape}")
    try:
        a = np.asarray(x, dtype=float)
    except (TypeError, ValueError):
        raise ValueError(f"{x_name}: must be numbers") from None
    if a.ndim == 1:
        a = a[:, None]
    if a.ndim != 2 or a.shape[0] != t.shape[0] or a.shape[1] < 1:
        raise ValueError(f"{x_name}: must have shape (N,) or (N, C) with N = len({t_name}) = {t.shape[0]}, got "
                         f"{np.shape(x)}")
    if t.shape[0] < min_samples:
        raise ValueError(f"{t_name}: too short: {t.shape[0]} samples (at least {min_samples})")
    bad = ~np.isfinite(t)
    if bad.any():
        i = int(np.argmax(bad))
        raise ValueError(f"{t_name}: NaN or infinite at sample {i}")
    bad = ~np.isfinite(a)
    if bad.any():
        i, c = (int(v) for v in np.argwhere(bad)[0])
        raise ValueError(f"{x_name}: NaN or infinite at sample {i}" + (f", channel {c}" if a.shape[1] > 1 else ""))
    dt = np.diff(t)
    if np.any(dt <= 0):
        i = int(np.argmax(dt <= 0)) + 1
        raise ValueError(f"{t_name}: not increasing at sample {i} ({t[i]!r} after {t[i - 1]!r})")
    med = float(np.median(dt))
    worst = int(np.argmax(dt))
    if dt[worst] > MAX_GAP_INTERVALS * med:
        raise ValueError(f"{t_name}: a gap of {dt[worst]:.6g} s after {t[worst]!r} ({dt[worst] / med:.0f} sample "
                         f"intervals of {med:.6g} s): the Allan deviation needs an unbroken recording; cut it at "
                         "the gap")
    late = dt[dt > 1.5 * med].sum()
    if late > MAX_GAP_FRACTION * (t[-1] - t[0]):
        raise ValueError(f"{t_name}: {late / (t[-1] - t[0]) * 100:.1f} % of the recording lies in intervals longer "
                         f"than 1.5 × the median {med:.6g} s (dropped samples; at most "
                         f"{MAX_GAP_FRACTION * 100:g} %)")
    return t, a


def _tau_grid(n: int, points_per_decade: int, min_clusters: int) -> np.ndarray:
    m_max = max(1, n // max(2, min_clusters))
    m = np.unique(np.round(np.logspace(0, math.log10(m_max), max(2, int(math.log10(m_max) * points_per_decade) + 1)
                                       )).astype(np.int64))
    return m[(m >= 1) & (2 * m <= n)]


def allan_deviation(t_s, x, *, points_per_decade: int = 10, min_clusters: int = 3, t_name: str = "t_s",
                    x_name: str = "x") -> AllanCurve:
    """The overlapping Allan deviation of the rate samples ``x`` taken at ``t_s``.

    Args:
        t_s: (N,) sample times, s, strictly increasing (any origin).
        x: (N,) or (N, C) samples in any unit u (rad/s, m/s²); each column is one channel.
        points_per_decade: τ values per decade of τ (log-spaced cluster sizes m = 1, 2, …).
        min_clusters: the longest τ keeps at least this many independent clusters (T/τ ≥ it).
        t_name, x_name: the names the errors give the two inputs.
    Returns:
        :class:`AllanCurve`; ``adev`` in u.

    Slightly irregular stamps (jitter, an occasional dropped sample) are handled by integrating ``x`` over the
    actual intervals (each sample held until the next) and reading the integral on the regular grid of the median
    interval τ0; for regular stamps that is exactly the textbook estimator. Raises ValueError naming the parameter
    (see :func:`check_samples`).
    """
    if isinstance(points_per_decade, bool) or not isinstance(points_per_decade, int) or not 1 <= points_per_decade <= 100:
        raise ValueError(f"points_per_decade: must be an integer within [1, 100], got {points_per_decade!r}")
    if isinstance(min_clusters, bool) or not isinstance(min_clusters, int) or min_clusters < 2:
        raise ValueError(f"min_clusters: must be an integer >= 2, got {min_clusters!r}")
    t, a = check_samples(t_s, x, t_name=t_name, x_name=x_name, min_samples=2 * min_clusters + 1)
    dt = np.diff(t)
    tau0 = float(np.median(dt))
    a = a - a.mean(axis=0)           # a constant changes no Allan variance; it only costs precision in θ
    theta = np.zeros((t.shape[0], a.shape[1]))
    np.cumsum(a[:-1] * dt[:, None], axis=0, out=theta[1:])
    n = int(math.floor((t[-1] - t[0]) / tau0 * (1 + 1e-9)))   # rate samples on the regular grid
    if np.max(np.abs(dt - tau0)) > 1e-9 * tau0:
        grid = t[0] + tau0 * np.arange(n + 1)
        theta = np.column_stack([np.interp(grid, t, theta[:, c]) for c in range(theta.shape[1])])
    else:
        theta = theta[:n + 1]
    ms = _tau_grid(n, points_per_decade, min_clusters)
    adev = np.empty((ms.size, a.shape[1]))
    for i, m in enumerate(ms):
        d = theta[2 * m:] - 2.0 * theta[m:-m] + theta[:-2 * m]
        tau = m * tau0
        adev[i] = np.sqrt(np.einsum("ij,ij->j", d, d) / (2.0 * tau * tau * d.shape[0]))
    clusters = n / ms
    rel = 1.0 / np.sqrt(2.0 * np.maximum(clusters - 1.0, 1.0))
    return AllanCurve(tau_s=ms * tau0, adev=adev, clusters=clusters.astype(float), rel_sigma=rel,
                      sample_interval_s=tau0, duration_s=n * tau0)


def _nnls(A: np.ndarray, b: np.ndarray) -> np.ndarray:
    from scipy.optimize import nnls

    scale = np.linalg.norm(A, axis=0)
    scale[scale == 0] = 1.0
    c, _ = nnls(A / scale, b)
    return c / scale


def _fit(A: np.ndarray, y: np.ndarray, ru: np.ndarray, ratio: np.ndarray) -> tuple:
    """``(coefficients ≥ 0, χ²/dof, covariance)`` of ``y ≈ A c`` (generalized non-negative least squares).

    The Allan-variance estimates have relative error 2δ each and are correlated as ``ratio`` between τ; the
    errors are taken of the model, not of the noisy points (weights from the points would favour the ones that
    came out low and bias the fit down), refined over :data:`FIT_PASSES` passes. The covariance is that of the
    active (non-zero) coefficients, scaled by χ²/dof when above 1; NaN for the others."""
    level = y.copy()
    for _ in range(FIT_PASSES):
        sd = 2.0 * ru * level
        C = ratio * np.outer(sd, sd)
        L = np.linalg.cholesky(C + 1e-12 * np.diag(np.diag(C)))
        Aw = np.linalg.solve(L, A)
        yw = np.linalg.solve(L, y)
        c = _nnls(Aw, yw)
        model = A @ c
        if not np.all(model > 0):
            break
        level = model
    resid = yw - Aw @ c
    active = c > 0
    dof = max(1, len(y) - int(active.sum()))
    chi2 = float(resid @ resid / dof)
    k = A.shape[1]
    cov = np.full((k, k), np.nan)
    if active.any():
        Aa = Aw[:, active]
        idx = np.flatnonzero(active)
        cov[np.ix_(idx, idx)] = np.linalg.pinv(Aa.T @ Aa) * max(1.0, chi2)
    return c, chi2, cov


def identify_axis(tau_s, adev, rel_sigma, clusters, sample_interval_s: float) -> AxisNoise:
    """N, K and B of one channel from its Allan curve (the arrays of :class:`AllanCurve`, ``adev`` (M,)).

    The fit uses the points with τ ≥ :data:`MIN_FIT_TAU_SAMPLES` τ0 and at least :data:`MIN_FIT_CLUSTERS`
    independent clusters. Raises ValueError when fewer than four points remain or the channel is constant."""
    tau = np.asarray(tau_s, dtype=float)
    s = np.asarray(adev, dtype=float)
    rel = np.asarray(rel_sigma, dtype=float)
    ncl = np.asarray(clusters, dtype=float)
    if not (tau.shape == s.shape == rel.shape == ncl.shape) or tau.ndim != 1:
        raise ValueError("tau_s, adev, rel_sigma, clusters: must be one-dimensional arrays of one length")
    if not np.all(np.isfinite(s)) or np.any(s < 0):
        raise ValueError("adev: must be finite and >= 0")
    if np.all(s == 0):
        raise ValueError("adev: the channel is constant (a stuck or disconnected sensor axis)")
    use = (tau >= MIN_FIT_TAU_SAMPLES * sample_interval_s * (1 - 1e-9)) & (ncl >= MIN_FIT_CLUSTERS) & (s > 0)
    if use.sum() < 4:
        raise ValueError(f"too short: {int(use.sum())} Allan points with τ >= {MIN_FIT_TAU_SAMPLES} samples and >= "
                         f"{MIN_FIT_CLUSTERS} clusters (at least 4)")
    tu, su, ru = tau[use], s[use], rel[use]
    y = su ** 2
    A = np.column_stack([1.0 / tu, np.ones_like(tu), tu / 3.0])
    ratio = (np.minimum.outer(tu, tu) / np.maximum.outer(tu, tu)) ** POINT_CORRELATION
    c, chi2, cov = _fit(A, y, ru, ratio)
    if c[1] > 0 and not c[1] >= FLAT_TERM_SIGNIFICANCE * math.sqrt(cov[1, 1]):
        # a flat part the curve does not need trades against the +½ term and pulls K down: left out
        c2, chi2_2, cov2 = _fit(A[:, [0, 2]], y, ru, ratio)
        c = np.array([c2[0], 0.0, c2[1]])
        cov = np.full((3, 3), np.nan)
        cov[np.ix_([0, 2], [0, 2])] = cov2
        chi2 = chi2_2
    n2, c0, k2 = (float(v) for v in c)
    lo, hi = tu[0], tu[-1]
    terms_lo = np.array([n2 / lo, c0, k2 * lo / 3.0])
    terms_hi = np.array([n2 / hi, c0, k2 * hi / 3.0])
    upper = su * (1.0 + 2.0 * ru)          # each point raised by two of its σ

    def sigma_of_root(v2, var2):
        if v2 <= 0 or not np.isfinite(var2):
            return None
        return float(math.sqrt(max(var2, 0.0)) / (2.0 * math.sqrt(v2)))

    n_fit = math.sqrt(max(n2, 0.0))
    n_sig = sigma_of_root(n2, cov[0, 0])
    n_res = bool(n2 > 0 and terms_lo[0] >= terms_lo[1:].sum() and n_sig is not None and n_fit >= 3 * n_sig)
    n_bound = float(np.min(upper * np.sqrt(tu)))
    k_fit = math.sqrt(max(k2, 0.0))
    k_sig = sigma_of_root(k2, cov[2, 2])
    k_res = bool(k2 > 0 and terms_hi[2] >= terms_hi[:2].sum() and k_sig is not None and k_fit >= 3 * k_sig)
    k_bound = float(np.min(upper * np.sqrt(3.0 / tu)))
    # bias instability: the curve's minimum over its reliable part
    rel_ok = ncl >= MIN_FIT_CLUSTERS
    i_min = int(np.argmin(np.where(rel_ok, s, np.inf)))
    last_ok = int(np.flatnonzero(rel_ok)[-1])
    return AxisNoise(
        noise_density=n_fit if n_res else max(n_bound, n_fit),
        noise_density_sigma=n_sig if n_res else None,
        noise_density_resolved=n_res,
        bias_walk=k_fit if k_res else max(k_bound, k_fit),
        bias_walk_sigma=k_sig if k_res else None,
        bias_walk_resolved=k_res,
        bias_walk_fit=k_fit,
        bias_instability=float(s[i_min] / FLICKER_FACTOR),
        bias_instability_tau_s=float(tau[i_min]),
        bias_instability_resolved=bool(i_min < last_ok),
        fit_chi2_per_dof=chi2,
        fit_tau_range_s=(float(lo), float(hi)))


def identify_imu_noise(t_s, gyro_rad_s, accel_m_s2, *, t_name: str = "t_s", gyro_name: str = "gyro_rad_s",
                       accel_name: str = "accel_m_s2", points_per_decade: int = 10) -> ImuNoiseResult:
    """Both sensors' noise from a still recording.

    Args:
        t_s: (N,) sample times, s, strictly increasing, spanning at least :data:`MIN_DURATION_S` at
            :data:`MIN_RATE_HZ` or faster.
        gyro_rad_s: (N, 3) body rates, rad/s; accel_m_s2: (N, 3) specific force, m/s² (gravity and constant
            biases do not matter: the Allan deviation ignores constants).
        t_name, gyro_name, accel_name: the names the errors give the inputs.
    Returns:
        :class:`ImuNoiseResult`. Raises ValueError naming the parameter (non-increasing or non-finite times,
        NaN samples, a gap, too short, too slow, a constant axis).
    """
    t, g = check_samples(t_s, gyro_rad_s, t_name=t_name, x_name=gyro_name)
    _, acc = check_samples(t, accel_m_s2, t_name=t_name, x_name=accel_name)
    for name, arr in ((gyro_name, g), (accel_name, acc)):
        if arr.shape[1] != 3:
            raise ValueError(f"{name}: must have shape (N, 3), got {arr.shape}")
    span = float(t[-1] - t[0])
    if span < MIN_DURATION_S:
        raise ValueError(f"{t_name}: too short: {span:.1f} s of samples (at least {MIN_DURATION_S:g} s; record "
                         "30 min or more still to see the bias walk, hw_docs/fusion.md §3.2)")
    rate = 1.0 / float(np.median(np.diff(t)))
    if rate < MIN_RATE_HZ:
        raise ValueError(f"{t_name}: samples {rate:.3g} Hz apart on the median: too slow (at least "
                         f"{MIN_RATE_HZ:g} Hz, the −½ line must show below τ = 1 s)")
    curves, axes, notes = {}, {}, []
    for sensor, arr, name in (("gyro", g, gyro_name), ("accel", acc, accel_name)):
        const = np.flatnonzero(np.ptp(arr, axis=0) == 0)
        if const.size:
            raise ValueError(f"{name}: axis {AXES[const[0]]} is constant over the whole recording (a stuck or "
                             "disconnected sensor axis)")
        c = allan_deviation(t, arr, points_per_decade=points_per_decade, t_name=t_name, x_name=name)
        curves[sensor] = c
        axes[sensor] = {}
        for i, ax in enumerate(AXES):
            a = identify_axis(c.tau_s, c.adev[:, i], c.rel_sigma, c.clusters, c.sample_interval_s)
            axes[sensor][ax] = a
            u = UNITS[sensor]
            if not a.noise_density_resolved:
                notes.append(f"{sensor} {ax}: the −½ slope (white noise) does not dominate the curve's short end; "
                             f"noise density {a.noise_density:.3g} {u['noise_density']} is the data's upper bound")
            if not a.bias_walk_resolved:
                notes.append(f"{sensor} {ax}: recording too short to see the +½ slope (bias random walk) within "
                             f"its reliable part (to τ = {a.fit_tau_range_s[1]:.3g} s); bias walk "
                             f"{a.bias_walk:.3g} {u['bias_walk']} is the upper bound the curve allows and is used "
                             f"(the fit alone: {a.bias_walk_fit:.3g}); record longer (hw_docs/fusion.md §3.2)")
            if not a.fit_ok:
                notes.append(f"{sensor} {ax}: the three-term model does not describe the curve (χ²/dof "
                             f"{a.fit_chi2_per_dof:.1f} > {MAX_FIT_CHI2_PER_DOF:g}): warm-up drift, vibration or a "
                             "correlated noise; look at --plot")
    return ImuNoiseResult(axes=axes, curves=curves, samples=int(t.shape[0]), duration_s=span,
                          sample_interval_s=float(np.median(np.diff(t))), notes=notes)
