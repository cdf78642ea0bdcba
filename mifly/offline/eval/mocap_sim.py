"""Simulated motion capture: what an OptiTrack system would have recorded of a simulated flight.

The truth is a :class:`mifly.sim.Trajectory` (drone reference point and ``R_df^a`` in the anchor frame, on the
poses clock). A :class:`MocapSetup` says where the anchor stands in the mocap room (``R_a^m``, ``t_a^m``; the
default room is Y-up, as Motive exports), how the rigid body sits on the drone (``R_df^rb``, lever arm ``l^rb``),
the mocap clock's offset (``t_poses = t_mocap + τ``), the frame rate, sub-millimetre noise and tracking losses.
:func:`simulate_mocap` returns a :class:`mifly.offline.eval.mocap.MotiveTake` ready for
:func:`mifly.offline.eval.mocap.format_motive_csv`; :func:`simulate_poses` makes a poses track of "truth + known noise"
(what the evaluation tests use); :func:`simulate_session` puts both together.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mifly.offline.eval.transforms import RigidTransform
from mifly.offline.eval.mocap import MotiveTake
from mifly.offline.eval.poses import PoseTrack
from mifly.core.frames import euler_to_matrix, matrix_to_quat, rot_x, rot_y, rot_z
from mifly.sim.trajectory import Trajectory, trajectory_3d
from mifly.core.validate import check_range

__all__ = ["MocapSetup", "Y_UP_FROM_Z_UP", "default_setup", "simulate_mocap", "simulate_poses", "simulate_session",
           "SimulatedSession"]

#: Rotation taking Z-up coordinates to Motive's default Y-up ones: x → x, z → y, y → −z.
Y_UP_FROM_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])


@dataclass(frozen=True, eq=False)
class MocapSetup:
    """A simulated motion-capture room and rigid body.

    Attributes:
        anchor_in_mocap: the anchor frame's pose in the mocap frame (``x^m = R x^a + t``).
        body_in_rigid: the drone body frame's pose in the rigid-body frame: ``R_df^rb`` and the lever arm
            ``l^rb`` (the drone's reference point in rigid-body coordinates), m.
        clock_offset_s: τ, ``t_poses = t_mocap + τ``.
        rate_hz: mocap frame rate (Motive: 120, 240, 360 …).
        noise_m: σ of the position noise per axis, m; noise_deg: σ of the attitude noise per axis, degrees.
        dropouts_per_s: mean rate of tracking losses; dropout_mean_s: their mean length (exponential).
        lead_s, tail_s: the mocap take starts this long before the poses and ends this long after, s.
    """

    anchor_in_mocap: RigidTransform
    body_in_rigid: RigidTransform = field(default_factory=RigidTransform.identity)
    clock_offset_s: float = 0.0
    rate_hz: float = 240.0
    noise_m: float = 0.0002
    noise_deg: float = 0.03
    dropouts_per_s: float = 0.4
    dropout_mean_s: float = 0.08
    lead_s: float = 2.0
    tail_s: float = 2.0

    def __post_init__(self):
        check_range(self.rate_hz, "rate_hz", 1.0, 10000.0)
        check_range(self.noise_m, "noise_m", 0.0, 0.01)
        check_range(self.noise_deg, "noise_deg", 0.0, 5.0)
        check_range(self.dropouts_per_s, "dropouts_per_s", 0.0, 100.0)
        check_range(self.dropout_mean_s, "dropout_mean_s", 0.0, 10.0)
        check_range(self.lead_s, "lead_s", 0.0, 3600.0)
        check_range(self.tail_s, "tail_s", 0.0, 3600.0)
        check_range(self.clock_offset_s, "clock_offset_s", -1e6, 1e6)


def default_setup(seed: int = 0, **overrides) -> MocapSetup:
    """A plausible room: Y-up mocap frame, the anchor on a wall 1.4 m up, turned and tilted slightly; a rigid body
    rotated a few degrees from the drone's axes with a few-centimetre lever arm. The clock offset is 0 unless
    overridden (:func:`simulate_session` sets one)."""
    rng = np.random.default_rng([int(seed), 7101])
    R_am = Y_UP_FROM_Z_UP @ rot_z(rng.uniform(-np.pi, np.pi)) @ rot_x(np.radians(rng.uniform(-0.6, 0.6))) @ rot_y(
        np.radians(rng.uniform(-0.6, 0.6)))
    t_am = np.array([rng.uniform(-2.0, 2.0), rng.uniform(1.2, 1.6), rng.uniform(-2.0, 2.0)])
    R_b = euler_to_matrix(*np.radians(rng.uniform(-4.0, 4.0, 3)))
    lever = rng.uniform(-0.04, 0.04, 3)
    kw = dict(anchor_in_mocap=RigidTransform(R_am, t_am), body_in_rigid=RigidTransform(R_b, lever))
    kw.update(overrides)
    return MocapSetup(**kw)


def _small_rotations(rng, n: int, sigma_rad: float) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(rng.normal(0.0, sigma_rad, (n, 3))).as_matrix()


def _dropout_mask(rng, t: np.ndarray, per_s: float, mean_s: float) -> np.ndarray:
    lost = np.zeros(t.size, dtype=bool)
    if per_s <= 0 or mean_s <= 0 or t.size == 0:
        return lost
    span = t[-1] - t[0]
    starts = t[0] + rng.uniform(0.0, span, rng.poisson(per_s * span))
    for s, d in zip(starts, rng.exponential(mean_s, starts.size)):
        lost |= (t >= s) & (t < s + d)
    return lost


def simulate_mocap(trajectory: Trajectory, setup: MocapSetup, t_start_s: float, t_end_s: float, *,
                   t0_s: float = 0.0, seed: int = 0, rigid_body: str = "drone", with_anchor_body: bool = True,
                   markers: int = 2) -> MotiveTake:
    """The Motive take of a flight.

    Args:
        trajectory: the truth; its time ``t`` is the poses clock minus ``t0_s``.
        setup: room, rigid body, clock, noise.
        t_start_s, t_end_s: the poses' span on the poses clock; the take covers it with ``lead_s`` / ``tail_s``.
        with_anchor_body: also export a static rigid body "anchor" whose frame is the anchor frame (markers on
            the anchor), and ``markers`` loose markers — columns a reader must ignore.
    Returns:
        a MotiveTake whose frame k is at mocap time ``k / rate_hz`` = poses time − clock_offset_s, from
        ``t_start_s − lead_s`` to ``t_end_s + tail_s`` (poses clock).
    """
    rng = np.random.default_rng([int(seed), 7102])
    rate = float(setup.rate_hz)
    tm0 = t_start_s - setup.lead_s - setup.clock_offset_s  # mocap-clock time of the first frame
    first = int(np.ceil(tm0 * rate))
    last = int(np.floor((t_end_s + setup.tail_s - setup.clock_offset_s) * rate))
    frames = np.arange(first, last + 1)
    t_m = frames / rate
    p_a, R_a = trajectory.pose(t_m + setup.clock_offset_s - t0_s)
    A, B = setup.anchor_in_mocap, setup.body_in_rigid
    R_rb = np.einsum("ij,njk,lk->nil", A.R, R_a, B.R)  # R_rb^m = R_a^m R_df^a (R_df^rb)^T
    p_rb = p_a @ A.R.T + A.t_m - np.einsum("nij,j->ni", R_rb, B.t_m)
    n = t_m.size
    p_rb = p_rb + rng.normal(0.0, setup.noise_m, (n, 3))
    R_rb = R_rb @ _small_rotations(rng, n, np.radians(setup.noise_deg))
    q = matrix_to_quat(R_rb)
    p_rb[_dropout_mask(rng, t_m, setup.dropouts_per_s, setup.dropout_mean_s)] = np.nan
    bodies = {rigid_body: (p_rb, q)}
    extra = {}
    if with_anchor_body:
        qa = np.tile(matrix_to_quat(A.R), (n, 1))
        pa = np.tile(A.t_m, (n, 1)) + rng.normal(0.0, setup.noise_m, (n, 3))
        bodies["anchor"] = (pa, qa)
        for j in range(markers):
            extra[f"Marker{j + 1}"] = np.tile(rng.uniform(-2, 2, 3), (n, 1)) + rng.normal(0, setup.noise_m, (n, 3))
    return MotiveTake(frame_rate_hz=rate, t_s=t_m, bodies=bodies, markers=extra, frame0=first)


def simulate_poses(trajectory: Trajectory, t_s: np.ndarray, *, t0_s: float = 0.0, noise_m=(0.01, 0.004, 0.008),
                   noise_deg=(0.5, 0.5, 1.0), nofix_fraction: float = 0.08, seed: int = 0):
    """MiFly-like poses: the truth plus independent Gaussian noise, with some rows no fix.

    Args:
        t_s: (N,) row times on the poses clock; the truth is the trajectory at ``t_s − t0_s``.
        noise_m: σ per anchor axis of the position noise, m; noise_deg: σ of roll, pitch, yaw noise, degrees.
        nofix_fraction: share of rows that are "nofix:simulated dropout".
    Returns:
        ``(PoseTrack, injected)`` with injected = {"position_m": (N, 3), "rpy_deg": (N, 3)} the errors added
        (NaN on no-fix rows).
    """
    rng = np.random.default_rng([int(seed), 7103])
    t = np.asarray(t_s, dtype=float)
    n = t.size
    p, _R = trajectory.pose(t - t0_s)
    rpy = trajectory.rpy(t - t0_s)
    dp = rng.normal(0.0, 1.0, (n, 3)) * np.asarray(noise_m, dtype=float)
    drpy = rng.normal(0.0, 1.0, (n, 3)) * np.radians(np.asarray(noise_deg, dtype=float))
    fix = rng.uniform(size=n) >= nofix_fraction
    pos = p + dp
    e = rpy + drpy
    quat = matrix_to_quat(euler_to_matrix(e[:, 0], e[:, 1], e[:, 2]))
    pos[~fix] = np.nan
    quat[~fix] = np.nan
    dp[~fix] = np.nan
    drpy[~fix] = np.nan
    reasons = tuple("" if f else "simulated dropout" for f in fix)
    track = PoseTrack(t_s=t, fix=fix, position_m=pos, quat_wxyz=quat, reasons=reasons, source="<simulated poses>")
    return track, {"position_m": dp, "rpy_deg": np.degrees(drpy)}


def localized_poses(trajectory: Trajectory, seed: int = 0) -> PoseTrack:
    """MiFly's own poses of a simulated flight: both radars and the IMU simulated (:func:`mifly.sim.simulate_flight`,
    the demo's LOS radio settings and a realistic calibration) and the MiFly localizer run on them. Row times are
    the fixes' host stamps (trajectory time + the simulated frame latency)."""
    from mifly.core.frames import RADAR_NAMES
    from mifly.offline.eval.poses import track_from_records
    from mifly.core.localizer import Localizer, LocalizerConfig
    from mifly.sim.anchor import AnchorModulation
    from mifly.sim.demo import DEMO_SNR_DB_AT_1M
    from mifly.sim.flight import simulate_flight
    from mifly.sim.scenario import Scenario, realistic_calibration

    scenario = Scenario(anchor=AnchorModulation(clock_error_ppm=20.0), true_calibration=realistic_calibration(seed),
                        snr_db_at_1m=DEMO_SNR_DB_AT_1M, seed=seed)
    flight = simulate_flight(scenario, trajectory)
    loc = Localizer({n: scenario.config_for(n) for n in RADAR_NAMES},
                    {"H": scenario.anchor.f_h_hz, "V": scenario.anchor.f_v_hz}, scenario.true_calibration,
                    LocalizerConfig(method="mifly", iq_sign=scenario.iq_sign))
    return track_from_records(loc.run(flight.frames["H"], flight.frames["V"], flight.imu),
                              "<simulated MiFly poses>")


@dataclass
class SimulatedSession:
    """One simulated evaluation flight: the poses, the Motive take and everything that was injected
    (``injected`` is None when the poses come from the localizer: their errors are the localizer's own)."""

    poses: PoseTrack
    take: MotiveTake
    setup: MocapSetup
    trajectory: Trajectory
    injected: dict
    rigid_body: str = "drone"


def simulate_session(seed: int = 0, duration_s: float = 30.0, *, pose_rate_hz: float = 50.0,
                     poses_t0_s: float | None = None, setup: MocapSetup | None = None, mocap_kw: dict | None = None,
                     trajectory=None, localizer: bool = False, **pose_kw) -> SimulatedSession:
    """A whole flight for trying the evaluation: a 3D flight, poses = truth + noise at ``pose_rate_hz``
    (:func:`simulate_poses`, ``pose_kw`` passed on), and the Motive take of the same flight.

    Clocks as in a lab: the poses clock starts at ``poses_t0_s`` (default a seeded 100–1000 s, like a host's
    monotonic clock); the take is started a seeded 1–20 s before the first pose row and exported from a later
    frame, so its Time column starts at a seeded 0–30 s. ``setup`` is used as given (its own clock offset);
    otherwise ``default_setup(seed)`` with those clocks and the fields of ``mocap_kw`` (e.g. ``rate_hz``,
    ``noise_m``, ``anchor_in_mocap``). ``localizer=True`` replaces truth + noise by :func:`localized_poses` (the
    poses clock is then the simulator's host clock, trajectory time 0 at 0).
    """
    rng = np.random.default_rng([int(seed), 7104])
    traj = trajectory if trajectory is not None else trajectory_3d(seed, duration_s=duration_s)
    t0 = float(rng.uniform(100.0, 1000.0)) if poses_t0_s is None else float(poses_t0_s)
    period = 1.0 / pose_rate_hz
    t = t0 + rng.uniform(0.0, 1.0) * period + np.arange(int(traj.duration_s * pose_rate_hz)) * period
    lead, time0 = float(rng.uniform(1.0, 20.0)), float(rng.uniform(0.0, 30.0))
    if localizer:
        poses, injected, t0 = localized_poses(traj, seed), None, 0.0
        t = poses.t_s
    if setup is None:
        kw = dict(lead_s=lead, clock_offset_s=float(t[0]) - lead - time0)
        kw.update(mocap_kw or {})
        setup = default_setup(seed, **kw)
    if not localizer:
        poses, injected = simulate_poses(traj, t, t0_s=t0, seed=seed, **pose_kw)
    take = simulate_mocap(traj, setup, float(t[0]), float(t[-1]), t0_s=t0, seed=seed)
    return SimulatedSession(poses=poses, take=take, setup=setup, trajectory=traj, injected=injected)
