"""A first-principles FMCW IF generator for the localizer's tests (hw_docs/frames.md §5–6), and its own checks.

Independent of ``mifly.sim``: the de-chirped IF of an echo with delay τ is ``exp(j2π(kτ t + f0 τ − kτ²/2))``
(``I + jQ = TX · conj(RX)``), the anchor multiplies its echo by a 0/1 square wave at ``f_mod`` running in absolute
time, RX k sits at ``x_r = ∓d/2`` so its delay is ``(2r − x_k s)/c``. Other test modules import from here.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mifly.core.frames import DEFAULT_MOUNTING, euler_to_matrix
from radar_hal.config import SPEED_OF_LIGHT_M_S as C, ChirpConfig
from radar_hal.frame import RadarFrame

NOISE_SIGMA = 3.0  # complex noise std per sample, ADC codes (E|w|² = σ²)


@dataclass
class Scene:
    """What one radar sees: anchor echo(es), clutter, noise. Powers as post-FFT SNR per chirp per RX, dB."""

    range_m: float = 2.0
    sin_angle: float = 0.0
    velocity_m_s: float = 0.0
    f_mod_hz: float = 40e3
    eta_db: float = 20.0  # of one first-order sideband
    anchor: bool = True
    square_wave: bool = True  # False: only the two first-order sidebands
    mod_phase_rad: float = 0.3
    cross_f_mod_hz: float | None = None
    cross_rel_db: float = -20.0
    clutter: list = field(default_factory=list)  # [(range_m, eta_db), ...]
    rx_range_offset_m: tuple = (0.0, 0.0)  # corrupt one RX (for the disagreement check)
    rx_phase_extra: float = 0.0  # the board's RX phase offset δ: added to Δφ = arg(X1·conj X2)
    range_extra_m: float = 0.0  # anchor internal delay / cables: added to the measured range
    iq_sign: int = 1


def anchor_if(cfg: ChirpConfig, sc: Scene, t0_s: float, rng: np.random.Generator) -> np.ndarray:
    """Complex IF cube ``(rx, chirps, samples)`` in ADC codes (noise included, no ADC offset)."""
    N, M = cfg.samples_per_chirp, cfg.chirps_per_frame
    k = cfg.slope_hz_per_s
    f0 = cfg.f_lower_hz
    t_fast = np.arange(N) / cfg.fs_hz
    t_chirp = t0_s + np.arange(M) * cfg.chirp_period_s
    T = t_chirp[:, None] + t_fast[None, :]  # absolute time (M, N)
    t_mid = t0_s + 0.5 * cfg.frame_duration_s
    x_rx = np.array([-0.5, 0.5]) * cfg.rx_spacing_m
    out = np.zeros((2, M, N), complex)
    sig = NOISE_SIGMA

    def echo(r_of_t, s, rx_extra=(0.0, 0.0), delta=0.0):
        e = np.empty((2, M, N), complex)
        for i in range(2):
            tau = (2.0 * (r_of_t + rx_extra[i]) - x_rx[i] * s) / C
            e[i] = np.exp(2j * np.pi * (k * tau * t_fast[None, :] + f0 * tau - 0.5 * k * tau ** 2)
                          + 1j * delta * (0.5 if i == 0 else -0.5))
        return e

    r_t = sc.range_m + sc.range_extra_m + sc.velocity_m_s * (T - t_mid)
    if sc.anchor:
        a1 = sig * np.sqrt(10 ** (sc.eta_db / 10) / N)  # first-order sideband amplitude
        for f_m, rel_db in [(sc.f_mod_hz, 0.0)] + ([(sc.cross_f_mod_hz, sc.cross_rel_db)] if sc.cross_f_mod_hz else []):
            ph = 2 * np.pi * f_m * T + sc.mod_phase_rad
            if sc.square_wave:
                m = (np.sin(ph) >= 0).astype(float)  # 0/1 at 50 % duty: first-order coefficient 1/π
                amp = a1 * np.pi
            else:
                m = 2.0 * np.cos(ph)  # exactly the two first-order sidebands
                amp = a1
            out += amp * 10 ** (rel_db / 20) * m * echo(r_t, sc.sin_angle, sc.rx_range_offset_m, sc.rx_phase_extra)
    for r_c, eta_c in sc.clutter:
        out += sig * np.sqrt(10 ** (eta_c / 10) / N) * echo(np.full_like(T, r_c), 0.1)
    out += sig / np.sqrt(2) * (rng.standard_normal(out.shape) + 1j * rng.standard_normal(out.shape))
    return np.conj(out) if sc.iq_sign == -1 else out


def to_frame(iq: np.ndarray, t_s: float, number: int = 0) -> RadarFrame:
    """ADC codes (offset 2048, 12 bit) in wire order ``(chirps, rx, 2, samples)``."""
    I = np.clip(np.rint(2048 + iq.real), 0, 4095)
    Q = np.clip(np.rint(2048 + iq.imag), 0, 4095)
    codes = np.stack([I, Q], axis=2).transpose(1, 0, 2, 3).astype(np.uint16)
    return RadarFrame(frame_number=number, timestamp_s=t_s, codes=codes)


def radar_view(p_anchor_body, radar: str, R_mount=None, arm=None):
    """Range and direction cosine of an anchor at body position ``p`` seen by a radar (frames.md §5.1)."""
    R0, a0 = DEFAULT_MOUNTING[radar]
    R = R0 if R_mount is None else R_mount
    a = a0 if arm is None else arm
    d = R.T @ (np.asarray(p_anchor_body, float) - a)
    r = float(np.linalg.norm(d))
    return r, float(d[0] / r)


def pose_truth(p_drone_a, rpy):
    """Anchor in body for a drone at ``p_drone_a`` with attitude ``rpy``: ``p_anch^df = −Rᵀ p``."""
    R = euler_to_matrix(*rpy)
    return -R.T @ np.asarray(p_drone_a, float), R


# ---- self-checks of the generator ------------------------------------------------------------------------
def test_generator_puts_the_sidebands_where_frames_md_says():
    cfg = ChirpConfig(chirps_per_frame=1)
    rng = np.random.default_rng(0)
    sc = Scene(range_m=2.25, eta_db=40.0, square_wave=False)
    x = anchor_if(cfg, sc, 0.0, rng)[0, 0]
    spec = np.abs(np.fft.fftshift(np.fft.fft(x)))
    kb = 2.25 / cfg.range_resolution_m  # 3.0 bins exactly
    bins = np.arange(-32, 32)
    top2 = sorted(bins[np.argsort(spec)[-2:]])
    assert top2 == [round(kb - 12), round(kb + 12)]


def test_generator_rx2_leads_for_positive_angle():
    cfg = ChirpConfig(chirps_per_frame=1)
    sc = Scene(range_m=2.25, eta_db=60.0, sin_angle=0.5, square_wave=False)
    x = anchor_if(cfg, sc, 0.0, np.random.default_rng(1))
    k = int(round(2.25 / cfg.range_resolution_m - 12)) % 64
    X = np.fft.fft(x[:, 0], axis=-1)[:, k]
    assert np.angle(X[0] * np.conj(X[1])) > 0
