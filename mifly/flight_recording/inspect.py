"""``inspect_recording``: one pass over a recording (version 1 or 2) that says what it holds and what it lost.

Per channel: messages read, messages lost (gaps in the writer's per-channel 0, 1, 2… sequence, and for a closed file
the ones its summary counts after the last readable one), the time span; the file: closed or cut (and at which
byte), every damaged region (bytes, the recording time around it, why); for a flight recording also what the live
run made (fixes, NoFix, pairs it skipped as late). ``mifly recording info|check`` prints it, ``mifly localize``
reports from it. The scan is :class:`radar_hal.recording.mcap_io.McapScan` (hw_docs/recording-format.md §4, §5).
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field

from mifly.flight_recording.schemas import EKF_POSE_TOPIC, FIX_TOPIC
from radar_hal.recording.mcap_io import Damage, McapScan, RecordingError, json_messages
from radar_hal.recording.schemas import END_TOPIC, INFO_TOPIC

__all__ = ["ChannelStats", "RecordingReport", "inspect_recording"]


@dataclass
class ChannelStats:
    """One channel (topic): ``messages`` read, ``lost`` (written but unreadable), first/last message time in
    seconds since the recording started (None if none was read)."""

    messages: int = 0
    lost: int = 0
    first_s: float | None = None
    last_s: float | None = None

    def to_json(self) -> dict:
        return {"messages": self.messages, "lost": self.lost, "first_s": self.first_s, "last_s": self.last_s}


@dataclass
class RecordingReport:
    """What :func:`inspect_recording` found (see the module docstring)."""

    path: str
    size: int
    version: int | None = None
    info: dict | None = None
    complete: bool = False
    truncated: bool = False
    cut_at: int | None = None
    damaged: list[Damage] = field(default_factory=list)
    channels: dict[str, ChannelStats] = field(default_factory=dict)
    unknown_lost: int = 0       # messages whose channel definition was lost
    end: dict | None = None
    live: dict | None = None    # {"fix", "nofix", "skipped"} of the live run's records (flight recordings; with
    #                              --method ekf the live filter's poses: valid, not valid, frames too late to use;
    #                              and, when it fell back, "fallback_fixes", "fallback_sent": the single-shot fixes
    #                              made in the fallback, and those sent)
    _wall0_ns: int | None = None

    @property
    def corrupt(self) -> bool:
        return bool(self.damaged)

    @property
    def frames(self) -> dict[str, int]:
        """Frames read per radar."""
        return {t.split("/")[2]: c.messages for t, c in self.channels.items()
                if t.startswith("/radar/") and t.endswith("/frame")}

    @property
    def lost(self) -> dict[str, int]:
        """Messages lost per topic (only topics that lost some; ``?`` for those whose channel is unknown)."""
        out = {t: c.lost for t, c in self.channels.items() if c.lost}
        if self.unknown_lost:
            out["?"] = self.unknown_lost
        return out

    def span_s(self) -> tuple[float, float] | None:
        firsts = [c.first_s for c in self.channels.values() if c.first_s is not None]
        lasts = [c.last_s for c in self.channels.values() if c.last_s is not None]
        return (min(firsts), max(lasts)) if firsts else None

    @property
    def times_ok(self) -> bool:
        """Whether the messages' log times follow the recording's start (not so in recordings written with a
        simulated clock, e.g. ``calibrate simulate``'s): only then are times shown with damage and cuts."""
        span = self.span_s()
        return span is not None and span[0] >= -1.0 and span[1] >= span[0]

    def seconds(self, ns: int | None) -> float | None:
        """An MCAP log time as seconds since the recording started (None without a start time)."""
        if ns is None or self._wall0_ns is None:
            return None
        return round((ns - self._wall0_ns) / 1e9, 6)

    def _lost_words(self) -> str:
        parts = []
        for topic, n in self.lost.items():
            if topic.startswith("/radar/") and topic.endswith("/frame"):
                parts.append(f"{n} {topic.split('/')[2]} frame{'s' if n != 1 else ''}")
            elif topic == FIX_TOPIC:
                parts.append(f"{n} fix record{'s' if n != 1 else ''}")
            else:
                parts.append(f"{n} on {topic}")
        return ", ".join(parts)

    def where(self, d: Damage) -> str:
        """Where damage ``d`` is: its bytes, the recording time around it, why."""
        a, b = (self.seconds(d.before_ns), self.seconds(d.after_ns)) if self.times_ok else (None, None)
        when = ""
        if a is not None and b is not None and b >= a:
            when = f" at {a:.3f}–{b:.3f} s"
        elif a is not None and b is not None:
            when = f" near {a:.3f} s"
        elif a is not None:
            when = f" after {a:.3f} s"
        elif b is not None:
            when = f" before {b:.3f} s"
        return f"bytes {d.offset}–{d.offset + d.length - 1}{when} ({d.reason})"

    def damage_text(self) -> str | None:
        """One line for damage in the middle of the file (what was lost, where), or None if there is none."""
        if not self.damaged:
            return None
        total = sum(self.lost.values())
        what = f" ({self._lost_words()})" if total else ""
        n = len(self.damaged)
        first = "" if n == 1 else ", the first"
        more = "" if n == 1 else " (`mifly recording info` lists them all)"
        return (f"corrupt recording: {total} message(s) lost{what} in {n} damaged region(s){first}: "
                f"{self.where(self.damaged[0])}{more}")

    def cut_text(self) -> str | None:
        """One line for a file that was not closed (cut short), or None if it was closed."""
        if self.complete:
            return None
        at = f"at byte {self.cut_at} of {self.size}" if self.cut_at is not None else f"after {self.size} bytes"
        span = self.span_s()
        last = (f"; every complete message up to {span[1]:.3f} s is read" if span and self.times_ok
                else "; every complete message is read")
        return (f"not closed: cut {at} (a crash, a power loss or an incomplete copy){last}; whatever came after is "
                "not in the file")

    def to_json(self) -> dict:
        span = self.span_s()
        return {"file": os.path.abspath(self.path), "bytes": self.size, "version": self.version,
                "complete": self.complete, "truncated": self.truncated, "cut_at": self.cut_at,
                "corrupt": self.corrupt,
                "damaged": [{**d.to_json(), "before_s": self.seconds(d.before_ns), "after_s": self.seconds(d.after_ns)}
                            for d in self.damaged],
                "lost": self.lost, "frames": self.frames,
                "span_s": None if span is None else [span[0], span[1]],
                "channels": {t: c.to_json() for t, c in self.channels.items()},
                "live": self.live, "end": self.end}


def inspect_recording(path) -> RecordingReport:
    """One pass over the recording at ``path``; RecordingError if it is not a recording at all (no info message)."""
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise RecordingError(f"no such recording: {path}")
    rep = RecordingReport(path=path, size=os.path.getsize(path))
    live = {"fix": 0, "nofix": 0, "skipped": 0}
    seen_fix = False
    with open(path, "rb") as fh:
        scan = McapScan(fh)
        topics: dict[int, str] = {}
        for topic, obj, msg in json_messages(scan, path, skip_orphans=True):
            topics.setdefault(msg.channel_id, topic)
            if rep.info is None:
                if topic != INFO_TOPIC or not isinstance(obj, dict):
                    where = f" (damaged at bytes {scan.damaged[0].offset}–…)" if scan.damaged else ""
                    raise RecordingError(f"{path} does not start with a {INFO_TOPIC} message{where}: not a MiFly "
                                         "recording, or its opening is damaged")
                rep.info = obj
                rep.version = obj.get("version") if isinstance(obj.get("version"), int) else None
                w0 = obj.get("wall_time_ns_at_start")
                rep._wall0_ns = w0 if isinstance(w0, int) else None
            elif topic == END_TOPIC:
                rep.end = obj
            elif topic == FIX_TOPIC and isinstance(obj, dict) and obj.get("fallback"):
                # --method ekf: a single-shot fix of the fallback (the filter's poses are counted below)
                seen_fix = True
                live["fallback_fixes"] = live.get("fallback_fixes", 0) + 1
                live["fallback_sent"] = live.get("fallback_sent", 0) + bool(obj.get("sent"))
            elif topic == FIX_TOPIC and isinstance(obj, dict):
                seen_fix = True
                if obj.get("status") == "fix":
                    live["fix"] += 1
                else:
                    live["nofix"] += 1
                    if str(obj.get("reason") or "").startswith("skipped"):
                        live["skipped"] += 1
            elif topic == EKF_POSE_TOPIC and isinstance(obj, dict):
                seen_fix = True
                if obj.get("valid"):
                    live["fix"] += 1
                else:
                    live["nofix"] += 1
                    if str(obj.get("reason") or "").startswith("stale"):
                        live["skipped"] += 1
        channels = dict(topics)
        if rep.info is None:
            raise RecordingError(f"{path} holds no recording ({rep.size} bytes: empty, or cut before its first "
                                 "message)")
        lost = scan.lost()
        # channels the summary knows but that no readable message used (e.g. every message of it lost)
        for cid in set(lost) - set(channels):
            known = scan.channels.get(cid)
            channels[cid] = known.topic if known is not None else f"channel {cid}"
        for cid, topic in sorted(channels.items()):
            rep.channels[topic] = ChannelStats(scan.counts.get(cid, 0), lost.get(cid, 0),
                                               rep.seconds(scan.first_ns.get(cid)), rep.seconds(scan.last_ns.get(cid)))
        rep.unknown_lost = scan.orphans
        rep.complete, rep.truncated, rep.cut_at = scan.complete, scan.truncated, scan.cut_at
        rep.damaged = list(scan.damaged)
    rep.live = live if seen_fix or rep.version == 2 else None
    return rep
