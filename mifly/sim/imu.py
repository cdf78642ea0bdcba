"""The drone's IMU on its own clock: the attitude stream (truth + constant bias + linear yaw drift + white noise) and
the raw gyro and accelerometer samples (truth + bias + bias random walk + white noise) that method "ekf" fuses."""
from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from mifly.core.frames import matrix_to_euler, wrap_angle
from mifly.core.imu import ImuLog
from mifly.sim.scenario import Scenario
from mifly.sim.trajectory import Trajectory
from mifly.core.validate import check_range

if TYPE_CHECKING:  # the filter's package loads scipy.stats (~1 s); a process that only synthesizes frames skips it
    from mifly.core.ekf import InertialSamples

__all__ = ["simulate_imu", "InertialModel", "SimulatedInertial", "simulate_inertial"]


def simulate_imu(scenario: Scenario, trajectory: Trajectory, t_host_start_s: float,
                 t_host_end_s: float) -> ImuLog:
    """IMU samples covering host times ``[t_host_start_s, t_host_end_s]``.

    Samples sit on the IMU's grid ``k / rate_hz`` of its own clock, ``t_imu = t_host + scenario.imu_clock_offset_s``.
    Each holds roll, pitch, yaw of the true ``R_df^a`` at that instant plus ``bias_rad``, ``yaw_drift · t_host``
    and white noise ``noise_rad`` (none of these when ``scenario.noise_free``), angles wrapped to (−π, π].
    """
    check_range(t_host_start_s, "t_host_start_s")
    check_range(t_host_end_s, "t_host_end_s", t_host_start_s, None, lo_open=True)
    imu, off = scenario.imu, scenario.imu_clock_offset_s
    k0 = np.floor((t_host_start_s + off) * imu.rate_hz)
    k1 = np.ceil((t_host_end_s + off) * imu.rate_hz)
    t_imu = np.arange(k0, k1 + 1) / imu.rate_hz
    t_host = t_imu - off
    _, R = trajectory.pose(t_host)
    rpy = np.stack(matrix_to_euler(R), axis=-1)
    if not scenario.noise_free:
        rng = np.random.default_rng([int(scenario.seed), 0x1A1])
        rpy = rpy + np.asarray(imu.bias_rad) + imu.noise_rad * rng.standard_normal(rpy.shape)
        rpy[:, 2] += imu.yaw_drift_rad_per_s * t_host
    return ImuLog(t_s=t_imu, rpy_rad=wrap_angle(rpy))


@dataclass(frozen=True)
class InertialModel:
    """Raw gyro and accelerometer of the drone (body frame, hw_docs/fusion.md §2), on the IMU clock.

    Defaults are a consumer MEMS IMU on a multirotor, vibration included (about 3× a quiet datasheet figure).

    Attributes:
        rate_hz: sample rate, Hz.
        gyro_noise_density: white noise, rad/s/√Hz (per-sample σ = density·√rate).
        accel_noise_density: white noise, m/s²/√Hz.
        gyro_bias_sigma_rad_s, accel_bias_sigma_m_s2: σ of the turn-on bias per axis (drawn once per flight).
        gyro_bias_walk: bias random walk, rad/s²/√Hz; accel_bias_walk: m/s³/√Hz.
    """

    rate_hz: float = 400.0
    gyro_noise_density: float = 5e-4
    accel_noise_density: float = 4e-3
    gyro_bias_sigma_rad_s: float = float(np.deg2rad(0.5))
    accel_bias_sigma_m_s2: float = 0.05
    gyro_bias_walk: float = 2e-5
    accel_bias_walk: float = 2e-4

    def __post_init__(self):
        check_range(self.rate_hz, "rate_hz", 1.0, 10000.0)
        for name, hi in (("gyro_noise_density", 1.0), ("accel_noise_density", 10.0),
                         ("gyro_bias_sigma_rad_s", 1.0), ("accel_bias_sigma_m_s2", 10.0),
                         ("gyro_bias_walk", 1.0), ("accel_bias_walk", 10.0)):
            check_range(getattr(self, name), name, 0.0, hi)


@dataclass(frozen=True, eq=False)
class SimulatedInertial:
    """Output of :func:`simulate_inertial`.

    Attributes:
        samples: :class:`mifly.core.ekf.InertialSamples` (what the filter gets).
        gyro_bias_rad_s, accel_bias_m_s2: (N, 3) the true biases in each sample (for evaluation).
    """

    samples: InertialSamples
    gyro_bias_rad_s: np.ndarray
    accel_bias_m_s2: np.ndarray


def simulate_inertial(scenario: Scenario, trajectory: Trajectory, t_host_start_s: float, t_host_end_s: float,
                      model: InertialModel | None = None) -> SimulatedInertial:
    """Gyro and accelerometer samples covering host times ``[t_host_start_s, t_host_end_s]``.

    Samples sit on the grid ``k / model.rate_hz`` of the IMU clock, ``t_imu = t_host + scenario.imu_clock_offset_s``
    (as :func:`simulate_imu`). Each is the true body rate ``ω`` (``Ṙ = R[ω]×``) and specific force
    ``f = Rᵀ (a − g_a)``, ``g_a = (0, 0, −9.81)`` (a level hovering drone reads +9.81 on body z), plus a turn-on bias,
    a bias random walk and white noise (none of these when ``scenario.noise_free``). Seeded by ``scenario.seed``.
    """
    from mifly.core.ekf import GRAVITY_M_S2, InertialSamples

    model = InertialModel() if model is None else model
    if not isinstance(model, InertialModel):
        raise ValueError(f"model must be an InertialModel, got {type(model).__name__}")
    check_range(t_host_start_s, "t_host_start_s")
    check_range(t_host_end_s, "t_host_end_s", t_host_start_s, None, lo_open=True)
    off = scenario.imu_clock_offset_s
    k0 = np.floor((t_host_start_s + off) * model.rate_hz)
    k1 = np.ceil((t_host_end_s + off) * model.rate_hz)
    t_imu = np.arange(k0, k1 + 1) / model.rate_hz
    t_host = t_imu - off
    _, R = trajectory.pose(t_host)
    gyro = trajectory.angular_velocity_body(t_host)
    accel = np.einsum("nji,nj->ni", R, trajectory.acceleration(t_host) + np.array([0.0, 0.0, GRAVITY_M_S2]))
    n = t_imu.shape[0]
    bg = np.zeros((n, 3))
    ba = np.zeros((n, 3))
    if not scenario.noise_free:
        rng = np.random.default_rng([int(scenario.seed), 0x1A2])
        dt = 1.0 / model.rate_hz
        bg = model.gyro_bias_sigma_rad_s * rng.standard_normal(3) + np.cumsum(
            model.gyro_bias_walk * np.sqrt(dt) * rng.standard_normal((n, 3)), axis=0)
        ba = model.accel_bias_sigma_m_s2 * rng.standard_normal(3) + np.cumsum(
            model.accel_bias_walk * np.sqrt(dt) * rng.standard_normal((n, 3)), axis=0)
        root_rate = np.sqrt(model.rate_hz)
        gyro = gyro + bg + model.gyro_noise_density * root_rate * rng.standard_normal((n, 3))
        accel = accel + ba + model.accel_noise_density * root_rate * rng.standard_normal((n, 3))
    return SimulatedInertial(samples=InertialSamples(t_s=t_imu, gyro_rad_s=gyro, accel_m_s2=accel),
                             gyro_bias_rad_s=bg, accel_bias_m_s2=ba)
