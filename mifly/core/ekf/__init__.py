"""Method "ekf": an error-state (multiplicative) Kalman filter over the IMU with the radars' observations as
measurements — a separate method beside the single-shot localizer (hw_docs/fusion.md).

Nominal state: position ``p`` and velocity ``v`` of the drone in the anchor frame (m, m/s), attitude ``R = R_df^a``
(body → anchor, also given as a Hamilton scalar-first quaternion; hw_docs/frames.md §4), gyro bias ``b_g`` (rad/s)
and accelerometer bias ``b_a`` (m/s², both body frame), and the attitude source's bias ``β`` (rad, anchor frame:
the flight controller reports ``Exp(β) R_true``; its z component is the heading bias). Error state (18,):
``δx = [δp (0:3), δv (3:6), δθ (6:9), δb_g (9:12), δb_a (12:15), δβ (15:18)]`` with ``R_true = R · Exp(δθ)``
(a body-frame attitude error).

* Propagation per IMU sample: ``ω = ω_m − b_g``, ``a = f_m − b_a`` (specific force, body frame: a level hovering
  drone reads ``+g`` on body z), ``ṗ = v``, ``v̇ = R a + g_a`` with ``g_a = (0, 0, −g)`` (z_a is up), ``Ṙ = R[ω]×``.
* Radar measurement, per observation at its own time stamp (no pairing): the vector from radar i to the anchor
  in the body frame is ``d = −Rᵀ p − l_i`` (anchor at the origin of ``a``, lever arm ``l_i``), and the radar
  measures ``r = |d|`` and ``s = b_i · d / |d|`` (frames.md §5.1, the model of :mod:`mifly.core.geometry`), optionally
  also the Doppler range rate ``ṙ = u · ḋ``, whose variance comes from the observation's own SNR and the chirp
  (:mod:`~mifly.core.ekf.doppler`).
* Attitude measurement (optional): the flight controller's attitude, the heading reference — yaw about the
  anchor's vertical is unobservable from the gyro and the radars alone (rotating the drone and its position about
  the vertical through the anchor changes no radar measurement).
* Innovation gating: an observation whose normalised innovation squared exceeds the chi-square quantile
  ``gate_probability`` for its dimension is rejected; a run of rejections or a long gap re-initializes.
* Consistency monitor: the radar updates' NIS over a sliding window against the chi-square bounds of the window's
  degrees of freedom, and the same window's whitened innovations tested for a persistent error, say whether the
  covariance is to be trusted ("consistent", "overconfident" — then a consumer falls back to single-shot fixes —,
  "underconfident", "unknown"); :mod:`~mifly.core.ekf.consistency`.

Times are on the IMU clock (hw_docs/frames.md §7–8): a radar observation at ``t_s`` (host clock; the localizer's
``observe`` has already removed the radar's ``latency_s``, so it is the acquisition instant) is applied at
``t_s + imu_time_offset_s``.

The package: :mod:`~mifly.core.ekf.config` (:class:`FilterConfig`, the noise model and logic),
:mod:`~mifly.core.ekf.state` (the error state's layout, its rotation maps, and the records: :class:`InertialSamples`
in, :class:`FilterState`, :class:`UpdateResult`, :class:`FilterTrack` out), :mod:`~mifly.core.ekf.measurements`
(the radar and yaw measurement models with their Jacobians) and :mod:`~mifly.core.ekf.imu_radar_filter`
(:class:`ImuRadarFilter`: propagation, updates, gating, (re-)initialization, the batch run),
:mod:`~mifly.core.ekf.consistency` (the consistency monitor, NIS and NEES), :mod:`~mifly.core.ekf.doppler` (the
Doppler row's variance) and :mod:`~mifly.core.ekf.smoother` (the RTS smoother).
"""
from mifly.core.ekf.config import IMU_NOISE_FIELDS, METHOD, FilterConfig, imu_noise_config, with_overrides
from mifly.core.ekf.consistency import (CONSISTENCY_STATES, ConsistencyMonitor, ConsistencyVerdict,
                                        consistency_verdict, nees, nees_verdict)
from mifly.core.ekf.doppler import doppler_velocity_crb, doppler_velocity_variance, with_doppler_variance
from mifly.core.ekf.imu_radar_filter import ImuRadarFilter
from mifly.core.ekf.measurements import radar_measurement, yaw_measurement
from mifly.core.ekf.state import GRAVITY_M_S2, STATE_DIM, FilterState, FilterTrack, InertialSamples, UpdateResult

__all__ = ["ImuRadarFilter", "FilterConfig", "FilterState", "FilterTrack", "InertialSamples", "UpdateResult",
           "GRAVITY_M_S2", "STATE_DIM", "radar_measurement", "yaw_measurement", "METHOD",
           "IMU_NOISE_FIELDS", "imu_noise_config", "with_overrides", "doppler_velocity_variance", "doppler_velocity_crb", "with_doppler_variance",
           "CONSISTENCY_STATES", "ConsistencyMonitor", "ConsistencyVerdict", "consistency_verdict", "nees", "nees_verdict"]
