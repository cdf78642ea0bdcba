"""The joint calibration solve on observation-level synthetic data: recovery, RX-order flip, σ, refusals.

The observations here come from a forward model written independently of calibration.solve (radar-frame
direction from the full true mounting, FC attitude on its own clock); the frame-level simulator is exercised in
tests/test_calibration_pipeline.py.
"""
import math

import numpy as np
import pytest

from calibration.bench import PROCEDURE, Segment, Station, TrueErrors, draw_truth, station_motion
from calibration.data import AttitudeSeries, BenchStep, RadarSeries, frd_ned_to_body_enu, body_enu_to_frd_ned
from calibration.measurement_model import SolveOptions, canonical_mounting
from calibration.solve import CalibrationRefused, solve
from mifly.core.frames import DEFAULT_MOUNTING, euler_to_matrix, rot_z, wrap_angle
from radar_hal.config import ChirpConfig

CFG = ChirpConfig()
K = CFG.wavelength_m / (2 * np.pi * CFG.rx_spacing_m)
SIG_R, SIG_P = 0.003, 0.015
ARMS = {"H": np.array([0.03, 0.04, 0.01]), "V": np.array([-0.03, 0.04, -0.01])}


def synth_step(station, truth, rng, distance=None, on_axis=True, tape=True, frame_period=0.05, sample_offset=0.0,
               attitude_noise_rad=0.0):
    D = station.distance_m if distance is None else distance
    z = rng.uniform(-0.2, 0.2)
    x = rng.uniform(-0.01, 0.01) if on_axis else rng.uniform(-0.4, 0.4)
    p = np.array([x, -math.sqrt(D * D - x * x - z * z), z])
    motion = station_motion(station, p, np.deg2rad([1.0, -2.0, 5.0]))
    off = truth.imu_time_offset_s
    psi = math.radians(truth.heading_deg)
    t_fc = np.arange(-0.1 + off, motion.duration_s + 0.1 + off, 0.005)
    _, R_a = motion.pose(t_fc - off)
    if attitude_noise_rad:  # the FC's white attitude noise per axis and sample
        R_a = R_a @ euler_to_matrix(*(attitude_noise_rad * rng.standard_normal((3, len(t_fc)))))
    R_enu = rot_z(-psi) @ R_a
    att = AttitudeSeries(t_s=t_fc, t_host_s=t_fc - off + 0.5e-3,
                         R_body_enu=frd_ned_to_body_enu(body_enu_to_frd_ned(R_enu)))
    radars = {}
    for n, phase0 in (("H", 0.0013), ("V", 0.021)):
        rc = truth.radars[n]
        t = np.arange(phase0, motion.duration_s, frame_period)
        pos, Ra = motion.pose(t - sample_offset)  # the world at the frame's sampling centroid
        o = pos + Ra @ rc.lever_arm_m
        r = np.linalg.norm(o, axis=1)
        u_radar = np.einsum("ji,kj->ki", rc.R_body_from_radar, np.einsum("kji,kj->ki", Ra, -o / r[:, None]))
        s = u_radar[:, 0]
        # series times as the localizer gives them: the stamp (t_mid + latency) referred to the sampling centroid
        radars[n] = RadarSeries(t_s=t + rc.latency_s - sample_offset, range_m=r + rc.range_bias_m + SIG_R * rng.standard_normal(len(t)),
                                dphi_rad=wrap_angle(s / K + rc.rx_phase_offset_rad + SIG_P * rng.standard_normal(len(t))),
                                var_range_m2=np.full(len(t), SIG_R ** 2), var_dphi_rad2=np.full(len(t), SIG_P ** 2),
                                sin_per_rad=K)
    return BenchStep(name=station.name, radars=radars, attitude=att,
                     tape_distance_m=float(np.linalg.norm(p) + rng.uniform(-0.01, 0.01)) if tape else None,
                     on_axis=on_axis)


def synth_session(seed, stations=PROCEDURE, errors=TrueErrors(), **kw):
    truth = draw_truth(seed, errors)
    rng = np.random.default_rng(seed)
    return [synth_step(st, truth, rng, **kw) for st in stations], truth


OPTS = SolveOptions(attitude_sigma_rad=0.0, transport_min_s=0.5e-3, transport_sigma_s=1e-5, latency_floor_s=0.0)


@pytest.mark.parametrize("seed, flips", [(1, {"H": False, "V": False}), (2, {"H": True, "V": False}),
                                         (3, {"H": False, "V": True}), (4, {"H": True, "V": True})])
def test_recovers_every_parameter_and_the_flip(seed, flips):
    steps, truth = synth_session(seed, errors=TrueErrors(rx_order_reversed=flips))
    res = solve(steps, ARMS, OPTS)
    assert res.rx_order_reversed == flips
    p = res.parameters
    for n in ("H", "V"):
        t = truth.radars[n]
        assert abs(wrap_angle(p[f"{n}.rx_phase_offset_rad"]["value"] - t.rx_phase_offset_rad)) \
            < 4 * p[f"{n}.rx_phase_offset_rad"]["sigma"]
        assert abs(p[f"{n}.range_bias_m"]["value"] - t.range_bias_m) < 4 * p[f"{n}.range_bias_m"]["sigma"]
        assert abs(p[f"{n}.latency_s"]["value"] - t.latency_s) < 4 * p[f"{n}.latency_s"]["sigma"]
        b = np.asarray(p[f"{n}.R_body_from_radar"]["value"])[:, 0]
        angle = math.degrees(math.acos(min(1.0, b @ t.R_body_from_radar[:, 0])))
        assert angle < 4 * p[f"{n}.R_body_from_radar"]["sigma"]
        # The reported rotation keeps the nominal (or flipped) boresight: the localizer's "in front" side.
        R = np.asarray(p[f"{n}.R_body_from_radar"]["value"])
        assert R[:, 1] @ DEFAULT_MOUNTING[n][0][:, 1] > 0.9
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-9) and np.linalg.det(R) > 0
    dh = (p["heading_deg"]["value"] - truth.heading_deg + 180) % 360 - 180
    assert abs(dh) < 4 * p["heading_deg"]["sigma"]
    assert abs(p["imu_time_offset_s"]["value"] - truth.imu_time_offset_s) < 1e-4
    assert 0.7 < res.residuals["chi2_per_dof"] < 1.3


def test_sigma_matches_monte_carlo_spread():
    """σ from the covariance against the spread of the estimates over noise draws (same truth, same motion)."""
    truth_steps = []
    errs = {"H.rx_phase_offset_rad": [], "V.range_bias_m": [], "heading_deg": [], "H.latency_s": []}
    sig = {k: [] for k in errs}
    truth = draw_truth(11)
    for k in range(12):
        rng = np.random.default_rng(100 + k)
        steps = [synth_step(st, truth, rng) for st in PROCEDURE[:2]]
        res = solve(steps, ARMS, OPTS)
        for name in errs:
            v = res.parameters[name]["value"]
            tv = {"H.rx_phase_offset_rad": truth.radars["H"].rx_phase_offset_rad,
                  "V.range_bias_m": truth.radars["V"].range_bias_m, "heading_deg": truth.heading_deg,
                  "H.latency_s": truth.radars["H"].latency_s}[name]
            e = v - tv
            if name == "heading_deg":
                e = (e + 180) % 360 - 180
            errs[name].append(e)
            sig[name].append(res.parameters[name]["sigma"])
        truth_steps.append(steps)
    for name in errs:
        spread = np.std(errs[name], ddof=1)
        ratio = np.median(sig[name]) / spread
        assert 0.55 < ratio < 1.8, (name, ratio)  # 12 draws: the spread itself is uncertain by ~±25 %


def test_latency_sigma_holds_with_white_attitude_noise():
    """0.2° of white attitude noise per 200-Hz sample: the latencies' σ against their spread over noise draws. The
    fitted latency is a time shift of the interpolated attitude stream, so the stream's noise slope must neither
    scatter it nor pass for motion in its σ (hw_docs/calibration.md §6)."""
    truth = draw_truth(12)
    opts = SolveOptions(transport_min_s=0.5e-3, transport_sigma_s=1e-5, latency_floor_s=0.0)
    errs, sig = {"H": [], "V": []}, {"H": [], "V": []}
    for k in range(12):
        rng = np.random.default_rng(200 + k)
        steps = [synth_step(st, truth, rng, attitude_noise_rad=math.radians(0.2)) for st in PROCEDURE[:2]]
        res = solve(steps, ARMS, opts)
        for n in errs:
            errs[n].append(res.parameters[f"{n}.latency_s"]["value"] - truth.radars[n].latency_s)
            sig[n].append(res.parameters[f"{n}.latency_s"]["sigma"])
    for n in errs:
        ratio = np.median(sig[n]) / np.std(errs[n], ddof=1)
        assert 0.6 < ratio < 1.8, (n, ratio)  # 12 draws: the spread itself is uncertain by ~±25 %


def test_latency_is_referred_to_the_sampling_centroid():
    """Measurements that refer to t_mid − Δ (the frames' sample centroid): with the series at the observation
    times t_c (stamp − Δ) the solve returns latency = stamp − t_mid; with the series at the stamps it is late by Δ."""
    delta = 8e-3  # large against the latency σ (0.5–0.9 ms here), so the test can tell
    steps, truth = synth_session(5, sample_offset=delta)
    res = solve(steps, ARMS, OPTS)
    blind = [BenchStep(name=s.name, radars={n: RadarSeries(r.t_s + delta, r.range_m, r.dphi_rad, r.var_range_m2,
                                                           r.var_dphi_rad2, r.sin_per_rad, r.rejected)
                                            for n, r in s.radars.items()},
                       attitude=s.attitude, tape_distance_m=s.tape_distance_m, on_axis=s.on_axis) for s in steps]
    res_blind = solve(blind, ARMS, OPTS)
    for n in ("H", "V"):
        p, t = res.parameters[f"{n}.latency_s"], truth.radars[n].latency_s
        assert p["sigma"] < delta / 8
        assert abs(p["value"] - t) < 4 * p["sigma"]
        assert abs(res_blind.parameters[f"{n}.latency_s"]["value"] - t - delta) < 4 * p["sigma"]


def test_canonical_mounting_reaches_any_baseline():
    rng = np.random.default_rng(0)
    for n in ("H", "V"):
        for _ in range(50):
            b = rng.standard_normal(3)
            b /= np.linalg.norm(b)
            R0, w = canonical_mounting(n, b)
            from scipy.spatial.transform import Rotation
            R = R0 @ Rotation.from_rotvec(w).as_matrix()
            assert np.allclose(R[:, 0], b, atol=1e-12)
            assert abs(w[0]) < 1e-12 and np.linalg.norm(w) <= math.pi / 2 + 1e-9


def _pan_only():
    segs = (Segment(4.0, (0, 0, 0), "hold"), Segment(1.5, (0, 0, 30), "pan"), Segment(3.0, (0, 0, -30), "pan"),
            Segment(1.5, (0, 0, 0), "pan"))
    return tuple(Station(f"pan-{d}", d, segs) for d in (2.0, 1.5, 2.6))


def test_no_tilt_is_refused_naming_the_parameter_and_the_motion():
    steps, _ = synth_session(5, stations=_pan_only())
    with pytest.raises(CalibrationRefused) as exc:
        solve(steps, ARMS, OPTS)
    msg = str(exc.value)
    assert "V.R_body_from_radar" in msg or "V.rx_phase_offset_rad" in msg
    assert "no tilt: add a pitch sweep of ±15°" in msg


def test_no_tape_is_refused():
    steps, _ = synth_session(6, tape=False)
    with pytest.raises(CalibrationRefused) as exc:
        solve(steps, ARMS, OPTS)
    msg = str(exc.value)
    assert "H.range_bias_m" in msg and "V.range_bias_m" in msg
    assert "tape" in msg


def test_no_axis_station_refuses_heading():
    steps, _ = synth_session(7, on_axis=False)
    with pytest.raises(CalibrationRefused) as exc:
        solve(steps, ARMS, OPTS)
    assert "heading_deg" in str(exc.value) and "anchor's axis" in str(exc.value)


def test_bad_input():
    with pytest.raises(ValueError, match="steps"):
        solve([], ARMS)
    steps, _ = synth_session(8, stations=PROCEDURE[:1])
    empty = RadarSeries(np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0), K, 120)
    bad = BenchStep(name="dark", radars={"H": empty, "V": steps[0].radars["V"]}, attitude=steps[0].attitude,
                    tape_distance_m=2.0, on_axis=True)
    with pytest.raises(CalibrationRefused, match="dark: radar H saw the anchor in only 0 frames"):
        solve([bad], ARMS)
    with pytest.raises(ValueError, match="var_range_m2"):
        RadarSeries(np.zeros(2), np.zeros(2), np.zeros(2), np.zeros(2), np.ones(2), K)
