"""Smooth drone flights near the anchor: position and attitude as sums of sinusoids (vectorized, analytic velocity).

A :class:`Trajectory` gives the drone's reference point in the anchor frame and its attitude ``R_df^a``
(hw_docs/frames.md §2–4) at any time. The generators build flights like the paper's evaluation: the drone 1–4 m in
front of the anchor (``y_a < 0``), 0.2–1 m/s, roll/pitch within a few degrees, yaw within about ±15°, and the anchor
kept within 45° of the radars' boresight (``y_df``).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mifly.core.frames import euler_to_matrix
from mifly.core.validate import as_finite_array, check_range

__all__ = ["Trajectory", "trajectory_1d", "trajectory_2d", "trajectory_3d", "trajectory_static",
           "flight_envelope", "FLIGHT_LIMITS"]

#: Limits every generated flight respects (checked on a dense time grid).
FLIGHT_LIMITS = {
    "range_m": (1.0, 4.0),
    "speed_m_s": 1.0,
    "off_boresight_rad": np.deg2rad(45.0),
    "roll_pitch_rad": np.deg2rad(5.0),
    "yaw_rad": np.deg2rad(20.0),
}


def _flatten(amp: np.ndarray, freq: np.ndarray, phase: np.ndarray):
    """Keep only the non-zero (component, axis) terms: (M,) omega, (M,) phase, (M, 3) amplitude placement."""
    k, ax = np.nonzero(amp)
    place = np.zeros((k.size, 3))
    place[np.arange(k.size), ax] = amp[k, ax]
    return 2 * np.pi * freq[k], phase[k, ax], place


def _distinct_terms(*term_sets):
    """``(omega (U,), phase (U,), columns…)``: the distinct (ω, φ) pairs (bit for bit) of flattened term sets, and per
    set the columns of those pairs that make its terms in order. A generated flight's tilt follows its
    acceleration, so most of the attitude's sinusoids are the position's own: :meth:`Trajectory._pose_of_finite`
    evaluates each once, ``sin(t·ω + φ)`` the very same value either way."""
    index, omega, phase, columns = {}, [], [], []
    for o, p, _ in term_sets:
        cols = []
        for w, f in zip(o, p):
            key = (np.float64(w).tobytes(), np.float64(f).tobytes())
            if key not in index:
                index[key] = len(omega)
                omega.append(w)
                phase.append(f)
            cols.append(index[key])
        columns.append(np.array(cols, dtype=np.intp))
    return (np.array(omega, dtype=float), np.array(phase, dtype=float), *columns)


def _sinusoids(terms, t: np.ndarray, derivative) -> np.ndarray:
    """Σ of the flattened terms at times t (...) → (..., 3); ``derivative`` 0/False, 1/True or 2 (time order)."""
    omega, phase, place = terms
    arg = t[..., None] * omega + phase  # (..., M)
    if derivative == 2:
        return -np.sin(arg) @ (place * omega[:, None] ** 2)
    if derivative:
        return np.cos(arg) @ (place * omega[:, None])
    return np.sin(arg) @ place


@dataclass(frozen=True, eq=False)
class Trajectory:
    """Drone pose ``p(t) = center + v·t + Σ_k A_k sin(2π f_k t + φ_k)``; Euler angles as sums of sinusoids.

    Attributes:
        duration_s: flight length; poses are defined for every t but flights simulate ``[0, duration_s]``.
        center_m: (3,) mean position of the drone's reference point in the anchor frame, m.
        pos_amp_m, pos_phase_rad: (K, 3) per-component, per-axis amplitude (m) and phase (rad).
        pos_freq_hz: (K,) component frequencies, Hz.
        rpy_center_rad: (3,) mean roll, pitch, yaw (hw_docs/frames.md §4), rad.
        rpy_amp_rad, rpy_phase_rad: (J, 3); rpy_freq_hz: (J,).
        name: label for reports.
        linear_velocity_m_s: (3,) constant velocity term ``v`` (zero for the generated flights), m/s.
    """

    duration_s: float
    center_m: np.ndarray
    pos_amp_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    pos_freq_hz: np.ndarray = field(default_factory=lambda: np.zeros(0))
    pos_phase_rad: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    rpy_center_rad: np.ndarray = field(default_factory=lambda: np.zeros(3))
    rpy_amp_rad: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    rpy_freq_hz: np.ndarray = field(default_factory=lambda: np.zeros(0))
    rpy_phase_rad: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    name: str = "trajectory"
    linear_velocity_m_s: np.ndarray = field(default_factory=lambda: np.zeros(3))

    def __post_init__(self):
        check_range(self.duration_s, "duration_s", 0.0, 1e5, lo_open=True)
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731
        set_("center_m", as_finite_array(self.center_m, "center_m", shape=(3,)))
        set_("rpy_center_rad", as_finite_array(self.rpy_center_rad, "rpy_center_rad", shape=(3,)))
        set_("linear_velocity_m_s", as_finite_array(self.linear_velocity_m_s, "linear_velocity_m_s", shape=(3,)))
        for prefix, unit in (("pos", "m"), ("rpy", "rad")):
            amp_name = f"{prefix}_amp_{unit}"
            amp = as_finite_array(getattr(self, amp_name), amp_name, shape=(None, 3))
            k = amp.shape[0]
            freq = as_finite_array(getattr(self, f"{prefix}_freq_hz"), f"{prefix}_freq_hz", shape=(k,))
            phase = as_finite_array(getattr(self, f"{prefix}_phase_rad"), f"{prefix}_phase_rad", shape=(k, 3))
            set_(amp_name, amp)
            set_(f"{prefix}_freq_hz", freq)
            set_(f"{prefix}_phase_rad", phase)
            set_(f"_{prefix}_terms", _flatten(amp, freq, phase))
        set_("_pose_terms", _distinct_terms(self._pos_terms, self._rpy_terms))

    def position(self, t_s) -> np.ndarray:
        """Drone reference point in the anchor frame at ``t_s`` (any shape), shape ``t.shape + (3,)``, m."""
        t = as_finite_array(t_s, "t_s")
        return (self.center_m + self.linear_velocity_m_s * t[..., None]
                + _sinusoids(self._pos_terms, t, False))

    def velocity(self, t_s) -> np.ndarray:
        """Velocity in the anchor frame, shape ``t.shape + (3,)``, m/s."""
        t = as_finite_array(t_s, "t_s")
        return self.linear_velocity_m_s + _sinusoids(self._pos_terms, t, True)

    def acceleration(self, t_s) -> np.ndarray:
        """Acceleration in the anchor frame, shape ``t.shape + (3,)``, m/s² (gravity not included)."""
        t = as_finite_array(t_s, "t_s")
        return _sinusoids(self._pos_terms, t, 2)

    def rpy_rate(self, t_s) -> np.ndarray:
        """Time derivatives of roll, pitch, yaw, shape ``t.shape + (3,)``, rad/s."""
        t = as_finite_array(t_s, "t_s")
        return _sinusoids(self._rpy_terms, t, True)

    def angular_velocity_body(self, t_s) -> np.ndarray:
        """Body angular velocity ``ω`` with ``dR_df^a/dt = R_df^a [ω]×`` (what a gyro measures), shape
        ``t.shape + (3,)``, rad/s, body frame. With ``R = Rz(yaw) Rx(pitch) Ry(roll)``:
        ``ω = roll' e_y + Ry(roll)ᵀ (pitch' e_x + Rx(pitch)ᵀ yaw' e_z)``."""
        rpy = self.rpy(t_s)
        rate = self.rpy_rate(t_s)
        roll, pitch = rpy[..., 0], rpy[..., 1]
        cp, sp = np.cos(pitch), np.sin(pitch)
        cr, sr = np.cos(roll), np.sin(roll)
        # Rx(pitch)ᵀ e_z = (0, sin p, cos p); Ry(roll)ᵀ (x, y, z) = (cr x − sr z, y, sr x + cr z).
        x = rate[..., 1]
        y = rate[..., 2] * sp
        z = rate[..., 2] * cp
        return np.stack([cr * x - sr * z, y + rate[..., 0], sr * x + cr * z], axis=-1)

    def rpy(self, t_s) -> np.ndarray:
        """Roll, pitch, yaw of ``R_df^a``, shape ``t.shape + (3,)``, rad."""
        t = as_finite_array(t_s, "t_s")
        return self.rpy_center_rad + _sinusoids(self._rpy_terms, t, False)

    def pose(self, t_s) -> tuple[np.ndarray, np.ndarray]:
        """``(position_m (..., 3), R_df_a (..., 3, 3))`` at times ``t_s``."""
        rpy = self.rpy(t_s)
        return self.position(t_s), euler_to_matrix(rpy[..., 0], rpy[..., 1], rpy[..., 2])

    def _pose_of_finite(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`pose` for a float array ``t`` the caller knows to be finite (the frame synthesizer's sample
        times): the same operations, without checking ``t`` twice more. A subclass with motion of its own (a
        bench's tripod, a sampled flight: ``pose``, ``position`` or ``rpy`` overridden) gets its own ``pose``."""
        cls = type(self)
        if cls.pose is not Trajectory.pose or cls.position is not Trajectory.position or cls.rpy is not Trajectory.rpy:
            return self.pose(t)
        omega, phase, pos_cols, rpy_cols = self._pose_terms
        sines = np.sin(t[..., None] * omega + phase)  # each distinct sinusoid once
        rpy = self.rpy_center_rad + sines[..., rpy_cols] @ self._rpy_terms[2]
        pos = self.center_m + self.linear_velocity_m_s * t[..., None] + sines[..., pos_cols] @ self._pos_terms[2]
        return pos, euler_to_matrix(rpy[..., 0], rpy[..., 1], rpy[..., 2])


def trajectory_static(position_m, rpy_rad=(0.0, 0.0, 0.0), duration_s: float = 1.0,
                      name: str = "static") -> Trajectory:
    """A drone hovering perfectly still at ``position_m`` (anchor frame) with Euler angles ``rpy_rad``."""
    return Trajectory(duration_s=duration_s, center_m=position_m, rpy_center_rad=rpy_rad, name=name)


def trajectory_linear(start_m, velocity_m_s, rpy_rad=(0.0, 0.0, 0.0), duration_s: float = 1.0,
                      name: str = "linear") -> Trajectory:
    """Constant velocity ``velocity_m_s`` (anchor frame) through ``start_m`` at t = 0, fixed attitude."""
    return Trajectory(duration_s=duration_s, center_m=start_m, linear_velocity_m_s=velocity_m_s,
                      rpy_center_rad=rpy_rad, name=name)


def flight_envelope(trajectory: Trajectory, dt_s: float = 0.01) -> dict:
    """Extremes of a flight on a grid of step ``dt_s``: range, speed, anchor off-boresight angle (from the body's
    forward axis, the radars' nominal boresight), |roll|, |pitch|, |yaw|.
    """
    t = np.arange(0.0, trajectory.duration_s + dt_s / 2, dt_s)
    p, R = trajectory.pose(t)
    rng_m = np.linalg.norm(p, axis=-1)
    u_body = np.einsum("...ji,...j->...i", R, -p) / rng_m[:, None]
    rpy = np.abs(trajectory.rpy(t))
    return {
        "range_m": (float(rng_m.min()), float(rng_m.max())),
        "speed_m_s": float(np.linalg.norm(trajectory.velocity(t), axis=-1).max()),
        "off_boresight_rad": float(np.arccos(np.clip(u_body[:, 1], -1, 1)).max()),
        "roll_pitch_rad": float(max(rpy[:, 0].max(), rpy[:, 1].max())),
        "yaw_rad": float(rpy[:, 2].max()),
        "min_y_m": float(-p[:, 1].min()),
    }


def within_limits(env: dict, limits: dict = FLIGHT_LIMITS) -> bool:
    lo, hi = limits["range_m"]
    return (lo <= env["range_m"][0] and env["range_m"][1] <= hi and env["speed_m_s"] <= limits["speed_m_s"]
            and env["off_boresight_rad"] <= limits["off_boresight_rad"]
            and env["roll_pitch_rad"] <= limits["roll_pitch_rad"] and env["yaw_rad"] <= limits["yaw_rad"])


_G_M_S2 = 9.81


def _generate(seed: int, axes: str, duration_s: float, name: str) -> Trajectory:
    check_range(duration_s, "duration_s", 0.5, 3600.0)
    if not isinstance(seed, (int, np.integer)) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    rng = np.random.default_rng([int(seed), {"y": 1, "xy": 2, "xyz": 3}[axes]])
    for _ in range(200):
        center = np.array([rng.uniform(-0.3, 0.3), rng.uniform(-2.7, -1.9), rng.uniform(-0.25, 0.25)])
        amp_rows, freqs, phases = [], [], []
        # The flight itself: one slow sweep per moving axis (a Lissajous figure for 2D/3D).
        span = {"x": (0.35, 0.7), "y": (0.5, 0.9), "z": (0.15, 0.35)}
        for ax in axes:
            i = "xyz".index(ax)
            a = rng.uniform(*span[ax])
            peak_speed = rng.uniform(0.25, 0.6 if len(axes) > 1 else 0.8)
            row = np.zeros(3)
            row[i] = a
            amp_rows.append(row)
            freqs.append(peak_speed / (2 * np.pi * a))
            phases.append(np.full(3, rng.uniform(0, 2 * np.pi)))
        # Hover wobble on every axis: a centimetre or two at 0.3–0.9 Hz.
        for _k in range(2):
            amp_rows.append(rng.uniform(0.005, 0.02, 3))
            freqs.append(rng.uniform(0.3, 0.9))
            phases.append(rng.uniform(0, 2 * np.pi, 3))
        amp = np.array(amp_rows)
        freq = np.array(freqs)
        phase = np.array(phases)
        # A multirotor tilts to accelerate: roll = a_x / g (right wing down to go right), pitch = −a_y / g
        # (nose down to go forward), for the anchor-frame acceleration of each position component.
        w2 = (2 * np.pi * freq) ** 2
        tilt_amp = np.zeros_like(amp)
        tilt_amp[:, 0] = -w2 * amp[:, 0] / _G_M_S2
        tilt_amp[:, 1] = w2 * amp[:, 1] / _G_M_S2
        tilt_phase = np.zeros_like(phase)
        tilt_phase[:, 0] = phase[:, 0]
        tilt_phase[:, 1] = phase[:, 1]
        yaw_amp = np.deg2rad(rng.uniform(4.0, 12.0))
        extra_amp = np.array([
            [np.deg2rad(rng.uniform(0.5, 1.5)), np.deg2rad(rng.uniform(0.5, 1.5)), 0.0],
            [0.0, 0.0, yaw_amp],
            [0.0, 0.0, np.deg2rad(rng.uniform(0.5, 2.0))],
        ])
        extra_freq = np.array([rng.uniform(0.2, 0.6), rng.uniform(0.04, 0.12), rng.uniform(0.3, 0.8)])
        extra_phase = rng.uniform(0, 2 * np.pi, (3, 3))
        traj = Trajectory(
            duration_s=duration_s, center_m=center, pos_amp_m=amp, pos_freq_hz=freq, pos_phase_rad=phase,
            rpy_center_rad=np.array([0.0, 0.0, np.deg2rad(rng.uniform(-5.0, 5.0))]),
            rpy_amp_rad=np.concatenate([tilt_amp, extra_amp]),
            rpy_freq_hz=np.concatenate([freq, extra_freq]),
            rpy_phase_rad=np.concatenate([tilt_phase, extra_phase]), name=name)
        if within_limits(flight_envelope(traj)):
            return traj
    raise RuntimeError(f"could not draw a flight within FLIGHT_LIMITS for seed {seed}")


def trajectory_1d(seed: int = 0, duration_s: float = 10.0) -> Trajectory:
    """A back-and-forth flight along the anchor's normal (range axis ``y_a``), 1.9–2.7 m mean distance."""
    return _generate(seed, "y", duration_s, f"1d-seed{seed}")


def trajectory_2d(seed: int = 0, duration_s: float = 10.0) -> Trajectory:
    """A horizontal Lissajous flight (``x_a`` and ``y_a``) in front of the anchor."""
    return _generate(seed, "xy", duration_s, f"2d-seed{seed}")


def trajectory_3d(seed: int = 0, duration_s: float = 10.0) -> Trajectory:
    """A 3D Lissajous flight (``x_a``, ``y_a`` and ``z_a``) in front of the anchor."""
    return _generate(seed, "xyz", duration_s, f"3d-seed{seed}")
