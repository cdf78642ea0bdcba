"""The radar's analog IF chain and oscillator: high-pass / anti-alias filter response, and VCO phase noise.

The Position2Go's receive chain (BGT24MTR12 mixer → IF amplifier with a high-pass → PGA → anti-alias low-pass →
ADC) filters I and Q each with the same real analog filter, so a complex IF tone at frequency ``f`` (either sign)
is scaled by ``H(j2πf)`` with ``H(−f) = conj(H(f))``: equal magnitude on both halves of the complex spectrum. The
corner frequencies and orders of the real board are not published (Infineon AN553 lists the chain, not the
corners): every value here is configuration, and the defaults are labelled as assumptions in
hw_docs/simulator.md §10.

Tones are filtered in steady state at their **analog** frequency (before the ADC folds them modulo fs), which is
what decides whether a square-wave harmonic above fs/2 aliases into the band at full strength or attenuated. The
high-pass start-up transient at each chirp start and the filtering of thermal noise are not modelled (the noise
is taken as white at the ADC).

Phase noise: with the TX and the LO from the same VCO, the de-chirped IF of an echo delayed by τ carries
``φ(t) − φ(t − τ)``. For a VCO with Lorentzian-equivalent linewidth Δν (phase diffusion) that residual is Gaussian
with variance ``2π Δν τ`` and independent from one ADC sample to the next (samples are µs apart, τ is ns).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from mifly.core.validate import check_range

__all__ = ["IfChain", "residual_phase_noise_std_rad"]


@dataclass(frozen=True)
class IfChain:
    """Analog IF filters (Butterworth) and oscillator phase noise of one radar.

    Attributes:
        highpass_hz: −3 dB corner of the IF high-pass, Hz (0: none).
        highpass_order: its order (1…8).
        lowpass_hz: −3 dB corner of the anti-alias low-pass, Hz (0: none).
        lowpass_order: its order (1…8).
        phase_noise_linewidth_hz: Lorentzian-equivalent VCO linewidth Δν, Hz (0: none).
    """

    highpass_hz: float = 0.0
    highpass_order: int = 1
    lowpass_hz: float = 0.0
    lowpass_order: int = 4
    phase_noise_linewidth_hz: float = 0.0

    def __post_init__(self):
        check_range(self.highpass_hz, "highpass_hz", 0.0, 1e6)
        check_range(self.lowpass_hz, "lowpass_hz", 0.0, 1e8)
        for name in ("highpass_order", "lowpass_order"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not 1 <= v <= 8:
                raise ValueError(f"{name} must be an integer within 1…8, got {v!r}")
        if self.lowpass_hz and self.highpass_hz and self.lowpass_hz <= self.highpass_hz:
            raise ValueError(f"lowpass_hz ({self.lowpass_hz}) must be above highpass_hz ({self.highpass_hz})")
        check_range(self.phase_noise_linewidth_hz, "phase_noise_linewidth_hz", 0.0, 1e7)

    @property
    def filters(self) -> bool:
        """True if any filter is configured."""
        return bool(self.highpass_hz or self.lowpass_hz)

    @cached_property
    def _zpk(self) -> list:
        from scipy import signal  # here, not at import: scipy.signal takes ~1 s to load, and most flights use no filter

        out = []
        if self.highpass_hz:
            out.append(signal.butter(self.highpass_order, 2 * math.pi * self.highpass_hz, "highpass", analog=True,
                                     output="zpk"))
        if self.lowpass_hz:
            out.append(signal.butter(self.lowpass_order, 2 * math.pi * self.lowpass_hz, "lowpass", analog=True,
                                     output="zpk"))
        return out

    def response(self, f_hz) -> np.ndarray:
        """Complex gain ``H(j2πf)`` at IF frequencies ``f_hz`` (any shape, either sign), same shape."""
        from scipy import signal

        f = np.asarray(f_hz, dtype=float)
        h = np.ones(f.shape, dtype=complex)
        for z, p, k in self._zpk:
            _, hz = signal.freqs_zpk(z, p, k, worN=2 * np.pi * f.reshape(-1))
            h *= hz.reshape(f.shape)
        return h

    @cached_property
    def _lowpass_residues(self):
        from scipy import signal

        z, p, k = signal.butter(self.lowpass_order, 2 * math.pi * self.lowpass_hz, "lowpass", analog=True,
                                output="zpk")
        # Partial fractions of an all-pole filter: h(t) = Σ r_i exp(p_i t) for t ≥ 0.
        r, poles, _ = signal.residue(*signal.zpk2tf(z, p, k))
        return r, poles

    def lowpass_impulse_response(self, t_s) -> np.ndarray:
        """Impulse response ``h(t)`` of the anti-alias low-pass alone, 1/s (∫h dt = 1), at times ``t_s`` (any
        shape; 0 for t < 0). Raises ValueError when no low-pass is configured."""
        if not self.lowpass_hz:
            raise ValueError("lowpass_hz must be set to compute the low-pass impulse response")
        r, poles = self._lowpass_residues
        t = np.asarray(t_s, dtype=float)
        tt = np.maximum(t, 0.0)[..., None]
        h = np.real(np.sum(r * np.exp(poles * tt), axis=-1))
        return np.where(t >= 0.0, h, 0.0)

    def lowpass_settle_s(self) -> float:
        """Time after which the low-pass impulse response is negligible (< 1e-4 of its peak), s."""
        return 12.0 / (2 * math.pi * self.lowpass_hz) * self.lowpass_order if self.lowpass_hz else 0.0


def residual_phase_noise_std_rad(linewidth_hz: float, delay_s) -> np.ndarray:
    """Standard deviation of ``φ(t) − φ(t − τ)`` for a VCO of linewidth Δν and echo delay τ, rad."""
    return np.sqrt(2.0 * math.pi * float(linewidth_hz) * np.abs(np.asarray(delay_s, dtype=float)))
