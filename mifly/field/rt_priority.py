"""The live loop's real-time priority (``PipelineConfig.rt_priority``): the pipeline thread to Linux's SCHED_FIFO
while it streams, the threads that feed it (each radar's reader, the MAVLink receiver) one priority below, and all
of them back to their own policy after. A refusal (no permission, not Linux) is said once; the loop then runs on
at the normal priority.
"""
from __future__ import annotations

__all__ = ["enter_rt_priority", "leave_rt_priority"]


def enter_rt_priority(prio: int, radars: dict, link, log, event) -> tuple[list | None, int]:
    """The calling thread to SCHED_FIFO at ``prio`` (0: nothing), the input threads — each of ``radars``'
    ``stream_native_id``, ``link._worker.native_id`` — at ``max(1, prio − 1)``. Returns (what to restore, or None;
    the priority granted, 0 if none). A refusal is logged (``log``) and said as a "priority" event (``event(kind,
    detail)``), as is a grant."""
    if not prio:
        return None, 0
    import os

    try:
        old = (os.sched_getscheduler(0), os.sched_getparam(0))
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(prio))
    except (AttributeError, OSError) as exc:
        log.warning("real-time priority %d refused (%s): the loop runs at the normal priority", prio,
                    getattr(exc, "strerror", None) or exc)
        event("priority", f"real-time priority {prio} refused: normal priority")
        return None, 0
    # The threads that feed the loop (each radar's reader, the MAVLink receiver) one below it: they hold the
    # interpreter lock the loop needs in short bursts, and a normal process must not preempt them mid-burst.
    feeders, failed = [], []
    ids = [getattr(d, "stream_native_id", None) for d in radars.values()]
    ids.append(getattr(getattr(link, "_worker", None), "native_id", None))
    for tid in ids:
        if not isinstance(tid, int):
            continue
        try:
            was = (os.sched_getscheduler(tid), os.sched_getparam(tid))
            os.sched_setscheduler(tid, os.SCHED_FIFO, os.sched_param(max(1, prio - 1)))
            feeders.append((tid, was))
        except OSError as exc:  # ended meanwhile, or refused: it runs on at its own priority, said below
            failed.append(f"thread {tid}: {getattr(exc, 'strerror', None) or exc}")
    event("priority", f"pipeline thread at real-time FIFO priority {prio}, {len(feeders)} input "
                      f"thread(s) at {max(1, prio - 1)}"
                      + (f" ({len(failed)} not raised: {'; '.join(failed)})" if failed else ""))
    return [(0, old)] + feeders, prio


def leave_rt_priority(restore, log) -> None:
    """Each thread of ``restore`` (from :func:`enter_rt_priority`) back to its own scheduling policy."""
    if restore is None:
        return
    import os

    for tid, (policy, param) in restore:
        try:
            os.sched_setscheduler(tid, policy, param)
        except ProcessLookupError:
            continue  # an input thread that ended meanwhile: nothing left to restore
        except OSError as exc:
            log.warning("could not restore thread %d's scheduling policy: %s", tid, exc)
