"""mifly.field.quiet_heap: start-up objects frozen while the loop streams, the collector's pauses counted."""
import gc

from mifly.field.pipeline import RunSummary
from mifly.field.quiet_heap import OLDEST_THRESHOLD_WHILE_STREAMING, QuietHeap


class _Cycle:
    def __init__(self):
        self.me = self


def test_enter_freezes_what_is_alive_and_exit_unfreezes_it():
    assert gc.get_freeze_count() == 0
    before = gc.get_threshold()
    heap = QuietHeap().enter()
    try:
        assert gc.get_freeze_count() > 0  # the start-up state is out of the collector's scans
        assert gc.get_threshold() == (before[0], before[1], OLDEST_THRESHOLD_WHILE_STREAMING)  # no full collection
        assert heap.freeze_s > 0.0
        assert heap.enter() is heap and gc.callbacks.count(heap._callback) == 1  # idempotent
    finally:
        heap.exit()
    assert gc.get_freeze_count() == 0 and heap._callback not in gc.callbacks
    assert gc.get_threshold() == before
    heap.exit()  # a second exit is harmless
    assert gc.get_threshold() == before


def test_collections_while_streaming_are_counted_with_the_longest_pause():
    heap = QuietHeap().enter()
    try:
        junk = [_Cycle() for _ in range(2000)]
        del junk
        gc.collect(0)
        gc.collect(2)
    finally:
        heap.exit()
    st = heap.stats()
    assert st["collections"][0] >= 1 and st["collections"][2] >= 1
    assert st["longest_pause_ms"] > 0.0 and set(st) == {"collections", "longest_pause_ms", "freeze_ms"}
    gc.collect(0)  # after exit nothing is counted any more
    assert heap.stats() == st


def test_cycles_made_while_frozen_are_still_collected():
    heap = QuietHeap().enter()
    try:
        gc.collect()
        for _ in range(100):
            _Cycle()
        assert gc.collect() >= 100  # the loop's own garbage is collected as before
    finally:
        heap.exit()


def test_the_summary_carries_the_collector_stats_only_when_measured():
    base = dict(seconds=1.0, pairs=0, fixes=0, sent=0, nofix={}, resets=0, stale_sent=0, latency_s=[], record=None)
    assert "gc" not in RunSummary(**base).to_json()
    st = {"collections": [3, 0, 0], "longest_pause_ms": 0.2, "freeze_ms": 90.0}
    assert RunSummary(**base, gc=st).to_json()["gc"] == st
