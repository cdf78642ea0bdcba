"""Thread lifecycle for the field shell's background loops.

* :class:`Worker` — one named daemon thread running a loop until its stop event is set: ``start`` (once),
  ``stop`` (set the event, join with a timeout), ``stopped`` / ``wait_stop`` for the loop itself, and the
  exception that ended the loop, if any (``error``). The MAVLink link's receive thread and the emulated flight
  controller's loop are Workers.
* :func:`call_with_timeout` — a few blocking calls (closing boards, stopping streams) each in its own daemon
  thread, waited for at most a given time in all.
"""
from __future__ import annotations

import logging
import threading
import time
from typing import Callable

__all__ = ["Worker", "call_with_timeout"]


class Worker:
    """A named daemon thread running ``loop()``; the loop checks :attr:`stopped` (or sleeps in :meth:`wait_stop`)
    and returns once :meth:`stop` was called. An exception ending the loop is kept in :attr:`error` and re-raised
    in the thread (so ``threading.excepthook`` reports it as before)."""

    def __init__(self, loop: Callable[[], None], name: str):
        self.name = name
        self._loop = loop
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.error: BaseException | None = None

    @property
    def started(self) -> bool:
        return self._thread is not None

    @property
    def native_id(self) -> int | None:
        """The OS thread id of the running loop (None before it started or after it ended)."""
        t = self._thread
        return t.native_id if t is not None and t.is_alive() else None

    @property
    def stopped(self) -> bool:
        """Whether :meth:`stop` has been called."""
        return self._stop.is_set()

    def wait_stop(self, timeout_s: float) -> bool:
        """Sleep until :meth:`stop` is called or ``timeout_s`` passed; returns :attr:`stopped`."""
        return self._stop.wait(timeout_s)

    def start(self) -> bool:
        """Start the thread; False (and nothing done) when it was started before."""
        if self._thread is not None:
            return False
        self._thread = threading.Thread(target=self._run, name=self.name, daemon=True)
        self._thread.start()
        return True

    def stop(self, timeout_s: float) -> None:
        """Ask the loop to end and wait at most ``timeout_s`` for the thread."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)

    def _run(self) -> None:
        try:
            self._loop()
        except BaseException as exc:
            self.error = exc
            raise


def call_with_timeout(calls, timeout_s: float, logger: logging.Logger, what: str) -> None:
    """Run each of ``calls`` in its own daemon thread and wait at most ``timeout_s`` for all of them: a driver
    still waiting for a pulled cable to come back must not hold up the end of a run."""
    threads = [threading.Thread(target=c, daemon=True, name=f"mifly-{what.replace(' ', '-')}") for c in calls]
    for t in threads:
        t.start()
    deadline = time.monotonic() + timeout_s
    for t in threads:
        t.join(max(0.0, deadline - time.monotonic()))
        if t.is_alive():
            logger.warning("could not %s within %.1f s (a board still being reconnected?); leaving it", what,
                           timeout_s)
