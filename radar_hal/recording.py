"""The toolkit's radar recording format: an append-only MCAP file of raw frame payloads.

Specified in hw_docs/recording-format.md. In short: JSON-schema channels (readable by Foxglove and the ``mcap`` CLI),
one uncompressed chunk per message with a CRC, flushed to the OS after every message, so that a file cut at any
byte still yields every frame whose chunk is complete. ``close()`` adds an end message and the MCAP summary.

The payload stored per frame is the frame message payload exactly as the device sent it (byte 0 = 0x00, the 18-byte
header, the packed samples; protocol fact sheet §4.1); decoding it again gives the frame the driver delivered live.
Each frame also keeps its raw arrival time and the other inputs of its stamp (``timing``); the reader recomputes the
stamps with the driver's own ``radar_hal.timebase.FrameTimebase``, so replay gives the live stamps bit for bit.
"""
from __future__ import annotations

import base64
import io
import json
import math
import os
import re
import struct
import threading
import time
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any, Callable, Iterator

from mcap.records import Channel, Chunk, Message
from mcap.stream_reader import breakup_chunk
from mcap.writer import CompressionType, IndexType, Writer

from radar_hal.frame import RadarFrame
from radar_hal.timebase import CHIRP_OVERHEAD_S, FRAME_MESSAGE_OVERHEAD, FrameTimebase, FrameTiming

FORMAT_NAME = "mifly-radar-recording"
FORMAT_VERSION = 1
PROFILE = "mifly-radar"
MCAP_MAGIC = b"\x89MCAP0\r\n"

INFO_TOPIC = "/recording/info"
END_TOPIC = "/recording/end"
_NAME_RE = re.compile(r"^[A-Za-z0-9_-]{1,32}$")


def frame_topic(radar: str) -> str:
    return f"/radar/{radar}/frame"


def config_topic(radar: str) -> str:
    return f"/radar/{radar}/config"


# --- JSON schemas (draft 2020-12, as Foxglove expects for "jsonschema" channels) ------------------------------------
FRAME_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "mifly.radar.Frame",
    "description": "One Position2Go frame message payload exactly as received, with its host arrival time.",
    "type": "object",
    "properties": {
        "radar": {"type": "string", "description": "radar name, e.g. H or V"},
        "frame_number": {"type": "integer", "description": "frame counter as the driver delivered it"},
        "arrival_s": {"type": "number", "description": "host monotonic clock when the message finished arriving, s"},
        "payload": {"type": "string", "contentEncoding": "base64",
                    "description": "frame message payload (code 0x00, 18-byte header, packed 12-bit samples)"},
        "timing": {"type": "object",
                   "description": "the stamp's other inputs (radar_hal.timebase.FrameTiming.to_dict): trigger run "
                                  "epoch (null = manual), frame_interval_s, acquisition_s, readout_s, "
                                  "link_latency_s, link_bytes_per_s (null = instantaneous)"},
    },
    "required": ["radar", "frame_number", "arrival_s", "payload"],
}
CONFIG_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "mifly.radar.Config",
    "description": "A radar's configuration as read from the device before capturing.",
    "type": "object",
    "properties": {
        "radar": {"type": "string"},
        "config": {"type": "object", "description": "firmware info, device info, frame format, FMCW, ADC, timing"},
    },
    "required": ["radar", "config"],
}
INFO_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "mifly.recording.Info",
    "type": "object",
    "properties": {
        "format": {"const": FORMAT_NAME},
        "version": {"type": "integer"},
        "radars": {"type": "array", "items": {"type": "string"}},
        "wall_time_ns_at_start": {"type": "integer", "description": "host UTC clock at open, ns since Unix epoch"},
        "monotonic_s_at_start": {"type": "number", "description": "host monotonic clock at open, s"},
        "metadata": {"type": "object"},
    },
    "required": ["format", "version", "radars", "wall_time_ns_at_start", "monotonic_s_at_start"],
}
END_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "mifly.recording.End",
    "type": "object",
    "properties": {
        "frames": {"type": "object", "additionalProperties": {"type": "integer"},
                   "description": "frames written per radar"},
        "stats": {"type": "object", "description": "capture statistics per radar (frames, dropped, ...)"},
        "wall_time_ns_at_end": {"type": "integer"},
    },
    "required": ["frames", "wall_time_ns_at_end"],
}


class RecordingWriteError(Exception):
    """Writing a recording failed (disk full, file removed…): not a device problem. ``frames`` were written."""

    def __init__(self, path: str, exc: OSError, frames: int):
        self.path, self.frames = path, frames
        self.reason = exc.strerror or str(exc)
        super().__init__(f"cannot write {path}: {self.reason}")


class RecordingError(ValueError):
    """The file is not a MiFly radar recording (or is unusable); the message says why."""


def _json_bytes(obj: Any, what: str) -> bytes:
    try:
        return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{what} must be plain JSON (dict/list/str/number/bool/None, finite): {exc}") from None


# --- writer ---------------------------------------------------------------------------------------------------------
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
        config_blobs = {name: _json_bytes({"radar": name, "config": cfg}, f"radars[{name!r}]")
                        for name, cfg in radars.items()}
        self._monotonic_s = monotonic_s
        self._wall0_ns = int(wall_clock_ns())
        self._mono0_s = float(monotonic_s())
        self._wall_clock_ns = wall_clock_ns
        info = {"format": FORMAT_NAME, "version": FORMAT_VERSION, "radars": list(radars),
                "wall_time_ns_at_start": self._wall0_ns, "monotonic_s_at_start": self._mono0_s,
                "metadata": metadata or {}}
        info_blob = _json_bytes(info, "metadata")

        self.path = os.fspath(path)
        self._file = open(self.path, "wb")
        self._lock = threading.Lock()
        self._fsync_interval_s = fsync_interval_s
        self._last_fsync_s = self._mono0_s
        self._closed = False
        self.failed = False  # a write raised OSError (disk full…): the file holds what was written before
        self.frames_written: dict[str, int] = {name: 0 for name in radars}
        # chunk_size 0: every message closes its own chunk, so the file never holds a half-written open chunk.
        self._mcap = Writer(self._file, chunk_size=0, compression=CompressionType.NONE, index_types=IndexType.ALL,
                            use_chunking=True, enable_crcs=True)
        self._mcap.start(profile=PROFILE, library=f"{FORMAT_NAME}/{FORMAT_VERSION}")
        ids = {key: self._mcap.register_schema(schema["title"], "jsonschema", json.dumps(schema).encode())
               for key, schema in (("info", INFO_SCHEMA), ("config", CONFIG_SCHEMA), ("frame", FRAME_SCHEMA),
                                   ("end", END_SCHEMA))}
        self._info_channel = self._mcap.register_channel(INFO_TOPIC, "json", ids["info"])
        self._end_channel = self._mcap.register_channel(END_TOPIC, "json", ids["end"])
        self._config_channels = {name: self._mcap.register_channel(config_topic(name), "json", ids["config"],
                                                                   {"radar": name}) for name in radars}
        self._frame_channels = {name: self._mcap.register_channel(frame_topic(name), "json", ids["frame"],
                                                                  {"radar": name}) for name in radars}
        self._append(self._info_channel, self._wall0_ns, info_blob, 0)
        for name, blob in config_blobs.items():
            self._append(self._config_channels[name], self._wall0_ns, blob, 0)
        self._sync(force=True)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def log_time_ns(self, arrival_s: float) -> int:
        """MCAP log time of a frame: the UTC time corresponding to its monotonic arrival time, ns (≥ 0)."""
        return max(0, self._wall0_ns + round((arrival_s - self._mono0_s) * 1e9))

    def _append(self, channel_id: int, log_time_ns: int, data: bytes, sequence: int) -> None:
        self._mcap.add_message(channel_id, log_time_ns, data, log_time_ns, sequence & 0xFFFFFFFF)
        self._file.flush()

    def _sync(self, *, force: bool = False) -> None:
        if self._fsync_interval_s is None and not force:
            return
        now = self._monotonic_s()
        if force or now - self._last_fsync_s >= self._fsync_interval_s:
            os.fsync(self._file.fileno())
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
        blob = _json_bytes(obj, "frame")
        with self._lock:
            if self._closed:
                raise ValueError("recording is closed")
            self._append(self._frame_channels[radar], self.log_time_ns(arrival_s), blob, self.frames_written[radar])
            self.frames_written[radar] += 1
            self._sync()

    def close(self, *, stats: dict[str, dict] | None = None) -> None:
        """Write the end message (frames per radar, optional capture ``stats``) and the MCAP summary; idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                end = {"frames": dict(self.frames_written), "stats": stats or {},
                       "wall_time_ns_at_end": int(self._wall_clock_ns())}
                try:
                    blob = _json_bytes(end, "stats")
                except ValueError:
                    end["stats"] = {}
                    blob = _json_bytes(end, "stats")
                self._append(self._end_channel, end["wall_time_ns_at_end"], blob, 0)
                self._mcap.finish()
                self._file.flush()
                os.fsync(self._file.fileno())
            finally:
                self._file.close()


# --- reader ---------------------------------------------------------------------------------------------------------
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


@dataclass(frozen=True)
class Damage:
    """Bytes ``[offset, offset + length)`` of a recording that could not be read (a CRC failure, a corrupt record
    header), skipped up to the next intact record."""

    offset: int
    length: int
    reason: str

    def to_json(self) -> dict:
        return {"offset": self.offset, "length": self.length, "reason": self.reason}


def _valid_chunk_at(data: bytes, pos: int) -> int:
    """Length of a whole, CRC-valid chunk record starting at ``data[pos]`` (0 if there is none)."""
    if data[pos] != 0x06 or pos + 9 > len(data):
        return 0
    length = struct.unpack_from("<Q", data, pos + 1)[0]
    if length < 32 or pos + 9 + length > len(data):
        return 0
    try:
        chunk = Chunk.read(_stream(data[pos + 9:pos + 9 + length]))
        if chunk.uncompressed_crc == 0:
            return 0
        breakup_chunk(chunk, validate_crc=True)
    except Exception:  # noqa: BLE001 — anything that does not parse is not a chunk
        return 0
    return 9 + length


class _Scan:
    """Sequential walk over an MCAP file's records (only complete, CRC-valid ones) that survives damage.

    A record that fails its CRC or has an impossible header is skipped up to the next intact chunk (found by
    searching forward for a chunk whose CRC validates), and the skipped bytes are listed in ``damaged``. Damage
    with no intact chunk after it is a cut (``truncated``), as after a crash or power loss.
    """

    def __init__(self, fh):
        self.fh = fh
        self.truncated = False
        self.complete = False
        self.damaged: list[Damage] = []
        self.orphans = 0  # messages whose channel definition was lost in a damaged chunk

    def _resync(self, start: int, reason: str) -> bool:
        """Find the next intact chunk after a bad record at ``start``; seek there. False if there is none."""
        self.fh.seek(start + 1)
        rest = self.fh.read()
        pos = 0
        while True:
            pos = rest.find(b"\x06", pos)
            if pos < 0:
                return False
            if _valid_chunk_at(rest, pos):
                break
            pos += 1
        resume = start + 1 + pos
        self.damaged.append(Damage(start, resume - start, reason))
        self.fh.seek(resume)
        return True

    def _summary_channels(self) -> dict[int, Channel]:
        """Channels repeated in the summary section of a closed file (they let messages after a damaged chunk
        that held their channel's definition still be read). Empty if the footer is missing or damaged."""
        here = self.fh.tell()
        try:
            self.fh.seek(0, os.SEEK_END)
            size = self.fh.tell()
            tail = 9 + 20 + len(MCAP_MAGIC)
            if size < tail + len(MCAP_MAGIC):
                return {}
            self.fh.seek(size - tail)
            raw = self.fh.read(tail)
            if raw[-len(MCAP_MAGIC):] != MCAP_MAGIC or raw[0] != 0x02:
                return {}
            summary_start = struct.unpack_from("<Q", raw, 9)[0]
            if not 0 < summary_start < size - tail:
                return {}
            self.fh.seek(summary_start)
            data = self.fh.read(size - tail - summary_start)
            out, pos = {}, 0
            while pos + 9 <= len(data):
                opcode, length = struct.unpack_from("<BQ", data, pos)
                if pos + 9 + length > len(data):
                    break
                if opcode == 0x04:
                    rec = Channel.read(_stream(data[pos + 9:pos + 9 + length]))
                    out[rec.id] = rec
                pos += 9 + length
            return out
        except Exception:  # noqa: BLE001 — a damaged summary only means no help from it
            return {}
        finally:
            self.fh.seek(here)

    def messages(self) -> Iterator[tuple[Message, dict[int, Channel]]]:
        """Every readable message in file order, with the channels known so far.

        The data section of a recording holds only chunks (opcode 0x06), each followed by message-index records
        (0x07), then a data-end record (0x0F) and the summary. Anything else there is damage.
        """
        magic = self.fh.read(len(MCAP_MAGIC))
        if magic != MCAP_MAGIC:
            if MCAP_MAGIC.startswith(magic):
                self.truncated = True
                return
            raise RecordingError("not an MCAP file (bad magic bytes)")
        channels: dict[int, Channel] = self._summary_channels()
        in_summary = False
        while True:
            start = self.fh.tell()
            head = self.fh.read(9)
            if len(head) < 9:
                self.truncated = len(head) > 0 or not self.complete
                return
            opcode, length = struct.unpack("<BQ", head)
            body = self.fh.read(length) if 0 < opcode <= 0x0F and length <= (1 << 32) else b""
            if opcode == 0x02:  # footer, then the closing magic
                tail = self.fh.read(len(MCAP_MAGIC))
                if length == 20 and len(body) == 20 and tail == MCAP_MAGIC:
                    self.complete, self.truncated = True, False
                    return
                bad = "corrupt footer"
            elif in_summary:
                if len(body) < length:  # cut inside the summary: every message was already read
                    self.truncated = True
                    return
                continue
            elif opcode == 0 or opcode > 0x0F or length > (1 << 32) or len(body) < length:
                bad = "corrupt record header"
            elif opcode == 0x06:  # chunk
                try:
                    records = breakup_chunk(Chunk.read(_stream(body)), validate_crc=True)
                except Exception:  # CRC mismatch or garbage inside
                    bad = "chunk CRC mismatch"
                else:
                    for rec in records:
                        if isinstance(rec, Channel):
                            channels[rec.id] = rec
                        elif isinstance(rec, Message):
                            yield rec, channels
                    continue
            elif opcode == 0x07:  # message index: u16 channel, u32 byte length, (u64 time, u64 offset) pairs
                n = struct.unpack_from("<I", body, 2)[0] if length >= 6 else -1
                if n >= 0 and length == 6 + n and n % 16 == 0:
                    continue
                bad = "corrupt message index"
            elif opcode == 0x0F and length == 4:  # data end: the summary section follows
                in_summary = True
                continue
            elif opcode == 0x01 and start == len(MCAP_MAGIC):  # the header record
                continue
            else:
                bad = f"unexpected record 0x{opcode:02X} in the data section"
            # damage if an intact chunk follows, else the file was cut here (e.g. a crash or power loss)
            if self._resync(start, bad):
                continue
            self.truncated = True
            return


def _stream(body: bytes):
    from mcap.data_stream import ReadDataStream

    return ReadDataStream(io.BytesIO(body))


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
        foreign = None
        with open(self.path, "rb") as fh:
            for topic, obj, _msg in self._objects(_Scan(fh)):
                if self.info is None and topic != INFO_TOPIC:
                    foreign = topic
                    break
                if topic == INFO_TOPIC:
                    if obj.get("format") != FORMAT_NAME:
                        raise RecordingError(f"{self.path} is an MCAP file but not a {FORMAT_NAME}")
                    if obj.get("version") != FORMAT_VERSION:
                        raise RecordingError(f"{self.path} has recording format version {obj.get('version')!r}; "
                                             f"this reader understands version {FORMAT_VERSION}")
                    self.info = obj
                elif topic.startswith("/radar/") and topic.endswith("/config"):
                    self.radars[obj["radar"]] = obj["config"]
                else:
                    break
        if foreign is not None:
            raise RecordingError(f"{self.path} does not start with a {INFO_TOPIC} message (found {foreign}): "
                                 f"not a {FORMAT_NAME}")
        if self.info is None:
            size = os.path.getsize(self.path)
            raise RecordingError(f"{self.path} holds no recording ({size} bytes: empty, or cut before its first "
                                 f"message)")

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return None

    def _objects(self, scan: _Scan):
        for msg, channels in scan.messages():
            channel = channels.get(msg.channel_id)
            if channel is None:
                if scan.damaged:  # its channel was defined in a damaged chunk of a file without a summary
                    scan.orphans += 1
                    continue
                raise RecordingError(f"message on unknown channel {msg.channel_id} in {self.path}")
            try:
                obj = json.loads(msg.data)
            except ValueError:
                raise RecordingError(f"undecodable message on {channel.topic} in {self.path}") from None
            yield channel.topic, obj, msg

    def _walk(self, radar: str | None, summary: RecordingSummary | None) -> Iterator[RecordedFrame]:
        if radar is not None and radar not in self.radars:
            raise ValueError(f"radar must be one of {sorted(self.radars)}, got {radar!r}")
        counts: dict[str, int] = {}
        next_seq: dict[str, int] = {}
        timebases: dict[str, FrameTimebase] = {}
        with open(self.path, "rb") as fh:
            scan = _Scan(fh)
            for topic, obj, msg in self._objects(scan):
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


# --- recording live streams -----------------------------------------------------------------------------------------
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
