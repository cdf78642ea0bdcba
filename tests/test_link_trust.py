"""Without a key: which autopilot the link trusts, and what it refuses (a second autopilot, a changed id, another
system's attitude, another address, an attitude jump), over loopback UDP; AttitudeContinuity on its own.

Every wait is on an event with a timeout; no sleeps. Randomness is seeded.
"""
import math
import socket
import time

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from pymavlink.dialects.v20 import common as mavlink2

from mifly.field.mavlink.emulated_fc import EmulatedFlightController
from mifly.field.mavlink.link import FlightControllerLink, LinkError
from mifly.field.mavlink.trust import AttitudeContinuity, quat_from_euler_wxyz, refusal_text
from mifly.sim import trajectory_2d

TIMEOUT = 5.0
HEADING = 35.0


def _pack(msg, system=1, component=1):
    return msg.pack(mavlink2.MAVLink(None, srcSystem=system, srcComponent=component))


def _heartbeat(system=1, component=1, autopilot=mavlink2.MAV_AUTOPILOT_PX4):
    return _pack(mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_QUADROTOR, autopilot, 0, 0, 3, 3),
                 system, component)


def _attitude(t_ms, q, system=1, component=1, rate=(0.0, 0.0, 0.0)):
    return _pack(mavlink2.MAVLink_attitude_quaternion_message(t_ms, *q, *rate, [0, 0, 0, 0]), system, component)


def _angle_deg(Ra, Rb):
    return math.degrees(math.acos(np.clip((np.trace(Ra.T @ Rb) - 1) / 2, -1, 1)))


@pytest.fixture(scope="module")
def trajectory():
    return trajectory_2d(seed=3, duration_s=60.0)


@pytest.fixture
def pair(trajectory):
    fc = EmulatedFlightController(trajectory, heading_deg=HEADING, seed=1, timesync_request_hz=10.0,
                                  attitude_noise_rad=0.0).start()
    events = []
    link = FlightControllerLink(fc.url_for_companion, heading_deg=HEADING, timesync_period_s=0.05,
                                on_message=events.append).start()
    assert link.wait_heartbeat(TIMEOUT) and link.wait_synced(TIMEOUT)
    assert link.wait_for(lambda s: s["attitude"] >= 30, TIMEOUT)
    yield fc, link, events
    link.stop()
    fc.stop()


def _attitude_is_the_truth(link, fc, trajectory):
    for k in range(12):
        t = time.monotonic() - 0.02 - 0.01 * k
        res = link.attitude_at(t)
        assert res.ok, res.reason
        assert _angle_deg(res.R_df_a, trajectory.pose(t - fc.flight_t0_host_s)[1]) < 0.5


def test_a_second_autopilot_and_forgeries_from_the_same_address(pair, trajectory):
    fc, link, events = pair
    st0 = link.trust_status()
    assert st0["fc"] == [1, 1] and st0["fc_chosen_by"] == "first autopilot heartbeat" and not st0["signing"]
    t_ms = int(fc.fc_time_s(time.monotonic()) * 1000) + 4
    fc.inject_bytes(_heartbeat(system=2))                                     # a second "autopilot"
    fc.inject_bytes(_attitude(t_ms, (0.0, 1.0, 0.0, 0.0), system=5))          # another system's attitude
    fc.inject_bytes(_attitude(t_ms, (0.0, 0.0, 0.0, 1.0)))                    # the autopilot's id, 180° off
    n = link.stats()["attitude"]
    assert link.wait_for(lambda s: s["refused"]["second_autopilot"] == 1 and s["refused"]["other_system"] == 1
                         and s["refused"]["attitude_jump"] >= 1 and s["attitude"] >= n + 20, TIMEOUT)
    status = link.trust_status()
    assert status["fc"] == [1, 1] and [2, 1] in status["other_autopilots"]
    assert "second autopilot ×1" in status["refused_text"] and "attitude jump ×" in status["refused_text"]
    assert link.state.fc == (1, 1) and link.state.up
    assert not any(e.direction == "rx" and e.src != (1, 1) for e in events)
    assert not any(e.direction == "rx" and (e.fields.get("q2") == 1.0 or e.fields.get("q4") == 1.0) for e in events)
    _attitude_is_the_truth(link, fc, trajectory)


def test_datagrams_from_another_address_are_dropped(pair, trajectory):
    fc, link, events = pair
    host, port = link.local_address
    forger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    forger.bind(("127.0.0.1", 0))
    try:
        t_ms = int(fc.fc_time_s(time.monotonic()) * 1000) + 4
        for data in (_heartbeat(system=2), _heartbeat(system=1), _attitude(t_ms, (0.0, 1.0, 0.0, 0.0)),
                     _pack(mavlink2.MAVLink_timesync_message(tc1=int(1e18), ts1=1))):
            forger.sendto(data, ("127.0.0.1", port))
        assert link.wait_for(lambda s: s["refused"]["other_address"] == 4, TIMEOUT)
        assert link.trust_status()["last_refused"]["address"] == f"127.0.0.1:{forger.getsockname()[1]}"
        assert link.trust_status()["refused"]["second_autopilot"] == 0   # never even parsed
        _attitude_is_the_truth(link, fc, trajectory)
        now = time.monotonic()
        assert abs(link.fc_time_usec(now) * 1e-6 - fc.fc_time_s(now)) < 0.005
    finally:
        forger.close()


def test_a_changed_autopilot_id_is_refused(trajectory):
    fc = EmulatedFlightController(trajectory, heading_deg=HEADING, seed=1).start()
    link = FlightControllerLink(fc.url_for_companion, heading_deg=HEADING, link_timeout_s=0.3).start()
    try:
        assert link.wait_for(lambda s: s["link_up"], TIMEOUT)
        fc.link_drop(time.monotonic() - fc.flight_t0_host_s, 30.0)            # the autopilot goes silent
        assert link.wait_for(lambda s: not s["link_up"], TIMEOUT)
        fc.inject_bytes(_heartbeat(system=3))                                 # ... and another id appears
        fc.inject_bytes(_heartbeat(system=1, autopilot=mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA))
        assert link.wait_for(lambda s: s["refused"]["autopilot_id_changed"] == 2, TIMEOUT)
        assert link.state.fc == (1, 1) and not link.state.up
    finally:
        link.stop()
        fc.stop()


def test_the_given_target_is_the_only_autopilot(trajectory):
    fc = EmulatedFlightController(trajectory, heading_deg=HEADING, seed=1).start()
    link = FlightControllerLink(fc.url_for_companion, heading_deg=HEADING, target=(7, 1)).start()
    try:
        assert link.wait_for(lambda s: s["refused"]["second_autopilot"] >= 1, TIMEOUT)   # system 1 is not 7
        assert link.state.fc is None
        fc.inject_bytes(_heartbeat(system=7))
        assert link.wait_heartbeat(TIMEOUT)
        assert link.state.fc == (7, 1) and link.trust_status()["fc_chosen_by"] == "target"
    finally:
        link.stop()
        fc.stop()
    with pytest.raises(ValueError, match="target"):
        FlightControllerLink("udpout:127.0.0.1:9", heading_deg=0.0, target=(0, 1))


def test_udpin_binds_the_given_address_and_answers_the_autopilot_only():
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    link = FlightControllerLink(f"udpin:127.0.0.1:{port}", heading_deg=0.0).start()
    autopilot = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    forger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    squatter = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        assert link.local_address == ("127.0.0.1", port)
        squatter.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        with pytest.raises(OSError):                                    # no second listener on our port
            squatter.bind(("127.0.0.1", port))
        with pytest.raises(LinkError, match="in use"):
            FlightControllerLink(f"udpin:127.0.0.1:{port}", heading_deg=0.0)
        for s in (autopilot, forger):
            s.bind(("127.0.0.1", 0))
            s.settimeout(TIMEOUT)
        autopilot.sendto(_heartbeat(), ("127.0.0.1", port))
        assert link.wait_heartbeat(TIMEOUT)
        assert link.trust_status()["fc_address"] == f"127.0.0.1:{autopilot.getsockname()[1]}"
        data, _ = autopilot.recvfrom(4096)                               # we answer the autopilot
        assert data[0] == 0xFD
        forger.sendto(_heartbeat(), ("127.0.0.1", port))
        assert link.wait_for(lambda s: s["refused"]["other_address"] == 1, TIMEOUT)
        autopilot.sendto(_heartbeat(), ("127.0.0.1", port))
        n_tx = link.stats()["tx"]
        assert link.wait_for(lambda s: s["tx"] >= n_tx + 2, TIMEOUT)      # more of ours went out since...
        forger.settimeout(0.0)
        with pytest.raises(BlockingIOError):                             # ... and none of it to the forger
            forger.recvfrom(4096)
    finally:
        link.stop()
        for s in (autopilot, forger, squatter):
            s.close()


def test_bad_udp_urls():
    with pytest.raises(LinkError, match="UDP addresses are udpin:HOST:PORT"):
        FlightControllerLink("udpin:14540", heading_deg=0.0)
    with pytest.raises(LinkError, match="cannot open"):
        FlightControllerLink("udpin:203.0.113.7:14540", heading_deg=0.0)      # not an address of this host


# ------------------------------------------------------------------------------------------ AttitudeContinuity
def _yaw_q(yaw):
    return quat_from_euler_wxyz(0.0, 0.0, yaw)


def test_a_jump_is_refused_a_turn_at_the_stated_rate_is_not():
    chk = AttitudeContinuity()
    assert chk.check(0.00, 10.00, _yaw_q(0.0), (0, 0, 2.0))
    assert chk.check(0.01, 10.01, _yaw_q(0.02), (0, 0, 2.0))             # 2 rad/s for 10 ms
    assert not chk.check(0.02, 10.02, _yaw_q(0.02 + 0.2), (0, 0, 2.0))    # 0.2 rad in 10 ms at 2 rad/s
    assert not chk.check(0.03, 10.03, _yaw_q(0.5), (0, 0, 50.0))          # a claimed fast rate does not help
    assert chk.check(0.03, 10.03, _yaw_q(0.06), (0, 0, 2.0))
    assert not chk.check(5.0, 10.04, _yaw_q(0.06), (0, 0, 0.0))          # FC time ahead of its arrival
    assert chk.refused == 3


def test_an_estimator_reset_is_accepted_after_it_settles_an_interleaved_stream_never():
    chk = AttitudeContinuity(settle_s=0.5, max_accel_rad_s2=0.0)
    assert chk.check(0.0, 0.0, _yaw_q(0.0), None)
    out = [chk.check(0.01 * k, 0.01 * k, _yaw_q(1.0), None) for k in range(1, 80)]   # heading reset by 1 rad
    assert not any(out[:49]) and all(out[50:]) and chk.jumps_accepted == 1
    chk = AttitudeContinuity()          # with the default angular acceleration, reachable sooner, never at once
    assert chk.check(0.0, 0.0, _yaw_q(0.0), None)
    out = [chk.check(0.01 * k, 0.01 * k, _yaw_q(1.0), None) for k in range(1, 80)]
    assert not any(out[:10]) and all(out[50:])
    chk2 = AttitudeContinuity(settle_s=0.5)
    accepted = []
    for k in range(200):                        # genuine at yaw 0 and a forger at yaw 1, interleaved, 2 s
        t = 0.005 * k
        accepted.append(chk2.check(t, t, _yaw_q(0.0 if k % 2 == 0 else 1.0), None))
    assert all(accepted[0::2]) and not any(accepted[1::2]) and chk2.jumps_accepted == 0


@settings(max_examples=200, deadline=None)
@given(st.floats(-8.0, 8.0), st.floats(0.002, 0.2), st.floats(0.0, 6.28), st.integers(0, 2 ** 16))
def test_a_smooth_turn_always_passes(rate, dt, yaw0, seed):
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    chk = AttitudeContinuity()
    q0 = np.array(_yaw_q(yaw0))
    for k in range(10):
        a = rate * dt * k
        dq = np.array([math.cos(a / 2), *(math.sin(a / 2) * axis)])
        w0, v0 = q0[0], q0[1:]
        w1, v1 = dq[0], dq[1:]
        q = np.array([w0 * w1 - v0 @ v1, *(w0 * v1 + w1 * v0 + np.cross(v0, v1))])
        assert chk.check(dt * k, dt * k, q, rate * axis)


def test_refusal_text():
    assert refusal_text({"unsigned": 2, "attitude_jump": 1, "other_address": 0}) == \
        "unsigned ×2, attitude jump ×1"
    assert refusal_text({}) == ""
