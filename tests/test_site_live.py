"""Several anchors through the live pipeline: `mifly run --site` localizes every pair against every anchor of the
site, sends site-frame poses, records which anchors each fused, and `mifly localize` on that recording rebuilds
the same poses; the CLI refuses a site together with an anchor."""
from __future__ import annotations


import numpy as np
import pytest

import test_pipeline_live as L
from mifly.core.localizer_config import LocalizerConfig
from mifly.core.site import site_document
from mifly.core.site_localizer import SiteLocalizer
from mifly.field.pipeline import LivePipeline, PipelineConfig
from mifly.sim import Scenario, trajectory_linear
from mifly.sim.demo import DEMO_SNR_DB_AT_1M
from mifly.sim.site_flight import SiteWorld, corridor_site, simulate_site_flight
from radar_hal.config import ChirpConfig

R256 = ChirpConfig().with_(samples_per_chirp=256)


def test_site_poses_through_the_live_pipeline_and_back_from_the_recording(tmp_path):
    from mifly.cli.localize import localize_file
    from mifly.flight_recording import FlightRecordingReader, FlightRecordingWriter
    from mifly.flight_recording.writer import radar_config_from_chirp

    site = corridor_site(2, 1.5)
    sc = Scenario(radar=R256, snr_db_at_1m=DEMO_SNR_DB_AT_1M, seed=4, frame_period_s={"H": 0.05, "V": 0.052},
                  frame_phase_s={"H": 0.001, "V": 0.011})
    flight = simulate_site_flight(sc, SiteWorld(site), trajectory_linear((0.5, -2.5, 0.0), (0.2, 0.0, 0.0),
                                                                          duration_s=1.2))
    lcfg = LocalizerConfig(iq_sign=sc.iq_sign)
    loc = SiteLocalizer({"H": R256, "V": R256}, site, sc.true_calibration, lcfg)
    rec = tmp_path / "site.mcap"
    settings = {"calibration": sc.true_calibration.to_dict(), "f_mod_hz": None, "site": site_document(site),
                "localizer": {"iq_sign": sc.iq_sign}}
    writer = FlightRecordingWriter(str(rec), radars={n: dict(radar_config_from_chirp(R256), frame_interval_s=0.05)
                                                     for n in "HV"}, settings=settings, fsync_interval_s=None)
    clock = L.Clock()
    feeder = L.Feeder(clock)
    link = L.FakeLink(clock, down=(9, 9))
    p = LivePipeline({"H": L.FakeRadar("H", flight.frames["H"], feeder),
                      "V": L.FakeRadar("V", flight.frames["V"], feeder)}, loc, link=link, heading_deg=0.0,
                     clock=clock, recorder=writer, config=PipelineConfig(max_fix_age_s=1.0))
    for t, rpy in zip(flight.imu.t_s - sc.imu_clock_offset_s, flight.imu.rpy_rad):  # as the link would give them
        seq = writer.write_attitude({"t_s": float(t), "t_fc_s": float(t), "arrival_s": float(t),
                                     "q_frd_ned_wxyz": [1.0, 0.0, 0.0, 0.0], "rpy_rad": [float(v) for v in rpy],
                                     "rate_rad_s": None})
        p.attitude.add(t, rpy, seq)
    s = L.run_fed(p, feeder, 120.0)
    writer.close()
    assert s.fixes >= 15 and s.sent == len(link.sent) and s.stale_sent == 0
    j = s.to_json()
    assert j["site"]["fixes_by_anchors"].get("A0+A1", 0) >= 0.8 * s.fixes, j["site"]
    # site-frame poses: the truth in the site frame
    fixes = [f for f in FlightRecordingReader(str(rec)).fixes() if f["status"] == "fix"]
    assert fixes and all(f["anchors"] for f in fixes)
    err = [np.linalg.norm(np.array(f["position_m"]) - flight.truth_at(f["t_s"])[0]) for f in fixes]
    assert np.median(err) < 0.05
    records, _ = localize_file(str(rec))
    off = {(r["frames"]["H"]["index"], r["frames"]["V"]["index"]): r for r in records
           if r["status"] == "fix"}
    for f in fixes:
        o = off[(f["frames"]["H"]["index"], f["frames"]["V"]["index"])]
        assert o["position_m"] == f["position_m"] and o["anchors"] == f["anchors"]


def test_run_refuses_a_site_with_an_anchor_and_a_site_without_a_heading(tmp_path, capsys):
    import yaml
    from mifly.cli.main import main

    site_file = tmp_path / "site.yaml"
    doc = site_document(corridor_site(2, 1.5))
    doc.pop("heading_deg")
    site_file.write_text(yaml.safe_dump(doc))
    base = ["run", "--radar-h", str(tmp_path / "h"), "--radar-v", str(tmp_path / "v"), "--mavlink",
            "udpin:127.0.0.1:0", "--site", str(site_file)]
    for extra, what in ((["--anchor-h-hz", "40000"], "give either --site FILE or the anchor"),
                        ([], "the site frame's heading is unknown")):
        with pytest.raises(SystemExit) as e:
            main(base + extra)
        err = capsys.readouterr().err
        assert e.value.code == 2 and what in err and err.count("\n") == 1, err
