"""The fallback to single-shot fixes with ``--method ekf`` (mifly.core.ekf.fallback): the pure switching rule on
scripted filter poses and fixes (hypothesis over the verdict sequences), and one short rehearsal whose filter is told
measurement variances 5× too small — the monitor says overconfident, single-shot fixes go out live — replayed by
``mifly localize --method ekf`` bit for bit, the fallback included. No sleeps; the rehearsal ends by its length.
"""
from __future__ import annotations

import contextlib
import io
import json
import math
import types

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mifly.core.ekf.fallback import FILTER, SINGLE, FallbackConfig, FallbackRule, switch_step
from mifly.core.ekf.live import LiveFilterSettings
from mifly.core.fix import NoFix, PoseFix
from test_cli_radar import run

COV6 = np.diag([1e-4] * 3 + [1e-2] * 3)


def fpose(t, state="consistent", valid=True, p=(0.0, -2.0, 0.0), v=(0.0, 0.0, 0.0), reset=False):
    return types.SimpleNamespace(t_s=t, valid=valid, reason="" if valid else "not initialized", reset=reset,
                                 consistency=state, position_m=np.array(p, float), velocity_m_s=np.array(v, float),
                                 covariance=COV6)


def sfix(t, p=(0.0, -2.0, 0.0), sigma=0.01):
    z = np.zeros(3)
    return PoseFix(t_s=t, position_m=np.array(p, float), R_df_a=np.eye(3), rpy_rad=z, quat_wxyz=np.array([1.0, 0, 0, 0]),
                   anchor_in_body_m=z, covariance_m2=np.eye(3) * sigma ** 2)


def test_into_the_fallback_at_the_first_overconfident_pose_and_back_after_the_trusted_run():
    rule = FallbackRule(FallbackConfig(resume_updates=3))
    assert rule.filter_pose(fpose(1.00)).out
    assert rule.pair_fix(sfix(1.005)) is None                     # not in the fallback: kept as the latest
    c = rule.filter_pose(fpose(1.01, "overconfident"))
    assert not c.out and rule.state == SINGLE and "fallback" in c.reason
    got = rule.catch_up()                                         # the latest pair's fix goes at once
    assert got is not None and got[1].out and got[1].source == SINGLE
    sw = got[1].switch
    assert sw.to == SINGLE and not sw.reset and sw.step_m == 0.0 and sw.since_s == 1.01
    assert rule.catch_up() is None
    assert rule.pair_fix(sfix(1.03)).out                          # then every pair's fix as it comes
    assert not rule.filter_pose(fpose(1.04)).out                  # trusted, 1 of 3
    assert not rule.filter_pose(fpose(1.05, "overconfident")).out  # the run starts again
    assert not rule.filter_pose(fpose(1.06)).out and not rule.filter_pose(fpose(1.07)).out
    back = rule.filter_pose(fpose(1.08))                          # third in a row: the filter's poses resume
    assert back.out and back.source == FILTER and back.switch.to == FILTER and not back.switch.reset
    assert rule.pair_fix(sfix(1.09)) is None
    s = rule.summary()
    assert s["out"] == {FILTER: 2, SINGLE: 2} and s["switches"] == 2 and s["switch_resets"] == 0
    assert s["seconds"] == pytest.approx(1.08 - 1.01)


def test_a_jump_beyond_the_noise_carries_a_reset_a_small_step_does_not():
    for offset, reset in ((0.02, False), (0.2, True)):            # 2 cm: 1.4 σ of 1 cm + 1 cm; 20 cm: 14 σ
        rule = FallbackRule()
        rule.filter_pose(fpose(1.0))
        rule.filter_pose(fpose(1.01, "overconfident"))
        c = rule.pair_fix(sfix(1.02, p=(offset, -2.0, 0.0)))
        assert c.out and c.switch.reset is reset
        assert c.switch.step_m == pytest.approx(offset)
        assert ("reset_counter + 1" in c.switch.reason) is reset


def test_the_step_is_taken_at_the_fixes_instant_with_the_filters_velocity():
    # the drone at 2 m/s: the filter's pose 20 ms before the fix is 4 cm behind — no step once carried there
    step, d2 = switch_step(fpose(1.0, v=(2.0, 0, 0)), sfix(1.02, p=(0.04, -2.0, 0.0)))
    assert step == pytest.approx(0.0, abs=1e-12) and d2 == pytest.approx(0.0, abs=1e-9)
    assert FallbackConfig().jump_bound == pytest.approx(16.266, abs=1e-3)  # χ²₃ at 0.999


def test_a_filter_reset_while_held_reaches_the_first_filter_pose_when_no_fix_went_out():
    rule = FallbackRule(FallbackConfig(resume_updates=2))
    rule.filter_pose(fpose(1.0))
    rule.filter_pose(fpose(1.01, "overconfident"))
    rule.filter_pose(fpose(1.02, "unknown", reset=True))          # the filter re-initialized meanwhile
    c = rule.filter_pose(fpose(1.03, "unknown"))
    assert c.out and c.switch.reset and "reset meanwhile" in c.switch.reason


def test_no_pose_older_than_the_last_passed_on_and_nofix_in_the_fallback():
    rule = FallbackRule(FallbackConfig(resume_updates=1))
    rule.filter_pose(fpose(1.0))
    rule.filter_pose(fpose(1.01, "overconfident"))
    assert not rule.pair_fix(NoFix(1.02, "no detection", "H")).out
    assert rule.pair_fix(sfix(1.05)).out
    c = rule.filter_pose(fpose(1.04))                             # trusted, resumes — but older than the fix
    assert not c.out and rule.state == FILTER and "not newer" in c.reason
    c = rule.filter_pose(fpose(1.06))
    assert c.out and c.switch is not None and c.switch.to == FILTER
    assert rule.summary()["single_nofix"] == 1


def test_disabled_sends_the_filter_whatever_the_monitor_says():
    rule = FallbackRule(FallbackConfig(enabled=False))
    assert all(rule.filter_pose(fpose(1 + 0.01 * k, "overconfident")).out for k in range(5))
    assert rule.pair_fix(sfix(1.1)) is None and rule.catch_up() is None and rule.state == FILTER


def test_bad_settings_name_the_parameter():
    for kw, name in (({"resume_updates": 0}, "resume_updates"), ({"jump_probability": 1.0}, "jump_probability"),
                     ({"enabled": "yes"}, "enabled")):
        with pytest.raises(ValueError, match=name):
            FallbackConfig(**kw)
    with pytest.raises(ValueError, match="config"):
        FallbackRule("no")
    with pytest.raises(ValueError, match="fallback"):
        LiveFilterSettings(fallback={"enabled": True})
    # recorded settings: the fallback round-trips; a recording from before it replays without one
    s = LiveFilterSettings(fallback=FallbackConfig(resume_updates=7))
    assert LiveFilterSettings.from_json(json.loads(json.dumps(s.to_json()))) == s
    assert LiveFilterSettings.from_json({}).fallback.enabled is False


@settings(max_examples=80, deadline=None)
@given(st.lists(st.tuples(st.sampled_from(["pose", "fix", "catch"]),
                          st.sampled_from(["consistent", "overconfident", "underconfident", "unknown", "invalid"]),
                          st.floats(-0.05, 0.05)), max_size=60),
       st.integers(1, 5))
def test_whatever_the_sequence_what_goes_out_is_one_source_at_a_time_each_newer(events, resume):
    """The rule's invariants: every pose passed on is newer than the one before; a filter pose goes out only while
    not in the fallback, a single-shot fix only in it; every switch is reported on the first pose of its new
    source; the time in fallback is never negative."""
    rule = FallbackRule(FallbackConfig(resume_updates=resume))
    t, last_out, outs = 1.0, -math.inf, []
    for kind, state, dx in events:
        t += 0.0125
        if kind == "pose":
            before = rule.state
            c = rule.filter_pose(fpose(t, state if state != "invalid" else "unknown", valid=state != "invalid",
                                       p=(dx, -2, 0)))
            if c.out:
                assert rule.state == FILTER and (before == FILTER or rule.state == FILTER)
                outs.append((t, c))
        elif kind == "fix":
            c = rule.pair_fix(sfix(t - 0.005, p=(dx, -2, 0)))
            if c is not None and c.out:
                assert rule.state == SINGLE
                outs.append((t - 0.005, c))
        else:
            got = rule.catch_up()
            if got is not None and got[1].out:
                outs.append((float(got[0].t_s), got[1]))
    for tt, c in outs:
        assert tt > last_out
        last_out = tt
    prev = FILTER
    for _, c in outs:
        if c.source != prev:
            assert c.switch is not None and c.switch.to == c.source
        prev = c.source
    assert rule.fallback_seconds() >= 0
    s = rule.summary()
    assert s["out"][FILTER] + s["out"][SINGLE] == len(outs) and s["switches"] == s["entered"] + s["resumed"]


# ---------------------------------------------------------------------------------------------- end to end
def overconfident(config):
    """The filter told measurement variances 5× smaller than its defaults (σ √5× too small)."""
    from dataclasses import replace

    k = 0.2
    return replace(config, measurement_variance_scale=config.measurement_variance_scale * k,
                   range_sigma_floor_m=config.range_sigma_floor_m * math.sqrt(k),
                   sin_sigma_floor=config.sin_sigma_floor * math.sqrt(k),
                   radial_velocity_sigma_m_s=config.radial_velocity_sigma_m_s * math.sqrt(k),
                   radial_velocity_sigma_floor_m_s=config.radial_velocity_sigma_floor_m_s * math.sqrt(k))


@pytest.fixture(scope="module")
def fallback_run(tmp_path_factory):
    """One short rehearsal with --method ekf whose filter is overconfident, recorded: (its JSON, the path)."""
    import mifly.field.live_filter as lf

    rec = tmp_path_factory.mktemp("fallback") / "flight.mcap"
    out = io.StringIO()
    orig = lf.filter_config_for
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(lf, "filter_config_for", lambda cal: (overconfident(orig(cal)[0]), orig(cal)[1]))
        with contextlib.redirect_stdout(out), pytest.raises(SystemExit) as exc:
            from mifly.cli.main import main
            main(["rehearse", "--seconds", "3", "--seed", "4", "--method", "ekf", "--record", str(rec), "--json"])
    assert exc.value.code in (0, 12)  # 12: a loaded host fell behind (counted)
    return json.loads(out.getvalue()), str(rec)


def test_the_fallback_sends_single_shot_fixes_live(fallback_run):
    from mifly.field.live_filter import fallback_status
    from mifly.flight_recording import FlightRecordingReader

    s, rec = fallback_run
    e = s["ekf"]
    fb = e["fallback"]
    assert e["consistency"]["state"] == "overconfident"
    assert fb["state"] == "single" and fb["entered"] >= 1 and fb["seconds"] > 1.0
    assert fb["sent"]["single"] > 30 and fb["sent"]["filter"] + fb["sent"]["single"] == s["sent"]
    assert s["stale_sent"] == 0 and s["errors"]["3d"]["p50"] < 0.05
    w = fb["recent_switches"][0]  # a reset only for a step beyond the noise
    assert w["to"] == "single" and w["reset"] == (w["mahalanobis"] > math.sqrt(FallbackConfig().jump_bound))
    assert "SINGLE-SHOT FIXES" in fallback_status(e) and "switches" in fallback_status(e)
    r = FlightRecordingReader(rec)
    singles = [x for x in r.fixes() if x.get("fallback")]
    assert sum(x["sent"] for x in singles) == fb["sent"]["single"]
    assert all(x["output"] == "single" for x in singles if x["sent"])
    held = [p for p in r.ekf_poses() if p["valid"] and p["output"] is None]
    assert held and all(p["not_sent_reason"].startswith("fallback") for p in held if p["consistency"] == "overconfident")
    assert any(ev["kind"] == "fallback" for ev in r.events())
    # the sent stream, both sources: each newer than the one before
    sent = sorted([p["t_s"] for p in r.ekf_poses() if p["sent"]] + [x["t_s"] for x in singles if x["sent"]])
    assert len(sent) == s["sent"] and np.all(np.diff(sent) > 0)


def test_localize_replays_the_sent_stream_the_fallback_included(fallback_run, capsys, tmp_path):
    from mifly.offline.poses_csv import read_poses_csv

    s, rec = fallback_run
    code, out, err = run(["localize", rec, "--method", "ekf", "-o", str(tmp_path / "p.csv"), "--json"], capsys)
    assert code == 0, err
    lf = json.loads(out)["live_filter"]
    assert lf["differing"] == 0 and lf["fallback"]["differing"] == 0 and lf["fallback"]["fixes"] > 30
    ss = lf["sent_stream"]
    assert ss["sent"] == ss["identical"] == s["sent"] and ss["single"] == s["ekf"]["fallback"]["sent"]["single"]
    rows = read_poses_csv(tmp_path / "p.csv")
    singles = [r for r in rows if r.get("method") == "single"]
    assert len(singles) == lf["fallback"]["fixes"] and sum(r.get("output") == "single" for r in singles) >= ss["single"]
    assert any(r.get("output") == "held" for r in rows)
