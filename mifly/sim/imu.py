"""The drone's IMU attitude stream on its own clock: truth + constant bias + linear yaw drift + white noise."""
from __future__ import annotations

import numpy as np

from mifly.frames import matrix_to_euler, wrap_angle
from mifly.imu import ImuLog
from mifly.sim.scenario import Scenario
from mifly.sim.trajectory import Trajectory
from mifly.validate import check_range

__all__ = ["simulate_imu"]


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
