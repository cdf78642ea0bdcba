"""Pairing of the H and V radar streams (the functional core of ``mifly run``; pure, no clock of its own).

:class:`PairingCore` pairs the two radars' frames online in arrival order, each frame at most once, as mutual
nearest neighbours by stamp (host monotonic s); it emits :class:`Pair` (two frames to localize together) and
:class:`Unpaired` (a frame that found no partner, with the NoFix reason). Replaying a recording in file order pairs
exactly as live.
"""
from __future__ import annotations

import collections
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from mifly.core.frames import RADAR_NAMES

__all__ = ["Pair", "Unpaired", "PairingCore"]


@dataclass(frozen=True)
class Pair:
    """Two frames to localize together. ``h``/``v``: whatever was pushed (e.g. StreamedFrame); ``t_ready_s``:
    arrival of the later one; ``seq``: 0, 1, 2… in pairing order."""

    seq: int
    h: Any
    v: Any
    t_h_s: float
    t_v_s: float
    index_h: int
    index_v: int
    t_ready_s: float


@dataclass(frozen=True)
class Unpaired:
    """A frame that found no partner: ``radar`` is the one whose frame is missing; ``reason`` the NoFix text."""

    item: Any
    radar_missing: str
    t_s: float
    index: int
    reason: str


class PairingCore:
    """Pairs the H and V streams online: each frame with the other radar's frame closest in time (mutual nearest
    neighbours by stamp), each frame at most once, decided as soon as later frames cannot change the choice.

    ``push(radar, item, t_s, arrival_s, session)`` with each radar's frames in arrival order (the two streams may
    interleave arbitrarily, e.g. bunched after a host stall) returns what became decided: :class:`Pair` objects and
    :class:`Unpaired` frames (no partner within ``max_pair_dt_s``, or the partner went to a closer frame). A pair
    whose next same-radar frame could still be closer waits for it, unless that frame — predicted from the radar's
    last frame interval — would be farther. A new ``session`` (driver reconnect) drops that radar's pending frames.
    A frame waits for the other radar while its own radar's newest frame is at most ``hold_s`` later (one stream
    may stall while the other flows, as when a host stall bunches one board's frames). Deterministic in its inputs:
    replaying a recording in file order pairs exactly as live.
    """

    def __init__(self, max_pair_dt_s: float = 0.05, hold_s: float = 0.35):
        if not (isinstance(max_pair_dt_s, (int, float)) and math.isfinite(max_pair_dt_s) and max_pair_dt_s > 0):
            raise ValueError(f"max_pair_dt_s must be a positive number, got {max_pair_dt_s!r}")
        self.max_pair_dt_s = float(max_pair_dt_s)
        self.hold_s = max(float(hold_s), self.max_pair_dt_s)
        self._pending: dict[str, collections.deque] = {n: collections.deque() for n in RADAR_NAMES}
        self._session: dict[str, int | None] = {n: None for n in RADAR_NAMES}
        self._last_t: dict[str, float | None] = {n: None for n in RADAR_NAMES}
        self._period: dict[str, float | None] = {n: None for n in RADAR_NAMES}
        self._index = {n: 0 for n in RADAR_NAMES}
        self.pairs = 0

    def push(self, radar: str, item, t_s: float, arrival_s: float, session: int = 0) -> list:
        if radar not in RADAR_NAMES:
            raise ValueError(f"radar must be one of {RADAR_NAMES}, got {radar!r}")
        if not (isinstance(t_s, (int, float, np.floating)) and math.isfinite(t_s)):
            raise ValueError(f"t_s must be a finite number, got {t_s!r}")
        other = "V" if radar == "H" else "H"
        t_s = float(t_s)
        out = []
        index = self._index[radar]
        self._index[radar] += 1
        if self._session[radar] is not None and session != self._session[radar]:
            while self._pending[radar]:
                old = self._pending[radar].popleft()
                out.append(Unpaired(old[0], other, old[1], old[3], f"{radar}: radar reconnected before a {other} "
                                                                     "frame was paired with this one"))
            self._last_t[radar] = self._period[radar] = None
        self._session[radar] = session
        last = self._last_t[radar]
        if last is not None and not t_s > last:
            out.append(Unpaired(item, other, t_s, index, f"{radar}: frame stamp not after the previous one"))
            return out
        if last is not None and t_s - last < 1.0:
            self._period[radar] = t_s - last
        self._last_t[radar] = t_s
        self._pending[radar].append((item, t_s, float(arrival_s), index))
        self._decide(out)
        return out

    def _decide(self, out: list) -> None:
        dt_max = self.max_pair_dt_s
        P = self._pending
        while P["H"] or P["V"]:
            heads = [n for n in RADAR_NAMES if P[n]]
            a = min(heads, key=lambda n: P[n][0][1])
            b = "V" if a == "H" else "H"
            A = P[a][0]
            if not P[b]:
                if self._last_t[a] - A[1] > self.hold_s:  # the other radar is silent (or stalled too long)
                    P[a].popleft()
                    out.append(Unpaired(A[0], b, A[1], A[3], f"{b}: no {b} frame within {dt_max:g} s of the "
                                                             f"{a} frame"))
                    continue
                return
            B = P[b][0]
            gap = B[1] - A[1]
            if gap > dt_max:
                P[a].popleft()
                out.append(Unpaired(A[0], b, A[1], A[3], f"{b}: no {b} frame within {dt_max:g} s of the {a} frame"))
                continue
            if len(P[a]) > 1:
                closer = abs(P[a][1][1] - B[1]) < gap
            elif self._period[a] is not None and A[1] + self._period[a] - B[1] >= gap:
                closer = False  # the next frame of radar a will come too late to be closer
            else:
                return  # the next frame of radar a may still be closer to B: wait for it
            if closer:
                P[a].popleft()
                out.append(Unpaired(A[0], b, A[1], A[3], f"{b}: the nearest {b} frame paired with a closer "
                                                         f"{a} frame"))
                continue
            P[a].popleft()
            P[b].popleft()
            h, v = (A, B) if a == "H" else (B, A)
            out.append(Pair(self.pairs, h[0], v[0], h[1], v[1], h[3], v[3], max(h[2], v[2])))
            self.pairs += 1
