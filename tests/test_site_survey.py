"""The site survey solve (mifly.core.site_survey): exact on noise-free fixes, honest covariance under noise,
unobservable anchors named, bad input refused."""
from __future__ import annotations

import numpy as np
import pytest

from mifly.core.site_survey import solve_anchor_positions

TRUE = {"A": np.array([0.0, 0.0, 0.0]), "B": np.array([3.0, 0.2, 0.1]), "C": np.array([6.1, -0.1, 0.0])}


def _pairs(rng, n, noise, covis=(("A", "B"), ("B", "C"), ("A",), ("C",), ("A", "B", "C"))):
    pairs = []
    for i in range(n):
        who = covis[i % len(covis)]
        p = np.array([rng.uniform(-1, 7), rng.uniform(-3, -1.5), rng.uniform(-0.5, 0.5)])
        pair = {}
        for k in who:
            A = rng.normal(size=(3, 3)) * 0.02 + np.diag([0.02, 0.01, 0.03])
            C = A @ A.T + np.eye(3) * 1e-5
            e = np.linalg.cholesky(C) @ rng.standard_normal(3) if noise else np.zeros(3)
            pair[k] = (p - TRUE[k] + e, C)
        pairs.append(pair)
    return pairs


def test_noise_free_fixes_give_the_anchors_exactly():
    r = solve_anchor_positions(_pairs(np.random.default_rng(1), 40, False), "A", TRUE["A"], ["A", "B", "C"])
    for k in TRUE:
        np.testing.assert_allclose(r.positions_m[k], TRUE[k], atol=1e-9)
    assert r.unobservable == {} and r.pairs_used == 24 and r.residual_chi2 < 1e-12
    assert r.seen_with["A"] == {"B": 16, "C": 8}


def test_covariance_is_honest_under_noise():
    rng = np.random.default_rng(2)
    nees, chi2_dof = [], []
    for _ in range(200):
        r = solve_anchor_positions(_pairs(rng, 30, True), "A", TRUE["A"], ["A", "B", "C"])
        for k in ("B", "C"):
            e = r.positions_m[k] - TRUE[k]
            nees.append(float(e @ np.linalg.solve(r.covariance_m2[k], e)))
        chi2_dof.append(r.residual_chi2 / r.dof)
    assert 2.6 < np.mean(nees) < 3.4  # χ²(3): mean 3
    assert 0.9 < np.mean(chi2_dof) < 1.1


def test_an_anchor_never_seen_with_the_others_is_unobservable():
    pairs = _pairs(np.random.default_rng(3), 30, True, covis=(("A", "B"), ("C",)))
    r = solve_anchor_positions(pairs, "A", TRUE["A"], ["A", "B", "C"])
    assert set(r.positions_m) == {"A", "B"} and "C" in r.unobservable and "never seen in one pair with A" in \
        r.unobservable["C"]


@pytest.mark.parametrize("kw, msg", [
    (dict(reference_id="Z"), "reference_id 'Z' is not one of the anchors"),
    (dict(reference_position_m=[0, 0]), "reference_position_m must be 3 finite numbers"),
    (dict(pairs=[{"Q": (np.zeros(3), np.eye(3))}]), r"pairs\[0\] names anchors not in anchor_ids: Q"),
    (dict(pairs=[[1, 2]]), r"pairs\[0\] must be a mapping"),
])
def test_bad_input_is_named(kw, msg):
    args = dict(pairs=[], reference_id="A", reference_position_m=[0, 0, 0], anchor_ids=["A", "B"])
    args.update(kw)
    with pytest.raises(ValueError, match=msg):
        solve_anchor_positions(**args)
