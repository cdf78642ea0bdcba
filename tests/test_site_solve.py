"""`mifly site solve`: a simulated survey flight (two anchors seen together, the autopilot's attitude biased as the
simulator's IMU is) recovers the true anchor positions within 3σ of the stated covariance, writes a site file that
`mifly site check` accepts, reports σ, observability and co-visible pairs; bad input is one stderr line and the
documented exit code."""
from __future__ import annotations

import json

import numpy as np
import pytest
import yaml

from mifly.core.site import site_document, site_from_document
from mifly.sim import Scenario, trajectory_linear
from mifly.sim.demo import DEMO_SNR_DB_AT_1M
from mifly.offline.site_recording import write_site_recording
from mifly.sim.site_flight import SiteWorld, corridor_site, simulate_site_flight
from radar_hal.config import ChirpConfig

R256 = ChirpConfig().with_(samples_per_chirp=256)
PERIODS = dict(frame_period_s={"H": 0.05, "V": 0.052}, frame_phase_s={"H": 0.001, "V": 0.011})


def _prior(truth, dx=0.10, dy=-0.05):
    doc = site_document(truth)
    doc["anchors"][1]["position_m"][0] += dx  # the prior a tape gave: 11 cm off
    doc["anchors"][1]["position_m"][1] += dy
    return site_from_document(doc)


@pytest.fixture(scope="module")
def survey(tmp_path_factory):
    truth = corridor_site(2, 1.5)
    sc = Scenario(radar=R256, snr_db_at_1m=DEMO_SNR_DB_AT_1M, seed=1, **PERIODS)
    flight = simulate_site_flight(sc, SiteWorld(truth), trajectory_linear((0.2, -2.5, 0.0), (0.37, 0.0, 0.0),
                                                                          duration_s=3.0))
    path = tmp_path_factory.mktemp("survey") / "survey.mcap"
    write_site_recording(path, sc, _prior(truth), flight)
    return truth, path


def _run(args, capsys):
    from mifly.cli.main import main

    with pytest.raises(SystemExit) as e:
        main(args)
    out = capsys.readouterr()
    return e.value.code, out.out, out.err


def test_a_simulated_survey_recovers_the_truth_within_3_sigma(survey, tmp_path, capsys):
    truth, rec = survey
    out = tmp_path / "site.yaml"
    code, text, err = _run(["site", "solve", str(rec), "-o", str(out), "--json"], capsys)
    assert code == 0, err
    j = json.loads(text)
    assert j["covisible_pairs"]["A0+A1"] >= 40 and j["pairs_used"] == j["covisible_pairs"]["A0+A1"]
    a1 = next(a for a in j["anchors"] if a["id"] == "A1")
    assert a1["role"] == "solved" and set(a1["observability"]) >= {"weakest_sigma_m", "weakest_axis", "ratio"}
    err_m = np.array(a1["position_m"]) - truth.anchor("A1").position_m
    C = np.array(a1["covariance_m2"])
    assert np.all(np.abs(err_m) < 3 * np.sqrt(np.diag(C))), (err_m, np.sqrt(np.diag(C)))
    assert float(err_m @ np.linalg.solve(C, err_m)) < 14.2  # χ²(3) at 0.997 (3σ)
    # the attitude's systematic part is stated, and the random part alone would not cover the error
    assert max(a1["sigma_attitude_m"]) > max(a1["sigma_random_m"])
    # the file: the solved anchor with its σ, the reference untouched; `mifly site check` takes it
    doc = yaml.safe_load(out.read_text())
    assert doc["anchors"][1]["source"] == "solved" and doc["anchors"][0]["position_m"] == [0.0, 0.0, 0.0]
    assert doc["provenance"]["survey"]["pairs_used"] == j["pairs_used"]
    code, _, err = _run(["site", "check", str(out), "--samples", "256"], capsys)
    assert code == 0, err


def test_text_report_and_an_existing_output(survey, tmp_path, capsys):
    _, rec = survey
    out = tmp_path / "site.yaml"
    out.write_text("x")
    code, _, err = _run(["site", "solve", str(rec), "-o", str(out)], capsys)
    assert code == 2 and "--overwrite" in err and err.count("\n") == 1
    code, text, err = _run(["site", "solve", str(rec), "-o", str(out), "--overwrite", "--reference", "A1"], capsys)
    assert code == 0, err
    assert "A1: reference" in text and "A0: (" in text and "seen with A1" in text and "weakest" in text


def test_a_recording_without_a_site_or_unreadable(tmp_path, capsys):
    from mifly.flight_recording import FlightRecordingWriter
    from mifly.flight_recording.writer import radar_config_from_chirp

    rec = tmp_path / "one.mcap"
    FlightRecordingWriter(str(rec), radars={n: radar_config_from_chirp(R256) for n in "HV"},
                          settings={"f_mod_hz": {"H": 40000.0, "V": 66000.0}}, fsync_interval_s=None).close()
    code, _, err = _run(["site", "solve", str(rec), "-o", str(tmp_path / "s.yaml")], capsys)
    assert code == 2 and "not flown with a site" in err and err.count("\n") == 1 and "Traceback" not in err
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not a recording")
    code, _, err = _run(["site", "solve", str(bad), "-o", str(tmp_path / "s.yaml")], capsys)
    assert code == 9 and "cannot read recording" in err and err.count("\n") == 1


def test_a_bad_reference_is_named_before_any_localization(survey, tmp_path, capsys, monkeypatch):
    import mifly.cli.site as cli_site

    _, rec = survey
    monkeypatch.setattr(cli_site, "survey_pairs", lambda *a: pytest.fail("localized before the checks"))
    code, _, err = _run(["site", "solve", str(rec), "-o", str(tmp_path / "s.yaml"), "--reference", "Q"], capsys)
    assert code == 2 and "--reference: 'Q' is not an anchor of the site (A0, A1)" in err


def test_only_one_anchor_seen_is_refused(tmp_path, capsys):
    truth = corridor_site(2, 1.5)
    only_a0 = site_from_document({**site_document(truth), "anchors": site_document(truth)["anchors"][:1]})
    sc = Scenario(radar=R256, snr_db_at_1m=DEMO_SNR_DB_AT_1M, seed=2, **PERIODS)
    flight = simulate_site_flight(sc, SiteWorld(only_a0), trajectory_linear((0.0, -2.0, 0.0), (0.0, 0.0, 0.0),
                                                                            duration_s=0.4))
    rec = tmp_path / "a0.mcap"
    write_site_recording(rec, sc, truth, flight)  # flown with both anchors in the site file; only A0 exists
    code, _, err = _run(["site", "solve", str(rec), "-o", str(tmp_path / "s.yaml")], capsys)
    assert code == 4 and "survey refused: only anchor A0 was ever detected" in err and err.count("\n") == 1


def test_never_together_is_refused(survey, tmp_path, capsys, monkeypatch):
    import mifly.cli.site as cli_site

    truth, rec = survey
    apart = [{"A0": (np.zeros(3), np.eye(3))}, {"A1": (np.zeros(3), np.eye(3))}]
    monkeypatch.setattr(cli_site, "survey_pairs", lambda path, opened=None: (truth, apart))
    code, _, err = _run(["site", "solve", str(rec), "-o", str(tmp_path / "s.yaml")], capsys)
    assert code == 4 and "never two in one pair" in err and err.count("\n") == 1
