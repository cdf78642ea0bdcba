"""The filter's settings: :class:`FilterConfig` (noise densities, initial σ, measurement σ floors, the attitude
source's use, gating and re-initialization; validated on construction, units in the names) and the method's name.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mifly.core.validate import as_finite_array, check_range

__all__ = ["FilterConfig", "METHOD"]

#: The method's name (beside the single-shot localizer's "mifly" and "baseline").
METHOD = "ekf"


@dataclass(frozen=True)
class FilterConfig:
    """Noise model and logic of :class:`ImuRadarFilter` (units in the names; hw_docs/fusion.md §3).

    Attributes:
        gyro_noise_density: white gyro noise, rad/s/√Hz.
        accel_noise_density: white accelerometer noise, m/s²/√Hz.
        gyro_bias_walk: gyro bias random walk, rad/s²/√Hz.
        accel_bias_walk: accelerometer bias random walk, m/s³/√Hz.
        init_position_sigma_m: floor added to the initial fix's position σ, m.
        init_velocity_sigma_m_s: initial velocity σ (the velocity starts at zero unless given), m/s.
        init_attitude_sigma_rad: initial attitude σ per axis, rad.
        init_gyro_bias_sigma_rad_s, init_accel_bias_sigma_m_s2: initial bias σ per axis.
        range_sigma_floor_m, sin_sigma_floor: added in quadrature to each observation's own σ (model error).
        measurement_variance_scale: multiplies each observation's own variances (CRB-style → actual).
        use_radial_velocity: also use the Doppler range rate of observations that carry one.
        radial_velocity_sigma_m_s: its σ, m/s.
        attitude_axes: what the attitude source (the flight controller) is used for: "full" (its whole attitude)
            or "yaw" (heading only; roll and pitch are then observable from the accelerometer and the radars, but
            weakly — a tilt error and a horizontal accelerometer bias look alike until the drone turns).
        attitude_sigma_rad: (3,) σ of the attitude source's white error about body x, y, z, rad ("yaw" uses the
            last).
        attitude_bias_sigma_rad: (3,) prior σ of the attitude source's slowly varying bias β (a state; a rotation
            about the anchor frame's x, y, z applied to the true attitude), rad. Its z part, the heading bias, is
            unobservable (hw_docs/fusion.md §5): its σ stays in the covariance, as it should.
        attitude_bias_walk: random walk of β, rad/√s.
        attitude_period_s: the attitude source is applied at most this often (batch runs), s.
        gate_probability: chi-square gate: an innovation beyond this quantile of its distribution is rejected.
        init_pair_dt_s: (re-)initialization needs an H and a V observation this close in time, s.
        max_coast_s: with no accepted radar update for this long the output is flagged invalid and the next
            pair re-initializes position and velocity, s.
        reinit_after_rejections: this many consecutive gated-out radar observations re-initialize too.
        max_imu_dt_s: a longer interval between IMU samples resets the filter (it cannot be integrated), s.
        max_lag_s: an observation this much older than the filter time is still applied (against the state moved
            back along v and ω); older ones are refused, s.
    """

    gyro_noise_density: float = 5e-4
    accel_noise_density: float = 4e-3
    gyro_bias_walk: float = 2e-5
    accel_bias_walk: float = 2e-4
    init_position_sigma_m: float = 0.02
    init_velocity_sigma_m_s: float = 1.0
    init_attitude_sigma_rad: float = float(np.deg2rad(1.0))
    init_gyro_bias_sigma_rad_s: float = float(np.deg2rad(1.0))
    init_accel_bias_sigma_m_s2: float = 0.1
    range_sigma_floor_m: float = 0.003
    sin_sigma_floor: float = 0.002
    measurement_variance_scale: float = 1.5
    use_radial_velocity: bool = True
    radial_velocity_sigma_m_s: float = 0.05
    attitude_axes: str = "full"
    attitude_sigma_rad: tuple = (float(np.deg2rad(0.3)),) * 3
    attitude_bias_sigma_rad: tuple = (float(np.deg2rad(0.5)),) * 3
    attitude_bias_walk: float = 2e-4
    attitude_period_s: float = 0.05
    gate_probability: float = 0.9999
    init_pair_dt_s: float = 0.03
    max_coast_s: float = 2.0
    reinit_after_rejections: int = 10
    max_imu_dt_s: float = 0.05
    max_lag_s: float = 0.1

    def __post_init__(self):
        positive = {
            "gyro_noise_density": (0.0, 1.0), "accel_noise_density": (0.0, 10.0), "gyro_bias_walk": (0.0, 1.0),
            "accel_bias_walk": (0.0, 10.0), "init_position_sigma_m": (0.0, 10.0),
            "init_velocity_sigma_m_s": (0.0, 50.0), "init_attitude_sigma_rad": (0.0, 3.2),
            "init_gyro_bias_sigma_rad_s": (0.0, 1.0), "init_accel_bias_sigma_m_s2": (0.0, 10.0),
            "range_sigma_floor_m": (0.0, 1.0), "sin_sigma_floor": (0.0, 1.0),
            "measurement_variance_scale": (0.0, 1e4), "radial_velocity_sigma_m_s": (0.0, 10.0),
            "attitude_period_s": (0.0, 10.0), "init_pair_dt_s": (0.0, 1.0), "max_coast_s": (0.0, 60.0),
            "max_imu_dt_s": (0.0, 10.0), "max_lag_s": (0.0, 10.0), "attitude_bias_walk": (0.0, 1.0),
        }
        for name, (lo, hi) in positive.items():
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise ValueError(f"{name} must be a number, got {v!r}")
            check_range(v, name, lo, hi, lo_open=True)
        check_range(self.gate_probability, "gate_probability", 0.0, 1.0, lo_open=True, hi_open=True)
        if self.attitude_axes not in ("yaw", "full"):
            raise ValueError(f"attitude_axes must be 'yaw' or 'full', got {self.attitude_axes!r}")
        if not isinstance(self.use_radial_velocity, bool):
            raise ValueError(f"use_radial_velocity must be a bool, got {self.use_radial_velocity!r}")
        r = self.reinit_after_rejections
        if isinstance(r, bool) or not isinstance(r, int) or not 1 <= r <= 10_000:
            raise ValueError(f"reinit_after_rejections must be an integer within [1, 10000], got {r!r}")
        for name in ("attitude_sigma_rad", "attitude_bias_sigma_rad"):
            att = as_finite_array(getattr(self, name), name, shape=(3,))
            if np.any(att <= 0) or np.any(att > 3.2):
                raise ValueError(f"{name} must lie within (0, 3.2] rad per axis, got {att.tolist()}")
            object.__setattr__(self, name, tuple(float(x) for x in att))
