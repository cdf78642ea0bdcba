"""The emulated flight controller's HIGHRES_IMU stream (mifly.field.mavlink.emulated_fc) and its way into the flight
recording: the interval request answered as PX4 does (ACK accepted, at most 250 Hz, nothing until asked), the values
against the simulator's truth (specific force and body rates, body FRD, zacc ≈ −g level at rest), the noise model's
size, ``--imu-hz`` on ``mifly rehearse`` → HIGHRES_IMU in the recording → ``mifly localize --method ekf`` on it, and
the filter's consistency fallback wired into ``localize --method ekf``.

Every wait is on a message or an event with a timeout; no sleeps. Seeded randomness throughout.
"""
from __future__ import annotations

import json
import math
import socket
import time

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink2

from mifly.cli.main import main
from mifly.field.mavlink.emulated_fc import HIGHRES_IMU_FIELDS, EmulatedFlightController
from mifly.field.mavlink.link import FlightControllerLink
from mifly.sim import trajectory_3d
from mifly.sim.imu import InertialModel
from mifly.sim.trajectory import trajectory_static
from test_cli_radar import run
from test_cli_run import start_emulators, stop_emulators

TIMEOUT = 5.0
IMU_ID = mavlink2.MAVLINK_MSG_ID_HIGHRES_IMU
G = 9.81  # mifly.core.ekf.GRAVITY_M_S2, the simulator's gravity
QUIET = InertialModel(gyro_noise_density=0.0, accel_noise_density=0.0, gyro_bias_sigma_rad_s=0.0,
                      accel_bias_sigma_m_s2=0.0, gyro_bias_walk=0.0, accel_bias_walk=0.0)


class Companion:
    """A bare MAVLink peer of the emulated FC on a UDP socket: every read has a timeout."""

    def __init__(self, fc: EmulatedFlightController):
        self.fc = fc
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)
        self.parser = mavlink2.MAVLink(None)
        self.parser.robust_parsing = True
        self.addr = (fc.host, fc.port)
        self.send(mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_ONBOARD_CONTROLLER,
                                                     mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))

    def send(self, msg) -> None:
        self.sock.sendto(bytes(msg.pack(self.mav)), self.addr)

    def request(self, msg_id: int, rate_hz: float) -> None:
        interval = -1.0 if rate_hz < 0 else (0.0 if rate_hz == 0 else 1e6 / rate_hz)
        self.send(mavlink2.MAVLink_command_long_message(1, 1, mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, 0,
                                                        float(msg_id), interval, 0, 0, 0, 0, 0))

    def messages(self, until, timeout_s: float = TIMEOUT):
        """Every message received (with its host arrival time) until ``until(list)`` holds; fails on timeout."""
        got = []
        deadline = time.monotonic() + timeout_s
        while not until(got):
            left = deadline - time.monotonic()
            assert left > 0, f"timed out after {len(got)} messages: {[m.get_type() for _, m in got[-5:]]}"
            self.sock.settimeout(left)
            try:
                data = self.sock.recv(65536)
            except socket.timeout:
                continue
            t = time.monotonic()
            for m in self.parser.parse_buffer(data) or []:
                got.append((t, m))
        return got

    def close(self):
        self.sock.close()


def count(got, mtype):
    return sum(1 for _, m in got if m.get_type() == mtype)


def imu_msgs(got):
    return [(t, m) for t, m in got if m.get_type() == "HIGHRES_IMU"]


def acked(got):
    return [m for _, m in got if m.get_type() == "COMMAND_ACK"]


@pytest.fixture
def level_fc():
    """A level drone at rest, hovering (position fixed, attitude identity: body FRD axes = forward, right, down)."""
    fc = EmulatedFlightController(trajectory_static([0.3, 2.0, 0.5], duration_s=600.0), seed=7,
                                  timesync_request_hz=0.0).start()
    comp = Companion(fc)
    yield fc, comp
    comp.close()
    fc.stop()


def test_not_streamed_unless_asked(level_fc):
    fc, comp = level_fc
    got = comp.messages(lambda g: count(g, "ATTITUDE_QUATERNION") >= 40)   # ~0.8 s of its 50 Hz attitude
    assert count(got, "HIGHRES_IMU") == 0 and fc.stats()["highres_imu_sent"] == 0
    assert fc.stats()["highres_imu_rate_hz"] == 0


def test_interval_request_accepted_rate_capped_and_stopped(level_fc):
    fc, comp = level_fc
    comp.messages(lambda g: count(g, "HEARTBEAT") >= 1)
    comp.request(IMU_ID, 200.0)
    got = comp.messages(lambda g: len(imu_msgs(g)) >= 201)
    ack = acked(got)
    assert ack and ack[0].command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL
    assert ack[0].result == mavlink2.MAV_RESULT_ACCEPTED
    stamps = np.array([m.time_usec for _, m in imu_msgs(got)], dtype=float) * 1e-6
    dt = np.diff(stamps)
    assert np.all(dt > 0)
    assert np.median(dt) == pytest.approx(1 / 200.0, rel=0.1)
    assert len(dt) / (stamps[-1] - stamps[0]) > 150.0          # the mean rate (a loaded host may be late)
    # more than the stream's maximum: accepted, served at 250 Hz (as PX4 answers a request it limits)
    comp.request(IMU_ID, 1000.0)
    got = comp.messages(lambda g: len(acked(g)) >= 1 and len(imu_msgs(g[[m for _, m in g].index(acked(g)[0]):]))
                        >= 201)
    assert acked(got)[0].result == mavlink2.MAV_RESULT_ACCEPTED
    assert fc.stats()["highres_imu_rate_hz"] == pytest.approx(250.0)
    k = [m for _, m in got].index(acked(got)[0])
    stamps = np.array([m.time_usec for _, m in imu_msgs(got[k + 1:])], dtype=float) * 1e-6
    assert np.median(np.diff(stamps)) == pytest.approx(1 / 250.0, rel=0.1)
    # interval −1: the stream stops (nothing after the ACK)
    comp.request(IMU_ID, -1.0)
    got = comp.messages(lambda g: len(acked(g)) >= 1 and count(g[[m for _, m in g].index(acked(g)[0]):],
                                                                "ATTITUDE_QUATERNION") >= 20)
    k = [m for _, m in got].index(acked(got)[0])
    assert acked(got)[0].result == mavlink2.MAV_RESULT_ACCEPTED and count(got[k:], "HIGHRES_IMU") == 0
    # interval 0: the default rate (50 Hz)
    comp.request(IMU_ID, 0.0)
    comp.messages(lambda g: len(acked(g)) >= 1)
    assert fc.stats()["highres_imu_rate_hz"] == pytest.approx(50.0)


def test_level_at_rest_reads_minus_g_with_the_documented_noise(level_fc):
    fc, comp = level_fc
    comp.messages(lambda g: count(g, "HEARTBEAT") >= 1)
    comp.request(IMU_ID, 200.0)
    got = imu_msgs(comp.messages(lambda g: len(imu_msgs(g)) >= 400))
    acc = np.array([[m.xacc, m.yacc, m.zacc] for _, m in got])
    gyro = np.array([[m.xgyro, m.ygyro, m.zgyro] for _, m in got])
    model = InertialModel()
    assert all(m.fields_updated == HIGHRES_IMU_FIELDS == 0x003F for _, m in got)
    assert all(m.xmag == m.abs_pressure == m.temperature == 0.0 for _, m in got)
    # the specific force of a vehicle at rest, level: −g on body z (down), as PX4 reports it; biases ~0.05 m/s²
    np.testing.assert_allclose(acc.mean(axis=0), [0.0, 0.0, -G], atol=5 * model.accel_bias_sigma_m_s2)
    np.testing.assert_allclose(gyro.mean(axis=0), 0.0, atol=5 * model.gyro_bias_sigma_rad_s)
    # white noise σ = density·√rate (the bias walk over 2 s is far below it)
    for x, density in ((acc, model.accel_noise_density), (gyro, model.gyro_noise_density)):
        sd = np.std(np.diff(x, axis=0), axis=0) / math.sqrt(2)
        np.testing.assert_allclose(sd, density * math.sqrt(200.0), rtol=0.25)
    # the biases are the emulator's own (its truth), turned on once; the mean is them
    ba, bg = fc.imu_biases()
    np.testing.assert_allclose(acc.mean(axis=0), [0.0, 0.0, -G] + ba, atol=0.02)
    np.testing.assert_allclose(gyro.mean(axis=0), bg, atol=0.003)
    # time_usec on the FC's clock: the FC's time at the instant it was sent (before the arrival)
    for t_rx, m in got[::40]:
        assert 0 <= fc.fc_time_s(t_rx) - m.time_usec * 1e-6 < 0.2


def test_values_follow_the_flight_in_body_frd():
    """Noise-free, a moving flight: each sample is f = Rᵀ(a − g) and ω of the trajectory at the sample's own
    time_usec, mapped df → FRD (x_frd = y_df, y_frd = x_df, z_frd = −z_df); the same from a truth that has only
    pose() (central differences)."""
    traj = trajectory_3d(5, duration_s=60.0)

    class PoseOnly:
        def pose(self, t):
            return traj.pose(t)

    for truth, atol in ((traj, 1e-4), (PoseOnly(), 2e-2)):
        fc = EmulatedFlightController(truth, seed=3, imu_model=QUIET, timesync_request_hz=0.0).start()
        comp = Companion(fc)
        try:
            comp.messages(lambda g: count(g, "HEARTBEAT") >= 1)
            comp.request(IMU_ID, 100.0)
            got = imu_msgs(comp.messages(lambda g: len(imu_msgs(g)) >= 50))
        finally:
            comp.close()
            fc.stop()
        t = np.array([fc.host_time_s(m.time_usec * 1e-6) - fc.flight_t0_host_s for _, m in got])
        _, R = traj.pose(t)
        f_df = np.einsum("nji,nj->ni", R, traj.acceleration(t) + np.array([0.0, 0.0, G]))
        w_df = traj.angular_velocity_body(t)
        acc = np.array([[m.xacc, m.yacc, m.zacc] for _, m in got])
        gyro = np.array([[m.xgyro, m.ygyro, m.zgyro] for _, m in got])
        # time_usec is whole µs: the truth moves by < 1e-6 s · its derivative in between
        np.testing.assert_allclose(acc, np.column_stack([f_df[:, 1], f_df[:, 0], -f_df[:, 2]]), atol=atol * 10)
        np.testing.assert_allclose(gyro, np.column_stack([w_df[:, 1], w_df[:, 0], -w_df[:, 2]]), atol=atol)
        assert np.ptp(gyro, axis=0).max() > 0.05     # the flight turns: a sign or axis error would show


def test_link_asks_again_after_the_link_comes_back():
    fc = EmulatedFlightController(trajectory_static([0.0, 2.0, 0.3], duration_s=600.0), seed=2,
                                  timesync_request_hz=10.0).start()
    link = FlightControllerLink(fc.url_for_companion, heading_deg=35.0, timesync_period_s=0.05, link_timeout_s=0.3,
                                highres_imu_rate_hz=200.0).start()
    try:
        assert link.wait_heartbeat(TIMEOUT) and link.wait_synced(TIMEOUT)
        assert link.wait_for(lambda s: s["message_interval_result"].get(IMU_ID) == 0 and s["highres_imu"] >= 100,
                             TIMEOUT)
        assert fc.stats()["highres_imu_rate_hz"] == pytest.approx(200.0)
        asked = fc.stats()["interval_commands"]
        fc.link_drop(time.monotonic() - fc.flight_t0_host_s, 0.8)
        assert link.wait_for(lambda s: not s["link_up"], TIMEOUT)
        assert link.wait_for(lambda s: s["link_up"], TIMEOUT)
        # both streams asked for again (the FC may have rebooted), and the IMU flows again
        assert fc.wait_for(lambda s: s["interval_commands"] >= asked + 2, TIMEOUT)
        n = link.stats()["highres_imu"]
        assert link.wait_for(lambda s: s["highres_imu"] >= n + 50 and s["message_interval_result"][IMU_ID] == 0,
                             TIMEOUT)
    finally:
        link.stop()
        fc.stop()


# ---------------------------------------------------------------------------------------------- end to end
@pytest.fixture(scope="module")
def imu_recording(tmp_path_factory):
    """One short rehearsal with HIGHRES_IMU at 200 Hz, recorded: (its JSON, the recording's path)."""
    import contextlib
    import io

    rec = tmp_path_factory.mktemp("imu") / "flight.mcap"
    out = io.StringIO()
    with contextlib.redirect_stdout(out), pytest.raises(SystemExit) as exc:
        main(["rehearse", "--seconds", "6", "--seed", "1", "--frame-interval-ms", "100", "--imu-hz", "200",
              "--record", str(rec), "--json"])
    assert exc.value.code in (0, 12)  # 12: a loaded host fell behind (counted); the IMU is recorded either way
    return json.loads(out.getvalue()), str(rec)


def test_rehearse_imu_hz_records_highres_imu(imu_recording):
    from mifly.flight_recording import FlightRecordingReader

    s, rec = imu_recording
    # the shape without --imu-hz, plus "imu"
    assert set(s) == {"seconds", "pairs", "fixes", "sent", "stale_sent", "resets", "errors", "latency_ms", "record",
                      "stages_ms", "attitude", "behind", "nofix", "mavlink", "velocity", "output", "priority",
                      "imu", "gc", "cpus"}
    imu = s["imu"]
    assert set(imu) == {"requested_hz", "received", "interval_result", "fc_sent"}
    assert imu["requested_hz"] == 200.0 and imu["interval_result"] == mavlink2.MAV_RESULT_ACCEPTED
    assert imu["received"] >= 0.6 * 200 * 6 and imu["received"] <= imu["fc_sent"]
    reader = FlightRecordingReader(rec)
    msgs = [m.decoded for m in reader.mavlink("rx") if m.decoded and m.decoded["mavpackettype"] == "HIGHRES_IMU"]
    assert len(msgs) == imu["received"]                      # every one recorded
    z = np.array([m["zacc"] for m in msgs])
    assert -11.5 < np.median(z) < -8.0                       # flying near level: the specific force mostly −g on z
    assert reader.metadata()["info"]["rehearsal"]["imu_rate_hz"] == 200.0
    # `mifly calibrate imu` reads the same samples (time_usec on the FC clock: increasing)
    from calibration.imu_still import read_still_flight_recording

    still = read_still_flight_recording(rec)
    assert len(still.t_s) == len(msgs) and np.all(np.diff(still.t_s) > 0)
    np.testing.assert_allclose(still.accel_m_s2[:, 2], z)


def test_localize_ekf_on_a_rehearse_recording(imu_recording, capsys, tmp_path):
    from mifly.offline.poses_csv import read_poses_csv

    s, rec = imu_recording
    csv_path = tmp_path / "ekf.csv"
    code, out, err = run(["localize", rec, "--method", "ekf", "-o", str(csv_path), "--json"], capsys)
    assert code == 0, err
    o = json.loads(out)
    assert o["method"] == "ekf" and o["imu_samples"] == s["imu"]["received"]
    assert o["valid"] > 0.5 * o["rows"] and o["accepted"] > 0.5 * o["observations"]
    c = o["consistency"]
    assert set(c) == {"rows", "untrusted", "worst", "fallback_rows"}
    assert set(c["rows"]) == {"consistent", "overconfident", "underconfident", "unknown"}
    rows = read_poses_csv(csv_path)
    assert len(rows) == o["rows"] and all("consistency" in r and "nis_window" in r for r in rows)
    # the rehearsal's calibration carries its emulated IMU's noise (the simulator's model): the filter uses it
    from mifly.sim.imu import InertialModel

    assert o["imu_noise"]["source"] == "recording" and "warning" not in err
    assert o["imu_noise"]["accel_noise_density"] == InertialModel().accel_noise_density


def test_localize_ekf_falls_back_to_single_shot(imu_recording, monkeypatch):
    """The wiring: track_rows gets the recording's single-shot fixes as its fallback (localized only if asked),
    and where it uses them the summary counts them."""
    import mifly.offline.smoothing as smoothing
    from mifly.cli.localize import ekf_localize, localize_file
    from mifly.core.ekf import FilterConfig
    from mifly.core.ekf.consistency import OVERCONFIDENT

    _, rec = imu_recording
    seen = {}
    real = smoothing.track_rows

    def spy(track, offset, rate_hz, method, *, fallback=None):
        seen["fallback"] = fallback
        seen["method"] = method
        # as if the monitor found the whole flight overconfident: every valid row falls back
        if track.consistency is not None:
            track.consistency[track.valid] = OVERCONFIDENT
        return real(track, offset, rate_hz, method, fallback=fallback)

    monkeypatch.setattr(smoothing, "track_rows", spy)
    rows, summary = ekf_localize(rec, None, FilterConfig(), False, 50.0)
    assert seen["method"] == "ekf" and callable(seen["fallback"])
    fixes = [r for r in localize_file(rec)[0] if r["status"] == "fix"]
    single = [r for r in rows if r.get("method") == "single"]
    assert single and summary["consistency"]["fallback_rows"] == len(single)
    assert summary["consistency"]["untrusted"] > 0
    by_t = {round(f["t_s"], 9): f for f in fixes}
    for r in single:     # each fallback row is one of the recording's own single-shot fixes
        f = by_t[round(r["t_s"], 9)]
        assert r["x_m"] == pytest.approx(f["position_m"][0]) and r["consistency"] == "overconfident"


def test_run_imu_hz_against_emulators(tmp_path, capsys):
    """`mifly run --imu-hz 100` asks the flight controller for HIGHRES_IMU, records every one, and says so in its
    JSON (the JSON without --imu-hz is unchanged: tests/test_cli_run.py)."""
    from mifly.flight_recording import FlightRecordingReader

    _, boards, fc, anchor = start_emulators(tmp_path)
    rec = tmp_path / "run.mcap"
    try:
        ports = [b.wait_ready(60.0) for b in boards.values()]
        code, out, err = run(["run", "--radar-h", ports[0], "--radar-v", ports[1], "--mavlink",
                              fc.url_for_companion, "--anchor", str(anchor), "--anchor-heading-deg", "-20",
                              "--record", str(rec), "--seconds", "3", "--frame-interval-ms", "100", "--imu-hz",
                              "100", "--json"], capsys)
    finally:
        stop_emulators(boards, fc)
    assert code in (0, 12), err
    s = json.loads(out)
    assert list(s) == ["seconds", "pairs", "fixes", "sent", "nofix", "resets", "stale_sent", "latency_ms", "record",
                       "stages_ms", "attitude", "behind", "velocity", "output", "priority", "gc", "mavlink", "imu",
                       "ekf2_ev_delay_ms"]
    assert s["imu"]["requested_hz"] == 100.0 and s["imu"]["interval_result"] == mavlink2.MAV_RESULT_ACCEPTED
    assert s["imu"]["received"] >= 100 and fc.stats()["highres_imu_rate_hz"] == pytest.approx(100.0)
    reader = FlightRecordingReader(rec)
    n = sum(1 for m in reader.mavlink("rx") if m.decoded and m.decoded["mavpackettype"] == "HIGHRES_IMU")
    assert n == s["imu"]["received"]


@pytest.mark.parametrize("command", ["rehearse", "run"])
def test_imu_hz_out_of_range_is_a_usage_error(command, capsys):
    argv = [command, "--imu-hz", "-1"] + (["--radar-h", "/dev/null-x", "--radar-v", "/dev/null-y", "--mavlink",
                                            "udpin:127.0.0.1:1"] if command == "run" else [])
    code, out, err = run(argv, capsys)
    assert code == 2 and out == "" and "--imu-hz" in err and "Traceback" not in err


def test_imu_summary_line():
    from mifly.cli.run import imu_line

    ok = imu_line({"requested_hz": 200.0, "received": 2890, "interval_result": 0})
    assert ok == "HIGHRES_IMU: asked for 200 Hz, the flight controller accepted; 2890 received"
    assert "will have no IMU" in imu_line({"requested_hz": 200.0, "received": 0, "interval_result": 0})
    assert "refused (MAV_RESULT 3)" in imu_line({"requested_hz": 50.0, "received": 0, "interval_result": 3})
    assert "never answered" in imu_line({"requested_hz": 50.0, "received": 0, "interval_result": None})
