"""The flight controller's attitude for the localizer (functional core of ``mifly run``; clocks injected).

:class:`AttitudeHistory` holds the attitude referred to the anchor frame on the host clock (host monotonic s) as a
rolling, thread-safe buffer of ``(t_s, roll/pitch/yaw rad (3,), seq)``; :meth:`AttitudeHistory.window` gives the
:class:`AttitudeWindow` (an ``ImuLog`` and its seq range) for one fix, or the NoFix saying why there is none (a
gap, nothing yet, nothing at all). :func:`attitude_sample` turns ``R_df^a`` into the stored (3,) sample.
"""
from __future__ import annotations

import collections
import itertools
import math
import threading
from dataclasses import dataclass
from typing import Callable

import numpy as np

from mifly.core.fix import NoFix
from mifly.core.frames import matrix_to_euler
from mifly.core.imu import ImuLog

__all__ = ["attitude_sample", "AttitudeWindow", "AttitudeHistory"]


def attitude_sample(R_df_a: np.ndarray) -> np.ndarray:
    """Roll, pitch, yaw (3,) of ``R_df^a`` as the ImuLog holds them (hw_docs/frames.md §4)."""
    r, p, y = matrix_to_euler(np.asarray(R_df_a, dtype=float))
    return np.array([float(r), float(p), float(y)])


@dataclass(frozen=True, eq=False)
class AttitudeWindow:
    """The attitude given to the localizer for one fix: ``imu`` and the seq range ``first``…``last`` it holds."""

    imu: ImuLog
    first: int
    last: int


class AttitudeHistory:
    """Rolling attitude samples ``(t_s host clock, rpy_rad (3,), seq)``; thread-safe (the MAVLink thread adds,
    the pipeline thread reads). Samples with a time not after the newest are refused (returns False).

    Args:
        keep_s: samples older than the newest by more than this are forgotten.
        max_gap_s: consecutive samples further apart are a gap.
        history_s: how far before the fix time a window reaches, and (unless ``future_s``) how far after it.
        future_s: how far after the fix time a window reaches (None: ``history_s``). The localizer reads the
            attitude within its rate window and the pair's frame times of the fix time; a window that ran on to
            the newest sample would cost time in proportion to the history held (a whole flight, offline).
    """

    def __init__(self, *, keep_s: float = 2.0, max_gap_s: float = 0.1, history_s: float = 0.15,
                 future_s: float | None = None):
        self.keep_s, self.max_gap_s, self.history_s = float(keep_s), float(max_gap_s), float(history_s)
        self.future_s = self.history_s if future_s is None else float(future_s)
        self._t_array: np.ndarray | None = None  # the times as an array, until the next add (offline: built once)
        self._t: collections.deque = collections.deque()
        self._rpy: collections.deque = collections.deque()
        self._seq: collections.deque = collections.deque()
        self._cond = threading.Condition()
        self.refused = 0

    def add(self, t_s: float, rpy_rad, seq: int) -> bool:
        t_s = float(t_s)
        with self._cond:
            if not math.isfinite(t_s) or (self._t and t_s <= self._t[-1]):
                self.refused += 1
                return False
            self._t.append(t_s)
            self._t_array = None
            self._rpy.append(np.asarray(rpy_rad, dtype=float).copy())
            self._seq.append(int(seq))
            while self._t and self._t[0] < t_s - self.keep_s:
                self._t.popleft(), self._rpy.popleft(), self._seq.popleft()
            self._cond.notify_all()
        return True

    def clear(self) -> None:
        with self._cond:
            self._t.clear(), self._rpy.clear(), self._seq.clear()
            self._t_array = None

    @property
    def latest_s(self) -> float | None:
        with self._cond:
            return self._t[-1] if self._t else None

    def wait_past(self, t_s: float, deadline_s: float, clock: Callable[[], float]) -> bool:
        """Block until a sample later than ``t_s`` is held or ``clock()`` reaches ``deadline_s``."""
        with self._cond:
            while not (self._t and self._t[-1] >= t_s):
                left = deadline_s - clock()
                if left <= 0:
                    return False
                self._cond.wait(min(left, 0.05))
            return True

    def window(self, t_query_s: float) -> AttitudeWindow | NoFix:
        """The samples of the gap-free run bracketing ``t_query_s`` from ``t_query_s − history_s`` to
        ``t_query_s + future_s`` (with the samples just outside, so both ends are bracketed), or a NoFix saying why
        not (no attitude, not yet, a gap, too old)."""
        with self._cond:
            if self._t_array is None:
                self._t_array = np.fromiter(self._t, float, len(self._t))
            t = self._t_array
            if t.size == 0:
                return NoFix(t_query_s, "attitude: no attitude from the flight controller", None)
            j = int(np.searchsorted(t, t_query_s, side="left"))  # first sample ≥ t_query
            if j >= t.size:
                return NoFix(t_query_s, f"attitude: none yet after the fix time (newest {t_query_s - t[-1]:.3f} s "
                                        f"before it)", None)
            if j == 0 and t[0] > t_query_s:
                return NoFix(t_query_s, "attitude: none before the fix time (attitude gap)", None)
            lo = j - 1 if t[j] > t_query_s else j
            if t[j] - t[lo] > self.max_gap_s:
                return NoFix(t_query_s, f"attitude gap: {t[j] - t[lo]:.3f} s without a sample at the fix time",
                             None)
            start = lo
            while start > 0 and t[start] > t_query_s - self.history_s and t[start] - t[start - 1] <= self.max_gap_s:
                start -= 1
            end = j
            while end + 1 < t.size and t[end] < t_query_s + self.future_s and t[end + 1] - t[end] <= self.max_gap_s:
                end += 1
            if end == start:  # one sample exactly at the query: widen to a neighbour (ImuLog needs two)
                if end + 1 < t.size and t[end + 1] - t[end] <= self.max_gap_s:
                    end += 1
                elif start > 0 and t[start] - t[start - 1] <= self.max_gap_s:
                    start -= 1
                else:
                    return NoFix(t_query_s, "attitude gap: an isolated sample at the fix time", None)
            rpy = np.stack(list(itertools.islice(self._rpy, start, end + 1)))  # (deque indexing is O(n) each)
            seq0, seq1 = self._seq[start], self._seq[end]
        return AttitudeWindow(ImuLog(t[start:end + 1].copy(), rpy), seq0, seq1)
