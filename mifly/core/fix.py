"""Result records of the localizer: one radar's observation, a 6DoF pose fix, and "no fix" with its reason."""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True, eq=False)
class RadarObservation:
    """What one radar frame says about the anchor (calibration applied).

    Attributes:
        radar: "H" or "V".
        t_s: the observation time, host clock: the frame's stamp minus the radar's calibrated ``latency_s`` and
            minus the sampling-centroid offset Δ (``ChirpConfig.sampling_centroid_offset_s``, 0.102 ms for 64
            samples over a 300-µs ramp; hw_docs/frames.md §8): the frame's sampling centroid, s.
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
        detection_ratio: ours' detection statistic over its threshold (≥ 1 for every observation; NaN for the
            baseline, which gates on ``snr_db``).
        var_radial_velocity_m2_s2: variance of ``radial_velocity_m_s`` at the measured SNR, (m/s)² (optional: NaN
            when not computed; :func:`mifly.core.ekf.doppler.with_doppler_variance` fills it from ``snr_post_fft_db``
            and the chirp, hw_docs/fusion.md §3).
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
    detection_ratio: float = float("nan")
    var_radial_velocity_m2_s2: float = float("nan")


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
        reason: human-readable. Each failing part is ``"<who>: <short reason>: <details>"`` and the parts are
            joined by ``"; "``; ``<who>`` is a radar name ("H", "V") when a radar is at fault, so a pair whose
            two radars both failed starts with ``"H: …; V: …"``. ``<short reason>`` is a fixed phrase without
            numbers (countable); numbers go into ``<details>``.
        radar: "H" or "V" when exactly one radar is at fault, else None (both radars / pairing / IMU / geometry).
        reasons: ``{who: short reason}`` for every failing part (who = "H", "V", or "pair" for a reason that is
            not one radar's); empty only for records built by hand.
        details: ``{who: details}`` (the numbers behind each short reason; may be empty strings).
    """

    t_s: float
    reason: str
    radar: str | None = None
    reasons: dict = field(default_factory=dict)
    details: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return False

    @property
    def key(self) -> str:
        """The reason without details, e.g. ``"H: anchor not detected; V: anchor not detected"`` (for counting)."""
        if not self.reasons:
            return self.reason
        return "; ".join(f"{who}: {why}" for who, why in self.reasons.items())

    @classmethod
    def of(cls, t_s: float, who: str, why: str, detail: str = "") -> "NoFix":
        """One failing part: ``who`` = "H"/"V" (a radar) or "pair"; ``why`` a short fixed phrase."""
        text = f"{who}: {why}" + (f": {detail}" if detail else "")
        return cls(float(t_s), text, who if who in ("H", "V") else None, {who: why}, {who: detail})

    @classmethod
    def combine(cls, t_s: float, parts: list) -> "NoFix":
        """All of ``parts`` (NoFix records, e.g. both radars') as one NoFix at ``t_s``, in the given order."""
        reasons, details, texts = {}, {}, []
        for p in parts:
            texts.append(p.reason)
            reasons.update(p.reasons or {p.radar or "pair": p.reason})
            details.update(p.details)
        radars = {p.radar for p in parts}
        radar = next(iter(radars)) if len(radars) == 1 else None
        return cls(float(t_s), "; ".join(texts), radar, reasons, details)
