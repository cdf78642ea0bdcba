"""The anchor's square-wave antenna switching: parameters and its Fourier series in absolute time.

The HMC547 switches route each antenna set (H, V) either to a matched load or to the re-emitting amplifier, so the
echo of that set is multiplied by ``m(t) ∈ {0, 1}`` (hw_docs/frames.md §6). With duty D and the switch "on" during
the first ``D`` of each period starting at ``t0``::

    m(t) = Σ_n c_n exp(j 2π n f (t − t0)),   c_0 = D,   c_n = (1 − exp(−j 2π n D)) / (j 2π n)

so |c_n| = |sin(π n D)| / (π |n|): odd n only at 50 % duty, plus the DC term D (the unmodulated residue at the
true beat frequency). The series is truncated at ``|n| ≤ max_harmonic``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import lru_cache

import numpy as np

from mifly.core.validate import check_range

__all__ = ["AnchorModulation", "fourier_coefficients", "modulation_waveform", "modulation_waveforms", "CHANNELS"]

#: The anchor's antenna sets, each switched at its own frequency.
CHANNELS = ("H", "V")


@dataclass(frozen=True)
class AnchorModulation:
    """Square-wave switching of the anchor's H and V antenna sets.

    Attributes:
        f_h_hz, f_v_hz: nominal switching frequencies of the H and V sets, Hz.
        duty_h, duty_v: fraction of each period the set re-emits (0 < D < 1).
        enabled_h, enabled_v: a disabled set never re-emits (m ≡ 0).
        clock_error_ppm: the anchor clock's frequency error; both sets run at ``f · (1 + ppm·1e-6)``.
        max_harmonic: highest |n| of the Fourier series that is synthesized (≥ 1).
    """

    f_h_hz: float = 40e3
    f_v_hz: float = 66e3
    duty_h: float = 0.5
    duty_v: float = 0.5
    enabled_h: bool = True
    enabled_v: bool = True
    clock_error_ppm: float = 0.0
    max_harmonic: int = 7

    def __post_init__(self):
        check_range(self.f_h_hz, "f_h_hz", 0.0, 10e6, lo_open=True)
        check_range(self.f_v_hz, "f_v_hz", 0.0, 10e6, lo_open=True)
        check_range(self.duty_h, "duty_h", 0.0, 1.0, lo_open=True, hi_open=True)
        check_range(self.duty_v, "duty_v", 0.0, 1.0, lo_open=True, hi_open=True)
        check_range(self.clock_error_ppm, "clock_error_ppm", -1e5, 1e5)
        if not isinstance(self.max_harmonic, (int, np.integer)) or isinstance(self.max_harmonic, bool) \
                or not (1 <= self.max_harmonic <= 99):
            raise ValueError(f"max_harmonic must be an integer within 1…99, got {self.max_harmonic!r}")
        for name in ("enabled_h", "enabled_v"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise ValueError(f"{name} must be a bool, got {getattr(self, name)!r}")

    def actual_hz(self, channel: str) -> float:
        """Switching frequency the anchor really produces (clock error included), Hz."""
        f = self.f_h_hz if _channel(channel) == "H" else self.f_v_hz
        return f * (1.0 + self.clock_error_ppm * 1e-6)

    def duty(self, channel: str) -> float:
        return self.duty_h if _channel(channel) == "H" else self.duty_v

    def enabled(self, channel: str) -> bool:
        return bool(self.enabled_h if _channel(channel) == "H" else self.enabled_v)

    def with_(self, **changes) -> "AnchorModulation":
        """A validated copy with some fields changed."""
        return replace(self, **changes)


def _channel(channel: str) -> str:
    if channel not in CHANNELS:
        raise ValueError(f"channel must be one of {CHANNELS}, got {channel!r}")
    return channel


def fourier_coefficients(duty: float, max_harmonic: int) -> tuple[np.ndarray, np.ndarray]:
    """Harmonic numbers ``n = −M…M`` (2M+1,) and complex coefficients ``c_n`` (2M+1,) of the 0/1 square wave."""
    check_range(duty, "duty", 0.0, 1.0, lo_open=True, hi_open=True)
    n = np.arange(-max_harmonic, max_harmonic + 1)
    c = np.empty(n.shape, dtype=complex)
    nz = n != 0
    c[nz] = (1.0 - np.exp(-2j * np.pi * n[nz] * duty)) / (2j * np.pi * n[nz])
    c[~nz] = duty
    return n, c


def fractional_cycles(x, out: np.ndarray | None = None) -> np.ndarray:
    """``np.mod(x, 1.0)`` for a float array (into ``out``, not ``x`` itself, if given), the same values bit for bit,
    several times faster: for ``x ≥ 0``, ``x − floor(x)`` is exact and equals ``fmod(x, 1)``, which is numpy's float
    remainder there (+0 for whole numbers); negative elements take np.mod itself."""
    x = np.asarray(x, dtype=float)
    f = np.floor(x, out=out)
    np.subtract(x, f, out=f)
    if x.size and x.min() < 0:
        neg = x < 0
        f[neg] = np.mod(x[neg], 1.0)
    return f


@lru_cache(maxsize=64)
def _coefficients(duty: float, max_harmonic: int) -> np.ndarray:
    """:func:`fourier_coefficients`' ``c_n`` (read-only), computed once per (duty, max_harmonic)."""
    c = fourier_coefficients(duty, max_harmonic)[1]
    c.flags.writeable = False
    return c


def modulation_waveforms(t_s: np.ndarray, f_hz, duty, t0_s, max_harmonic: int) -> np.ndarray:
    """:func:`modulation_waveform` (without ``coefficient_gain``) of K square waves at once: ``f_hz``, ``duty``,
    ``t0_s`` sequences of K → ``(K,) + t_s.shape``. Element by element the same operations as K separate calls (the
    same bits), with the per-call overhead once; K separate calls where the batch would reach numpy's temporary
    elision size (``2^18`` bytes, which turns ``c * conj(e_n)`` into ``conj(e_n) * c``: not bit-equal for complex)."""
    t = np.asarray(t_s, dtype=float)
    K = len(f_hz)
    if K * t.size * 16 >= 256 * 1024:
        return np.stack([modulation_waveform(t, f, d, t0, max_harmonic) for f, d, t0 in zip(f_hz, duty, t0_s)])
    col = (K,) + (1,) * t.ndim
    c = np.stack([_coefficients(float(d), max_harmonic) for d in duty]).reshape((K, 2 * max_harmonic + 1) + col[1:])
    f = np.asarray(f_hz, dtype=float).reshape(col)
    t0 = np.asarray(t0_s, dtype=float).reshape(col)
    frac = fractional_cycles((t[None] - t0) * f)
    e1 = np.exp(2j * np.pi * frac)
    m = np.empty(e1.shape, dtype=complex)
    m[...] = c[:, max_harmonic]
    e_n = np.ones_like(e1)
    # c_n e_n and c_−n conj(e_n) as one product per order: c_−n conj(e) = conj(conj(c_−n) e) bit for bit (the
    # complex product of conjugates is the conjugate of the product: the same real products, negated exactly).
    pair = np.empty((2,) + e1.shape, dtype=complex)
    coef = np.stack([c[:, max_harmonic + 1:], np.conj(c[:, max_harmonic - 1::-1])])  # (2, K, M, 1…): c_n, conj(c_−n)
    for order in range(1, max_harmonic + 1):
        np.multiply(e_n, e1, out=e_n)  # e_n = e_n · e1
        np.multiply(coef[:, :, order - 1], e_n, out=pair)
        np.conjugate(pair[1], out=pair[1])
        pair[0] += pair[1]
        m += pair[0]
    return m


def modulation_waveform(t_s: np.ndarray, f_hz: float, duty: float, t0_s: float, max_harmonic: int,
                        coefficient_gain: np.ndarray | None = None) -> np.ndarray:
    """Band-limited ``m(t)`` (complex, same shape as ``t_s``) on the absolute time axis ``t_s`` (s).

    The modulation runs continuously in absolute time, so its phase carries over from chirp to chirp.
    ``coefficient_gain`` (optional, ``(..., 2M+1)`` for ``n = −M…M``, leading axes broadcastable against
    ``t_s``) scales each harmonic's coefficient, e.g. by the IF filter's response at that harmonic's frequency.
    """
    n, c = fourier_coefficients(duty, max_harmonic)
    if coefficient_gain is not None:
        g = np.asarray(coefficient_gain)
        if g.shape[-1] != n.size:
            raise ValueError(f"coefficient_gain must have {n.size} entries on its last axis, got shape {g.shape}")
        c = c * g  # (..., 2M+1)
        c = np.moveaxis(c, -1, 0)  # (2M+1, ...): c[i] broadcasts against t_s
    # Reduce the phase argument to one period first: keeps precision for long flights.
    frac = fractional_cycles((np.asarray(t_s, dtype=float) - t0_s) * f_hz)
    e1 = np.exp(2j * np.pi * frac)
    m = np.full(e1.shape, c[max_harmonic], dtype=complex)
    e_n = np.ones_like(e1)
    for order in range(1, max_harmonic + 1):
        e_n = e_n * e1  # exp(j2π n frac) by recurrence: one complex exp per sample instead of 2M+1
        m += c[max_harmonic + order] * e_n + c[max_harmonic - order] * np.conj(e_n)
    return m


def square_wave(t_s: np.ndarray, f_hz: float, duty: float, t0_s: float) -> np.ndarray:
    """The ideal 0/1 switch state (for tests and plots), same shape as ``t_s``."""
    frac = np.mod((np.asarray(t_s, dtype=float) - t0_s) * f_hz, 1.0)
    return (frac < duty).astype(float)


def first_sideband_magnitude(duty: float) -> float:
    """|c_±1| = sin(π D) / π: the first-order sideband's share of the unmodulated echo amplitude."""
    return math.sin(math.pi * duty) / math.pi
