"""Lining up MiFly's poses with a motion-capture trajectory: the joint fit of clock offset and rigid transforms.

Model (hw_docs/evaluation.md §5). For a fix at ``t`` (poses clock) with position ``p^a`` and attitude ``R_df^a``,
and the mocap rigid body interpolated at ``t − τ`` (``t_poses = t_mocap + τ``) with pivot ``p_rb^m`` and
orientation ``R_rb^m``::

    R_a^m p^a + t_a^m   =  p_rb^m + R_rb^m l^rb          (position: the drone's reference point, mocap frame)
    R_a^m R_df^a        =  R_rb^m R_df^rb                (attitude: body → mocap)

Unknowns: ``τ``; the anchor's pose in the mocap frame ``(R_a^m, t_a^m)``; the body ↔ rigid-body offset: rotation
``R_df^rb`` and lever arm ``l^rb`` (the drone's reference point in the rigid-body frame). Each is either given or
estimated. Coarse ``τ`` comes from the motion alone (:mod:`mifly.offline.eval.time_offset`: normalized
cross-correlation of the speed and of the rotation rate magnitude, which need no spatial alignment; the best few
peaks are told apart by the Umeyama residual, :mod:`mifly.offline.eval.transforms`); then
every estimated unknown is refined jointly by robust (Huber) weighted least squares, and the σ of each comes from
the Gauss–Newton covariance. Refuses (:class:`AlignmentError`) when the flight is too short or too static.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from mifly.core.frames import matrix_to_quat, quat_to_matrix
from mifly.core.validate import as_finite_array
from mifly.offline.eval.time_offset import (COARSE_GRID_DT_S, LIMITS, AlignmentError, MocapInterpolator,
                                            coarse_time_offset)
from mifly.offline.eval.transforms import RigidTransform, umeyama

__all__ = ["Alignment", "align"]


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

    margin = 0.0 if given["time"] else 4 * COARSE_GRID_DT_S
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
