"""Geometry of a fix: anchor direction from two radars' direction cosines, the paper's Eq. 3–5, the pose (Eq. 13–15).

Frames and signs are those of hw_docs/frames.md: body ``df`` is right–forward–up; a radar measures its range ``r``
and the direction cosine ``s = sin φ`` along its RX baseline ``b = R_body_from_radar[:, 0]`` from its own origin
(the lever arm). All functions take batches along the leading axis ``B``; lengths in metres.
"""
from __future__ import annotations

import math

import numpy as np

from mifly.core.dsp import bmm
from mifly.core.validate import as_finite_array

__all__ = [
    "mounting_axes", "direction_from_cosines", "solve_anchor_position", "paper_position", "paper_position_in_body",
    "paper_x_shrink_m", "pose_from_anchor", "check_paper_mounting", "PAPER_MAX_BORESIGHT_DEG", "solve_one_floats",
]


def mounting_axes(R_body_from_radar: np.ndarray):
    """Baseline axes ``b (2, 3)`` and boresight axes ``f (2, 3)`` in the body frame from mountings ``(2, 3, 3)``."""
    R = np.asarray(R_body_from_radar, dtype=float)
    return R[:, :, 0], R[:, :, 1]


def direction_from_cosines(b_h: np.ndarray, b_v: np.ndarray, s_h, s_v, forward: np.ndarray):
    """The unit vector ``u`` with ``b_h·u = s_h``, ``b_v·u = s_v`` on the ``forward`` side (frames.md §5.1).

    ``u = α b_h + β b_v + γ (b_h × b_v)``; α, β from the two constraints, γ from ``|u| = 1`` with its sign chosen so
    that ``u·forward ≥ 0``. With the default mounting this is ``(s_h, √(1 − s_h² − s_v²), s_v)``.

    Args:
        b_h, b_v: (3,) or (B, 3) unit baseline axes in the body frame (not parallel).
        s_h, s_v: (B,) direction cosines.
        forward: (3,) or (B, 3), the side the anchor is on (the mean boresight).
    Returns:
        ``u (B, 3)`` and ``excess (B,)`` = ``|α b_h + β b_v|² − 1``; positive means no real direction fits (γ is then
        clamped to 0, the closest direction).
    """
    s_h = np.asarray(s_h, dtype=float)
    s_v = np.asarray(s_v, dtype=float)
    b_h = np.asarray(b_h, dtype=float)
    b_v = np.asarray(b_v, dtype=float)
    c = np.sum(b_h * b_v, axis=-1)
    det = 1.0 - c * c
    alpha = (s_h - c * s_v) / det
    beta = (s_v - c * s_h) / det
    in_plane = alpha[..., None] * b_h + beta[..., None] * b_v
    q = np.sum(in_plane ** 2, axis=-1)
    n = _cross(b_h, b_v)
    n2 = np.sum(n * n, axis=-1)
    gamma = np.sqrt(np.maximum(1.0 - q, 0.0) / n2)
    sign = np.where(np.sum(n * forward, axis=-1) >= 0, 1.0, -1.0)
    u = in_plane + (sign * gamma)[..., None] * n
    return u, q - 1.0


def _direction_one(b_h: list, b_v: list, s_h: float, s_v: float, forward: list):
    """:func:`direction_from_cosines` for one fix on Python floats: ``(u (3 floats), |α b_h + β b_v|²)``."""
    c = b_h[0] * b_v[0] + b_h[1] * b_v[1] + b_h[2] * b_v[2]
    det = 1.0 - c * c
    alpha, beta = (s_h - c * s_v) / det, (s_v - c * s_h) / det
    ip = [alpha * b_h[k] + beta * b_v[k] for k in range(3)]
    q = ip[0] * ip[0] + ip[1] * ip[1] + ip[2] * ip[2]
    n = [b_h[1] * b_v[2] - b_h[2] * b_v[1], b_h[2] * b_v[0] - b_h[0] * b_v[2], b_h[0] * b_v[1] - b_h[1] * b_v[0]]
    n2 = n[0] * n[0] + n[1] * n[1] + n[2] * n[2]
    gamma = math.sqrt(max(1.0 - q, 0.0) / n2)
    if n[0] * forward[0] + n[1] * forward[1] + n[2] * forward[2] < 0:
        gamma = -gamma
    return [ip[k] + gamma * n[k] for k in range(3)], q


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``np.cross`` of (..., 3) vectors (the same products; np.cross's generality costs ~20 µs a call)."""
    a, b = np.broadcast_arrays(a, b)
    out = np.empty(a.shape)
    out[..., 0] = a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1]
    out[..., 1] = a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2]
    out[..., 2] = a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]
    return out


def solve_anchor_position(range_m: np.ndarray, sin_angle: np.ndarray, var_range_m2: np.ndarray,
                          var_sin: np.ndarray, R_body_from_radar: np.ndarray, lever_arm_m: np.ndarray,
                          iterations: int = 3, start_m: np.ndarray | None = None):
    """Anchor position in the body frame from both radars, exact 2-element-array geometry with lever arms.

    Each radar i measures ``r_i = |p − l_i|`` and ``s_i = b_i·(p − l_i)/|p − l_i|``. The four measurements are
    solved for ``p`` by Gauss–Newton weighted with their variances, started from :func:`direction_from_cosines`
    at the mean lever arm. The covariance is ``(Jᵀ W J)⁻¹`` at the solution: the CRB-style measurement variances
    propagated through the geometry Jacobian.

    Args:
        range_m, sin_angle, var_range_m2, var_sin: (B, 2), columns H then V.
        R_body_from_radar: (2, 3, 3) or per fix (B, 2, 3, 3); lever_arm_m: (2, 3) or (B, 2, 3).
        start_m: optional (B, 3) start of the Gauss–Newton steps (e.g. a solution for slightly different lever
            arms); ``excess`` is then still that of the direction-cosine start.
    Returns:
        ``p (B, 3)`` anchor in body, m; ``cov (B, 3, 3)`` m²; ``excess (B,)`` of the start direction;
        ``sigma_excess (B,)`` its 1-σ noise scale (``2 √(Σ s_i² var_i)``).
    """
    r = as_finite_array(range_m, "range_m", shape=(None, 2))
    B = r.shape[0]
    s = as_finite_array(sin_angle, "sin_angle", shape=(B, 2))
    var_range_m2 = as_finite_array(var_range_m2, "var_range_m2", shape=(B, 2))
    var_sin = as_finite_array(var_sin, "var_sin", shape=(B, 2))
    if np.any(r <= 0) or np.any(var_range_m2 <= 0) or np.any(var_sin <= 0):
        raise ValueError("range_m, var_range_m2 and var_sin must be positive")
    R_body_from_radar = as_finite_array(R_body_from_radar, "R_body_from_radar", shape=(..., 2, 3, 3))
    lever_arm_m = as_finite_array(lever_arm_m, "lever_arm_m", shape=(..., 2, 3))
    if start_m is not None:
        start_m = as_finite_array(start_m, "start_m", shape=(B, 3))
    return _solve_anchor_position(r, s, var_range_m2, var_sin, R_body_from_radar, lever_arm_m, iterations,
                                         start_m)


def _solve_anchor_position(r: np.ndarray, s: np.ndarray, var_range_m2: np.ndarray, var_sin: np.ndarray,
                                  R_body_from_radar: np.ndarray, lever_arm_m: np.ndarray, iterations: int = 3,
                                  start_m: np.ndarray | None = None, start_excess: tuple | None = None):
    """:func:`solve_anchor_position` on inputs the caller has already checked (finite float arrays of the
    documented shapes, ranges and variances positive), for the localizer's per-fix path, where the checks cost
    as much as the solve. ``start_excess``: ``(excess, sigma_excess)`` of a previous call with the same ``s`` and
    mountings (they do not depend on the lever arms), to skip recomputing them."""
    B = r.shape[0]
    R = R_body_from_radar if R_body_from_radar.shape == (B, 2, 3, 3) else np.broadcast_to(R_body_from_radar, (B, 2, 3, 3))
    b, f = R[..., 0], R[..., 1]  # (B, 2, 3)
    arms = lever_arm_m if lever_arm_m.shape == (B, 2, 3) else np.broadcast_to(lever_arm_m, (B, 2, 3))
    if B == 1:
        # one fix (the live path): the same steps on Python floats — a 3-unknown Gauss–Newton is ~40 numpy
        # calls per step otherwise, which is most of its cost at B = 1
        if start_excess is not None:
            start_excess = (float(start_excess[0][0]), float(start_excess[1][0]))
        p1, cov1, excess, sigma_excess = solve_one_floats(
            r[0].tolist(), s[0].tolist(), var_range_m2[0].tolist(), var_sin[0].tolist(), b[0].tolist(),
            f[0].tolist(), arms[0].tolist(), iterations,
            None if start_m is None else np.asarray(start_m, dtype=float).reshape(3).tolist(), start_excess)
        return np.array([p1]), np.array([cov1]), np.array([excess]), np.array([sigma_excess])
    if start_m is None or start_excess is None:
        u0, excess = direction_from_cosines(b[:, 0], b[:, 1], s[:, 0], s[:, 1], f.sum(axis=1))
        sigma_excess = 2.0 * np.sqrt(np.sum(s ** 2 * var_sin, axis=1))
    else:
        excess, sigma_excess = start_excess
    p = arms.mean(axis=1) + r.mean(axis=1)[:, None] * u0 if start_m is None else np.array(start_m, dtype=float)
    w = np.concatenate([1.0 / var_range_m2, 1.0 / var_sin], axis=1)[:, :, None]  # (B, 4, 1)
    for _ in range(max(1, iterations)):
        J, res = _residuals(p, r, s, b, arms)
        JW = J * w
        H = np.swapaxes(J, 1, 2) @ JW
        g = (JW * res[:, :, None]).sum(axis=1)
        p = p - np.linalg.solve(_damped(H), g[..., None])[..., 0]
    J, _ = _residuals(p, r, s, b, arms)
    cov = np.linalg.inv(_damped(np.swapaxes(J, 1, 2) @ (J * w)))
    return p, cov, excess, sigma_excess


def solve_one_floats(r: list, s: list, var_r: list, var_s: list, b: list, f: list, arms: list, iterations: int = 3,
                     start: list | None = None, start_excess: tuple | None = None):
    """:func:`solve_anchor_position` for one fix on Python floats (inputs checked by the caller): ``r, s, var_r,
    var_s`` (2: H, V), the baseline and boresight axes ``b, f`` and lever arms ``arms`` (2 × 3, body frame, m),
    optional ``start`` (3) and ``start_excess`` ``(excess, sigma_excess)`` of a previous call with the same ``s``
    and mountings. Returns ``(p (3 floats), cov (3 × 3 lists), excess, sigma_excess)``."""
    if start is None or start_excess is None:
        u0, q = _direction_one(b[0], b[1], s[0], s[1], [f[0][k] + f[1][k] for k in range(3)])
        excess = q - 1.0
        sigma_excess = 2.0 * math.sqrt(s[0] ** 2 * var_s[0] + s[1] ** 2 * var_s[1])
    else:
        excess, sigma_excess = start_excess
    if start is None:
        rm = 0.5 * (r[0] + r[1])
        p0 = [0.5 * (arms[0][k] + arms[1][k]) + rm * u0[k] for k in range(3)]
    else:
        p0 = list(start)
    p1, cov1 = _gauss_newton_one(p0, r, s, [1.0 / v for v in var_r] + [1.0 / v for v in var_s], b, arms,
                                 max(1, iterations))
    return p1, cov1, excess, sigma_excess


def _gauss_newton_one(p: list, r: list, s: list, w: list, b: list, arms: list, iterations: int):
    """:func:`solve_anchor_position`'s Gauss–Newton steps and covariance for a single fix, on Python floats.

    ``p`` start (3), ``r``, ``s`` (2), ``w`` the four weights [1/var_r_H, 1/var_r_V, 1/var_s_H, 1/var_s_V], ``b``
    and ``arms`` (2 × 3). The same arithmetic as the batched path (:func:`_residuals`, :func:`_damped`) up to
    rounding. Returns ``p`` (3,) and the covariance (3 × 3) as lists.
    """
    px, py, pz = p
    for it in range(iterations + 1):
        rows = [None] * 4
        res = [0.0] * 4
        for i in range(2):
            (ax, ay, az), (bx, by, bz) = arms[i], b[i]
            dx, dy, dz = px - ax, py - ay, pz - az
            rho = math.sqrt(dx * dx + dy * dy + dz * dz)
            ux, uy, uz = dx / rho, dy / rho, dz / rho
            bu = ux * bx + uy * by + uz * bz
            rows[i] = (ux, uy, uz)
            rows[2 + i] = ((bx - bu * ux) / rho, (by - bu * uy) / rho, (bz - bu * uz) / rho)
            res[i] = rho - r[i]
            res[2 + i] = bu - s[i]
        h00 = h01 = h02 = h11 = h12 = h22 = g0 = g1 = g2 = 0.0
        for (j0, j1, j2), wk, rk in zip(rows, w, res):
            a0, a1, a2 = wk * j0, wk * j1, wk * j2
            h00 += a0 * j0
            h01 += a0 * j1
            h02 += a0 * j2
            h11 += a1 * j1
            h12 += a1 * j2
            h22 += a2 * j2
            g0 += a0 * rk
            g1 += a1 * rk
            g2 += a2 * rk
        damp = 1e-12 * (h00 + h11 + h22) + 1e-300
        h00 += damp
        h11 += damp
        h22 += damp
        # inverse of the symmetric 3 × 3 by cofactors
        c00 = h11 * h22 - h12 * h12
        c01 = h02 * h12 - h01 * h22
        c02 = h01 * h12 - h02 * h11
        c11 = h00 * h22 - h02 * h02
        c12 = h01 * h02 - h00 * h12
        c22 = h00 * h11 - h01 * h01
        det = h00 * c00 + h01 * c01 + h02 * c02
        if it == iterations:
            return [px, py, pz], [[c00 / det, c01 / det, c02 / det], [c01 / det, c11 / det, c12 / det],
                                  [c02 / det, c12 / det, c22 / det]]
        px -= (c00 * g0 + c01 * g1 + c02 * g2) / det
        py -= (c01 * g0 + c11 * g1 + c12 * g2) / det
        pz -= (c02 * g0 + c12 * g1 + c22 * g2) / det


_EYE3 = np.eye(3)


def _damped(H: np.ndarray) -> np.ndarray:
    """``H + 1e-12 · trace(H) · I``: keeps degenerate (grazing, inconsistent) geometries solvable; they are
    rejected by the caller from ``excess``."""
    tr = H[:, 0, 0] + H[:, 1, 1] + H[:, 2, 2]
    return H + (1e-12 * tr + 1e-300)[:, None, None] * _EYE3


def _residuals(p, r, s, b, arms):
    """Residuals (B, 4) = [|p−l_H| − r_H, |p−l_V| − r_V, b_H·u_H − s_H, b_V·u_V − s_V] and their Jacobian (B, 4, 3).

    ``b``: (B, 2, 3) baseline axes, ``arms``: (B, 2, 3). Both radars at once (few numpy calls: the one-fix path
    is call-overhead bound)."""
    d = p[:, None, :] - arms  # (B, 2, 3)
    rho = np.sqrt((d * d).sum(axis=-1))[..., None]  # (B, 2, 1)
    u = d / rho
    bu = (u * b).sum(axis=-1)[..., None]  # (B, 2, 1)
    J = np.concatenate([u, (b - bu * u) / rho], axis=1)  # (B, 4, 3)
    res = np.concatenate([rho - r[..., None], bu - s[..., None]], axis=1)[..., 0]  # (B, 4)
    return J, res


def paper_position(range_m, sin_phi, sin_theta) -> np.ndarray:
    """The paper's Eq. 3–5: ``(r sinφ cosθ, r cosφ cosθ, r sinθ)`` with φ, θ from their sines; ``(B, 3)``.

    This treats φ as the azimuth of a spherical coordinate; a 2-element array measures a direction cosine, so the
    form shrinks x by cos θ (see :func:`paper_x_shrink_m`). Kept for the named baseline only.
    """
    r = as_finite_array(range_m, "range_m")
    sp = as_finite_array(sin_phi, "sin_phi")
    st = as_finite_array(sin_theta, "sin_theta")
    cp = np.sqrt(np.maximum(1.0 - sp ** 2, 0.0))
    ct = np.sqrt(np.maximum(1.0 - st ** 2, 0.0))
    return np.stack([r * sp * ct, r * cp * ct, r * st], axis=-1)


def paper_x_shrink_m(range_m, phi_rad, theta_rad):
    """Exact minus paper x: ``r sin φ (1 − cos θ)`` (0 in the horizontal plane)."""
    return np.asarray(range_m) * np.sin(phi_rad) * (1.0 - np.cos(theta_rad))


#: The paper's Eq. 3–5 describe radars looking along body +y; mountings whose mean boresight is further from it
#: than this are refused by :func:`paper_position_in_body`, deg.
PAPER_MAX_BORESIGHT_DEG = 45.0


def check_paper_mounting(R_body_from_radar: np.ndarray) -> np.ndarray:
    """Validate mountings ``(2, 3, 3)`` for the baseline geometry; returns them as a float array.

    Each must be a proper rotation (orthonormal, det +1), the two RX baselines must not be (nearly) parallel and
    their plane must face the mean boresight within :data:`PAPER_MAX_BORESIGHT_DEG` (else an anchor and its
    mirror image through that plane give the same direction cosines), and the mean boresight must be within
    :data:`PAPER_MAX_BORESIGHT_DEG` of body +y, the direction Eq. 3–5 assume
    (they cannot place an anchor behind the body's x–z plane). Anything else raises ValueError saying why.
    """
    R = as_finite_array(R_body_from_radar, "R_body_from_radar", shape=(2, 3, 3))
    for i, name in enumerate(("H", "V")):
        if not np.allclose(R[i].T @ R[i], np.eye(3), atol=1e-6) or np.linalg.det(R[i]) < 0:
            raise ValueError(f"R_body_from_radar[{name}] must be a proper rotation (orthonormal, det +1)")
    b, f = R[:, :, 0], R[:, :, 1]
    if np.linalg.norm(np.cross(b[0], b[1])) < 0.1:
        raise ValueError("R_body_from_radar: the H and V radars' RX baselines must not be (nearly) parallel")
    fm = f.sum(axis=0)
    normal = np.cross(b[0], b[1])
    tilt = float(np.degrees(np.arccos(min(1.0, abs(normal @ fm) / max(np.linalg.norm(normal) * np.linalg.norm(fm),
                                                                        1e-12)))))
    if tilt > PAPER_MAX_BORESIGHT_DEG:
        raise ValueError(f"R_body_from_radar: the plane of the two RX baselines is tilted {90 - tilt:.0f}° from "
                         f"facing the mean boresight (at most {90 - PAPER_MAX_BORESIGHT_DEG:.0f}° from face-on "
                         "allowed); two direction cosines cannot tell an anchor from its mirror image then")
    n = np.linalg.norm(fm)
    angle = 90.0 if n < 1e-9 else float(np.degrees(np.arccos(np.clip(fm[1] / n, -1.0, 1.0))))
    if angle > PAPER_MAX_BORESIGHT_DEG:
        raise ValueError(f"R_body_from_radar: the baseline's Eq. 3–5 assume radars looking along body +y; this "
                         f"mounting's mean boresight is {angle:.0f}° from it (limit {PAPER_MAX_BORESIGHT_DEG:.0f}°)"
                         " — use method 'mifly', whose geometry takes any mounting")
    return R


def paper_position_in_body(range_m: np.ndarray, sin_angle: np.ndarray, var_range_m2: np.ndarray,
                           var_sin: np.ndarray, R_body_from_radar: np.ndarray, lever_arm_m: np.ndarray,
                           iterations: int = 4):
    """Baseline geometry: Eq. 3–5 with the two radars' ranges averaged (paper footnote), φ from H, θ from V.

    Eq. 3–5 assume co-located, nominally mounted radars (H baseline = body x, V baseline = body z, both looking
    along +y). Any other proper mounting (:func:`check_paper_mounting`; refused otherwise) and the lever arms are
    applied by converting the measurements to what such nominal radars at the mean lever arm would have seen, at
    the position ``P`` the real radars' measurements give (:func:`solve_anchor_position`, ``iterations``
    Gauss–Newton steps): ``s_i' = s_i + b_i,nom·u_m − b_i·u_i`` and ``r_i' = r_i + |P − l_m| − |P − l_i|``. This
    holds for a mounting far from nominal too (a radar upside down, turned 90° about its boresight). With the
    nominal calibration the corrections are zero and this is the paper's formula exactly. Returns ``p (B, 3)``
    and the covariance ``(B, 3, 3)`` propagated through the Jacobian of Eq. 3–5.
    """
    range_m = as_finite_array(range_m, "range_m", shape=(None, 2))
    sin_angle = as_finite_array(sin_angle, "sin_angle", shape=range_m.shape)
    var_range_m2 = as_finite_array(var_range_m2, "var_range_m2", shape=range_m.shape)
    var_sin = as_finite_array(var_sin, "var_sin", shape=range_m.shape)
    R_mount = check_paper_mounting(R_body_from_radar)
    arms = as_finite_array(lever_arm_m, "lever_arm_m", shape=(2, 3))
    b = R_mount[:, :, 0]
    b_nom = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    l_m = arms.mean(axis=0)
    s_eff = sin_angle.copy()
    r_eff = range_m.copy()
    calibrated = not (np.allclose(b, b_nom) and np.allclose(arms, 0.0))
    if calibrated:
        # the conversion point: the exact position for these mountings (a fixed-point iteration on Eq. 3–5
        # itself diverges when a baseline is far from nominal, e.g. a radar turned 90° about its boresight)
        P, _, _, _ = solve_anchor_position(range_m, sin_angle, np.maximum(var_range_m2, 1e-12),
                                           np.maximum(var_sin, 1e-12), R_mount, arms, iterations=max(1, iterations))
        d_m = P - l_m
        rho_m = np.linalg.norm(d_m, axis=1)
        u_m = d_m / rho_m[:, None]
        for i in range(2):
            d_i = P - arms[i]
            rho_i = np.linalg.norm(d_i, axis=1)
            s_eff[:, i] = sin_angle[:, i] + u_m @ b_nom[i] - (d_i @ b[i]) / rho_i
            r_eff[:, i] = range_m[:, i] + rho_m - rho_i
    r = r_eff.mean(axis=1)
    var_r = var_range_m2.sum(axis=1) / 4.0
    sh = np.clip(s_eff[:, 0], -1.0, 1.0)
    sv = np.clip(s_eff[:, 1], -1.0, 1.0)
    cp = np.sqrt(np.maximum(1.0 - sh ** 2, 1e-12))
    ct = np.sqrt(np.maximum(1.0 - sv ** 2, 1e-12))
    p = l_m + paper_position(r, sh, sv)
    J = np.zeros((r.shape[0], 3, 3))  # d(x, y, z) / d(r, s_h, s_v)
    J[:, 0] = np.stack([sh * ct, r * ct, -r * sh * sv / ct], axis=-1)
    J[:, 1] = np.stack([cp * ct, -r * sh * ct / cp, -r * cp * sv / ct], axis=-1)
    J[:, 2] = np.stack([sv, np.zeros_like(r), r], axis=-1)
    D = np.stack([var_r, var_sin[:, 0], var_sin[:, 1]], axis=-1)
    return p, bmm(J * D[:, None, :], np.swapaxes(J, 1, 2))


def pose_from_anchor(anchor_in_body_m: np.ndarray, R_df_a: np.ndarray, cov_body_m2: np.ndarray | None = None,
                     attitude_sigma_rad: float = 0.0):
    """Eq. 13–15: ``p_drone^a = −R_df^a p_anch^df`` (anchor at the origin of ``a``, ``R_dw^a = I``).

    ``anchor_in_body_m (B, 3)``, ``R_df_a (B, 3, 3)``. Returns ``position (B, 3)`` and, if given a body-frame
    covariance ``(B, 3, 3)``, the anchor-frame covariance ``R (Σ + σ_att² [p]× [p]×ᵀ) Rᵀ``: an attitude error δθ
    (body frame, isotropic σ_att per axis) moves the position by ``R [p]× δθ``.
    """
    p = as_finite_array(anchor_in_body_m, "anchor_in_body_m", shape=(None, 3))
    R = as_finite_array(R_df_a, "R_df_a", shape=(p.shape[0], 3, 3))
    return _pose_from_anchor(p, R, cov_body_m2, attitude_sigma_rad)


def _pose_from_anchor(p: np.ndarray, R: np.ndarray, cov_body_m2: np.ndarray | None = None,
                             attitude_sigma_rad: float = 0.0):
    """:func:`pose_from_anchor` on inputs the caller has already checked (finite float arrays ``(B, 3)`` and
    ``(B, 3, 3)``)."""
    position = -np.einsum("bij,bj->bi", R, p)
    if cov_body_m2 is None:
        return position, None
    cov = np.array(cov_body_m2, dtype=float)
    if attitude_sigma_rad > 0:
        px = np.zeros((p.shape[0], 3, 3))
        px[:, 0, 1], px[:, 0, 2], px[:, 1, 2] = -p[:, 2], p[:, 1], -p[:, 0]
        px[:, 1, 0], px[:, 2, 0], px[:, 2, 1] = p[:, 2], -p[:, 1], p[:, 0]
        cov = cov + attitude_sigma_rad ** 2 * bmm(px, np.swapaxes(px, 1, 2))
    return position, bmm(bmm(R, cov), np.swapaxes(R, 1, 2))
