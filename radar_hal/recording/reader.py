"""``RecordingReader``: read a radar recording (format version 1), also one cut short by a crash or power loss.

Frames come back as :class:`RecordedFrame` (payload exactly as received, host arrival time, the stamp recomputed
with the driver's own ``radar_hal.timebase.FrameTimebase``, so replay gives the live stamps bit for bit);
:class:`RecordingSummary` is what one full pass found (frames per radar, time span, damage, frames lost).
"""
from __future__ import annotations

import base64
import math
import os
from dataclasses import dataclass, field
from functools import cached_property
from typing import Iterator

from radar_hal.frame import RadarFrame
from radar_hal.recording.mcap_io import McapScan, RecordingError, json_messages
from radar_hal.recording.schemas import END_TOPIC, FORMAT_NAME, FORMAT_VERSION, INFO_TOPIC
from radar_hal.timebase import CHIRP_OVERHEAD_S, FRAME_MESSAGE_OVERHEAD, FrameTimebase, FrameTiming


@dataclass(frozen=True, eq=False)
class RecordedFrame:
    """One recorded frame; ``payload``/``arrival_s``/``timing``/``frame`` as the driver's ``StreamedFrame`` had them.

    Attributes:
        radar: radar name. frame_number: the driver's frame counter. arrival_s: host monotonic s.
        payload: frame message payload bytes exactly as received. index: 0-based position in this radar's stream.
        timing: the stamp inputs recorded with the frame (None in recordings made before they were kept).
        timestamp_s: the acquisition mid-point recomputed from the recorded arrivals (hw_docs/frames.md §8), s.
    """

    radar: str
    frame_number: int
    arrival_s: float
    payload: bytes
    index: int
    timing: FrameTiming | None = None
    timestamp_s: float | None = None

    @cached_property
    def frame(self) -> RadarFrame:
        """The payload decoded by the protocol codec, stamped with ``timestamp_s`` (decoded on first access)."""
        from radar_hal.protocol import decode_frame_message

        header, codes = decode_frame_message(self.payload)
        stamp = self.arrival_s if self.timestamp_s is None else self.timestamp_s
        return RadarFrame(frame_number=self.frame_number, timestamp_s=stamp, codes=codes,
                          rx_mask=int(header.rx_mask), arrival_s=self.arrival_s)


@dataclass
class RecordingSummary:
    """What a full pass over a recording found."""

    frames: dict[str, int] = field(default_factory=dict)
    first_arrival_s: dict[str, float] = field(default_factory=dict)
    last_arrival_s: dict[str, float] = field(default_factory=dict)
    payload_bytes: int = 0
    end: dict | None = None  # the end message (None if the recording was cut before close)
    complete: bool = False   # the MCAP footer and closing magic are present
    truncated: bool = False  # the file ends in a partial or corrupt record
    damaged: list = field(default_factory=list)  # Damage regions skipped in the middle of the file
    frames_lost: dict[str, int] = field(default_factory=dict)  # frames written but unreadable, per radar

    @property
    def corrupt(self) -> bool:
        """True if bytes in the middle of the file were unreadable (frames lost there)."""
        return bool(self.damaged)

    def to_json(self) -> dict:
        return {"frames": self.frames, "first_arrival_s": self.first_arrival_s,
                "last_arrival_s": self.last_arrival_s, "payload_bytes": self.payload_bytes, "end": self.end,
                "complete": self.complete, "truncated": self.truncated,
                "damaged": [d.to_json() for d in self.damaged], "frames_lost": self.frames_lost}


def check_info_message(path: str, topic: str, info: dict, versions: tuple[int, ...], understood: str) -> dict:
    """``info``, a recording's first message (on ``topic``), if it is the info message of this format naming one of
    ``versions``; else a RecordingError (``understood`` says which versions the reader takes, e.g. "version 1")."""
    if topic != INFO_TOPIC:
        raise RecordingError(f"{path} does not start with a {INFO_TOPIC} message (found {topic}): "
                             f"not a {FORMAT_NAME}")
    if info.get("format") != FORMAT_NAME:
        raise RecordingError(f"{path} is an MCAP file but not a {FORMAT_NAME}")
    if info.get("version") not in versions:
        raise RecordingError(f"{path} has recording format version {info.get('version')!r}; "
                             f"this reader understands {understood}")
    return info


class RecordingReader:
    """Read a recording written by :class:`RecordingWriter` (also one cut short by a crash or power loss).

    Attributes (read on open, from the start of the file):
        info: the info message (format, version, radar names, clock origins, metadata), or ``None`` if the file
            was cut before it.
        radars: radar name → configuration as recorded.
    """

    def __init__(self, path: str | os.PathLike):
        self.path = os.fspath(path)
        if not os.path.isfile(self.path):
            raise RecordingError(f"no such recording: {self.path}")
        self.info: dict | None = None
        self.radars: dict[str, dict] = {}
        with open(self.path, "rb") as fh:
            for topic, obj, _msg in json_messages(McapScan(fh), self.path, skip_orphans=True):
                if self.info is None or topic == INFO_TOPIC:
                    self.info = check_info_message(self.path, topic, obj, (FORMAT_VERSION,),
                                                   f"version {FORMAT_VERSION}")
                elif topic.startswith("/radar/") and topic.endswith("/config"):
                    self.radars[obj["radar"]] = obj["config"]
                else:
                    break
        if self.info is None:
            size = os.path.getsize(self.path)
            raise RecordingError(f"{self.path} holds no recording ({size} bytes: empty, or cut before its first "
                                 f"message)")

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return None

    def _walk(self, radar: str | None, summary: RecordingSummary | None) -> Iterator[RecordedFrame]:
        if radar is not None and radar not in self.radars:
            raise ValueError(f"radar must be one of {sorted(self.radars)}, got {radar!r}")
        counts: dict[str, int] = {}
        next_seq: dict[str, int] = {}
        timebases: dict[str, FrameTimebase] = {}
        with open(self.path, "rb") as fh:
            scan = McapScan(fh)
            for topic, obj, msg in json_messages(scan, self.path, skip_orphans=True):
                if topic == END_TOPIC:
                    if summary is not None:
                        summary.end = obj
                    continue
                if not (topic.startswith("/radar/") and topic.endswith("/frame")):
                    continue
                try:
                    name = obj["radar"]
                    if radar is not None and name != radar:
                        continue
                    frame_number, arrival_s = int(obj["frame_number"]), float(obj["arrival_s"])
                    payload = base64.b64decode(obj["payload"], validate=True)
                    timing = FrameTiming.from_dict(obj["timing"]) if "timing" in obj else None
                    tb = timebases.setdefault(name, FrameTimebase())
                    stamp = tb.stamp(frame_number, arrival_s, len(payload) + FRAME_MESSAGE_OVERHEAD,
                                     timing or self._legacy_timing(name, payload))
                except (KeyError, TypeError, ValueError) as exc:
                    raise RecordingError(f"malformed frame message on {topic} in {self.path}: {exc!r}") from None
                index = counts.get(name, 0)
                counts[name] = index + 1
                if summary is not None:  # the writer numbers each radar's frames 0, 1, 2, …: a gap is a loss
                    gap = (msg.sequence - next_seq.get(name, 0)) & 0xFFFFFFFF
                    if gap and scan.damaged:
                        summary.frames_lost[name] = summary.frames_lost.get(name, 0) + gap
                    next_seq[name] = (msg.sequence + 1) & 0xFFFFFFFF
                yield RecordedFrame(radar=name, frame_number=frame_number, arrival_s=arrival_s, payload=payload,
                                    index=index, timing=timing, timestamp_s=stamp)
            if summary is not None:
                summary.complete, summary.truncated = scan.complete, scan.truncated
                summary.damaged = list(scan.damaged)
                if scan.orphans:
                    summary.frames_lost["?"] = summary.frames_lost.get("?", 0) + scan.orphans
                written = (summary.end or {}).get("frames") or {}
                for name, n in written.items():  # frames after the last readable one, known from the end message
                    tail = int(n) - next_seq.get(name, 0) if isinstance(n, int) else 0
                    if tail > 0 and scan.damaged:
                        summary.frames_lost[name] = summary.frames_lost.get(name, 0) + tail

    def _legacy_timing(self, radar: str, payload: bytes) -> FrameTiming:
        """Stamp inputs for a frame recorded without them: one trigger run (a restart shows as a counter
        discontinuity) at the recorded ``frame_interval_s`` if any, the recorded chirp duration, an instantaneous
        link."""
        from radar_hal.errors import RadarHalError
        from radar_hal.protocol import decode_frame_header

        config = self.radars.get(radar) or {}
        chirp_s, interval_s = config.get("chirp_duration_s", 300e-6), config.get("frame_interval_s")
        try:
            chirps = decode_frame_header(payload).num_chirps
        except RadarHalError:  # MalformedReply: the stamp of an undecodable frame does not matter
            chirps = 0
        chirp_s = chirp_s if isinstance(chirp_s, (int, float)) and math.isfinite(chirp_s) else 300e-6
        if not (isinstance(interval_s, (int, float)) and math.isfinite(interval_s) and interval_s > 0):
            interval_s = None
        return FrameTiming(epoch=0, frame_interval_s=interval_s, acquisition_s=chirps * (chirp_s + CHIRP_OVERHEAD_S))

    def frames(self, radar: str | None = None) -> Iterator[RecordedFrame]:
        """Recorded frames in file (arrival) order, all radars interleaved, or only ``radar``'s."""
        return self._walk(radar, None)

    def summary(self) -> RecordingSummary:
        """One pass over the file: frames per radar, time span, whether it was closed or cut."""
        s = RecordingSummary(frames={name: 0 for name in self.radars})
        for f in self._walk(None, s):
            s.frames[f.radar] = s.frames.get(f.radar, 0) + 1
            s.first_arrival_s.setdefault(f.radar, f.arrival_s)
            s.last_arrival_s[f.radar] = f.arrival_s
            s.payload_bytes += len(f.payload)
        return s
