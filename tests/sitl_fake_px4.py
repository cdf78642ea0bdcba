"""A stand-in for PX4 SITL + SIH, small enough for CI, for tests/test_sitl_loop.py.

It speaks the three links ``mifly sitl`` uses with PX4's message set, and flies a point-mass vehicle on the poses
it receives — the loop is closed through MiFly's ODOMETRY exactly as with PX4 (without them it holds still):

* onboard link: :class:`mifly.field.mavlink.emulated_fc.EmulatedFlightController` (heartbeat, TIMESYNC,
  ATTITUDE_QUATERNION of the vehicle's true attitude, records every ODOMETRY) with this vehicle as its truth;
* ground-station link (it sends to ``gcs_port``): HEARTBEAT with PX4's custom modes and the armed flag,
  ESTIMATOR_STATUS (horizontal and vertical position valid while ODOMETRY arrives), ATTITUDE_QUATERNION and its
  own ODOMETRY (the attitude in its NED), COMMAND_ACK for SET_MESSAGE_INTERVAL / DO_SET_MODE / ARM_DISARM / NAV_LAND, PARAM_VALUE for SIH's
  home, and it takes SET_POSITION_TARGET_LOCAL_NED;
* SIH display link (it sends to ``truth_port``): HIL_STATE_QUATERNION of the true state at 50 Hz, with PX4's
  units and its ``time_usec`` of 0.

Its geometry is written here from the definitions, not taken from the project's frame helpers: the true world has
the anchor's +y pointing north (x east, z up), the vehicle starts on the ground facing it, and the autopilot's own
heading reference is turned by ``heading_deg`` (so PX4's heading of the anchor is ``heading_deg``).
"""
from __future__ import annotations

import math
import socket
import threading
import time

import numpy as np
from pymavlink.dialects.v20 import common as mav

from mifly.field.mavlink.emulated_fc import EmulatedFlightController
from mifly.field.sitl.truth import geodetic_from_local_ned
from mifly.sim.sampled_trajectory import SampledTrajectory

#: SIH's home: its SIH_LOC_* parameters are float32, and SIH projects about the float32 values (as sent in PARAM_VALUE)
HOME = tuple(float(np.float32(v)) for v in (47.397742, 8.545594, 489.4))
#: body FRD axes in the body frame df (x right, y forward, z up); anchor axes in the true NED (anchor +y north)
_B = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
_A_TRUE = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


def _quat(R: np.ndarray) -> list:
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(R).as_quat()
    return [float(w), float(x), float(y), float(z)] if w >= 0 else [float(-w), float(-x), float(-y), float(-z)]


def _turn(deg: float) -> np.ndarray:
    h = math.radians(deg)
    return np.array([[math.cos(h), -math.sin(h), 0.0], [math.sin(h), math.cos(h), 0.0], [0.0, 0.0, 1.0]])


class FakePx4:
    def __init__(self, *, gcs_port: int, truth_port: int, heading_deg: float, start_a_m=(0.0, -2.0, -1.0),
                 anchor_ned_m=(2.0, 0.0, -1.0)):
        self.heading_deg = float(heading_deg)
        self.p = np.array(start_a_m, dtype=float)  # anchor frame (the vehicle on the ground)
        self.ground_z = float(start_a_m[2])
        self.v = np.zeros(3)
        self.anchor_ned = np.array(anchor_ned_m, dtype=float)
        self.track = SampledTrajectory(horizon_s=0.2, name="fake px4")
        self._append(time.monotonic())
        self.fc = EmulatedFlightController(self.track, heading_deg=heading_deg, seed=1, flight_t0_host_s=0.0,
                                           max_attitude_rate_hz=50.0, attitude_noise_rad=0.0)
        self._gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._gcs.bind(("127.0.0.1", 0))
        self._gcs.settimeout(0.02)
        self._truth = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._truth.bind(("127.0.0.1", 0))
        self._gcs_to = ("127.0.0.1", gcs_port)
        self._truth_to = ("127.0.0.1", truth_port)
        self._mav_gcs = mav.MAVLink(None, srcSystem=1, srcComponent=1)
        self._mav_truth = mav.MAVLink(None, srcSystem=1, srcComponent=1)
        self.armed = False
        self.mode = (0, 0)
        self.setpoint = None  # (p^a, v^a, t)
        self.landing = False
        self.commands: list = []
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=self._physics, daemon=True),
                         threading.Thread(target=self._listen, daemon=True)]

    # ---- frames written from the definitions --------------------------------------------------------------
    def _px4_axes(self) -> np.ndarray:
        """Columns: the anchor axes x, y, z in the autopilot's NED (anchor +y at its heading)."""
        return _turn(self.heading_deg) @ _A_TRUE

    def _append(self, t: float) -> None:
        self.track.append(t, self.p.copy(), np.eye(3), self.v.copy(), np.zeros(3))

    # ---- life ---------------------------------------------------------------------------------------------
    def start(self) -> "FakePx4":
        self.fc.start()
        for t in self._threads:
            t.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        for t in self._threads:
            t.join(2.0)
        self.fc.stop()
        self._gcs.close()
        self._truth.close()

    @property
    def companion_url(self) -> str:
        return self.fc.url_for_companion

    # ---- the vehicle ----------------------------------------------------------------------------------------
    def _estimate(self, now: float):
        got = self.fc.received()
        if not got or now - got[-1].t_host_received_s > 0.3:
            return None
        x, y, z = got[-1].position_local_frd_m  # LOCAL_FRD: toward the anchor, right, down
        return np.array([y, x, -z])

    def _physics(self) -> None:
        dt = 0.02
        k = 0
        nxt = time.monotonic()
        while not self._stop.is_set():
            nxt += dt
            now = time.monotonic()
            est = self._estimate(now)
            v_cmd = np.zeros(3)
            if self.armed and self.landing:
                v_cmd = np.array([0.0, 0.0, -0.5])
            elif self.armed and self.mode[0] == 6 and self.setpoint is not None and est is not None:
                sp, vff, _ = self.setpoint
                v_cmd = 1.5 * (sp - est) + vff
                n = float(np.linalg.norm(v_cmd))
                if n > 1.0:
                    v_cmd *= 1.0 / n
            self.v += (v_cmd - self.v) * dt / 0.2
            self.p += self.v * dt
            if self.p[2] <= self.ground_z:
                self.p[2] = self.ground_z
                self.v[2] = max(self.v[2], 0.0)
                if self.landing and self.armed:
                    self.armed, self.landing = False, False
            self._append(now)
            self._send_truth()
            if k % 5 == 0:
                self._send_estimator(now)
            if k % 2 == 0:
                q = _quat(self._px4_axes() @ _B)  # its attitude estimate in its own NED
                self._send_gcs(mav.MAVLink_attitude_quaternion_message(int(now * 1e3) & 0xFFFFFFFF, *q, 0.0, 0.0, 0.0,
                                                                       [0.0, 0.0, 0.0, 0.0]))
                self._send_gcs(mav.MAVLink_odometry_message(
                    int(now * 1e6), mav.MAV_FRAME_LOCAL_NED, mav.MAV_FRAME_BODY_FRD, 0.0, 0.0, 0.0,
                    _quat(self._px4_axes() @ _B), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, [math.nan] * 21, [math.nan] * 21,
                    0, mav.MAV_ESTIMATOR_TYPE_NAIVE, 100))
            if k % 25 == 0:
                base = 1 | (128 if self.armed else 0)
                self._send_gcs(mav.MAVLink_heartbeat_message(mav.MAV_TYPE_QUADROTOR, mav.MAV_AUTOPILOT_PX4, base,
                                                             (self.mode[0] << 16) | (self.mode[1] << 24),
                                                             mav.MAV_STATE_ACTIVE, 3))
            k += 1
            self._stop.wait(max(0.0, nxt - time.monotonic()))

    def _send_gcs(self, msg) -> None:
        try:
            self._gcs.sendto(msg.pack(self._mav_gcs), self._gcs_to)
        except OSError:
            pass

    def _send_truth(self) -> None:
        ned = _A_TRUE @ self.p + self.anchor_ned
        lat, lon, alt = geodetic_from_local_ned(ned, *HOME)
        v = _A_TRUE @ self.v
        q = _quat(_A_TRUE @ _B)  # facing the anchor: body FRD → true NED
        msg = mav.MAVLink_hil_state_quaternion_message(0, q, 0.0, 0.0, 0.0, int(round(lat * 1e7)),
                                                       int(round(lon * 1e7)), int(round(alt * 1e3)),
                                                       int(round(v[0] * 100)), int(round(v[1] * 100)),
                                                       int(round(v[2] * 100)), 0, 0, 0, 0, 0)
        try:
            self._truth.sendto(msg.pack(self._mav_truth), self._truth_to)
        except OSError:
            pass

    def _send_estimator(self, now: float) -> None:
        fused = self._estimate(now) is not None
        flags = 1 | 2 | 4 | ((8 | 16 | 32) if fused else 0)
        self._send_gcs(mav.MAVLink_estimator_status_message(int(now * 1e6), flags, 0.1, 0.1, 0.1, 0.05, 0.0, 0.0,
                                                            0.01, 0.01))

    def _listen(self) -> None:
        parser = mav.MAVLink(None)
        parser.robust_parsing = True
        while not self._stop.is_set():
            try:
                data = self._gcs.recv(2048)
            except (socket.timeout, OSError):
                continue
            for m in parser.parse_buffer(data) or []:
                self._handle(m)

    def _ack(self, command: int, result: int) -> None:
        self._send_gcs(mav.MAVLink_command_ack_message(command, result, 0, 0, 255, 190))

    def _handle(self, m) -> None:
        kind = m.get_type()
        if kind == "SET_POSITION_TARGET_LOCAL_NED":
            A = self._px4_axes()
            self.setpoint = (A.T @ np.array([m.x, m.y, m.z]), A.T @ np.array([m.vx, m.vy, m.vz]), time.monotonic())
        elif kind == "PARAM_REQUEST_READ":
            values = {"SIH_LOC_LAT0": HOME[0], "SIH_LOC_LON0": HOME[1], "SIH_LOC_H0": HOME[2]}
            name = m.param_id
            if name in values:
                self._send_gcs(mav.MAVLink_param_value_message(name.encode(), values[name], mav.MAV_PARAM_TYPE_REAL32,
                                                               100, 0))
        elif kind == "COMMAND_LONG":
            self.commands.append(int(m.command))
            if m.command == 176:
                self.mode = (int(m.param2), int(m.param3))
                self._ack(176, 0)
            elif m.command == 400:
                ok = m.param1 == 0 or (self.setpoint is not None and self._estimate(time.monotonic()) is not None)
                if ok:
                    self.armed = m.param1 == 1
                self._ack(400, 0 if ok else 1)
            elif m.command == 21:
                self.landing = True
                self.mode = (4, 6)
                self._ack(21, 0)
            else:
                self._ack(int(m.command), 0)
