"""Link budget of the simulator: antenna patterns, polarization coupling, and the amplitude scale in ADC codes.

All functions are pure and vectorized. Amplitudes are in ADC codes (the complex IF before quantization).
"""
from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

__all__ = ["pattern_power_gain", "polarization_coupling", "polarization_couplings", "sideband_amplitude_codes",
           "ANCHOR_POLARIZATION",
           "ANCHOR_BORESIGHT", "BACKLOBE_POWER"]

#: Polarization (E-field) of the anchor's antenna sets in the anchor frame (hw_docs/frames.md §2).
ANCHOR_POLARIZATION = {"H": np.array([1.0, 0.0, 0.0]), "V": np.array([0.0, 0.0, 1.0])}
#: The anchor faces the drone: its boresight is −y_a.
ANCHOR_BORESIGHT = np.array([0.0, -1.0, 0.0])
#: One-way power gain behind the antenna face (front-to-back ratio 30 dB).
BACKLOBE_POWER = 1e-3


def pattern_power_gain(cos_off_boresight, beamwidth_deg: float) -> np.ndarray:
    """One-way power gain, 1 on boresight: ``max(cos θ, 0)^q`` with q set by the half-power beamwidth, floored at
    ``BACKLOBE_POWER``. ``cos_off_boresight`` any shape."""
    c = np.clip(np.asarray(cos_off_boresight, dtype=float), 0.0, 1.0)
    return np.maximum(c ** _pattern_exponent(beamwidth_deg), BACKLOBE_POWER)


@lru_cache(maxsize=16)
def _pattern_exponent(beamwidth_deg: float) -> float:
    half = math.radians(beamwidth_deg) / 2.0
    return math.log(0.5) / math.log(math.cos(half))


def polarization_coupling(los_unit, e_radar, p_antenna, isolation_db: float) -> np.ndarray:
    """Two-way amplitude coupling between a radar polarized along ``e_radar`` and an anchor antenna polarized along
    ``p_antenna`` over the line of sight ``los_unit`` (all (..., 3), anchor frame).

    Both polarization vectors are projected onto the plane ⊥ the line of sight and normalized; the ideal coupling
    is ``(ê·p̂)²`` (receive, then re-emit). A finite isolation adds a floor ``f = 10^(−iso/20)`` in power:
    ``sqrt((ê·p̂)⁴ + f²) / sqrt(1 + f²)``, so co-pol aligned gives 1 and crossed gives exactly ``f``.
    """
    u = np.asarray(los_unit, dtype=float)

    def perp(v):
        v = np.broadcast_to(np.asarray(v, dtype=float), u.shape)
        w = v - np.sum(v * u, axis=-1, keepdims=True) * u
        n = np.linalg.norm(w, axis=-1, keepdims=True)
        return w / np.where(n > 1e-12, n, 1.0)

    c = np.sum(perp(e_radar) * perp(p_antenna), axis=-1) ** 2
    f = 10.0 ** (-isolation_db / 20.0)
    return np.sqrt(c ** 2 + f ** 2) / math.sqrt(1.0 + f ** 2)


def polarization_couplings(los_unit, e_radar, p_antennas, isolation_db: float) -> np.ndarray:
    """:func:`polarization_coupling` for K anchor antennas ``p_antennas`` (K, 3) at once → ``(K,) + los.shape[:-1]``;
    ``los_unit`` and ``e_radar`` (..., 3) of the same shape. Element by element the same operations as K calls (the
    same bits), the radar's projection computed once."""
    u = np.asarray(los_unit, dtype=float)
    p = np.asarray(p_antennas, dtype=float).reshape((-1,) + (1,) * (u.ndim - 1) + (3,))

    def perp(v):
        w = v - np.add.reduce(v * u, axis=-1, keepdims=True) * u
        n = np.sqrt(np.add.reduce(w * w, axis=-1, keepdims=True))
        return w / np.where(n > 1e-12, n, 1.0)

    c = np.add.reduce(perp(np.asarray(e_radar, dtype=float)) * perp(p), axis=-1) ** 2
    f = 10.0 ** (-isolation_db / 20.0)
    return np.sqrt(c ** 2 + f ** 2) / math.sqrt(1.0 + f ** 2)


def sideband_amplitude_codes(snr_db: float, noise_rms_codes: float, n_samples: int) -> float:
    """Tone amplitude ``a`` (codes) with post-FFT SNR ``η = N a² / σ²`` for N samples of complex noise σ."""
    return noise_rms_codes * math.sqrt(10.0 ** (snr_db / 10.0) / n_samples)
