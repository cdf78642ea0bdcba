"""Lining up MiFly's poses with a motion-capture trajectory: clock offset and rigid transforms.

Model (hw_docs/evaluation.md §5). For a fix at ``t`` (poses clock) with position ``p^a`` and attitude ``R_df^a``,
and the mocap rigid body interpolated at ``t − τ`` (``t_poses = t_mocap + τ``) with pivot ``p_rb^m`` and
orientation ``R_rb^m``::

    R_a^m p^a + t_a^m   =  p_rb^m + R_rb^m l^rb          (position: the drone's reference point, mocap frame)
    R_a^m R_df^a        =  R_rb^m R_df^rb                (attitude: body → mocap)

Unknowns: ``τ``; the anchor's pose in the mocap frame ``(R_a^m, t_a^m)``; the body ↔ rigid-body offset: rotation
``R_df^rb`` and lever arm ``l^rb`` (the drone's reference point in the rigid-body frame). Each is either given or
estimated. Coarse ``τ`` comes from the motion alone (normalized cross-correlation of the speed and of the rotation
rate magnitude, which need no spatial alignment; the best few peaks are told apart by the Umeyama residual); then
every estimated unknown is refined jointly by robust (Huber) weighted least squares, and the σ of each comes from
the Gauss–Newton covariance. Refuses (:class:`AlignmentError`) when the flight is too short or too static.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from mifly.core.frames import matrix_to_quat, quat_to_matrix
from mifly.core.validate import as_finite_array

__all__ = ["RigidTransform", "Alignment", "AlignmentError", "MocapInterpolator", "umeyama", "read_pose_file",
           "read_body_offset_file",
           "coarse_time_offset", "align", "LIMITS"]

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
_GRID_DT_S = 0.02
_SMOOTH_S = 0.15
_POSE_MAX_GAP_S = 0.25


class AlignmentError(ValueError):
    """The flight cannot be aligned (too short, too static, no overlap); the message says why and what to do."""


@dataclass(frozen=True, eq=False)
class RigidTransform:
    """``x^to = R x^from + t_m``: a frame's pose in another (columns of R = its axes, t_m = its origin)."""

    R: np.ndarray
    t_m: np.ndarray

    def __post_init__(self):
        R = as_finite_array(self.R, "R", shape=(3, 3))
        if abs(np.linalg.det(R) - 1.0) > 1e-6 or not np.allclose(R.T @ R, np.eye(3), atol=1e-6):
            raise ValueError("R must be a rotation matrix (orthonormal, det +1)")
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "t_m", as_finite_array(self.t_m, "t_m", shape=(3,)))

    def apply(self, p) -> np.ndarray:
        return np.asarray(p, dtype=float) @ self.R.T + self.t_m

    def inverse(self) -> "RigidTransform":
        return RigidTransform(self.R.T, -self.R.T @ self.t_m)

    @staticmethod
    def identity() -> "RigidTransform":
        return RigidTransform(np.eye(3), np.zeros(3))


def umeyama(src, dst) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares rigid transform (no scale) with ``dst ≈ R src + t`` (Umeyama 1991, Horn 1987).

    Args:
        src, dst: (N, 3) corresponding points, N ≥ 3.
    Returns:
        ``(R (3, 3), t (3,), rms)`` with rms the root-mean-square 3D residual.
    """
    a = as_finite_array(src, "src", shape=(None, 3))
    b = as_finite_array(dst, "dst", shape=(a.shape[0], 3))
    if a.shape[0] < 3:
        raise ValueError(f"umeyama needs at least 3 point pairs, got {a.shape[0]}")
    ma, mb = a.mean(axis=0), b.mean(axis=0)
    H = (b - mb).T @ (a - ma)
    U, _s, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    R = U @ D @ Vt
    t = mb - R @ ma
    rms = float(np.sqrt(np.mean(np.sum((a @ R.T + t - b) ** 2, axis=1))))
    return R, t, rms


def _load_mapping(path, what: str) -> dict:
    import yaml

    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
        data = json.loads(text) if p.suffix.lower() == ".json" else yaml.safe_load(text)
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"{what} file {path}: {exc}") from None
    except (json.JSONDecodeError, yaml.YAMLError) as exc:
        raise ValueError(f"{what} file {path}: not valid YAML/JSON ({str(exc).splitlines()[0]})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{what} file {path}: expected a mapping with position_m and quaternion_wxyz or R")
    return data


def _pose_from_mapping(data: dict, path, what: str) -> tuple[np.ndarray | None, np.ndarray | None]:
    """``(R or None, t or None)`` from a pose mapping; raises ValueError naming the file and key."""
    pos_keys = [k for k in ("position_m", "t_m", "lever_arm_m") if k in data]
    try:
        if len(pos_keys) > 1:
            raise ValueError(f"give only one of {', '.join(pos_keys)}")
        t = as_finite_array(data[pos_keys[0]], pos_keys[0], shape=(3,)) if pos_keys else None
        if "quaternion_wxyz" in data and "R" in data:
            raise ValueError("give quaternion_wxyz or R, not both")
        R = None
        if "quaternion_wxyz" in data:
            q = as_finite_array(data["quaternion_wxyz"], "quaternion_wxyz", shape=(4,))
            if abs(np.linalg.norm(q) - 1.0) > 1e-3:
                raise ValueError(f"quaternion_wxyz has norm {np.linalg.norm(q):.6f}, not 1")
            R = quat_to_matrix(q / np.linalg.norm(q))
        elif "R" in data:
            R = RigidTransform(as_finite_array(data["R"], "R", shape=(3, 3)), np.zeros(3)).R
        if R is None and t is None:
            raise ValueError("no position_m, quaternion_wxyz or R")
        return R, t
    except ValueError as exc:
        raise ValueError(f"{what} file {path}: {exc}") from None


def read_pose_file(path, what: str = "pose") -> RigidTransform:
    """Read a frame's pose from YAML or JSON (hw_docs/evaluation.md §4.4)::

        position_m: [x, y, z]              # origin, metres (alias: t_m / lever_arm_m)
        quaternion_wxyz: [w, x, y, z]      # rotation, Hamilton scalar first — or:  R: [[…], […], […]]

    Both keys are required. ``what`` names the file's role in error messages.
    """
    R, t = _pose_from_mapping(_load_mapping(path, what), path, what)
    if R is None or t is None:
        raise ValueError(f"{what} file {path}: needs both position_m and quaternion_wxyz (or R)")
    return RigidTransform(R, t)


def read_body_offset_file(path, what: str = "--body-offset") -> tuple[np.ndarray | None, np.ndarray | None]:
    """The drone body frame's pose in the rigid-body frame, each part optional: ``(R_df^rb or None, lever arm
    l^rb or None)`` — a part the file leaves out is estimated (rotation) or taken from elsewhere (lever arm)."""
    return _pose_from_mapping(_load_mapping(path, what), path, what)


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
    """Speed (m/s) and rotation-rate magnitude (rad/s) on a uniform grid of step _GRID_DT_S, with validity.

    Positions and quaternions are resampled (not across gaps), Gaussian-smoothed (σ = _SMOOTH_S, normalized
    convolution so gaps do not pull values towards zero) and differentiated centrally.
    """
    g = np.arange(t[0], t[-1], _GRID_DT_S)
    interp = MocapInterpolator(t, p, q, max_gap_s)
    ok = interp.valid(g)
    pg, qg = interp(g)
    s = _SMOOTH_S / _GRID_DT_S
    w = _smooth(ok.astype(float), s)
    good = w > 0.9 * _smooth(np.ones_like(w), s)
    good &= ok
    ps = _smooth(pg * ok[:, None], s) / np.maximum(w, 1e-9)[:, None]
    qs = _smooth(qg * ok[:, None], s)
    qs /= np.maximum(np.linalg.norm(qs, axis=1, keepdims=True), 1e-12)
    speed = np.zeros(g.size)
    rate = np.zeros(g.size)
    speed[1:-1] = np.linalg.norm(ps[2:] - ps[:-2], axis=1) / (2 * _GRID_DT_S)
    dot = np.clip(np.abs(np.sum(qs[2:] * qs[:-2], axis=1)), 0.0, 1.0)
    rate[1:-1] = 2 * np.arccos(dot) / (2 * _GRID_DT_S)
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
    tau = gp[0] - gm[0] - k * _GRID_DT_S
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


# --- joint fit ------------------------------------------------------------------------------------------------------

@dataclass
class Alignment:
    """The estimated (or given) clock offset and transforms, with their uncertainties (1σ).

    Attributes:
        time_offset_s: τ with ``t_poses = t_mocap + τ``; time_offset_sigma_s its σ (0 when given).
        anchor_in_mocap: ``(R_a^m, t_a^m)``; anchor_sigma_deg (3,) rotation σ about the mocap axes,
            anchor_sigma_m (3,) translation σ (zeros when given).
        body_in_rigid: ``(R_df^rb, l^rb)``; body_sigma_deg (3,), lever_sigma_m (3,) (zeros for given parts).
        rms_m: RMS of the 3D position residual of the fit over the pairs, m; rms_deg: of the attitude residual.
        pairs: fixes used by the fit; given: which quantities were given rather than estimated.
        coarse: the coarse search's candidates ``[(tau_s, ncc score, umeyama rms_m)]`` (empty when τ was given).
    """

    time_offset_s: float
    time_offset_sigma_s: float
    anchor_in_mocap: RigidTransform
    anchor_sigma_deg: np.ndarray
    anchor_sigma_m: np.ndarray
    body_in_rigid: RigidTransform
    body_sigma_deg: np.ndarray
    lever_sigma_m: np.ndarray
    rms_m: float
    rms_deg: float
    pairs: int
    given: dict = field(default_factory=dict)
    coarse: list = field(default_factory=list)

    def to_json(self) -> dict:
        a, b = self.anchor_in_mocap, self.body_in_rigid
        return {
            "R": a.R.tolist(), "t_m": a.t_m.tolist(), "rms_m": self.rms_m,
            "sigma_deg": self.anchor_sigma_deg.tolist(), "sigma_m": self.anchor_sigma_m.tolist(),
            "given": bool(self.given.get("anchor")),
            "body": {"R": b.R.tolist(), "quat_wxyz": matrix_to_quat(b.R).tolist(), "lever_arm_m": b.t_m.tolist(),
                     "sigma_deg": self.body_sigma_deg.tolist(), "lever_arm_sigma_m": self.lever_sigma_m.tolist(),
                     "rms_deg": self.rms_deg, "rotation_given": bool(self.given.get("body_rotation")),
                     "lever_arm_given": bool(self.given.get("lever_arm"))},
        }


def _qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of (..., 4) scalar-first quaternions."""
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack([aw * bw - ax * bx - ay * by - az * bz, aw * bx + ax * bw + ay * bz - az * by,
                     aw * by - ax * bz + ay * bw + az * bx, aw * bz + ax * by - ay * bx + az * bw], axis=-1)


def _qrotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate (..., 3) vectors by unit (..., 4) quaternions: ``R(q) v``."""
    w, u = q[..., :1], q[..., 1:]
    c = np.cross(u, v)
    return v + 2.0 * (w * c + np.cross(u, c))


def _qlog(q: np.ndarray) -> np.ndarray:
    """Rotation vector (..., 3) of unit quaternions (..., 4), angle in (−π, π]."""
    q = q * np.where(q[..., :1] < 0, -1.0, 1.0)
    s = np.linalg.norm(q[..., 1:], axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, q[..., :1])
    return q[..., 1:] * np.where(s > 1e-12, angle / np.maximum(s, 1e-300), 2.0)


def _expmap(phi: np.ndarray) -> np.ndarray:
    """Rotation matrix of the rotation vector ``phi`` (3,) (Rodrigues)."""
    theta = float(np.linalg.norm(phi))
    K = np.array([[0.0, -phi[2], phi[1]], [phi[2], 0.0, -phi[0]], [-phi[1], phi[0], 0.0]])
    if theta < 1e-12:
        return np.eye(3) + K
    return np.eye(3) + np.sin(theta) / theta * K + (1 - np.cos(theta)) / theta ** 2 * (K @ K)


def _irls_huber(fun, x, steps, k: float = 3.0, iterations: int = 30):
    """Gauss–Newton with Huber weights (iteratively reweighted least squares) on normalized residuals.

    ``fun(x) → r (m,)`` residuals already divided by their σ; ``steps`` (n,) forward-difference steps. Stops when
    the step is below a thousandth of ``steps``, or the Huber cost stops falling (a step that raised it is undone).
    Returns ``(x, J, r, w)`` at the solution: Jacobian (m, n), residuals, Huber weights ``min(1, k/|r|)``.
    """
    def huber(r):
        a = np.abs(r)
        return float(np.sum(np.where(a <= k, 0.5 * a * a, k * a - 0.5 * k * k)))

    x = np.asarray(x, dtype=float).copy()
    r = fun(x)
    cost = huber(r)
    J = None
    for _ in range(iterations):
        J = np.empty((r.size, x.size))
        for j in range(x.size):
            xj = x.copy()
            xj[j] += steps[j]
            J[:, j] = (fun(xj) - r) / steps[j]
        w = np.minimum(1.0, k / np.maximum(np.abs(r), 1e-12))
        H = J.T @ (w[:, None] * J)
        dx = -np.linalg.lstsq(H, J.T @ (w * r), rcond=None)[0]
        x_new = x + dx
        r_new = fun(x_new)
        cost_new = huber(r_new)
        if cost_new > cost:  # Gauss–Newton overshot: keep the better point
            break
        converged = np.all(np.abs(dx) <= 1e-3 * steps) or cost - cost_new <= 1e-12 * cost
        x, r, cost = x_new, r_new, cost_new
        if converged:
            break
    w = np.minimum(1.0, k / np.maximum(np.abs(r), 1e-12))
    return x, J, r, w


def _chordal_mean(Rs: np.ndarray) -> np.ndarray:
    U, _s, Vt = np.linalg.svd(Rs.sum(axis=0))
    return U @ np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0]) @ Vt


def _robust_sigma(x: np.ndarray) -> float:
    """1.4826 · median absolute deviation of x (about 0), floored so a perfect fit still scales."""
    return max(1.4826 * float(np.median(np.abs(x))), 1e-6)


def align(t_p, p_p, q_p, mocap: MocapInterpolator, *, time_offset_s: float | None = None,
          anchor_in_mocap: RigidTransform | None = None, body_rotation: np.ndarray | None = None,
          lever_arm_m: np.ndarray | None = None, max_offset_s: float = 60.0) -> Alignment:
    """Estimate whatever is not given of ``τ``, ``(R_a^m, t_a^m)``, ``R_df^rb`` and ``l^rb`` (module docstring).

    Args:
        t_p, p_p, q_p: (N,), (N, 3), (N, 4) the fixes only (poses clock, anchor frame, body → anchor).
        mocap: the rigid body's interpolator (mocap clock and frame).
        time_offset_s, anchor_in_mocap, body_rotation (3, 3), lever_arm_m (3,): given values (None = estimate).
            A lever arm that is not given is estimated (it needs attitude changes; refused when unobservable).
    Raises:
        AlignmentError when the flight is too short or too static for what must be estimated.
    """
    t_p = as_finite_array(t_p, "t_p", shape=(None,))
    n = t_p.shape[0]
    p_p = as_finite_array(p_p, "p_p", shape=(n, 3))
    q_p = as_finite_array(q_p, "q_p", shape=(n, 4))
    if n < LIMITS["min_pairs"]:
        raise AlignmentError(f"flight too short: {n} fixes, at least {LIMITS['min_pairs']} needed")
    R_p = quat_to_matrix(q_p)
    given = {"time": time_offset_s is not None, "anchor": anchor_in_mocap is not None,
             "body_rotation": body_rotation is not None, "lever_arm": lever_arm_m is not None}
    l0 = np.zeros(3) if lever_arm_m is None else as_finite_array(lever_arm_m, "lever_arm_m", shape=(3,))

    def pairs_at(tau, margin):
        ok = mocap.valid(t_p - tau, margin)
        pm, qm = mocap(t_p[ok] - tau)
        return ok, pm, quat_to_matrix(qm)

    def initial(tau):
        ok, pm, Rm = pairs_at(tau, 0.0)
        if ok.sum() < max(3, LIMITS["min_pairs"]):
            return None
        target = pm + np.einsum("nij,j->ni", Rm, l0)
        if anchor_in_mocap is None:
            R, t, rms = umeyama(p_p[ok], target)
        else:
            R, t = anchor_in_mocap.R, anchor_in_mocap.t_m
            rms = float(np.sqrt(np.mean(np.sum((p_p[ok] @ R.T + t - target) ** 2, axis=1))))
        return R, t, rms, int(ok.sum())

    coarse_rows = []
    if time_offset_s is None:
        coarse = coarse_time_offset(t_p, p_p, q_p, mocap.t, mocap.p, mocap.q, max_offset_s)
        best = None
        for tau_c, score in coarse.candidates:
            init = initial(tau_c)
            coarse_rows.append((tau_c, score, init[2] if init else float("nan")))
            if init is not None and (best is None or init[2] < best[1][2]):
                best = (tau_c, init)
        if best is None:
            raise AlignmentError("no candidate time offset leaves enough fixes with motion-capture truth "
                                 f"(at least {LIMITS['min_pairs']}): give --time-offset")
        tau0, (R0, t0, best_rms, _n) = best
        _check_distinct(tau0, best_rms, coarse_rows, initial, float(t_p[0] - mocap.t[0]), max_offset_s)
    else:
        tau0 = float(time_offset_s)
        init = initial(tau0)
        if init is None:
            raise AlignmentError(f"with --time-offset {tau0:g} s fewer than {LIMITS['min_pairs']} fixes fall "
                                 "inside the motion capture's tracked samples")
        R0, t0, _rms, _n = init

    margin = 0.0 if given["time"] else 4 * _GRID_DT_S
    ok, pm0, Rm0 = pairs_at(tau0, margin)
    if ok.sum() < LIMITS["min_pairs"]:
        raise AlignmentError(f"flight too short: only {int(ok.sum())} fixes have motion-capture truth, at least "
                             f"{LIMITS['min_pairs']} needed")
    tp, pp, Rp = t_p[ok], p_p[ok], R_p[ok]
    Rb0 = body_rotation if body_rotation is not None else _chordal_mean(
        np.einsum("nji,jk,nkl->nil", Rm0, R0, Rp))
    Rb0 = np.asarray(Rb0, dtype=float)

    # parameter vector: [τ, φ_am(3), t_am(3), φ_b(3), l(3)] — only the estimated ones are free
    free = np.array([not given["time"]] + [not given["anchor"]] * 6 + [not given["body_rotation"]] * 3
                    + [not given["lever_arm"]] * 3)
    x0 = np.concatenate([[tau0], np.zeros(3), t0, np.zeros(3), l0])

    def unpack(xf):
        x = x0.copy()
        x[free] = xf
        Ram = _expmap(x[1:4]) @ R0
        Rb = Rb0 @ _expmap(x[7:10])
        return x[0], Ram, x[4:7], Rb, x[10:13]

    qp = matrix_to_quat(Rp)

    def raw(xf):
        tau, Ram, tam, Rb, lv = unpack(xf)
        pm, qm = mocap(tp - tau)
        dp = pp @ Ram.T + tam - pm - _qrotate(qm, np.broadcast_to(lv, pm.shape))
        dp_a = dp @ Ram  # residual in anchor axes (per-axis noise differs)
        qam, qb = matrix_to_quat(Ram), matrix_to_quat(Rb)
        conj = np.array([1.0, -1.0, -1.0, -1.0])
        E = _qmul(_qmul(qb * conj, qm * conj), _qmul(qam, qp))  # (R_rb^m R_df^rb)^T R_a^m R_df^a
        return dp_a, _qlog(E)

    xf = x0[free]
    dp_a, dr = raw(xf)
    sig_p = np.array([_robust_sigma(dp_a[:, i]) for i in range(3)])
    sig_r = np.array([_robust_sigma(dr[:, i]) for i in range(3)])
    if free.any():
        steps = np.array([1e-5] + [1e-6] * 12)[free]

        def fun(x):
            a, b = raw(x)
            return np.concatenate([(a / sig_p).ravel(), (b / sig_r).ravel()])

        for _round in range(2):
            xf, J, r, w = _irls_huber(fun, xf, steps)
            dp_a, dr = raw(xf)
            # rescale by the robust spread (an outlier-inflated RMS would blunt the Huber weights)
            sig_p = np.array([_robust_sigma(dp_a[:, i]) for i in range(3)])
            sig_r = np.array([_robust_sigma(dr[:, i]) for i in range(3)])
        # covariance with the final weights: (Jᵀ W J)⁻¹ · s², s² the weighted residual variance
        dof = max(r.size - xf.size, 1)
        s2 = float(np.sum(w * r ** 2) / dof)
        try:
            cov = np.linalg.inv(J.T @ (w[:, None] * J)) * s2
            sd = np.sqrt(np.clip(np.diag(cov), 0, None))
        except np.linalg.LinAlgError:
            sd = np.full(xf.size, np.inf)
        sig = np.zeros(13)
        sig[free] = sd
    else:
        sig = np.zeros(13)
    tau, Ram, tam, Rb, lv = unpack(xf)
    rms_m = float(np.sqrt(np.mean(np.sum(dp_a ** 2, axis=1))))
    rms_deg = float(np.degrees(np.sqrt(np.mean(np.sum(dr ** 2, axis=1)))))
    out = Alignment(time_offset_s=float(tau), time_offset_sigma_s=float(sig[0]),
                    anchor_in_mocap=RigidTransform(Ram, tam), anchor_sigma_deg=np.degrees(sig[1:4]),
                    anchor_sigma_m=sig[4:7], body_in_rigid=RigidTransform(Rb, lv),
                    body_sigma_deg=np.degrees(sig[7:10]), lever_sigma_m=sig[10:13], rms_m=rms_m, rms_deg=rms_deg,
                    pairs=int(tp.size), given=given, coarse=coarse_rows)
    _check_observable(out)
    return out


def _check_distinct(tau0, best_rms, coarse_rows, initial, start, max_offset_s) -> None:
    """Refuse a clock offset whose fit is not clearly better than the fit at other offsets of the search window.

    At the true offset the rigid fit leaves only MiFly's error; anywhere else it also leaves the motion. When the
    best candidate's RMS is not below LIMITS["distinct_ratio"] × the median RMS at other offsets (the other
    candidates and 12 offsets spread over the window), the true offset is outside the window or the motion does
    not tell offsets apart.
    """
    others = [rms for tau, _score, rms in coarse_rows if abs(tau - tau0) >= 1.0 and np.isfinite(rms)]
    for tau in np.linspace(start - max_offset_s, start + max_offset_s, 12):
        if abs(tau - tau0) >= 1.0:
            init = initial(float(tau))
            if init is not None:
                others.append(init[2])
    if len(others) >= 3 and best_rms > LIMITS["distinct_ratio"] * float(np.median(others)):
        raise AlignmentError(f"no time offset within ±{max_offset_s:g} s of the recordings' start difference lines "
                             f"the trajectories up (best fit {best_rms * 1e3:.0f} mm RMS, elsewhere "
                             f"{np.median(others) * 1e3:.0f} mm): widen --max-time-offset or give --time-offset")


def _check_observable(a: Alignment) -> None:
    L = LIMITS
    if not a.given["time"] and not a.time_offset_sigma_s <= L["max_sigma_time_s"]:
        raise AlignmentError(f"flight too static to estimate the time offset (σ = {a.time_offset_sigma_s * 1e3:.1f} "
                             f"ms > {L['max_sigma_time_s'] * 1e3:.0f} ms): fly faster or longer, or give "
                             "--time-offset")
    if not a.given["anchor"]:
        if not np.max(a.anchor_sigma_deg) <= L["max_sigma_rot_deg"]:
            raise AlignmentError(f"flight too short or too straight to estimate the anchor ↔ mocap rotation "
                                 f"(σ up to {np.max(a.anchor_sigma_deg):.2f}° > {L['max_sigma_rot_deg']}°): fly a "
                                 "2D or 3D pattern, or give --anchor-pose")
        if not np.max(a.anchor_sigma_m) <= L["max_sigma_t_m"]:
            raise AlignmentError(f"flight too short to estimate the anchor ↔ mocap translation (σ up to "
                                 f"{np.max(a.anchor_sigma_m) * 1e3:.1f} mm): fly longer, or give --anchor-pose")
    if not a.given["lever_arm"] and not np.max(a.lever_sigma_m) <= L["max_sigma_lever_m"]:
        raise AlignmentError(f"the attitude varies too little to estimate the lever arm (σ up to "
                             f"{np.max(a.lever_sigma_m) * 1e3:.1f} mm > {L['max_sigma_lever_m'] * 1e3:.0f} mm): "
                             "give it with --lever-arm X Y Z or --body-offset FILE")
