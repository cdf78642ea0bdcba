"""An emulated flight controller on loopback UDP, for tests and ``mifly rehearse``.

It plays the device side of the same protocol a PX4 flight controller speaks on its companion link: heartbeat
(1 Hz, MAV_AUTOPILOT_PX4, system 1 component 1), TIMESYNC answers from its own clock (booted before the host
started it, running ``drift_ppm`` fast), its own TIMESYNC requests, ATTITUDE_QUATERNION (body FRD → NED) from a
flight's true attitude with white attitude noise at the rate asked by MAV_CMD_SET_MESSAGE_INTERVAL (50 Hz until
asked), HIGHRES_IMU when ``offer_highres_imu`` and only once asked (see below), COMMAND_ACK. It records every ODOMETRY
and VISION_POSITION_ESTIMATE it receives with its arrival time and the truth at the message's ``time_usec``.

HIGHRES_IMU (message id 105): not sent until a MAV_CMD_SET_MESSAGE_INTERVAL asks for it; then answered
MAV_RESULT_ACCEPTED and streamed at the interval asked, but never faster than ``max_highres_imu_rate_hz`` (250 Hz by
default; interval 0 = the default rate, 50 Hz; −1 = stop), as PX4 answers such a request. Each message is the
flight's truth at the instant it is sent, ``time_usec`` that instant on the FC clock (exact): the specific force
``f = Rᵀ (a − g)`` (m/s², body FRD, gravity as an accelerometer measures it: level at rest ``zacc`` ≈ −9.81) and the
body rates (rad/s, body FRD), through the simulator's IMU model (:class:`mifly.sim.imu.InertialModel`, the one the
filter benchmarks use, same equations as :func:`mifly.sim.imu.simulate_inertial`): a turn-on bias per axis (σ
0.05 m/s², 0.5°/s), a bias random walk (2e-4 m/s³/√Hz, 2e-5 rad/s²/√Hz, stepped by the time since the previous
sample) and white noise of density 4e-3 m/s²/√Hz and 5e-4 rad/s/√Hz (per-sample σ = density·√rate), seeded by
``seed`` apart from the attitude noise. ``fields_updated`` marks the accelerometer and gyro fields (0x003F);
the magnetometer, pressure and temperature fields are zero and unmarked. Unlike PX4, which subtracts its
estimator's bias estimates and averages over its integration interval, the biases here are all in the message.

Its frame geometry is written here from the definitions (anchor heading, axis directions in NED), not taken from
:mod:`mifly.field.mavlink.fc_frames`, so a mistake there shows as an error here.

Faults: :meth:`EmulatedFlightController.attitude_gap` (no ATTITUDE_QUATERNION for a while) and
:meth:`EmulatedFlightController.link_drop` (nothing sent, everything received ignored), at flight times.

Signing (``signing_key``, or a key installed later with SETUP_SIGNING, accepted unsigned only while it has none, as
PX4 does): as a PX4 or ArduPilot autopilot with a key installed, it signs everything it sends (its ``link_id``) and
ignores every message that is not correctly signed — checked by pymavlink's own signing code, so
the companion's separate implementation (``mifly.field.mavlink.signing``) is tested against an independent one. It
answers the sender of the latest message it accepted (with a key: the latest correctly signed one).
"""
from __future__ import annotations

import math
import socket
import threading
import time
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from mifly.core import rot3
from mifly.core.validate import check_range
from mifly.field.mavlink.fc_frames import _matrix_from_quat, _quat_from_matrix
from mifly.field.mavlink.odometry import _aero_euler
from mifly.field.mavlink.receiving import handle_each
from mifly.field.mavlink.trust import quat_from_euler_wxyz
from mifly.field.worker import Worker

__all__ = ["EmulatedFlightController", "ReceivedPose"]

#: The autopilot the emulated flight controller says it is (its HEARTBEAT's MAV_AUTOPILOT); it behaves alike either
#: way (the pose messages it reads, the streams it sends), so the companion's choice of output is what is tested.
AUTOPILOTS = {"px4": mavlink2.MAV_AUTOPILOT_PX4, "ardupilot": mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA}

_ATT = mavlink2.MAVLINK_MSG_ID_ATTITUDE_QUATERNION
_IMU = mavlink2.MAVLINK_MSG_ID_HIGHRES_IMU
#: HIGHRES_IMU.fields_updated: the accelerometer's and gyro's three axes (PX4 marks these in every message, and the
#: magnetometer and baro fields only when it has a new sample of them: the emulator has none).
HIGHRES_IMU_FIELDS = (mavlink2.HIGHRES_IMU_UPDATED_XACC | mavlink2.HIGHRES_IMU_UPDATED_YACC
                      | mavlink2.HIGHRES_IMU_UPDATED_ZACC | mavlink2.HIGHRES_IMU_UPDATED_XGYRO
                      | mavlink2.HIGHRES_IMU_UPDATED_YGYRO | mavlink2.HIGHRES_IMU_UPDATED_ZGYRO)
#: The HIGHRES_IMU rate when a request gives interval 0 ("the default rate").
DEFAULT_HIGHRES_IMU_RATE_HZ = 50.0


def _ned_axes(heading_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """``(A, L)``: columns of A are the anchor axes x, y, z in NED; columns of L the LOCAL_FRD axes in NED."""
    h = math.radians(heading_deg)
    toward_anchor = np.array([math.cos(h), math.sin(h), 0.0])         # anchor +y, compass heading h
    right = np.array([math.cos(h + math.pi / 2), math.sin(h + math.pi / 2), 0.0])  # anchor +x
    up = np.array([0.0, 0.0, -1.0])                                    # anchor +z
    A = np.column_stack([right, toward_anchor, up])
    L = np.column_stack([toward_anchor, right, -up])                   # forward, right, down
    return A, L


#: Columns: the body FRD axes (forward, right, down) in the body frame df (x right, y forward, z up).
_BODY_FRD_IN_DF = np.column_stack([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


# Aeronautical Euler angles, quaternions and small rotations by the package's own formulas (fc_frames, odometry,
# trust): scipy's Rotation would cost this process, which runs on its own as an autopilot does, most of a second of
# scipy.spatial imports before its first heartbeat.


def _small_rotvec(R: np.ndarray) -> np.ndarray:
    """Rotation vector of a rotation below π/2 (axis × angle, rad)."""
    v = rot3.rotvec(tuple(float(a) for a in np.asarray(R).reshape(9)))
    if v is None:
        raise ValueError("a rotation of π/2 or more between two samples 2 ms apart")
    return np.array(v)


def _rotvec_matrix(v: np.ndarray) -> np.ndarray:
    """exp([v]×) (Rodrigues), plain numpy."""
    a = float(np.linalg.norm(v))
    if a < 1e-15:
        return np.eye(3)
    k = v / a
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(a) * K + (1.0 - math.cos(a)) * (K @ K)


@dataclass(frozen=True, eq=False)
class ReceivedPose:
    """One pose message the emulated FC received.

    Attributes:
        msg_type: "ODOMETRY" or "VISION_POSITION_ESTIMATE".
        t_host_received_s, t_fc_received_s: arrival on the host clock and on the FC clock, s.
        time_usec: the stamp in the message, µs (FC clock, as the companion claims).
        t_host_of_stamp_s: the host instant ``time_usec`` truly denotes (the FC clock mapped exactly), s.
        reset_counter: as sent.
        position_local_frd_m: (3,) x, y, z as sent, in LOCAL_FRD (VISION_POSITION_ESTIMATE: read as NED, as flight
            stacks do, and turned into LOCAL_FRD by the true heading).
        R_local_body: (3, 3) attitude as sent, body FRD → LOCAL_FRD.
        truth_local_frd_m: (3,) true position at ``t_host_of_stamp_s`` in LOCAL_FRD (from the truth in NED).
        truth_R_local_body: (3, 3) true attitude then.
        fields: the decoded message.
    """

    msg_type: str
    t_host_received_s: float
    t_fc_received_s: float
    time_usec: int
    t_host_of_stamp_s: float
    reset_counter: int
    position_local_frd_m: np.ndarray
    R_local_body: np.ndarray
    truth_local_frd_m: np.ndarray
    truth_R_local_body: np.ndarray
    fields: dict

    @property
    def position_error_m(self) -> float:
        """3D distance between the sent and the true position, m."""
        return float(np.linalg.norm(self.position_local_frd_m - self.truth_local_frd_m))

    @property
    def attitude_error_rad(self) -> float:
        """Angle of the rotation between the sent and the true attitude, rad."""
        dR = self.R_local_body.T @ self.truth_R_local_body
        return float(math.acos(np.clip((np.trace(dR) - 1.0) / 2.0, -1.0, 1.0)))


class EmulatedFlightController:
    """A PX4-like flight controller on ``127.0.0.1`` (UDP), driven by a flight's truth.

    Args:
        truth: an object with ``pose(t_s) -> (position_m (3,), R_df_a (3, 3))`` in the anchor frame
            (:class:`mifly.sim.Trajectory`).
        heading_deg: compass heading of the anchor frame's ``+y`` axis.
        seed: seeds the attitude noise.
        flight_t0_host_s: host time of the flight's t = 0 (default: when :meth:`start` is called).
        fc_clock_at_start_s: the FC clock (s since its boot) when :meth:`start` is called.
        drift_ppm: the FC clock runs this much faster than the host's.
        attitude_noise_rad: standard deviation of the white rotation noise per axis on each attitude sample.
        default_attitude_rate_hz: ATTITUDE_QUATERNION rate before any SET_MESSAGE_INTERVAL.
        max_attitude_rate_hz: the most attitude the link grants whatever is requested (ArduPilot's stream rates, a
            busy telemetry radio); None = as requested.
        attitude_message: "quaternion" (ATTITUDE_QUATERNION) or "euler" (ATTITUDE only, as a stack that does not
            offer the quaternion); both carry the body rates (FRD, rad/s) of the truth plus ``rate_noise_rad_s``.
        offer_highres_imu: accept SET_MESSAGE_INTERVAL for HIGHRES_IMU (else answer UNSUPPORTED).
        max_highres_imu_rate_hz: the most HIGHRES_IMU it streams whatever is requested (a faster request is
            accepted and served at this rate).
        imu_model: the accelerometer and gyro of HIGHRES_IMU (:class:`mifly.sim.imu.InertialModel`; default its
            defaults; its ``rate_hz`` is not used, the rate is the one requested). All noise terms 0: the truth.
        timesync_request_hz: rate of the FC's own TIMESYNC requests (0 = none).
        answer_timesync: answer the companion's TIMESYNC requests (False: a stack that does not).
        clock: the host monotonic clock (s).
        signing_key: 32-byte MAVLink 2 signing key, or None (unsigned).
        link_id: the link id of its signatures.
        bind_host, bind_port: the UDP address it listens on (default: loopback, a free port).
    """

    def __init__(self, truth, *, heading_deg: float = 35.0, seed: int = 0, flight_t0_host_s: float | None = None,
                 fc_clock_at_start_s: float = 73.125, drift_ppm: float = 40.0, attitude_noise_rad: float = 0.002,
                 default_attitude_rate_hz: float = 50.0, offer_highres_imu: bool = True,
                 timesync_request_hz: float = 2.0, answer_timesync: bool = True, clock=time.monotonic,
                 max_attitude_rate_hz: float | None = None, attitude_message: str = "quaternion",
                 rate_noise_rad_s: float = 0.002, signing_key: bytes | None = None, link_id: int = 1,
                 bind_host: str = "127.0.0.1", bind_port: int = 0, autopilot: str = "px4",
                 max_highres_imu_rate_hz: float = 250.0, imu_model=None):
        if not hasattr(truth, "pose"):
            raise ValueError("truth must have a pose(t_s) method (e.g. a mifly.sim.Trajectory)")
        self.truth = truth
        if autopilot not in AUTOPILOTS:
            raise ValueError(f"autopilot must be one of {', '.join(AUTOPILOTS)}, got {autopilot!r}")
        self.autopilot = autopilot
        self.origin: tuple | None = None  # (lat °, lon °, alt m) a companion set with SET_GPS_GLOBAL_ORIGIN
        self.heading_deg = float(check_range(heading_deg, "heading_deg", -360.0, 360.0))
        self._A, self._L = _ned_axes(self.heading_deg)
        self._rng = np.random.default_rng([int(seed), 0xFC])
        self._t0 = flight_t0_host_s
        self._fc_at_start = float(check_range(fc_clock_at_start_s, "fc_clock_at_start_s", 0.0))
        self.drift_ppm = float(check_range(drift_ppm, "drift_ppm", -1000.0, 1000.0))
        self.attitude_noise_rad = float(check_range(attitude_noise_rad, "attitude_noise_rad", 0.0, 0.5))
        self._intervals = {_ATT: 1.0 / float(check_range(default_attitude_rate_hz, "default_attitude_rate_hz",
                                                           0.0, 1000.0, lo_open=True))}
        self.offer_highres_imu = bool(offer_highres_imu)
        self.max_highres_imu_rate_hz = float(check_range(max_highres_imu_rate_hz, "max_highres_imu_rate_hz", 0.0,
                                                         1000.0, lo_open=True))
        from mifly.sim.imu import InertialModel

        self.imu_model = InertialModel() if imu_model is None else imu_model
        if not isinstance(self.imu_model, InertialModel):
            raise ValueError(f"imu_model must be a mifly.sim.imu.InertialModel, got {type(imu_model).__name__}")
        # its own stream of random numbers: the attitude noise is the same whether HIGHRES_IMU is streamed or not
        self._imu_rng = np.random.default_rng([int(seed), 0xFC, 0x1A2])
        m = self.imu_model
        self._accel_bias = m.accel_bias_sigma_m_s2 * self._imu_rng.standard_normal(3)  # body FRD, m/s²
        self._gyro_bias = m.gyro_bias_sigma_rad_s * self._imu_rng.standard_normal(3)  # body FRD, rad/s
        self._imu_last_s: float | None = None
        if attitude_message not in ("quaternion", "euler"):
            raise ValueError(f"attitude_message must be 'quaternion' or 'euler', got {attitude_message!r}")
        self.attitude_message = attitude_message
        self._min_att_interval_s = 0.0 if max_attitude_rate_hz is None else 1.0 / float(
            check_range(max_attitude_rate_hz, "max_attitude_rate_hz", 0.0, 1000.0, lo_open=True))
        self._intervals[_ATT] = max(self._intervals[_ATT], self._min_att_interval_s)
        self.rate_noise_rad_s = float(check_range(rate_noise_rad_s, "rate_noise_rad_s", 0.0, 1.0))
        self._ts_period = 1.0 / timesync_request_hz if timesync_request_hz > 0 else math.inf
        self.answer_timesync = bool(answer_timesync)
        self._clock = clock
        if not isinstance(link_id, int) or isinstance(link_id, bool) or not 0 <= link_id <= 255:
            raise ValueError(f"link_id must be an integer in 0..255, got {link_id!r}")
        if not isinstance(bind_port, int) or isinstance(bind_port, bool) or not 0 <= bind_port <= 65535:
            raise ValueError(f"bind_port must be an integer in 0..65535, got {bind_port!r}")
        if signing_key is not None and (not isinstance(signing_key, (bytes, bytearray)) or len(signing_key) != 32
                                        or not any(signing_key)):
            raise ValueError("signing_key must be 32 bytes, not all zero")
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self._sock.bind((str(bind_host), bind_port))
        except OSError:
            self._sock.close()
            raise
        self.host, self.port = self._sock.getsockname()[:2]
        self._mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
        self._parser = mavlink2.MAVLink(None)
        self._parser.robust_parsing = True
        self.signing = signing_key is not None
        self.link_id = int(link_id)
        if signing_key is not None:
            epoch_ts = max(0, int((time.time() - 1420070400) * 100_000))  # 10 µs since 2015-01-01 UTC
            for mav in (self._mav, self._parser):
                mav.signing.secret_key = bytes(signing_key)
                mav.signing.timestamp = epoch_ts
            self._mav.signing.link_id = self.link_id
            self._mav.signing.sign_outgoing = True
            self._parser.signing.allow_unsigned_callback = None  # unsigned or wrongly signed: refused
        self._peer = None
        self._host_start = math.nan
        self._lock = threading.Condition()
        self._received: list[ReceivedPose] = []
        self._gaps: list[tuple[float, float]] = []
        self._drops: list[tuple[float, float]] = []
        self._worker = Worker(self._run, "mifly-emulated-fc")
        self._counts = {"attitude_sent": 0, "highres_imu_sent": 0, "timesync_answered": 0, "heartbeats_sent": 0,
                        "interval_commands": 0, "rx_messages": 0, "rx_ignored_during_drop": 0, "bad_data": 0,
                        "companion_heartbeats": 0, "rx_refused_signature": 0, "setup_signing": 0}
        self._companion_sync: list[tuple[float, float]] = []  # (t_fc_mid_s, companion tc1 − FC midpoint, s)
        self._pending_ts: set[int] = set()
        self.companion = None
        self.companion_type = None

    # ------------------------------------------------------------------ clock (the truth)
    def fc_time_s(self, t_host_s: float) -> float:
        """The FC clock at host time ``t_host_s`` (exact)."""
        return self._fc_at_start + (float(t_host_s) - self._host_start) * (1.0 + self.drift_ppm * 1e-6)

    def host_time_s(self, t_fc_s: float) -> float:
        """Inverse of :meth:`fc_time_s`."""
        return self._host_start + (float(t_fc_s) - self._fc_at_start) / (1.0 + self.drift_ppm * 1e-6)

    @property
    def flight_t0_host_s(self) -> float:
        return self._t0

    @property
    def url_for_companion(self) -> str:
        """The connection string the companion (``mifly run --mavlink``) uses to reach this FC."""
        host = "127.0.0.1" if self.host in ("0.0.0.0", "") else self.host
        return f"udpout:{host}:{self.port}"

    # ------------------------------------------------------------------ truth in the FC's frames
    def truth_ned(self, t_host_s: float) -> tuple[np.ndarray, np.ndarray]:
        """``(position NED relative to the anchor (3,), R_ned_frd (3, 3))`` at host time ``t_host_s``."""
        p_a, R_df_a = self.truth.pose(float(t_host_s) - self._t0)
        p_a, R_df_a = np.asarray(p_a, float).reshape(3), np.asarray(R_df_a, float).reshape(3, 3)
        return self._A @ p_a, self._A @ R_df_a @ _BODY_FRD_IN_DF

    def truth_local_frd(self, t_host_s: float) -> tuple[np.ndarray, np.ndarray]:
        """``(position LOCAL_FRD (3,), R_local_body (3, 3))`` at host time ``t_host_s``."""
        p_ned, R_ned = self.truth_ned(t_host_s)
        return self._L.T @ p_ned, self._L.T @ R_ned

    # ------------------------------------------------------------------ faults
    def attitude_gap(self, at_s: float, duration_s: float) -> None:
        """No ATTITUDE_QUATERNION during flight times ``[at_s, at_s + duration_s)``."""
        check_range(duration_s, "duration_s", 0.0, None, lo_open=True)
        with self._lock:
            self._gaps.append((float(check_range(at_s, "at_s")), float(at_s) + float(duration_s)))

    def link_drop(self, at_s: float, duration_s: float) -> None:
        """Send nothing and ignore everything received during flight times ``[at_s, at_s + duration_s)``."""
        check_range(duration_s, "duration_s", 0.0, None, lo_open=True)
        with self._lock:
            self._drops.append((float(check_range(at_s, "at_s")), float(at_s) + float(duration_s)))

    def inject_bytes(self, data: bytes) -> None:
        """Send raw ``data`` to the companion (fault injection: corrupted or foreign bytes)."""
        if self._peer is not None:
            try:
                self._sock.sendto(bytes(data), self._peer)
            except OSError:  # stopped (socket closed) or the companion gone: as the FC's own sends
                pass

    @staticmethod
    def _inside(spans, t) -> bool:
        return any(a <= t < b for a, b in spans)

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> "EmulatedFlightController":
        if self._worker.started:
            return self
        self._host_start = self._clock()
        if self._t0 is None:
            self._t0 = self._host_start
        self._worker.start()
        return self

    def stop(self, timeout_s: float = 2.0) -> None:
        self._worker.stop(timeout_s)
        self._sock.close()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    # ------------------------------------------------------------------ results
    def received(self) -> list[ReceivedPose]:
        with self._lock:
            return list(self._received)

    def wait_received(self, n: int, timeout_s: float) -> bool:
        """Wait until at least ``n`` poses have been received (True) or ``timeout_s`` passed (False)."""
        with self._lock:
            return self._lock.wait_for(lambda: len(self._received) >= n, timeout=float(timeout_s))

    def wait_for(self, predicate, timeout_s: float) -> bool:
        """Wait until ``predicate(stats_dict)`` holds, re-checked after every message the FC handles."""
        with self._lock:
            return self._lock.wait_for(lambda: predicate(self._stats_locked()), timeout=float(timeout_s))

    def stats(self) -> dict:
        with self._lock:
            return self._stats_locked()

    def _stats_locked(self) -> dict:
        sync = [o for _, o in self._companion_sync[-20:]]
        return {**self._counts, "attitude_rate_hz": 1.0 / self._intervals[_ATT] if _ATT in self._intervals else 0,
                "highres_imu_rate_hz": 1.0 / self._intervals[_IMU] if _IMU in self._intervals else 0,
                "received": len(self._received), "companion": self.companion,
                "companion_clock_offset_s": float(np.median(sync)) if sync else math.nan,
                "companion_sync_samples": len(self._companion_sync)}

    # ------------------------------------------------------------------ loop
    def _send(self, msg) -> None:
        if self._peer is None:
            return
        try:
            self._sock.sendto(bytes(msg.pack(self._mav)), self._peer)
        except OSError:
            pass

    def _run(self) -> None:
        next_hb = next_ts = 0.0
        next_att = next_imu = 0.0
        self._sock.settimeout(0.002)
        while not self._worker.stopped:
            now = self._clock()
            t_flight = now - self._t0
            with self._lock:
                dropped = self._inside(self._drops, t_flight)
                gap = self._inside(self._gaps, t_flight)
            if not dropped and self._peer is not None:
                if now >= next_hb:
                    next_hb = now + 1.0
                    self._send(mavlink2.MAVLink_heartbeat_message(
                        mavlink2.MAV_TYPE_QUADROTOR, AUTOPILOTS[self.autopilot],
                        mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 0, mavlink2.MAV_STATE_STANDBY, 3))
                    self._counts["heartbeats_sent"] += 1
                if now >= next_ts:
                    next_ts = now + self._ts_period
                    ts1 = int(round(self.fc_time_s(now) * 1e9))
                    self._pending_ts.add(ts1)
                    self._send(mavlink2.MAVLink_timesync_message(tc1=0, ts1=ts1))
                if now >= next_att and _ATT in self._intervals:
                    next_att = max(next_att + self._intervals[_ATT], now)
                    if not gap:
                        self._send_attitude(now)
                if now >= next_imu and _IMU in self._intervals:
                    next_imu = max(next_imu + self._intervals[_IMU], now)
                    self._send_highres_imu(now)
            due = [next_hb, next_ts] + ([next_att] if _ATT in self._intervals else []) \
                + ([next_imu] if _IMU in self._intervals else [])
            wait = min(max(min(due) - self._clock(), 0.0002), 0.01) if self._peer is not None else 0.01
            try:
                self._sock.settimeout(wait)
                data, addr = self._sock.recvfrom(65536)
            except (socket.timeout, BlockingIOError):
                continue
            except OSError:
                if self._worker.stopped:
                    return
                continue
            t_rx = self._clock()
            with self._lock:
                if self._inside(self._drops, t_rx - self._t0):
                    self._counts["rx_ignored_during_drop"] += 1
                    continue
            handle_each(self._parser, data, lambda m: self._handle(m, t_rx, addr), self._counts)

    def _noisy(self, R: np.ndarray) -> np.ndarray:
        if self.attitude_noise_rad <= 0:
            return R
        return R @ _rotvec_matrix(self.attitude_noise_rad * self._rng.standard_normal(3))

    def _send_attitude(self, now: float) -> None:
        _, R_ned = self.truth_ned(now)
        _, R_next = self.truth_ned(now + 1e-3)
        A = R_ned.T @ R_next  # the body's turn over 1 ms: its rotation vector to O(θ³) (θ ≈ 1e-3 rad)
        rate = 0.5 * np.array([A[2, 1] - A[1, 2], A[0, 2] - A[2, 0], A[1, 0] - A[0, 1]]) / 1e-3  # body FRD, rad/s
        rate = rate + self.rate_noise_rad_s * self._rng.standard_normal(3)
        R_meas = self._noisy(R_ned)
        t_ms = int(self.fc_time_s(now) * 1000.0)
        if self.attitude_message == "euler":
            roll, pitch, yaw = _aero_euler(R_meas)
            self._send(mavlink2.MAVLink_attitude_message(t_ms & 0xFFFFFFFF, float(roll), float(pitch), float(yaw),
                                                         *[float(v) for v in rate]))
            self._counts["attitude_sent"] += 1
            return
        q = _quat_from_matrix(R_meas)
        self._send(mavlink2.MAVLink_attitude_quaternion_message(
            t_ms & 0xFFFFFFFF, float(q[0]), float(q[1]), float(q[2]), float(q[3]), *[float(v) for v in rate],
            [0, 0, 0, 0]))
        self._counts["attitude_sent"] += 1

    def imu_truth(self, t_host_s: float) -> tuple[np.ndarray, np.ndarray]:
        """``(specific force (3,) m/s², body rates (3,) rad/s)``, both body FRD, of the truth at host time
        ``t_host_s`` (no bias, no noise): ``f = Rᵀ (a − g)`` with gravity ``g`` down (level at rest f_z = −g) and
        ``ω`` with ``Ṙ = R [ω]×``. From the truth's ``acceleration`` and ``angular_velocity_body`` (a
        :class:`mifly.sim.Trajectory`), else central differences of its ``pose`` over ±1 ms."""
        from mifly.core.ekf import GRAVITY_M_S2

        t = float(t_host_s) - self._t0
        tr = self.truth
        if hasattr(tr, "acceleration") and hasattr(tr, "angular_velocity_body"):
            _, R = tr.pose(t)
            R = np.asarray(R, float).reshape(3, 3)
            a = np.asarray(tr.acceleration(t), float).reshape(3)
            w_df = np.asarray(tr.angular_velocity_body(t), float).reshape(3)
        else:
            h = 1e-3
            (p0, R0), (p1, R), (p2, R2) = (tr.pose(t - h), tr.pose(t), tr.pose(t + h))
            p0, p1, p2 = (np.asarray(p, float).reshape(3) for p in (p0, p1, p2))
            R0, R, R2 = (np.asarray(M, float).reshape(3, 3) for M in (R0, R, R2))
            a = (p2 - 2.0 * p1 + p0) / h ** 2
            w_df = _small_rotvec(R0.T @ R2) / (2.0 * h)
        f_df = R.T @ (a + np.array([0.0, 0.0, GRAVITY_M_S2]))  # the anchor's z is up: gravity is −g ẑ
        return _BODY_FRD_IN_DF.T @ f_df, _BODY_FRD_IN_DF.T @ w_df

    def _send_highres_imu(self, now: float) -> None:
        f, w = self.imu_truth(now)
        m = self.imu_model
        interval = self._intervals.get(_IMU, 1.0 / DEFAULT_HIGHRES_IMU_RATE_HZ)
        dt = interval if self._imu_last_s is None else min(max(now - self._imu_last_s, 0.0), 1.0)
        self._imu_last_s = now
        rng = self._imu_rng
        self._accel_bias = self._accel_bias + m.accel_bias_walk * math.sqrt(dt) * rng.standard_normal(3)
        self._gyro_bias = self._gyro_bias + m.gyro_bias_walk * math.sqrt(dt) * rng.standard_normal(3)
        root_rate = math.sqrt(1.0 / interval)
        acc = f + self._accel_bias + m.accel_noise_density * root_rate * rng.standard_normal(3)
        gyro = w + self._gyro_bias + m.gyro_noise_density * root_rate * rng.standard_normal(3)
        t_us = int(round(self.fc_time_s(now) * 1e6))
        self._send(mavlink2.MAVLink_highres_imu_message(
            t_us, *[float(v) for v in acc], *[float(v) for v in gyro], 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0,
            HIGHRES_IMU_FIELDS, 0))
        self._counts["highres_imu_sent"] += 1

    def imu_biases(self) -> tuple[np.ndarray, np.ndarray]:
        """``(accelerometer bias (3,) m/s², gyro bias (3,) rad/s)`` in body FRD now (the truth, for tests)."""
        with self._lock:
            return self._accel_bias.copy(), self._gyro_bias.copy()

    def _handle(self, m, t_rx: float, addr=None) -> None:
        mtype = m.get_type()
        self._counts["rx_messages"] += 1
        if mtype == "BAD_DATA":
            self._counts["bad_data"] += 1
            if "signature" in str(getattr(m, "reason", "")).lower():
                self._counts["rx_refused_signature"] += 1
            with self._lock:
                self._lock.notify_all()
            return
        if addr is not None:
            self._peer = addr  # the sender of the latest message accepted
        if mtype == "HEARTBEAT":
            self._counts["companion_heartbeats"] += 1
            self.companion = (m.get_srcSystem(), m.get_srcComponent())
            self.companion_type = (int(m.type), int(m.autopilot))
        elif mtype == "TIMESYNC":
            t_fc = self.fc_time_s(t_rx)
            if m.tc1 == 0 and self.answer_timesync:
                self._send(mavlink2.MAVLink_timesync_message(tc1=int(round(t_fc * 1e9)), ts1=m.ts1))
                self._counts["timesync_answered"] += 1
            elif m.ts1 in self._pending_ts:
                self._pending_ts.discard(m.ts1)
                mid = 0.5 * (m.ts1 * 1e-9 + t_fc)
                with self._lock:
                    self._companion_sync.append((mid, m.tc1 * 1e-9 - mid))
        elif mtype == "COMMAND_LONG" and m.command == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL:
            self._counts["interval_commands"] += 1
            msg_id, interval_us = int(m.param1), float(m.param2)
            if msg_id == _ATT or (msg_id == _IMU and self.offer_highres_imu):
                with self._lock:
                    if interval_us < 0:
                        self._intervals.pop(msg_id, None)
                    else:
                        fastest, default_hz = ((self._min_att_interval_s, 50.0) if msg_id == _ATT else
                                               (1.0 / self.max_highres_imu_rate_hz, DEFAULT_HIGHRES_IMU_RATE_HZ))
                        asked = max(interval_us * 1e-6, 1e-3) if interval_us > 0 else 1.0 / default_hz
                        self._intervals[msg_id] = max(asked, fastest)
                result = mavlink2.MAV_RESULT_ACCEPTED
            else:
                result = mavlink2.MAV_RESULT_UNSUPPORTED
            self._send(mavlink2.MAVLink_command_ack_message(m.command, result))
        elif mtype in ("ODOMETRY", "VISION_POSITION_ESTIMATE"):
            self._record_pose(m, mtype, t_rx)
        elif mtype == "SETUP_SIGNING" and (m.target_system, m.target_component) == (1, 1):
            self._setup_signing(bytes(m.secret_key), int(m.initial_timestamp))
        elif mtype == "SET_GPS_GLOBAL_ORIGIN" and m.target_system == 1:
            # as ArduPilot and PX4 do: take the origin and report it back (GPS_GLOBAL_ORIGIN)
            self.origin = (m.latitude * 1e-7, m.longitude * 1e-7, m.altitude * 1e-3)
            self._counts["set_origin"] = self._counts.get("set_origin", 0) + 1
            self._send(mavlink2.MAVLink_gps_global_origin_message(m.latitude, m.longitude, m.altitude, 0))
        with self._lock:
            self._lock.notify_all()

    def _setup_signing(self, key: bytes, initial_timestamp: int) -> None:
        """SETUP_SIGNING as PX4 handles it: accepted unsigned only while no key is installed (with a key, the
        parser has already refused anything not signed with it); an all-zero key turns signing off."""
        self._counts["setup_signing"] += 1
        if not any(key):
            for mav in (self._mav, self._parser):
                mav.signing.secret_key = None
                mav.signing.sign_outgoing = False
            self.signing = False
            return
        for mav in (self._mav, self._parser):
            mav.signing.secret_key = key
            mav.signing.timestamp = max(mav.signing.timestamp, initial_timestamp)
        self._mav.signing.link_id = self.link_id
        self._mav.signing.sign_outgoing = True
        self._parser.signing.allow_unsigned_callback = None
        self.signing = True

    def _record_pose(self, m, mtype: str, t_rx: float) -> None:
        if mtype == "ODOMETRY":
            stamp = int(m.time_usec)
            p = np.array([m.x, m.y, m.z], dtype=float)
            w, x, y, z = m.q
            q = np.array([w, x, y, z], dtype=float)
            R = _matrix_from_quat(q / np.linalg.norm(q))  # normalized first, as a receiver must
        else:
            # No frame field: read as local NED (as PX4 and ArduPilot do), brought to LOCAL_FRD for comparison.
            stamp = int(m.usec)
            p = self._L.T @ np.array([m.x, m.y, m.z], dtype=float)
            # aeronautical: R = Rz(yaw) Ry(pitch) Rx(roll)
            R = self._L.T @ _matrix_from_quat(np.array(quat_from_euler_wxyz(m.roll, m.pitch, m.yaw)))
        t_host_stamp = self.host_time_s(stamp * 1e-6)
        p_true, R_true = self.truth_local_frd(t_host_stamp)
        rec = ReceivedPose(msg_type=mtype, t_host_received_s=t_rx, t_fc_received_s=self.fc_time_s(t_rx),
                           time_usec=stamp, t_host_of_stamp_s=t_host_stamp, reset_counter=int(m.reset_counter),
                           position_local_frd_m=p, R_local_body=R, truth_local_frd_m=p_true,
                           truth_R_local_body=R_true, fields=m.to_dict())
        with self._lock:
            self._received.append(rec)
