"""The survey procedure (hw_docs/site.md §3): a seeded simulated survey flight (`survey_flight`, two anchors 3 m apart,
the autopilot's attitude biased as the simulator's IMU is) through `mifly site solve --align` recovers the truth
within 3σ with σ along the anchors' line below 1 cm and the heading offset within 3σ; the solve's heading offset,
its correlated-fix widening and its outlier screening on synthetic fixes; bad input is one clear error naming the
parameter."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from mifly.core.site import site_document, site_from_document
from mifly.core.site_survey import solve_anchor_positions
from mifly.offline.site_recording import write_site_recording
from mifly.sim import Scenario
from mifly.sim.demo import DEMO_SNR_DB_AT_1M
from mifly.sim.scenario import ImuModel
from mifly.sim.site_flight import SiteWorld, corridor_site, simulate_site_flight
from mifly.sim.site_scenarios import survey_flight
from radar_hal.config import ChirpConfig
from test_cli_radar import run

R256 = ChirpConfig().with_(samples_per_chirp=256)
PERIODS = dict(frame_period_s={"H": 0.1, "V": 0.1}, frame_phase_s={"H": 0.001, "V": 0.011})


@pytest.fixture(scope="module")
def survey(tmp_path_factory):
    truth = corridor_site(2, 3.0)
    sc = Scenario(radar=R256, snr_db_at_1m=DEMO_SNR_DB_AT_1M, seed=1, **PERIODS)
    flight = simulate_site_flight(sc, SiteWorld(truth), survey_flight(truth, "A0", "A1", duration_s=15.0))
    doc = site_document(truth)
    doc["anchors"][1]["position_m"][0] += 0.12  # the tape's prior: 12 cm short along the wall (its bearing is x)
    path = tmp_path_factory.mktemp("survey") / "survey.mcap"
    write_site_recording(path, sc, site_from_document(doc), flight)
    return truth, path


def test_a_survey_flight_recovers_the_truth_within_3_sigma(survey, tmp_path, capsys):
    truth, rec = survey
    out = tmp_path / "site.yaml"
    code, text, err = run(["site", "solve", str(rec), "-o", str(out), "--align", "A1", "--json"], capsys)
    assert code == 0, err
    j = json.loads(text)
    assert j["aligned_to"] == "A1" and j["pairs_used"] >= 120 and j["correlation_time"] >= 1.0
    a1 = next(a for a in j["anchors"] if a["id"] == "A1")
    err_m = np.array(a1["position_m"]) - truth.anchor("A1").position_m
    s = np.array(a1["sigma_m"])
    assert s[0] < 0.01 and s[1] < 1e-3  # along the line: below 1 cm; across it: the frame's definition
    assert np.all(np.abs(err_m) <= 3 * s + 1e-6), (err_m, s)
    # the vertical is the autopilot's level (not seen by a flight facing one wall): its prior's σ × the distance
    assert s[2] == pytest.approx(3.0 * math.radians(0.5), rel=0.1)
    heading, heading_sigma = j["attitude_offset"]["deg"][2], j["attitude_offset"]["sigma_deg"][2]
    true_heading = math.degrees(ImuModel().bias_rad[2])
    assert heading_sigma < 0.2 and abs(heading - true_heading) <= 3 * heading_sigma, (heading, heading_sigma)
    assert a1["separation_m"] == pytest.approx(3.0, abs=3 * s[0] + 1e-6)
    code, text, err = run(["site", "solve", str(rec), "-o", str(out), "--overwrite", "--align", "A1"], capsys)
    assert code == 0 and "heading" in text and "axes aligned to A1" in text and "correlated over" in text


@pytest.mark.parametrize("opt, msg", [("Q", "--align: 'Q' must be an anchor of the site other than the reference"),
                                      ("A0", "--align: 'A0' must be an anchor of the site other than the reference")])
def test_a_bad_align_is_one_line_naming_the_option(survey, tmp_path, capsys, opt, msg):
    _, rec = survey
    code, _, err = run(["site", "solve", str(rec), "-o", str(tmp_path / "s.yaml"), "--align", opt], capsys)
    assert code == 2 and msg in err and err.count("\n") == 1 and "Traceback" not in err


TRUE = {"A": np.zeros(3), "B": np.array([3.0, 0.0, 0.0])}


def _fixes(rng, n, *, heading_rad=0.0, rho=0.0, outliers=0, sigma=(0.01, 0.006, 0.02)):
    """Synthetic fixes of two anchors 3 m apart, the drone wandering in front of them, its heading turning ±20°; the
    fixes turned by a constant heading offset, their errors AR(1) with coefficient ``rho`` (stationary, the stated
    covariance the marginal one)."""
    C = np.diag(np.square(sigma))
    L = np.linalg.cholesky(C)
    e = {k: L @ rng.standard_normal(3) for k in TRUE}
    Rz = lambda a: np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1.0]])  # noqa
    pairs = []
    for i in range(n):
        p = np.array([1.5 + 0.7 * math.sin(i / 17), -2.1 + 0.4 * math.sin(i / 23), 0.3 * math.sin(i / 11)])
        R = Rz(math.radians(20) * math.sin(i / 31))
        pair = {}
        for k in TRUE:
            e[k] = rho * e[k] + math.sqrt(1 - rho * rho) * (L @ rng.standard_normal(3))
            f = Rz(heading_rad) @ (p - TRUE[k]) + e[k]
            if i < outliers and k == "B":  # a reflection taken for B
                f = f + np.array([0.8, -0.5, 0.3])
            pair[k] = (f, C, R)
        pairs.append(pair)
    return pairs


def test_the_aligned_solve_finds_the_heading_offset_and_invents_no_information_without_it():
    rng = np.random.default_rng(5)
    z = []
    for _ in range(40):
        pairs = _fixes(rng, 150, heading_rad=math.radians(0.4))
        r = solve_anchor_positions(pairs, "A", TRUE["A"], ["A", "B"], attitude_sigma_rad=(0.0, math.radians(0.5)),
                                   align_id="B", align_position_m=TRUE["B"], correlated=False)
        z.append((r.attitude_offset_rad[2] - math.radians(0.4)) / math.sqrt(r.attitude_offset_covariance_rad2[2, 2]))
        assert abs(r.positions_m["B"][1]) < 1e-9  # the frame's definition
    assert abs(np.mean(z)) < 0.5 and 0.6 < np.std(z) < 1.4
    # without --align the offset is a turn of the whole layout: the fixes cannot narrow its prior
    r = solve_anchor_positions(pairs, "A", TRUE["A"], ["A", "B"], attitude_sigma_rad=(0.0, math.radians(0.5)),
                               correlated=False)
    assert math.sqrt(r.covariance_m2["B"][1, 1]) >= 0.99 * 3.0 * math.radians(0.5)


def test_correlated_fixes_widen_the_covariance_to_an_honest_one():
    rng = np.random.default_rng(6)
    nees = {True: [], False: []}
    taus = []
    for _ in range(60):
        pairs = _fixes(rng, 300, rho=0.9)
        for corr in (True, False):
            r = solve_anchor_positions(pairs, "A", TRUE["A"], ["A", "B"], correlated=corr)
            e = r.positions_m["B"] - TRUE["B"]
            nees[corr].append(float(e @ np.linalg.solve(r.covariance_m2["B"], e)))
            if corr:
                taus.append(r.correlation_time)
    assert np.median(taus) > 5  # AR(1) with 0.9: 19 in theory; the estimate is truncated where ρ reaches noise
    assert np.mean(nees[False]) > 10  # independent fixes assumed: the σ far too small
    assert np.mean(nees[True]) < 6.0  # χ²(3): mean 3


def test_gross_outliers_are_screened_before_the_fit():
    r = solve_anchor_positions(_fixes(np.random.default_rng(7), 100, outliers=8), "A", TRUE["A"], ["A", "B"])
    assert r.pairs_rejected >= 8
    e = r.positions_m["B"] - TRUE["B"]
    assert np.all(np.abs(e) < 3 * np.sqrt(np.diag(r.covariance_m2["B"])))


@pytest.mark.parametrize("kw, msg", [
    (dict(estimate_attitude="tilt"), "estimate_attitude must be one of heading, all, none"),
    (dict(align_id="Z", align_position_m=[3, 0, 0]), "align_id 'Z' must be one of the anchors other than"),
    (dict(align_id="A", align_position_m=[3, 0, 0]), "align_id 'A' must be one of the anchors other than"),
    (dict(align_id="B"), "align_position_m must be 3 finite numbers"),
    (dict(align_id="B", align_position_m=[0.02, 0.0, 1.0]), "align_position_m: anchor B is 0.020 m from the"),
    (dict(pairs=[{"A": (np.zeros(3), np.eye(3), np.eye(3), 1), "B": (np.zeros(3), np.eye(3))}]),
     r"pairs\[0\]\['A'\] must be \(fix \(3,\), covariance \(3, 3\)\[, attitude \(3, 3\)\]\)"),
    (dict(pairs=[{"A": (np.zeros(3), np.eye(3), np.eye(2)), "B": (np.zeros(3), np.eye(3))}]),
     r"pairs\[0\]\['A'\] must be"),
])
def test_bad_solve_input_is_named(kw, msg):
    args = dict(pairs=[], reference_id="A", reference_position_m=[0, 0, 0], anchor_ids=["A", "B"])
    args.update(kw)
    with pytest.raises(ValueError, match=msg):
        solve_anchor_positions(**args)


@pytest.mark.parametrize("kw, msg", [
    (dict(standoff_m=9.0), "survey_flight: standoff_m must be within"),
    (dict(yaw_sway_deg=60.0), "survey_flight: yaw_sway_deg must be within"),
])
def test_bad_survey_flight_is_named(kw, msg):
    with pytest.raises(ValueError, match=msg):
        survey_flight(corridor_site(2, 3.0), "A0", "A1", **kw)


def test_a_survey_flight_of_anchors_on_two_walls_is_refused():
    doc = site_document(corridor_site(2, 3.0))
    doc["anchors"][1]["yaw_deg"] = 90.0
    with pytest.raises(ValueError, match="survey_flight: anchors A0 and A1 face different ways"):
        survey_flight(site_from_document(doc), "A0", "A1")
