"""The site survey by flying: every anchor's position from pairs in which several anchors were seen together
(pure; the fixes come from :class:`mifly.core.site_localizer.SiteLocalizer`'s single-anchor fixes,
``SiteLocalizer.last_singles``).

A single-anchor fix of anchor k in pair i (attitude referred to the site frame) is ``f_ik = p_i − t_k + e_ik``
(``p_i`` the drone in the site frame, ``t_k`` the anchor's position, ``e_ik`` the fix's error with covariance
``C_ik``; hw_docs/site.md §5). Over all pairs the weighted least squares in the drone positions and the anchors'
positions, with the reference anchor's position fixed (it defines the site origin) —

    minimise Σ_i Σ_{k ∈ S_i} (f_ik + t_k − p_i)ᵀ C_ik⁻¹ (f_ik + t_k − p_i)

— is solved with the drone positions eliminated pair by pair (``W_i = Σ_k W_ik``, ``W = C⁻¹``): the normal
equations in the anchor positions are ``Σ_i [δ_kl W_ik − W_ik W_i⁻¹ W_il] t_l = −Σ_i [W_ik f_ik − W_ik W_i⁻¹ Σ_l W_il
f_il]``, their inverse the positions' covariance. A pair with one anchor says nothing about the anchors' relative
positions. An anchor never seen together (directly or through others) with the reference is not observable and is
reported so. The anchors' yaw is not observable from positions (and does not move a fix, §5): it is kept as given.

**What the stated covariance holds** (``SurveyResult.covariance_m2`` = random + attitude):

* *random*: the normal equations' inverse, scaled by the fit's residual χ² per degree of freedom when that exceeds
  1 (the fixes' covariances were optimistic by that factor; ``SurveyResult.scale``);
* *attitude* (systematic): every fix is the anchor seen in the body frame turned by the autopilot's attitude, so an
  attitude error ``ω`` (a small rotation, site axes) that stays the same over the flight turns every fix about its
  anchor: ``e_ik = ω × f_ik = ω × p_i − ω × t_k``. The first part moves the drone positions only; the second moves
  the solution exactly by ``ω × (t_k − t_ref)`` — a rigid rotation of the solved layout about the reference anchor
  that no number of pairs averages away. Its covariance is ``[Δt_k]× Σ_ω [Δt_k]×ᵀ`` with ``Δt_k = t_k − t_ref``
  and ``Σ_ω = diag(σ_tilt², σ_tilt², σ_yaw²)`` (``attitude_sigma_rad``: the attitude's constant error — the
  autopilot's level calibration, and its heading's offset from the site frame).

**Outliers**: a pair whose own χ² (3(n−1) degrees of freedom for its n anchors) exceeds the ``outlier_p``
quantile — a reflection taken for an anchor, say — is dropped and the solve repeated (``SurveyResult.pairs_rejected``).

**Observability** (``SurveyResult.observability``): per solved anchor, the principal axes of its random covariance
(σ along each, weakest first) and of the total; the normal matrix's condition number over all solved anchors.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["SurveyResult", "solve_anchor_positions", "attitude_covariance"]


@dataclass(frozen=True, eq=False)
class SurveyResult:
    """What :func:`solve_anchor_positions` found.

    Attributes:
        positions_m: {anchor id: (3,) site-frame position, m} for the reference and every observable anchor.
        covariance_m2: {anchor id: (3, 3) covariance, m²}: random + attitude (zeros for the reference).
        pairs_used: pairs with at least two anchors (after outliers were dropped).
        seen_with: {anchor id: {other id: pairs seen together}} (every pair with two or more anchors).
        unobservable: {anchor id: why} for anchors whose position the pairs do not fix.
        residual_chi2, dof: the fit's χ² and its degrees of freedom (≈ equal when the fixes' covariances are
            honest).
        covariance_random_m2: {anchor id: (3, 3)} the fit's part (scaled by ``scale``).
        covariance_attitude_m2: {anchor id: (3, 3)} the attitude's systematic part.
        scale: the factor the fit's covariance was multiplied by: max(1, χ²/dof).
        pairs_rejected: pairs dropped as outliers.
        condition: sqrt of the normal matrix's largest over smallest eigenvalue (1: every direction equally well
            determined; None when nothing was solved).
        observability: {anchor id: {"sigma_m": σ along the random covariance's principal axes, weakest first,
            "axes": the axes (unit vectors, rows), "total_sigma_m", "total_axes": the same for the total}}.
    """

    positions_m: dict
    covariance_m2: dict
    pairs_used: int
    seen_with: dict
    unobservable: dict
    residual_chi2: float
    dof: int
    covariance_random_m2: dict = field(default_factory=dict)
    covariance_attitude_m2: dict = field(default_factory=dict)
    scale: float = 1.0
    pairs_rejected: int = 0
    condition: float | None = None
    observability: dict = field(default_factory=dict)


def attitude_covariance(delta_m, sigma_tilt_rad: float, sigma_yaw_rad: float) -> np.ndarray:
    """(3, 3) covariance, m², of ``ω × delta_m`` for an attitude error ``ω`` with σ ``sigma_tilt_rad`` about each
    horizontal site axis and ``sigma_yaw_rad`` about the vertical: the survey's error in an anchor ``delta_m``
    (3,) m from the reference (module docstring)."""
    d = np.asarray(delta_m, dtype=float)
    if d.shape != (3,) or not np.isfinite(d).all():
        raise ValueError(f"delta_m must be 3 finite numbers, got {delta_m!r}")
    # ω × d = −[d]× ω
    X = np.array([[0.0, -d[2], d[1]], [d[2], 0.0, -d[0]], [-d[1], d[0], 0.0]])
    S = np.diag([sigma_tilt_rad ** 2, sigma_tilt_rad ** 2, sigma_yaw_rad ** 2])
    return X @ S @ X.T


def _check_sigma(attitude_sigma_rad) -> tuple[float, float]:
    try:
        t, y = (float(v) for v in attitude_sigma_rad)
    except (TypeError, ValueError):
        raise ValueError(f"attitude_sigma_rad must be (tilt, yaw) in rad, got {attitude_sigma_rad!r}") from None
    if not (np.isfinite(t) and np.isfinite(y) and 0.0 <= t <= 0.5 and 0.0 <= y <= 0.5):
        raise ValueError(f"attitude_sigma_rad must be (tilt, yaw) within [0, 0.5] rad, got {attitude_sigma_rad!r}")
    return t, y


def _principal(c: np.ndarray) -> tuple[list, list]:
    w, v = np.linalg.eigh(0.5 * (c + c.T))
    order = np.argsort(w)[::-1]  # weakest (largest variance) first
    return ([float(np.sqrt(max(w[i], 0.0))) for i in order],
            [[float(x) for x in v[:, i] * (1.0 if v[np.argmax(np.abs(v[:, i])), i] >= 0 else -1.0)] for i in order])


def _solve(used: list, linked: set, reference_id: str, t_ref: np.ndarray, unknown: list):
    """Normal equations over ``used`` pairs; returns ``(positions, Ninv, N, per-pair χ² (with dof))``."""
    idx = {k: n for n, k in enumerate(unknown)}
    m = len(unknown)
    N = np.zeros((3 * m, 3 * m))
    b = np.zeros(3 * m)
    for p in used:
        ks = [k for k in p if k in linked]
        if len(ks) < 2:
            continue
        W = {k: np.linalg.inv(p[k][1]) for k in ks}
        Wi_inv = np.linalg.inv(sum(W.values()))
        sum_wf = sum(W[k] @ p[k][0] for k in ks)
        # t_ref enters as a known term: move it to the right-hand side
        for k in ks:
            rhs_k = -(W[k] @ p[k][0] - W[k] @ Wi_inv @ sum_wf)
            for j in ks:
                blk = (W[k] if j == k else 0.0) - W[k] @ Wi_inv @ W[j]
                if j == reference_id:
                    rhs_k = rhs_k - blk @ t_ref
                elif k != reference_id:
                    N[3 * idx[k]:3 * idx[k] + 3, 3 * idx[j]:3 * idx[j] + 3] += blk
            if k != reference_id:
                b[3 * idx[k]:3 * idx[k] + 3] += rhs_k
    positions = {reference_id: t_ref.copy()}
    Ninv = np.zeros((0, 0))
    if m:
        Ninv = np.linalg.inv(N)
        t = Ninv @ b
        for k, n in idx.items():
            positions[k] = t[3 * n:3 * n + 3]
    per_pair = []
    for p in used:
        ks = [k for k in p if k in positions]
        if len(ks) < 2:
            per_pair.append((0.0, 0))
            continue
        W = {k: np.linalg.inv(p[k][1]) for k in ks}
        g = {k: p[k][0] + positions[k] for k in ks}
        pi = np.linalg.inv(sum(W.values())) @ sum(W[k] @ g[k] for k in ks)
        per_pair.append((float(sum((g[k] - pi) @ W[k] @ (g[k] - pi) for k in ks)), 3 * (len(ks) - 1)))
    return positions, Ninv, N, per_pair


def solve_anchor_positions(pairs: list, reference_id: str, reference_position_m, anchor_ids: list, *,
                           attitude_sigma_rad=(0.0, 0.0), scale_by_residuals: bool = True,
                           outlier_p: float | None = 0.9999) -> SurveyResult:
    """Anchor positions from pairs of single-anchor fixes (module docstring).

    Args:
        pairs: one ``{anchor id: (f (3,), C (3, 3))}`` per frame pair: each detected anchor's fix (site axes, the
            anchor at the origin — ``PoseFix.position_m`` of that anchor's localizer) and its covariance, m, m².
        reference_id: the anchor whose position is given (the site origin's definition).
        reference_position_m: (3,) its site-frame position, m.
        anchor_ids: every anchor to solve for.
        attitude_sigma_rad: ``(tilt, yaw)``: 1-σ of the attitude's error that stays constant over the flights, rad
            (about each horizontal axis, and about the vertical); (0, 0) leaves the systematic part out.
        scale_by_residuals: multiply the fit's covariance by max(1, χ²/dof).
        outlier_p: drop pairs whose own χ² exceeds this quantile (None: keep every pair).
    """
    from scipy.stats import chi2

    ids = list(anchor_ids)
    if reference_id not in ids:
        raise ValueError(f"reference_id {reference_id!r} is not one of the anchors ({', '.join(ids)})")
    t_ref = np.asarray(reference_position_m, dtype=float)
    if t_ref.shape != (3,) or not np.isfinite(t_ref).all():
        raise ValueError(f"reference_position_m must be 3 finite numbers, got {reference_position_m!r}")
    sig_tilt, sig_yaw = _check_sigma(attitude_sigma_rad)
    if outlier_p is not None and not (isinstance(outlier_p, float) and 0.9 <= outlier_p < 1.0):
        raise ValueError(f"outlier_p must be None or a float within [0.9, 1), got {outlier_p!r}")
    seen = {k: {j: 0 for j in ids if j != k} for k in ids}
    used = []
    for n, p in enumerate(pairs):
        if not isinstance(p, dict):
            raise ValueError(f"pairs[{n}] must be a mapping of anchor id to (fix, covariance)")
        bad = set(p) - set(ids)
        if bad:
            raise ValueError(f"pairs[{n}] names anchors not in anchor_ids: {', '.join(sorted(bad))}")
        if len(p) < 2:
            continue
        ks = sorted(p, key=ids.index)
        entry = {}
        for k in ks:
            f, c = (np.asarray(v, dtype=float) for v in p[k])
            if f.shape != (3,) or c.shape != (3, 3) or not (np.isfinite(f).all() and np.isfinite(c).all()):
                raise ValueError(f"pairs[{n}][{k!r}] must be (fix (3,), covariance (3, 3)), finite")
            entry[k] = (f, c)
        for k in ks:
            for j in ks:
                if j != k:
                    seen[k][j] += 1
        used.append(entry)
    # observability: connected to the reference through anchors seen together
    linked, frontier = {reference_id}, [reference_id]
    while frontier:
        k = frontier.pop()
        for j, cnt in seen[k].items():
            if cnt and j not in linked:
                linked.add(j)
                frontier.append(j)
    unobs = {k: f"never seen in one pair with {reference_id} or an anchor linked to it" for k in ids
             if k not in linked}
    unknown = [k for k in ids if k in linked and k != reference_id]
    rejected = 0
    for _ in range(10):
        positions, Ninv, N, per_pair = _solve(used, linked, reference_id, t_ref, unknown)
        if outlier_p is None or not unknown:
            break
        keep = [p for p, (x2, d) in zip(used, per_pair) if d == 0 or x2 <= float(chi2.ppf(outlier_p, d))]
        if len(keep) == len(used):
            break
        rejected += len(used) - len(keep)
        used = keep
    chi2_total = float(sum(x2 for x2, _ in per_pair))
    dof = max(int(sum(d for _, d in per_pair)) - 3 * len(unknown), 0)
    scale = max(1.0, chi2_total / dof) if (scale_by_residuals and dof > 0) else 1.0
    cov, cov_r, cov_a, obs = {reference_id: np.zeros((3, 3))}, {reference_id: np.zeros((3, 3))}, \
        {reference_id: np.zeros((3, 3))}, {}
    for n, k in enumerate(unknown):
        c = Ninv[3 * n:3 * n + 3, 3 * n:3 * n + 3] * scale
        c = 0.5 * (c + c.T)
        ca = attitude_covariance(positions[k] - t_ref, sig_tilt, sig_yaw)
        cov_r[k], cov_a[k], cov[k] = c, ca, c + ca
        s_r, ax_r = _principal(c)
        s_t, ax_t = _principal(c + ca)
        obs[k] = {"sigma_m": s_r, "axes": ax_r, "total_sigma_m": s_t, "total_axes": ax_t}
    condition = None
    if unknown:
        w = np.linalg.eigvalsh(0.5 * (N + N.T))
        condition = float(np.sqrt(w.max() / w.min())) if w.min() > 0 else float("inf")
    seen_all = seen
    return SurveyResult(positions_m=positions, covariance_m2=cov, pairs_used=len(used), seen_with=seen_all,
                        unobservable=unobs, residual_chi2=chi2_total, dof=dof, covariance_random_m2=cov_r,
                        covariance_attitude_m2=cov_a, scale=scale, pairs_rejected=rejected, condition=condition,
                        observability=obs)
