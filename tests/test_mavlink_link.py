"""FlightControllerLink ↔ EmulatedFlightController over real loopback UDP.

Every wait is on an event (a heartbeat, a counted message, a received pose) with a timeout; no sleeps.
"""
import math
import socket
import time

import numpy as np
import pytest

from mifly.field.mavlink.emulated_fc import EmulatedFlightController
from mifly.field.mavlink.link import GAP, LINK_LOST, NO_TIME_SYNC, NOT_YET, FlightControllerLink, LinkError
from mifly.field.mavlink.odometry import decode
from mifly.sim import trajectory_2d

HEADING = 35.0
TIMEOUT = 5.0


@pytest.fixture(scope="module")
def trajectory():
    return trajectory_2d(seed=3, duration_s=60.0)


def _pair(trajectory, *, fc_kwargs=None, **link_kwargs):
    fkw = dict(timesync_request_hz=10.0)
    fkw.update(fc_kwargs or {})
    fc = EmulatedFlightController(trajectory, heading_deg=HEADING, seed=1, **fkw).start()
    events = []
    kw = dict(heading_deg=HEADING, timesync_period_s=0.05, on_message=events.append)
    kw.update(link_kwargs)
    link = FlightControllerLink(fc.url_for_companion, **kw).start()
    assert link.wait_heartbeat(TIMEOUT)
    assert link.wait_synced(TIMEOUT)
    return fc, link, events


@pytest.fixture
def pair(trajectory):
    fc, link, events = _pair(trajectory, highres_imu_rate_hz=50.0)
    yield fc, link, events
    link.stop()
    fc.stop()


def _angle(Ra, Rb):
    return math.degrees(math.acos(np.clip((np.trace(Ra.T @ Rb) - 1) / 2, -1, 1)))


def test_handshake_identity_and_streams(pair):
    fc, link, _ = pair
    assert fc.wait_for(lambda s: s["companion_heartbeats"] >= 1, TIMEOUT)
    assert fc.companion == (1, 191)                      # the FC's system id, MAV_COMP_ID_ONBOARD_COMPUTER
    assert fc.companion_type == (18, 8)                  # MAV_TYPE_ONBOARD_CONTROLLER, MAV_AUTOPILOT_INVALID
    st = link.state
    assert st.up and st.fc == (1, 1) and st.autopilot == 12
    # SET_MESSAGE_INTERVAL: ATTITUDE_QUATERNION at 200 Hz (the FC starts at 50), HIGHRES_IMU at 50 Hz
    assert link.wait_for(lambda s: s["message_interval_result"] == {31: 0, 105: 0}, TIMEOUT)
    assert fc.stats()["attitude_rate_hz"] == pytest.approx(200.0)
    assert link.wait_for(lambda s: s["attitude_rate_hz"] > 150 and s["highres_imu"] >= 5, TIMEOUT)
    assert link.highres_imu["zacc"] == pytest.approx(-9.8, abs=0.5)


def test_highres_imu_not_offered(trajectory):
    fc, link, _ = _pair(trajectory, fc_kwargs={"offer_highres_imu": False}, highres_imu_rate_hz=50.0)
    try:
        assert link.wait_for(lambda s: s["message_interval_result"] == {31: 0, 105: 3}, TIMEOUT)  # UNSUPPORTED
        assert link.stats()["highres_imu"] == 0
    finally:
        link.stop()
        fc.stop()


def test_clock_mapping_both_ways(pair):
    fc, link, _ = pair
    assert link.wait_for(lambda s: s["timesync_answers"] >= 20, TIMEOUT)
    now = time.monotonic()
    assert abs(link.timesync.host_to_fc_s(now) - fc.fc_time_s(now)) < 1e-3
    assert link.timesync.summary()["jitter_s"] < 1e-3
    # The FC's own TIMESYNC requests are answered with our estimate of its clock: it sees an offset ≈ 0.
    assert fc.wait_for(lambda s: s["companion_sync_samples"] >= 9, TIMEOUT)  # median of the last 9+
    assert abs(fc.stats()["companion_clock_offset_s"]) < 1e-3
    assert link.stats()["timesync_requests_answered"] >= 1


def test_attitude_at_matches_the_truth(pair, trajectory):
    fc, link, _ = pair
    assert link.wait_for(lambda s: s["attitude"] >= 50, TIMEOUT)
    t = time.monotonic() - 0.02
    res = link.attitude_at(t)
    assert res.ok and res.reason is None
    _, R_true = trajectory.pose(t - fc.flight_t0_host_s)
    assert _angle(res.R_df_a, R_true) < 0.6                   # noise 0.002 rad per axis, per sample
    later = link.attitude_at(time.monotonic() + 10.0)
    assert not later.ok and later.reason == NOT_YET
    waited = link.attitude_at(time.monotonic() + 0.002, wait_s=1.0)  # woken by the next sample
    assert waited.ok


def test_a_wrong_heading_rotates_the_attitude(trajectory):
    fc, link, _ = _pair(trajectory, heading_deg=HEADING + 10.0)
    try:
        assert link.wait_for(lambda s: s["attitude"] >= 20, TIMEOUT)
        t = time.monotonic() - 0.02
        _, R_true = trajectory.pose(t - fc.flight_t0_host_s)
        assert _angle(link.attitude_at(t).R_df_a, R_true) == pytest.approx(10.0, abs=0.6)
    finally:
        link.stop()
        fc.stop()


def test_odometry_and_vpe_reach_the_fc_in_the_right_frame(pair, trajectory):
    fc, link, events = pair
    cov = np.diag([1e-4, 4e-4, 9e-4])
    sent = []
    for k in range(30):
        t = time.monotonic() - 0.008                           # a fix made from frames 8 ms old
        p, R = trajectory.pose(t - fc.flight_t0_host_s)
        if k % 3 == 2:
            r = link.send_vision_position_estimate(t, p, R, cov, reset_counter=4)
        else:
            r = link.send_odometry(t, p, R, cov, reset_counter=4)
        assert r.sent and r.reason is None and r.t_write_s >= t
        assert abs(r.time_usec - fc.fc_time_s(t) * 1e6) < 1000   # the fix instant on the FC clock
        sent.append(r)
    assert fc.wait_received(30, TIMEOUT)
    got = fc.received()
    assert [g.time_usec for g in got] == [r.time_usec for r in sent]
    assert {g.msg_type for g in got} == {"ODOMETRY", "VISION_POSITION_ESTIMATE"}
    assert max(g.position_error_m for g in got) < 1e-3        # time mapping + float32
    assert max(math.degrees(g.attitude_error_rad) for g in got) < 1e-3
    assert all(g.reset_counter == 4 for g in got)
    assert all(g.fields["frame_id"] == 20 and g.fields["child_frame_id"] == 12
               for g in got if g.msg_type == "ODOMETRY")
    # The hook saw every message we wrote, with bytes pymavlink decodes back to the same message.
    tx = [e for e in events if e.direction == "tx"]
    assert sum(e.msg_type in ("ODOMETRY", "VISION_POSITION_ESTIMATE") for e in tx) == 30
    for e in tx:
        (m,) = decode(e.data)
        assert m.get_type() == e.msg_type
    by_bytes = {e.data for e in tx}
    assert all(r.data in by_bytes for r in sent)
    rx_types = {e.msg_type for e in events if e.direction == "rx"}
    assert {"HEARTBEAT", "ATTITUDE_QUATERNION", "TIMESYNC", "COMMAND_ACK"} <= rx_types


def test_attitude_gap_is_reported(pair):
    fc, link, _ = pair
    assert link.wait_for(lambda s: s["attitude"] >= 20, TIMEOUT)
    t_gap = time.monotonic() + 0.1
    fc.attitude_gap(t_gap - fc.flight_t0_host_s, 0.3)
    after_gap_fc = fc.fc_time_s(t_gap + 0.36)
    assert link.wait_for(lambda s: s["attitude_newest_fc_s"] > after_gap_fc, TIMEOUT)
    assert link.attitude_at(t_gap + 0.15).reason == GAP
    assert link.attitude_at(t_gap - 0.05).ok
    assert link.attitude_at(t_gap + 0.35).ok


def test_link_drop_stops_sending_and_recovers(trajectory):
    fc, link, _ = _pair(trajectory, link_timeout_s=0.3)
    try:
        t_drop = time.monotonic() + 0.05
        fc.link_drop(t_drop - fc.flight_t0_host_s, 1.0)
        assert link.wait_for(lambda s: not s["link_up"], TIMEOUT)
        st = link.state
        assert not st.up and "no message from the flight controller" in st.reason
        p, R = trajectory.pose(time.monotonic() - fc.flight_t0_host_s)
        r = link.send_odometry(time.monotonic(), p, R, np.eye(3) * 1e-4, reset_counter=0)
        assert not r.sent and r.reason == LINK_LOST and r.data == b""
        assert link.attitude_at(time.monotonic() - 0.01).reason == LINK_LOST
        assert link.wait_for(lambda s: s["link_up"], TIMEOUT)
        assert link.stats()["link_losses"] == 1
        assert link.wait_for(lambda s: s["message_interval_result"].get(31) == 0, TIMEOUT)  # asked again
        t = time.monotonic()
        p, R = trajectory.pose(t - fc.flight_t0_host_s)
        assert link.send_odometry(t, p, R, np.eye(3) * 1e-4, reset_counter=1).sent
        assert fc.wait_received(1, TIMEOUT)
        assert len(fc.received()) == 1 and fc.received()[0].reset_counter == 1
    finally:
        link.stop()
        fc.stop()


def test_garbage_bytes_never_break_the_link(pair):
    fc, link, _ = pair
    rng = np.random.default_rng(5)
    n0 = link.stats()["attitude"]
    for _ in range(20):
        fc.inject_bytes(b"\xfd" + rng.integers(0, 256, 60, dtype=np.uint8).tobytes())
    fc.inject_bytes(b"\xfe\x09\x00\x01\x01\x00" + b"\x00" * 20)   # a MAVLink 1 frame with a bad CRC
    assert link.wait_for(lambda s: s["bad_data"] >= 1 and s["attitude"] >= n0 + 40, TIMEOUT)
    assert link.state.up


def test_no_flight_controller():
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    link = FlightControllerLink(f"udpout:127.0.0.1:{port}", heading_deg=0.0).start()
    try:
        assert not link.wait_heartbeat(0.3)
        assert link.state.reason.startswith("no heartbeat")
        assert link.attitude_at(time.monotonic()).reason == LINK_LOST
        r = link.send_odometry(time.monotonic(), [0, -2, 0], np.eye(3), reset_counter=0)
        assert not r.sent and r.reason == LINK_LOST
        s.settimeout(TIMEOUT)
        data, _ = s.recvfrom(4096)                               # our heartbeat went out regardless
        (m,) = decode(data)
        assert m.get_type() == "HEARTBEAT" and m.type == 18
    finally:
        link.stop()
        s.close()


def test_no_time_sync_means_no_attitude_and_no_pose(trajectory):
    fc = EmulatedFlightController(trajectory, heading_deg=HEADING, answer_timesync=False,
                                  timesync_request_hz=10.0).start()
    link = FlightControllerLink(fc.url_for_companion, heading_deg=HEADING, timesync_period_s=0.05).start()
    try:
        assert link.wait_heartbeat(TIMEOUT)
        assert link.wait_for(lambda s: s["attitude"] >= 10, TIMEOUT)
        assert link.attitude_at(time.monotonic() - 0.01).reason == NO_TIME_SYNC
        r = link.send_odometry(time.monotonic(), [0, -2, 0], np.eye(3), reset_counter=0)
        assert not r.sent and r.reason == NO_TIME_SYNC
        assert fc.wait_for(lambda s: s["rx_messages"] >= 10, TIMEOUT)
        assert fc.stats()["companion_sync_samples"] == 0          # we do not answer without a mapping
        assert link.stats()["timesync_requests_answered"] == 0
    finally:
        link.stop()
        fc.stop()


def test_bad_arguments():
    with pytest.raises(LinkError, match="cannot open"):
        FlightControllerLink("/dev/mifly-no-such-port", heading_deg=0.0)
    with pytest.raises(ValueError, match="heading_deg"):
        FlightControllerLink("udpout:127.0.0.1:9", heading_deg=float("nan"))


def _fc_heartbeat(seq=0):
    from mifly.field.mavlink.odometry import encode, mavlink2
    return encode(mavlink2.MAVLink_heartbeat_message(2, 12, 0, 0, 3, 3), system_id=1, component_id=1, seq=seq)


def test_serial_connection_over_a_pty(capfd):
    import os
    import select
    master, slave = os.openpty()
    link = FlightControllerLink(f"{os.ttyname(slave)},921600", heading_deg=0.0).start()
    try:
        os.write(master, b"\x00\x01junk" + _fc_heartbeat())
        assert link.wait_heartbeat(TIMEOUT)
        assert link.state.fc == (1, 1)
        got = b""
        deadline = time.monotonic() + TIMEOUT
        while b"\xfd" not in got and time.monotonic() < deadline:     # our heartbeat comes out of the port
            if select.select([master], [], [], 0.1)[0]:
                got += os.read(master, 4096)
        msgs = [m for m in decode(got[got.index(b"\xfd"):]) if m.get_type() == "HEARTBEAT"]
        assert msgs and msgs[0].type == 18
    finally:
        link.stop()
        os.close(master)
        os.close(slave)
    assert capfd.readouterr().out == ""


def test_tcp_connection_and_its_loss_are_reported_not_printed(capfd):
    srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    srv.settimeout(TIMEOUT)
    link = FlightControllerLink(f"tcp:127.0.0.1:{srv.getsockname()[1]}", heading_deg=0.0).start()
    try:
        conn, _ = srv.accept()
        conn.sendall(_fc_heartbeat())
        assert link.wait_heartbeat(TIMEOUT)
        assert link.wait_for(lambda s: s["link_up"], TIMEOUT)
        conn.close()
        assert link.wait_for(lambda s: "connection error" in s["link_reason"], TIMEOUT)
        assert link.state.reason.startswith("connection error: ") and not link.state.up
    finally:
        link.stop()
        srv.close()
    assert capfd.readouterr().out == ""


def test_attitude_time_alignment_on_a_fast_yaw():
    from mifly.sim import Trajectory
    # yaw swinging ±1 rad at 0.25 Hz: up to 90°/s, so 1 ms of misalignment is 0.09°
    fast = Trajectory(duration_s=60.0, center_m=[0.0, -2.0, 0.0], rpy_amp_rad=[[0.0, 0.0, 1.0]],
                      rpy_freq_hz=[0.25], rpy_phase_rad=[[0.0, 0.0, 0.0]])
    fc, link, _ = _pair(fast, fc_kwargs={"attitude_noise_rad": 0.0})
    try:
        assert link.wait_for(lambda s: s["attitude"] >= 100 and s["timesync_answers"] >= 10, TIMEOUT)
        errs = []
        for k in range(20):
            t = time.monotonic() - 0.02 - 0.013 * k
            res = link.attitude_at(t)
            assert res.ok, res.reason
            errs.append(_angle(res.R_df_a, fast.pose(t - fc.flight_t0_host_s)[1]))
        assert max(errs) < 0.15      # 0.03–0.07° measured; a 5 ms shift gives ~0.3°
    finally:
        link.stop()
        fc.stop()


def test_global_origin_is_set_and_confirmed_by_the_autopilot(trajectory):
    """--set-origin: SET_GPS_GLOBAL_ORIGIN once the autopilot is known, until it reports the origin back."""
    fc, link, events = _pair(trajectory, fc_kwargs={"autopilot": "ardupilot"}, origin=(-35.3632621, 149.1652299, 584.0))
    try:
        assert link.wait_for(lambda _s: link.origin_status()["confirmed"], TIMEOUT), link.origin_status()
        st = link.origin_status()
        assert st["tries"] >= 1 and st["requested"] == [-35.3632621, 149.1652299, 584.0]
        assert st["reported"] == pytest.approx([-35.3632621, 149.1652299, 584.0], abs=1e-6)
        assert fc.origin == pytest.approx((-35.3632621, 149.1652299, 584.0), abs=1e-6)
        sent = [e for e in events if e.direction == "tx" and e.msg_type == "SET_GPS_GLOBAL_ORIGIN"]
        assert sent and sent[0].fields["latitude"] == -353632621 and sent[0].fields["altitude"] == 584000
        n = len(sent)
        assert not link.wait_for(lambda _s: len([e for e in events if e.msg_type == "SET_GPS_GLOBAL_ORIGIN"]) > n, 1.5)
    finally:
        link.stop()
        fc.stop()


@pytest.mark.parametrize("origin, what", [((91, 0, 0), "latitude"), ((0, 181, 0), "longitude"),
                                          ((0, 0, float("nan")), "altitude"), ((1, 2), "origin must be")])
def test_a_bad_origin_is_refused(origin, what):
    from mifly.field.mavlink.link import check_origin

    with pytest.raises(ValueError, match=what):
        check_origin(origin)
