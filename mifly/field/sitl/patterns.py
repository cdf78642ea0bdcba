"""Setpoint patterns of ``mifly sitl``, in the anchor frame (hw_docs/frames.md §2). Pure.

A pattern is a function of the time since it began: the position setpoint ``(3,)`` m, its velocity ``(3,)`` m/s and
its acceleration ``(3,)`` m/s² (both fed forward to the autopilot's position controller; a setpoint that stops dead
at a corner makes the vehicle overshoot it). All patterns start and end at the start point ``s``:

* ``hover`` — ``s`` throughout.
* ``square`` — a horizontal square of ``side_m`` (1 m) centred on ``s``, each side a minimum-jerk move (position
  ``a + (b − a)(10τ³ − 15τ⁴ + 6τ⁵)``) peaking at ``speed_m_s`` (0.5 m/s) mid-side, with a ``dwell_s`` (1 s) stop at
  each corner: ``s`` → corner (−½, −½) → (+½, −½) → (+½, +½) → (−½, +½) → (−½, −½) …
  (x right along the anchor face, y towards the anchor), laps until the time is up, then back to ``s``. Each leg
  is a :class:`Leg`, so a report can check the vehicle moved the way the setpoint did on it.
* ``figure8`` — ``s + (a sin ωt, b sin 2ωt, 0)`` with a = 0.5 m, b = 0.3 m and ω for a top speed of ``speed_m_s``.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mifly.core.validate import as_finite_array, check_range

__all__ = ["PATTERNS", "Leg", "Pattern", "make_pattern"]

PATTERNS = ("hover", "square", "figure8")


@dataclass(frozen=True)
class Leg:
    """One straight move of a pattern: from ``start_m`` to ``end_m`` (anchor frame) during ``[t0_s, t1_s]``."""

    t0_s: float
    t1_s: float
    start_m: np.ndarray
    end_m: np.ndarray


@dataclass(frozen=True)
class Pattern:
    """A setpoint pattern (module docstring). ``duration_s``: time until it is back at the start point."""

    name: str
    start_m: np.ndarray
    duration_s: float
    legs: tuple = ()
    _figure8: tuple | None = None

    def setpoint(self, t_s: float) -> tuple[np.ndarray, np.ndarray]:
        """``(position (3,), velocity (3,))`` at ``t_s`` s after the pattern began (held at the start outside)."""
        p, v, _ = self.setpoint_full(t_s)
        return p, v

    def setpoint_full(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(position (3,), velocity (3,), acceleration (3,))`` at ``t_s`` s after the pattern began."""
        t = float(t_s)
        z = np.zeros(3)
        if self._figure8 is not None:
            a, b, w = self._figure8
            if 0.0 <= t <= self.duration_s:
                off = np.array([a * math.sin(w * t), b * math.sin(2 * w * t), 0.0])
                vel = np.array([a * w * math.cos(w * t), 2 * b * w * math.cos(2 * w * t), 0.0])
                acc = np.array([-a * w * w * math.sin(w * t), -4 * b * w * w * math.sin(2 * w * t), 0.0])
                return self.start_m + off, vel, acc
            return self.start_m.copy(), z, z.copy()
        for leg in self.legs:
            if leg.t0_s <= t < leg.t1_s:
                T = leg.t1_s - leg.t0_s
                u = (t - leg.t0_s) / T
                f = u ** 3 * (10 - 15 * u + 6 * u * u)
                df = 30 * u * u * (1 - u) ** 2 / T
                ddf = 60 * u * (1 - u) * (1 - 2 * u) / (T * T)
                d = leg.end_m - leg.start_m
                return leg.start_m + f * d, df * d, ddf * d
        # between legs (a dwell) or outside: hold where the last leg before t ended
        before = [leg for leg in self.legs if leg.t1_s <= t]
        return (before[-1].end_m.copy() if before and t <= self.duration_s else self.start_m.copy()), z, z.copy()


def make_pattern(name: str, start_m, seconds: float, *, side_m: float = 1.0, speed_m_s: float = 0.5,
                 dwell_s: float = 1.0) -> Pattern:
    """The pattern ``name`` from ``start_m`` (anchor frame, (3,)) lasting about ``seconds`` (module docstring)."""
    if name not in PATTERNS:
        raise ValueError(f"pattern must be one of {', '.join(PATTERNS)}, got {name!r}")
    s = as_finite_array(start_m, "start_m", shape=(3,))
    check_range(seconds, "seconds", 0.0, 3600.0, lo_open=True)
    check_range(side_m, "side_m", 0.05, 10.0)
    check_range(speed_m_s, "speed_m_s", 0.05, 3.0)
    check_range(dwell_s, "dwell_s", 0.0, 60.0)
    if name == "hover":
        return Pattern("hover", s, float(seconds))
    if name == "figure8":
        a, b = 0.5 * side_m, 0.3 * side_m
        w = speed_m_s / math.hypot(a, 2 * b)
        period = 2 * math.pi / w
        laps = max(1, int(seconds // period))
        return Pattern("figure8", s, laps * period, _figure8=(a, b, w))
    h = 0.5 * side_m
    corners = [s + np.array(c) for c in ((-h, -h, 0.0), (h, -h, 0.0), (h, h, 0.0), (-h, h, 0.0))]
    legs = []
    t = 0.0

    def go(a, b):  # a minimum-jerk move peaks at 1.875× its mean speed: its duration makes the peak speed_m_s
        nonlocal t
        T = 1.875 * float(np.linalg.norm(b - a)) / speed_m_s
        legs.append(Leg(t, t + T, a.copy(), b.copy()))
        t += T + dwell_s

    go(s, corners[0])
    pos, i = corners[0], 0
    lap_s = 4 * (1.875 * side_m / speed_m_s + dwell_s)
    while t + lap_s + 1.875 * math.hypot(h, h) / speed_m_s <= seconds or i == 0:
        for k in range(1, 5):
            nxt = corners[k % 4]
            go(pos, nxt)
            pos = nxt
        i += 1
    go(pos, s)
    return Pattern("square", s, t, tuple(legs))
