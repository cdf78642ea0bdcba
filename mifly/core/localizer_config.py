"""The single-shot localizer's settings: :class:`LocalizerConfig` (validated on construction) and the method names.

``method`` picks ours ("mifly") or the paper's plain method ("baseline", hw_docs/localizer.md); the other fields set
the search window (m), the detection test, the checks every observation passes and the motion compensation — units
in the names.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["LocalizerConfig", "METHODS", "KERNELS", "DEFAULT_SNR_THRESHOLD_DB"]

METHODS = ("mifly", "baseline")
#: Implementations of ours' estimator (hw_docs/localizer.md §8.4): "numba" the compiled kernel
#: (:mod:`mifly.core.dsp.numba_kernels`), "numpy" the reference, "auto" numba where it is importable.
KERNELS = ("auto", "numpy", "numba")
#: Eq. 7 threshold per method when LocalizerConfig.snr_threshold_db is None, dB (hw_docs/localizer.md §5). Ours
#: has none: it decides by the detection test (``false_alarm_probability``); Eq. 7 is still reported.
DEFAULT_SNR_THRESHOLD_DB = {"mifly": None, "baseline": 8.0}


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
            :data:`mifly.core.observations.RX_DIFF_SIGMA` σ of the difference's noise at the measured SNR, if that
            is larger).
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
        batch_size: frames processed together by :meth:`mifly.core.localizer.Localizer.run`.
        kernels: ours' estimator implementation, one of :data:`KERNELS`: "auto" (the default) is the environment
            variable ``MIFLY_KERNELS`` if set, else "numba" where numba is importable; "numba" where it is not (or
            for a chirp it does not support) runs "numpy" and says so (``Localizer.kernels_status``).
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
    kernels: str = "auto"

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {self.method!r}")
        if self.snr_threshold_db is None:
            object.__setattr__(self, "snr_threshold_db", DEFAULT_SNR_THRESHOLD_DB[self.method])
        if self.kernels not in KERNELS:
            raise ValueError(f"kernels must be one of {KERNELS}, got {self.kernels!r}")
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
