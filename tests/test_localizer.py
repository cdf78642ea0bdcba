"""The localizer end to end on first-principles synthetic frames: accuracy vs the baseline, NoFix reasons,
calibration, pairing, IMU fusion and bad input."""
import dataclasses

import numpy as np
import pytest

from mifly.core.calibration_record import Calibration, RadarCalibration
from mifly.core.frames import DEFAULT_MOUNTING, euler_to_matrix, quat_to_matrix, rot_x, rot_z
from mifly.core.imu import ImuLog
from mifly.core.localizer import Localizer, LocalizerConfig, NoFix, PoseFix, RadarObservation
from radar_hal.config import ChirpConfig
from radar_hal.frame import RadarFrame
from test_localizer_synth import Scene, anchor_if, pose_truth, radar_view, to_frame

CFG = ChirpConfig()
F_MOD = {"H": 40e3, "V": 66e3}
IMU_STILL = ImuLog(np.array([-10.0, 100.0]), np.zeros((2, 3)))
CLUTTER = [(0.05, 45.0), (1.4, 30.0), (3.3, 25.0)]  # TX leakage and two reflectors, dB over noise
MILD_CLUTTER = [(0.05, 35.0), (1.4, 25.0), (3.3, 20.0)]


def frames_for(p_drone, rpy, t, rng, mounting=None, arms=None, scene_h=None, scene_v=None, dt_v=0.001, **kw):
    """One H and one V frame for a drone at ``p_drone`` (anchor frame) with attitude ``rpy``."""
    p_anch, _ = pose_truth(p_drone, rpy)
    out = []
    for name, extra, dt in (("H", scene_h or {}, 0.0), ("V", scene_v or {}, dt_v)):
        R = None if mounting is None else mounting[name]
        a = None if arms is None else arms[name]
        r, s = radar_view(p_anch, name, R, a)
        other = F_MOD["V" if name == "H" else "H"]
        sc = Scene(range_m=r, sin_angle=s, f_mod_hz=F_MOD[name], cross_f_mod_hz=other, **{**kw, **extra})
        out.append(to_frame(anchor_if(CFG, sc, t + dt, rng), t + dt))
    return out


def localizer(method="mifly", calibration=None, **cfg):
    return Localizer({"H": CFG, "V": CFG}, F_MOD, calibration, LocalizerConfig(method=method, **cfg))


def random_poses(rng, n):
    p = np.stack([rng.uniform(-0.6, 0.6, n), rng.uniform(-3.0, -1.5, n), rng.uniform(-0.5, 0.5, n)], axis=1)
    rpy = rng.uniform(-5, 5, (n, 3)) * np.pi / 180
    return p, rpy


def test_ours_beats_the_baseline_on_the_same_frames():
    rng = np.random.default_rng(21)
    n = 50
    p, rpy = random_poses(rng, n)
    t = np.arange(n) * 0.05
    pairs = [frames_for(p[i], rpy[i], t[i], rng, clutter=MILD_CLUTTER) for i in range(n)]
    imu = ImuLog(t, rpy)
    err = {}
    for method, min_rate in (("mifly", 0.95), ("baseline", 0.3)):
        out = localizer(method).run([a for a, _ in pairs], [b for _, b in pairs], imu)
        ok = [(o, p[i]) for i, o in enumerate(out) if isinstance(o, PoseFix)]
        assert len(ok) >= min_rate * n
        err[method] = np.array([np.linalg.norm(o.position_m - q) for o, q in ok])
        assert all(o.method == method for o, _ in ok)
    assert np.median(err["mifly"]) <= 0.035
    assert np.median(err["mifly"]) <= 0.5 * np.median(err["baseline"])
    assert np.median(err["baseline"]) >= 0.04  # the baseline is really the paper's single-chirp method


def test_posefix_fields_are_consistent():
    rng = np.random.default_rng(22)
    rpy = np.array([0.05, -0.03, 0.2])
    fh, fv = frames_for([0.3, -2.0, 0.2], rpy, 1.0, rng)
    loc = localizer()
    fix = loc.fix(fh, fv, ImuLog(np.array([0.0, 2.0]), np.tile(rpy, (2, 1))))
    assert isinstance(fix, PoseFix)
    # the mean of the two stamps, referred to the frames' sampling centroid (hw_docs/frames.md §8)
    assert fix.t_s == pytest.approx(1.0005 - loc._setup["H"].cfg.sampling_centroid_offset_s)
    assert np.allclose(fix.R_df_a, euler_to_matrix(*rpy))
    assert np.allclose(fix.rpy_rad, rpy)
    assert np.allclose(quat_to_matrix(fix.quat_wxyz), fix.R_df_a) and fix.quat_wxyz[0] >= 0
    assert np.allclose(fix.position_m, -fix.R_df_a @ fix.anchor_in_body_m)
    assert np.all(np.linalg.eigvalsh(fix.covariance_m2) > 0)
    assert set(fix.snr_db) == {"H", "V"} and all(isinstance(o, RadarObservation) for o in fix.observations.values())
    assert np.linalg.norm(fix.position_m - [0.3, -2.0, 0.2]) < 0.05
    o = fix.observations["H"]
    assert o.f_mod_measured_hz == pytest.approx(40e3, abs=100)
    assert o.snr_post_fft_db == pytest.approx(20.0, abs=1.5)


def test_calibration_terms_are_applied():
    rng = np.random.default_rng(23)
    mounting = {"H": rot_z(0.06) @ DEFAULT_MOUNTING["H"][0], "V": rot_x(-0.05) @ DEFAULT_MOUNTING["V"][0]}
    arms = {"H": np.array([0.05, 0.02, 0.0]), "V": np.array([-0.05, 0.0, 0.03])}
    delta = {"H": 0.3, "V": -0.2}
    bias = {"H": 0.12, "V": -0.08}
    cal = Calibration(radars={n: RadarCalibration(rx_phase_offset_rad=delta[n], range_bias_m=bias[n],
                                                  R_body_from_radar=mounting[n], lever_arm_m=arms[n])
                              for n in ("H", "V")})
    p_true = np.array([0.4, -2.2, -0.3])
    errs = {"calibrated": [], "identity": []}
    for k in range(6):
        # the board adds the phase offset to Δφ and the bias to the range (frames.md §7)
        fr = frames_for(p_true, np.zeros(3), 0.1 * k, rng, mounting, arms, eta_db=30.0,
                        scene_h={"rx_phase_extra": delta["H"], "range_extra_m": bias["H"]},
                        scene_v={"rx_phase_extra": delta["V"], "range_extra_m": bias["V"]})
        for key, c in (("calibrated", cal), ("identity", None)):
            fix = localizer(calibration=c).fix(*fr, IMU_STILL)
            errs[key].append(np.linalg.norm(fix.position_m - p_true) if isinstance(fix, PoseFix) else np.inf)
    assert np.median(errs["calibrated"]) < 0.012
    assert np.median(errs["identity"]) > 0.1


def test_iq_sign_conjugates_the_spectrum():
    rng = np.random.default_rng(24)
    fh, fv = frames_for([0.2, -2.0, 0.1], np.zeros(3), 0.0, rng, iq_sign=-1)
    fix = localizer(iq_sign=-1).fix(fh, fv, IMU_STILL)
    assert isinstance(fix, PoseFix) and np.linalg.norm(fix.position_m - [0.2, -2.0, 0.1]) < 0.05
    wrong = localizer(iq_sign=1).fix(fh, fv, IMU_STILL)
    assert isinstance(wrong, NoFix) or np.linalg.norm(wrong.position_m - [0.2, -2.0, 0.1]) > 0.2


def test_doppler_is_measured_and_removed_from_the_range():
    rng = np.random.default_rng(25)
    r = 2.0
    errs = {True: [], False: []}
    vel = []
    for k in range(6):
        frame = to_frame(anchor_if(CFG, Scene(range_m=r, velocity_m_s=1.0, eta_db=25.0), 0.1 * k, rng), 0.1 * k)
        for corr in (True, False):
            o = localizer(doppler_correction=corr).observe("H", frame)
            errs[corr].append(o.range_m - r)
            vel.append(o.radial_velocity_m_s)
    assert np.mean(vel) == pytest.approx(1.0, abs=0.05)
    assert abs(np.mean(errs[True])) < 0.005
    assert np.mean(errs[False]) == pytest.approx(2 * CFG.center_hz / 299_792_458.0 / CFG.beat_hz_per_m, abs=0.005)
    assert np.isnan(localizer("baseline").observe("H", frame).radial_velocity_m_s)


def test_anchor_clock_error_moves_the_baseline_but_not_ours():
    rng = np.random.default_rng(26)
    frame = to_frame(anchor_if(CFG, Scene(range_m=2.0, f_mod_hz=40e3 + 400.0, eta_db=30.0), 0.0, rng), 0.0)
    ours = localizer().observe("H", frame)
    base = localizer("baseline").observe("H", frame)
    assert ours.f_mod_measured_hz == pytest.approx(40400.0, abs=30)
    assert ours.range_m == pytest.approx(2.0, abs=0.01)
    assert base.range_m - 2.0 == pytest.approx(-400.0 / CFG.beat_hz_per_m, abs=0.03)  # Eq. 1, nominal f_mod


# ---- no fix, with a reason -----------------------------------------------------------------------------
@pytest.mark.parametrize("method", ["mifly", "baseline"])
def test_noise_only_frame_gives_no_fix(method):
    rng = np.random.default_rng(27)
    for k in range(5):
        frame = to_frame(anchor_if(CFG, Scene(anchor=False, clutter=CLUTTER), 0.0, rng), 0.0)
        o = localizer(method).observe("V", frame)
        assert isinstance(o, NoFix) and o.radar == "V" and o.reason.startswith("V: ")


def test_weak_anchor_is_not_detected():
    rng = np.random.default_rng(28)
    fh, fv = frames_for([0.0, -2.0, 0.0], np.zeros(3), 0.0, rng, scene_h={"eta_db": -12.0})
    fix = localizer().fix(fh, fv, IMU_STILL)
    assert isinstance(fix, NoFix) and fix.radar == "H"
    assert fix.reason.startswith("H: anchor not detected: detection statistic")
    assert fix.reasons == {"H": "anchor not detected"} and fix.key == "H: anchor not detected"
    base = localizer("baseline").fix(fh, fv, IMU_STILL)
    assert isinstance(base, NoFix) and base.reason.startswith("H: anchor sideband SNR below threshold: Eq. 7 SNR")
    assert "below threshold 8.0 dB" in base.reason


def test_a_pair_names_every_radar_that_failed():
    rng = np.random.default_rng(128)
    fh, fv = frames_for([0.0, -2.0, 0.0], np.zeros(3), 0.0, rng, scene_h={"eta_db": -12.0},
                        scene_v={"rx_range_offset_m": (0.0, 0.6), "eta_db": 30.0})
    fix = localizer().fix(fh, fv, IMU_STILL)
    assert isinstance(fix, NoFix) and fix.radar is None
    assert fix.reasons == {"H": "anchor not detected", "V": "RX ranges disagree"}
    assert fix.reason.startswith("H: anchor not detected: ") and "; V: RX ranges disagree: RX1 " in fix.reason
    assert fix.key == "H: anchor not detected; V: RX ranges disagree"
    out = localizer().run([fh], [fv], IMU_STILL)[0]
    assert out.reasons == fix.reasons and out.reason == fix.reason


def test_rx_ranges_that_disagree_are_rejected():
    rng = np.random.default_rng(29)
    frame = to_frame(anchor_if(CFG, Scene(range_m=2.0, eta_db=30.0, rx_range_offset_m=(0.0, 0.6)), 0.0, rng), 0.0)
    for method in ("mifly", "baseline"):
        o = localizer(method).observe("H", frame)
        assert isinstance(o, NoFix) and "RX ranges disagree" in o.reason


def test_imu_not_covering_the_fix_time():
    rng = np.random.default_rng(30)
    fh, fv = frames_for([0.0, -2.0, 0.0], np.zeros(3), 5.0, rng)
    imu = ImuLog(np.array([0.0, 4.0]), np.zeros((2, 3)))
    fix = localizer().fix(fh, fv, imu)
    assert isinstance(fix, NoFix) and "IMU log" in fix.reason
    cal = Calibration(imu_time_offset_s=-2.0)  # the IMU clock runs 2 s behind: now covered
    assert isinstance(localizer(calibration=cal).fix(fh, fv, imu), PoseFix)


def test_inconsistent_direction_cosines():
    rng = np.random.default_rng(31)
    frames = [to_frame(anchor_if(CFG, Scene(range_m=2.0, sin_angle=0.8, f_mod_hz=F_MOD[n], eta_db=30.0), 0.0, rng),
                       0.0) for n in ("H", "V")]
    fix = localizer().fix(*frames, IMU_STILL)
    assert isinstance(fix, NoFix) and "inconsistent" in fix.reason


def test_pairing_closest_in_time_each_v_once_and_missing_v():
    rng = np.random.default_rng(32)
    n = 8
    t = np.arange(n) * 0.1
    pairs = [frames_for([0.1, -2.0, 0.0], np.zeros(3), t[i], rng, dt_v=rng.uniform(-0.004, 0.004))
             for i in range(n)]
    fh = [a for a, _ in pairs]
    fv = [b for i, (_, b) in enumerate(pairs) if i != 5]  # V frame 5 lost
    order = rng.permutation(n)
    out = localizer(max_pair_dt_s=0.02).run([fh[i] for i in order], fv[::-1], IMU_STILL)
    assert [round(o.t_s, 1) for o in out] == [round(x, 1) for x in t]  # H time order
    bad = [i for i, o in enumerate(out) if isinstance(o, NoFix)]
    assert bad == [5] and "none within 0.02 s" in out[5].reason and out[5].radar == "V"
    for i, o in enumerate(out):
        if i != 5:
            # the stamp referred to the frame's sampling centroid (hw_docs/frames.md §8)
            assert o.observations["V"].t_s == pytest.approx(pairs[i][1].timestamp_s - CFG.sampling_centroid_offset_s)


def test_imu_time_offset_selects_the_attitude():
    rng = np.random.default_rng(33)
    t_imu = np.linspace(0, 10, 101)
    rpy = np.stack([np.zeros(101), np.zeros(101), 0.02 * t_imu], axis=1)  # slow yaw
    fh, fv = frames_for([0.0, -2.0, 0.0], [0, 0, 0.02 * 4.5], 4.0, rng, dt_v=0.0)
    fix = localizer(calibration=Calibration(imu_time_offset_s=0.5)).fix(fh, fv, ImuLog(t_imu, rpy))
    # attitude read at the fix time (the frames' sampling centroid) + the offset
    assert fix.rpy_rad[2] == pytest.approx(0.02 * (4.5 - CFG.sampling_centroid_offset_s), abs=1e-9)
    assert np.linalg.norm(fix.position_m - [0, -2, 0]) < 0.05


# ---- bad input --------------------------------------------------------------------------------------
def test_bad_config_values_name_the_parameter():
    for kw, name in ((dict(method="paper"), "method"), (dict(snr_threshold_db=float("nan")), "snr_threshold_db"),
                     (dict(iq_sign=0), "iq_sign"), (dict(max_pair_dt_s=-1.0), "max_pair_dt_s"),
                     (dict(min_range_m=3.0, max_range_m=2.0), "min_range_m"), (dict(batch_size=0), "batch_size")):
        with pytest.raises(ValueError, match=name):
            LocalizerConfig(**kw)
    with pytest.raises(ValueError, match="f_mod_hz"):
        Localizer({"H": CFG, "V": CFG}, {"H": 5e3, "V": 66e3})  # lower sideband would sit on DC
    with pytest.raises(ValueError, match="f_mod_hz"):
        Localizer({"H": CFG, "V": CFG}, {"H": float("nan"), "V": 66e3})
    with pytest.raises(ValueError, match="radar_configs"):
        Localizer({"H": CFG}, F_MOD)
    with pytest.raises(ValueError, match="num_rx"):
        Localizer({"H": CFG, "V": CFG.with_(num_rx=1)}, F_MOD)
    with pytest.raises(ValueError, match="calibration"):
        Localizer({"H": CFG, "V": CFG}, F_MOD, calibration={"H": 0})
    with pytest.raises(ValueError, match="baselines"):
        same = RadarCalibration.nominal("H")
        Localizer({"H": CFG, "V": CFG}, F_MOD, Calibration(radars={"H": same, "V": same}))


def test_bad_frames_name_the_parameter():
    rng = np.random.default_rng(34)
    good = to_frame(anchor_if(CFG, Scene(), 0.0, rng), 0.0)
    loc = localizer()
    short = RadarFrame(0, 0.0, good.codes[..., :32])
    with pytest.raises(ValueError, match=r"frame\.codes must have 64 samples"):
        loc.observe("H", short)
    one_rx = RadarFrame(0, 0.0, good.codes[:, :1], rx_mask=1)
    with pytest.raises(ValueError, match=r"frame_h\.codes must hold 2 RX"):
        loc.fix(one_rx, good, IMU_STILL)
    with pytest.raises(ValueError, match=r"frame_v\.timestamp_s"):
        loc.fix(good, dataclasses.replace(good, timestamp_s=float("nan")), IMU_STILL)
    with pytest.raises(ValueError, match=r"frames_v\[1\]\.codes must be 12-bit"):
        loc.run([good], [good, RadarFrame(0, 0.0, good.codes.astype(np.uint16) | 0x1000)], IMU_STILL)
    with pytest.raises(ValueError, match="radar"):
        loc.observe("X", good)
    with pytest.raises(ValueError, match="imu"):
        loc.fix(good, good, None)
    with pytest.raises(ValueError, match="frames_h"):
        loc.run(good, [good], IMU_STILL)


def test_free_running_frames_are_referred_to_the_fix_time():
    """A yawing drone (1 rad/s) whose V frame comes 8 ms after its H frame: the IMU rate removes the skew."""
    rng = np.random.default_rng(35)
    yaw_rate, dt_v = 1.0, 0.008
    t_imu = np.linspace(-1.0, 3.0, 4001)
    imu = ImuLog(t_imu, np.stack([np.zeros_like(t_imu), np.zeros_like(t_imu), yaw_rate * t_imu], axis=1))
    p_drone = np.array([0.0, -2.0, 0.0])
    fh, fv = [], []
    for k in range(8):
        t = 0.1 * k
        for name, tt, sink in (("H", t, fh), ("V", t + dt_v, fv)):
            p_anch, _ = pose_truth(p_drone, (0.0, 0.0, yaw_rate * tt))
            r, s = radar_view(p_anch, name)
            sc = Scene(range_m=r, sin_angle=s, f_mod_hz=F_MOD[name], eta_db=35.0)
            sink.append(to_frame(anchor_if(CFG, sc, tt, rng), tt))
    err = {}
    for comp in (True, False):
        out = localizer(motion_compensation=comp).run(fh, fv, imu)
        err[comp] = np.median([np.linalg.norm(o.position_m - p_drone) for o in out])
    assert err[True] < 0.004
    assert err[False] > 0.006


def test_against_the_project_simulator():
    """Integration with mifly.sim (an independent implementation of the same physics), demo conditions."""
    from mifly.sim import Scenario as SimScenario, simulate_flight, trajectory_3d

    sc = SimScenario(seed=5)
    flight = simulate_flight(sc, trajectory_3d(seed=5, duration_s=3.0))
    cfgs = sc.radar_configs or {"H": sc.radar, "V": sc.radar}
    err = {}
    for method in ("mifly", "baseline"):
        loc = Localizer(cfgs, {"H": sc.anchor.f_h_hz, "V": sc.anchor.f_v_hz}, sc.true_calibration,
                        LocalizerConfig(method=method, iq_sign=sc.iq_sign))
        fixes = [o for o in loc.run(flight.frames["H"], flight.frames["V"], flight.imu) if isinstance(o, PoseFix)]
        truth, _ = flight.truth_at(np.array([o.t_s for o in fixes]))
        err[method] = np.linalg.norm(np.array([o.position_m for o in fixes]) - truth, axis=1)
    assert len(err["mifly"]) >= len(err["baseline"])
    assert np.median(err["mifly"]) <= 0.035
    assert np.median(err["mifly"]) <= 0.5 * np.median(err["baseline"])


def test_snr_threshold_defaults_per_method_and_override():
    assert LocalizerConfig().snr_threshold_db is None  # ours decides by the detection test
    assert LocalizerConfig().false_alarm_probability == 1e-4
    assert LocalizerConfig(method="baseline").snr_threshold_db == 8.0
    assert LocalizerConfig(method="baseline", snr_threshold_db=2.0).snr_threshold_db == 2.0
    rng = np.random.default_rng(36)
    frame = to_frame(anchor_if(CFG, Scene(range_m=2.0, eta_db=11.0), 0.0, rng), 0.0)
    strict = localizer("baseline", snr_threshold_db=20.0).observe("H", frame)
    assert isinstance(strict, NoFix) and "below threshold 20.0 dB" in strict.reason
    ours = localizer(snr_threshold_db=20.0).observe("H", frame)  # a number given applies to ours too
    assert isinstance(ours, NoFix) and ours.reasons == {"H": "anchor sideband SNR below threshold"}
    assert isinstance(localizer().observe("H", frame), RadarObservation)


def test_wrong_iq_sign_gives_no_fix_with_the_reason_not_a_mirrored_pose():
    """Frames from a board whose I/Q convention is the conjugate one: refused (and found with the right sign)."""
    from mifly.sim import FrameSynthesizer, Scenario, trajectory_static

    rpy = np.array([0.02, -0.01, 0.1])
    imu = ImuLog(np.array([0.0, 1.0]), np.tile(rpy, (2, 1)))
    for p in ([0.5, -2.0, 0.3], [0.2, -3.0, -0.2], [-0.4, -1.6, 0.1]):
        sc = Scenario(iq_sign=-1, snr_db_at_1m=40.0, seed=4)
        tr = trajectory_static(np.array(p), rpy)
        frames = [RadarFrame(0, 0.1 + sc.radar.frame_duration_s / 2, FrameSynthesizer(sc, tr, n)(sc.radar, 0, 0.1))
                  for n in ("H", "V")]
        f_mod = {"H": sc.anchor.f_h_hz, "V": sc.anchor.f_v_hz}
        wrong = Localizer({"H": sc.radar, "V": sc.radar}, f_mod, None, LocalizerConfig(iq_sign=1)).fix(*frames, imu)
        assert isinstance(wrong, NoFix) and "iq_sign" in wrong.reason
        right = Localizer({"H": sc.radar, "V": sc.radar}, f_mod, None, LocalizerConfig(iq_sign=-1)).fix(*frames, imu)
        assert isinstance(right, PoseFix) and np.linalg.norm(right.position_m - p) < 0.05


@pytest.mark.parametrize("method", ["mifly", "baseline"])
def test_constant_frame_is_no_fix_saying_why(method):
    codes = np.full((16, 2, 2, 64), 2048, dtype=np.uint16)
    out = localizer(method).observe("H", RadarFrame(3, 1.0, codes))
    assert isinstance(out, NoFix) and "no signal" in out.reason and out.radar == "H"


def test_fix_one_at_a_time_equals_the_observations_of_each_radar_alone():
    """fix() runs the H and V frames through the estimator together; the result is each radar's own."""
    rng = np.random.default_rng(129)
    fh, fv = frames_for([0.3, -2.2, -0.2], np.zeros(3), 0.0, rng, clutter=MILD_CLUTTER)
    loc = localizer()
    fix = loc.fix(fh, fv, IMU_STILL)
    assert isinstance(fix, PoseFix)
    for name, frame in (("H", fh), ("V", fv)):
        alone = loc.observe(name, frame)
        together = fix.observations[name]
        assert together.range_m == pytest.approx(alone.range_m, abs=2e-4)  # batch-wide CLEAN rounds may differ
        assert together.sin_angle == pytest.approx(alone.sin_angle, abs=1e-4)
        assert together.snr_db == pytest.approx(alone.snr_db, abs=0.05)
        assert together.detection_ratio == pytest.approx(alone.detection_ratio, rel=1e-3)


@pytest.mark.parametrize("method", ["mifly", "baseline"])
def test_anchor_outside_the_range_window_is_no_fix_not_an_error(method):
    """An anchor far beyond max_range_m (its sidebands outside the search zones, the picks elsewhere): NoFix."""
    rng = np.random.default_rng(130)
    out = []
    for k in range(6):
        frame = to_frame(anchor_if(CFG, Scene(range_m=0.5, eta_db=25.0, clutter=CLUTTER), 0.0, rng), 0.0)
        out.append(localizer(method, min_range_m=2.0, max_range_m=5.0).observe("H", frame))
    for o in out:
        assert isinstance(o, NoFix) or 2.0 - 1.5 <= o.range_m <= 5.0 + 1.5
    assert any(isinstance(o, NoFix) for o in out)
