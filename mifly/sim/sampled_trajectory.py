"""A trajectory known only by pose samples — e.g. a simulated autopilot's true state as it streams in.

:class:`SampledTrajectory` has the interface :class:`mifly.sim.synth.FrameSynthesizer` and
:func:`mifly.sim.imu.simulate_imu` use from :class:`mifly.sim.trajectory.Trajectory` (``pose``, ``position``,
``velocity``, ``acceleration``, ``angular_velocity_body``, ``duration_s``, ``name``), so a radar emulator can
synthesize each frame for the pose a vehicle that some other program flies really had at that frame's chirps.

Between two samples the position is the cubic Hermite curve through both positions with both velocities (exact for
constant acceleration), the attitude the constant-rate rotation from one to the other (slerp). After the newest
sample, up to ``horizon_s``, position and attitude are propagated from it with its velocity and body rates; later
than that (or before the oldest sample kept) the pose is held at the nearest end and the call is counted in
``held`` — a frame synthesized there did not see a pose the vehicle had, which the caller reports.

Frames and units are the simulator's (hw_docs/frames.md): anchor frame, metres, seconds, ``R_df^a`` body → anchor,
body angular velocity ``ω`` with ``dR/dt = R [ω]×`` (rad/s, body frame).
"""
from __future__ import annotations

import threading

import numpy as np
from scipy.spatial.transform import Rotation

from mifly.core.validate import as_finite_array, check_range

__all__ = ["SampledTrajectory"]


class SampledTrajectory:
    """Pose samples ``(t, p, R, v, ω)`` appended in time order; evaluated anywhere (see module docstring).

    Args:
        horizon_s: how far past the newest sample a pose is propagated, s.
        capacity: samples kept (the oldest are dropped), ≥ 2.
        name: label for reports.
    Thread safety: one thread appends while others evaluate (a lock guards the sample arrays).
    """

    def __init__(self, *, horizon_s: float = 0.1, capacity: int = 4096, name: str = "sampled"):
        check_range(horizon_s, "horizon_s", 0.0, 10.0)
        if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity < 2:
            raise ValueError(f"capacity must be an integer ≥ 2, got {capacity!r}")
        self.horizon_s = float(horizon_s)
        self.name = name
        self._cap = capacity
        self._t = np.zeros(0)
        self._p = np.zeros((0, 3))
        self._v = np.zeros((0, 3))
        self._w = np.zeros((0, 3))
        self._R = np.zeros((0, 3, 3))
        self._lock = threading.Lock()
        self.held = 0  # evaluations (calls) that needed a pose outside [oldest, newest + horizon]
        self.propagated = 0  # calls that needed a pose after the newest sample (within the horizon)

    # ---- samples -------------------------------------------------------------------------------------------
    def append(self, t_s: float, position_m, R_df_a, velocity_m_s, angular_velocity_body_rad_s) -> None:
        """Add one sample; ``t_s`` must be later than the newest one (an older or repeated one is ignored)."""
        t = float(as_finite_array(t_s, "t_s", shape=()))
        p = as_finite_array(position_m, "position_m", shape=(3,))
        R = as_finite_array(R_df_a, "R_df_a", shape=(3, 3))
        if float(np.abs(R.T @ R - np.eye(3)).max()) > 1e-5 or np.linalg.det(R) <= 0:
            raise ValueError("R_df_a must be a rotation matrix (orthonormal, det +1)")
        v = as_finite_array(velocity_m_s, "velocity_m_s", shape=(3,))
        w = as_finite_array(angular_velocity_body_rad_s, "angular_velocity_body_rad_s", shape=(3,))
        with self._lock:
            if self._t.size and t <= self._t[-1]:
                return
            keep = slice(-(self._cap - 1), None) if self._t.size >= self._cap else slice(None)
            self._t = np.append(self._t[keep], t)
            self._p = np.concatenate([self._p[keep], p[None]])
            self._v = np.concatenate([self._v[keep], v[None]])
            self._w = np.concatenate([self._w[keep], w[None]])
            self._R = np.concatenate([self._R[keep], R[None]])

    def __len__(self) -> int:
        return int(self._t.size)

    @property
    def newest_t_s(self) -> float | None:
        """Time of the newest sample, or None before the first."""
        return float(self._t[-1]) if self._t.size else None

    @property
    def duration_s(self) -> float:
        """Span of the samples held, s (0 with fewer than two)."""
        return float(self._t[-1] - self._t[0]) if self._t.size > 1 else 0.0

    def _snapshot(self):
        with self._lock:
            if not self._t.size:
                raise ValueError("no pose sample yet: a sampled trajectory needs at least one sample")
            return self._t, self._p, self._v, self._w, self._R

    # ---- evaluation ------------------------------------------------------------------------------------------
    def _evaluate(self, t_s):
        """``(position (n, 3), velocity (n, 3), R (n, 3, 3), ω (n, 3), shape)`` for the flattened times."""
        t_all, P, V, W, Rs = self._snapshot()
        t = as_finite_array(t_s, "t_s")
        shape = t.shape
        t = t.reshape(-1)
        lo, hi = t_all[0], t_all[-1] + self.horizon_s
        if np.any((t < lo) | (t > hi)):
            self.held += 1
        if np.any(t > t_all[-1]):
            self.propagated += 1
        t = np.clip(t, lo, hi)
        n = t_all.size
        pos = np.empty((t.size, 3))
        vel = np.empty((t.size, 3))
        rot = np.empty((t.size, 3, 3))
        omega = np.empty((t.size, 3))
        after = t >= t_all[-1]
        if np.any(after):  # propagate from the newest sample
            dt = (t[after] - t_all[-1])[:, None]
            pos[after] = P[-1] + V[-1] * dt
            vel[after] = V[-1]
            rot[after] = Rs[-1] @ Rotation.from_rotvec(W[-1] * dt).as_matrix()
            omega[after] = W[-1]
        inside = ~after
        if np.any(inside):
            k = np.clip(np.searchsorted(t_all, t[inside], side="right") - 1, 0, n - 2)
            h = (t_all[k + 1] - t_all[k])[:, None]
            s = (t[inside][:, None] - t_all[k][:, None]) / h
            p0, p1, v0, v1 = P[k], P[k + 1], V[k] * h, V[k + 1] * h
            s2, s3 = s * s, s * s * s
            pos[inside] = ((2 * s3 - 3 * s2 + 1) * p0 + (s3 - 2 * s2 + s) * v0 + (-2 * s3 + 3 * s2) * p1
                           + (s3 - s2) * v1)
            vel[inside] = ((6 * s2 - 6 * s) * p0 + (3 * s2 - 4 * s + 1) * v0 + (-6 * s2 + 6 * s) * p1
                           + (3 * s2 - 2 * s) * v1) / h
            uk, inv = np.unique(k, return_inverse=True)
            rel = Rotation.from_matrix(np.swapaxes(Rs[uk], -1, -2) @ Rs[uk + 1]).as_rotvec()  # body-frame step
            step = rel[inv] * s
            rot[inside] = Rs[k] @ Rotation.from_rotvec(step).as_matrix()
            omega[inside] = rel[inv] / h
        return pos, vel, rot, omega, shape

    def pose(self, t_s) -> tuple[np.ndarray, np.ndarray]:
        """``(position_m t.shape + (3,), R_df_a t.shape + (3, 3))``."""
        pos, _, rot, _, shape = self._evaluate(t_s)
        return pos.reshape(shape + (3,)), rot.reshape(shape + (3, 3))

    def position(self, t_s) -> np.ndarray:
        """Position in the anchor frame, ``t.shape + (3,)``, m."""
        pos, _, _, _, shape = self._evaluate(t_s)
        return pos.reshape(shape + (3,))

    def velocity(self, t_s) -> np.ndarray:
        """Velocity in the anchor frame, ``t.shape + (3,)``, m/s (the Hermite curve's derivative)."""
        _, vel, _, _, shape = self._evaluate(t_s)
        return vel.reshape(shape + (3,))

    def acceleration(self, t_s) -> np.ndarray:
        """Acceleration in the anchor frame, ``t.shape + (3,)``, m/s²: the velocity's central difference over 2 ms."""
        t = as_finite_array(t_s, "t_s")
        return (self.velocity(t + 1e-3) - self.velocity(t - 1e-3)) / 2e-3

    def angular_velocity_body(self, t_s) -> np.ndarray:
        """Body angular velocity, ``t.shape + (3,)``, rad/s (constant between samples, the slerp's rate)."""
        _, _, _, omega, shape = self._evaluate(t_s)
        return omega.reshape(shape + (3,))
