"""The calibration record the localizer consumes (meanings in hw_docs/frames.md §7)."""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from mifly.core.frames import DEFAULT_MOUNTING, RADAR_NAMES
from mifly.core.validate import as_finite_array, check_range


@dataclass(frozen=True, eq=False)
class RadarCalibration:
    """Per-radar calibration.

    Attributes:
        rx_phase_offset_rad: measured Δφ minus geometric Δφ (subtracted by the localizer), rad.
        range_bias_m: measured range minus true range (subtracted), m.
        R_body_from_radar: (3, 3) mounting rotation, radar frame → body frame.
        lever_arm_m: (3,) radar origin in the body frame, m.
        latency_s: this radar's fixed frame latency not covered by the driver's stamp model (acquisition
            mid-point → stamp; hw_docs/frames.md §8), s; subtracted from the frame stamp.
    """

    rx_phase_offset_rad: float = 0.0
    range_bias_m: float = 0.0
    R_body_from_radar: np.ndarray = field(default_factory=lambda: np.eye(3))
    lever_arm_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    latency_s: float = 0.0

    def __post_init__(self):
        check_range(self.latency_s, "latency_s", -1.0, 1.0)
        check_range(self.rx_phase_offset_rad, "rx_phase_offset_rad", -np.pi, np.pi)
        check_range(self.range_bias_m, "range_bias_m", -10.0, 10.0)
        R = as_finite_array(self.R_body_from_radar, "R_body_from_radar", shape=(3, 3))
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise ValueError("R_body_from_radar must be a proper rotation matrix")
        object.__setattr__(self, "R_body_from_radar", R)
        object.__setattr__(self, "lever_arm_m", as_finite_array(self.lever_arm_m, "lever_arm_m", shape=(3,)))

    @classmethod
    def nominal(cls, radar: str) -> "RadarCalibration":
        """Identity calibration with the default mounting of ``radar`` ("H" or "V")."""
        if radar not in DEFAULT_MOUNTING:
            raise ValueError(f"radar must be one of {RADAR_NAMES}, got {radar!r}")
        R, arm = DEFAULT_MOUNTING[radar]
        return cls(R_body_from_radar=R.copy(), lever_arm_m=arm.copy())

    def to_dict(self) -> dict:
        return {
            "rx_phase_offset_rad": float(self.rx_phase_offset_rad),
            "range_bias_m": float(self.range_bias_m),
            "R_body_from_radar": self.R_body_from_radar.tolist(),
            "lever_arm_m": self.lever_arm_m.tolist(),
            "latency_s": float(self.latency_s),
        }

    @classmethod
    def from_dict(cls, d: dict) -> "RadarCalibration":
        return cls(**{k: d[k] for k in ("rx_phase_offset_rad", "range_bias_m", "R_body_from_radar", "lever_arm_m",
                                                "latency_s")
                      if k in d})


#: The IMU noise a calibration may carry (``Calibration.imu_noise``): the names of ``mifly.core.ekf.FilterConfig``'s
#: four IMU settings — gyro rad/s/√Hz, accelerometer m/s²/√Hz, gyro bias walk rad/s²/√Hz, accelerometer bias walk
#: m/s³/√Hz (hw_docs/fusion.md §3).
IMU_NOISE_NAMES = ("gyro_noise_density", "accel_noise_density", "gyro_bias_walk", "accel_bias_walk")


def _imu_noise(value) -> dict | None:
    if value is None:
        return None
    if not isinstance(value, dict):
        raise ValueError(f"imu_noise must be None or a mapping of {', '.join(IMU_NOISE_NAMES)}, got "
                         f"{type(value).__name__}")
    names = set(map(str, value))
    if names != set(IMU_NOISE_NAMES):
        wrong = sorted(names - set(IMU_NOISE_NAMES)) or sorted(set(IMU_NOISE_NAMES) - names)
        raise ValueError(f"imu_noise must hold exactly {', '.join(IMU_NOISE_NAMES)} ({wrong[0]}: "
                         f"{'unknown' if wrong[0] in names else 'missing'})")
    out = {}
    for name in IMU_NOISE_NAMES:
        v = value[name]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
            raise ValueError(f"imu_noise.{name} must be a finite number > 0, got {v!r}")
        out[name] = float(v)
    return out


@dataclass(frozen=True, eq=False)
class Calibration:
    """Everything the localizer needs to correct: per-radar terms, the IMU time offset and the anchor heading.

    Attributes:
        radars: {"H": RadarCalibration, "V": RadarCalibration}.
        imu_time_offset_s: what remains after the TIMESYNC mapping of the FC's attitude times to the host clock
            (the attitude for a fix at host time t is read at ``t + imu_time_offset_s`` on the mapped stream;
            frames.md §7), s — not the FC − host clock offset; radar latency is ``latency_s``.
        heading_deg: compass heading (degrees clockwise from north, the flight controller's yaw reference) of
            the anchor frame's +y axis; None where not calibrated (hw_docs/frames.md).
        imu_noise: the IMU's own noise densities and bias walks, ``{name: value}`` for the names of
            :data:`IMU_NOISE_NAMES` (identified by ``mifly calibrate imu``, used by method "ekf";
            hw_docs/fusion.md §3.2), or None where not identified.
    """

    radars: dict = field(default_factory=lambda: {n: RadarCalibration.nominal(n) for n in RADAR_NAMES})
    imu_time_offset_s: float = 0.0
    heading_deg: float | None = None
    imu_noise: dict | None = None

    def __post_init__(self):
        missing = [n for n in RADAR_NAMES if n not in self.radars]
        if missing:
            raise ValueError(f"radars must contain entries for {RADAR_NAMES}; missing {missing}")
        check_range(self.imu_time_offset_s, "imu_time_offset_s", -10.0, 10.0)
        if self.heading_deg is not None:
            check_range(self.heading_deg, "heading_deg", -360.0, 360.0)
        object.__setattr__(self, "imu_noise", _imu_noise(self.imu_noise))

    @classmethod
    def identity(cls) -> "Calibration":
        return cls()

    def to_dict(self) -> dict:
        """Plain data; ``imu_noise`` only when the calibration has one (a dict without it is the older layout)."""
        d = {"radars": {n: c.to_dict() for n, c in self.radars.items()},
             "imu_time_offset_s": float(self.imu_time_offset_s),
             "heading_deg": None if self.heading_deg is None else float(self.heading_deg)}
        if self.imu_noise is not None:
            d["imu_noise"] = dict(self.imu_noise)
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "Calibration":
        return cls(radars={n: RadarCalibration.from_dict(c) for n, c in d["radars"].items()},
                   imu_time_offset_s=d.get("imu_time_offset_s", 0.0), heading_deg=d.get("heading_deg"),
                   imu_noise=d.get("imu_noise"))
