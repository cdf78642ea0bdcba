"""The anchor frequency planner: reference results, checks, refusals, chart and plot."""
import math
import re

import numpy as np
import pytest

from anchor_fw.planner import (PlanError, RadarParams, check_frequencies, harmonic_level, plan, plot_plan,
                               spectrum_chart)
from radar_hal.config import POWER_ON_CHIRP, ChirpConfig, as_configured

DEFAULT = ChirpConfig()  # the power-on chirp as a set-frame-format leaves it (213 333 Hz), for explicit radars
FS = POWER_ON_CHIRP.fs_hz  # the planner's default radar: as a fresh board reports it (213 675 Hz)


def clean_pairs(grid_hz, **kw):
    """All (f1 < f2) pairs on a grid below fs/2 that check_frequencies accepts."""
    fs = [k * grid_hz for k in range(1, int(FS / 2 / grid_hz) + 1) if k * grid_hz < FS / 2]
    return [(a / 1e3, b / 1e3) for i, a in enumerate(fs) for b in fs[i + 1:] if not check_frequencies(a, b, **kw)]


# --- anchor-hardware §5 quick calculation, reproduced -----------------------------------------------------------

def test_reference_first_order_only_10khz_grid_clean_half():
    # §5: "No harmonic aliasing, anchor at 0.3–5 m, clutter to 5 m, 10 kHz grid" — the reference counts a channel
    # usable when one sideband is clean; that is sidebands="clean" here, with only first-order terms.
    got = clean_pairs(10e3, max_harmonic=1, sidebands="clean")
    assert got == [(30, 60), (30, 70), (30, 80), (30, 90), (40, 70), (40, 80), (40, 90), (50, 80), (50, 90),
                   (60, 90)]


def test_reference_harmonics_to_5th_aliasing_2khz_grid_at_5m_only_40_66():
    assert clean_pairs(2e3, max_range_m=5.0, max_harmonic=5) == [(40, 66)]


def test_reference_examples_at_3m_are_clean():
    # §5: "At 3 m, e.g. (40, 64–68), (44, 62–64) and (62–64, 78–86) kHz"
    pairs = set(clean_pairs(2e3, max_range_m=3.0))
    assert {(40, 64), (40, 66), (40, 68), (44, 62), (44, 64)} <= pairs
    block = {(a, b) for a, b in pairs if a in (62, 64) and 78 <= b <= 86}
    assert block == {(62, 78), (62, 80), (64, 80), (64, 82), (64, 84), (64, 86)}


def test_default_radar_two_clean_channels_up_to_5m():
    p = plan(1, 5.0)
    a = p.anchors[0]
    assert (a.f_h_hz, a.f_v_hz) == (40e3, 66e3)          # the reference's single solution at 5 m
    assert a.exact and a.sysclk_hz == 118_800_000
    assert p.grid_hz == pytest.approx(2000.0)
    assert p.margin_bins >= 1.0
    for r in (1.0, 2.0, 3.0, 4.0):
        q = plan(1, r)
        assert check_frequencies(q.anchors[0].f_h_hz, q.anchors[0].f_v_hz, max_range_m=r) == []


def test_preferred_grids_at_defaults():
    grids = RadarParams.from_config(DEFAULT).preferred_grids()
    assert [round(g) for _, g in grids] == [10000, 2000, 3333]


def test_first_preferred_grid_used_when_it_works():
    p = plan(1, 3.0, radar=DEFAULT.with_(samples_per_chirp=128))
    assert p.grid_hz == pytest.approx(10000.0)
    assert all(f % 10000 == 0 for a in p.anchors for f in (a.f_h_hz, a.f_v_hz))


def test_ten_metres_needs_more_samples():
    with pytest.raises(PlanError, match="128 samples per chirp"):
        plan(1, 10.0)
    p = plan(1, 10.0, radar=DEFAULT.with_(samples_per_chirp=256))
    assert check_frequencies(p.anchors[0].f_h_hz, p.anchors[0].f_v_hz, DEFAULT.with_(samples_per_chirp=256),
                             max_range_m=10.0) == []


# --- refusals -----------------------------------------------------------------------------------------------

def test_refusal_names_the_request_and_working_alternatives():
    with pytest.raises(PlanError) as info:
        plan(2, 5.0)
    err = info.value
    assert err.reason.startswith("no plan: 2 anchors at 0.3–5 m")
    assert "64 bins of 0.75 m" in err.reason
    assert "128 samples per chirp" in err.suggestions
    # every suggestion really works
    plan(2, 5.0, radar=DEFAULT.with_(samples_per_chirp=128))
    rng = [s for s in err.suggestions if s.startswith("a max range of")]
    r_max = float(re.search(r"([\d.]+) m", rng[0]).group(1))
    plan(2, r_max)
    with pytest.raises(PlanError):
        plan(2, r_max + 0.2, suggest=False)
    assert "1 anchor" in err.suggestions
    bw = [s for s in err.suggestions if s.startswith("a bandwidth of")]
    mhz = float(re.search(r"of (\d+) MHz", bw[0]).group(1))
    c = DEFAULT.center_hz
    plan(2, 5.0, radar=DEFAULT.with_(f_lower_hz=c - mhz * 5e5, f_upper_hz=c + mhz * 5e5))


def test_impossible_request_refused_with_reason():
    with pytest.raises(PlanError) as info:
        plan(3, 8.0)
    assert "3 anchors at 0.3–8 m" in info.value.reason and "it would work with" in info.value.reason
    assert not any("samples per chirp" in s for s in info.value.suggestions)   # even 256 does not do it


def test_refusal_without_suggestions_is_plain():
    with pytest.raises(PlanError) as info:
        plan(3, 8.0, suggest=False)
    assert info.value.suggestions == () and "would work" not in info.value.reason


@pytest.mark.parametrize("kwargs, name", [
    (dict(n_anchors=0, max_range_m=5.0), "n_anchors"),
    (dict(n_anchors=1.5, max_range_m=5.0), "n_anchors"),
    (dict(n_anchors=1, max_range_m=0.2), "max_range_m"),
    (dict(n_anchors=1, max_range_m=float("nan")), "max_range_m"),
    (dict(n_anchors=1, max_range_m=5.0, min_range_m=-1.0), "min_range_m"),
    (dict(n_anchors=1, max_range_m=5.0, guard_bins=-1.0), "guard_bins"),
    (dict(n_anchors=1, max_range_m=5.0, max_harmonic=0), "max_harmonic"),
    (dict(n_anchors=1, max_range_m=5.0, duty=1.0), "duty"),
    (dict(n_anchors=1, max_range_m=5.0, sidebands="upper"), "sidebands"),
    (dict(n_anchors=1, max_range_m=5.0, iq_sign=0), "iq_sign"),
    (dict(n_anchors=1, max_range_m=5.0, grid_hz=0.0), "grid_hz"),
    (dict(n_anchors=1, max_range_m=5.0, if_lowpass_hz=-5.0), "if_lowpass_hz"),
    (dict(n_anchors=1, max_range_m=5.0, clutter_range_m=-1.0), "clutter_range_m"),
    (dict(n_anchors=1, max_range_m=5.0, radar="p2g"), "radar"),
    (dict(n_anchors=1, max_range_m=40.0), "max_range_m"),
])
def test_bad_arguments_name_the_parameter(kwargs, name):
    n = kwargs.pop("n_anchors")
    r = kwargs.pop("max_range_m")
    with pytest.raises(ValueError, match=name) as info:
        plan(n, r, **kwargs)
    assert not isinstance(info.value, PlanError)


# --- check_frequencies --------------------------------------------------------------------------------------

def test_check_names_sideband_and_what_it_hits():
    problems = check_frequencies(40e3, 64e3)
    assert problems
    assert any(p.startswith("H sideband -40.0 kHz") and "V sideband -64.0 kHz" in p for p in problems)
    aliased = f"{(192e3 - FS) / 1e3:+.1f} kHz"  # −21.7 kHz at the power-on 213.675 kHz
    assert any(f"V 3rd harmonic +192.0 kHz (aliased to {aliased})" in p and "overlaps" in p for p in problems)
    # a sideband pair that is too close is reported once, not from both sides
    assert len([p for p in problems if "V sideband -64.0 kHz" in p and "H sideband -40.0 kHz" in p]) == 1


def test_check_same_frequency_and_out_of_band():
    assert any("overlaps" in p for p in check_frequencies(50e3, 50e3))
    assert any("within 0…fs/2" in p for p in check_frequencies(40e3, 120e3))
    assert any("within 0…fs/2" in p for p in check_frequencies(-40e3, 66e3))


def test_check_clutter_and_nyquist():
    problems = check_frequencies(20e3, 66e3)
    assert any("DC/clutter zone" in p for p in problems)
    problems = check_frequencies(40e3, 100e3, max_harmonic=1)
    assert any("Nyquist" in p for p in problems)
    # only the clean-half sideband used: +100 kHz crossing Nyquist no longer matters
    assert not any("Nyquist" in p for p in check_frequencies(40e3, 100e3, max_harmonic=1, sidebands="clean"))


def test_check_if_lowpass_removes_aliased_harmonics():
    assert check_frequencies(30e3, 60e3) != []
    assert check_frequencies(30e3, 60e3, if_lowpass_hz=FS / 2) == []


def test_check_other_anchors_count():
    assert check_frequencies(40e3, 66e3) == []
    problems = check_frequencies(40e3, 66e3, other_anchors=[(50e3, 80e3)])
    assert any("anchor 1 H" in p or "anchor 1 V" in p for p in problems)
    with pytest.raises(ValueError, match="other_anchors"):
        check_frequencies(40e3, 66e3, other_anchors=[(1.0, 2.0, 3.0)])


def test_check_firmware_cannot_make():
    # 0.01 Hz is below the slowest period the RP2040 PWM can count at any system clock
    assert any("firmware cannot make" in p for p in check_frequencies(0.01, 66e3))


def test_check_coincident_own_harmonics_are_harmless():
    # f = fs/4: every odd harmonic aliases exactly onto the channel's own two sidebands
    quarter = FS / 4
    problems = check_frequencies(quarter, 90e3, max_range_m=3.0, max_harmonic=7, other_anchors=())
    assert not any(p.startswith("H") and "H 3rd harmonic" in p for p in problems)
    assert not any(p.startswith("H") and "H 5th harmonic" in p for p in problems)


def test_check_rejects_nonnumeric():
    with pytest.raises(ValueError, match="f_h_hz"):
        check_frequencies(float("nan"), 66e3)


# --- model details ----------------------------------------------------------------------------------------------

def test_harmonic_levels():
    assert harmonic_level(1, 0.5) == pytest.approx(1.0)
    assert harmonic_level(3, 0.5) == pytest.approx(1 / 3)
    assert harmonic_level(-5, 0.5) == pytest.approx(1 / 5)
    assert harmonic_level(2, 0.5) == pytest.approx(0.0, abs=1e-12)
    assert harmonic_level(3, 1 / 3) == pytest.approx(0.0, abs=1e-12)
    assert harmonic_level(2, 1 / 3) == pytest.approx(0.5)
    assert harmonic_level(0, 0.5) == pytest.approx(math.pi / 2)


def test_duty_brings_even_harmonics():
    p = plan(1, 2.0, duty=1 / 3, max_harmonic=4)
    ns = {c.n for c in p.components()}
    assert 2 in ns and -2 in ns and 3 not in ns and 4 in ns


def test_iq_sign_mirrors_the_spectrum():
    a, b = plan(1, 5.0), plan(1, 5.0, iq_sign=-1)
    assert [(x.f_h_hz, x.f_v_hz) for x in a.anchors] == [(x.f_h_hz, x.f_v_hz) for x in b.anchors]
    ca = sorted((c.channel, c.n, round(c.center_hz, 6)) for c in a.components())
    cb = sorted((c.channel, c.n, round(-c.center_hz, 6)) for c in b.components())
    assert ca == cb


def test_plan_is_consistent_with_check():
    p = plan(2, 3.0, radar=DEFAULT.with_(samples_per_chirp=128))
    pairs = [(a.f_h_hz, a.f_v_hz) for a in p.anchors]
    r = DEFAULT.with_(samples_per_chirp=128)
    for i, (fh, fv) in enumerate(pairs):
        assert check_frequencies(fh, fv, r, max_range_m=3.0, other_anchors=pairs[:i] + pairs[i + 1:]) == []


def test_plan_json_shape():
    d = plan(1, 5.0).to_json()
    assert set(d) == {"anchors", "radar", "guard_bins"}
    assert d["anchors"] == [{"id": 0, "f_h_hz": 40000.0, "f_v_hz": 66000.0}]
    assert d["guard_bins"] == 1.0
    assert d["radar"]["samples_per_chirp"] == 64 and d["radar"]["sample_rate_hz"] == pytest.approx(FS)


def test_explicit_grid_and_finer_grid_suggestion():
    with pytest.raises(PlanError) as info:
        plan(1, 5.0, grid_hz=5000.0)
    assert "a 1000 Hz grid" in info.value.suggestions or "a 500 Hz grid" in info.value.suggestions \
        or "128 samples per chirp" in info.value.suggestions
    p = plan(1, 5.0, grid_hz=1000.0)
    assert all(round(f) % 1000 == 0 for f in (p.anchors[0].f_h_nominal_hz, p.anchors[0].f_v_nominal_hz))


# --- chart and plot ---------------------------------------------------------------------------------------------

def test_spectrum_chart_marks_used_bands_where_they_are():
    p = plan(1, 5.0)
    chart = spectrum_chart(p)
    lines = chart.splitlines()
    rows = {ln.split()[0]: ln for ln in lines if ln.startswith("A0.")}
    assert set(rows) == {"A0.H", "A0.V"}
    clutter = next(ln for ln in lines if ln.startswith("DC/clutter"))
    width = 64
    body = {k: v[-width:] for k, v in rows.items()}
    col_hz = FS / width
    for label, cells in body.items():
        used = [c for c in p.components() if c.channel == label and c.used]
        for col, ch in enumerate(cells):
            lo, hi = -FS / 2 + col * col_hz, -FS / 2 + (col + 1) * col_hz
            if ch == "#":
                assert any(u.low_hz < hi and u.high_hz >= lo for u in used), (label, col)
        assert cells.count("#") >= 2 * 6
    assert clutter[-width:][32:39] == "CCCCCCC"            # 0 … 22.2 kHz = columns 32…38
    assert "tightest clearance" in chart and "1.02 bins" in chart  # 1.13 at 213.333 kHz (anchor-planning.md §5)


def test_plot_writes_png(tmp_path):
    out = tmp_path / "plan.png"
    plot_plan(plan(2, 3.0, radar=as_configured(ChirpConfig(samples_per_chirp=128))), out)
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000


def test_plan_is_fast_for_many_channels():
    import time
    t0 = time.perf_counter()
    p = plan(3, 5.0, radar=DEFAULT.with_(samples_per_chirp=256), grid_hz=1000.0)
    assert time.perf_counter() - t0 < 5.0
    assert len(p.anchors) == 3 and len({f for a in p.anchors for f in (a.f_h_hz, a.f_v_hz)}) == 6
    assert np.isfinite(p.margin_bins) and p.margin_bins >= 1.0


def test_refusal_says_when_the_search_hit_its_limit(monkeypatch):
    import anchor_fw.planner.search as planner_search
    cfg = DEFAULT.with_(samples_per_chirp=256)
    plan(3, 3.0, radar=cfg, suggest=False)                       # feasible with the normal budget
    monkeypatch.setattr(planner_search, "SEARCH_BUDGET_NODES", 1)
    with pytest.raises(PlanError, match="search stopped at its limit of 1 nodes"):
        plan(3, 3.0, radar=cfg, suggest=False)


def test_channels_are_paired_so_each_anchor_is_exact():
    # every channel is interchangeable in the spectrum; the pairing decides whether one system clock per anchor
    # makes both of its frequencies exactly (neighbour pairing would leave (340, 370) kHz inexact)
    p = plan(3, 5.0, radar=DEFAULT.with_(samples_per_chirp=256))
    assert all(a.exact for a in p.anchors)
    assert sorted(f for a in p.anchors for f in (a.f_h_nominal_hz, a.f_v_nominal_hz)) == \
        [50e3, 80e3, 200e3, 290e3, 340e3, 370e3]
    assert [a.id for a in p.anchors] == [0, 1, 2]
