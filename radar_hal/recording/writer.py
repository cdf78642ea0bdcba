"""``RecordingWriter``: a radar recording (format version 1) of one or more radars' raw frame payloads.

Each frame is a ``mifly.radar.Frame`` JSON message holding the frame message payload exactly as the device sent
it (base64), its host arrival time (monotonic s) and its stamp's other inputs (``timing``), written through the
shared container of :mod:`radar_hal.recording.mcap_io` (one CRC-checked chunk per message, flushed to the OS).
"""
from __future__ import annotations

import base64
import math
import os
import re
import time
from typing import Callable

from radar_hal.recording.mcap_io import ChunkedMcapWriter, json_bytes
from radar_hal.recording.schemas import (CONFIG_SCHEMA, END_SCHEMA, END_TOPIC, FORMAT_NAME, FORMAT_VERSION,
                                         FRAME_SCHEMA, INFO_SCHEMA, INFO_TOPIC, PROFILE, config_topic, frame_topic)
from radar_hal.timebase import FrameTiming

_NAME_RE = re.compile(r"^[A-Za-z0-9_-]{1,32}$")


class RecordingWriteError(Exception):
    """Writing a recording failed (disk full, file removed…): not a device problem. ``frames`` were written."""

    def __init__(self, path: str, exc: OSError, frames: int):
        self.path, self.frames = path, frames
        self.reason = exc.strerror or str(exc)
        super().__init__(f"cannot write {path}: {self.reason}")

def check_writer_args(radars, fsync_interval_s) -> None:
    """Validate a recording writer's ``radars`` (name → configuration dict) and ``fsync_interval_s``."""
    if not isinstance(radars, dict) or not radars:
        raise ValueError("radars must be a non-empty dict of radar name → configuration")
    for name, cfg in radars.items():
        if not isinstance(name, str) or not _NAME_RE.match(name):
            raise ValueError(f"radars: name {name!r} must be 1–32 characters of A–Z, a–z, 0–9, _ or -")
        if not isinstance(cfg, dict):
            raise ValueError(f"radars[{name!r}] must be a dict, got {type(cfg).__name__}")
    if fsync_interval_s is not None and not (isinstance(fsync_interval_s, (int, float))
                                             and math.isfinite(fsync_interval_s) and fsync_interval_s >= 0):
        raise ValueError(f"fsync_interval_s must be >= 0 or None, got {fsync_interval_s!r}")


def opening_messages(radars: dict[str, dict], metadata: dict | None, version: int,
                     wall_clock_ns: Callable[[], int], monotonic_s: Callable[[], float]
                     ) -> tuple[int, float, bytes, dict[str, bytes]]:
    """What a recording starts with: the clock origins read at open (UTC ns, monotonic s), the info message and
    each radar's config message as JSON bytes (ValueError if a configuration or ``metadata`` is not plain JSON)."""
    config_blobs = {name: json_bytes({"radar": name, "config": cfg}, f"radars[{name!r}]")
                    for name, cfg in radars.items()}
    wall0_ns = int(wall_clock_ns())
    mono0_s = float(monotonic_s())
    info = {"format": FORMAT_NAME, "version": version, "radars": list(radars),
            "wall_time_ns_at_start": wall0_ns, "monotonic_s_at_start": mono0_s, "metadata": metadata or {}}
    return wall0_ns, mono0_s, json_bytes(info, "metadata"), config_blobs


class RecordingWriter:
    """Append-only recording of one or more radars' raw frames.

    Args:
        path: file to create (an existing file is replaced).
        radars: radar name (``[A-Za-z0-9_-]``, e.g. ``"H"``) → its configuration as read from the device (plain JSON:
            firmware info, device info, frame format, FMCW, ADC, chirp duration, min frame interval, …).
        metadata: free-form JSON stored in the info message (e.g. host, command line).
        fsync_interval_s: fsync the file at most this often (0 = after every frame, ``None`` = never); the data is
            handed to the OS after every message regardless, so a killed process loses nothing.
        wall_clock_ns, monotonic_s: clocks used to map arrival times to MCAP log times (UTC ns).

    Thread-safe: ``write_frame`` may be called from several streaming threads.
    """

    def __init__(self, path: str | os.PathLike, *, radars: dict[str, dict], metadata: dict | None = None,
                 fsync_interval_s: float | None = 1.0, wall_clock_ns: Callable[[], int] = time.time_ns,
                 monotonic_s: Callable[[], float] = time.monotonic):
        check_writer_args(radars, fsync_interval_s)
        self._wall0_ns, self._mono0_s, info_blob, config_blobs = opening_messages(
            radars, metadata, FORMAT_VERSION, wall_clock_ns, monotonic_s)
        self._monotonic_s = monotonic_s
        self._wall_clock_ns = wall_clock_ns
        self.path = os.fspath(path)
        self._fsync_interval_s = fsync_interval_s
        self._last_fsync_s = self._mono0_s
        self.failed = False  # a write raised OSError (disk full…): the file holds what was written before
        self.frames_written: dict[str, int] = {name: 0 for name in radars}
        self._mcap = ChunkedMcapWriter(self.path, profile=PROFILE, library=f"{FORMAT_NAME}/{FORMAT_VERSION}")
        ids = self._mcap.register_json_schemas({"info": INFO_SCHEMA, "config": CONFIG_SCHEMA, "frame": FRAME_SCHEMA,
                                                "end": END_SCHEMA})
        self._info_channel = self._mcap.json_channel(INFO_TOPIC, ids["info"])
        self._end_channel = self._mcap.json_channel(END_TOPIC, ids["end"])
        self._config_channels = {name: self._mcap.json_channel(config_topic(name), ids["config"], {"radar": name})
                                 for name in radars}
        self._frame_channels = {name: self._mcap.json_channel(frame_topic(name), ids["frame"], {"radar": name})
                                for name in radars}
        self._mcap.append(self._info_channel, self._wall0_ns, info_blob, 0)
        for name, blob in config_blobs.items():
            self._mcap.append(self._config_channels[name], self._wall0_ns, blob, 0)
        self._sync(force=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def log_time_ns(self, arrival_s: float) -> int:
        """MCAP log time of a frame: the UTC time corresponding to its monotonic arrival time, ns (≥ 0)."""
        return max(0, self._wall0_ns + round((arrival_s - self._mono0_s) * 1e9))

    def _sync(self, *, force: bool = False) -> None:
        if self._fsync_interval_s is None and not force:
            return
        now = self._monotonic_s()
        if force or now - self._last_fsync_s >= self._fsync_interval_s:
            self._mcap.fsync()
            self._last_fsync_s = now

    def write_frame(self, radar: str, payload: bytes, arrival_s: float, frame_number: int,
                    timing: FrameTiming | None = None) -> None:
        """Append one frame: ``payload`` = the frame message payload as received, ``arrival_s`` = host monotonic s,
        ``timing`` = the driver's ``StreamedFrame.timing`` (None: replay assumes one trigger run, hw_docs §8)."""
        if radar not in self._frame_channels:
            raise ValueError(f"radar must be one of {sorted(self._frame_channels)}, got {radar!r}")
        if not isinstance(payload, (bytes, bytearray, memoryview)) or len(payload) == 0:
            raise ValueError("payload must be non-empty bytes")
        if not isinstance(arrival_s, (int, float)) or not math.isfinite(arrival_s):
            raise ValueError(f"arrival_s must be a finite number, got {arrival_s!r}")
        if isinstance(frame_number, bool) or not isinstance(frame_number, int):
            raise ValueError(f"frame_number must be an integer, got {frame_number!r}")
        if timing is not None and not isinstance(timing, FrameTiming):
            raise ValueError(f"timing must be a radar_hal.timebase.FrameTiming or None, got {timing!r}")
        obj = {"radar": radar, "frame_number": frame_number, "arrival_s": float(arrival_s),
               "payload": base64.b64encode(bytes(payload)).decode("ascii")}
        if timing is not None:
            obj["timing"] = timing.to_dict()
        blob = json_bytes(obj, "frame")
        with self._mcap.appending():
            self._mcap.append(self._frame_channels[radar], self.log_time_ns(arrival_s), blob,
                              self.frames_written[radar])
            self.frames_written[radar] += 1
            self._sync()

    def close(self, *, stats: dict[str, dict] | None = None) -> None:
        """Write the end message (frames per radar, optional capture ``stats``) and the MCAP summary; idempotent."""
        def write_end() -> None:
            end = {"frames": dict(self.frames_written), "stats": stats or {},
                   "wall_time_ns_at_end": int(self._wall_clock_ns())}
            try:
                blob = json_bytes(end, "stats")
            except ValueError:
                end["stats"] = {}
                blob = json_bytes(end, "stats")
            self._mcap.append(self._end_channel, end["wall_time_ns_at_end"], blob, 0)

        self._mcap.close(write_end)
