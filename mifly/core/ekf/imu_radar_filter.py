"""The error-state Kalman filter itself: :class:`ImuRadarFilter` — IMU propagation (midpoint integration of the
nominal state, the 18 × 18 covariance), radar and attitude updates with chi-square gating (Joseph form, error-state
injection and reset), (re-)initialization from an H/V pair, and the batch :meth:`ImuRadarFilter.run`. The model is
described in :mod:`mifly.core.ekf`.
"""
from __future__ import annotations

import math

import numpy as np
from scipy.linalg import solve_triangular

from mifly.core.calibration_record import Calibration
from mifly.core import geometry
from mifly.core.ekf.config import FilterConfig
from mifly.core.ekf.consistency import UNKNOWN, ConsistencyMonitor, ConsistencyVerdict
from mifly.core.ekf.doppler import with_doppler_variance
from mifly.core.ekf.measurements import radar_measurement, yaw_measurement
from mifly.core.ekf.smoother import SmootherNodes, pack_nominal
from mifly.core.ekf.state import (GRAVITY_M_S2, STATE_DIM, _BA, _BG, _BT, _P, _TH, _V, FilterState, FilterTrack,
                                  InertialSamples, UpdateResult, _exp, _log, _skew)
from mifly.core.fix import NoFix, PoseFix, RadarObservation
from mifly.core.frames import RADAR_NAMES, matrix_to_quat
from mifly.core.imu import ImuLog
from mifly.core.mountings import radar_mountings
from mifly.core.validate import as_finite_array, check_range

__all__ = ["ImuRadarFilter"]

_GRAVITY = np.array([0.0, 0.0, -GRAVITY_M_S2])


class ImuRadarFilter:
    """Error-state EKF fusing the IMU's gyro and accelerometer with the radars' observations (:mod:`mifly.core.ekf`).

    Incremental use: :meth:`initialize` (or let :meth:`update` initialize from the first H/V pair once an attitude
    is known from :meth:`update_attitude`), then in time order :meth:`propagate` for every IMU sample,
    :meth:`update` for every radar observation and :meth:`update_attitude` for the heading source. Batch use:
    :meth:`run`.

    Args:
        calibration: mountings, lever arms, per-radar latency and the IMU time offset (identity by default).
        config: :class:`FilterConfig`.
        chirp_configs: optional ``{"H": ChirpConfig, "V": ChirpConfig}``, the radars' chirps: an observation
            without its own Doppler variance (``var_radial_velocity_m2_s2`` NaN) gets one from its SNR and its chirp
            (:func:`mifly.core.ekf.doppler.with_doppler_variance`); without them such an observation's Doppler row
            takes ``radial_velocity_sigma_m_s``.
    """

    def __init__(self, calibration: Calibration | None = None, config: FilterConfig | None = None,
                 chirp_configs: dict | None = None):
        self.config = FilterConfig() if config is None else config
        if not isinstance(self.config, FilterConfig):
            raise ValueError(f"config must be a FilterConfig, got {type(self.config).__name__}")
        self.calibration = Calibration.identity() if calibration is None else calibration
        if not isinstance(self.calibration, Calibration):
            raise ValueError(f"calibration must be a Calibration, got {type(self.calibration).__name__}")
        if chirp_configs is not None and not isinstance(chirp_configs, dict):
            raise ValueError(f"chirp_configs must be a dict radar → ChirpConfig, got {type(chirp_configs).__name__}")
        self._chirp = dict(chirp_configs or {})
        for name, cfg in self._chirp.items():
            if name not in RADAR_NAMES or not all(hasattr(cfg, k) for k in ("chirps_per_frame", "num_rx",
                                                                              "chirp_period_s", "center_hz")):
                raise ValueError(f"chirp_configs[{name!r}] must be a ChirpConfig of radar H or V, got "
                                 f"{type(cfg).__name__}")
        self._R_mount, self._arms, b = radar_mountings(self.calibration)
        self._baseline = {n: b[i] for i, n in enumerate(RADAR_NAMES)}
        self._arm = {n: self._arms[i] for i, n in enumerate(RADAR_NAMES)}
        from scipy.special import gammaincinv

        # chi-square quantile with k degrees of freedom = 2 · inverse regularized lower gamma(k/2, p)
        self._gate = {k: 2.0 * float(gammaincinv(k / 2.0, self.config.gate_probability)) for k in (1, 2, 3)}
        self.doppler_rejected = 0  # Doppler rows dropped by their own gate (the range and angle still used)
        self._nodes = None  # smoother nodes [t, x_prior, P_prior, F, x_post, P_post, segment_start] when kept
        self.monitor = ConsistencyMonitor(self.config.consistency_window, self.config.consistency_probability,
                                          self.config.consistency_min_updates)
        self.reset()

    # -- state -----------------------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget everything (uninitialized, no IMU sample held)."""
        self._t = None  # filter time (IMU clock)
        self._sample = None  # held IMU sample (gyro, accel)
        self._imu_dt = None  # interval between the last two IMU samples, s
        self._init = False
        self._p = self._v = self._R = self._bg = self._ba = self._beta = None
        self._P = None
        self._last_accept_t = None
        self._rejections = 0
        self._pending = {}  # radar → latest observation awaiting (re-)initialization
        self._attitude_meas = None  # (t, R) latest heading/attitude source sample
        self.monitor.reset()  # kept across a re-initialization (its evidence is why), not across a reset

    @property
    def initialized(self) -> bool:
        return self._init

    @property
    def time_s(self) -> float | None:
        """The filter's current IMU-clock time (None before the first IMU sample)."""
        return self._t

    def valid(self) -> bool:
        """Initialized and not coasting beyond ``max_coast_s``."""
        return bool(self._init and self._t is not None and self._last_accept_t is not None
                    and self._t - self._last_accept_t <= self.config.max_coast_s)

    def trusted(self) -> bool:
        """:meth:`valid` and the consistency monitor does not find the covariance overconfident (else a consumer
        falls back to single-shot fixes; :meth:`consistency` says why)."""
        return self.valid() and self.monitor.verdict.trusted

    def consistency(self) -> ConsistencyVerdict:
        """The consistency monitor's current verdict (:mod:`~mifly.core.ekf.consistency`: the radar updates'
        windowed NIS and innovation bias): state, windowed mean NIS per degree of freedom, bounds, the bias statistic
        and the reason in words."""
        return self.monitor.verdict

    def state(self) -> FilterState | None:
        """The current estimate, or None before initialization."""
        if not self._init:
            return None
        return FilterState(t_s=float(self._t), position_m=self._p.copy(), velocity_m_s=self._v.copy(),
                           R_df_a=self._R.copy(), quat_wxyz=matrix_to_quat(self._R), gyro_bias_rad_s=self._bg.copy(),
                           accel_bias_m_s2=self._ba.copy(), attitude_source_bias_rad=self._beta.copy(),
                           covariance=self._P.copy(), valid=self.valid(), consistency=self.monitor.verdict)

    def observation_time_s(self, observation: RadarObservation) -> float:
        """IMU-clock time of an observation: ``t_s + imu_time_offset_s`` (frames.md §7–8; ``t_s`` already has the
        radar's ``latency_s`` removed by the localizer)."""
        return float(observation.t_s) + self.calibration.imu_time_offset_s

    def initialize(self, t_s: float, position_m, velocity_m_s, R_df_a, covariance=None, *,
                   gyro_bias_rad_s=None, accel_bias_m_s2=None, attitude_source_bias_rad=None) -> None:
        """Set the state at IMU-clock time ``t_s``.

        Args:
            position_m, velocity_m_s: (3,) anchor frame; R_df_a: (3, 3) proper rotation.
            covariance: (18, 18) symmetric positive definite, or None for the configured initial σ.
            gyro_bias_rad_s, accel_bias_m_s2, attitude_source_bias_rad: (3,) initial biases (zero if None).
        """
        check_range(t_s, "t_s")
        p = as_finite_array(position_m, "position_m", shape=(3,)).copy()
        v = as_finite_array(velocity_m_s, "velocity_m_s", shape=(3,)).copy()
        R = as_finite_array(R_df_a, "R_df_a", shape=(3, 3)).copy()
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) < 0:
            raise ValueError("R_df_a must be a proper rotation matrix")
        bg = np.zeros(3) if gyro_bias_rad_s is None else as_finite_array(gyro_bias_rad_s, "gyro_bias_rad_s",
                                                                           shape=(3,)).copy()
        ba = np.zeros(3) if accel_bias_m_s2 is None else as_finite_array(accel_bias_m_s2, "accel_bias_m_s2",
                                                                           shape=(3,)).copy()
        beta = np.zeros(3) if attitude_source_bias_rad is None else as_finite_array(
            attitude_source_bias_rad, "attitude_source_bias_rad", shape=(3,)).copy()
        if covariance is None:
            P = self._initial_covariance()
        else:
            P = as_finite_array(covariance, "covariance", shape=(STATE_DIM, STATE_DIM)).copy()
            if not np.allclose(P, P.T, atol=1e-12 + 1e-9 * np.abs(P).max()):
                raise ValueError("covariance must be symmetric")
            try:
                np.linalg.cholesky(P)
            except np.linalg.LinAlgError:
                raise ValueError("covariance must be positive definite") from None
        self._t = float(t_s)
        self._p, self._v, self._R, self._bg, self._ba, self._beta, self._P = p, v, R, bg, ba, beta, P
        self._init = True
        self._last_accept_t = float(t_s)
        self._rejections = 0
        self._pending = {}
        if self._nodes is not None:
            x = self._nominal()
            self._nodes.append([self._t, x, P.copy(), None, x, P.copy(), True])

    def _nominal(self) -> np.ndarray:
        return pack_nominal(self._p, self._v, self._R, self._bg, self._ba, self._beta)

    def initialize_from_fix(self, fix: PoseFix, velocity_m_s=(0.0, 0.0, 0.0)) -> None:
        """Start from a single-shot fix (its time stamp mapped to the IMU clock with ``imu_time_offset_s``)."""
        if not isinstance(fix, PoseFix):
            raise ValueError(f"fix must be a PoseFix, got {type(fix).__name__}")
        P = self._initial_covariance()
        P[_P, _P] = fix.covariance_m2 + self.config.init_position_sigma_m ** 2 * np.eye(3)
        self.initialize(fix.t_s + self.calibration.imu_time_offset_s, fix.position_m, velocity_m_s, fix.R_df_a, P)

    def _initial_covariance(self) -> np.ndarray:
        c = self.config
        sig = np.concatenate([np.full(3, c.init_position_sigma_m), np.full(3, c.init_velocity_sigma_m_s),
                              np.full(3, c.init_attitude_sigma_rad), np.full(3, c.init_gyro_bias_sigma_rad_s),
                              np.full(3, c.init_accel_bias_sigma_m_s2), np.asarray(c.attitude_bias_sigma_rad)])
        return np.diag(sig ** 2)

    # -- propagation -----------------------------------------------------------------------------------------
    def propagate(self, t_s: float, gyro_rad_s, accel_m_s2, *, state: bool = True) -> FilterState | None:
        """Take one IMU sample (IMU clock ``t_s``, body-frame ``gyro_rad_s (3,)`` rad/s, specific force
        ``accel_m_s2 (3,)`` m/s²): integrate from the filter time to ``t_s`` and hold the sample.

        Returns the state at ``t_s`` (None before initialization; always None with ``state=False``, which skips
        building it — the live loop's per-sample path). Raises ValueError for a time before the filter's. A gap
        longer than ``max_imu_dt_s`` cannot be integrated: the filter is reset (uninitialized).
        """
        check_range(t_s, "t_s")
        w = as_finite_array(gyro_rad_s, "gyro_rad_s", shape=(3,))
        f = as_finite_array(accel_m_s2, "accel_m_s2", shape=(3,))
        t_s = float(t_s)
        if self._t is not None and t_s < self._t:
            raise ValueError(f"t_s {t_s:.6f} s is before the filter time {self._t:.6f} s (IMU samples in order)")
        self._imu_step(t_s, w, f)
        return self.state() if state else None

    def _imu_step(self, t_s: float, w: np.ndarray, f: np.ndarray) -> None:
        if self._sample is not None and t_s - self._sample[0] > self.config.max_imu_dt_s:
            attitude = self._attitude_meas
            self.reset()  # an IMU gap cannot be integrated: start over
            self._attitude_meas = attitude
        self._take_sample(t_s, w, f)

    def _take_sample(self, t_s: float, w: np.ndarray, f: np.ndarray) -> None:
        if self._sample is not None and t_s > self._sample[0]:
            self._imu_dt = t_s - self._sample[0]
        if self._init and self._sample is not None:
            self._integrate(t_s - self._t, 0.5 * (self._sample[1] + w), 0.5 * (self._sample[2] + f), t_s)
        self._t = t_s
        self._sample = (t_s, w.copy(), f.copy())

    def _propagate_to(self, t_s: float) -> None:
        """Integrate to ``t_s`` with the held sample (between two IMU samples)."""
        if self._init and self._sample is not None and t_s > self._t:
            self._integrate(t_s - self._t, self._sample[1], self._sample[2], t_s)
        self._t = max(self._t, t_s) if self._t is not None else t_s

    def _integrate(self, dt: float, gyro: np.ndarray, accel: np.ndarray, t_end: float) -> None:
        if dt <= 0:
            return
        c = self.config
        w = gyro - self._bg
        a = accel - self._ba
        dR = _exp(w * dt)
        R_mid = self._R @ _exp(0.5 * w * dt)
        acc = R_mid @ a + _GRAVITY
        self._p = self._p + self._v * dt + 0.5 * acc * dt * dt
        self._v = self._v + acc * dt
        R_old = self._R
        R = R_old @ dR
        self._R = 1.5 * R - 0.5 * R @ R.T @ R  # one Newton step back onto the rotations (rounding only)
        F = np.eye(STATE_DIM)
        F[_P, _V] = np.eye(3) * dt
        F[_V, _TH] = -R_old @ _skew(a) * dt
        F[_V, _BA] = -R_old * dt
        F[_TH, _TH] = dR.T
        F[_TH, _BG] = -np.eye(3) * dt
        q = np.concatenate([np.full(3, c.accel_noise_density ** 2 * dt), np.full(3, c.gyro_noise_density ** 2 * dt),
                            np.full(3, c.gyro_bias_walk ** 2 * dt), np.full(3, c.accel_bias_walk ** 2 * dt),
                            np.full(3, c.attitude_bias_walk ** 2 * dt)])
        P = F @ self._P @ F.T
        P[3:, 3:] += np.diag(q)
        self._P = 0.5 * (P + P.T)
        if self._nodes is not None:
            x = self._nominal()
            self._nodes.append([float(t_end), x, self._P, F, x, self._P, False])

    # -- measurements ----------------------------------------------------------------------------------------
    def update(self, observation: RadarObservation | NoFix) -> UpdateResult:
        """Apply one radar observation at its own time (IMU clock, :meth:`observation_time_s`).

        A NoFix is ignored (returned as not accepted with its reason). Before initialization the observation is
        kept; an H and a V observation within ``init_pair_dt_s`` then initialize the filter, which needs an
        attitude (from :meth:`update_attitude`, or the filter's own after a re-initialization).
        """
        if isinstance(observation, NoFix):
            return UpdateResult(float(observation.t_s), observation.radar or "?", False, reason=observation.reason)
        if not isinstance(observation, RadarObservation):
            raise ValueError(f"observation must be a RadarObservation, got {type(observation).__name__}")
        if observation.radar not in RADAR_NAMES:
            raise ValueError(f"observation.radar must be one of {RADAR_NAMES}, got {observation.radar!r}")
        for name in ("t_s", "range_m", "sin_angle", "var_range_m2", "var_sin"):
            v = getattr(observation, name)
            if not isinstance(v, (int, float, np.floating)) or not math.isfinite(v):
                raise ValueError(f"observation.{name} must be a finite number, got {v!r}")
        if observation.range_m <= 0 or observation.var_range_m2 <= 0 or observation.var_sin <= 0:
            raise ValueError("observation.range_m, var_range_m2 and var_sin must be positive")
        radar = observation.radar
        if radar in self._chirp:
            observation = with_doppler_variance(observation, self._chirp[radar])
        t = self.observation_time_s(observation)
        if self._t is None:
            return UpdateResult(t, radar, False, reason="not initialized: no IMU sample yet")
        lag = self._t - t
        if lag > self.config.max_lag_s:
            return UpdateResult(t, radar, False, reason=f"stale: {lag:.4f} s older than the filter time "
                                                        f"(max_lag_s {self.config.max_lag_s:g})")
        needs_init = not self._init or (self._last_accept_t is not None
                                        and self._t - self._last_accept_t > self.config.max_coast_s)
        if needs_init:
            return self._try_initialize(observation, t)
        self._propagate_to(t)
        result = self._radar_update(observation, t, max(lag, 0.0))
        if result.dof and math.isfinite(result.nis):  # the monitor: every gated update, accepted or not
            self.monitor.add(result.nis, result.dof, result.accepted, self._gate[result.dof],
                             whitened=result.whitened if self.config.consistency_bias_test else None, channel=radar)
        if result.accepted:
            self._rejections = 0
            self._last_accept_t = max(self._last_accept_t, t)
            self._pending = {}
        else:
            self._rejections += 1
            self._pending[radar] = observation
            if self._rejections >= self.config.reinit_after_rejections:
                other = self._pending.get("V" if radar == "H" else "H")
                if other is not None and abs(self.observation_time_s(other) - t) <= self.config.init_pair_dt_s:
                    init = self._initialize_from_pair(observation, other, t)
                    if init is not None:
                        return init
        return result

    def _radar_update(self, obs: RadarObservation, t: float, lag: float) -> UpdateResult:
        c = self.config
        p, v, R = self._p, self._v, self._R
        omega = self._sample[1] - self._bg if self._sample is not None else np.zeros(3)
        if lag > 0:  # the state at the observation's time, moved back along v and ω
            p = p - v * lag
            R = R @ _exp(-omega * lag)
        h, H = radar_measurement(p, v, R, omega, self._baseline[obs.radar], self._arm[obs.radar])
        z = [obs.range_m, obs.sin_angle]
        var = [c.measurement_variance_scale * obs.var_range_m2 + c.range_sigma_floor_m ** 2,
               c.measurement_variance_scale * obs.var_sin + c.sin_sigma_floor ** 2]
        rows = [0, 1]
        vr = obs.radial_velocity_m_s
        if c.use_radial_velocity and isinstance(vr, (int, float, np.floating)) and math.isfinite(vr):
            # the Doppler row has heavy tails at low SNR: a wild one is dropped on its own (its own 1-dof gate),
            # never taking the range and angle of the same observation with it
            # the predicted range rate uses the held gyro sample's ω, whose white noise (σ² = density² / dt per
            # sample) is in no state: it adds (∂ṙ/∂ω) σ² (∂ṙ/∂ω)ᵀ, with ∂ṙ/∂ω = −∂ṙ/∂b_g
            var_d = self.doppler_variance(obs)
            if self._imu_dt is not None:
                var_d += c.gyro_noise_density ** 2 / self._imu_dt * float(H[2, _BG] @ H[2, _BG])
            y_d = vr - h[2]
            S_d = float(H[2] @ self._P @ H[2]) + var_d
            if y_d * y_d / S_d <= self._gate[1]:
                z.append(vr)
                var.append(var_d)
                rows.append(2)
            else:
                self.doppler_rejected += 1
        return self._apply(np.array(z) - h[rows], H[rows], np.diag(var), t, obs.radar,
                           tuple(("range", "sin", "doppler")[i] for i in rows))

    def doppler_variance(self, observation: RadarObservation) -> float:
        """The Doppler row's variance, (m/s)²: ``measurement_variance_scale × var_radial_velocity_m2_s2 +
        radial_velocity_sigma_floor_m_s²`` when the observation carries its own variance (finite, > 0), else
        ``radial_velocity_sigma_m_s²``."""
        c = self.config
        v = observation.var_radial_velocity_m2_s2
        if isinstance(v, (int, float, np.floating)) and math.isfinite(v) and v > 0:
            return c.measurement_variance_scale * float(v) + c.radial_velocity_sigma_floor_m_s ** 2
        return c.radial_velocity_sigma_m_s ** 2

    def update_attitude(self, t_s: float, R_df_a) -> UpdateResult:
        """Apply the heading/attitude source (the flight controller's attitude ``R_df_a (3, 3)``) at IMU-clock
        ``t_s`` (≥ the filter time minus ``max_lag_s``); before initialization it is kept for initializing."""
        check_range(t_s, "t_s")
        R_m = as_finite_array(R_df_a, "R_df_a", shape=(3, 3))
        if not np.allclose(R_m @ R_m.T, np.eye(3), atol=1e-6) or np.linalg.det(R_m) < 0:
            raise ValueError("R_df_a must be a proper rotation matrix")
        t_s = float(t_s)
        self._attitude_meas = (t_s, R_m.copy())
        if not self._init:
            return UpdateResult(t_s, "attitude", False, reason="not initialized: kept for initialization")
        if self._t - t_s > self.config.max_lag_s:
            return UpdateResult(t_s, "attitude", False, reason="stale: older than max_lag_s")
        self._propagate_to(t_s)
        sigma = np.asarray(self.config.attitude_sigma_rad)
        if self.config.attitude_axes == "full":  # R_m = Exp(β) R_true: Log(R_m Rᵀ) ≈ β + R δθ
            H = np.zeros((3, STATE_DIM))
            H[:, _TH] = self._R
            H[:, _BT] = np.eye(3)
            y = _log(R_m @ self._R.T) - self._beta
            return self._apply(y, H, np.diag(sigma ** 2), t_s, "attitude")
        y, H = yaw_measurement(self._R)  # yaw(Exp(β_z e_z) R) = yaw(R) + β_z
        y += self._beta[2]
        H[15 + 2] = 1.0
        yaw_m = math.atan2(-R_m[0, 1], R_m[1, 1])
        innovation = (yaw_m - y + math.pi) % (2 * math.pi) - math.pi
        return self._apply(np.array([innovation]), H[None], np.array([[sigma[2] ** 2]]), t_s, "attitude")

    def _apply(self, y: np.ndarray, H: np.ndarray, Rn: np.ndarray, t: float, source: str,
               rows: tuple = ()) -> UpdateResult:
        """Gate, then Kalman update (Joseph form), inject the error state and reset its covariance."""
        P = self._P
        PHt = P @ H.T
        S = H @ PHt + Rn
        S_inv = np.linalg.inv(S)
        nis = float(y @ S_inv @ y)
        gate = self._gate[len(y)]
        row_nis = tuple(float(v) for v in y * y / np.diag(S))
        whitened = tuple(float(v) for v in solve_triangular(np.linalg.cholesky(S), y, lower=True))  # L⁻¹ y, S = L Lᵀ
        if nis > gate:
            return UpdateResult(t, source, False, nis, f"gated: NIS {nis:.1f} > {gate:.1f} "
                                                       f"(chi-square {len(y)} dof, p {self.config.gate_probability})",
                                dof=len(y), rows=rows, row_nis=row_nis, whitened=whitened)
        K = PHt @ S_inv
        dx = K @ y
        IKH = np.eye(STATE_DIM) - K @ H
        P = IKH @ P @ IKH.T + K @ Rn @ K.T
        self._p = self._p + dx[_P]
        self._v = self._v + dx[_V]
        self._R = self._R @ _exp(dx[_TH])
        self._bg = self._bg + dx[_BG]
        self._ba = self._ba + dx[_BA]
        self._beta = self._beta + dx[_BT]
        G = np.eye(STATE_DIM)
        G[_TH, _TH] = np.eye(3) - 0.5 * _skew(dx[_TH])
        P = G @ P @ G.T
        self._P = 0.5 * (P + P.T)
        if self._nodes:
            self._nodes[-1][4] = self._nominal()
            self._nodes[-1][5] = self._P
        return UpdateResult(t, source, True, nis, dof=len(y), rows=rows, row_nis=row_nis, whitened=whitened)

    # -- (re-)initialization ---------------------------------------------------------------------------------
    def _try_initialize(self, obs: RadarObservation, t: float) -> UpdateResult:
        self._pending[obs.radar] = obs
        other = self._pending.get("V" if obs.radar == "H" else "H")
        if other is None or abs(self.observation_time_s(other) - t) > self.config.init_pair_dt_s:
            return UpdateResult(t, obs.radar, False, reason="not initialized: waiting for an H/V pair within "
                                                           f"{self.config.init_pair_dt_s:g} s")
        res = self._initialize_from_pair(obs, other, t)
        if res is None:
            return UpdateResult(t, obs.radar, False, reason="not initialized: no attitude yet (yaw is unobservable "
                                                           "from the IMU and radars; call update_attitude)")
        return res

    def _initialize_from_pair(self, obs: RadarObservation, other: RadarObservation, t: float) -> UpdateResult | None:
        """Position from an H/V pair by the single-shot geometry at the current attitude. Keeps the attitude and
        biases (and their covariance) of a running filter; velocity restarts at zero."""
        if self._init:
            R = self._R
        elif self._attitude_meas is not None:
            R = self._attitude_meas[1]  # β = 0 (its prior) at the first initialization
        else:
            return None
        pair = {obs.radar: obs, other.radar: other}
        oh, ov = pair["H"], pair["V"]
        r = np.array([[oh.range_m, ov.range_m]])
        s = np.array([[oh.sin_angle, ov.sin_angle]])
        vr = np.array([[oh.var_range_m2, ov.var_range_m2]])
        vs = np.array([[oh.var_sin, ov.var_sin]])
        p_df, cov_df, excess, sig = geometry.solve_anchor_position(r, s, vr, vs, self._R_mount, self._arms)
        if excess[0] > 4.0 * sig[0] + 1e-9:
            self._pending.pop(obs.radar, None)
            return UpdateResult(t, obs.radar, False, reason=f"not initialized: pair inconsistent "
                                                           f"(s_H² + s_V² − 1 = {excess[0]:.3f})")
        pos, cov = geometry.pose_from_anchor(p_df, R[None], cov_df, self.config.init_attitude_sigma_rad)
        if self._init:
            P = self._P.copy()
            P[:6, :] = 0.0
            P[:, :6] = 0.0
            bg, ba, beta = self._bg, self._ba, self._beta
        else:
            P = self._initial_covariance()
            bg = ba = beta = None
        dt_pair = abs(self.observation_time_s(other) - t)
        P[_P, _P] = cov[0] + (self.config.init_position_sigma_m ** 2 + (3.0 * dt_pair) ** 2) * np.eye(3)
        P[_V, _V] = self.config.init_velocity_sigma_m_s ** 2 * np.eye(3)
        t_now = self._t if self._t is not None else t
        self.initialize(max(t_now, t), pos[0], np.zeros(3), R, 0.5 * (P + P.T), gyro_bias_rad_s=bg,
                        accel_bias_m_s2=ba, attitude_source_bias_rad=beta)
        return UpdateResult(t, obs.radar, True, reason="", initialized=True)

    # -- batch -----------------------------------------------------------------------------------------------
    def run(self, observations: list, imu: InertialSamples, attitude: ImuLog | None = None,
            initial_fix: PoseFix | None = None, *, keep_smoother_data: bool = False) -> FilterTrack:
        """Filter a whole recording; one output row per IMU sample.

        Args:
            observations: RadarObservation (and NoFix, skipped) from both radars, any order; each applied at its
                own time (:meth:`observation_time_s`).
            imu: the gyro/accelerometer samples (IMU clock).
            attitude: the flight controller's attitude log (IMU clock), the heading reference, applied every
                ``attitude_period_s``; None to run on the gyro alone after ``initial_fix``.
            initial_fix: start from this single-shot fix instead of the first H/V pair.
            keep_smoother_data: also keep every propagation step's predicted and updated state, covariance and
                transition (``track.nodes``, ``track.node_index``) for :func:`mifly.core.ekf.smoother.smooth_track`
                — about 7.8 kB per node, a node per IMU sample and per radar observation.
        Raises ValueError when neither ``attitude`` nor ``initial_fix`` is given (nothing fixes the yaw).
        """
        if not isinstance(imu, InertialSamples):
            raise ValueError(f"imu must be an InertialSamples, got {type(imu).__name__}")
        if attitude is not None and not isinstance(attitude, ImuLog):
            raise ValueError(f"attitude must be an ImuLog or None, got {type(attitude).__name__}")
        if attitude is None and initial_fix is None:
            raise ValueError("attitude: give the flight controller's attitude log or an initial_fix — the yaw "
                             "about the anchor's vertical is unobservable from the IMU and radars alone")
        if not isinstance(observations, (list, tuple)):
            raise ValueError(f"observations must be a list, got {type(observations).__name__}")
        for i, o in enumerate(observations):
            if not isinstance(o, (RadarObservation, NoFix)):
                raise ValueError(f"observations[{i}] must be a RadarObservation or NoFix, got {type(o).__name__}")
        if not isinstance(keep_smoother_data, bool):
            raise ValueError(f"keep_smoother_data must be a bool, got {keep_smoother_data!r}")
        self.reset()
        self._nodes = [] if keep_smoother_data else None
        node_index = np.full(len(imu), -1, dtype=np.int64)
        obs = [o for o in observations if isinstance(o, RadarObservation)]
        t_obs = np.array([self.observation_time_s(o) for o in obs], dtype=float)
        order = np.argsort(t_obs, kind="stable")
        obs = [obs[i] for i in order]
        t_obs = t_obs[order]
        n = len(imu)
        out_p = np.full((n, 3), np.nan)
        out_v = np.full((n, 3), np.nan)
        out_R = np.full((n, 3, 3), np.nan)
        out_bg = np.full((n, 3), np.nan)
        out_ba = np.full((n, 3), np.nan)
        out_beta = np.full((n, 3), np.nan)
        out_P = np.full((n, STATE_DIM, STATE_DIM), np.nan)
        valid = np.zeros(n, dtype=bool)
        cons = np.full(n, UNKNOWN, dtype=np.int8)
        nis_w = np.full(n, np.nan)
        verdicts: list = []
        verdict_index = np.full(n, -1, dtype=np.int64)
        updates = []
        if attitude is not None:
            covered = attitude.covers(imu.t_s)
            R_att = np.full((n, 3, 3), np.nan)
            if covered.any():
                R_att[covered] = attitude.rotation_at(imu.t_s[covered])
        next_att = -np.inf
        j = 0
        fix_t = None if initial_fix is None else initial_fix.t_s + self.calibration.imu_time_offset_s
        for k in range(n):
            t = float(imu.t_s[k])
            if k > 0:
                while j < len(obs) and t_obs[j] <= t:
                    if t_obs[j] >= imu.t_s[0]:
                        updates.append(self.update(obs[j]))
                    else:
                        updates.append(UpdateResult(float(t_obs[j]), obs[j].radar, False,
                                                    reason="before the first IMU sample"))
                    j += 1
            self._imu_step(t, imu.gyro_rad_s[k], imu.accel_m_s2[k])
            if fix_t is not None and t >= fix_t:
                self.initialize_from_fix(initial_fix)
                self._t = t
                fix_t = None
            if attitude is not None and covered[k] and t >= next_att:
                updates.append(self.update_attitude(t, R_att[k]))
                next_att = t + self.config.attitude_period_s - 1e-9
            if len(self.monitor):  # the monitor's verdict in force at this row
                if not verdicts or verdicts[-1] is not self.monitor.verdict:
                    verdicts.append(self.monitor.verdict)
                verdict_index[k] = len(verdicts) - 1
                cons[k] = verdicts[-1].code
                nis_w[k] = verdicts[-1].mean_per_dof
            if self._init:
                out_p[k], out_v[k], out_R[k] = self._p, self._v, self._R
                out_bg[k], out_ba[k], out_beta[k], out_P[k] = self._bg, self._ba, self._beta, self._P
                valid[k] = self.valid()
                if self._nodes:
                    node_index[k] = len(self._nodes) - 1
        updates.extend(UpdateResult(float(t_obs[i]), obs[i].radar, False, reason="after the last IMU sample")
                       for i in range(j, len(obs)))
        updates.sort(key=lambda u: u.t_s)
        quat = np.full((n, 4), np.nan)
        ok = ~np.isnan(out_R[:, 0, 0])
        if ok.any():
            quat[ok] = matrix_to_quat(out_R[ok])
        nodes = None
        if self._nodes is not None:
            nodes = _stack_nodes(self._nodes)
            self._nodes = None
        return FilterTrack(t_s=imu.t_s.copy(), position_m=out_p, velocity_m_s=out_v, R_df_a=out_R, quat_wxyz=quat,
                           gyro_bias_rad_s=out_bg, accel_bias_m_s2=out_ba, attitude_source_bias_rad=out_beta,
                           covariance=out_P, valid=valid, updates=updates, nodes=nodes,
                           node_index=node_index if nodes is not None else None, consistency=cons,
                           nis_window=nis_w, verdicts=verdicts, verdict_index=verdict_index)


def _stack_nodes(nodes: list) -> SmootherNodes:
    K = len(nodes)
    eye = np.eye(STATE_DIM)
    if K == 0:
        z = np.zeros((0, STATE_DIM, STATE_DIM))
        return SmootherNodes(np.zeros(0), np.zeros((0, 24)), z, z.copy(), np.zeros((0, 24)), z.copy(),
                             np.zeros(0, dtype=bool))
    return SmootherNodes(t_s=np.array([n[0] for n in nodes], dtype=float),
                         x_prior=np.array([n[1] for n in nodes]), P_prior=np.array([n[2] for n in nodes]),
                         F=np.array([eye if n[3] is None else n[3] for n in nodes]),
                         x_post=np.array([n[4] for n in nodes]), P_post=np.array([n[5] for n in nodes]),
                         segment_start=np.array([n[6] for n in nodes], dtype=bool))
