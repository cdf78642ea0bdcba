"""Python's cyclic garbage collector kept out of the live loop's way while it streams.

Why: the collector's oldest generation is scanned when enough objects have survived into it, and a scan visits
every tracked object of the process — the modules of numpy, scipy, numba and the toolkit, the compiled kernels'
dispatchers, the simulator's flight in a rehearsal. Measured in ``mifly rehearse --seconds 20`` (25 ms frames, the
collector's callbacks timing each collection while streaming): a full collection of 80 and of 191 ms in two of
seven runs (whether one falls into the stream depends on the collector's counters at start-up), a pause of the whole
process — the pipeline thread, the radar readers, the MAVLink receiver — that delays a
handful of pairs by up to its length and sets the run's latency p99. Everything alive when streaming starts is
start-up state that lives to the end, so :class:`QuietHeap` collects once before the first frame and freezes
those objects (:func:`gc.freeze`: the collector ignores them from then on); the collections while streaming visit
only what the loop itself created since. Those can still add up: a 90-s `mifly sitl` flight with its recording took
one full collection of 50 ms after the freeze (the recording's index and the run's records are many small objects).
So while streaming the oldest generation is not collected at all (its threshold raised): the young generations
still are (well under a millisecond to a few milliseconds), which is where the loop's short-lived garbage goes;
anything cyclic that reaches the oldest generation waits for the end of the run. On exit the objects are unfrozen
and the thresholds restored (a process that goes on — a test session, a second run — collects them as before).

The pauses the collector still takes while streaming are counted and the longest is kept (:meth:`QuietHeap.stats`).
"""
from __future__ import annotations

import gc
import time

__all__ = ["QuietHeap", "OLDEST_THRESHOLD_WHILE_STREAMING"]

#: The oldest generation's collection threshold while streaming (young-generation collections between two of its
#: collections): far more than a flight has — at the default 10, one full collection every ~100 young ones.
OLDEST_THRESHOLD_WHILE_STREAMING = 1_000_000_000


class QuietHeap:
    """``enter()`` before streaming (one full collection, :func:`gc.freeze`, the oldest generation's threshold
    raised), ``exit()`` after (thresholds restored, unfreeze); between them every collection's generation and
    duration is recorded (``gc.callbacks``)."""

    def __init__(self, clock=time.perf_counter):
        self._clock = clock
        self._t_start: float | None = None
        self.collections = [0, 0, 0]  # per generation, while streaming
        self.longest_pause_s = 0.0
        self.freeze_s = 0.0  # the collection before streaming took this long
        self._active = False
        self._thresholds: tuple | None = None

    def _callback(self, phase: str, info: dict) -> None:
        if phase == "start":
            self._t_start = self._clock()
            return
        if self._t_start is None:
            return
        pause = self._clock() - self._t_start
        self._t_start = None
        gen = int(info.get("generation", 0))
        if 0 <= gen < 3:
            self.collections[gen] += 1
        self.longest_pause_s = max(self.longest_pause_s, pause)

    def enter(self) -> "QuietHeap":
        """Collect everything collectable now, freeze what is left, start counting. Idempotent."""
        if self._active:
            return self
        t0 = self._clock()
        gc.collect()
        gc.freeze()
        self.freeze_s = self._clock() - t0
        self._thresholds = gc.get_threshold()
        gc.set_threshold(self._thresholds[0], self._thresholds[1], OLDEST_THRESHOLD_WHILE_STREAMING)
        gc.callbacks.append(self._callback)
        self._active = True
        return self

    def exit(self) -> None:
        """Stop counting and unfreeze. Safe to call without :meth:`enter` and more than once."""
        if not self._active:
            return
        self._active = False
        try:
            gc.callbacks.remove(self._callback)
        except ValueError:  # removed by someone else: nothing left to undo
            pass
        if self._thresholds is not None:
            gc.set_threshold(*self._thresholds)
            self._thresholds = None
        gc.unfreeze()

    def stats(self) -> dict:
        """``{"collections": [gen0, gen1, gen2], "longest_pause_ms", "freeze_ms"}`` while streaming."""
        return {"collections": list(self.collections), "longest_pause_ms": round(self.longest_pause_s * 1e3, 3),
                "freeze_ms": round(self.freeze_s * 1e3, 3)}
