"""The pure parts of ``mifly sitl``: the truth's projection and frames, the sampled trajectory the emulators fly, the
patterns, and the report's figures (PX4 itself: tests/test_sitl_px4.py, skipped without a build)."""
import math
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from mifly.field.mavlink.fc_frames import fc_attitude_from_anchor
from mifly.field.sitl.board import parse_truth_line, truth_line
from mifly.field.sitl.patterns import make_pattern
from mifly.field.sitl.report import (TruthLog, error_table, ev_fusion, field_of_view, leg_directions,
                                     outage_recovery)
from mifly.field.sitl.truth import (AnchorPlacement, TruthSmoother, geodetic_from_local_ned, local_ned_from_geodetic,
                                    truth_from_hil, truth_in_anchor_frame)
from mifly.core.frames import euler_to_matrix
from mifly.sim.sampled_trajectory import SampledTrajectory
from mifly.sim.trajectory import trajectory_3d

HOME = (47.397742, 8.545594, 489.4)


@settings(max_examples=60, deadline=None)
@given(st.floats(-200, 200), st.floats(-200, 200), st.floats(-50, 50))
def test_projection_round_trip(n, e, d):
    lla = geodetic_from_local_ned([n, e, d], *HOME)
    back = local_ned_from_geodetic(lla[0], lla[1], lla[2], *HOME)
    assert np.allclose(back, [n, e, d], atol=1e-6)


def test_projection_scale_is_the_sphere():
    # one microdegree of latitude is 2πR/360e6 north, whatever the longitude
    p = local_ned_from_geodetic(HOME[0] + 1e-6, HOME[1], HOME[2], *HOME)
    assert p[0] == pytest.approx(2 * math.pi * 6371000.0 / 360e6, rel=1e-6)
    assert abs(p[1]) < 1e-9 and p[2] == 0.0


def _hil(n, e, d, q=(1.0, 0.0, 0.0, 0.0), v=(0.0, 0.0, 0.0), rates=(0.0, 0.0, 0.0)):
    lat, lon, alt = geodetic_from_local_ned([n, e, d], *HOME)
    return SimpleNamespace(attitude_quaternion=list(q), rollspeed=rates[0], pitchspeed=rates[1], yawspeed=rates[2],
                           lat=int(round(lat * 1e7)), lon=int(round(lon * 1e7)), alt=int(round(alt * 1e3)),
                           vx=int(round(v[0] * 100)), vy=int(round(v[1] * 100)), vz=int(round(v[2] * 100)))


def test_truth_from_hil_units_and_quantization():
    s = truth_from_hil(_hil(1.234, -0.5, -1.0, v=(0.5, 0, -0.1)), 10.0, home=HOME, latency_s=0.002)
    assert s.t_s == pytest.approx(9.998)
    assert np.allclose(s.position_ned_m, [1.234, -0.5, -1.0], atol=0.0075)  # degE7 steps (1.1 cm, 0.75 cm)
    assert np.allclose(s.velocity_ned_m_s, [0.5, 0.0, -0.1])


def test_truth_from_hil_refuses_bad_fields():
    bad = _hil(0, 0, 0, q=(0.5, 0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="attitude_quaternion"):
        truth_from_hil(bad, 1.0, home=HOME)
    nan = _hil(0, 0, 0)
    nan.rollspeed = float("nan")
    with pytest.raises(ValueError, match="rollspeed"):
        truth_from_hil(nan, 1.0, home=HOME)


def test_smoother_removes_quantization_steps_without_lag():
    sm = TruthSmoother()
    errs = []
    for k in range(400):  # 2 s at 200 Hz, moving north at 0.5 m/s
        t = k * 0.005
        s = truth_from_hil(_hil(0.5 * t, 0.0, -1.0, v=(0.5, 0, 0)), t, home=HOME, latency_s=0.0)
        p = sm.update(s)
        if k > 200:
            errs.append(p[0] - 0.5 * t)
    errs = np.array(errs)
    assert abs(errs.mean()) < 1.5e-3 and errs.std() < 1.5e-3  # raw steps: ±5.6 mm


def test_anchor_frame_of_a_vehicle_facing_the_anchor():
    # anchor +y points east (heading 90°); vehicle 2 m west of it, 0.3 m higher, facing east
    placement = AnchorPlacement(np.array([0.0, 2.0, -1.0]), 90.0)
    q = fc_attitude_from_anchor(np.eye(3), 90.0)
    s = truth_from_hil(_hil(0.0, 0.0, -1.3, q=q, v=(0.0, 0.5, 0.0), rates=(0.0, 0.0, 0.1)), 1.0, home=HOME)
    p_a, R, v_a, w = truth_in_anchor_frame(s, placement)
    assert np.allclose(p_a, [0.0, -2.0, 0.3], atol=0.01)
    assert np.allclose(R, np.eye(3), atol=1e-6)
    assert np.allclose(v_a, [0.0, 0.5, 0.0])
    assert np.allclose(w, [0.0, 0.0, -0.1])  # yaw rate about down = −z_df
    assert np.allclose(placement.to_ned(placement.to_anchor([1.0, 2.0, 3.0])), [1.0, 2.0, 3.0])


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(-10, 10), min_size=19, max_size=19), st.floats(0, 1e6))
def test_truth_line_round_trip(values, t):
    R = euler_to_matrix(values[0] / 10, values[1] / 10, values[2])
    line = truth_line(t, values[3:6], R, values[6:9], values[9:12])
    t2, p, R2, v, w = parse_truth_line(line)
    assert t2 == t and np.array_equal(p, values[3:6]) and np.array_equal(R2, R)
    assert np.array_equal(v, values[6:9]) and np.array_equal(w, values[9:12])


def test_truth_line_refuses_garbage():
    with pytest.raises(ValueError):
        parse_truth_line("truth 1 2 3")
    with pytest.raises(ValueError):
        parse_truth_line("truth " + " ".join(["nan"] * 19))


def test_sampled_trajectory_matches_the_flight_it_samples():
    tr = trajectory_3d(3, duration_s=6.0)
    st_ = SampledTrajectory(horizon_s=0.05)
    for t in np.arange(0.0, 5.0, 0.005):
        p, R = tr.pose(t)
        st_.append(t, p, R, tr.velocity(t), tr.angular_velocity_body(t))
    tt = np.linspace(0.5, 4.9, 640).reshape(10, 64)
    p1, R1 = tr.pose(tt)
    p2, R2 = st_.pose(tt)
    assert np.abs(p1 - p2).max() < 1e-5
    ang = np.degrees(np.arccos(np.clip((np.einsum("...ij,...ij", R1, R2) - 1) / 2, -1, 1)))
    assert ang.max() < 1e-3
    assert st_.held == 0 and st_.propagated == 0
    # propagated past the newest sample (within the horizon), held beyond it
    ahead = 4.995 + np.linspace(0.0, 0.03, 8)
    assert np.abs(tr.position(ahead) - st_.position(ahead)).max() < 1e-3
    assert st_.propagated == 1 and st_.held == 0
    st_.position(6.0)
    assert st_.held == 1


def test_sampled_trajectory_refuses_bad_samples():
    st_ = SampledTrajectory()
    with pytest.raises(ValueError, match="no pose sample"):
        st_.pose(0.0)
    with pytest.raises(ValueError, match="R_df_a"):
        st_.append(0.0, np.zeros(3), 2 * np.eye(3), np.zeros(3), np.zeros(3))
    with pytest.raises(ValueError, match="position_m"):
        st_.append(0.0, [0, np.nan, 0], np.eye(3), np.zeros(3), np.zeros(3))


def test_square_pattern_legs_speed_and_return():
    p = make_pattern("square", [0.0, -2.0, 0.0], 20.0)
    assert np.allclose(p.setpoint(0.0)[0], [0.0, -2.0, 0.0])
    corners = [leg.end_m for leg in p.legs[:5]]
    assert np.allclose(corners[0], [-0.5, -2.5, 0.0]) and np.allclose(corners[1], [0.5, -2.5, 0.0])
    assert np.allclose(corners[2], [0.5, -1.5, 0.0]) and np.allclose(corners[4], corners[0])
    for leg in p.legs:
        v = np.linalg.norm(p.setpoint(0.5 * (leg.t0_s + leg.t1_s))[1])
        assert v == pytest.approx(0.5)
    assert np.allclose(p.setpoint(p.duration_s + 1.0)[0], [0.0, -2.0, 0.0])
    assert np.allclose(p.legs[-1].end_m, [0.0, -2.0, 0.0])


def test_figure8_top_speed_and_hover():
    p = make_pattern("figure8", [0.0, -2.0, 0.0], 30.0)
    speeds = [np.linalg.norm(p.setpoint(t)[1]) for t in np.linspace(0, p.duration_s, 500)]
    assert max(speeds) == pytest.approx(0.5, rel=1e-3)
    h = make_pattern("hover", [0.1, -2.0, 0.2], 10.0)
    assert np.allclose(h.setpoint(5.0)[0], [0.1, -2.0, 0.2]) and h.duration_s == 10.0
    with pytest.raises(ValueError, match="pattern"):
        make_pattern("circle", [0, -2, 0], 10.0)


def test_error_table_and_ev_fusion():
    t = error_table([[0.03, 0.04, 0.0], [0.0, 0.0, -0.1]])
    assert t["3d"]["max"] == pytest.approx(0.1) and t["x"]["max"] == pytest.approx(0.03)
    assert error_table(np.zeros((0, 3)))["3d"]["p50"] is None
    ts = np.arange(0.0, 10.0, 0.1)
    flags = np.where(ts >= 2.05, 8 | 32 | 1, 1)
    ev = ev_fusion(ts, flags, 1.0, 0.0, 10.0)
    assert ev["first_fusion_s"] == pytest.approx(1.1) and ev["share"] == pytest.approx(0.79)


def _line_truth(sign: float) -> TruthLog:
    t = np.arange(0.0, 30.0, 0.02)
    pattern = make_pattern("square", [0.0, -2.0, 0.0], 12.0)
    p = np.array([pattern.setpoint(x)[0] for x in t])
    p = np.array([0.0, -2.0, 0.0]) + sign * (p - np.array([0.0, -2.0, 0.0]))  # sign −1: the mirrored square
    return TruthLog(t, p, np.repeat(np.eye(3)[None], t.size, axis=0)), pattern


def test_leg_directions_catch_a_mirrored_square():
    good, pattern = _line_truth(+1.0)
    assert leg_directions(pattern.legs, good, 0.0)["wrong_way"] == 0
    bad, _ = _line_truth(-1.0)
    r = leg_directions(pattern.legs, bad, 0.0)
    assert r["wrong_way"] == r["legs"] > 0


def test_field_of_view_and_outage_recovery():
    t = np.arange(0.0, 10.0, 0.01)
    p = np.tile([0.0, -2.0, 0.0], (t.size, 1))
    p[(t > 3) & (t < 5), 0] = 0.3  # drifts 30 cm during an outage, back at 5 s
    truth = TruthLog(t, p, np.repeat(np.eye(3)[None], t.size, axis=0))
    fov = field_of_view(truth, np.ones(t.size, bool), radar_half_angle_deg=35.0, anchor_half_angle_deg=45.0)
    assert fov["left"] is False and fov["radar_max_deg"] == pytest.approx(math.degrees(math.atan(0.15)), abs=0.01)
    rec = outage_recovery(truth, lambda _t: np.array([0.0, -2.0, 0.0]), 3.0, 5.0)
    assert rec["drift_m"] == pytest.approx(0.3) and rec["recovery_s"] == pytest.approx(0.0, abs=0.011)
    turned = TruthLog(t, p, np.repeat(euler_to_matrix(0.0, 0.0, math.radians(50))[None], t.size, axis=0))
    assert field_of_view(turned, np.ones(t.size, bool), radar_half_angle_deg=35.0,
                         anchor_half_angle_deg=45.0)["left"] is True


def test_a_sitl_run_that_lost_pairs_to_lateness_fell_behind():
    """As `mifly run` counts it: frames the boards delivered late (PX4 alongside at 11 ms frames: 1212 of 3907)
    are a run that fell behind, not only a full backlog; so is too much propagated truth."""
    from mifly.field.sitl.loop import fell_behind

    ok = {"behind": 0, "nofix": {"H: anchor not detected: detection statistic": 26}}
    assert not fell_behind(ok, {"propagated_share": 0.01}) and not fell_behind(None, {})
    assert fell_behind({"behind": 0, "nofix": {"stale: frames delivered": 1212}}, {"propagated_share": 0.0})
    assert fell_behind({"behind": 0, "nofix": {"skipped: frames": 3}}, {})
    assert fell_behind({"behind": 2, "nofix": {}}, {})
    assert fell_behind(ok, {"propagated_share": 0.06})


# ---- --autopilot-param: validated, written, read back -----------------------------------------------------------

class _ParamLinks:
    """The slice of an autopilot link ``read_parameters`` uses: PARAM_REQUEST_READ answered from ``held`` (a name
    it does not hold gets no answer, as PX4 does), PARAM_VALUE kept as the links keep it."""

    Error = __import__("mifly.field.sitl.links", fromlist=["AutopilotError"]).AutopilotError

    def __init__(self, held: dict):
        self.held, self.target, self.log = held, (1, 1), []
        self.gcs = SimpleNamespace(mav=SimpleNamespace(param_request_read_send=self._request))

    def _request(self, system, component, name, index):
        name = name.decode()
        if name in self.held:
            value, kind = self.held[name]
            self.log.append((0.0, SimpleNamespace(param_id=name, param_value=value, param_type=kind)))

    def messages(self, kind):
        assert kind == "PARAM_VALUE"
        return list(self.log)

    def wait_for(self, predicate, timeout_s, what, poll_s=0.05):
        v = predicate()  # answers are synchronous here: no waiting needed, and none done
        if v:
            return v
        raise self.Error(f"{what} did not happen within {timeout_s:g} s")


def _bytewise_int(i: int) -> float:
    import struct
    return struct.unpack("<f", struct.pack("<i", i))[0]


def test_autopilot_overrides_validate_and_keep_the_last():
    from mifly.field.sitl.loop import autopilot_overrides

    assert autopilot_overrides([("MPC_XY_P", 1.2), ("EKF2_EV_CTRL", 3), ("MPC_XY_P", 1.4)]) == \
        (("MPC_XY_P", 1.4), ("EKF2_EV_CTRL", 3))
    for bad, word in ((("mpc_xy_p", 1.0), "mpc_xy_p"), (("A" * 17, 1.0), "A" * 17), (("MPC_XY_P", float("nan")),
                      "MPC_XY_P"), (("MPC_XY_P", True), "MPC_XY_P"), (("MPC_XY_P",), "NAME")):
        with pytest.raises(ValueError, match="autopilot_params") as exc:
            autopilot_overrides([bad])
        assert word in str(exc.value)


def test_parameter_value_decodes_px4_bytewise_and_ardupilot_cast_integers():
    from mifly.field.sitl.loop import parameter_value

    msg = SimpleNamespace(param_value=_bytewise_int(3), param_type=6)  # PX4: INT32 3 in the float's bits
    assert parameter_value(msg, bytewise=True) == 3.0
    assert parameter_value(SimpleNamespace(param_value=3.0, param_type=6), bytewise=False) == 3.0
    assert parameter_value(SimpleNamespace(param_value=1.5, param_type=9), bytewise=True) == 1.5
    assert parameter_value(SimpleNamespace(param_value=_bytewise_int(-7), param_type=6), bytewise=True) == -7.0


def test_verify_parameters_catches_unknown_and_refused_values():
    from mifly.field.sitl.links import AutopilotError
    from mifly.field.sitl.loop import verify_parameters

    links = _ParamLinks({"MPC_XY_P": (1.2000000476837158, 9), "EKF2_EV_CTRL": (_bytewise_int(3), 6)})
    verify_parameters(links, (("MPC_XY_P", 1.2), ("EKF2_EV_CTRL", 3)))  # float32 rounding and bytewise ints pass
    with pytest.raises(AutopilotError, match=r"EKF2_EV_CTRL=5: the autopilot holds 3"):
        verify_parameters(links, (("EKF2_EV_CTRL", 5),))
    with pytest.raises(AutopilotError, match=r"did not answer the parameter MPC_XY_Q \(unknown to this build\?\)"):
        verify_parameters(links, (("MPC_XY_Q", 1.0),))


def test_sitl_cli_refuses_bad_autopilot_params_in_one_line(capsys):
    from tests.test_cli_radar import assert_one_line_error, run

    for args, needle in ((["--autopilot-param", "MPC_XY_P=1.2"], "needs --px4 or --ardupilot"),
                         (["--px4", "/nonexistent", "--autopilot-param", "MPC_XY_P=x"], "VALUE a number"),
                         (["--px4", "/nonexistent", "--autopilot-param", "mpc=1"], "is not a parameter name")):
        assert_one_line_error(*run(["sitl", *args], capsys), needle)


def test_an_autopilot_process_s_working_directory_is_discarded(tmp_path):
    import os

    from mifly.field.sitl.px4 import Px4Process

    exe = tmp_path / "build" / "bin" / "px4"
    exe.parent.mkdir(parents=True)
    exe.write_text("#!/bin/sh\nexit 0\n")
    exe.chmod(0o755)
    p = Px4Process(str(tmp_path / "build"), {"MPC_XY_P": 1.2})
    assert os.path.isdir(p.workdir)
    p.discard()
    assert not os.path.exists(p.workdir)
