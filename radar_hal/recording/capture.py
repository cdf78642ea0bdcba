"""``record``: stream live Position2Go drivers into a :class:`RecordingWriter` (what ``mifly radar capture`` runs).

Each driver reads in its own thread and only queues frames; the caller's thread writes them, so a slow disk never
delays fetching a frame from a board. A failed write is a :class:`RecordingWriteError`, not a device problem.
"""
from __future__ import annotations

import math
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable

from radar_hal.recording.writer import RecordingWriteError, RecordingWriter


@dataclass
class CaptureResult:
    """Outcome of :func:`record`: frames written per radar, the drivers' final stats, elapsed time."""

    frames: dict[str, int]
    stats: dict[str, Any]
    seconds: float
    interrupted: bool = False


def _write(writer: RecordingWriter, name: str, sf) -> None:
    try:
        writer.write_frame(name, sf.payload, sf.arrival_s, sf.frame.frame_number, getattr(sf, "timing", None))
    except OSError as exc:
        writer.failed = True
        raise RecordingWriteError(writer.path, exc, sum(writer.frames_written.values())) from None


def record(writer: RecordingWriter, radars: dict[str, Any], *, seconds: float,
           frame_interval_s: float | dict[str, float | None] | None = None,
           stop: threading.Event | None = None, on_progress: Callable[[dict[str, int], dict[str, Any]], None] | None
           = None, progress_period_s: float = 0.2, clock: Callable[[], float] = time.monotonic) -> CaptureResult:
    """Stream every driver in ``radars`` (name → ``radar_hal.driver.Position2Go``) into ``writer`` for ``seconds``.

    Each driver reads in its own thread (``driver.start``) and only queues frames; this thread writes them, so a
    slow disk (an fsync) never delays fetching a frame from a board. Stops at the deadline, when ``stop`` is set,
    or when a driver's stream fails (its exception is re-raised after every queued frame was written).
    ``on_progress(frames_per_radar, stats_per_radar)`` is called at most every ``progress_period_s``.
    """
    import queue

    if not (isinstance(seconds, (int, float)) and math.isfinite(seconds) and seconds > 0):
        raise ValueError(f"seconds must be a positive number, got {seconds!r}")
    if not radars:
        raise ValueError("radars must name at least one driver")
    intervals = frame_interval_s if isinstance(frame_interval_s, dict) else {n: frame_interval_s for n in radars}
    frames = {name: 0 for name in radars}
    q: queue.SimpleQueue = queue.SimpleQueue()
    stop = stop or threading.Event()
    started = []
    error: BaseException | None = None
    t0 = clock()
    last_progress = -math.inf
    try:
        for name, drv in radars.items():
            drv.start(lambda sf, name=name: q.put((name, sf)), frame_interval_s=intervals.get(name))
            started.append(drv)
        deadline = t0 + seconds
        while True:
            now = clock()
            if now >= deadline or stop.is_set():
                break
            failed = next((d for d in started if d.stream_error is not None), None)
            if failed is not None:
                error = failed.stream_error
                break
            try:
                name, sf = q.get(timeout=min(0.05, max(0.0, deadline - now)))
            except queue.Empty:
                pass
            else:
                _write(writer, name, sf)
                frames[name] += 1
            if on_progress is not None and clock() - last_progress >= progress_period_s:
                last_progress = clock()
                on_progress(dict(frames), {n: d.stats for n, d in radars.items()})
    finally:
        for drv in started:
            drv.stop()
        elapsed = clock() - t0
        while not writer.failed:  # frames that arrived before the drivers stopped
            try:
                name, sf = q.get_nowait()
            except queue.Empty:
                break
            _write(writer, name, sf)
            frames[name] += 1
    if error is None:
        error = next((d.stream_error for d in started if d.stream_error is not None), None)
    if error is not None:
        raise error
    stats = {n: d.stats for n, d in radars.items()}
    return CaptureResult(frames=frames, stats=stats, seconds=elapsed, interrupted=stop.is_set())
