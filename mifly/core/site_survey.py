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
quantile — a reflection taken for an anchor, say — is dropped and the solve repeated (``SurveyResult.pairs_rejected``)
— unless most pairs would go: then the fixes' covariances are optimistic throughout, and the χ²/dof scale says so.

**The attitude's constant error solved** (``estimate_attitude``, the default): rather than only adding the rigid
rotation above to the covariance, the offset ``θ = (e_roll, e_pitch, δψ)`` — a level error about the body's x and
y axes, ``ω_i = R_i (e_roll, e_pitch, 0) + δψ ẑ`` in pair i with the pair's reported attitude ``R_i`` — is a
parameter of the least squares, ``f̂_ik = p_i − t_k − [f̂_ik]× ω_i``, with ``attitude_sigma_rad`` its prior. Where
the flight does not inform it (a constant heading: ``ω`` constant, exactly a rotation of the layout) the prior
carries through and the covariance is the rigid one; where the drone turns, the level error's heading-dependent part
is seen. ``covariance_attitude_m2`` is then the total minus the covariance with ``θ`` known.

**The site's axes** (``align_id``): without it the horizontal axes are the autopilot's heading referred to the site,
and the heading offset's σ turns the layout (σ ≈ σ_yaw × the distance). With it the axes are the anchors': the
horizontal bearing from the reference to ``align_id`` is the prior's (a constraint; that anchor's offset across
the bearing has σ 0 by definition), and ``δψ`` — the autopilot's heading offset from that frame — is solved from the
fixes (``attitude_offset_rad``). The vertical is always gravity as the autopilot sees it: the level error is not a
choice of axes, and a flight facing one wall cannot see its constant part (σ_z ≈ σ_tilt × the distance).

**Correlated fixes** (``correlated``): successive pairs see the same clutter, multipath and neighbour's echo from
nearly the same place, so their errors are not independent. The fit's information is divided by the residuals'
integrated autocorrelation time (per anchor and axis, the largest; summed while the correlation exceeds its 2-σ
noise level: ``SurveyResult.correlation_time``), as well as by the χ²/dof scale.

**Observability** (``SurveyResult.observability``): per solved anchor, the principal axes of its random covariance
(σ along each, weakest first) and of the total; the normal matrix's condition number over all solved anchors.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["SurveyResult", "solve_anchor_positions", "attitude_covariance", "ATTITUDE_MODES"]

#: What :func:`solve_anchor_positions` may solve of the attitude's constant error (``estimate_attitude``).
ATTITUDE_MODES = ("heading", "all", "none")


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
    correlation_time: float = 1.0
    attitude_offset_rad: np.ndarray = field(default_factory=lambda: np.zeros(3))
    attitude_offset_covariance_rad2: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))
    attitude_estimated: bool = False
    aligned_to: str | None = None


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


def _cross(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def _attitude_columns(f: np.ndarray, R: np.ndarray | None, which: list) -> np.ndarray:
    """(3, len(which)) ∂f̂/∂θ for the attitude offset θ = (body roll error, body pitch error, heading offset):
    ``f̂ = f − [f̂]× ω`` with ``ω = R e_b + δψ ẑ`` (``e_b = (θ0, θ1, 0)``; R the pair's reported attitude, the
    identity when not given)."""
    Rm = np.eye(3) if R is None else R
    B = np.column_stack([Rm[:, 0], Rm[:, 1], np.array([0.0, 0.0, 1.0])])[:, which]
    return -_cross(f) @ B


def _tau(series: list, max_lag: int = 50) -> float:
    """Integrated autocorrelation time of a residual series (1 for independent terms): ``1 + 2 Σ ρ(lag)`` summed
    while ``ρ`` stays above its 2-σ noise level ``2/√n`` (a lag whose correlation the series cannot tell from
    zero ends the sum)."""
    x = np.asarray(series, dtype=float)
    n = x.size
    if n < 8:
        return 1.0
    x = x - x.mean()
    v = float(x @ x)
    if v <= 0:
        return 1.0
    tau, lim = 1.0, 2.0 / np.sqrt(n)
    for lag in range(1, min(max_lag, n // 4) + 1):
        rho = float(x[:-lag] @ x[lag:]) / v
        if rho < lim:
            break
        tau += 2.0 * rho
    return tau


def _solve(used: list, linked: set, reference_id: str, t_ref: np.ndarray, unknown: list, theta_idx: list,
           theta_prior_var: np.ndarray, constraint, data_scale: float = 1.0, lin: list | None = None):
    """Weighted least squares in the anchors' positions (``unknown``) and the attitude offset's components
    ``theta_idx``, the drone positions eliminated pair by pair; the data's information divided by ``data_scale``,
    the attitude offset's prior added, ``constraint`` ``(c (n,), d)``: ``c·x = d`` (or None). Returns
    ``(positions, theta, cov (n, n), N_data, per-pair χ², per-pair residuals, per-pair fitted p_i − t_k)``.
    ``lin``: per pair ``{k: p_i − t_k}`` of a previous solve, where the attitude's columns are evaluated (the
    measured fix there would let its own noise break the exact equivalence of a constant heading offset and a
    turned layout, and so invent information about it)."""
    idx = {k: n for n, k in enumerate(unknown)}
    m, q = len(unknown), len(theta_idx)
    n = 3 * m + q
    N = np.zeros((n, n))
    b = np.zeros(n)
    prepared = []
    for i, p in enumerate(used):
        ks = [k for k in p if k in linked]
        if len(ks) < 2:
            prepared.append(None)
            continue
        rows = []
        for k in ks:
            f, C, R = p[k]
            W = np.linalg.inv(C)
            H = np.zeros((3, n))
            y = f.copy()
            if k == reference_id:
                y = y + t_ref
            else:
                H[:, 3 * idx[k]:3 * idx[k] + 3] = -np.eye(3)
            if q:
                f_lin = f if (lin is None or not lin[i] or k not in lin[i]) else lin[i][k]
                H[:, 3 * m:] = _attitude_columns(f_lin, R, theta_idx)
            rows.append((k, W, H, y))
        Wi_inv = np.linalg.inv(sum(r[1] for r in rows))
        WH = sum(W @ H for _, W, H, _ in rows)
        Wy = sum(W @ y for _, W, _, y in rows)
        N += sum(H.T @ W @ H for _, W, H, _ in rows) - WH.T @ Wi_inv @ WH
        b += sum(H.T @ W @ y for _, W, H, y in rows) - WH.T @ Wi_inv @ Wy
        prepared.append((rows, Wi_inv))
    N_data = N.copy()
    A = N / data_scale
    bb = b / data_scale
    for j in range(q):
        A[3 * m + j, 3 * m + j] += 1.0 / theta_prior_var[j]
    if constraint is not None:
        c, d = constraint
        K = np.zeros((n + 1, n + 1))
        K[:n, :n], K[:n, n], K[n, :n] = A, c, c
        Kinv = np.linalg.inv(K)
        x = Kinv @ np.concatenate([bb, [d]])
        x, cov = x[:n], Kinv[:n, :n]
    else:
        cov = np.linalg.inv(A) if n else np.zeros((0, 0))
        x = cov @ bb if n else np.zeros(0)
    positions = {reference_id: t_ref.copy()}
    for k, j in idx.items():
        positions[k] = x[3 * j:3 * j + 3]
    per_pair, resid, fitted = [], [], []
    for prep in prepared:
        if prep is None:
            per_pair.append((0.0, 0))
            resid.append({})
            fitted.append({})
            continue
        rows, Wi_inv = prep
        g = {k: y - H @ x for k, W, H, y in rows}
        pi = Wi_inv @ sum(W @ g[k] for k, W, _, _ in rows)
        per_pair.append((float(sum((g[k] - pi) @ W @ (g[k] - pi) for k, W, _, _ in rows)), 3 * (len(rows) - 1)))
        resid.append({k: (g[k] - pi) / np.sqrt(np.diag(np.linalg.inv(W))) for k, W, _, _ in rows})
        fitted.append({k: pi - positions[k] for k, _, _, _ in rows})
    return positions, x[3 * m:], cov, N_data, per_pair, resid, fitted


def _batch_factor(used: list, linked: set, reference_id: str, t_ref: np.ndarray, unknown: list, scale: float,
                  blocks: int = 8, min_pairs: int = 15) -> float:
    """How much more the solution scatters between consecutive blocks of the pairs than their stated covariances
    say (batch means): the pairs cut into up to ``blocks`` runs of at least ``min_pairs``, the anchors solved from
    each alone (the attitude's constant error, common to all, left out), and ``Σ_b (x_b − x̄)ᵀ C_b⁻¹ (x_b − x̄)``
    over its degrees of freedom (x̄ the information-weighted mean), divided by the χ²/dof ``scale`` already applied
    — errors that stay correlated for seconds, or change with where the drone is in the figure, show here where
    the lag correlation of the residuals misses them. 1 when there are too few pairs for two blocks."""
    B = min(blocks, len(used) // min_pairs)
    if B < 2:
        return 1.0
    m = len(unknown)
    xs, infos = [], []
    for chunk in np.array_split(np.arange(len(used)), B):
        sub = [used[i] for i in chunk]
        seen = {k for p in sub for k in p if len(p) >= 2}
        if not set(unknown) <= seen:
            return 1.0
        try:
            positions, _, cov, _, _, _, _ = _solve(sub, linked, reference_id, t_ref, unknown, [], np.zeros(0), None)
        except np.linalg.LinAlgError:
            return 1.0
        xs.append(np.concatenate([positions[k] for k in unknown]))
        infos.append(np.linalg.inv(cov))
    I_sum = sum(infos)
    xbar = np.linalg.solve(I_sum, sum(I @ x for I, x in zip(infos, xs)))
    stat = sum(float((x - xbar) @ I @ (x - xbar)) for I, x in zip(infos, xs)) / (3 * m * (B - 1))
    return max(1.0, stat / scale)


def _screen(used: list, linked: set, limit: float) -> list:
    """The pairs left after a robust first look: for every two anchors seen together, the difference of their
    fixes in each pair is the difference of their positions (plus noise); a pair whose difference lies further
    from the median over all pairs than ``limit`` (a χ²(3) quantile) in its own covariance — that limit widened by
    the median of those distances over its χ²(3) median, when the covariances are optimistic throughout — is
    dropped (a reflection or another anchor's sideband taken for an anchor). A least squares fit pulled by a few
    such pairs would not find them."""
    diffs: dict = {}
    for i, p in enumerate(used):
        ks = [k for k in p if k in linked]
        for a in range(len(ks)):
            for b in range(a + 1, len(ks)):
                (fa, ca, _), (fb, cb, _) = p[ks[a]], p[ks[b]]
                diffs.setdefault((ks[a], ks[b]), []).append((i, fa - fb, ca + cb))
    bad = set()
    for items in diffs.values():
        if len(items) < 5:
            continue
        med = np.median(np.array([d for _, d, _ in items]), axis=0)
        m2 = np.array([float((d - med) @ np.linalg.solve(c, d - med)) for _, d, c in items])
        widen = max(1.0, float(np.median(m2)) / 2.366)  # 2.366: the median of χ²(3)
        bad.update(i for (i, _, _), x in zip(items, m2) if x > limit * widen)
    return [p for i, p in enumerate(used) if i not in bad]


def _solve_twice(used, linked, reference_id, t_ref, unknown, theta_idx, *args, **kw):
    """:func:`_solve`, then again with the attitude's columns at the first solve's fitted geometry."""
    out = _solve(used, linked, reference_id, t_ref, unknown, theta_idx, *args, **kw)
    if not theta_idx:  # no attitude parameter: linear already
        return out[:6]
    return _solve(used, linked, reference_id, t_ref, unknown, theta_idx, *args, **kw, lin=out[6])[:6]


def solve_anchor_positions(pairs: list, reference_id: str, reference_position_m, anchor_ids: list, *,
                           attitude_sigma_rad=(0.0, 0.0), scale_by_residuals: bool = True,
                           outlier_p: float | None = 0.9999, estimate_attitude: str = "heading",
                           align_id: str | None = None, align_position_m=None,
                           correlated: bool = True) -> SurveyResult:
    """Anchor positions from pairs of single-anchor fixes (module docstring).

    Args:
        pairs: one ``{anchor id: (f (3,), C (3, 3)[, R (3, 3)])}`` per frame pair, in time order: each detected
            anchor's fix (site axes, the anchor at the origin — ``PoseFix.position_m`` of that anchor's localizer),
            its covariance, m, m², and optionally the attitude ``R_df^s`` the fix was turned by
            (``PoseFix.R_df_a``; without it the drone is taken as level and facing +y).
        reference_id: the anchor whose position is given (the site origin's definition).
        reference_position_m: (3,) its site-frame position, m.
        anchor_ids: every anchor to solve for.
        attitude_sigma_rad: ``(tilt, yaw)``: 1-σ of the attitude's error that stays constant over the flights, rad
            (the level error about each body axis, and the heading's offset from the site frame); (0, 0) leaves it
            out.
        scale_by_residuals: multiply the fit's covariance by max(1, χ²/dof).
        outlier_p: drop pairs whose own χ² exceeds this quantile (None: keep every pair).
        estimate_attitude: which part of the attitude's constant error is solved with the anchors (its σ above
            the prior): "heading" (the default: the heading offset, which only the aligned frame can see — without
            ``align_id`` it is a rotation of the whole layout and its prior passes through), "all" (also the level
            error about the body's x and y axes, from how the fixes change as the drone turns) or "none"; what is not
            solved is added as the rigid rotation ``[Δt]× Σ_ω [Δt]×ᵀ``.
        align_id, align_position_m: the site frame's horizontal axes are defined by the anchors: the horizontal
            bearing from the reference to ``align_id`` is kept as it is in ``align_position_m`` (its prior
            position); the autopilot's heading offset is then solved (``SurveyResult.attitude_offset_rad[2]``).
            None: the site's axes are the autopilot's (its heading referred to the site), with the σ above.
        correlated: multiply the fit's covariance by the residuals' integrated autocorrelation time (successive
            pairs' fixes are not independent: the same clutter, multipath and neighbour's echo at nearly the same
            place).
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
    u_align = None
    if align_id is not None:
        if align_id not in ids or align_id == reference_id:
            raise ValueError(f"align_id {align_id!r} must be one of the anchors other than the reference "
                             f"{reference_id!r} ({', '.join(ids)})")
        ap = np.asarray(align_position_m if align_position_m is not None else [np.nan] * 3, dtype=float)
        if ap.shape != (3,) or not np.isfinite(ap).all():
            raise ValueError(f"align_position_m must be 3 finite numbers, got {align_position_m!r}")
        h = (ap - t_ref)[:2]
        if np.linalg.norm(h) < 0.1:
            raise ValueError(f"align_position_m: anchor {align_id} is {np.linalg.norm(h):.3f} m from the reference "
                             "horizontally: too close to define the site's axes (at least 0.1 m)")
        u_align = np.array([-h[1], h[0], 0.0]) / np.linalg.norm(h)  # horizontal, across the bearing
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
            v = p[k]
            if not isinstance(v, (tuple, list)) or len(v) not in (2, 3):
                raise ValueError(f"pairs[{n}][{k!r}] must be (fix (3,), covariance (3, 3)[, attitude (3, 3)])")
            f, c = (np.asarray(x, dtype=float) for x in v[:2])
            R = None if len(v) == 2 or v[2] is None else np.asarray(v[2], dtype=float)
            if f.shape != (3,) or c.shape != (3, 3) or not (np.isfinite(f).all() and np.isfinite(c).all()) or \
                    (R is not None and (R.shape != (3, 3) or not np.isfinite(R).all())):
                raise ValueError(f"pairs[{n}][{k!r}] must be (fix (3,), covariance (3, 3)[, attitude (3, 3)]), "
                                 "finite")
            entry[k] = (f, c, R)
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
    m = len(unknown)
    theta_idx, prior_var = [], []
    if estimate_attitude not in ATTITUDE_MODES:
        raise ValueError(f"estimate_attitude must be one of {', '.join(ATTITUDE_MODES)}, got {estimate_attitude!r}")
    wanted = {"none": (), "heading": (2,), "all": (0, 1, 2)}[estimate_attitude]
    if m:
        for j, s in enumerate((sig_tilt, sig_tilt, sig_yaw)):
            if s > 0 and j in wanted:
                theta_idx.append(j)
                prior_var.append(s * s)
    prior_var = np.array(prior_var)
    q = len(theta_idx)
    constraint = None
    if u_align is not None and align_id in unknown:
        c = np.zeros(3 * m + q)
        c[3 * unknown.index(align_id):3 * unknown.index(align_id) + 3] = u_align
        constraint = (c, float(u_align @ t_ref))
    rejected = 0
    if outlier_p is not None and unknown:
        n_before = len(used)
        used = _screen(used, linked, float(chi2.ppf(outlier_p, 3)))
        rejected += n_before - len(used)
    for _ in range(10):
        positions, theta, cov, N_data, per_pair, resid = _solve_twice(used, linked, reference_id, t_ref, unknown,
                                                                theta_idx, prior_var, constraint)
        if outlier_p is None or not unknown:
            break
        keep = [p for p, (x2, d) in zip(used, per_pair) if d == 0 or x2 <= float(chi2.ppf(outlier_p, d))]
        if len(keep) == len(used) or 2 * len(keep) < len(used):
            break  # nothing to drop, or most pairs fail: the fixes' covariances are optimistic (χ²/dof scales them)
        rejected += len(used) - len(keep)
        used = keep
    chi2_total = float(sum(x2 for x2, _ in per_pair))
    n_par = 3 * m + q - (0 if constraint is None else 1)
    dof = max(int(sum(d for _, d in per_pair)) - n_par, 0)
    scale = max(1.0, chi2_total / dof) if (scale_by_residuals and dof > 0) else 1.0
    tau = 1.0
    if correlated and unknown:
        for k in linked:
            for axis in range(3):
                series = [r[k][axis] for r in resid if k in r]
                tau = max(tau, _tau(series))
        tau = max(tau, _batch_factor(used, linked, reference_id, t_ref, unknown, scale))
    if unknown and scale * tau > 1.0:  # the data's information, not the attitude prior's, is what was optimistic
        positions, theta, cov, N_data, _, _ = _solve_twice(used, linked, reference_id, t_ref, unknown, theta_idx,
                                                     prior_var, constraint, data_scale=scale * tau)
    # the part the attitude adds: the positions' covariance with the attitude offset known, against the total
    cov_t_given = np.zeros((3 * m, 3 * m))
    if unknown:
        A = N_data[:3 * m, :3 * m] / (scale * tau)
        if constraint is not None:
            c = constraint[0][:3 * m]
            K = np.zeros((3 * m + 1, 3 * m + 1))
            K[:3 * m, :3 * m], K[:3 * m, 3 * m], K[3 * m, :3 * m] = A, c, c
            cov_t_given = np.linalg.inv(K)[:3 * m, :3 * m]
        else:
            cov_t_given = np.linalg.inv(A)
    cov_all, cov_r, cov_a, obs = {reference_id: np.zeros((3, 3))}, {reference_id: np.zeros((3, 3))}, \
        {reference_id: np.zeros((3, 3))}, {}
    for n, k in enumerate(unknown):
        sl = slice(3 * n, 3 * n + 3)
        cr = 0.5 * (cov_t_given[sl, sl] + cov_t_given[sl, sl].T)
        ct = 0.5 * (cov[sl, sl] + cov[sl, sl].T)
        ca = ct - cr  # what the solved part of the attitude's error adds (zero when none is solved)
        # the part not solved: a rigid rotation about the reference (the aligned frame has no heading freedom)
        rigid = attitude_covariance(positions[k] - t_ref, 0.0 if 0 in theta_idx else sig_tilt,
                                    0.0 if (2 in theta_idx or constraint is not None) else sig_yaw)
        ca, ct = ca + rigid, ct + rigid
        cov_r[k], cov_a[k], cov_all[k] = cr, ca, ct
        s_r, ax_r = _principal(cr)
        s_t, ax_t = _principal(ct)
        obs[k] = {"sigma_m": s_r, "axes": ax_r, "total_sigma_m": s_t, "total_axes": ax_t}
    condition = None
    if unknown:
        w = np.linalg.eigvalsh(0.5 * (N_data[:3 * m, :3 * m] + N_data[:3 * m, :3 * m].T))
        condition = float(np.sqrt(w.max() / w.min())) if w.min() > 0 else float("inf")
    offset = np.zeros(3)
    offset_cov = np.diag([sig_tilt ** 2, sig_tilt ** 2, sig_yaw ** 2])
    if q:
        offset[theta_idx] = theta
        cth = cov[3 * m:, 3 * m:]
        for a_, ja in enumerate(theta_idx):
            for b_, jb in enumerate(theta_idx):
                offset_cov[ja, jb] = cth[a_, b_]
    return SurveyResult(positions_m=positions, covariance_m2=cov_all, pairs_used=len(used), seen_with=seen,
                        unobservable=unobs, residual_chi2=chi2_total, dof=dof, covariance_random_m2=cov_r,
                        covariance_attitude_m2=cov_a, scale=scale, pairs_rejected=rejected, condition=condition,
                        observability=obs, correlation_time=tau, attitude_offset_rad=offset,
                        attitude_offset_covariance_rad2=offset_cov, attitude_estimated=bool(q),
                        aligned_to=align_id if constraint is not None else None)
