"""The filter's error state and records.

Error state (``STATE_DIM`` = 18): ``δx = [δp (0:3), δv (3:6), δθ (6:9), δb_g (9:12), δb_a (12:15), δβ (15:18)]``
(m, m/s, rad body frame, rad/s, m/s², rad) with ``R_true = R · Exp(δθ)``; the slices ``_P … _BT`` index it and
``_skew``, ``_exp``, ``_log`` are the rotation maps it uses. Records: :class:`InertialSamples` (the gyro and
accelerometer samples the filter takes), :class:`FilterState` (the estimate at one instant),
:class:`UpdateResult` (one measurement's outcome), :class:`FilterTrack` (a run, one row per IMU sample).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from mifly.core.ekf.consistency import OVERCONFIDENT
from mifly.core.validate import as_finite_array

__all__ = ["FilterState", "FilterTrack", "InertialSamples", "UpdateResult", "GRAVITY_M_S2", "STATE_DIM"]

#: Standard gravity, m/s²; the anchor frame's gravity vector is ``(0, 0, −GRAVITY_M_S2)``.
GRAVITY_M_S2 = 9.81
#: Error-state dimension.
STATE_DIM = 18
_P, _V, _TH, _BG, _BA, _BT = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12), slice(12, 15), slice(15, 18)


def _skew(w: np.ndarray) -> np.ndarray:
    """``[w]×`` (3, 3) for w (3,)."""
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def _exp(phi: np.ndarray) -> np.ndarray:
    """Rotation matrix ``Exp(φ)`` of a rotation vector (3,) (Rodrigues)."""
    angle = float(np.linalg.norm(phi))
    K = _skew(phi)
    if angle < 1e-8:
        return np.eye(3) + K + 0.5 * K @ K
    return np.eye(3) + (math.sin(angle) / angle) * K + ((1.0 - math.cos(angle)) / angle ** 2) * K @ K


def _log(R: np.ndarray) -> np.ndarray:
    """Rotation vector (3,) of a rotation matrix."""
    return Rotation.from_matrix(R).as_rotvec()


# ---------------------------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class InertialSamples:
    """Raw gyro and accelerometer samples on the IMU clock (body frame ``df``, hw_docs/frames.md §3).

    Attributes:
        t_s: (N,) strictly increasing sample times on the IMU clock, s.
        gyro_rad_s: (N, 3) angular rate ``ω`` with ``dR_df^a/dt = R_df^a [ω]×``, rad/s.
        accel_m_s2: (N, 3) specific force ``f = Rᵀ (a − g_a)``, m/s² (a level drone at rest reads (0, 0, +g)).
    """

    t_s: np.ndarray
    gyro_rad_s: np.ndarray
    accel_m_s2: np.ndarray

    def __post_init__(self):
        t = as_finite_array(self.t_s, "t_s", shape=(None,))
        if t.shape[0] < 2:
            raise ValueError(f"t_s must hold at least 2 samples, got {t.shape[0]}")
        if np.any(np.diff(t) <= 0):
            raise ValueError("t_s must be strictly increasing")
        object.__setattr__(self, "t_s", t)
        object.__setattr__(self, "gyro_rad_s", as_finite_array(self.gyro_rad_s, "gyro_rad_s", shape=(t.shape[0], 3)))
        object.__setattr__(self, "accel_m_s2", as_finite_array(self.accel_m_s2, "accel_m_s2", shape=(t.shape[0], 3)))

    def __len__(self) -> int:
        return int(self.t_s.shape[0])


@dataclass(frozen=True, eq=False)
class FilterState:
    """The filter's estimate at one instant.

    Attributes:
        t_s: IMU-clock time, s.
        position_m, velocity_m_s: (3,) drone in the anchor frame, m and m/s.
        R_df_a: (3, 3) attitude body → anchor; quat_wxyz: (4,) the same, Hamilton scalar-first, w ≥ 0.
        gyro_bias_rad_s, accel_bias_m_s2: (3,) estimated biases (body frame).
        attitude_source_bias_rad: (3,) estimated bias β of the attitude source (anchor frame), rad.
        covariance: (18, 18) of the error state ``[δp, δv, δθ, δb_g, δb_a, δβ]`` (m, m/s, rad body frame, rad/s,
            m/s², rad).
        valid: initialized and not coasting beyond ``max_coast_s``.
        consistency: the consistency monitor's verdict on the covariance (a
            :class:`mifly.core.ekf.consistency.ConsistencyVerdict`: state, windowed NIS, innovation bias, bounds,
            reason), or None.
    """

    t_s: float
    position_m: np.ndarray
    velocity_m_s: np.ndarray
    R_df_a: np.ndarray
    quat_wxyz: np.ndarray
    gyro_bias_rad_s: np.ndarray
    accel_bias_m_s2: np.ndarray
    attitude_source_bias_rad: np.ndarray
    covariance: np.ndarray
    valid: bool
    consistency: object = None

    @property
    def trusted(self) -> bool:
        """Valid and its covariance not flagged overconfident by the consistency monitor (else a consumer falls
        back to single-shot fixes, hw_docs/fusion.md §9)."""
        return bool(self.valid and (self.consistency is None or self.consistency.trusted))


@dataclass(frozen=True)
class UpdateResult:
    """Outcome of one measurement.

    Attributes:
        t_s: IMU-clock time it was applied at, s.
        source: "H", "V" (radar) or "attitude".
        accepted: whether it changed the state (an initialization counts).
        nis: normalised innovation squared (NaN when not computed).
        reason: "" when accepted, else why not ("gated: …", "not initialized: …", "stale: …").
        initialized: this measurement (re-)initialized the filter.
        dof: the rows ``nis`` was computed over (0 when not computed).
        rows: a radar update's rows by name ("range", "sin", "doppler"; empty for the attitude).
        row_nis: each row's own ``y_i² / S_ii`` (innovation squared over its predicted variance: 1 on average when
            that row's noise model is right), in the order of ``rows`` (of the innovation for the attitude).
        whitened: the whitened innovation ``L⁻¹ y`` (``S = L Lᵀ``, Cholesky, rows in that order): N(0, I) and white
            over successive updates when the filter's model is right (the consistency monitor's bias test).
    """

    t_s: float
    source: str
    accepted: bool
    nis: float = float("nan")
    reason: str = ""
    initialized: bool = False
    dof: int = 0
    rows: tuple = ()
    row_nis: tuple = ()
    whitened: tuple = ()


@dataclass(frozen=True, eq=False)
class FilterTrack:
    """Output of :meth:`ImuRadarFilter.run`, one row per IMU sample (IMU rate).

    Attributes:
        t_s: (N,) IMU-clock times, s.
        position_m, velocity_m_s: (N, 3); R_df_a: (N, 3, 3); quat_wxyz: (N, 4); gyro_bias_rad_s,
            accel_bias_m_s2, attitude_source_bias_rad: (N, 3) — NaN before the first initialization.
        covariance: (N, 18, 18) error-state covariance (NaN before initialization).
        valid: (N,) bool — initialized and not coasting beyond ``max_coast_s`` (never a stale pose as new).
        updates: [UpdateResult] of every radar observation and attitude measurement, in time order.
        nodes: the forward pass's nodes for the smoother (``mifly.core.ekf.smoother.SmootherNodes``) when run with
            ``keep_smoother_data=True``, else None.
        node_index: (N,) int, the node each row's estimate is (−1 before initialization), or None.
        consistency: (N,) int8, the consistency monitor's state at each row, an index into
            :data:`mifly.core.ekf.consistency.CONSISTENCY_STATES` (0 consistent, 1 overconfident, 2 underconfident,
            3 unknown), or None (a track made without the monitor).
        nis_window: (N,) the monitor's windowed mean NIS per degree of freedom at each row (NaN before any radar
            update), or None.
        verdicts: the monitor's :class:`~mifly.core.ekf.consistency.ConsistencyVerdict` after each radar update it
            took, in time order (reasons in words); verdict_index: (N,) int, the one in force at each row (−1 before
            the first), or None.
    """

    t_s: np.ndarray
    position_m: np.ndarray
    velocity_m_s: np.ndarray
    R_df_a: np.ndarray
    quat_wxyz: np.ndarray
    gyro_bias_rad_s: np.ndarray
    accel_bias_m_s2: np.ndarray
    attitude_source_bias_rad: np.ndarray
    covariance: np.ndarray
    valid: np.ndarray
    updates: list = field(default_factory=list)
    nodes: object = None
    node_index: np.ndarray | None = None
    consistency: np.ndarray | None = None
    nis_window: np.ndarray | None = None
    verdicts: list | None = None
    verdict_index: np.ndarray | None = None

    def position_sigma_m(self) -> np.ndarray:
        """(N,) ``√trace`` of the position covariance, m."""
        return np.sqrt(np.trace(self.covariance[:, _P, _P], axis1=1, axis2=2))

    def trusted(self) -> np.ndarray:
        """(N,) bool: valid and not flagged overconfident by the consistency monitor — where False on a valid row,
        the covariance is smaller than the errors and a consumer falls back to single-shot fixes
        (hw_docs/fusion.md §9). Without the monitor's states, ``valid``."""
        if self.consistency is None:
            return self.valid.copy()
        return self.valid & (self.consistency != OVERCONFIDENT)

    def consistency_reason(self, k: int) -> str:
        """The monitor's verdict at row ``k`` in words ("" without the monitor or before its first verdict)."""
        if self.verdicts is None or self.verdict_index is None:
            return ""
        i = int(self.verdict_index[k])
        return self.verdicts[i].reason if i >= 0 else ""
