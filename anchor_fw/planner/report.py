"""The plan as text: :func:`spectrum_chart` draws the complex IF band [−fs/2, fs/2) one row per channel (one column
per FFT bin, or per group of bins), then lists every band (kHz, dB) and the tightest clearance of each used sideband
(bins). ``_spans`` splits a band that wraps around ±fs/2; the PNG (:mod:`anchor_fw.planner.plot`) uses it too.
"""
from __future__ import annotations

import math

from anchor_fw.planner.frequency_plan import Plan
from anchor_fw.planner.model import Component, _clearances

_SYMBOL_FIRST_USED = "#"
_SYMBOL_FIRST_UNUSED = "="
_SYMBOL_DC = "0"
_SYMBOL_CLUTTER = "C"


def _symbol(c: Component) -> str:
    if c.used:
        return _SYMBOL_FIRST_USED
    if abs(c.n) == 1:
        return _SYMBOL_FIRST_UNUSED
    if c.n == 0:
        return _SYMBOL_DC
    return str(abs(c.n)) if abs(c.n) < 10 else "+"


def _priority(sym: str) -> int:
    return {"#": 4, "=": 3, "C": 2}.get(sym, 1)


def _spans(low, high, fs):
    """Non-wrapping pieces of a wrapped band [low, high] (low > high when it wraps)."""
    if low <= high:
        return [(low, high)]
    return [(low, fs / 2), (-fs / 2, high)]


def spectrum_chart(plan_: Plan, width: int | None = None) -> str:
    """A text chart of the complex IF band [−fs/2, fs/2): the DC/clutter zone and every channel's bands.

    One row per channel; one column per FFT bin (or per group of bins when N > 128). ``#`` = used sideband,
    ``=`` = unused first-order sideband, digits = harmonic order, ``0`` = unmodulated copy, ``C`` = clutter.
    Followed by the list of bands and the tightest clearance of each used sideband.
    """
    p = plan_.params
    fs = p.fs_hz
    n_cols = width if width is not None else min(p.samples_per_chirp, 128)
    col_hz = fs / n_cols
    model = plan_.model()
    comps = plan_.components()
    labels = [f"{lab} {f / 1e3:7.3f} kHz" for lab, f in plan_.channels()]
    lw = max([len(s) for s in labels] + [len("DC/clutter")]) + 2

    def row_for(bands):
        cells = [" "] * n_cols
        for lo, hi, sym in bands:
            for a, b in _spans(lo, hi, fs):
                c0 = int(math.floor((a + fs / 2) / col_hz))
                c1 = int(math.floor((b + fs / 2) / col_hz))
                for c in range(max(c0, 0), min(c1, n_cols - 1) + 1):
                    if cells[c] == " " or _priority(sym) > _priority(cells[c]):
                        cells[c] = sym
        return "".join("." if ch == " " else ch for ch in cells)

    beta = p.beat_hz_per_m
    cl = sorted([0.0, plan_.iq_sign * beta * plan_.clutter_range_m])
    lines = [f"complex IF band {-fs / 2e3:+.1f}…{fs / 2e3:+.1f} kHz, {n_cols} columns of {col_hz / 1e3:.2f} kHz "
             f"(1 bin = {p.bin_hz / 1e3:.2f} kHz = {p.range_per_bin_m:.2f} m); anchors at "
             f"{plan_.min_range_m:g}–{plan_.max_range_m:g} m, guard {plan_.guard_bins:g} bin(s), "
             f"harmonics to {plan_.max_harmonic}, grid {plan_.grid_hz:g} Hz ({plan_.grid_name})"]
    zero_col = int(math.floor((fs / 2) / col_hz))
    axis = [" "] * n_cols
    axis[0], axis[-1], axis[min(zero_col, n_cols - 1)] = "|", "|", "0"
    head_l, head_r = f"{-fs / 2e3:.1f}", f"+{fs / 2e3:.1f}"
    scale = head_l + " " * max(1, n_cols - len(head_l) - len(head_r)) + head_r
    lines.append(" " * lw + scale)
    lines.append(" " * lw + "".join(axis))
    lines.append("DC/clutter".ljust(lw) + row_for([(cl[0], cl[1], _SYMBOL_CLUTTER)]))
    for (lab, _), text in zip(plan_.channels(), labels):
        bands = [(c.low_hz, c.high_hz, _symbol(c)) for c in comps if c.channel == lab]
        lines.append(text.ljust(lw) + row_for(bands))
    lines.append("legend: # used sideband, = unused sideband, 3/5/7… harmonic order, 0 unmodulated copy, "
                 "C DC/clutter")
    lines.append("bands:")
    for c in comps:
        role = "used" if c.used else ""
        lines.append(f"  {c.describe():<52} {c.low_hz / 1e3:+8.1f} … {c.high_hz / 1e3:+8.1f} kHz "
                     f"{c.level_db:+6.1f} dB {role}".rstrip())
    lines.append("tightest clearance of each used sideband:")
    by_sb = {}
    for c in _clearances(plan_.channels(), model):
        key = (c.sideband.channel, c.sideband.n)
        if key not in by_sb or c.gap_bins < by_sb[key].gap_bins:
            by_sb[key] = c
    for c in by_sb.values():
        lines.append(f"  {c.sideband.describe():<40} {c.gap_bins:5.2f} bins from {c.obstacle}")
    return "\n".join(lines)
