"""`mifly eval` on a flight over a site: the poses are in the site frame, the alignment finds the site frame in the
motion capture's, and the report gives the error per anchor set fused (JSON "frame": "site", "by_anchors")."""
from __future__ import annotations

import json

import numpy as np
import pytest

from mifly.offline.site_recording import write_site_recording
from mifly.sim import Scenario
from mifly.sim.trajectory import Trajectory
from mifly.sim.demo import DEMO_SNR_DB_AT_1M
from mifly.sim.site_flight import SiteWorld, corridor_site, simulate_site_flight
from radar_hal.config import ChirpConfig

R256 = ChirpConfig().with_(samples_per_chirp=256)


@pytest.fixture(scope="module")
def site_flight(tmp_path_factory):
    from mifly.cli.localize import localize_file
    from mifly.flight_recording import FlightRecordingWriter
    from mifly.flight_recording.writer import radar_config_from_chirp
    from mifly.offline.eval.mocap import format_motive_csv
    from mifly.offline.eval.mocap_sim import default_setup, simulate_mocap

    site = corridor_site(2, 1.5)
    sc = Scenario(radar=R256, snr_db_at_1m=DEMO_SNR_DB_AT_1M, seed=5, frame_period_s={"H": 0.06, "V": 0.06},
                  frame_phase_s={"H": 0.001, "V": 0.011})
    # in front of both anchors, swaying on every axis (a motion the time alignment can lock onto)
    tr = Trajectory(duration_s=4.0, center_m=[0.75, -2.2, 0.0], pos_amp_m=[[0.7, 0.15, 0.15]],
                    pos_freq_hz=[0.35], pos_phase_rad=[[0.0, 1.0, 2.0]], rpy_amp_rad=[[0.05, 0.05, 0.1]],
                    rpy_freq_hz=[0.5], rpy_phase_rad=[[0.0, 1.5, 0.7]], name="site-eval")
    flight = simulate_site_flight(sc, SiteWorld(site), tr)
    d = tmp_path_factory.mktemp("site_eval")
    raw = d / "raw.mcap"
    write_site_recording(raw, sc, site, flight)
    records, _ = localize_file(str(raw))
    poses = d / "poses.mcap"  # a recording holding the fix records, as `mifly run --site --record` leaves one
    w = FlightRecordingWriter(str(poses), radars={n: radar_config_from_chirp(R256) for n in "HV"},
                              settings={"f_mod_hz": None}, fsync_interval_s=None)
    for r in records:
        w.write_fix(r)
    w.close()
    fixes = [r for r in records if r["status"] == "fix"]
    take = simulate_mocap(tr, default_setup(2), fixes[0]["t_s"], fixes[-1]["t_s"], t0_s=sc.frame_latency_s, seed=2)
    mocap = d / "take.csv"
    mocap.write_text(format_motive_csv(take))
    return poses, mocap, records


def test_track_from_site_records_names_the_anchor_sets(site_flight):
    from mifly.offline.eval.poses import track_from_records

    _, _, records = site_flight
    track = track_from_records(records, "site")
    assert track.frame == "site" and len(track.anchor_sets) == len(track.t_s)
    sets = {s for s, ok in zip(track.anchor_sets, track.fix) if ok}
    assert "A0+A1" in sets and all(s for s, ok in zip(track.anchor_sets, track.fix) if ok)
    assert all(s == "" for s, ok in zip(track.anchor_sets, track.fix) if not ok)


def test_eval_site_recording_against_motion_capture(site_flight, capsys):
    from mifly.cli.main import main

    poses, mocap, _ = site_flight
    with pytest.raises(SystemExit) as e:
        main(["eval", str(poses), "--mocap", str(mocap), "--rigid-body", "drone", "--json"])
    out = capsys.readouterr()
    assert e.value.code == 0, out.err
    j = json.loads(out.out)
    assert j["frame"] == "site" and j["flights"][0]["frame"] == "site"
    by = j["by_anchors"]
    assert sum(v["fixes"] for v in by.values()) == j["evaluated"] and "A0+A1" in by
    assert j["errors"]["3d"]["p50"] < 0.06 and j["alignment"]["rms_m"] < 0.08
    with pytest.raises(SystemExit) as e:
        main(["eval", str(poses), "--mocap", str(mocap), "--rigid-body", "drone"])
    out = capsys.readouterr()
    assert e.value.code == 0 and "site frame at (" in out.out and "by the anchors fused: " in out.out


def test_a_single_anchor_track_has_no_site_keys():
    from mifly.offline.eval.mocap import format_motive_csv, parse_motive_csv
    from mifly.offline.eval.mocap_sim import simulate_session
    from mifly.offline.eval.session import evaluate_flight

    s = simulate_session(1, 8.0)
    f = evaluate_flight(s.poses, parse_motive_csv(format_motive_csv(s.take), "drone"))
    assert s.poses.frame == "anchor" and "frame" not in f.to_json() and f.by_anchors() == {}
    assert np.isfinite(f.errors["3d"]).all()
