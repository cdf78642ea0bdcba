"""ArduCopter SITL for ``mifly sitl``: the pure parts always (ArduPilot's flat-earth projection, SIM_STATE → truth,
parameters, the process's command line, the fusion test), and — only where ``MIFLY_ARDUPILOT_BUILD`` names an
ArduCopter SITL build (hw_docs/sitl-ardupilot.md §1) — the running simulator: its truth on the ground-station link
at the heading it was started with, and the closed loop flown on our poses once the loop has ``autopilot``."""
import math
import os
import stat
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from mifly.field.sitl import ardupilot as ap
from mifly.field.sitl.truth import local_ned_from_geodetic

HOME = (-35.363261, 149.165230, 584.0)


def _sim_state(**kw):
    m = dict(q1=1.0, q2=0.0, q3=0.0, q4=0.0, roll=0.0, pitch=0.0, yaw=0.0, xacc=0.0, yacc=0.0, zacc=-9.8,
             xgyro=0.0, ygyro=0.0, zgyro=0.0, lat=HOME[0] * 1e7, lon=HOME[1] * 1e7, alt=HOME[2], std_dev_horz=0.0,
             std_dev_vert=0.0, vn=0.0, ve=0.0, vd=0.0, lat_int=round(HOME[0] * 1e7), lon_int=round(HOME[1] * 1e7))
    m.update(kw)
    kind = m.pop("kind", "SIM_STATE")
    return SimpleNamespace(get_type=lambda: kind, **m)


# ---- projection ---------------------------------------------------------------------------------------------------
def test_projection_is_ardupilots_flat_earth():
    # one degE7 of latitude is LATLON_TO_M; one of longitude that times cos(latitude)
    p = ap.local_ned_from_latlon(HOME[0] + 1e-5, HOME[1] + 1e-5, HOME[2] - 2.0, *HOME)
    assert p[0] == pytest.approx(100 * ap.LATLON_TO_M, rel=1e-9)
    assert p[1] == pytest.approx(100 * ap.LATLON_TO_M * math.cos(math.radians(HOME[0] + 0.5e-5)), rel=1e-9)
    assert p[2] == pytest.approx(2.0)
    assert ap.LATLON_TO_M == pytest.approx(0.011131884502145034, rel=1e-12)  # ArduPilot's constant
    # PX4's projection (6371 km sphere) gives 0.11 % less: 1.1 cm at 10 m — why the loop must use this one
    lat, lon, _ = ap.latlon_from_local_ned([0.0, 10.0, 0.0], *HOME)
    px4 = local_ned_from_geodetic(lat, lon, HOME[2], *HOME)
    assert 10.0 - px4[1] == pytest.approx(0.0111, abs=0.0005)


def test_projection_wraps_the_antimeridian():
    p = ap.local_ned_from_latlon(0.0, -179.99999, 0.0, 0.0, 179.99999, 0.0)
    assert p[1] == pytest.approx(200 * ap.LATLON_TO_M, rel=1e-6)


@settings(max_examples=200, deadline=None)
@given(st.floats(-80, 80), st.floats(-180, 180), st.floats(-2000, 2000), st.floats(-2000, 2000),
       st.floats(-100, 100))
def test_projection_round_trip(lat0, lon0, n, e, d):
    geo = ap.latlon_from_local_ned([n, e, d], lat0, lon0, 100.0)
    back = ap.local_ned_from_latlon(geo[0], geo[1], geo[2], lat0, lon0, 100.0)
    assert np.allclose(back, [n, e, d], atol=1e-6)


def test_projection_rejects_bad_input():
    with pytest.raises(ValueError):
        ap.local_ned_from_latlon(91.0, 0.0, 0.0, *HOME)
    with pytest.raises(ValueError):
        ap.local_ned_from_latlon(float("nan"), 0.0, 0.0, *HOME)


# ---- SIM_STATE → truth --------------------------------------------------------------------------------------------
def test_truth_from_sim_state():
    yaw = math.radians(30.0)
    q = [math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)]
    lat_i, lon_i = round(HOME[0] * 1e7) + 90, round(HOME[1] * 1e7) - 110
    s = ap.truth_sample_from(_sim_state(q1=q[0], q2=q[1], q3=q[2], q4=q[3], lat_int=lat_i, lon_int=lon_i,
                                        alt=HOME[2] + 1.25, vn=0.5, ve=-0.25, vd=0.1, zgyro=0.2),
                             10.0, HOME, latency_s=0.003)
    assert s.t_s == pytest.approx(9.997)
    assert s.position_ned_m[0] == pytest.approx(90 * ap.LATLON_TO_M, abs=1e-3)  # ≈ 1.0 m north
    assert s.position_ned_m[1] == pytest.approx(-110 * ap.LATLON_TO_M * math.cos(math.radians(HOME[0])), abs=1e-3)
    assert s.position_ned_m[2] == pytest.approx(-1.25)
    assert np.allclose(s.velocity_ned_m_s, [0.5, -0.25, 0.1])
    assert np.allclose(s.q_ned_frd, q)
    assert np.allclose(s.rates_frd_rad_s, [0.0, 0.0, 0.2])


def test_truth_falls_back_on_the_float_fields_which_ardupilot_fills_with_dege7():
    lat_f, lon_f = (HOME[0] + 1e-5) * 1e7, HOME[1] * 1e7  # what SIM::sim_state_send puts in the float fields
    s = ap.truth_sample_from(_sim_state(lat_int=0, lon_int=0, lat=lat_f, lon=lon_f), 1.0, HOME)
    assert s.position_ned_m[0] == pytest.approx(100 * ap.LATLON_TO_M, abs=5.0)  # float32 degE7: metres-coarse
    s = ap.truth_sample_from(_sim_state(lat_int=0, lon_int=0, lat=HOME[0] + 1e-5, lon=HOME[1]), 1.0, HOME)
    assert s.position_ned_m[0] == pytest.approx(100 * ap.LATLON_TO_M, abs=1e-6)  # degrees, as the spec says


def test_truth_quaternion_sign_and_norm():
    s = ap.truth_sample_from(_sim_state(q1=-1.001, q2=0.0, q3=0.0, q4=0.0), 1.0, HOME)
    assert np.allclose(s.q_ned_frd, [1.0, 0.0, 0.0, 0.0])


@pytest.mark.parametrize("bad", [dict(q1=0.5), dict(q2=float("nan")), dict(vn=float("inf")), dict(alt=float("nan")),
                                 dict(kind="SIMSTATE"), dict(lat_int=int(95e7))])
def test_truth_rejects(bad):
    with pytest.raises(ValueError):
        ap.truth_sample_from(_sim_state(**bad), 1.0, HOME)


# ---- parameters and the process ------------------------------------------------------------------------------------
def test_parameters_and_defaults_file(tmp_path):
    p = ap.sitl_parameters(pos_noise_m=0.02)
    for k, v in {"VISO_TYPE": 1, "EK3_SRC1_POSXY": 6, "EK3_SRC1_POSZ": 6, "EK3_SRC1_VELXY": 0, "EK3_SRC1_VELZ": 0,
                 "EK3_SRC1_YAW": 1, "GPS1_TYPE": 0, "VISO_POS_M_NSE": 0.02}.items():
        assert p[k] == v
    path = ap.write_parameter_file(p, str(tmp_path / "a.parm"))
    lines = dict(line.split() for line in open(path).read().splitlines())
    assert lines["VISO_TYPE"] == "1" and float(lines["VISO_POS_M_NSE"]) == 0.02
    with pytest.raises(ValueError):
        ap.write_parameter_file({"BAD NAME": 1}, str(tmp_path / "b.parm"))
    with pytest.raises(ValueError):
        ap.write_parameter_file({"X": float("nan")}, str(tmp_path / "b.parm"))
    with pytest.raises(ValueError):
        ap.ardupilot_parameters(pos_noise_m=-1.0)


def test_process_command_line(tmp_path):
    with pytest.raises(ap.ArduPilotError):
        ap.ArduPilotProcess(str(tmp_path), {})
    bin_dir = tmp_path / "build" / "sitl" / "bin"
    bin_dir.mkdir(parents=True)
    exe = bin_dir / "arducopter"
    exe.write_text("#!/bin/sh\n")
    exe.chmod(exe.stat().st_mode | stat.S_IXUSR)
    parm = tmp_path / "Tools" / "autotest" / "default_params"
    parm.mkdir(parents=True)
    (parm / "copter.parm").write_text("FRAME_CLASS 1\n")
    proc = ap.ArduPilotProcess(str(tmp_path), {"VISO_TYPE": 1}, (-35.0, 149.0, 584.0, 210.0))
    cmd = proc.command_line()
    assert cmd[0] == str(exe) and proc.build_dir == str(tmp_path / "build" / "sitl")
    files = cmd[cmd.index("--defaults") + 1].split(",")
    assert files[0] == str(parm / "copter.parm") and open(files[1]).read() == "VISO_TYPE 1\n"
    assert cmd[cmd.index("--home") + 1] == "-35.0000000,149.0000000,584,210"
    assert cmd[cmd.index("-I") + 1] == "0" and proc.gcs_url == "tcp:127.0.0.1:5760"
    two = ap.ArduPilotProcess(str(exe), {}, instance=2)
    assert two.gcs_url == "tcp:127.0.0.1:5780" and two.companion_url == "tcp:127.0.0.1:5782"
    assert not proc.alive()
    for p in (proc, two):  # their working directories (the parameter file) go
        p.discard()
        assert not os.path.exists(p.workdir)
    with pytest.raises(ValueError):
        ap.ArduPilotProcess(str(exe), {}, (-35.0, 149.0, 584.0, float("nan")))


# ---- the fusion test and the ratios --------------------------------------------------------------------------------
class _Links:
    def __init__(self, texts, flags):
        self._texts = texts
        self._es = None if flags is None else (0.0, SimpleNamespace(flags=flags, velocity_variance=0.1,
                                                                     pos_horiz_variance=0.2, pos_vert_variance=0.3,
                                                                     compass_variance=0.05))

    def statustexts(self):
        return self._texts

    def last(self, kind):
        return self._es if kind == "EKF_STATUS_REPORT" else None


def test_fused_needs_the_extnav_text_and_the_position_flags():
    ok = ap.EKF_POS_HORIZ_REL | ap.EKF_POS_VERT_ABS | 1
    assert ap.fused(_Links(["EKF3 IMU0 is using external nav data"], ok))
    assert not ap.fused(_Links([], ok))  # the barometer alone gives the vertical flag
    assert not ap.fused(_Links(["EKF3 IMU0 is using external nav data"], ap.EKF_POS_VERT_ABS))
    assert not ap.fused(_Links(["EKF3 IMU0 is using external nav data"], ok | ap.EKF_UNINITIALIZED))
    assert not ap.fused(_Links(["EKF3 IMU0 is using external nav data"], None))
    assert ap.estimator_ratios(_Links([], ok)) == {"velocity": 0.1, "horizontal": 0.2, "vertical": 0.3,
                                                   "compass": 0.05}
    assert ap.estimator_ratios(_Links([], None)) is None


def test_mode_names():
    assert ap.COPTER_MODE["guided"] == 4 and ap.COPTER_MODE["land"] == 9
    assert ap.MODE_ALIASES["offboard"] == "guided" and ap.MODE_ALIASES["auto_land"] == "land"


# ---- a real ArduCopter SITL ---------------------------------------------------------------------------------------
BUILD = os.environ.get("MIFLY_ARDUPILOT_BUILD")
needs_build = pytest.mark.skipif(not BUILD, reason="MIFLY_ARDUPILOT_BUILD not set: no ArduCopter SITL build to run "
                                                   "(hw_docs/sitl-ardupilot.md §1 builds one)")


@needs_build
def test_sitl_truth_at_the_home_heading():
    proc = ap.ArduPilotProcess(BUILD, ap.sitl_parameters(), (-35.363261, 149.165230, 584.0, 210.0))
    proc.start()
    links = None
    try:
        links = ap.ArduPilotLinks(connect_timeout_s=60.0)
        links.start()
        links.wait_heartbeat(60.0)
        ap.request_streams(links, 50.0)
        home = ap.home_of(links, 20.0)
        links.wait_for(lambda: links.truth_count > 50, 20.0, "50 SIM_STATE samples")
        t, m = links.truth_last
        s = ap.truth_sample_from(m, t, home)
        w, x, y, z = s.q_ned_frd
        yaw = math.degrees(math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))
        assert (yaw - 210.0 + 180.0) % 360.0 - 180.0 == pytest.approx(0.0, abs=1.0)
        assert np.linalg.norm(s.position_ned_m[:2]) < 0.05
    finally:
        if links is not None:
            links.close()
        proc.stop()
        proc.discard()


@needs_build
def test_sitl_hover_on_our_poses(tmp_path):
    from calibration.file import save_calibration
    from mifly.field.sitl.loop import SitlSettings, sitl, sitl_calibration

    cal = tmp_path / "drone.yaml"
    save_calibration(cal, sitl_calibration(0, 30.0))
    settings_ = SitlSettings(px4_build=BUILD, autopilot="ardupilot", seconds=20.0, pattern="hover",
                             anchor_heading_deg=30.0, calibration_file=str(cal))
    r = sitl(settings_).report
    assert r["error"] is None
    assert r["hold_error_m"]["3d"]["p90"] <= 0.10
    assert r["pose_error_m"]["3d"]["p50"] <= 0.03
