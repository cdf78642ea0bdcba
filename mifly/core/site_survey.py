"""The site survey by flying: every anchor's position from pairs in which several anchors were seen together
(pure; the fixes come from :class:`mifly.core.site_localizer.SiteLocalizer`'s single-anchor fixes).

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
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["SurveyResult", "solve_anchor_positions"]


@dataclass(frozen=True, eq=False)
class SurveyResult:
    """What :func:`solve_anchor_positions` found.

    Attributes:
        positions_m: {anchor id: (3,) site-frame position, m} for the reference and every observable anchor.
        covariance_m2: {anchor id: (3, 3) covariance, m²} (zeros for the reference).
        pairs_used: pairs with at least two anchors.
        seen_with: {anchor id: {other id: pairs seen together}}.
        unobservable: {anchor id: why} for anchors whose position the pairs do not fix.
        residual_chi2, dof: the fit's χ² and its degrees of freedom (≈ equal when the fixes' covariances are
            honest).
    """

    positions_m: dict
    covariance_m2: dict
    pairs_used: int
    seen_with: dict
    unobservable: dict
    residual_chi2: float
    dof: int


def solve_anchor_positions(pairs: list, reference_id: str, reference_position_m, anchor_ids: list) -> SurveyResult:
    """Anchor positions from pairs of single-anchor fixes (module docstring).

    Args:
        pairs: one ``{anchor id: (f (3,), C (3, 3))}`` per frame pair: each detected anchor's fix (site axes, the
            anchor at the origin — ``PoseFix.position_m`` of that anchor's localizer) and its covariance, m, m².
        reference_id: the anchor whose position is given (the site origin's definition).
        reference_position_m: (3,) its site-frame position, m.
        anchor_ids: every anchor to solve for.
    """
    ids = list(anchor_ids)
    if reference_id not in ids:
        raise ValueError(f"reference_id {reference_id!r} is not one of the anchors ({', '.join(ids)})")
    t_ref = np.asarray(reference_position_m, dtype=float)
    if t_ref.shape != (3,) or not np.isfinite(t_ref).all():
        raise ValueError(f"reference_position_m must be 3 finite numbers, got {reference_position_m!r}")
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
        for k in ks:
            for j in ks:
                if j != k:
                    seen[k][j] += 1
        used.append({k: (np.asarray(p[k][0], dtype=float), np.asarray(p[k][1], dtype=float)) for k in ks})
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
    cov = {reference_id: np.zeros((3, 3))}
    chi2 = 0.0
    dof = 0
    if m:
        Ninv = np.linalg.inv(N)
        t = Ninv @ b
        for k, n in idx.items():
            positions[k] = t[3 * n:3 * n + 3]
            c = Ninv[3 * n:3 * n + 3, 3 * n:3 * n + 3]
            cov[k] = 0.5 * (c + c.T)
    for p in used:
        ks = [k for k in p if k in positions]
        if len(ks) < 2:
            continue
        W = {k: np.linalg.inv(p[k][1]) for k in ks}
        g = {k: p[k][0] + positions[k] for k in ks}
        pi = np.linalg.inv(sum(W.values())) @ sum(W[k] @ g[k] for k in ks)
        chi2 += float(sum((g[k] - pi) @ W[k] @ (g[k] - pi) for k in ks))
        dof += 3 * (len(ks) - 1)
    dof -= 3 * m
    return SurveyResult(positions_m=positions, covariance_m2=cov, pairs_used=len(used), seen_with=seen,
                        unobservable=unobs, residual_chi2=chi2, dof=max(dof, 0))
