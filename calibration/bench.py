"""The bench procedure (hw_docs/calibration.md) as data, and its simulation with a random realistic true calibration.

A bench session is a few *stations*: the drone on a pan/tilt tripod whose axes pass through the drone's reference
point, in front of a fixed anchor, on the anchor's normal axis, at a tape-measured distance. At each station the
technician holds the drone level and still for a few seconds, then sweeps it through pan, tilt and roll. One
station is one recording.

:func:`simulate_session` flies that procedure through the project's simulator (``mifly.sim``: frames from the
physics, the IMU from its model) with true errors drawn by :func:`draw_truth`, and returns in-memory recordings
(:class:`BenchRecording`) plus the truth, named as in ``mifly calibrate solve --json``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from calibration.data import body_enu_to_frd_ned
from mifly.core.calibration_record import Calibration, RadarCalibration
from mifly.core.frames import DEFAULT_MOUNTING, RADAR_NAMES, euler_to_matrix, matrix_to_quat, rot_y, rot_z
from mifly.sim import AnchorModulation, ImuModel, Scenario, Trajectory, simulate_flight
from mifly.core.validate import check_range

__all__ = ["Segment", "Station", "PROCEDURE", "BenchMotion", "TrueErrors", "draw_truth", "BenchRecording",
           "simulate_session", "simulate_station", "truth_parameters", "DRONE_LEVER_ARMS_M", "BENCH_FRAME_PERIOD_S",
           "TAPE_TOLERANCE_M", "AXIS_TOLERANCE_M", "FcClock", "session_fc_clock", "timesync_exchanges"]

#: The simulated drone's radar lever arms (measured on the airframe, known to the solve), m.
DRONE_LEVER_ARMS_M = {"H": (0.03, 0.04, 0.01), "V": (-0.03, 0.04, -0.01)}
#: Radar frame periods on the bench (slower than in flight: the sweeps are slow), s.
BENCH_FRAME_PERIOD_S = {"H": 0.050, "V": 0.053}
#: Tolerance of a tape reading (the procedure's "±1 cm"; the simulated error is uniform within it), m.
TAPE_TOLERANCE_M = 0.01
#: Tolerance of placing the drone's reference point on the anchor's normal axis (chalk line), m.
AXIS_TOLERANCE_M = 0.01


@dataclass(frozen=True)
class Segment:
    """Move (raised-cosine in time) to ``rpy_deg`` (roll, pitch, yaw relative to facing the anchor) in
    ``duration_s``; ``hold`` = stay still for ``duration_s`` instead."""

    duration_s: float
    rpy_deg: tuple = (0.0, 0.0, 0.0)
    label: str = ""


def _sweep(axis: int, amp_deg: float, half_period_s: float, label: str) -> list:
    a = [0.0, 0.0, 0.0]
    up, down = list(a), list(a)
    up[axis], down[axis] = amp_deg, -amp_deg
    return [Segment(half_period_s / 2, tuple(up), label), Segment(half_period_s, tuple(down), label),
            Segment(half_period_s / 2, (0.0, 0.0, 0.0), label)]


def _mixed(amp_deg: tuple, half_period_s: float, label: str) -> list:
    r, p, y = amp_deg
    return [Segment(half_period_s / 2, (r, p, y), label), Segment(half_period_s, (-r, -p, -y), label),
            Segment(half_period_s / 2, (r, -p, y), label), Segment(half_period_s, (-r, p, -y), label),
            Segment(half_period_s / 2, (0.0, 0.0, 0.0), label)]


@dataclass(frozen=True)
class Station:
    """One recording of the procedure: tripod at ``distance_m`` on the anchor's axis, then ``segments``."""

    name: str
    distance_m: float
    segments: tuple

    @property
    def duration_s(self) -> float:
        return float(sum(s.duration_s for s in self.segments))


_HOLD = Segment(4.0, (0.0, 0.0, 0.0), "hold level (tape reading)")

#: The documented procedure (hw_docs/calibration.md §3): three stations, the middle one with the full sweeps.
PROCEDURE = (
    Station("station-1-2.0m", 2.0, tuple([_HOLD] + _sweep(2, 30.0, 3.0, "pan ±30°") + _sweep(1, 20.0, 3.0, "tilt ±20°")
                                         + _sweep(0, 20.0, 3.0, "roll ±20°")
                                         + _mixed((15.0, 12.0, 20.0), 2.0, "mixed"))),
    Station("station-2-1.5m", 1.5, tuple([_HOLD] + _mixed((15.0, 12.0, 20.0), 2.0, "mixed"))),
    Station("station-3-2.6m", 2.6, tuple([_HOLD] + _mixed((15.0, 12.0, 20.0), 2.0, "mixed"))),
)


@dataclass(frozen=True, eq=False)
class BenchMotion(Trajectory):
    """A tripod motion: the reference point fixed at ``center_m``; Euler angles moving between keyframes with
    raised-cosine (smooth, zero-rate at each keyframe) interpolation. Before 0 / after the end: held."""

    knot_t_s: np.ndarray = field(default_factory=lambda: np.zeros(1))
    knot_rpy_rad: np.ndarray = field(default_factory=lambda: np.zeros((1, 3)))

    def _interp(self, t, derivative: bool):
        t = np.asarray(t, dtype=float)
        kt, kr = self.knot_t_s, self.knot_rpy_rad
        tc = np.clip(t, kt[0], kt[-1])
        i = np.clip(np.searchsorted(kt, tc, side="right") - 1, 0, len(kt) - 2)
        dt = kt[i + 1] - kt[i]
        u = (tc - kt[i]) / dt
        d = kr[i + 1] - kr[i]
        if derivative:
            inside = ((t >= kt[0]) & (t <= kt[-1]))[..., None]
            return np.where(inside, d * (0.5 * np.pi * np.sin(np.pi * u) / dt)[..., None], 0.0)
        return kr[i] + d * (0.5 * (1.0 - np.cos(np.pi * u)))[..., None]

    def position(self, t_s) -> np.ndarray:
        t = np.asarray(t_s, dtype=float)
        return np.broadcast_to(self.center_m, t.shape + (3,)).copy()

    def velocity(self, t_s) -> np.ndarray:
        return np.zeros(np.shape(t_s) + (3,))

    def rpy(self, t_s) -> np.ndarray:
        return self._interp(t_s, False)

    def rpy_rate(self, t_s) -> np.ndarray:
        """d(roll, pitch, yaw)/dt, rad/s."""
        return self._interp(t_s, True)


def station_motion(station: Station, center_m, aim_rpy_rad=(0.0, 0.0, 0.0)) -> BenchMotion:
    """The tripod motion of ``station`` with the drone's reference point at ``center_m`` (anchor frame) and the
    technician's aim error ``aim_rpy_rad`` added to every keyframe."""
    t = [0.0]
    rpy = [np.zeros(3)]
    for s in station.segments:
        t.append(t[-1] + s.duration_s)
        rpy.append(np.deg2rad(np.asarray(s.rpy_deg, dtype=float)))
    rpy = np.asarray(rpy) + np.asarray(aim_rpy_rad, dtype=float)
    return BenchMotion(duration_s=t[-1], center_m=np.asarray(center_m, dtype=float), knot_t_s=np.asarray(t),
                       knot_rpy_rad=rpy, name=station.name)


@dataclass(frozen=True)
class TrueErrors:
    """Ranges the true calibration is drawn from (``mifly calibrate simulate`` options)."""

    max_mounting_error_deg: float = 10.0
    max_range_bias_m: float = 0.3
    max_imu_time_offset_s: float = 0.004
    max_latency_s: float = 0.008
    rx_order_reversed: dict | None = None  # {"H": bool, "V": bool}; None = random
    heading_deg: float | None = None  # None = random in [0, 360)

    def __post_init__(self):
        check_range(self.max_mounting_error_deg, "max_mounting_error_deg", 0.0, 30.0)
        check_range(self.max_range_bias_m, "max_range_bias_m", 0.0, 1.0)
        # the residual comes from the FC's TIMESYNC turnaround: 2·|residual| must stay a realistic round trip
        check_range(self.max_imu_time_offset_s, "max_imu_time_offset_s", 0.0, 0.02)
        check_range(self.max_latency_s, "max_latency_s", 0.0, 0.05)
        if self.heading_deg is not None:
            check_range(self.heading_deg, "heading_deg", -360.0, 360.0)


def draw_truth(seed: int, errors: TrueErrors = TrueErrors()) -> Calibration:
    """A random realistic true calibration (times as frames.md §7: ``imu_time_offset_s`` = what remains of the
    attitude's time after the TIMESYNC mapping to the host clock, ``latency_s`` = frame stamp − acquisition
    mid-point). Phase offsets anywhere in ±π; RX order reversed on either
    radar at random (a 180° turn about the boresight); mounting errors up to ``max_mounting_error_deg`` per axis."""
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    rng = np.random.default_rng([int(seed), 0xB3C4])
    radars = {}
    for name in RADAR_NAMES:
        R0, _ = DEFAULT_MOUNTING[name]
        mis = euler_to_matrix(*np.deg2rad(rng.uniform(-1, 1, 3) * errors.max_mounting_error_deg))
        flip = bool(rng.integers(0, 2)) if errors.rx_order_reversed is None else bool(errors.rx_order_reversed[name])
        R = R0 @ mis @ (rot_y(np.pi) if flip else np.eye(3))
        radars[name] = RadarCalibration(
            rx_phase_offset_rad=float(rng.uniform(-np.pi, np.pi)),
            range_bias_m=float(rng.uniform(-1, 1) * errors.max_range_bias_m),
            R_body_from_radar=R, lever_arm_m=np.asarray(DRONE_LEVER_ARMS_M[name], dtype=float),
            latency_s=float(rng.uniform(0.0, errors.max_latency_s)))
    heading = float(rng.uniform(0.0, 360.0)) if errors.heading_deg is None else float(errors.heading_deg) % 360.0
    return Calibration(radars=radars, imu_time_offset_s=float(rng.uniform(-1, 1) * errors.max_imu_time_offset_s),
                       heading_deg=heading)


def truth_parameters(cal: Calibration) -> dict:
    """``{NAME: value}`` with the solver's names (rotations as 3×3 nested lists)."""
    out = {}
    for n in RADAR_NAMES:
        r = cal.radars[n]
        out[f"{n}.rx_phase_offset_rad"] = float(r.rx_phase_offset_rad)
        out[f"{n}.range_bias_m"] = float(r.range_bias_m)
        out[f"{n}.R_body_from_radar"] = r.R_body_from_radar.tolist()
        out[f"{n}.latency_s"] = float(r.latency_s)
    out["imu_time_offset_s"] = float(cal.imu_time_offset_s)
    out["heading_deg"] = float(cal.heading_deg) if cal.heading_deg is not None else None
    return out


@dataclass(frozen=True, eq=False)
class BenchRecording:
    """One station as recorded: both radars' frames, the FC attitude stream, the technician's tape reading.

    Attributes:
        name: station name.
        frames: {"H": [RadarFrame], "V": [RadarFrame]} (stamps on the host clock).
        radar_configs: {"H": ChirpConfig, "V": ChirpConfig}.
        f_mod_hz: {"H": Hz, "V": Hz} nominal anchor modulation frequencies.
        attitude_t_fc_s, attitude_t_host_s: (N,) FC-clock sample times (``time_boot_ms``: the FC's own clock, s since
            its boot) and host arrival times, s.
        attitude_q_frd_ned: (N, 4) ATTITUDE_QUATERNION (w, x, y, z), body FRD → NED.
        tape_distance_m: tape reading anchor → drone reference point (None = not measured), m.
        on_axis: drone placed on the anchor's normal axis.
        lever_arm_m: {"H": (3,), "V": (3,)} radar lever arms as measured on the airframe, m.
        timesync: (K, 3) the TIMESYNC exchanges the host made with the FC during the recording: host send time,
            the FC's answer ``tc1`` (s, FC clock), host receive time; in host-time order. They map the FC clock to
            the host's exactly as the live pipeline does (:func:`calibration.observe.map_fc_times`).
    """

    name: str
    frames: dict
    radar_configs: dict
    f_mod_hz: dict
    attitude_t_fc_s: np.ndarray
    attitude_t_host_s: np.ndarray
    attitude_q_frd_ned: np.ndarray
    tape_distance_m: float | None
    on_axis: bool
    lever_arm_m: dict
    timesync: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))


def bench_scenario(truth: Calibration, seed: int, anchor: AnchorModulation | None = None,
                   frame_period_s: dict | None = None) -> tuple[Scenario, dict]:
    """The simulator's Scenario for ``truth`` and the per-radar stamp shift that makes each radar's latency
    ``truth.radars[n].latency_s`` (the simulator has one common ``frame_latency_s``).

    The IMU has no constant attitude bias here: a constant IMU bias is indistinguishable from mounting and
    heading, and the calibration is relative to the IMU's own axes. The simulated IMU's samples are stamped with
    the host instants they hold (``imu_clock_offset_s`` = 0): the flight controller's clock and the residual
    ``truth.imu_time_offset_s`` are applied on top by :func:`simulate_station` (:class:`FcClock`)."""
    lat = 0.004
    sim_cal = Calibration(radars={n: replace_radar(truth.radars[n]) for n in RADAR_NAMES},
                          imu_time_offset_s=-lat)
    sc = Scenario(anchor=anchor or AnchorModulation(), true_calibration=sim_cal, snr_db_at_1m=35.0,
                  frame_period_s=dict(frame_period_s or BENCH_FRAME_PERIOD_S), frame_latency_s=lat,
                  imu=ImuModel(bias_rad=(0.0, 0.0, 0.0)), seed=int(seed))
    shift = {n: truth.radars[n].latency_s - lat for n in RADAR_NAMES}
    return sc, shift


def replace_radar(r: RadarCalibration) -> RadarCalibration:
    return RadarCalibration(rx_phase_offset_rad=r.rx_phase_offset_rad, range_bias_m=r.range_bias_m,
                            R_body_from_radar=r.R_body_from_radar, lever_arm_m=r.lever_arm_m, latency_s=0.0)


@dataclass(frozen=True)
class FcClock:
    """A flight controller's clock and TIMESYNC behaviour (one bench session: same FC, cable and host).

    ``t_fc = boot_offset_s + (1 + drift_ppm·1e-6) · t_host``. The FC answers a TIMESYNC request
    ``turnaround_s`` after it arrives and reads its clock for ``tc1`` at ``read_fraction`` of that turnaround;
    the host's estimator assumes the FC read its clock at the round trip's midpoint, so the mapped time of an
    attitude sample is late by ``(1/2 − read_fraction) · turnaround_s`` — the residual that ``imu_time_offset_s``
    holds (frames.md §7). Transport each way: ``transport_fixed_s`` plus exponential jitter (mean 0.7 ms)."""

    boot_offset_s: float
    drift_ppm: float
    turnaround_s: float
    read_fraction: float
    transport_fixed_s: float

    def fc_time(self, t_host_s):
        return self.boot_offset_s + (1.0 + self.drift_ppm * 1e-6) * np.asarray(t_host_s, dtype=float)

    @property
    def residual_s(self) -> float:
        """The TIMESYNC-mapped attitude time minus the attitude's true host instant, s."""
        return (0.5 - self.read_fraction) * self.turnaround_s


def session_fc_clock(seed: int, residual_s: float) -> FcClock:
    """The FC clock of bench session ``seed`` with the mapping residual ``residual_s``: booted 30–900 s before
    the host's clock origin, ±40 ppm, TIMESYNC turnaround ``2|residual| + 0.5–3 ms``, link delay 0–1 ms."""
    rng = np.random.default_rng([int(seed), 0x7A9])
    transport_fixed = float(rng.uniform(0.0, 1e-3))
    turnaround = 2.0 * abs(residual_s) + float(rng.uniform(0.5e-3, 3e-3))
    return FcClock(boot_offset_s=float(rng.uniform(30.0, 900.0)), drift_ppm=float(rng.uniform(-40.0, 40.0)),
                   turnaround_s=turnaround, read_fraction=0.5 - residual_s / turnaround,
                   transport_fixed_s=transport_fixed)


def timesync_exchanges(clock: FcClock, t0_s: float, t1_s: float, rng: np.random.Generator,
                       period_s: float = 0.2) -> np.ndarray:
    """``(K, 3)`` TIMESYNC exchanges (host send, FC ``tc1`` in s rounded to the ns as sent, host receive) every
    ``period_s`` over ``[t0_s, t1_s]`` (host clock), as ``mifly.field.mavlink.link`` makes them."""
    sent = np.arange(t0_s, t1_s, period_s)
    up = clock.transport_fixed_s + rng.exponential(0.7e-3, sent.shape)
    down = clock.transport_fixed_s + rng.exponential(0.7e-3, sent.shape)
    tc1 = np.round(clock.fc_time(sent + up + clock.read_fraction * clock.turnaround_s) * 1e9) * 1e-9
    return np.stack([sent, tc1, sent + up + clock.turnaround_s + down], axis=1)


def fc_attitude(imu_t_s: np.ndarray, R_df_a: np.ndarray, heading_deg: float, clock: FcClock,
                rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The flight controller's view of an IMU log whose samples hold the host instants ``imu_t_s``: the FC's
    ``time_boot_ms`` times (exact here; MAVLink's millisecond is applied on writing), host arrival times (sent
    at once; the link's fixed delay plus exponential jitter of mean 0.7 ms) and quaternions FRD → NED
    (north-referenced). The stamps are late by the clock's mapping residual, which is how the FC's clock and
    its TIMESYNC answers differ in this simulation."""
    R_enu = rot_z(-math.radians(heading_deg)) @ R_df_a
    q = matrix_to_quat(body_enu_to_frd_ned(R_enu))
    t_host = imu_t_s + clock.transport_fixed_s + rng.exponential(0.7e-3, imu_t_s.shape)
    return clock.fc_time(imu_t_s), t_host, q


def simulate_station(station: Station, truth: Calibration, seed: int, index: int = 0,
                     anchor: AnchorModulation | None = None) -> tuple[BenchRecording, dict]:
    """Simulate one station; returns the recording and what really happened (true position, distance)."""
    rng = np.random.default_rng([int(seed), 0x57A7, index])
    sc, shift = bench_scenario(truth, seed * 16 + index, anchor)
    z = rng.uniform(-0.2, 0.2)
    x = rng.uniform(-AXIS_TOLERANCE_M, AXIS_TOLERANCE_M)
    D = station.distance_m + rng.uniform(-0.05, 0.05)
    center = np.array([x, -math.sqrt(D * D - x * x - z * z), z])
    aim = np.deg2rad([rng.uniform(-3, 3), rng.uniform(-3, 3), rng.uniform(-8, 8)])
    motion = station_motion(station, center, aim)
    flight = simulate_flight(sc, motion)
    frames = {n: [replace(f, timestamp_s=f.timestamp_s + shift[n]) for f in flight.frames[n]] for n in RADAR_NAMES}
    R_imu = euler_to_matrix(flight.imu.rpy_rad[:, 0], flight.imu.rpy_rad[:, 1], flight.imu.rpy_rad[:, 2])
    # The FC's clock, its TIMESYNC answers and the link belong to the session (same FC, cable and host).
    clock = session_fc_clock(seed, truth.imu_time_offset_s)
    t_fc, t_host, q = fc_attitude(flight.imu.t_s - sc.imu_clock_offset_s, R_imu, truth.heading_deg, clock, rng)
    sync = timesync_exchanges(clock, float(t_host[0]) - 1.0, float(t_host[-1]), rng)
    tape = float(np.linalg.norm(center) + rng.uniform(-TAPE_TOLERANCE_M, TAPE_TOLERANCE_M))
    rec = BenchRecording(name=station.name, frames=frames, radar_configs={n: sc.config_for(n) for n in RADAR_NAMES},
                         f_mod_hz={"H": sc.anchor.f_h_hz, "V": sc.anchor.f_v_hz}, attitude_t_fc_s=t_fc,
                         attitude_t_host_s=t_host, attitude_q_frd_ned=q, tape_distance_m=tape, on_axis=True,
                         lever_arm_m={n: tuple(DRONE_LEVER_ARMS_M[n]) for n in RADAR_NAMES}, timesync=sync)
    true_latency = {n: float(np.median(np.array([f.timestamp_s for f in frames[n]]) - flight.acquisition_start_s[n]
                                       - sc.config_for(n).frame_duration_s / 2)) for n in RADAR_NAMES}
    return rec, {"center_m": center, "imu_time_offset_s": clock.residual_s, "latency_s": true_latency}


def simulate_session(seed: int, errors: TrueErrors = TrueErrors(), stations=PROCEDURE,
                     truth: Calibration | None = None) -> tuple[list, Calibration]:
    """Simulate the whole procedure: ``([BenchRecording per station], true Calibration)``."""
    truth = draw_truth(seed, errors) if truth is None else truth
    recs = []
    for i, st in enumerate(stations):
        rec, what = simulate_station(st, truth, seed, i)
        # The truth is what the simulated data really hold (guards against a change of the simulator's clocks).
        if abs(what["imu_time_offset_s"] - truth.imu_time_offset_s) > 1e-9 or any(
                abs(what["latency_s"][n] - truth.radars[n].latency_s) > 1e-6 for n in RADAR_NAMES):
            raise RuntimeError(f"simulated clocks differ from the drawn truth: {what} vs {truth.to_dict()}")
        recs.append(rec)
    return recs, truth


def flight_errors(truth: Calibration, calibrations: dict, seed: int, duration_s: float = 7.0) -> dict:
    """Localizer 3D position errors (m) on one simulated flight with the true errors ``truth``, for each named
    calibration in ``calibrations`` ({label: Calibration}); the same frames and IMU for all.

    The flight controller's attitude is north-referenced (heading ``truth.heading_deg``); each calibration's own
    ``heading_deg`` refers it back to the anchor frame, as ``mifly run`` does."""
    from calibration.data import frd_ned_to_body_enu
    from calibration.observe import map_fc_times
    from mifly.core.fix import PoseFix
    from mifly.core.frames import matrix_to_euler, quat_to_matrix
    from mifly.core.imu import ImuLog
    from mifly.core.localizer import Localizer
    from mifly.sim import trajectory_3d

    sc, shift = bench_scenario(truth, 7919 + seed, frame_period_s={"H": 0.020, "V": 0.021})
    traj = trajectory_3d(seed, duration_s=duration_s)
    flight = simulate_flight(sc, traj)
    frames = {n: [replace(f, timestamp_s=f.timestamp_s + shift[n]) for f in flight.frames[n]] for n in RADAR_NAMES}
    R_imu = euler_to_matrix(flight.imu.rpy_rad[:, 0], flight.imu.rpy_rad[:, 1], flight.imu.rpy_rad[:, 2])
    # The attitude as the live pipeline has it: the FC's stream (same clock model as the bench) mapped to the host
    # clock through the TIMESYNC exchanges (calibration.observe.map_fc_times, what mifly.field.pipeline does live).
    rng = np.random.default_rng([int(seed), 0xF1])
    clock = session_fc_clock(seed + 7919, truth.imu_time_offset_s)
    t_fc, t_arr, q = fc_attitude(flight.imu.t_s - sc.imu_clock_offset_s, R_imu, truth.heading_deg, clock, rng)
    sync = timesync_exchanges(clock, float(t_arr[0]) - 1.0, float(t_arr[-1]), rng)
    t_map, keep = map_fc_times(sync, t_fc, t_arr)
    R_enu = frd_ned_to_body_enu(quat_to_matrix(q[keep]))
    out = {}
    for label, cal in calibrations.items():
        R_a = rot_z(math.radians(cal.heading_deg or 0.0)) @ R_enu
        imu = ImuLog(t_s=t_map, rpy_rad=np.stack(matrix_to_euler(R_a), axis=-1))
        loc = Localizer({n: sc.config_for(n) for n in RADAR_NAMES}, {"H": sc.anchor.f_h_hz, "V": sc.anchor.f_v_hz},
                        cal)
        fixes = [f for f in loc.run(frames["H"], frames["V"], imu) if isinstance(f, PoseFix)]
        t = np.array([f.t_s for f in fixes])
        # The world the fix saw: the mean of its two frames' true acquisition mid-points (an observation's time is
        # its stamp minus this calibration's latency, frames.md §8).
        t_true = np.array([np.mean([f.observations[n].t_s + cal.radars[n].latency_s - truth.radars[n].latency_s
                                    for n in RADAR_NAMES]) for f in fixes])
        p_true, _ = traj.pose(t_true)
        err = np.linalg.norm(np.array([f.position_m for f in fixes]) - p_true, axis=1)
        out[label] = {"t_s": t, "error_m": err}
    return out
