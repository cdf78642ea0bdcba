"""PX4 SITL (SIH) for ``mifly sitl``: the process, its parameters, and the two MAVLink links the loop uses besides
``mifly run``'s own.

* :class:`Px4Process` starts ``bin/px4`` from a PX4 build directory (headless, the SIH quadrotor), in a fresh
  working directory of its own (so no saved parameters of an earlier run apply), with every parameter of
  :func:`sitl_parameters` set at start-up through PX4's ``PX4_PARAM_<name>`` environment variables (read by its
  start-up script before the estimator and the commander start: no restart is needed for EKF2_HGT_REF).
* :class:`Px4Links` holds the ground-station link (PX4 listens on UDP 18570 + instance): heartbeats,
  commands (mode, arm, land), position setpoints, and what the report needs (HEARTBEAT, ESTIMATOR_STATUS,
  LOCAL_POSITION_NED, PX4's own ODOMETRY, STATUSTEXT); and the SIH display link (PX4 listens on 19450 +
  instance), whose HIL_STATE_QUATERNION is the simulator's true state. ``mifly run`` keeps the onboard link (PX4
  listens on 14580 + instance) to itself, exactly as on a real companion computer. All three are opened towards
  PX4's listening port (:func:`px4_urls`).

Ports, parameters and message meanings are documented in hw_docs/sitl.md.
"""
from __future__ import annotations

import math
import os
import shutil
import signal
import subprocess
import tempfile
import time

from mifly.field.sitl.links import AutopilotError, AutopilotLinks
from mifly.field.worker import Worker

__all__ = ["Px4Process", "Px4Links", "sitl_parameters", "PX4_MODE", "GCS_URL", "TRUTH_URL", "COMPANION_URL",
           "Px4Error", "px4_urls"]

def px4_urls(instance: int = 0) -> dict:
    """The three links of PX4 SITL instance ``instance`` as pymavlink connection strings. Each is opened towards
    the port PX4 listens on (``udpout``): PX4 answers whoever talks to it, so nothing here depends on its default
    remote ports (14550 and 14540, which a ground station or a second instance may hold)."""
    if isinstance(instance, bool) or not isinstance(instance, int) or not 0 <= instance <= 9:
        raise ValueError(f"instance must be an integer 0..9, got {instance!r}")
    return {"gcs": f"udpout:127.0.0.1:{18570 + instance}", "truth": f"udpout:127.0.0.1:{19450 + instance}",
            "companion": f"udpout:127.0.0.1:{14580 + instance}"}


GCS_URL, TRUTH_URL, COMPANION_URL = (px4_urls(0)[k] for k in ("gcs", "truth", "companion"))

#: PX4's custom main modes (custom_mode bits 16–23) and the auto sub-modes (bits 24–31) used here.
PX4_MODE = {"manual": (1, 0), "altctl": (2, 0), "posctl": (3, 0), "auto_loiter": (4, 3), "auto_land": (4, 6),
            "offboard": (6, 0)}


#: Message ids of PX4's default ground-station streams that the loop does not use (stopped on that link).
QUIET_STREAMS = (24, 26, 27, 29, 30, 33, 36, 42, 62, 63, 64, 65, 74, 83, 85, 87, 100, 105, 106, 116, 125, 129, 137,
                 141, 147, 241, 242)


class Px4Error(AutopilotError):
    """PX4 could not be started, did not answer, or refused a command; the message says which."""


def sitl_parameters(*, mag_declination_deg: float, ev_delay_ms: float = 0.0) -> dict:
    """The parameters ``mifly sitl`` sets (hw_docs/sitl.md §2 explains each). Integers are ints, reals floats."""
    return {
        # external vision: horizontal and vertical position from our ODOMETRY, height reference = vision
        "EKF2_EV_CTRL": 3, "EKF2_HGT_REF": 3, "EKF2_EV_NOISE_MD": 0, "EKF2_EV_DELAY": float(ev_delay_ms),
        # the floors EKF2 puts under our variances: EVP for position; with a LOCAL_FRD pose also the orientation
        # variance, which it takes from EVA_NOISE when (as we do) the pose carries none — 0.1 m by default
        "EKF2_EVP_NOISE": 0.01, "EKF2_EVA_NOISE": 0.01,
        # the IMU noise SIH really simulates in flight (0.5–1.7 m/s² and 0.03–0.14 rad/s white, per axis): with the
        # defaults (0.35, 0.015) EKF2 trusts its IMU too much and lags the poses
        "EKF2_ACC_NOISE": 1.0, "EKF2_GYR_NOISE": 0.1,
        # nothing else gives position or height: no GPS, no baro height, no range finder
        "EKF2_GPS_CTRL": 0, "EKF2_BARO_CTRL": 0, "EKF2_RNG_CTRL": 0,
        # the declination EKF2 applies to the magnetometer heading: the parameter's (bit 1), not a lookup (bit 0)
        "EKF2_DECL_TYPE": 2, "EKF2_MAG_DECL": float(mag_declination_deg),
        # magnetic heading fusion at all times, weighted as a heading good to 0.05 rad: with PX4's defaults (3-axis
        # fusion once airborne, heading noise 0.3 rad) its heading strayed 4–9° from the truth within seconds of
        # take-off in SIH, and our poses, which take the autopilot's attitude, turned with it (hw_docs/sitl.md §6)
        "EKF2_MAG_TYPE": 1, "EKF2_HEAD_NOISE": 0.05,
        # fly without GPS, RC or a ground station's manual control; offboard loss → land
        "COM_ARM_WO_GPS": 1, "COM_RC_IN_MODE": 4, "NAV_RCL_ACT": 0, "NAV_DLL_ACT": 0, "COM_RCL_EXCEPT": 4,
        "COM_OF_LOSS_T": 1.0, "COM_OBL_RC_ACT": 4, "COM_DISARM_PRFLT": 60.0,
        "CBRK_SUPPLY_CHK": 894281,
        # a stiffer position loop than PX4's defaults (0.95, 1.8, 0.4): SIH's IMU noise shakes the vehicle by
        # about 10 cm even on perfect positions, and these gains hold it tighter (hw_docs/sitl.md §6 measures both)
        "MPC_XY_P": 1.5, "MPC_XY_VEL_P_ACC": 2.6, "MPC_XY_VEL_I_ACC": 0.8,
    }


class Px4Process:
    """One PX4 SITL (SIH quadrotor) run from ``build_dir`` (the directory holding ``bin/px4`` and ``etc``).

    Args:
        build_dir: e.g. ``PX4-Autopilot/build/px4_sitl_sih``.
        params: parameter name → value, set at start-up (``PX4_PARAM_<name>``).
        log_path: where PX4's console output goes (default: inside its working directory).
    """

    def __init__(self, build_dir: str, params: dict, *, log_path: str | None = None, instance: int = 0):
        exe = os.path.join(build_dir, "bin", "px4")
        if not os.path.isfile(exe) or not os.access(exe, os.X_OK):
            raise Px4Error(f"--px4: no PX4 build at {build_dir!r} (bin/px4 not found; hw_docs/sitl.md §1 builds one)")
        self.build_dir = os.path.abspath(build_dir)
        self.exe = os.path.abspath(exe)
        self.params = dict(params)
        px4_urls(instance)  # validates it
        self.instance = instance
        self.workdir = tempfile.mkdtemp(prefix="mifly-px4-")
        self.log_path = log_path or os.path.join(self.workdir, "px4.log")
        self._proc: subprocess.Popen | None = None
        self._log = None

    def start(self) -> None:
        env = dict(os.environ, PX4_SIM_MODEL="sihsim_quadx", PX4_SIMULATOR="sihsim")
        for k, v in self.params.items():
            env[f"PX4_PARAM_{k}"] = str(v)
        self._log = open(self.log_path, "w")
        # px4 [-d] [-w working_dir] [rootfs directory]: the rootfs (etc/) comes from the build, state goes to workdir
        self._proc = subprocess.Popen([self.exe, "-d", "-i", str(self.instance), "-w", self.workdir,
                                       os.path.join(self.build_dir, "etc")],
                                      cwd=self.workdir, env=env, stdin=subprocess.DEVNULL, stdout=self._log,
                                      stderr=subprocess.STDOUT, start_new_session=True)

    def alive(self) -> bool:
        return self._proc is not None and self._proc.poll() is None

    def log_tail(self, n: int = 20) -> str:
        try:
            with open(self.log_path, errors="replace") as fh:
                return "".join(fh.readlines()[-n:])
        except OSError:
            return ""

    def stop(self, timeout_s: float = 10.0) -> None:
        if self._proc is not None and self._proc.poll() is None:
            try:
                os.killpg(self._proc.pid, signal.SIGTERM)
                self._proc.wait(timeout_s)
            except (ProcessLookupError, subprocess.TimeoutExpired):
                try:
                    os.killpg(self._proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                self._proc.wait()
        if self._log is not None:
            self._log.close()
            self._log = None

    def discard(self) -> None:
        """Remove the working directory this process was given (its console log, parameters and flight logs);
        call after :meth:`stop`."""
        if self._proc is not None and self._proc.poll() is None:
            raise RuntimeError("discard() before stop(): the autopilot is still running")
        shutil.rmtree(self.workdir, ignore_errors=True)


class Px4Links(AutopilotLinks):
    """The ground-station and truth links to one PX4 SITL (module docstring; the log, waits and commands:
    :class:`mifly.field.sitl.links.AutopilotLinks`). Messages are kept as
    ``(t_host_s, message)`` lists by type (``log``); ``on_truth(msg, t_host_s)`` is called for every
    HIL_STATE_QUATERNION from the reader thread. ``clock``: the host monotonic clock."""

    KEEP = ("HEARTBEAT", "ESTIMATOR_STATUS", "LOCAL_POSITION_NED", "ODOMETRY", "STATUSTEXT", "COMMAND_ACK",
            "PARAM_VALUE", "EXTENDED_SYS_STATE", "ATTITUDE_QUATERNION")
    Error = Px4Error
    who = "PX4"

    def __init__(self, *, gcs_url: str = GCS_URL, truth_url: str = TRUTH_URL, on_truth=None, clock=time.monotonic):
        from pymavlink import mavutil

        super().__init__(clock)
        self.on_truth = on_truth
        self.gcs = mavutil.mavlink_connection(gcs_url, source_system=255, source_component=190, dialect="common")
        self.truth = mavutil.mavlink_connection(truth_url, source_system=255, source_component=191, dialect="common")
        self.truth_count = 0
        self.truth_bad = 0
        self._workers = [Worker(self._read_gcs, name="px4-gcs"), Worker(self._read_truth, name="px4-truth"),
                         Worker(self._heartbeats, name="px4-heartbeat")]

    # ---- threads ---------------------------------------------------------------------------------------------
    def start(self) -> None:
        for w in self._workers:
            w.start()

    def close(self) -> None:
        self._stop.set()
        for w in self._workers:
            w.stop(2.0)
        for c in (self.gcs, self.truth):
            try:
                c.close()
            except OSError:
                pass

    def _read_gcs(self) -> None:
        while not self._stop.is_set():
            try:
                m = self.gcs.recv_match(blocking=True, timeout=0.1)
            except (OSError, ValueError):
                continue
            if m is None:
                continue
            kind = m.get_type()
            if kind in self.log:
                if kind == "HEARTBEAT" and m.get_srcComponent() != 1:
                    continue
                self._keep(kind, self.clock(), m)

    def _read_truth(self) -> None:
        while not self._stop.is_set():
            try:
                m = self.truth.recv_match(type="HIL_STATE_QUATERNION", blocking=True, timeout=0.1)
            except (OSError, ValueError):
                continue
            if m is None:
                continue
            t = self.clock()
            self.truth_count += 1
            if self.on_truth is not None:
                try:
                    self.on_truth(m, t)
                except ValueError:
                    self.truth_bad += 1

    def _heartbeats(self) -> None:
        from pymavlink.dialects.v20 import common as mav

        while not self._stop.wait(0.5):
            for c in (self.gcs, self.truth):
                try:
                    self.send("heartbeat_send", mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0,
                              mav.MAV_STATE_ACTIVE, link=c)
                except OSError:
                    pass

    # ---- queries and commands: AutopilotLinks, and PX4's own -------------------------------------------------
    def mode(self) -> tuple | None:
        """PX4's ``(main mode, sub mode)`` from its latest HEARTBEAT's custom_mode."""
        hb = self.last("HEARTBEAT")
        if not hb:
            return None
        cm = int(hb[1].custom_mode)
        return (cm >> 16) & 0xFF, (cm >> 24) & 0xFF

    def set_message_interval(self, msg_id: int, rate_hz: float, *, link=None) -> None:
        """MAV_CMD_SET_MESSAGE_INTERVAL (511) on ``link`` (the ground-station link by default); ``rate_hz`` 0 stops
        the message."""
        self.command_long(511, float(msg_id), 1e6 / rate_hz if rate_hz > 0 else -1.0, link=link)

    def quiet_ground_station_link(self) -> None:
        """Stop the streams PX4 sends a ground station by default that the loop does not read (about 400 messages
        a second: attitude, global position, servo outputs, RC channels, targets …), so parsing them does not take
        the interpreter the pipeline shares."""
        for msg_id in QUIET_STREAMS:
            self.set_message_interval(msg_id, 0.0)

    def set_mode(self, name: str) -> int:
        main, sub = PX4_MODE[name]
        return self.command(176, 1.0, float(main), float(sub), what=f"the switch to {name}")

    def land(self) -> int:
        return self.command(21, 0.0, 0.0, 0.0, math.nan, math.nan, math.nan, math.nan, what="the landing")

    def send_setpoint(self, position_ned_m, velocity_ned_m_s, yaw_rad: float, acceleration_ned_m_s2=None) -> None:
        """SET_POSITION_TARGET_LOCAL_NED: position, velocity and (if given) acceleration feed-forward, and yaw (yaw
        rate ignored: type_mask 0b1000_0000_0000; without an acceleration also 0b0001_1100_0000)."""
        ms = int((self.clock() - self._boot_s) * 1e3) & 0xFFFFFFFF
        x, y, z = (float(v) for v in position_ned_m)
        vx, vy, vz = (float(v) for v in velocity_ned_m_s)
        mask = 0b100000000000 if acceleration_ned_m_s2 is not None else 0b100111000000
        ax, ay, az = (0.0, 0.0, 0.0) if acceleration_ned_m_s2 is None else (float(v) for v in acceleration_ned_m_s2)
        self.send("set_position_target_local_ned_send", ms, self.target[0], self.target[1], 1, mask,
                  x, y, z, vx, vy, vz, ax, ay, az, float(yaw_rad), 0.0)
