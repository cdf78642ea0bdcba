"""Per-autopilot pose output (mifly.field.output_policy): chosen from the heartbeat, overridable; ArduPilot's
VISION_POSITION_ESTIMATE with every covariance entry finite, pinned against a worked example, and at most 50 Hz."""
from __future__ import annotations

import math

import numpy as np
import pytest

from mifly.core.frames import euler_to_matrix
from mifly.field.mavlink.odometry import decode, encode, vision_position_estimate_message
from mifly.field.output_policy import (ARDUPILOT_ATTITUDE_SIGMA_RAD, MAV_AUTOPILOT_ARDUPILOTMEGA, MAV_AUTOPILOT_PX4,
                                       output_for)

DEG = math.pi / 180


def test_choice_from_the_heartbeat():
    px4 = output_for(MAV_AUTOPILOT_PX4)
    assert (px4.message, px4.min_interval_s, px4.rotation_cov_rad2) == ("odometry", 0.0, None)
    ap = output_for(MAV_AUTOPILOT_ARDUPILOTMEGA)
    assert ap.message == "vision-position-estimate" and ap.min_interval_s == pytest.approx(0.02)
    np.testing.assert_allclose(ap.rotation_cov_rad2, np.eye(3) * ARDUPILOT_ATTITUDE_SIGMA_RAD ** 2)
    assert "ArduPilot" in ap.why and ap.to_json()["autopilot_name"] == "ArduPilot"
    assert output_for(None).message == "odometry" and "no autopilot heartbeat yet" in output_for(None).why
    assert output_for(8).to_json()["autopilot_name"] == "other"


def test_an_explicit_message_wins_but_says_what_is_wrong():
    o = output_for(MAV_AUTOPILOT_ARDUPILOTMEGA, "odometry")
    assert o.message == "odometry" and "turned by the anchor heading" in o.why and o.min_interval_s > 0
    assert output_for(MAV_AUTOPILOT_PX4, "vision-position-estimate").message == "vision-position-estimate"
    with pytest.raises(ValueError, match="message must be one of auto, odometry, vision-position-estimate"):
        output_for(12, "mocap")
    with pytest.raises(ValueError, match="autopilot must be"):
        output_for(True)


def test_ardupilot_vision_position_estimate_worked_example():
    # frames.md §10's example at heading 200° (above 180°), the covariance ArduPilot's backend reads
    P = np.array([0.5, -2.0, 0.3])
    C = np.array([[1e-4, 5e-5, 0.0], [5e-5, 4e-4, 2e-5], [0.0, 2e-5, 9e-4]])
    R = euler_to_matrix(0.0, 0.0, 10 * DEG)
    o = output_for(MAV_AUTOPILOT_ARDUPILOTMEGA)
    data = encode(vision_position_estimate_message(123_456, P, R, C, heading_deg=200.0, reset_counter=4,
                                                   rotation_cov_rad2=o.rotation_cov_rad2), system_id=1,
                  component_id=191, seq=9)
    assert int.from_bytes(data[7:10], "little") == 102  # VISION_POSITION_ESTIMATE
    (m,) = decode(data)
    # NED = Rz(200°) · F · p: F p = (−2.0, 0.5, −0.3) in LOCAL_FRD, turned 200° about down
    c, s = math.cos(200 * DEG), math.sin(200 * DEG)
    np.testing.assert_allclose([m.x, m.y, m.z], [c * -2.0 - s * 0.5, s * -2.0 + c * 0.5, -0.3], atol=1e-6)
    assert m.yaw == pytest.approx(((200 - 10 + 180) % 360 - 180) * DEG, abs=1e-6)
    assert all(math.isfinite(v) for v in m.covariance)  # ArduPilot reads a NaN rotation variance as an error
    # ArduPilot's angle noise: cbrt of the sum of squares of the rotation variances (indices 15, 18, 20)
    assert (m.covariance[15], m.covariance[18], m.covariance[20]) == pytest.approx(
        (ARDUPILOT_ATTITUDE_SIGMA_RAD ** 2,) * 3, rel=1e-6)
    assert m.covariance[0] + m.covariance[6] == pytest.approx(5e-4)  # the horizontal block's trace is kept
    assert m.covariance[11] == pytest.approx(9e-4) and m.reset_counter == 4


def test_the_pipeline_sends_ardupilot_at_most_50_hz():
    """The live pipeline with an ArduPilot on the link: VISION_POSITION_ESTIMATE with the finite rotation block,
    and no two poses less than 20 ms apart (the others counted, recorded as not sent)."""
    import test_pipeline_live as L
    from mifly.core.localizer import Localizer
    from mifly.field.pipeline import LivePipeline, PipelineConfig
    from mifly.sim import Scenario, simulate_flight, trajectory_linear

    scenario = Scenario(noise_free=True, seed=1, frame_period_s={"H": 0.012, "V": 0.0125},
                        frame_phase_s={"H": 0.001, "V": 0.006})
    flight = simulate_flight(scenario, trajectory_linear((0.1, -2.0, 0.1), (0.2, 0.1, 0.0), duration_s=0.6))
    loc = Localizer({n: scenario.config_for(n) for n in "HV"},
                    {"H": scenario.anchor.f_h_hz, "V": scenario.anchor.f_v_hz}, scenario.true_calibration)
    clock = L.Clock()
    feeder = L.Feeder(clock)

    class ArduLink(L.FakeLink):
        vpe = []

        @property
        def state(self):
            return type("S", (), {"up": True, "reason": "", "autopilot": MAV_AUTOPILOT_ARDUPILOTMEGA})()

        def send_vision_position_estimate(self, t_fix, position, R, cov, *, reset_counter, **kw):
            self.vpe.append((t_fix, kw))
            return type("R", (), {"sent": True, "t_write_s": self.clock(), "reason": None})()

    link = ArduLink(clock, down=(9, 9))
    p = LivePipeline({"H": L.FakeRadar("H", flight.frames["H"], feeder),
                      "V": L.FakeRadar("V", flight.frames["V"], feeder)}, loc, link=link, heading_deg=0.0,
                     clock=clock, message="auto", config=PipelineConfig(max_fix_age_s=1.0))
    for i, (t, rpy) in enumerate(zip(flight.imu.t_s - scenario.imu_clock_offset_s, flight.imu.rpy_rad)):
        p.attitude.add(t, rpy, i)
    s = L.run_fed(p, feeder)
    t = np.array([x[0] for x in link.vpe])
    assert len(t) >= 10 and link.sent == [] and s.sent == len(t)
    assert np.diff(t).min() >= 0.020 - 1e-9
    assert s.rate_limited > 0 and s.sent + s.rate_limited == s.fixes
    assert all(np.allclose(kw["rotation_cov_rad2"], np.eye(3) * ARDUPILOT_ATTITUDE_SIGMA_RAD ** 2)
               for _, kw in link.vpe)
    j = s.to_json()["output"]
    assert j["message"] == "vision-position-estimate" and j["autopilot_name"] == "ArduPilot"
    assert j["rate_limited"] == s.rate_limited


def test_rehearse_with_an_ardupilot_sends_vision_position_estimate_at_most_50_hz(tmp_path):
    """The whole field chain against an emulated flight controller whose heartbeat says ArduPilot: `--message auto`
    sends VISION_POSITION_ESTIMATE (read as NED, compared with the truth), no two within 20 ms, all covariance
    entries finite, as accurate as ODOMETRY to a PX4."""
    from mifly.cli.run import cli_board_access
    from mifly.field.rehearsal import rehearse

    r = rehearse(5.0, seed=2, frame_interval_s=0.012, board_access=cli_board_access(), fc_autopilot="ardupilot")
    j = r.to_json()
    assert j["output"]["message"] == "vision-position-estimate" and j["output"]["autopilot_name"] == "ArduPilot"
    got = r.received
    assert got and all(p.msg_type == "VISION_POSITION_ESTIMATE" for p in got)
    t = np.array([p.time_usec for p in got]) * 1e-6
    assert np.diff(t).min() >= 0.020 - 1e-6 and j["output"]["rate_limited"] > 0
    assert all(all(math.isfinite(v) for v in p.fields["covariance"]) for p in got)
    assert j["stale_sent"] == 0 and j["errors"]["3d"]["p50"] < 0.06
