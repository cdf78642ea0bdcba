"""The single-shot 6DoF localizer: two radars' frames + the anchor's modulation frequencies + IMU → pose fixes.

Two methods share one pipeline (hw_docs/localizer.md):

* ``"mifly"`` — all chirps and both RX combined, both sidebands (range independent of the exact modulation
  frequency, which is measured), ML sub-bin frequency with clutter/leakage subtraction, Doppler-corrected range,
  a detection test with a stated false-alarm probability (:mod:`mifly.core.detection`), exact direction-cosine
  geometry with lever arms, both frames referred to one instant (rotation and translation).
* ``"baseline"`` — the paper's plain method: first chirp, RX1 range, ×16 zero-padded FFT peak pick of the lower
  sideband with the nominal f_mod (Eq. 1), phase difference at that peak (Eq. 2), Eq. 3–5 with the two ranges
  averaged.

Both apply the same calibration (observation time = stamp − ``latency_s`` − the sampling-centroid offset, i.e. the
frame's sampling centroid, hw_docs/frames.md §8), the RX-range consistency check and the
IMU fusion (Eq. 13–15); the baseline gates on the paper's SNR (Eq. 7), which both report on every observation.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from mifly.core.calibration_record import Calibration
from mifly.core import detection, dsp, geometry, rot3
from mifly.core.fix import NoFix, PoseFix, RadarObservation
from mifly.core.frames import RADAR_NAMES, euler_to_matrix, matrix_to_euler, matrix_to_quat, wrap_angle
from mifly.core.imu import ImuLog
from radar_hal.config import SPEED_OF_LIGHT_M_S, ChirpConfig
from radar_hal.frame import RadarFrame

__all__ = ["Localizer", "LocalizerConfig", "PoseFix", "NoFix", "RadarObservation", "METHODS", "DEFAULT_SNR_THRESHOLD_DB"]

METHODS = ("mifly", "baseline")
#: Eq. 7 threshold per method when LocalizerConfig.snr_threshold_db is None, dB (hw_docs/localizer.md §5). Ours
#: has none: it decides by the detection test (``false_alarm_probability``); Eq. 7 is still reported.
DEFAULT_SNR_THRESHOLD_DB = {"mifly": None, "baseline": 8.0}
#: Grid step of ours' detection scan over the beat window, bins (the maximum is interpolated between).
SCAN_STEP_BINS = 0.25
#: The RX-range check's limit is at least this many σ of the difference's noise (hw_docs/localizer.md §5).
RX_DIFF_SIGMA = 5.0
#: Fewest earlier fixes within ``velocity_window_s`` for a fitted velocity (else Doppler range rate only).
MIN_VELOCITY_FIXES = 4
#: At most this many attitude instants are interpolated on Python floats (mifly.core.rot3): the one-fix path needs three,
#: where numpy's per-call overhead outweighs the arithmetic; batches take the vectorized path.
SCALAR_PATH_MAX = 4
ADC_MAX_CODE = 4095
#: A frame whose sideband pair is this much stronger mirrored through DC is refused as "wrong iq_sign", dB.
MIRROR_REJECT_DB = 6.0


@dataclass(frozen=True)
class LocalizerConfig:
    """Localizer settings (validated; units in the names).

    Attributes:
        method: "mifly" (ours) or "baseline" (the paper's plain method).
        snr_threshold_db: reject observations whose paper SNR (Eq. 7) is below this, dB. None: the method's
            default (:data:`DEFAULT_SNR_THRESHOLD_DB`: baseline 8 dB — its single-block Eq. 7 reaches 2–3 dB on
            noise alone; ours none, it decides by the detection test; a number given is applied to ours too).
        false_alarm_probability: ours' detection test: probability per radar frame that a frame without the
            anchor passes it (hw_docs/localizer.md §5.1; :mod:`mifly.core.detection`).
        max_sideband_imbalance_db: ours: the detected pair's two sidebands (each with its noise) may differ by
            at most this much, dB — an anchor's are equal (hw_docs/localizer.md §5.1).
        velocity_window_s: ours: the drone velocity across the two frames of a pair (translation compensation)
            comes from a line fitted to this localizer's fixes over the preceding window, s (0: Doppler only).
        max_rx_range_diff_m: reject frames whose RX1 and RX2 ranges differ by more, m (or by more than
            :data:`RX_DIFF_SIGMA` σ of the difference's noise at the measured SNR, if that is larger).
        iq_sign: +1 if the board's I + jQ is TX·conj(RX) (frames.md §6), −1 for the conjugate.
        max_pair_dt_s: an H frame without a V frame this close in time gives no fix, s.
        min_range_m, max_range_m: the anchor search window, m (sets the sideband search bands).
        f_mod_tolerance_hz: allowed deviation of a sideband (and of the measured f_mod) from nominal, Hz.
        snr_gap_bins: half-width of the gap around the peak removed from Eq. 7's denominator, FFT bins.
        baseline_zero_pad: zero-padding factor of the baseline's FFT peak pick.
        detection_zero_pad: zero-padding factor of ours' (Hann) detection spectrum.
        max_interferers: most other tones (clutter, leakage, harmonics, cross-pol) ours models and subtracts.
        interferer_min_db: only tones this far above the noise floor are modelled, dB.
        trend_order: polynomial order modelling TX leakage / clutter within a fraction of a bin of DC (ours).
        doppler_correction: remove the range–Doppler coupling (ours, frames with ≥ 2 chirps).
        max_speed_m_s: widens the search band by this radial speed's Doppler shift, m/s.
        direction_excess_sigma: reject fixes with ``s_H² + s_V² − 1`` above this many σ (ours).
        motion_compensation: refer both radars' frames to the fix time (IMU attitude change, radial velocity)
            before the geometry (ours).
        rate_window_s: half-window over which the IMU attitude is differenced for that angular rate, s.
        attitude_sigma_rad: 1-σ IMU attitude error per axis added to the fix covariance (0: radar noise only).
        batch_size: frames processed together by :meth:`Localizer.run`.
    """

    method: str = "mifly"
    snr_threshold_db: float | None = None
    false_alarm_probability: float = 1e-4
    max_sideband_imbalance_db: float = 10.0
    velocity_window_s: float = 0.25
    max_rx_range_diff_m: float = 0.15
    iq_sign: int = 1
    max_pair_dt_s: float = 0.05
    min_range_m: float = 0.2
    max_range_m: float = 6.0
    f_mod_tolerance_hz: float = 1500.0
    snr_gap_bins: float = 1.5
    baseline_zero_pad: int = 16
    detection_zero_pad: int = 2
    max_interferers: int = 12
    interferer_min_db: float = 3.0
    trend_order: int = 2
    doppler_correction: bool = True
    max_speed_m_s: float = 3.0
    direction_excess_sigma: float = 4.0
    motion_compensation: bool = True
    rate_window_s: float = 0.05
    attitude_sigma_rad: float = 0.0
    batch_size: int = 32

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {self.method!r}")
        if self.snr_threshold_db is None:
            object.__setattr__(self, "snr_threshold_db", DEFAULT_SNR_THRESHOLD_DB[self.method])
        if self.iq_sign not in (1, -1):
            raise ValueError(f"iq_sign must be +1 or -1, got {self.iq_sign!r}")
        for name in ("doppler_correction", "motion_compensation"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"{name} must be a bool, got {getattr(self, name)!r}")
        if not (isinstance(self.false_alarm_probability, float) and 1e-12 <= self.false_alarm_probability <= 0.5):
            raise ValueError(f"false_alarm_probability must be a float within [1e-12, 0.5], "
                             f"got {self.false_alarm_probability!r}")
        limits = {
            "velocity_window_s": (0.0, 5.0), "max_sideband_imbalance_db": (0.0, 100.0), "max_rx_range_diff_m": (1e-4, 10.0), "max_pair_dt_s": (0.0, 10.0),
            "min_range_m": (0.0, 100.0), "max_range_m": (0.01, 100.0), "f_mod_tolerance_hz": (0.0, 1e5),
            "snr_gap_bins": (0.5, 8.0), "interferer_min_db": (0.0, 60.0), "max_speed_m_s": (0.0, 50.0),
            "direction_excess_sigma": (0.0, 100.0), "rate_window_s": (1e-3, 1.0),
            "attitude_sigma_rad": (0.0, 0.5),
        }
        if self.snr_threshold_db is not None:
            limits["snr_threshold_db"] = (-30.0, 60.0)
        for name, (lo, hi) in limits.items():
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or not lo <= v <= hi:
                raise ValueError(f"{name} must be a finite number within [{lo}, {hi}], got {v!r}")
        ints = {"baseline_zero_pad": (1, 256), "detection_zero_pad": (1, 64), "max_interferers": (0, 64),
                "trend_order": (-1, 6), "batch_size": (1, 100_000)}
        for name, (lo, hi) in ints.items():
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
                raise ValueError(f"{name} must be an integer within [{lo}, {hi}], got {v!r}")
        if self.min_range_m >= self.max_range_m:
            raise ValueError(f"min_range_m must be < max_range_m, got {self.min_range_m!r} >= {self.max_range_m!r}")


@dataclass(frozen=True)
class _RadarSetup:
    """Per-radar constants derived once from config, f_mod and calibration."""

    name: str
    cfg: ChirpConfig
    f_mod_hz: float
    kappa_mod: float
    kappa_beat_lo: float
    kappa_beat_hi: float
    tol_bins: float
    range_per_bin_m: float
    wavelength_m: float
    sin_per_rad: float
    rx_phase_offset_rad: float
    range_bias_m: float
    stamp_to_obs_s: float  # stamp − observation time: the calibration's latency_s plus the sampling-centroid offset
    scan_steering: np.ndarray
    scan_width_bins: float


class Localizer:
    """Single-shot 6DoF localizer (see module docstring).

    Args:
        radar_configs: {"H": ChirpConfig, "V": ChirpConfig}, each with 2 RX.
        f_mod_hz: {"H": nominal modulation frequency of the anchor's H pair, "V": of the V pair}, Hz.
        calibration: phase offsets, range biases, mountings, IMU time offset (identity by default).
        config: :class:`LocalizerConfig`.
    """

    def __init__(self, radar_configs: dict, f_mod_hz: dict, calibration: Calibration | None = None,
                 config: LocalizerConfig | None = None):
        self.config = LocalizerConfig() if config is None else config
        if not isinstance(self.config, LocalizerConfig):
            raise ValueError(f"config must be a LocalizerConfig, got {type(self.config).__name__}")
        self.calibration = Calibration.identity() if calibration is None else calibration
        if not isinstance(self.calibration, Calibration):
            raise ValueError(f"calibration must be a Calibration, got {type(self.calibration).__name__}")
        for name, d in (("radar_configs", radar_configs), ("f_mod_hz", f_mod_hz)):
            if not isinstance(d, dict) or set(d) != set(RADAR_NAMES):
                raise ValueError(f"{name} must be a dict with keys {RADAR_NAMES}, got {d!r}")
        self._setup = {n: self._make_setup(n, radar_configs[n], f_mod_hz[n]) for n in RADAR_NAMES}
        cal = self.calibration.radars
        self._R_mount = np.stack([cal[n].R_body_from_radar for n in RADAR_NAMES])
        self._arms = np.stack([cal[n].lever_arm_m for n in RADAR_NAMES])
        self._history: list = []  # (t_fix, position) of recent one-at-a-time fixes (velocity for translation)
        b, _ = geometry.mounting_axes(self._R_mount)
        if np.linalg.norm(np.cross(b[0], b[1])) < 0.1:
            raise ValueError("calibration: the H and V radars' RX baselines must not be (nearly) parallel")
        if self.config.method == "baseline":
            try:
                geometry.check_paper_mounting(self._R_mount)
            except ValueError as exc:
                raise ValueError(f"calibration: {exc}") from None

    # ------------------------------------------------------------------------------------------------------
    def _make_setup(self, name: str, cfg, f_mod) -> _RadarSetup:
        c = self.config
        if not isinstance(cfg, ChirpConfig):
            raise ValueError(f"radar_configs[{name!r}] must be a ChirpConfig, got {type(cfg).__name__}")
        if cfg.num_rx != 2:
            raise ValueError(f"radar_configs[{name!r}].num_rx must be 2 (angle needs both RX), got {cfg.num_rx}")
        if isinstance(f_mod, bool) or not isinstance(f_mod, (int, float)) or not math.isfinite(f_mod):
            raise ValueError(f"f_mod_hz[{name!r}] must be a finite number, got {f_mod!r}")
        bin_hz = cfg.bin_hz
        range_per_bin = cfg.range_resolution_m
        doppler_bins = 2.0 * c.max_speed_m_s * cfg.center_hz / SPEED_OF_LIGHT_M_S / bin_hz
        kb_lo = c.min_range_m / range_per_bin - doppler_bins
        kb_hi = c.max_range_m / range_per_bin + doppler_bins
        km = float(f_mod) / bin_hz
        tol = c.f_mod_tolerance_hz / bin_hz
        if not 0.0 < f_mod < 0.5 * cfg.fs_hz:
            raise ValueError(f"f_mod_hz[{name!r}] must be within (0, fs/2 = {0.5 * cfg.fs_hz:.0f}) Hz, got {f_mod!r}")
        kb_max = c.max_range_m / range_per_bin
        if km - kb_max <= 0.5:
            raise ValueError(
                f"f_mod_hz[{name!r}] = {f_mod!r} Hz puts the lower sideband on DC for max_range_m = {c.max_range_m}:"
                f" it must exceed the beat frequency at max range by half a bin ({(kb_max + 0.5) * bin_hz:.0f} Hz)")
        if (kb_hi - kb_lo) < 2.0 * c.snr_gap_bins + 1.0:
            raise ValueError(f"max_range_m - min_range_m must span more than 2·snr_gap_bins + 1 FFT bins "
                             f"({(2 * c.snr_gap_bins + 1) * range_per_bin:.2f} m) for the paper's SNR")
        N = cfg.samples_per_chirp
        # the estimator's search limits, checked here once (the per-frame path does not check them again)
        if not (-N / 2 <= kb_lo <= kb_hi <= N / 2):
            raise ValueError(f"radar_configs[{name!r}]: the beat window {kb_lo:.2f}–{kb_hi:.2f} bins (min_range_m, "
                             f"max_range_m, max_speed_m_s) must lie within ±{N / 2:g} bins")
        if not 0.0 < km <= N / 2 or not 0.0 <= tol <= N / 4:
            raise ValueError(f"f_mod_hz[{name!r}] / f_mod_tolerance_hz: {km:.2f} ± {tol:.2f} bins must lie within "
                             f"(0, {N / 2:g}] ± [0, {N / 4:g}] bins")
        cal = self.calibration.radars[name]
        lam = cfg.wavelength_m
        n_grid = int(np.ceil((kb_hi - kb_lo) / SCAN_STEP_BINS)) + 1
        kb_grid = kb_lo + SCAN_STEP_BINS * np.arange(n_grid)
        kap = np.stack([kb_grid - km, kb_grid + km])  # (2, G)
        # (N, 2, G), single precision as the scan uses it
        steering = np.exp(-2j * np.pi / N * dsp.centred_index(N)[:, None, None] * kap[None]).astype(np.complex64)
        return _RadarSetup(name=name, cfg=cfg, f_mod_hz=float(f_mod), kappa_mod=km, kappa_beat_lo=kb_lo,
                           kappa_beat_hi=kb_hi, tol_bins=tol, range_per_bin_m=range_per_bin, wavelength_m=lam,
                           sin_per_rad=lam / (2.0 * np.pi * cfg.rx_spacing_m),
                           rx_phase_offset_rad=float(cal.rx_phase_offset_rad), range_bias_m=float(cal.range_bias_m),
                           # observations refer to the frame's sampling centroid t_c = t_mid − Δ (frames.md §8)
                           stamp_to_obs_s=float(getattr(cal, "latency_s", 0.0)) + cfg.sampling_centroid_offset_s,
                           scan_steering=steering,
                           scan_width_bins=float(kb_grid[-1] - kb_grid[0]))

    def detection_threshold(self, radar: str, num_chirps: int) -> float:
        """Ours' detection threshold on ``T_max`` for a frame of ``radar`` with ``num_chirps`` chirps
        (:func:`mifly.core.detection.detection_threshold` at ``false_alarm_probability``)."""
        st, c = self._setup[radar], self.config
        Q, N = 2 * int(num_chirps), st.cfg.samples_per_chirp
        n_cols = (c.trend_order + 1) + 2 + c.max_interferers
        return detection.detection_threshold(c.false_alarm_probability, Q, N, st.scan_width_bins,
                                             float(2 * Q * max(N - n_cols, 1)))

    def _check_frame(self, name: str, frame, where: str) -> None:
        if not isinstance(frame, RadarFrame):
            raise ValueError(f"{where} must be a RadarFrame, got {type(frame).__name__}")
        cfg = self._setup[name].cfg
        if frame.num_rx != 2:
            raise ValueError(f"{where}.codes must hold 2 RX antennas, got {frame.num_rx} (rx_mask={frame.rx_mask})")
        if frame.num_samples != cfg.samples_per_chirp:
            raise ValueError(f"{where}.codes must have {cfg.samples_per_chirp} samples per chirp as configured, "
                             f"got {frame.num_samples}")
        if frame.num_chirps < 1:
            raise ValueError(f"{where}.codes must hold at least one chirp")
        t = frame.timestamp_s
        if isinstance(t, bool) or not isinstance(t, (int, float, np.floating)) or not math.isfinite(t):
            raise ValueError(f"{where}.timestamp_s must be a finite number, got {t!r}")
        codes = frame.codes
        if codes.size and (codes.min() < 0 or codes.max() > ADC_MAX_CODE):
            raise ValueError(f"{where}.codes must be 12-bit ADC codes 0…{ADC_MAX_CODE}")

    # ------------------------------------------------------------------------------------------------------
    def observe(self, radar: str, frame: RadarFrame) -> RadarObservation | NoFix:
        """Range, direction cosine and quality of the anchor in one radar frame, or NoFix with the reason."""
        if radar not in RADAR_NAMES:
            raise ValueError(f"radar must be one of {RADAR_NAMES}, got {radar!r}")
        self._check_frame(radar, frame, "frame")
        with dsp.single_thread_blas(), dsp.heap_headroom():
            return self._observe_batch(radar, [frame])[0]

    def observe_batch(self, radar: str, frames: list) -> list:
        """:meth:`observe` for many frames of one radar at once (batched DSP); one result per frame, in order."""
        if radar not in RADAR_NAMES:
            raise ValueError(f"radar must be one of {RADAR_NAMES}, got {radar!r}")
        for i, f in enumerate(frames):
            self._check_frame(radar, f, f"frames[{i}]")
        with dsp.single_thread_blas(), dsp.heap_headroom():
            return self._observe_batch(radar, list(frames))

    def fix(self, frame_h: RadarFrame, frame_v: RadarFrame, imu: ImuLog) -> PoseFix | NoFix:
        """One pose from an H and a V frame and the IMU log."""
        self._check_frame("H", frame_h, "frame_h")
        self._check_frame("V", frame_v, "frame_v")
        if not isinstance(imu, ImuLog):
            raise ValueError(f"imu must be an ImuLog, got {type(imu).__name__}")
        t_h = float(frame_h.timestamp_s) - self._setup["H"].stamp_to_obs_s
        t_v = float(frame_v.timestamp_s) - self._setup["V"].stamp_to_obs_s
        with dsp.single_thread_blas(), dsp.heap_headroom():
            both = self._observe_pair_together(frame_h, frame_v)
            if both is None:
                both = self._observe_batch("H", [frame_h])[0], self._observe_batch("V", [frame_v])[0]
            oh, ov = both
            return self._fix_pairs([(oh, ov, t_h, t_v)], imu, history=True)[0]

    def run(self, frames_h: list, frames_v: list, imu: ImuLog) -> list:
        """Fixes for a whole recording: each H frame paired with the closest-in-time unused V frame.

        Returns one ``PoseFix | NoFix`` per H frame, in time order.
        """
        if not isinstance(imu, ImuLog):
            raise ValueError(f"imu must be an ImuLog, got {type(imu).__name__}")
        for name, frames, label in (("H", frames_h, "frames_h"), ("V", frames_v, "frames_v")):
            if not isinstance(frames, (list, tuple)):
                raise ValueError(f"{label} must be a list of RadarFrame, got {type(frames).__name__}")
            for i, f in enumerate(frames):
                self._check_frame(name, f, f"{label}[{i}]")
        th = np.array([f.timestamp_s for f in frames_h], dtype=float) - self._setup["H"].stamp_to_obs_s
        tv = np.array([f.timestamp_s for f in frames_v], dtype=float) - self._setup["V"].stamp_to_obs_s
        order_h = np.argsort(th, kind="stable")
        order_v = np.argsort(tv, kind="stable")
        fh = [frames_h[i] for i in order_h]
        fv = [frames_v[i] for i in order_v]
        th, tv = th[order_h], tv[order_v]
        with dsp.single_thread_blas(), dsp.heap_headroom():
            return self._run_sorted(fh, fv, th, tv, imu)

    def _run_sorted(self, fh: list, fv: list, th: np.ndarray, tv: np.ndarray, imu: ImuLog) -> list:
        pairs = _pair_closest(th, tv, self.config.max_pair_dt_s)
        used_v = sorted({j for j in pairs if j >= 0})
        obs_h = self._observe_batch("H", fh)
        obs_v_list = self._observe_batch("V", [fv[j] for j in used_v])
        obs_v = dict(zip(used_v, obs_v_list))
        out = [None] * len(fh)
        todo = []
        for i, j in enumerate(pairs):
            if j < 0 or abs(tv[j] - th[i]) > self.config.max_pair_dt_s:
                nearest = "none" if j < 0 else f"{abs(tv[j] - th[i]):.4f} s away"
                out[i] = NoFix.of(float(th[i]), "V", "no V frame close in time",
                                  f"none within {self.config.max_pair_dt_s:g} s of the H frame at {th[i]:.4f} s "
                                  f"(closest unused: {nearest})")
            else:
                todo.append((i, (obs_h[i], obs_v[j], th[i], tv[j])))
        for (i, _), res in zip(todo, self._fix_pairs([p for _, p in todo], imu)):
            out[i] = res
        return out

    # ------------------------------------------------------------------------------------------------------
    def _observe_batch(self, name: str, frames: list) -> list:
        out = [None] * len(frames)
        by_chirps: dict[int, list[int]] = {}
        for i, f in enumerate(frames):
            by_chirps.setdefault(f.num_chirps, []).append(i)
        bs = self.config.batch_size
        for idx in by_chirps.values():
            for k in range(0, len(idx), bs):
                chunk = idx[k:k + bs]
                cube = np.stack([frames[i].iq() for i in chunk])  # (B, R, M, N)
                x = dsp.prepare_cube(cube, self.config.iq_sign)
                dead = np.all(x == 0.0, axis=(1, 2, 3))  # constant codes: stuck ADC or RX disconnected
                lat = self._setup[name].stamp_to_obs_s
                for i in np.asarray(chunk)[dead]:
                    out[i] = NoFix.of(float(frames[i].timestamp_s) - lat, name, "frame carries no signal",
                                      "every sample of every chirp equal (ADC stuck or RX disconnected)")
                live = [i for i, d in zip(chunk, dead) if not d]
                if not live:
                    continue
                # observation time: the stamp minus this radar's calibrated latency (hw_docs/localizer.md §6)
                t = np.array([frames[i].timestamp_s for i in live], dtype=float) - lat
                if self.config.method == "mifly":
                    res = self._observe_ours(name, x[~dead], t)
                else:
                    res = self._observe_baseline(name, x[~dead], t)
                for i, r in zip(live, res):
                    out[i] = r
        return out

    def _sideband_pairs(self, names: list, x: np.ndarray) -> dsp.SidebandPair:
        """:func:`dsp.find_sideband_pair` on ``x (B, R, M, N)``, frame b from radar ``names[b]`` (one radar for
        a batch, or the H and V frames of one pair together when their setups allow it)."""
        c = self.config
        B, R, M, N = x.shape
        st = self._setup[names[0]]
        if len(set(names)) == 1:
            km, steering = np.full(B, st.kappa_mod), st.scan_steering
        else:
            km = np.array([self._setup[n].kappa_mod for n in names])
            steering = np.stack([self._setup[n].scan_steering for n in names])
        # the search limits and the configuration were checked once (construction), the cube is prepare_cube's:
        # the unchecked entry point, with find_sideband_pair's defaults for what the configuration does not set
        return dsp._sideband_pair(
            x.reshape(B, R * M, N), km, st.kappa_beat_lo, st.kappa_beat_hi,
            **dict(dsp.SEARCH_DEFAULTS, n_rx=R, tol_bins=st.tol_bins, pad=c.detection_zero_pad,
                   max_interferers=c.max_interferers, interferer_min_db=c.interferer_min_db,
                   trend_order=c.trend_order, scan_steering=steering))

    def _observe_pair_together(self, frame_h: RadarFrame, frame_v: RadarFrame):
        """Ours on one H and one V frame in a single batched call (half the per-call overhead of two), or None
        when their shapes or search windows differ or a frame carries no signal (then the general path)."""
        sh, sv = self._setup["H"], self._setup["V"]
        if self.config.method != "mifly" or frame_h.codes.shape != frame_v.codes.shape or any(
                getattr(sh, k) != getattr(sv, k) for k in ("kappa_beat_lo", "kappa_beat_hi", "tol_bins")) \
                or sh.scan_steering.shape != sv.scan_steering.shape:
            return None
        x = dsp.prepare_cube(np.stack([frame_h.iq(), frame_v.iq()]), self.config.iq_sign)
        if np.any(np.all(x == 0.0, axis=(1, 2, 3))):
            return None
        sp = self._sideband_pairs(["H", "V"], x)
        t = np.array([float(frame_h.timestamp_s) - sh.stamp_to_obs_s, float(frame_v.timestamp_s) - sv.stamp_to_obs_s])
        return self._ours_records(["H", "V"], sp, t, x.shape[1:])

    def _observe_ours(self, name: str, x: np.ndarray, t: np.ndarray) -> list:
        return self._ours_records([name] * x.shape[0], self._sideband_pairs([name] * x.shape[0], x), t, x.shape[1:])

    def _row_constants(self, names: list, num_chirps: int) -> dict:
        """The per-radar constants ``_ours_records`` needs, for frames from radars ``names``: scalars when they are
        all one radar's, else ``(B,)`` arrays (the H and V frames of one pair)."""
        keys = ("bin_hz", "chirp_period_s", "center_hz", "beat_hz_per_m")
        skeys = ("range_per_bin_m", "range_bias_m", "sin_per_rad", "rx_phase_offset_rad", "kappa_mod", "f_mod_hz")

        def one(n):
            st = self._setup[n]
            return [getattr(st.cfg, k) for k in keys] + [getattr(st, k) for k in skeys] + \
                [self.detection_threshold(n, num_chirps)]
        names_all = keys + skeys + ("threshold",)
        if len(set(names)) == 1:
            return dict(zip(names_all, one(names[0])))
        cols = np.array([one(n) for n in names]).T
        return dict(zip(names_all, cols))

    def _ours_records(self, names: list, sp: dsp.SidebandPair, t: np.ndarray, shape: tuple) -> list:
        """Records (RadarObservation or NoFix) of frames ``b`` from radar ``names[b]``: one radar's batch, or the H
        and V frames of one pair (the search window and its tolerance are then the same for both)."""
        c = self.config
        st = self._setup[names[0]]
        R, M, N = shape
        k = self._row_constants(names, M)
        col = (lambda v: v) if np.ndim(k["kappa_mod"]) == 0 else (lambda v: v[:, None])
        at = (lambda v, b: v) if np.ndim(k["kappa_mod"]) == 0 else (lambda v, b: v[b])
        f_mod_meas = 0.5 * (sp.kappa[:, 1] - sp.kappa[:, 0]) * k["bin_hz"]
        f_d = dsp.doppler_hz_from_sidebands(sp.amplitude[:, 0], sp.amplitude[:, 1], k["chirp_period_s"])
        velocity = f_d * SPEED_OF_LIGHT_M_S / (2.0 * k["center_hz"])
        corr = np.where(np.isfinite(f_d) & c.doppler_correction, f_d, 0.0) / k["beat_hz_per_m"]
        rng = 0.5 * sp.kappa.sum(axis=1) * k["range_per_bin_m"] - corr - k["range_bias_m"]
        rng_rx = 0.5 * sp.kappa_rx.sum(axis=1) * col(k["range_per_bin_m"]) - corr[:, None] - col(k["range_bias_m"])
        dphi = dsp.phase_difference(sp.amplitude[:, :, 0, :], sp.amplitude[:, :, 1, :], axis=(1, 2))
        s = k["sin_per_rad"] * wrap_angle(dphi - k["rx_phase_offset_rad"])
        # the paper's SNR over each sideband's band; the bands depend on the radar's f_mod
        snr = np.empty(len(names))
        for name in dict.fromkeys(names):
            rows = [b for b, n in enumerate(names) if n == name]
            rows = slice(None) if len(rows) == len(names) else rows
            km = self._setup[name].kappa_mod
            # the estimator's own (finite) spectra: the checks of the public paper_snr_db are not needed here
            snr[rows] = np.minimum(*(dsp._paper_snr_db(
                sp.own_power_bins[rows, i], sp.own_peak_power[rows, i], st.kappa_beat_lo + sg * km - st.tol_bins,
                st.kappa_beat_hi + sg * km + st.tol_bins, sp.kappa[rows, i], c.snr_gap_bins)
                for i, sg in enumerate((-1.0, 1.0))))
        eta_total = sp.eta * (R * M)  # per sideband, integrated over blocks
        var_range = k["range_per_bin_m"] ** 2 / 4.0 * dsp.frequency_crb_bins2(eta_total, N).sum(axis=1)
        var_sin = k["sin_per_rad"] ** 2 / (M * sp.eta.sum(axis=1))
        snr_post = 10.0 * np.log10(0.5 * sp.eta.sum(axis=1))
        u = k["threshold"]
        stat = sp.detection_statistic
        # a real anchor's two first-order sidebands carry equal power (a real switching waveform: |c₋₁| = |c₁|);
        # a strong tone on one side and a weak one on the other is a pair of unrelated tones (the other
        # channel's sideband and a harmonic, say) that happens to sit at this channel's spacing
        lo_up = sp.detection_sides
        imbalance_db = 10.0 * np.log10(np.maximum(lo_up.max(axis=1), 1e-300) / np.maximum(lo_up.min(axis=1), 1e-300))
        outside = detection.pair_outside_scan(sp.kappa, st.kappa_beat_lo, st.kappa_beat_hi)
        first = [(sp.mirror_ratio_db > MIRROR_REJECT_DB, "spectrum looks conjugated",
                  lambda b: f"the anchor's sideband pair is {sp.mirror_ratio_db[b]:.1f} dB stronger mirrored "
                            f"through DC; check iq_sign (now {c.iq_sign:+d}, hw_docs/frames.md §6)"),
                 (~(stat >= u), "anchor not detected",
                  lambda b: f"detection statistic {stat[b]:.1f} below threshold {at(u, b):.1f} "
                            f"(false-alarm probability {c.false_alarm_probability:.0e} per frame)"),
                 (imbalance_db > c.max_sideband_imbalance_db, "anchor not detected",
                  lambda b: f"the sideband pair's powers differ by {imbalance_db[b]:.1f} dB (limit "
                            f"{c.max_sideband_imbalance_db:g} dB): unrelated tones at this channel's spacing"),
                 (outside, "anchor not detected",
                  lambda b: f"the sideband pair found is centred at {sp.kappa[b].mean():.2f} bins, outside the "
                            f"scanned beat window {st.kappa_beat_lo:.2f}–{st.kappa_beat_hi:.2f} bins: other tones "
                            f"beyond its edge")]
        f_nom = k["f_mod_hz"]
        checks = [(np.abs(f_mod_meas - f_nom) > c.f_mod_tolerance_hz, "modulation frequency off nominal",
                   lambda b: f"measured {f_mod_meas[b]:.0f} Hz is {abs(f_mod_meas[b] - at(f_nom, b)):.0f} Hz from "
                             f"nominal {at(f_nom, b):.0f} Hz (tolerance {c.f_mod_tolerance_hz:.0f} Hz)")]
        return self._records(names, t, rng, s, snr, snr_post, f_mod_meas, rng_rx, velocity, var_range, var_sin,
                             extra_checks=checks, first_checks=first, detection_statistic=stat / u,
                             rx_diff_noise_m=np.sqrt(4.0 * var_range))

    def _observe_baseline(self, name: str, x: np.ndarray, t: np.ndarray) -> list:
        st, c = self._setup[name], self.config
        lo = st.kappa_beat_lo - st.kappa_mod
        hi = st.kappa_beat_hi - st.kappa_mod
        bp = dsp.baseline_peak(x, lo, hi, pad=c.baseline_zero_pad, gap_bins=c.snr_gap_bins)
        rng_rx = (bp.kappa_rx + st.kappa_mod) * st.range_per_bin_m - st.range_bias_m  # Eq. 1, lower sideband
        s = st.sin_per_rad * wrap_angle(bp.delta_phi_rad - st.rx_phase_offset_rad)  # Eq. 2
        N = x.shape[-1]
        quant = (1.0 / c.baseline_zero_pad) ** 2 / 12.0
        var_range = st.range_per_bin_m ** 2 * (dsp.frequency_crb_bins2(bp.eta, N) + quant)
        var_sin = st.sin_per_rad ** 2 / bp.eta
        nan = np.full(t.shape, np.nan)
        return self._records([name] * len(t), t, rng_rx[:, 0], s, bp.snr_paper_db, 10.0 * np.log10(bp.eta), nan,
                             rng_rx, nan, var_range, var_sin, extra_checks=[])

    def _records(self, names, t, rng, s, snr, snr_post, f_mod_meas, rng_rx, velocity, var_range, var_sin,
                 extra_checks, first_checks=(), detection_statistic=None, rx_diff_noise_m=None) -> list:
        """RadarObservation or NoFix per frame (frame b from radar ``names[b]``); checks are ``(bad (B,), short
        reason, details(b) -> str)``, the first failing one names the NoFix (order: first_checks, Eq. 7 gate, RX
        ranges, |s| ≤ 1, extra_checks)."""
        c = self.config
        thr = c.snr_threshold_db
        # a sideband may sit up to a bin or so outside its search zone; beyond that (or a range ≤ 0, which the
        # geometry cannot use) the pick is not the anchor
        per_bin = np.array([self._setup[n].range_per_bin_m for n in names])
        lo_m = np.maximum(c.min_range_m - 2.0 * per_bin, 0.0)
        hi_m = c.max_range_m + 2.0 * per_bin
        checks = list(first_checks)
        if thr is not None:
            checks.append((~(snr >= thr), "anchor sideband SNR below threshold",
                           lambda b: f"Eq. 7 SNR {snr[b]:.1f} dB below threshold {thr:.1f} dB"))
        # ours: the RX ranges' difference has noise 4·var(range) (each RX alone has half the blocks); the limit
        # is the configured one or RX_DIFF_SIGMA of that noise, whichever is larger (weak anchors stay usable)
        limit = np.full(t.shape, c.max_rx_range_diff_m)
        if rx_diff_noise_m is not None:  # ours
            limit = np.maximum(limit, RX_DIFF_SIGMA * rx_diff_noise_m)
        checks += [(np.abs(rng_rx[:, 0] - rng_rx[:, 1]) > limit, "RX ranges disagree",
                    lambda b: f"RX1 {rng_rx[b, 0]:.3f} m, RX2 {rng_rx[b, 1]:.3f} m "
                              f"(limit {limit[b]:.3f} m)"),
                   (np.abs(s) > 1.0, "no physical angle",
                    lambda b: f"phase difference gives |sin φ| = {abs(s[b]):.3f} > 1"),
                   (~((rng > lo_m) & (rng < hi_m)), "range outside the search window",
                    lambda b: f"{rng[b]:.3f} m, window {c.min_range_m:g}–{c.max_range_m:g} m")]
        checks += list(extra_checks)
        det = np.full(t.shape, np.nan) if detection_statistic is None else detection_statistic
        out = []
        for b in range(t.shape[0]):
            failed = next(((why, detail) for bad, why, detail in checks if bad[b]), None)
            if failed is not None:
                out.append(NoFix.of(float(t[b]), names[b], failed[0], failed[1](b)))
                continue
            out.append(RadarObservation(
                radar=names[b], t_s=float(t[b]), range_m=float(rng[b]), sin_angle=float(s[b]),
                angle_rad=float(np.arcsin(s[b])), snr_db=float(snr[b]), snr_post_fft_db=float(snr_post[b]),
                f_mod_measured_hz=float(f_mod_meas[b]), range_rx_m=np.array(rng_rx[b], dtype=float),
                radial_velocity_m_s=float(velocity[b]), var_range_m2=float(var_range[b]), var_sin=float(var_sin[b]),
                detection_ratio=float(det[b])))
        return out

    # ------------------------------------------------------------------------------------------------------
    def _attitude(self, imu: ImuLog, t_imu_s: np.ndarray) -> np.ndarray:
        """``imu.rotation_at`` (spherical interpolation of the ``R_df^a`` samples) for times inside the log,
        computed only for the intervals the times fall in: ``R_i · exp(α log(R_iᵀ R_{i+1}))``, the same slerp
        as scipy's ``Slerp`` to rounding, without building an interpolator over the whole log (the live path
        gets a new IMU window with every pair). Returns ``(K, 3, 3)``."""
        t = np.asarray(t_imu_s, dtype=float).reshape(-1)
        ts = imu.t_s
        if ts.shape[0] < 2:
            i = np.zeros(t.shape, dtype=int)
            return euler_to_matrix(*imu.rpy_rad[i].T)
        i = np.clip(np.searchsorted(ts, t, side="right") - 1, 0, ts.shape[0] - 2)
        if t.shape[0] <= SCALAR_PATH_MAX:
            out = []
            for tk, t_lo, t_hi, r0, r1 in zip(t.tolist(), ts[i].tolist(), ts[i + 1].tolist(),
                                              imu.rpy_rad[i].tolist(), imu.rpy_rad[i + 1].tolist()):
                alpha = (tk - t_lo) / (t_hi - t_lo) if t_hi > t_lo else 0.0
                R0 = rot3.euler(*r0)
                rel = rot3.rotvec(rot3.mul(rot3.transpose(R0), rot3.euler(*r1)))
                if rel is None:  # an interval turning by more than 90°: the general path below
                    break
                out.append(rot3.mul(R0, rot3.exp((alpha * rel[0], alpha * rel[1], alpha * rel[2]))))
            else:
                return np.array(out).reshape(-1, 3, 3)
        span = ts[i + 1] - ts[i]
        alpha = np.where(span > 0, (t - ts[i]) / np.where(span > 0, span, 1.0), 0.0)
        ends = euler_to_matrix(*imu.rpy_rad[np.concatenate([i, i + 1])].T)  # (2K, 3, 3)
        R0, R1 = ends[:t.shape[0]], ends[t.shape[0]:]
        rel = _rotvec(np.swapaxes(R0, 1, 2) @ R1)  # (K, 3) rotation vector of each interval, body frame
        return R0 @ _rotvec_matrix(alpha[:, None] * rel)

    def _rate_window(self, imu: ImuLog, t_imu: np.ndarray):
        """The IMU times ``t_imu ∓ rate_window_s`` (clipped to the log) of :meth:`_mountings_at_fix_time`."""
        h = self.config.rate_window_s
        return np.clip(t_imu - h, imu.t_s[0], imu.t_s[-1]), np.clip(t_imu + h, imu.t_s[0], imu.t_s[-1])

    def _mountings_at_fix_time(self, imu: ImuLog, t_imu: np.ndarray, R_fix: np.ndarray, dt_frames: np.ndarray,
                               R01: np.ndarray | None = None):
        """Both radars' mountings and lever arms as seen from the body at the fix time.

        The two radars free-run, so each frame saw the anchor at its own time ``t_fix + dt``. Rotating each
        mounting by the body's attitude change over ``dt`` refers both measurements to the fix time. The change
        comes from the angular rate over ±``rate_window_s`` of the IMU log — differencing two noisy samples a few
        ms apart would add more error than it removes. ``R01``: the attitudes at the :meth:`_rate_window` times
        (``(2B, 3, 3)``, start times first) if the caller has them. Returns ``(B, 2, 3, 3)`` and ``(B, 2, 3)``.
        """
        t0, t1 = self._rate_window(imu, t_imu)
        if R01 is None:
            R01 = self._attitude(imu, np.concatenate([t0, t1]))
        if len(t0) == 1:
            one = self._mountings_one(float(t1[0] - t0[0]), R01, R_fix[0], dt_frames[0])
            if one is not None:
                return one
        R0, R1 = R01[:len(t0)], R01[len(t0):]
        w_anchor = _rotvec(R1 @ np.swapaxes(R0, 1, 2)) / np.maximum(t1 - t0, 1e-9)[:, None]
        w_body = np.einsum("bji,bj->bi", R_fix, w_anchor)
        R_rel = _rotvec_matrix(w_body[:, None, :] * dt_frames[:, :, None])  # (B, 2, 3, 3): body(t_i) → body(t_fix)
        mounts = R_rel @ self._R_mount[None]
        arms = (R_rel @ self._arms[None, :, :, None])[..., 0]
        return mounts, arms

    def _mountings_one(self, span_s: float, R01: np.ndarray, R_fix: np.ndarray, dt_frames: np.ndarray):
        """:meth:`_mountings_at_fix_time` for one fix on Python floats (:mod:`mifly.core.rot3`); None when the rate
        window turned by more than 90° (then the general path)."""
        R0, R1 = (tuple(m) for m in R01.reshape(2, 9).tolist())
        w = rot3.rotvec(rot3.mul(R1, rot3.transpose(R0)))
        if w is None:
            return None
        k = 1.0 / max(span_s, 1e-9)
        w_body = rot3.apply(rot3.transpose(tuple(R_fix.reshape(9).tolist())), (w[0] * k, w[1] * k, w[2] * k))
        mounts, arms = [], []
        for dt, Rm, arm in zip(dt_frames.tolist(), self._R_mount.reshape(2, 9).tolist(), self._arms.tolist()):
            R_rel = rot3.exp((w_body[0] * dt, w_body[1] * dt, w_body[2] * dt))
            mounts.append(rot3.mul(R_rel, tuple(Rm)))
            arms.append(rot3.apply(R_rel, arm))
        return np.array(mounts).reshape(1, 2, 3, 3), np.array(arms).reshape(1, 2, 3)

    def _fix_pairs(self, pairs: list, imu: ImuLog, history: bool = False) -> list:
        """Pose fixes for ``[(obs_h, obs_v, t_h, t_v), ...]`` (observation times, sorted by H time for ``run``).

        ``history``: use and extend this localizer's record of recent fixes for the velocity (one-at-a-time
        ``fix``); otherwise (``run``) the velocity comes from the batch's own earlier fixes.
        """
        c = self.config
        out = [None] * len(pairs)
        good = []
        for k, (oh, ov, t_h, t_v) in enumerate(pairs):
            t_fix = 0.5 * (float(t_h) + float(t_v))
            failed = [o for o in (oh, ov) if isinstance(o, NoFix)]
            if abs(float(t_h) - float(t_v)) > c.max_pair_dt_s:
                failed.append(NoFix.of(t_fix, "V", "no V frame close in time",
                                       f"pair is {abs(float(t_h) - float(t_v)):.4f} s apart "
                                       f"(limit {c.max_pair_dt_s:g} s)"))
            if failed:
                out[k] = NoFix.combine(t_fix, failed)
            else:
                good.append(k)
        if not good:
            return out
        obs = [(pairs[k][0], pairs[k][1]) for k in good]
        t_frames = np.array([[float(pairs[k][2]), float(pairs[k][3])] for k in good])
        t_fix = 0.5 * t_frames.sum(axis=1)
        r = np.array([[o.range_m for o in p] for p in obs])
        s = np.array([[o.sin_angle for o in p] for p in obs])
        vr = np.array([[o.var_range_m2 for o in p] for p in obs])
        vs = np.array([[o.var_sin for o in p] for p in obs])
        off = self.calibration.imu_time_offset_s
        t_imu = t_fix + off
        covered = imu.covers(t_imu)
        n_good = len(good)
        R = np.tile(np.eye(3), (n_good, 1, 1))
        R01 = None
        if covered.any():
            if c.method == "mifly" and c.motion_compensation:
                # the fix-time attitudes and those of the rate window in one interpolation call
                t0, t1 = self._rate_window(imu, t_imu[covered])
                n_cov = len(t0)
                R_all = self._attitude(imu, np.concatenate([t_imu[covered], t0, t1]))
                R[covered], R01 = R_all[:n_cov], R_all[n_cov:]
            else:
                R[covered] = self._attitude(imu, t_imu[covered])
        if c.method == "mifly":
            R_mount = np.repeat(self._R_mount[None], n_good, axis=0)
            arms = np.repeat(self._arms[None], n_good, axis=0)
            dt = t_frames - t_fix[:, None]  # (B, 2): each frame's time relative to the fix instant
            if c.motion_compensation and covered.any():
                R_mount[covered], arms[covered] = self._mountings_at_fix_time(
                    imu, t_imu[covered], R[covered], dt[covered], R01)
            # checked once here (the observations' numbers), not again inside every geometry call
            pos = np.stack([r, vr, vs])
            if not (np.isfinite(s).all() and np.isfinite(pos).all() and (pos > 0.0).all()):
                raise ValueError("observations: range_m, var_range_m2, var_sin must be finite and positive, "
                                 "sin_angle finite")
            p_df, cov_df, excess, sig = geometry._solve_anchor_position(r, s, vr, vs, R_mount, arms)
            if c.motion_compensation:
                # translation between the two frames: each radar saw the anchor at p(t_i) = p(t_fix) + ṗ·dt_i,
                # i.e. from a lever arm shifted by −ṗ·dt_i. Along each line of sight ṗ is the Doppler range rate;
                # across it, the drift of the recent fixes (body frame), when there are enough of them.
                pos0, _ = geometry._pose_from_anchor(p_df, R)
                v_a = self._fix_velocity(t_fix, pos0, history)  # (B, 3) drone velocity, anchor frame; NaN: none
                pdot = -np.einsum("bji,bj->bi", R, np.nan_to_num(v_a))  # anchor drift in the body frame
                rate = np.array([[o.radial_velocity_m_s for o in p] for p in obs])
                rate = np.where(np.isfinite(rate), rate, 0.0)
                d = p_df[:, None, :] - arms  # (B, 2, 3)
                u = d / np.linalg.norm(d, axis=-1, keepdims=True)
                along = np.einsum("bik,bk->bi", u, pdot)
                pdot_i = pdot[:, None, :] + (rate - along)[..., None] * u
                arms = arms - pdot_i * dt[..., None]
                # the arms moved by millimetres: two Gauss–Newton steps from the first solution suffice
                p_df, cov_df, excess, sig = geometry._solve_anchor_position(
                    r, s, vr, vs, R_mount, arms, iterations=2, start_m=p_df, start_excess=(excess, sig))
            inconsistent = excess > c.direction_excess_sigma * sig + 1e-9
        else:
            p_df, cov_df = geometry.paper_position_in_body(r, s, vr, vs, self._R_mount, self._arms)
            excess = sig = np.zeros(n_good)
            inconsistent = np.zeros(n_good, dtype=bool)
        covered &= ~inconsistent
        pos, cov_a = geometry._pose_from_anchor(p_df, R, cov_df, c.attitude_sigma_rad)
        if n_good == 1:
            Rt = tuple(R[0].reshape(9).tolist())
            rpy, quat = np.array([rot3.to_euler(Rt)]), np.array([rot3.to_quat(Rt)])
        else:
            rpy = np.stack(matrix_to_euler(R), axis=-1)
            quat = matrix_to_quat(R)
        for n, k in enumerate(good):
            if inconsistent[n]:
                out[k] = NoFix.of(float(t_fix[n]), "pair", "anchor direction inconsistent",
                                  f"s_H² + s_V² exceeds 1 by {excess[n]:.3f} (noise σ {sig[n]:.3f})")
            elif not covered[n]:
                out[k] = NoFix.of(float(t_fix[n]), "pair", "IMU log does not cover the fix time",
                                  f"IMU log [{imu.t_s[0]:.4f}, {imu.t_s[-1]:.4f}] s, fix time {t_imu[n]:.4f} s "
                                  "(fix time + imu_time_offset_s)")
            else:
                oh, ov = obs[n]
                out[k] = PoseFix(t_s=float(t_fix[n]), position_m=pos[n].copy(), R_df_a=R[n].copy(),
                                 rpy_rad=rpy[n].copy(), quat_wxyz=quat[n].copy(), anchor_in_body_m=p_df[n].copy(),
                                 covariance_m2=cov_a[n].copy(), snr_db={"H": oh.snr_db, "V": ov.snr_db},
                                 observations={"H": oh, "V": ov}, method=c.method)
        if history and c.method == "mifly":
            for n in range(n_good):
                if isinstance(out[good[n]], PoseFix):
                    self._remember(float(t_fix[n]), pos[n])
        return out

    # ------------------------------------------------------------------------------------------------------
    def _remember(self, t: float, pos: np.ndarray) -> None:
        hist = self._history
        if hist and t <= hist[-1][0]:
            hist.clear()  # time went backwards (a new recording): forget
        hist.append((t, pos.copy()))
        while hist and hist[0][0] < t - self.config.velocity_window_s:
            hist.pop(0)

    def _fix_velocity(self, t_fix: np.ndarray, pos: np.ndarray, history: bool) -> np.ndarray:
        """Drone velocity (anchor frame) at each fix from a line fitted to the fixes of the preceding
        ``velocity_window_s`` (this call's earlier fixes for a batch; the remembered ones one at a time). NaN
        where fewer than :data:`MIN_VELOCITY_FIXES` are available."""
        w = self.config.velocity_window_s
        out = np.full((len(t_fix), 3), np.nan)
        if w <= 0:
            return out
        if history:
            hist = [h for h in self._history if t_fix[0] - w <= h[0] < t_fix[0]]
            if len(hist) >= MIN_VELOCITY_FIXES:
                tt = np.array([h[0] for h in hist])
                pp = np.array([h[1] for h in hist])
                out[0] = _slope(tt, pp)
            return self._clip_speed(out)
        order = np.argsort(t_fix, kind="stable")
        ts, ps = t_fix[order], pos[order]
        lo = np.searchsorted(ts, ts - w, side="left")
        for j in range(len(ts)):
            if j - lo[j] >= MIN_VELOCITY_FIXES:
                out[order[j]] = _slope(ts[lo[j]:j], ps[lo[j]:j])
        return self._clip_speed(out)

    def _clip_speed(self, v: np.ndarray) -> np.ndarray:
        """Velocities longer than ``max_speed_m_s`` (an outlier fix in the window) are scaled down to it."""
        n = np.linalg.norm(v, axis=1, keepdims=True)
        lim = self.config.max_speed_m_s
        return np.where(n > lim, v * (lim / np.where(n > lim, n, 1.0)), v)


def _rotvec(R: np.ndarray) -> np.ndarray:
    """Rotation vectors (axis × angle, rad) of rotation matrices ``(..., 3, 3)`` → ``(..., 3)``.

    Closed form (the skew part of R is sin θ [k]×) for angles below π/2 — the attitude changes over the rate
    window are a few degrees at most; larger ones go through scipy (stable near π).
    """
    skew = 0.5 * np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], -1)
    sin_t = np.linalg.norm(skew, axis=-1)
    cos_t = 0.5 * (R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2] - 1.0)
    theta = np.arctan2(sin_t, cos_t)
    small = sin_t < 1e-8
    scale = np.where(small, 1.0 + theta * theta / 6.0, theta / np.where(small, 1.0, sin_t))
    out = skew * scale[..., None]
    big = cos_t <= 0.0
    if np.any(big):
        out[big] = Rotation.from_matrix(R[big]).as_rotvec()
    return out


def _rotvec_matrix(v: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` of rotation vectors ``v (..., 3)`` (rad): Rodrigues' formula."""
    theta2 = np.einsum("...i,...i->...", v, v)
    theta = np.sqrt(theta2)
    small = theta < 1e-4
    ts = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta2 / 6.0, np.sin(ts) / ts)  # sin θ / θ
    b = np.where(small, 0.5 - theta2 / 24.0, (1.0 - np.cos(ts)) / (ts * ts))  # (1 − cos θ) / θ²
    K = np.zeros(v.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2], K[..., 1, 2] = -v[..., 2], v[..., 1], -v[..., 0]
    K[..., 1, 0], K[..., 2, 0], K[..., 2, 1] = v[..., 2], -v[..., 1], v[..., 0]
    return np.eye(3) + a[..., None, None] * K + b[..., None, None] * (K @ K)


def _slope(t: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Least-squares slope of ``p (n, 3)`` against ``t (n,)``."""
    tc = t - t.mean()
    return (tc[:, None] * (p - p.mean(axis=0))).sum(axis=0) / max(float(tc @ tc), 1e-12)


def _pair_closest(th: np.ndarray, tv: np.ndarray, max_dt_s: float) -> list:
    """For sorted H times, the index of the closest not-yet-used sorted V time (−1 if none left), greedily in
    H time order. A V frame is used up only by a pair within ``max_dt_s``."""
    used = np.zeros(tv.shape[0], dtype=bool)
    out = []
    for t in th:
        j = int(np.searchsorted(tv, t))
        left = j - 1
        while left >= 0 and used[left]:
            left -= 1
        right = j
        while right < tv.shape[0] and used[right]:
            right += 1
        cands = [k for k in (left, right) if 0 <= k < tv.shape[0]]
        if not cands:
            out.append(-1)
            continue
        best = min(cands, key=lambda k: abs(tv[k] - t))
        if abs(tv[best] - t) <= max_dt_s:
            used[best] = True
        out.append(best)
    return out

