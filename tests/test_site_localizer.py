"""Several anchors: the site simulator (every anchor's echo, in the site frame), the fusion of single-anchor fixes
and its consistency test, and the site localizer on simulated flights (a wrong frequency, a moved anchor)."""
from __future__ import annotations

import copy

import numpy as np
import pytest

from mifly.core.localizer_config import LocalizerConfig
from mifly.core.site import site_document, site_from_document
from mifly.core.site_localizer import SiteFix, SiteLocalizer, fuse_site_fixes
from mifly.core.fix import NoFix
from mifly.sim import FrameSynthesizer, Scenario, trajectory_static
from mifly.sim.demo import DEMO_SNR_DB_AT_1M
from mifly.sim.site_flight import SiteFrameSynthesizer, SiteWorld, corridor_flight, corridor_site, simulate_site_flight
from radar_hal.config import ChirpConfig

R256 = ChirpConfig().with_(samples_per_chirp=256)


def _one_anchor_site(x, y, z, yaw_deg):
    return site_from_document({"version": 1, "anchors": [{"id": "K", "f_h_hz": 50000, "f_v_hz": 200000,
                                                          "position_m": [x, y, z], "yaw_deg": yaw_deg,
                                                          "sigma": {"position_m": 0.0, "yaw_deg": 0.0}}]})


@pytest.mark.parametrize("radar", ["H", "V"])
def test_site_echo_equals_the_single_anchor_echo_in_that_anchors_frame(radar):
    """An anchor at (1, 2, 0.5) yawed 30° in the site: the drone's frames equal those of the one-anchor simulator
    with the drone's pose expressed in the anchor's frame (noise-free, so only the echo is compared)."""
    site = _one_anchor_site(1.0, 2.0, 0.5, 30.0)
    a = site.anchors[0]
    sc = Scenario(radar=R256, noise_free=True, seed=3)
    p_s, rpy_s = np.array([0.4, -0.3, 0.6]), np.array([0.05, -0.03, 0.4])
    synth_site = SiteFrameSynthesizer(sc, SiteWorld(site), trajectory_static(p_s, rpy_s), radar)
    p_a = a.to_anchor(p_s)
    rpy_a = rpy_s - [0.0, 0.0, np.radians(30.0)]  # R_df^a = Rz(−30°) R_df^s: the yaw shifts
    one = FrameSynthesizer(sc.with_(anchor=SiteWorld(site).modulation("K"), seed=3 * 64 + 1),
                           trajectory_static(p_a, rpy_a), radar)
    x_site = synth_site.complex_if(R256, 0, 0.1)
    x_one = one.complex_if(R256, 0, 0.1)
    assert np.abs(x_one).max() > 1.0
    np.testing.assert_allclose(x_site, x_one, rtol=0, atol=1e-9 * np.abs(x_one).max())


def test_fusion_weights_by_information_and_rejects_the_odd_one():
    c = np.diag([1e-4, 4e-4, 1e-4])
    fixes = {"A": (np.zeros(3), c), "B": (np.array([0.01, 0.0, 0.0]), c)}
    p, cov, used, rej = fuse_site_fixes(fixes)
    np.testing.assert_allclose(p, [0.005, 0, 0]) and np.testing.assert_allclose(cov, c / 2)
    assert used == ("A", "B") and rej == {}
    # unequal weights
    fixes["B"] = (np.array([0.01, 0.0, 0.0]), c / 3)
    p, *_ = fuse_site_fixes(fixes)
    np.testing.assert_allclose(p, [0.0075, 0, 0])
    # three: one 30 cm off is rejected, named, and the mean is the other two's
    three = {"A": (np.zeros(3), c), "B": (np.array([0.3, 0.0, 0.0]), c), "C": (np.array([0.01, 0.0, 0.0]), c)}
    p, cov, used, rej = fuse_site_fixes(three)
    assert used == ("A", "C") and set(rej) == {"B"} and "disagrees with anchors A, C by 0.295 m" in rej["B"]
    np.testing.assert_allclose(p, [0.005, 0, 0])


def test_two_that_disagree_need_the_track_to_choose():
    c = np.eye(3) * 1e-4
    fixes = {"A": (np.zeros(3), c), "B": (np.array([0.5, 0.0, 0.0]), c)}
    p, cov, used, rej = fuse_site_fixes(fixes)
    assert p is None and used == () and set(rej) == {"A", "B"} and "disagree by 0.500 m" in rej["A"]
    p, cov, used, rej = fuse_site_fixes(fixes, previous=(np.array([0.49, 0.0, 0.0]), c, 0.0))
    assert used == ("B",) and "B agrees with the previous pose" in rej["A"]
    p, cov, used, rej = fuse_site_fixes(fixes, previous=(np.array([5.0, 0.0, 0.0]), c, 0.1))
    assert p is None  # neither agrees with the track
    p, cov, used, rej = fuse_site_fixes(fixes, previous=(np.array([5.0, 0.0, 0.0]), c, 4.6))
    assert used == ("B",)  # the drone may have flown 4.6 m since: B is within reach


def _flight(world, x_m, seconds=0.4, seed=7, standoff_m=3.0):
    sc = Scenario(radar=R256, snr_db_at_1m=DEMO_SNR_DB_AT_1M, seed=seed)
    tr = trajectory_static([x_m, -standoff_m, 0.0], duration_s=seconds)
    return sc, simulate_site_flight(sc, world, tr)


def _fixes(loc, fl):
    fh, fv = fl.frames["H"], fl.frames["V"]
    tv = np.array([f.timestamp_s for f in fv])
    out = []
    for h in fh:
        v = fv[int(np.argmin(np.abs(tv - h.timestamp_s)))]
        out.append((loc.fix(h, v, fl.imu), fl.truth_at(0.5 * (h.timestamp_s + v.timestamp_s))[0]))
    return out


@pytest.fixture(scope="module")
def corridor():
    """Three anchors 1.5 m apart; the drone 3 m in front of the middle one sees all three (the outer two 27° off
    its radars' boresight)."""
    site = corridor_site(3, 1.5)
    sc, fl = _flight(SiteWorld(site), 1.5)
    return site, sc, fl


def test_three_anchors_in_view_fuse_into_one_better_pose(corridor):
    site, sc, fl = corridor
    loc = SiteLocalizer({"H": R256, "V": R256}, site, sc.true_calibration, LocalizerConfig(iq_sign=sc.iq_sign))
    res = _fixes(loc, fl)
    fused = [(f, t) for f, t in res if isinstance(f, SiteFix)]
    assert len(fused) >= 0.9 * len(res)
    assert sum(len(f.anchors) == 3 for f, _ in fused) >= 0.8 * len(fused)
    err = np.array([np.linalg.norm(f.position_m - t) for f, t in fused])
    alone = {k: np.median([np.linalg.norm(f.per_anchor[k].position_m - t) for f, t in fused
                           if not isinstance(f.per_anchor[k], NoFix)]) for k in ("A0", "A1", "A2")}
    # three anchors in view: at least 1.2× better than the best of them alone (the one straight ahead)
    assert np.median(err) * 1.2 <= min(alone.values()), (np.median(err), alone)
    # NEES of the fused pose (χ²(3): median 2.37): not overconfident by much
    nees = [float((f.position_m - t) @ np.linalg.solve(f.covariance_m2, f.position_m - t)) for f, t in fused]
    assert np.median(nees) < 2 * 2.37
    f0 = fused[0][0]
    assert all(np.trace(p.covariance_m2) > np.trace(f0.covariance_m2) for p in f0.per_anchor.values()
               if not isinstance(p, NoFix))


def test_a_moved_anchor_is_caught_not_averaged_in(corridor):
    site, sc, _ = corridor
    moved = copy.deepcopy(site_document(site))
    moved["anchors"][1]["position_m"][0] += 0.3  # the world: A1 30 cm further along than the site file says
    _, fl = _flight(SiteWorld(site_from_document(moved)), 1.5)
    loc = SiteLocalizer({"H": R256, "V": R256}, site, sc.true_calibration, LocalizerConfig(iq_sign=sc.iq_sign))
    res = _fixes(loc, fl)
    fused = [(f, t) for f, t in res if isinstance(f, SiteFix)]
    seen = [f for f, _ in fused if not isinstance(f.per_anchor["A1"], NoFix)]
    assert len(fused) >= 0.9 * len(res) and len(seen) >= 0.8 * len(fused)
    assert all("A1" not in f.anchors and "A1" in f.rejected for f in seen)  # never averaged in
    assert "disagrees with anchors A0, A2 by 0.3" in seen[0].rejected["A1"]
    err = np.array([np.linalg.norm(f.position_m - t) for f, t in fused])
    assert np.median(err) < 0.05


def test_no_anchor_is_a_nofix_naming_every_anchor(corridor):
    site, sc, fl = corridor
    far = copy.deepcopy(site_document(site))
    for a in far["anchors"]:  # frequencies nobody transmits: nothing to detect
        a["f_h_hz"] += 7000.0
        a["f_v_hz"] += 9000.0
    loc = SiteLocalizer({"H": R256, "V": R256}, site_from_document(far), sc.true_calibration,
                        LocalizerConfig(iq_sign=sc.iq_sign))
    f, _ = _fixes(loc, fl)[0]
    assert isinstance(f, NoFix) and f.reason.startswith("no anchor of the site gave a fix (A0: ")
    assert set(f.reasons) == {"A0", "A1", "A2"}


def test_corridor_flight_is_back_and_forth_within_its_speed():
    tr = corridor_flight(-1.0, 7.0)
    t = np.linspace(0, tr.duration_s, 2001)
    x = tr.position(t)[:, 0]
    assert x.min() == pytest.approx(-1.0, abs=1e-6) and x.max() == pytest.approx(7.0, abs=1e-3)
    assert np.abs(tr.velocity(t)[:, 0]).max() == pytest.approx(1.0, rel=1e-3)


def test_site_world_refuses_unknown_ids_and_interference():
    site = corridor_site(2, 3.0)
    with pytest.raises(ValueError, match="multipath must map anchor ids"):
        SiteWorld(site, multipath={"Z": ()})
    from mifly.sim.interference import RadarInterference
    from mifly.sim.ifchain import IfChain
    sc = Scenario(radar=R256, interference=RadarInterference(), if_chain=IfChain(lowpass_hz=400e3))
    with pytest.raises(ValueError, match="interference is not modelled"):
        SiteFrameSynthesizer(sc, SiteWorld(site), trajectory_static([0, -2, 0]), "H")
