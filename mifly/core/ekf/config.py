"""The filter's settings: :class:`FilterConfig` (noise densities, initial σ, measurement σ floors, the attitude
source's use, gating and re-initialization; validated on construction, units in the names) and the method's name.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from mifly.core.validate import as_finite_array, check_range

__all__ = ["FilterConfig", "METHOD", "IMU_NOISE_FIELDS", "imu_noise_config", "with_overrides"]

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
        radial_velocity_sigma_m_s: its σ for an observation that carries no variance of its own, m/s.
        radial_velocity_sigma_floor_m_s: added in quadrature to an observation's own Doppler σ (its
            ``var_radial_velocity_m2_s2`` times ``measurement_variance_scale``), m/s.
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
        consistency_window: the consistency monitor judges the last this many radar updates, accepted and
            rejected (:mod:`mifly.core.ekf.consistency`; 100 is 1 s of two radars at 50 Hz).
        consistency_probability: two-sided probability of its chi-square bounds on the window's mean NIS.
        consistency_min_updates: it gives a verdict once the window holds this many updates ("unknown" before).
        consistency_bias_test: it also tests the window's whitened innovations for a persistent error (the
            innovation-bias test, which sees a state covariance too small where the NIS cannot); False: NIS alone.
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
    radial_velocity_sigma_floor_m_s: float = 0.05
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
    consistency_window: int = 100
    consistency_probability: float = 0.99
    consistency_min_updates: int = 20
    consistency_bias_test: bool = True

    def __post_init__(self):
        positive = {
            "gyro_noise_density": (0.0, 1.0), "accel_noise_density": (0.0, 10.0), "gyro_bias_walk": (0.0, 1.0),
            "accel_bias_walk": (0.0, 10.0), "init_position_sigma_m": (0.0, 10.0),
            "init_velocity_sigma_m_s": (0.0, 50.0), "init_attitude_sigma_rad": (0.0, 3.2),
            "init_gyro_bias_sigma_rad_s": (0.0, 1.0), "init_accel_bias_sigma_m_s2": (0.0, 10.0),
            "range_sigma_floor_m": (0.0, 1.0), "sin_sigma_floor": (0.0, 1.0),
            "measurement_variance_scale": (0.0, 1e4), "radial_velocity_sigma_m_s": (0.0, 10.0),
            "radial_velocity_sigma_floor_m_s": (0.0, 10.0),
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
        for name in ("use_radial_velocity", "consistency_bias_test"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be a bool, got {getattr(self, name)!r}")
        r = self.reinit_after_rejections
        if isinstance(r, bool) or not isinstance(r, int) or not 1 <= r <= 10_000:
            raise ValueError(f"reinit_after_rejections must be an integer within [1, 10000], got {r!r}")
        for name, hi in (("consistency_window", 100_000), ("consistency_min_updates", self.consistency_window)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= hi:
                raise ValueError(f"{name} must be an integer within [1, {hi}], got {v!r}")
        check_range(self.consistency_probability, "consistency_probability", 0.0, 1.0, lo_open=True, hi_open=True)
        for name in ("attitude_sigma_rad", "attitude_bias_sigma_rad"):
            att = as_finite_array(getattr(self, name), name, shape=(3,))
            if np.any(att <= 0) or np.any(att > 3.2):
                raise ValueError(f"{name} must lie within (0, 3.2] rad per axis, got {att.tolist()}")
            object.__setattr__(self, name, tuple(float(x) for x in att))


#: The IMU's noise settings (the ``imu:`` block of an IMU noise file), with their units and upper limits.
IMU_NOISE_FIELDS = {"gyro_noise_density": ("rad/s/√Hz", 1.0), "accel_noise_density": ("m/s²/√Hz", 10.0),
                    "gyro_bias_walk": ("rad/s²/√Hz", 1.0), "accel_bias_walk": ("m/s³/√Hz", 10.0)}


def imu_noise_config(doc, base: FilterConfig | None = None, where: str = "imu noise") -> FilterConfig:
    """``base`` (default ``FilterConfig()``) with the IMU's own noise settings from an already-parsed document
    (hw_docs/fusion.md §3.1: how to read them off a datasheet or an Allan-variance plot)::

        imu:
          gyro_noise_density: 2.4e-4     # rad/s/√Hz
          accel_noise_density: 1.8e-3    # m/s²/√Hz
          gyro_bias_walk: 2.0e-5         # rad/s²/√Hz
          accel_bias_walk: 2.0e-4        # m/s³/√Hz
          source: "BMI088 datasheet ×2 for vibration"   # optional, free text

    All four numbers are required (a missing one would silently be the simulator's). The ``imu:`` level may be
    left out. Raises ValueError ``"<where>: imu.<name>: …"`` naming the parameter.
    """
    base = FilterConfig() if base is None else base
    if not isinstance(base, FilterConfig):
        raise ValueError(f"base must be a FilterConfig, got {type(base).__name__}")
    block = doc.get("imu", doc) if isinstance(doc, dict) else doc
    if not isinstance(doc, dict) or (isinstance(doc, dict) and "imu" in doc and set(doc) != {"imu"}):
        extra = sorted(set(map(str, doc)) - {"imu"}) if isinstance(doc, dict) else []
        raise ValueError(f"{where}: " + (f"{extra[0]}: unknown field (allowed: imu)" if extra else
                                         "expected a mapping with an 'imu:' block"))
    if not isinstance(block, dict):
        raise ValueError(f"{where}: imu: must be a mapping of {', '.join(IMU_NOISE_FIELDS)}")
    unknown = sorted(set(map(str, block)) - set(IMU_NOISE_FIELDS) - {"source"})
    if unknown:
        raise ValueError(f"{where}: imu.{unknown[0]}: unknown field (allowed: {', '.join(IMU_NOISE_FIELDS)}, "
                         "source)")
    values = {}
    for name, (unit, hi) in IMU_NOISE_FIELDS.items():
        if name not in block:
            raise ValueError(f"{where}: imu.{name}: missing ({unit}; hw_docs/fusion.md §3.1 says how to read it "
                             "off the IMU's datasheet or an Allan-variance plot)")
        v = block[name]
        ok = isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v) and 0 < v <= hi
        if not ok:
            raise ValueError(f"{where}: imu.{name}: must be a finite number > 0 and <= {hi:g} ({unit}), got {v!r}")
        values[name] = float(v)
    if "source" in block and not isinstance(block["source"], str):
        raise ValueError(f"{where}: imu.source: must be text, got {block['source']!r}")
    return replace(base, **values)


def with_overrides(config: FilterConfig, overrides: dict | None) -> tuple[FilterConfig, bool]:
    """``(config with the fields of overrides set, whether one of them is an IMU noise field)`` — the
    ``--filter-param`` settings of ``run``/``rehearse``/``localize``; ValueError (FilterConfig's, naming the
    field) for a value it refuses, TypeError for a name that is not a field."""
    if not overrides:
        return config, False
    return replace(config, **overrides), bool(set(overrides) & set(IMU_NOISE_FIELDS))
