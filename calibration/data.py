"""What the calibration solve consumes: per-step radar observation series, FC attitude samples, tape readings.

Shapes and units are on each class. Data flows frames → :class:`RadarSeries` (via the localizer's own DSP,
identity calibration) and MAVLink attitude → :class:`AttitudeSeries`; a :class:`BenchStep` is one recording of the
procedure in hw_docs/calibration.md (one tripod station).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mifly.core.frames import RADAR_NAMES, rot_z, wrap_angle
from mifly.core.validate import as_finite_array, check_range

__all__ = ["RadarSeries", "AttitudeSeries", "BenchStep", "frd_ned_to_body_enu", "body_enu_to_frd_ned",
           "FRD_FROM_BODY", "anchor_from_enu"]

#: Our body frame (x right, y forward, z up) → the flight controller's FRD; the same matrix maps ENU → NED.
FRD_FROM_BODY = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])


def frd_ned_to_body_enu(R_frd_ned: np.ndarray) -> np.ndarray:
    """Flight-controller attitude (body FRD → NED, (..., 3, 3)) → ours: body (right-forward-up) → ENU."""
    R = np.asarray(R_frd_ned, dtype=float)
    return FRD_FROM_BODY.T @ R @ FRD_FROM_BODY


def body_enu_to_frd_ned(R_body_enu: np.ndarray) -> np.ndarray:
    """Inverse of :func:`frd_ned_to_body_enu`."""
    R = np.asarray(R_body_enu, dtype=float)
    return FRD_FROM_BODY @ R @ FRD_FROM_BODY.T


def anchor_from_enu(heading_deg: float) -> np.ndarray:
    """``R_enu^a`` (3, 3): ENU coordinates → anchor frame, for an anchor whose +y axis has compass heading
    ``heading_deg`` (clockwise from north). ``R_df^a = anchor_from_enu(h) @ R_df^enu``."""
    return rot_z(math.radians(float(heading_deg)))


@dataclass(frozen=True, eq=False)
class RadarSeries:
    """One radar's observations over a step, uncalibrated.

    Attributes:
        t_s: (K,) observation times on the host clock: each frame's stamp referred to its sampling centroid
            (``timestamp_s − Δ``, frames.md §8, as the localizer reports them with an identity calibration), s.
        range_m: (K,) measured range (range bias included), m.
        dphi_rad: (K,) measured RX phase difference arg(X_RX1·conj(X_RX2)) (phase offset included), rad.
        var_range_m2: (K,) range variance from the DSP, m².
        var_dphi_rad2: (K,) phase-difference variance from the DSP, rad².
        sin_per_rad: λ / (2π d): direction cosine per radian of phase difference (frames.md §5.2).
        rejected: frames the DSP refused (no anchor seen), count.
    """

    t_s: np.ndarray
    range_m: np.ndarray
    dphi_rad: np.ndarray
    var_range_m2: np.ndarray
    var_dphi_rad2: np.ndarray
    sin_per_rad: float
    rejected: int = 0

    def __post_init__(self):
        t = as_finite_array(self.t_s, "t_s", shape=(None,))
        k = t.shape[0]
        for name in ("range_m", "dphi_rad", "var_range_m2", "var_dphi_rad2"):
            a = as_finite_array(getattr(self, name), name, shape=(k,))
            if name.startswith("var") and np.any(a <= 0):
                raise ValueError(f"{name} must be > 0")
            object.__setattr__(self, name, a)
        object.__setattr__(self, "t_s", t)
        object.__setattr__(self, "dphi_rad", wrap_angle(self.dphi_rad))
        check_range(self.sin_per_rad, "sin_per_rad", 0.0, 10.0, lo_open=True)

    def __len__(self) -> int:
        return int(self.t_s.shape[0])

    def subset(self, mask: np.ndarray) -> "RadarSeries":
        return RadarSeries(self.t_s[mask], self.range_m[mask], self.dphi_rad[mask], self.var_range_m2[mask],
                           self.var_dphi_rad2[mask], self.sin_per_rad, self.rejected)


@dataclass(frozen=True, eq=False)
class AttitudeSeries:
    """Flight-controller attitude samples.

    Attributes:
        t_s: (N,) strictly increasing sample times: the FC's ``time_boot_ms`` mapped to the host clock through
            TIMESYNC exactly as the live pipeline maps them (:func:`calibration.observe.map_fc_times`), s.
        t_host_s: (N,) host monotonic time each sample arrived, s.
        R_body_enu: (N, 3, 3) attitude, our body frame → ENU (from ATTITUDE_QUATERNION via
            :func:`frd_ned_to_body_enu`).
        fc_time_quantum_s: the resolution of the FC's own times before the mapping (1 ms for ``time_boot_ms``;
            0 = exact), s.
    """

    t_s: np.ndarray
    t_host_s: np.ndarray
    R_body_enu: np.ndarray
    fc_time_quantum_s: float = 0.0

    def __post_init__(self):
        t = as_finite_array(self.t_s, "t_s", shape=(None,))
        if t.shape[0] < 2 or np.any(np.diff(t) <= 0):
            raise ValueError("t_s must hold at least 2 strictly increasing samples")
        object.__setattr__(self, "t_s", t)
        object.__setattr__(self, "t_host_s", as_finite_array(self.t_host_s, "t_host_s", shape=t.shape))
        R = as_finite_array(self.R_body_enu, "R_body_enu", shape=(t.shape[0], 3, 3))
        object.__setattr__(self, "R_body_enu", R)
        check_range(self.fc_time_quantum_s, "fc_time_quantum_s", 0.0, 1.0)

    def __len__(self) -> int:
        return int(self.t_s.shape[0])


@dataclass(frozen=True, eq=False)
class BenchStep:
    """One recording of the bench procedure (one tripod station).

    Attributes:
        name: label (e.g. the recording's file name).
        radars: {"H": RadarSeries, "V": RadarSeries}.
        attitude: AttitudeSeries.
        tape_distance_m: tape-measured distance anchor phase centre → drone reference point, with the drone
            still, m; None if not measured.
        on_axis: the drone's reference point was placed on the anchor's normal axis (x_a = 0, tape-checked).
    """

    name: str
    radars: dict
    attitude: AttitudeSeries
    tape_distance_m: float | None = None
    on_axis: bool = False

    def __post_init__(self):
        if not isinstance(self.radars, dict) or set(self.radars) != set(RADAR_NAMES) or not all(
                isinstance(v, RadarSeries) for v in self.radars.values()):
            raise ValueError(f"radars must map {RADAR_NAMES} to RadarSeries")
        if not isinstance(self.attitude, AttitudeSeries):
            raise ValueError("attitude must be an AttitudeSeries")
        if self.tape_distance_m is not None:
            check_range(self.tape_distance_m, "tape_distance_m", 0.1, 50.0)
        if not isinstance(self.on_axis, (bool, np.bool_)):
            raise ValueError(f"on_axis must be a bool, got {self.on_axis!r}")
