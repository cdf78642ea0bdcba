"""ArduCopter SITL for ``mifly sitl --autopilot ardupilot``: the process, its parameters, the ground-station link,
the simulator's true state, and what tells that EKF3 flies on our poses (hw_docs/sitl-ardupilot.md).

* :class:`ArduPilotProcess` starts ``arducopter`` (the SITL build of ArduCopter, its built-in ``quad`` model) in a
  fresh working directory (so no ``eeprom.bin`` of an earlier run applies), at a home given as latitude, longitude,
  altitude **and heading** (``--home LAT,LON,ALT,HDG``: the vehicle starts facing HDG, true), with every parameter
  of :func:`sitl_parameters` in a defaults file of its own passed after ArduPilot's ``copter.parm``
  (``--defaults copter.parm,mifly.parm``): defaults are loaded at boot, so ``VISO_TYPE`` needs no reboot.
  SITL waits, at every start, for a client on TCP 5760 (SERIAL0) before it runs; SERIAL1 is TCP 5762.
* :class:`ArduPilotLinks` is the ground-station link on TCP 5760: heartbeats, commands (mode, arm, takeoff, land),
  position setpoints, the origin, and what the loop and its report read (HEARTBEAT, EKF_STATUS_REPORT,
  LOCAL_POSITION_NED, ATTITUDE_QUATERNION, STATUSTEXT, …). The simulator's true state, SIM_STATE (#108), comes on
  the same link once asked for with MAV_CMD_SET_MESSAGE_INTERVAL (no stream group carries it); ``on_truth`` is
  called for each. ``mifly run`` takes TCP 5762 (``--mavlink tcp:127.0.0.1:5762``), the companion's port.

Message meanings, from ArduPilot's source (paths in its repository):

* **SIM_STATE** (``libraries/SITL/SITL.cpp`` ``SIM::sim_state_send``): ``q1..q4`` the true attitude quaternion
  (w, x, y, z; body FRD → NED), ``xgyro/ygyro/zgyro`` the true body rates (rad/s), ``vn/ve/vd`` the true NED
  velocity (m/s, float), ``lat_int/lon_int`` the position (degE7, int32: 1.11 cm north, 0.91 cm east at 35° S),
  ``alt`` (m, AMSL). ArduPilot fills the float ``lat``/``lon`` fields with degE7 values, not degrees as the MAVLink
  spec says (float32: 3.5 m steps at −35°): :func:`truth_sample_from` uses ``lat_int/lon_int``. The simulator's own
  location is a degE7 integer and its altitude whole centimetres (``libraries/SITL/SIM_Aircraft.cpp``
  ``update_position``), so the truth is quantized to about 1 cm before it is sent: the loop's
  :class:`mifly.field.sitl.truth.TruthSmoother` smooths it as for PX4. The message carries no time: a sample is
  stamped with its arrival on the host minus ``latency_s``. SIMSTATE (#164, ardupilotmega, in the EXTRA1 stream
  group) has Euler angles and degE7 position only — no velocity, no altitude — and is not used.
* **Projection.** The simulator turns its NED position into latitude/longitude with ArduPilot's flat-earth
  ``Location::offset`` (``libraries/AP_Common/Location.cpp``): north = Δlat·``LATLON_TO_M``, east =
  Δlon·``LATLON_TO_M``·cos(mean latitude), ``LATLON_TO_M`` = 1e-7·π/180·6 378 100 m (``RADIUS_OF_EARTH`` of
  ``libraries/AP_Math/definitions.h``). :func:`local_ned_from_latlon` inverts exactly that (not PX4's azimuthal
  projection on a 6371 km sphere, :func:`mifly.field.sitl.truth.local_ned_from_geodetic`: 0.11 % larger scale).
* **EKF_STATUS_REPORT** (#193, ``libraries/AP_NavEKF3/AP_NavEKF3_Outputs.cpp`` ``send_status_report``): ``flags``
  use the EKF_STATUS_FLAGS bits, the same values as ESTIMATOR_STATUS's (8 horizontal position relative, 16
  absolute, 32 vertical position, 1024 uninitialized); ``velocity_variance``, ``pos_horiz_variance``,
  ``pos_vert_variance``, ``compass_variance`` are the **square roots of EKF3's innovation test ratios** (< 1 passes
  the gate), not variances. ArduPilot sends no ESTIMATOR_STATUS. With GPS off, the vertical flag alone does not
  prove our poses are used (the barometer can give it); the STATUSTEXT "EKF3 IMU0 is using external nav data"
  (``AP_NavEKF3_Control.cpp``) and the horizontal flag do: :func:`fused`.
* **GUIDED** (``ArduCopter/mode_guided.cpp``, ``takeoff.cpp``): a landed, armed copter ignores position targets
  until MAV_CMD_NAV_TAKEOFF (param7 = metres above home) starts a take-off; the take-off needs a home, which needs
  an EKF origin — without GPS, SET_GPS_GLOBAL_ORIGIN (:func:`set_origin`); ArduCopter then sets home itself.
  SET_POSITION_TARGET_LOCAL_NED in MAV_FRAME_LOCAL_NED is relative to the EKF origin, whose local frame is the
  frame of the external-navigation positions (``CorrectExtNavForSensorOffset``), i.e. our anchor frame turned to
  NED. Copter modes (``custom_mode`` of HEARTBEAT): :data:`COPTER_MODE`.

What was seen on a running SITL, and what is so far from the source only, is kept apart in
hw_docs/sitl-ardupilot.md.
"""
from __future__ import annotations

import contextlib
import io
import math
import os
import shutil
import signal
import subprocess
import tempfile
import time

import numpy as np

from mifly.core.validate import as_finite_array, check_range
from mifly.field.sitl.links import AutopilotError, AutopilotLinks
from mifly.field.sitl.truth import TruthSample
from mifly.field.worker import Worker

__all__ = ["ArduPilotProcess", "ArduPilotLinks", "ArduPilotError", "ardupilot_parameters", "sitl_parameters",
           "write_parameter_file", "instance_urls", "truth_sample_from", "local_ned_from_latlon", "latlon_from_local_ned", "fused",
           "estimator_ratios", "home_of", "set_origin", "takeoff", "takeoff_complete", "landed_state", "attitude", "request_streams", "COPTER_MODE",
           "MODE_ALIASES", "GCS_URL", "COMPANION_URL", "LATLON_TO_M", "EKF_POS_HORIZ_REL", "EKF_POS_HORIZ_ABS",
           "EKF_POS_VERT_ABS", "EKF_UNINITIALIZED", "EXTNAV_TEXT", "STREAM_RATES_HZ", "DEFAULT_HOME"]

#: The ground-station link (SITL's SERIAL0, which it waits for at start) and the companion link for ``mifly run``.
GCS_URL = "tcp:127.0.0.1:5760"
COMPANION_URL = "tcp:127.0.0.1:5762"
#: ArduPilot's SITL test site (CMAC, Canberra), facing 30° true — latitude, longitude (deg), altitude (m), heading.
DEFAULT_HOME = (-35.363261, 149.165230, 584.0, 30.0)

#: ArduCopter's flight modes (HEARTBEAT custom_mode; ArduCopter/mode.h).
COPTER_MODE = {"stabilize": 0, "acro": 1, "althold": 2, "auto": 3, "guided": 4, "loiter": 5, "rtl": 6,
               "land": 9, "poshold": 16, "brake": 17}
#: The loop's PX4 mode names → ArduCopter's.
MODE_ALIASES = {"offboard": "guided", "auto_land": "land", "auto_loiter": "loiter", "posctl": "poshold",
                "altctl": "althold", "manual": "stabilize"}

#: 1e-7 degree of latitude in metres on ArduPilot's RADIUS_OF_EARTH (6 378 100 m): its LATLON_TO_M.
LATLON_TO_M = 1e-7 * math.pi / 180.0 * 6378100.0

# EKF_STATUS_FLAGS (EKF_STATUS_REPORT.flags)
EKF_ATTITUDE = 1
EKF_POS_HORIZ_REL = 8
EKF_POS_HORIZ_ABS = 16
EKF_POS_VERT_ABS = 32
EKF_CONST_POS_MODE = 128
EKF_UNINITIALIZED = 1024
#: What EKF3 says when it starts fusing external navigation (one per IMU core: "EKF3 IMU0 …", "EKF3 IMU1 …").
EXTNAV_TEXT = "is using external nav data"

# message ids
SIM_STATE = 108
EKF_STATUS_REPORT = 193
ATTITUDE_QUATERNION = 31
LOCAL_POSITION_NED = 32
HOME_POSITION = 242
EXTENDED_SYS_STATE = 245
#: EXTENDED_SYS_STATE.landed_state values (MAV_LANDED_STATE).
LANDED_ON_GROUND, LANDED_IN_AIR, LANDED_TAKEOFF, LANDED_LANDING = 1, 2, 3, 4
#: What :func:`request_streams` asks for on the ground-station link (message id → Hz), besides SIM_STATE.
STREAM_RATES_HZ = {EKF_STATUS_REPORT: 10.0, LOCAL_POSITION_NED: 30.0, ATTITUDE_QUATERNION: 30.0, HOME_POSITION: 1.0,
                   EXTENDED_SYS_STATE: 5.0}


class ArduPilotError(AutopilotError):
    """ArduPilot SITL could not be started, did not answer, or refused a command; the message says which."""


# ---- parameters ---------------------------------------------------------------------------------------------------
def ardupilot_parameters(*, pos_noise_m: float = 0.01, delay_ms: float = 0.0, sensor_offset_m=(0.0, 0.0, 0.0),
                         arming_check: int = 1) -> dict:
    """EKF3 on our VISION_POSITION_ESTIMATE alone, GPS off (hw_docs/sitl-ardupilot.md §2; the same on a vehicle).

    Args:
        pos_noise_m: VISO_POS_M_NSE, the floor EKF3 puts under the position noise we send, m.
        delay_ms: VISO_DELAY_MS (``time_usec`` is the fix instant, so 0 in SITL).
        sensor_offset_m: VISO_POS_X/Y/Z, the pose's reference point in the body frame, m.
        arming_check: ARMING_CHECK (1 = all checks).
    """
    check_range(pos_noise_m, "pos_noise_m", 0.0, 10.0)
    check_range(delay_ms, "delay_ms", 0.0, 250.0)
    off = as_finite_array(sensor_offset_m, "sensor_offset_m", shape=(3,))
    return {
        "VISO_TYPE": 1, "VISO_POS_M_NSE": float(pos_noise_m), "VISO_DELAY_MS": int(round(delay_ms)),
        "VISO_POS_X": float(off[0]), "VISO_POS_Y": float(off[1]), "VISO_POS_Z": float(off[2]),
        "EK3_SRC1_POSXY": 6, "EK3_SRC1_POSZ": 6, "EK3_SRC1_VELXY": 0, "EK3_SRC1_VELZ": 0, "EK3_SRC1_YAW": 1,
        "GPS1_TYPE": 0, "ARMING_CHECK": int(arming_check),
    }


def sitl_parameters(**kwargs) -> dict:
    """What ``mifly sitl --autopilot ardupilot`` sets: :func:`ardupilot_parameters` (its keyword arguments) plus
    the simulator's own: no simulated GPS at all (SIM_GPS1_ENABLE 0 where the build has it is not needed:
    GPS1_TYPE 0 already leaves the driver out) and no ground-station failsafe."""
    p = ardupilot_parameters(**kwargs)
    p.update({"FS_GCS_ENABLE": 0})
    return p


def write_parameter_file(params: dict, path: str) -> str:
    """Write ``params`` as an ArduPilot defaults file (``NAME VALUE`` per line) at ``path``; returns ``path``."""
    lines = []
    for name, value in params.items():
        if not isinstance(name, str) or not name or len(name) > 16 or not name.replace("_", "").isalnum():
            raise ValueError(f"not an ArduPilot parameter name: {name!r}")
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ValueError(f"parameter {name} must be a finite number, got {value!r}")
        lines.append(f"{name} {int(value) if isinstance(value, int) else repr(float(value))}")
    with open(path, "w") as fh:
        fh.write("\n".join(lines) + "\n")
    return path


# ---- the truth ----------------------------------------------------------------------------------------------------
def _longitude_scale(lat_e7) -> np.ndarray:
    """ArduPilot's ``Location::longitude_scale``: cos(latitude), at least 0.01."""
    return np.maximum(np.cos(np.radians(np.asarray(lat_e7, dtype=float) * 1e-7)), 0.01)


def _diff_longitude_e7(lon1_e7, lon2_e7) -> np.ndarray:
    """``lon1 − lon2`` in degE7, wrapped into ±180° (ArduPilot's ``Location::diff_longitude``)."""
    d = np.asarray(lon1_e7, dtype=float) - np.asarray(lon2_e7, dtype=float)
    return (d + 1.8e9) % 3.6e9 - 1.8e9


def local_ned_from_latlon(lat_deg, lon_deg, alt_m, ref_lat_deg: float, ref_lon_deg: float,
                          ref_alt_m: float) -> np.ndarray:
    """ArduPilot's flat-earth local NED of ``(lat, lon, alt)`` about ``(ref_lat, ref_lon, ref_alt)``
    (``Location::get_distance_NED_double``: the module docstring). Any shape in, ``shape + (3,)`` out, m."""
    lat = as_finite_array(lat_deg, "lat_deg")
    lon = as_finite_array(lon_deg, "lon_deg")
    alt = as_finite_array(alt_m, "alt_m")
    check_range(ref_lat_deg, "ref_lat_deg", -90.0, 90.0)
    check_range(ref_lon_deg, "ref_lon_deg", -180.0, 180.0)
    if np.any(np.abs(lat) > 90.0):
        raise ValueError("lat_deg must be within ±90°")
    lat_e7, lon_e7 = lat * 1e7, lon * 1e7
    ref_lat_e7, ref_lon_e7 = ref_lat_deg * 1e7, ref_lon_deg * 1e7
    north = (lat_e7 - ref_lat_e7) * LATLON_TO_M
    east = _diff_longitude_e7(lon_e7, ref_lon_e7) * LATLON_TO_M * _longitude_scale(0.5 * (lat_e7 + ref_lat_e7))
    return np.stack(np.broadcast_arrays(north, east, float(ref_alt_m) - alt), axis=-1)


def latlon_from_local_ned(ned_m, ref_lat_deg: float, ref_lon_deg: float, ref_alt_m: float) -> np.ndarray:
    """Inverse of :func:`local_ned_from_latlon` (to rounding; the mean-latitude scale is solved exactly):
    ``(..., 3)`` NED → ``(..., 3)`` ``(lat_deg, lon_deg, alt_m)``."""
    p = as_finite_array(ned_m, "ned_m", shape=(..., 3))
    lat_e7 = ref_lat_deg * 1e7 + p[..., 0] / LATLON_TO_M
    lon_e7 = ref_lon_deg * 1e7 + p[..., 1] / (LATLON_TO_M * _longitude_scale(0.5 * (lat_e7 + ref_lat_deg * 1e7)))
    lon = (lon_e7 * 1e-7 + 180.0) % 360.0 - 180.0
    return np.stack([lat_e7 * 1e-7, lon, float(ref_alt_m) - p[..., 2]], axis=-1)


def _latlon_of(msg) -> tuple:
    """SIM_STATE's position in degrees: ``lat_int/lon_int`` (degE7), else the float fields, which ArduPilot fills
    with degE7 values too (degrees where a sender follows the spec: |lat| ≤ 90)."""
    lat_i, lon_i = int(getattr(msg, "lat_int", 0) or 0), int(getattr(msg, "lon_int", 0) or 0)
    if lat_i != 0 or lon_i != 0:
        return lat_i * 1e-7, lon_i * 1e-7
    lat, lon = float(msg.lat), float(msg.lon)
    if not (math.isfinite(lat) and math.isfinite(lon)):
        raise ValueError("lat/lon must be finite")
    if abs(lat) > 90.0 or abs(lon) > 180.0:
        return lat * 1e-7, lon * 1e-7
    return lat, lon


def truth_sample_from(msg, t_host_s: float, home: tuple, *, latency_s: float = 0.003) -> TruthSample:
    """A :class:`mifly.field.sitl.truth.TruthSample` from ArduPilot SITL's SIM_STATE (pymavlink message or anything
    with its fields), its position in ArduPilot's local NED about ``home``.

    Args:
        msg: SIM_STATE (``q1..q4``, ``xgyro/ygyro/zgyro``, ``lat_int/lon_int`` or ``lat/lon``, ``alt``,
            ``vn/ve/vd``).
        t_host_s: host monotonic time it arrived, s.
        home: ``(lat_deg, lon_deg, alt_m)`` of the reference (:func:`home_of`).
        latency_s: subtracted from the arrival to stamp the state, s (the message has no time of its own).
    Raises:
        ValueError: not a SIM_STATE, a non-unit or non-finite quaternion, values out of range (naming the field).
    """
    check_range(latency_s, "latency_s", 0.0, 1.0)
    kind = msg.get_type() if hasattr(msg, "get_type") else "SIM_STATE"
    if kind != "SIM_STATE":
        raise ValueError(f"the truth is SIM_STATE (#108), got {kind}")
    q = as_finite_array([msg.q1, msg.q2, msg.q3, msg.q4], "q1..q4", shape=(4,))
    n = float(np.linalg.norm(q))
    if abs(n - 1.0) > 1e-2:
        raise ValueError(f"q1..q4 must be a unit quaternion, got |q| = {n:.4f}")
    if q[0] < 0:
        q = -q
    rates = as_finite_array([msg.xgyro, msg.ygyro, msg.zgyro], "xgyro/ygyro/zgyro", shape=(3,))
    lat, lon = _latlon_of(msg)
    check_range(lat, "lat", -90.0, 90.0)
    check_range(lon, "lon", -180.0, 180.0)
    alt = float(msg.alt)
    if not math.isfinite(alt):
        raise ValueError("alt must be finite")
    pos = local_ned_from_latlon(lat, lon, alt, *home)
    vel = as_finite_array([msg.vn, msg.ve, msg.vd], "vn/ve/vd", shape=(3,))
    return TruthSample(float(t_host_s) - latency_s, pos, vel, q / n, rates)


def instance_urls(instance: int = 0) -> tuple:
    """``(gcs_url, companion_url)`` of SITL instance ``instance`` (TCP 5760 and 5762, plus 10 per instance)."""
    base = 5760 + 10 * int(instance)
    return f"tcp:127.0.0.1:{base}", f"tcp:127.0.0.1:{base + 2}"


# ---- the process --------------------------------------------------------------------------------------------------
def _find_upwards(start: str, rel: str) -> str | None:
    d = os.path.abspath(start)
    for _ in range(6):
        p = os.path.join(d, rel)
        if os.path.isfile(p):
            return p
        d = os.path.dirname(d)
    return None


class ArduPilotProcess:
    """One ArduCopter SITL run (module docstring).

    Args:
        build_dir_or_binary: the ``arducopter`` binary, a ``build/sitl`` directory (``bin/arducopter`` in it) or an
            ArduPilot source tree (``build/sitl/bin/arducopter`` in it).
        params: parameter name → value, written to a defaults file loaded after ArduPilot's ``copter.parm``.
        home: ``(lat_deg, lon_deg, alt_m, heading_deg)``: where the vehicle starts and the true heading it faces.
        defaults: ArduPilot's copter defaults (default: ``Tools/autotest/default_params/copter.parm`` found above
            the binary); "" for none.
        model: the SITL frame (``quad``).
        log_path: where its console output goes (default: inside its working directory).
        instance: SITL's ``-I``: every port moves by ``10 × instance`` (``gcs_url``, ``companion_url``), so
            several can run on one machine (``libraries/AP_HAL_SITL/SITL_cmdline.cpp``).
    """

    def __init__(self, build_dir_or_binary: str, params: dict, home: tuple = DEFAULT_HOME, *,
                 defaults: str | None = None, model: str = "quad", log_path: str | None = None,
                 instance: int = 0):
        p = os.path.abspath(build_dir_or_binary)
        candidates = [p] if os.path.isfile(p) else [os.path.join(p, "bin", "arducopter"),
                                                      os.path.join(p, "build", "sitl", "bin", "arducopter")]
        exe = next((c for c in candidates if os.path.isfile(c) and os.access(c, os.X_OK)), None)
        if exe is None:
            raise ArduPilotError(f"no ArduCopter SITL build at {build_dir_or_binary!r} (bin/arducopter not found; "
                                 "hw_docs/sitl-ardupilot.md §1 builds one)")
        h = as_finite_array(home, "home", shape=(4,))
        check_range(h[0], "home latitude", -90.0, 90.0)
        check_range(h[1], "home longitude", -180.0, 180.0)
        check_range(h[2], "home altitude", -500.0, 9000.0)
        check_range(h[3], "home heading", -360.0, 360.0)
        self.exe = exe
        self.build_dir = os.path.dirname(os.path.dirname(exe))
        self.home = tuple(float(v) for v in h)
        self.params = dict(params)
        if defaults is None:
            defaults = _find_upwards(os.path.dirname(exe), os.path.join("Tools", "autotest", "default_params",
                                                                        "copter.parm")) or ""
        self.defaults = defaults
        self.model = model
        if isinstance(instance, bool) or not isinstance(instance, int) or not 0 <= instance <= 99:
            raise ValueError(f"instance must be an integer 0–99, got {instance!r}")
        self.instance = instance
        self.gcs_url, self.companion_url = instance_urls(instance)
        self.workdir = tempfile.mkdtemp(prefix="mifly-ardupilot-")
        self.param_file = write_parameter_file(self.params, os.path.join(self.workdir, "mifly.parm"))
        self.log_path = log_path or os.path.join(self.workdir, "arducopter.log")
        self._proc: subprocess.Popen | None = None
        self._log = None

    def command_line(self) -> list:
        files = ",".join(f for f in (self.defaults, self.param_file) if f)
        lat, lon, alt, hdg = self.home
        return [self.exe, "--model", self.model, "--speedup", "1", "-I", str(self.instance), "--defaults", files,
                "--home", f"{lat:.7f},{lon:.7f},{alt:g},{hdg:g}"]

    def start(self) -> None:
        self._log = open(self.log_path, "w")
        # its own session: it outlives nothing of ours, and stop() ends the whole group
        self._proc = subprocess.Popen(self.command_line(), cwd=self.workdir, stdin=subprocess.DEVNULL,
                                      stdout=self._log, stderr=subprocess.STDOUT, start_new_session=True)

    @property
    def pid(self) -> int | None:
        return None if self._proc is None else self._proc.pid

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


# ---- the links ----------------------------------------------------------------------------------------------------
def _connect(url: str, timeout_s: float, source_component: int):
    """A pymavlink connection to ``url``, retried until ``timeout_s`` (SITL listens a moment after it starts)."""
    from pymavlink import mavutil

    end = time.monotonic() + timeout_s
    last = None
    while True:
        try:
            with contextlib.redirect_stdout(io.StringIO()):  # pymavlink prints its TCP retries
                return mavutil.mavlink_connection(url, source_system=255, source_component=source_component,
                                                  dialect="ardupilotmega", retries=1)
        except (OSError, ValueError) as exc:
            last = exc
        if time.monotonic() >= end:
            raise ArduPilotError(f"ArduPilot SITL did not accept a connection on {url} within {timeout_s:g} s: {last}")
        time.sleep(0.5)


class ArduPilotLinks(AutopilotLinks):
    """The ground-station link to one ArduCopter SITL, which also carries the truth (module docstring). Messages
    are kept as ``(t_host_s, message)`` lists by type; ``on_truth(msg, t_host_s)`` is called for every SIM_STATE
    from the reader thread (a ValueError it raises counts in ``truth_bad``). ``truth`` is the same connection as
    ``gcs`` (the loop asks for the truth's rate ``link=links.truth``)."""

    KEEP = ("HEARTBEAT", "EKF_STATUS_REPORT", "LOCAL_POSITION_NED", "ATTITUDE_QUATERNION", "STATUSTEXT",
            "COMMAND_ACK", "PARAM_VALUE", "GPS_GLOBAL_ORIGIN", "HOME_POSITION", "EXTENDED_SYS_STATE",
            "ESTIMATOR_STATUS", "ODOMETRY")
    Error = ArduPilotError
    who = "ArduPilot"

    def __init__(self, *, gcs_url: str = GCS_URL, on_truth=None, clock=time.monotonic, connect_timeout_s: float = 60.0,
                 truth_url: str | None = None):
        if truth_url not in (None, gcs_url):
            raise ValueError("ArduPilot SITL sends its truth (SIM_STATE) on the ground-station link: no truth_url")
        super().__init__(clock)
        self.on_truth = on_truth
        self.gcs = _connect(gcs_url, connect_timeout_s, 190)
        self.truth = self.gcs
        self.truth_count = 0
        self.truth_bad = 0
        self.truth_first = None  # (t_host_s, SIM_STATE)
        self.truth_last = None
        self._workers = [Worker(self._read, name="ardupilot-gcs"), Worker(self._heartbeats, name="ardupilot-hb")]

    # ---- threads ---------------------------------------------------------------------------------------------
    def start(self) -> None:
        for w in self._workers:
            w.start()

    def close(self) -> None:
        self._stop.set()
        for w in self._workers:
            w.stop(2.0)
        try:
            self.gcs.close()
        except OSError:
            pass

    def _read(self) -> None:
        while not self._stop.is_set():
            try:
                m = self.gcs.recv_match(blocking=True, timeout=0.1)
            except (OSError, ValueError):
                if self._stop.wait(0.05):
                    return
                continue
            if m is None:
                continue
            kind = m.get_type()
            t = self.clock()
            if kind == "SIM_STATE":
                self.truth_count += 1
                with self._lock:
                    if self.truth_first is None:
                        self.truth_first = (t, m)
                    self.truth_last = (t, m)
                if self.on_truth is not None:
                    try:
                        self.on_truth(m, t)
                    except ValueError:
                        self.truth_bad += 1
                continue
            if kind in self.log:
                if kind == "HEARTBEAT" and (m.get_srcComponent() != 1 or m.type == 6):  # the autopilot's only
                    continue
                self._keep(kind, t, m)

    def _heartbeats(self) -> None:
        from pymavlink.dialects.v20 import ardupilotmega as mav

        while not self._stop.wait(0.5):
            try:
                self.send("heartbeat_send", mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, mav.MAV_STATE_ACTIVE)
            except OSError:
                pass

    # ---- queries and commands: AutopilotLinks, and ArduCopter's own ------------------------------------------
    def mode(self) -> int | None:
        """ArduCopter's mode number (:data:`COPTER_MODE`) from its latest HEARTBEAT."""
        hb = self.last("HEARTBEAT")
        return None if not hb else int(hb[1].custom_mode)

    def mode_name(self) -> str | None:
        m = self.mode()
        return next((k for k, v in COPTER_MODE.items() if v == m), None if m is None else str(m))

    def set_message_interval(self, msg_id: int, rate_hz: float, *, link=None) -> None:
        """MAV_CMD_SET_MESSAGE_INTERVAL (511). ArduPilot keeps whole milliseconds and serves the interval from
        its GCS loop (``GCS_MAVLINK::set_ap_message_interval``)."""
        self.command_long(511, float(msg_id), 1e6 / rate_hz)

    def set_mode(self, name: str) -> int:
        """MAV_CMD_DO_SET_MODE with ArduCopter's mode ``name`` (:data:`COPTER_MODE`, or the loop's PX4 names:
        "offboard" = GUIDED, "auto_land" = LAND, :data:`MODE_ALIASES`)."""
        key = MODE_ALIASES.get(name, name)
        if key not in COPTER_MODE:
            raise ValueError(f"unknown mode {name!r}; one of {', '.join(list(COPTER_MODE) + list(MODE_ALIASES))}")
        return self.command(176, 1.0, float(COPTER_MODE[key]), what=f"the switch to {key.upper()}")

    def land(self) -> int:
        """LAND mode (ArduCopter lands where it is and disarms on the ground)."""
        return self.set_mode("land")

    def send_setpoint(self, position_ned_m, velocity_ned_m_s, yaw_rad: float) -> None:
        """SET_POSITION_TARGET_LOCAL_NED in MAV_FRAME_LOCAL_NED (about the EKF origin): position, velocity
        feed-forward and yaw (acceleration and yaw rate ignored: type_mask 0b1001_1100_0000)."""
        ms = int((self.clock() - self._boot_s) * 1e3) & 0xFFFFFFFF
        x, y, z = (float(v) for v in position_ned_m)
        vx, vy, vz = (float(v) for v in velocity_ned_m_s)
        self.send("set_position_target_local_ned_send", ms, self.target[0], self.target[1], 1, 0b100111000000,
                  x, y, z, vx, vy, vz, 0.0, 0.0, 0.0, float(yaw_rad), 0.0)


# ---- ArduPilot-specific steps -------------------------------------------------------------------------------------
def request_streams(links: ArduPilotLinks, truth_rate_hz: float = 200.0, rates: dict | None = None) -> None:
    """Ask for SIM_STATE at ``truth_rate_hz`` and :data:`STREAM_RATES_HZ` (or ``rates``) on the link."""
    links.set_message_interval(SIM_STATE, truth_rate_hz)
    for msg_id, hz in (rates or STREAM_RATES_HZ).items():
        links.set_message_interval(msg_id, hz)


def home_of(links: ArduPilotLinks, timeout_s: float = 20.0) -> tuple:
    """The projection's reference: ``(lat_deg, lon_deg, alt_m)`` of the first SIM_STATE the link received (where
    the vehicle stood when the truth began: SITL's ``--home``, on the ground)."""
    links.wait_for(lambda: links.truth_first is not None, timeout_s, "the ground truth (SIM_STATE)")
    _, m = links.truth_first
    lat, lon = _latlon_of(m)
    return lat, lon, float(m.alt)


def fused(links: ArduPilotLinks) -> bool:
    """EKF3 uses our poses for horizontal and vertical position: it said "EKF3 IMU… is using external nav data"
    and its latest EKF_STATUS_REPORT has horizontal (relative or absolute) and vertical position, initialized."""
    if not any(EXTNAV_TEXT in t for t in links.statustexts()):
        return False
    es = links.last("EKF_STATUS_REPORT")
    if es is None:
        return False
    f = int(es[1].flags)
    return bool(f & (EKF_POS_HORIZ_REL | EKF_POS_HORIZ_ABS)) and bool(f & EKF_POS_VERT_ABS) and not f & EKF_UNINITIALIZED


def estimator_ratios(links: ArduPilotLinks) -> dict | None:
    """EKF3's innovation test ratios from the latest EKF_STATUS_REPORT (its ``*_variance`` fields are their square
    roots; < 1 passes the gate): ``velocity``, ``horizontal``, ``vertical``, ``compass``; None before the first."""
    es = links.last("EKF_STATUS_REPORT")
    if es is None:
        return None
    m = es[1]
    return {"velocity": float(m.velocity_variance), "horizontal": float(m.pos_horiz_variance),
            "vertical": float(m.pos_vert_variance), "compass": float(m.compass_variance)}


def attitude(links: ArduPilotLinks):
    """ArduPilot's attitude estimate ``[w, x, y, z]`` (ATTITUDE_QUATERNION), or None before the first."""
    a = links.last("ATTITUDE_QUATERNION")
    return None if a is None else [float(a[1].q1), float(a[1].q2), float(a[1].q3), float(a[1].q4)]


def set_origin(links: ArduPilotLinks, lat_deg: float, lon_deg: float, alt_m: float, timeout_s: float = 10.0) -> None:
    """SET_GPS_GLOBAL_ORIGIN (#48) once a second until ArduPilot reports it in GPS_GLOBAL_ORIGIN (#49). Without
    GPS this is what gives EKF3 an origin, ArduCopter a home (it takes its position then) and a take-off a height
    reference."""
    check_range(lat_deg, "lat_deg", -90.0, 90.0)
    check_range(lon_deg, "lon_deg", -180.0, 180.0)
    end = links.clock() + timeout_s
    while True:
        links.send("set_gps_global_origin_send", links.target[0], int(round(lat_deg * 1e7)),
                   int(round(lon_deg * 1e7)), int(round(alt_m * 1e3)), int(time.time() * 1e6))
        try:
            links.wait_for(lambda: links.last("GPS_GLOBAL_ORIGIN") is not None, min(1.0, max(0.05, end - links.clock())),
                           "the origin reported back (GPS_GLOBAL_ORIGIN)")
            return
        except ArduPilotError:
            if links.clock() >= end:
                raise ArduPilotError(f"ArduPilot did not report the origin back within {timeout_s:g} s") from None


def takeoff(links: ArduPilotLinks, altitude_m: float) -> int:
    """MAV_CMD_NAV_TAKEOFF (22) in GUIDED, armed, on the ground: climb to ``altitude_m`` above home (param7).
    ArduCopter ignores position targets while landed, and a position target received during the take-off ends it
    (``ModeGuided::set_destination`` leaves the TakeOff sub-mode): so the sequence is arm → this → wait for
    :func:`takeoff_complete` → only then setpoints. Returns the MAV_RESULT (0 = accepted; refused without a home,
    i.e. without an origin, or when not armed and landed)."""
    check_range(altitude_m, "altitude_m", 0.1, 100.0)
    return links.command(22, 0.0, 0.0, 0.0, math.nan, math.nan, math.nan, float(altitude_m), what="the take-off")


def landed_state(links: ArduPilotLinks) -> int | None:
    """MAV_LANDED_STATE of the latest EXTENDED_SYS_STATE (1 on the ground, 2 in the air, 3 taking off, 4 landing)."""
    m = links.last("EXTENDED_SYS_STATE")
    return None if m is None else int(m[1].landed_state)


def takeoff_complete(links: ArduPilotLinks) -> bool:
    """The take-off has ended: ArduCopter reports itself in the air (not taking off, not on the ground)."""
    return landed_state(links) == LANDED_IN_AIR
