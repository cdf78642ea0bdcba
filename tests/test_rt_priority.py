"""The live loop's real-time priority (PipelineConfig.rt_priority): asked for the pipeline thread and its input
threads while streaming, restored after, refused gracefully where the OS says no."""
from __future__ import annotations

import logging
import os
import threading

import pytest

from mifly.field.pipeline import LivePipeline, PipelineConfig

linux_sched = pytest.mark.skipif(not hasattr(os, "sched_setscheduler"), reason="no sched_setscheduler here")


class _Feeder:
    """A stand-in for a radar driver or the link: a live thread with a known OS id."""

    def __init__(self):
        self.go = threading.Event()
        self.ready = threading.Event()
        self.t = threading.Thread(target=self._run, daemon=True)
        self.t.start()
        assert self.ready.wait(5.0)

    def _run(self):
        self.ready.set()
        self.go.wait(10.0)

    @property
    def stream_native_id(self):
        return self.t.native_id

    def close(self):
        self.go.set()
        self.t.join(5.0)


class _Loc:
    class config:
        max_pair_dt_s = 0.05


@pytest.mark.parametrize("bad", [-1, 100, 1.5, True, "10"])
def test_rt_priority_is_checked(bad):
    with pytest.raises(ValueError, match="rt_priority"):
        PipelineConfig(rt_priority=bad)


def test_no_priority_asked_changes_nothing():
    p = LivePipeline({"H": object(), "V": object()}, _Loc())
    assert p._enter_rt_priority() is None and p.rt_priority_granted == 0 and p.events == []


@linux_sched
def test_refused_priority_is_said_once_and_the_loop_runs_on(monkeypatch, caplog):
    def refuse(*_a):
        raise PermissionError(1, "Operation not permitted")

    monkeypatch.setattr(os, "sched_setscheduler", refuse)
    p = LivePipeline({"H": object(), "V": object()}, _Loc(), config=PipelineConfig(rt_priority=10))
    with caplog.at_level(logging.WARNING, logger="mifly.field.pipeline"):
        assert p._enter_rt_priority() is None
    assert p.rt_priority_granted == 0
    assert [e["kind"] for e in p.events] == ["priority"] and "refused" in p.events[0]["detail"]
    assert "real-time priority 10 refused" in caplog.text


@linux_sched
def test_granted_priority_covers_the_input_threads_and_is_restored():
    """Where the OS grants it (root or CAP_SYS_NICE): the calling thread at the priority, each input thread one
    below, all back to their own policy after."""
    feeders = {"H": _Feeder(), "V": _Feeder()}
    p = LivePipeline(feeders, _Loc(), config=PipelineConfig(rt_priority=10))
    before = os.sched_getscheduler(0)
    done = {}

    def body():  # a thread of its own, so the test runner's thread never changes policy
        restore = p._enter_rt_priority()
        done["granted"] = p.rt_priority_granted
        if restore is not None:
            done["self"] = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
            done["feeders"] = [(os.sched_getscheduler(f.t.native_id), os.sched_getparam(f.t.native_id).sched_priority)
                               for f in feeders.values()]
        p._leave_rt_priority(restore)
        done["after"] = [os.sched_getscheduler(0)] + [os.sched_getscheduler(f.t.native_id) for f in feeders.values()]

    t = threading.Thread(target=body)
    t.start()
    t.join(10.0)
    try:
        if not done.get("granted"):
            assert "refused" in p.events[0]["detail"]
            pytest.skip("real-time priority not permitted for this user")
        assert done["self"] == (os.SCHED_FIFO, 10)
        assert done["feeders"] == [(os.SCHED_FIFO, 9), (os.SCHED_FIFO, 9)]
        assert done["after"] == [before] * 3
        assert "2 input thread(s) at 9" in p.events[0]["detail"]
    finally:
        for f in feeders.values():
            f.close()
