"""The site localizer's honesty and consistency over a flight, on scripted single-anchor fixes (no simulation): the
covariance a fix's scatter shows beyond its stated one, an anchor whose site entry is wrong (moved, or another
anchor's frequencies) left out and named, anchors confirmed against a confirmed one before they are fused or trusted
alone."""
from __future__ import annotations

import numpy as np
from hypothesis import given, settings, strategies as st

from mifly.core.fix import NoFix, PoseFix
from mifly.core.site_localizer import SiteFix, SiteLocalizer, scatter_excess
from mifly.sim.site_flight import corridor_site
from radar_hal.config import ChirpConfig

R256 = ChirpConfig().with_(samples_per_chirp=256)


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(-3.0, 3.0), min_size=9, max_size=9), st.floats(0.2, 2.0), st.integers(6, 30))
def test_scatter_excess_of_a_smooth_path_is_zero_and_always_psd(coef, span, n):
    """Positions on a quadratic in time (the drone's motion over the window) scatter by nothing beyond their
    stated covariance: the excess is the zero matrix; it is never indefinite."""
    c = np.array(coef).reshape(3, 3)
    t = np.linspace(0.0, span, n)
    hist = [(ti, c[0] + c[1] * ti + c[2] * ti * ti, np.eye(3) * 1e-4) for ti in t]
    q = scatter_excess(hist)
    np.testing.assert_allclose(q, 0.0, atol=1e-9)
    rng = np.random.default_rng(n)
    noisy = [(ti, p + rng.normal(0.0, 0.05, 3), cv) for ti, p, cv in hist]
    assert np.linalg.eigvalsh(scatter_excess(noisy)).min() >= -1e-12
    assert scatter_excess(hist[:5]) is None  # too few fixes for the fit


def test_scatter_excess_recovers_what_the_stated_covariance_leaves_out():
    rng = np.random.default_rng(3)
    extra = np.diag([0.01, 0.04, 0.02]) ** 2
    stated = np.eye(3) * 0.005 ** 2
    t = np.linspace(0.0, 1.0, 400)
    hist = [(ti, np.array([ti, -2.0, 0.1 * ti * ti]) + rng.multivariate_normal(np.zeros(3), extra + stated), stated)
            for ti in t]
    np.testing.assert_allclose(np.sqrt(np.diag(scatter_excess(hist))), [0.01, 0.04, 0.02], rtol=0.15)


class _Scripted:
    """Stands in for one anchor's single-anchor Localizer: ``fix(t, _, _)`` gives the drone's position relative to
    ``seen_at`` (the physical anchor whose frequencies this entry has), in site axes, with noise, as seen from the
    site entry's position ``entry_at``; a NoFix outside that physical anchor's cone (2 m to either side)."""

    def __init__(self, truth, seen_at, rng, sigma_m=0.02):
        self.truth, self.seen_at, self.rng, self.sigma = truth, np.asarray(seen_at, float), rng, sigma_m

    def fix(self, t, _frame_v, _imu):
        p = self.truth(t)
        if abs(p[0] - self.seen_at[0]) > 2.0:
            return NoFix.of(t, "H", "anchor not detected")
        rel = p - self.seen_at + self.rng.normal(0.0, self.sigma, 3)
        return PoseFix(t_s=t, position_m=rel, R_df_a=np.eye(3), rpy_rad=np.zeros(3),
                       quat_wxyz=np.array([1.0, 0, 0, 0]), anchor_in_body_m=-rel,
                       covariance_m2=np.eye(3) * self.sigma ** 2, snr_db={"H": 20.0, "V": 20.0})


def _fly(world_positions: dict, seed=1, **kw):
    """Three anchors 3 m apart (the site file), the drone back and forth 2 m out from x = −1 to 7 at 1 m/s, pairs
    at 12.5 Hz; ``world_positions``: {entry id: where the anchor whose frequencies the entry has really is}."""
    site = corridor_site(3, 3.0)
    loc = SiteLocalizer({"H": R256, "V": R256}, site, **kw)
    rng = np.random.default_rng(seed)

    def truth(t):
        return np.array([3.0 - 4.0 * np.cos(t / 4.0), -2.0, 0.0])

    loc.localizers = {a.id: _Scripted(truth, world_positions.get(a.id, a.position_m), rng) for a in site.anchors}
    ts = np.arange(0.0, 8.0 * np.pi, 0.08)
    return [(loc.fix(float(t), None, None), truth(float(t))) for t in ts], loc


def test_nominal_flight_confirms_every_anchor_and_fuses_where_two_are_in_view():
    out, loc = _fly({})
    assert all(isinstance(f, SiteFix) for f, _ in out)
    assert set(loc.confirmed) == {"A0", "A1", "A2"} and loc.inconsistent == {}
    assert loc.confirmed["A0"] == "the flight's first pose"
    assert sum(len(f.anchors) == 2 for f, _ in out) > 0.8 * sum(
        sum(not isinstance(p, NoFix) for p in f.per_anchor.values()) == 2 for f, _ in out)
    assert max(np.linalg.norm(f.position_m - t) for f, t in out) < 0.15


def test_an_anchor_moved_30cm_is_named_and_never_averaged_in():
    site = corridor_site(3, 3.0)
    out, loc = _fly({"A1": site.anchor("A1").position_m + [0.3, 0.0, 0.0]})
    seen = [f for f, _ in out if isinstance(f, SiteFix) and not isinstance(f.per_anchor["A1"], NoFix)]
    assert seen and all("A1" not in f.anchors for f in seen)
    why = loc.inconsistent["A1"]
    assert why.startswith("inconsistent with the site: over ") and "from A0's" in why and "from A2's" in why
    refused = [f for f, _ in out if isinstance(f, NoFix)]
    assert refused and all(set(f.reasons) == {"pair"} for f in refused)
    assert {f.reasons["pair"] for f in refused} <= {"anchors inconsistent with the site", "anchors not confirmed"}
    assert any("A1: inconsistent with the site" in f.reason for f in refused)
    # A2 is seen only with A1: it is never confirmed, and says so
    assert "A2" not in loc.confirmed and any("A2: not confirmed" in f.reason for f in refused)
    assert max(np.linalg.norm(f.position_m - t) for f, t in out if isinstance(f, SiteFix)) < 0.15


def test_swapped_frequencies_are_never_averaged_in():
    site = corridor_site(3, 3.0)
    out, loc = _fly({"A1": site.anchor("A2").position_m, "A2": site.anchor("A1").position_m})
    poses = [(f, t) for f, t in out if isinstance(f, SiteFix)]
    assert all(not ({"A1", "A2"} & set(f.anchors)) for f, _ in poses)
    assert max(np.linalg.norm(f.position_m - t) for f, t in poses) < 0.15
    assert "A2" in loc.inconsistent


def test_a_barely_detected_fix_is_not_fused_with_a_clearly_detected_one():
    """At the edge of its cone an anchor is detected barely above its threshold: while another anchor is detected
    clearly, it is left out and named; alone, it is used."""
    from types import SimpleNamespace

    site = corridor_site(2, 3.0)
    loc = SiteLocalizer({"H": R256, "V": R256}, site)

    class _Fixed:
        def __init__(self, rel, ratio, seen=True):
            self.rel, self.ratio, self.seen = np.asarray(rel, float), ratio, seen

        def fix(self, t, _v, _imu):
            if not self.seen:
                return NoFix.of(t, "H", "anchor not detected")
            o = SimpleNamespace(detection_ratio=self.ratio)
            return PoseFix(t_s=t, position_m=self.rel, R_df_a=np.eye(3), rpy_rad=np.zeros(3),
                           quat_wxyz=np.array([1.0, 0, 0, 0]), anchor_in_body_m=-self.rel,
                           covariance_m2=np.eye(3) * 1e-4, snr_db={"H": 20.0, "V": 20.0},
                           observations={"H": o, "V": o})

    loc.localizers = {"A0": _Fixed([1.5, -2.0, 0.0], 9.0), "A1": _Fixed([-1.5, -2.0, 0.0], 1.4)}
    f = loc.fix(0.0, None, None)
    assert isinstance(f, SiteFix) and f.anchors == ("A0",)
    assert f.rejected["A1"].startswith("not fused: detected at 1.40× its threshold")
    loc.localizers["A0"].seen = False
    f = loc.fix(0.08, None, None)
    assert isinstance(f, SiteFix) and f.anchors == ("A1",)  # alone, the weak one is used (confirmed by take-over)


def test_take_over_window_is_the_closest_anchors_distance_over_the_track_speed():
    """A wrong frequency puts the drone as far off as two anchors are apart: a take-over refutes it while the track
    cannot have flown that far."""
    assert SiteLocalizer({"H": R256, "V": R256}, corridor_site(3, 3.0)).confirm_within_s == 1.5
    assert SiteLocalizer({"H": R256, "V": R256}, corridor_site(2, 5.0), track_speed_m_s=4.0).confirm_within_s == 1.25
    assert SiteLocalizer({"H": R256, "V": R256}, corridor_site(1)).confirm_within_s == 5.0  # memory_s
    assert SiteLocalizer({"H": R256, "V": R256}, corridor_site(2, 3.0), confirm_within_s=0.4).confirm_within_s == 0.4



def test_fixes_scattering_beyond_their_covariance_flag_no_correct_anchor_but_confirm_none():
    """At the edge of its cone an anchor's fixes scatter beyond their covariance: a dozen of them, 25 cm off on
    average but ±40 cm about that (σ stated 5 cm), do not flag a correct anchor inconsistent with the site (the
    mean's covariance scaled by the scatter) nor confirm it (as stated, they disagree); the same 25 cm offset with the
    scatter the fixes state is flagged."""
    from types import SimpleNamespace

    class _Fixed:
        def __init__(self, offsets, sigma):
            self.offsets, self.sigma, self.k = offsets, sigma, 0

        def fix(self, t, _v, _imu):
            rel = np.array([-1.5, -2.0, 0.0]) + self.offsets[self.k % len(self.offsets)]
            self.k += 1
            o = SimpleNamespace(detection_ratio=1.6)
            return PoseFix(t_s=t, position_m=rel, R_df_a=np.eye(3), rpy_rad=np.zeros(3),
                           quat_wxyz=np.array([1.0, 0, 0, 0]), anchor_in_body_m=-rel,
                           covariance_m2=np.eye(3) * self.sigma ** 2, snr_db={"H": 20.0, "V": 20.0},
                           observations={"H": o, "V": o})

    class _Clear(_Fixed):
        def fix(self, t, _v, _imu):
            o = SimpleNamespace(detection_ratio=9.0)
            rel = np.array([1.5, -2.0, 0.0])
            return PoseFix(t_s=t, position_m=rel, R_df_a=np.eye(3), rpy_rad=np.zeros(3),
                           quat_wxyz=np.array([1.0, 0, 0, 0]), anchor_in_body_m=-rel,
                           covariance_m2=np.eye(3) * 0.01 ** 2, snr_db={"H": 20.0, "V": 20.0},
                           observations={"H": o, "V": o})

    rng = np.random.default_rng(5)
    wild = [np.array([0.25, 0.0, 0.0]) + rng.normal(0.0, 0.4, 3) for _ in range(12)]
    wild = [w - np.mean(wild, axis=0) + [0.25, 0.0, 0.0] for w in wild]  # mean offset exactly 25 cm along the wall
    for offsets, sigma, flagged in ((wild, 0.05, False), ([np.array([0.25, 0.0, 0.0])], 0.05, True)):
        loc = SiteLocalizer({"H": R256, "V": R256}, corridor_site(2, 3.0), scatter_window_s=0.0)
        loc.localizers = {"A0": _Clear(None, None), "A1": _Fixed(offsets, sigma)}
        out = [loc.fix(0.08 * k, None, None) for k in range(12)]
        assert all(isinstance(f, SiteFix) and f.anchors == ("A0",) for f in out)
        assert ("A1" in loc.inconsistent) is flagged and "A0" not in loc.inconsistent
        assert "A1" not in loc.confirmed
