"""Site scenarios (mifly.sim.site_scenarios): the corridor, the L-shaped hall and the two docking pads — sites the
planner's frequencies and `mifly site check` accept, worlds in which each anchor has its own clutter and multipath,
flights that stay in the flight volume, and a short flight through each localized over its anchors."""
from __future__ import annotations

import numpy as np
import pytest

from mifly.core.site import check_site_frequencies
from mifly.sim.site_scenarios import SITE_SCENARIOS, anchor_clutter, site_scenario
from radar_hal.config import ChirpConfig

R256 = ChirpConfig().with_(samples_per_chirp=256)


@pytest.mark.parametrize("name", SITE_SCENARIOS)
def test_each_scenario_is_a_valid_site_with_its_own_clutter_and_multipath(name):
    s = site_scenario(name, seed=3)
    assert 2 <= len(s.site.anchors) <= 4
    check_site_frequencies(s.site, R256, max_range_m=5.0)  # the planner's plan: no collision at 256 samples
    ids = [a.id for a in s.site.anchors]
    assert set(s.world.multipath) == set(ids) and set(s.world.clutter) == set(ids)
    # each anchor's clutter is its own: moved to the site frame next to that anchor, and different per anchor
    site_clutter = s.world.clutter_in_site()
    assert len(site_clutter) == 3 * len(ids)
    for k, a in enumerate(s.site.anchors):
        near = [c for c in site_clutter[3 * k:3 * k + 3]]
        assert all(np.linalg.norm(np.array(c.position_m) - a.position_m) < 2.0 for c in near)
    assert s.world.clutter[ids[0]] != s.world.clutter[ids[1]]
    # the flight stays inside the flight volume
    t = np.linspace(0.0, s.trajectory.duration_s, 200)
    p = s.trajectory.position(t)
    lo, hi = s.flight_volume_m
    assert np.all(p >= lo - 1e-6) and np.all(p <= hi + 1e-6)


def test_l_hall_turns_the_corner_facing_each_wall():
    s = site_scenario("l_hall")
    p0, R0 = s.trajectory.pose(0.0)
    p1, R1 = s.trajectory.pose(s.trajectory.duration_s)
    np.testing.assert_allclose(p0[:2], [0.0, -2.0], atol=1e-9)
    np.testing.assert_allclose(p1[:2], [3.0, -5.0], atol=1e-9)
    # the radars (body +y) look at the first wall (+y_s) at the start and at A2's wall (+x_s) at the end
    assert (R0 @ [0, 1, 0])[1] > 0.99 and (R1 @ [0, 1, 0])[0] > 0.99
    a2 = s.site.anchor("A2")
    np.testing.assert_allclose(a2.R_site_from_anchor @ [0, -1, 0], [-1, 0, 0], atol=1e-12)  # faces −x_s


def test_clutter_depends_on_the_seed_and_bad_names_are_refused():
    s = site_scenario("docking_pads")
    assert anchor_clutter(s.site, 1) != anchor_clutter(s.site, 2)
    with pytest.raises(ValueError, match="name must be one of corridor, l_hall, docking_pads"):
        site_scenario("hangar")


def test_a_short_flight_past_the_docking_pads_is_localized_over_both_pads():
    from mifly.offline.site_demo import run_site_demo

    r = run_site_demo("docking_pads", seed=1, frame_interval_s=0.25, duration_s=4.0)
    assert r.pairs >= 14 and r.availability >= 0.7, r.to_json()
    used = {k for s in r.by_anchors for k in s.split("+")}
    assert len(used) >= 2 and r.p50_m < 0.25


def test_anchors_switched_off_leave_the_others_frame_for_frame():
    """SiteWorld.off: the echoes superpose — all anchors on = A0 alone + A1 alone − neither (the clutter and
    leakage counted once), noise-free, with each anchor's multipath."""
    from mifly.sim import Scenario, trajectory_static
    from mifly.sim.site_flight import SiteFrameSynthesizer, SiteWorld, corridor_site
    from mifly.sim.site_scenarios import anchor_multipath
    from radar_hal.config import ChirpConfig

    r = ChirpConfig().with_(samples_per_chirp=256)
    site = corridor_site(2, 3.0)
    sc = Scenario(radar=r, noise_free=True, seed=3)
    tr = trajectory_static([1.4, -2.0, 0.1])
    x = {off: SiteFrameSynthesizer(sc, SiteWorld(site, multipath=anchor_multipath(site), off=off), tr,
                                   "V").complex_if(r, 0, 0.1) for off in ((), ("A0",), ("A1",), ("A0", "A1"))}
    assert np.abs(x[("A1",)] - x[("A0", "A1")]).max() > 0.1  # A0's echo is there
    np.testing.assert_allclose(x[()], x[("A1",)] + x[("A0",)] - x[("A0", "A1")], rtol=0,
                               atol=1e-9 * np.abs(x[()]).max())
    with pytest.raises(ValueError, match="off must be a tuple of anchor ids"):
        SiteWorld(site, off=("Z",))
