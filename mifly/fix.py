"""Result records of the localizer: one radar's observation, a 6DoF pose fix, and "no fix" with its reason."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True, eq=False)
class RadarObservation:
    """What one radar frame says about the anchor (calibration applied).

    Attributes:
        radar: "H" or "V".
        t_s: the frame's time stamp (host clock), s.
        range_m: one-way range from the radar's origin to the anchor, m (range bias removed; Doppler-corrected
            for method "mifly" when the frame has ≥ 2 chirps).
        sin_angle: direction cosine along the radar's RX baseline, ``sin φ`` (RX phase offset removed).
        angle_rad: ``arcsin(sin_angle)``, rad.
        snr_db: the paper's Eq. 7 SNR, dB (method "mifly": the smaller of the two sidebands').
        snr_post_fft_db: estimated post-FFT SNR per chirp and RX of the anchor sideband(s), dB.
        f_mod_measured_hz: modulation frequency measured from the sideband spacing, Hz (NaN for the baseline,
            which assumes the nominal one).
        range_rx_m: (2,) range seen by RX1 and RX2 alone, m.
        radial_velocity_m_s: radial velocity from the sidebands' carrier-phase progression, m/s, positive =
            range increasing (NaN for the baseline or single-chirp frames).
        var_range_m2, var_sin: CRB-style variances at the measured SNR (hw_docs/localizer.md §6).
    """

    radar: str
    t_s: float
    range_m: float
    sin_angle: float
    angle_rad: float
    snr_db: float
    snr_post_fft_db: float
    f_mod_measured_hz: float
    range_rx_m: np.ndarray
    radial_velocity_m_s: float
    var_range_m2: float
    var_sin: float


@dataclass(frozen=True, eq=False)
class PoseFix:
    """A single-shot 6DoF fix (hw_docs/frames.md §9).

    Attributes:
        t_s: fix time = mean of the two paired frames' stamps (host clock), s.
        position_m: (3,) ``p_drone^a``, the drone in the anchor frame, m.
        R_df_a: (3, 3) attitude, body → anchor (from the IMU at ``t_s + imu_time_offset_s``).
        rpy_rad: (3,) roll, pitch, yaw of ``R_df_a``.
        quat_wxyz: (4,) the same attitude, Hamilton scalar-first, w ≥ 0.
        anchor_in_body_m: (3,) ``p_anch^df``, m.
        covariance_m2: (3, 3) covariance of ``position_m`` in the anchor frame, m² (measurement noise only).
        snr_db: {"H": dB, "V": dB}, the paper's SNR of each radar.
        observations: {"H": RadarObservation, "V": RadarObservation}.
        method: "mifly" or "baseline".
    """

    t_s: float
    position_m: np.ndarray
    R_df_a: np.ndarray
    rpy_rad: np.ndarray
    quat_wxyz: np.ndarray
    anchor_in_body_m: np.ndarray
    covariance_m2: np.ndarray
    snr_db: dict = field(default_factory=dict)
    observations: dict = field(default_factory=dict)
    method: str = "mifly"

    @property
    def ok(self) -> bool:
        return True


@dataclass(frozen=True)
class NoFix:
    """No pose for this frame (pair), and why.

    Attributes:
        t_s: time of the frame or fix that failed, s.
        reason: human-readable, starting with the radar's name when one radar is at fault.
        radar: "H", "V" or None (both / pairing / IMU).
    """

    t_s: float
    reason: str
    radar: str | None = None

    @property
    def ok(self) -> bool:
        return False
