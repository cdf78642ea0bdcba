"""The container both recording formats share: an MCAP file of JSON messages, one CRC-checked chunk per message.

Writing (:class:`ChunkedMcapWriter`): every message closes its own uncompressed chunk (with its CRC) and is
flushed to the OS before ``append`` returns, so a file cut at any byte still yields every message whose chunk is
complete; ``close`` writes a last message, the MCAP summary and footer, and fsyncs (the file is closed even if
that fails). Reading (:class:`McapScan`): a sequential walk over the complete, CRC-valid records that skips damage
to the next intact chunk and tells a cut file from a closed one. hw_docs/recording-format.md §1, §4, §5 specify both.
"""
from __future__ import annotations

import collections
import io
import json
import os
import struct
import threading
import time
from contextlib import contextmanager
from dataclasses import dataclass, replace
from typing import Any, Callable, Iterator

from mcap.records import Channel, Chunk, Message, Statistics
from mcap.stream_reader import breakup_chunk
from mcap.writer import CompressionType, IndexType, Writer

MCAP_MAGIC = b"\x89MCAP0\r\n"


class RecordingError(ValueError):
    """The file is not a MiFly radar recording (or is unusable); the message says why."""


def json_bytes(obj: Any, what: str) -> bytes:
    """``obj`` as compact JSON bytes (a message's data); ValueError naming ``what`` if it is not plain JSON."""
    try:
        return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{what} must be plain JSON (dict/list/str/number/bool/None, finite): {exc}") from None


# --- writer ---------------------------------------------------------------------------------------------------------
class _QueuedStream:
    """The byte stream the MCAP writer writes to in background mode: each ``write`` is queued for the I/O thread
    (never a system call in the caller's thread); ``tell`` counts the bytes written so far, as a file would."""

    def __init__(self, put: Callable[[bytes], None]):
        self._put = put
        self._pos = 0

    def write(self, data) -> int:
        b = bytes(data)
        self._pos += len(b)
        self._put(b)
        return len(b)

    def tell(self) -> int:
        return self._pos

    def flush(self) -> None:
        pass


class ChunkedMcapWriter:
    """An MCAP file created at ``path`` (replaced if it exists) whose every message is its own CRC-checked chunk.

    Schemas are JSON schemas (``jsonschema``), channels carry ``json`` messages. Thread-safe when every
    ``append`` runs inside ``with appending():`` (which also refuses a closed file).

    ``background`` False: ``append`` hands each message to the OS before it returns, ``fsync`` runs in the calling
    thread. True: the file's system calls (write, flush, fsync) all run in one I/O thread of this writer, in order —
    ``append`` builds the chunk and queues its bytes, ``fsync`` queues a request — so that a caller with a deadline
    (the live loop) never waits on the disk: on a journaling filesystem a write waits while an fsync of the same file
    commits (tens of ms on a slow disk), even from another thread. The bytes reach the OS within the time the disk
    takes; a failure of the disk is raised (OSError) by the next ``append``, ``fsync`` or ``close``; ``close`` writes
    what is queued, the summary and footer, and fsyncs. ``pending_bytes`` says how much is queued.
    ``fsync_interval_s`` (background only): the I/O thread also fsyncs the file this often while anything was
    written since the last fsync (None: only when asked, and at ``close``).
    """

    #: Background mode: queued bytes beyond this make ``append`` wait for the disk (memory stays bounded).
    MAX_PENDING_BYTES = 64 * 1024 * 1024

    def __init__(self, path: str | os.PathLike, *, profile: str, library: str, background: bool = False,
                 fsync_interval_s: float | None = None):
        self.path = os.fspath(path)
        self._file = open(self.path, "wb")
        self._lock = threading.Lock()
        self._closed = False
        self._background = bool(background)
        self._io_error: OSError | None = None
        stream = self._file
        if self._background:
            self._pending: collections.deque = collections.deque()
            self.pending_bytes = 0
            self._cond = threading.Condition()
            self._io_stop = False
            self._fsync_every_s = fsync_interval_s
            stream = _QueuedStream(self._queue)
            self._io_thread = threading.Thread(target=self._io_loop, name="mifly-recording-io", daemon=True)
            self._io_thread.start()
        # chunk_size 0: every message closes its own chunk, so the file never holds a half-written open chunk.
        self._mcap = Writer(stream, chunk_size=0, compression=CompressionType.NONE, index_types=IndexType.ALL,
                            use_chunking=True, enable_crcs=True)
        self._mcap.start(profile=profile, library=library)

    # --- background I/O ---
    def _queue(self, item) -> None:
        """Queue bytes (or the fsync request ``None``) for the I/O thread; waits while too much is queued."""
        with self._cond:
            while self.pending_bytes > self.MAX_PENDING_BYTES and self._io_error is None:
                self._cond.wait(0.1)
            self._pending.append(item)
            if item is not None:
                self.pending_bytes += len(item)
            self._cond.notify_all()

    def _io_loop(self) -> None:
        every = self._fsync_every_s
        next_fsync = time.monotonic() + every if every else None
        unsynced = False
        while True:
            with self._cond:
                while not self._pending and not self._io_stop:
                    wait = None if next_fsync is None or not unsynced else next_fsync - time.monotonic()
                    if wait is not None and wait <= 0:
                        break  # the periodic fsync is due
                    self._cond.wait(wait)
                if not self._pending and self._io_stop:
                    return
                batch = list(self._pending)
                self._pending.clear()
            try:
                data = [b for b in batch if b is not None]
                if data:
                    self._file.write(b"".join(data))
                    self._file.flush()
                    unsynced = True
                due = next_fsync is not None and unsynced and time.monotonic() >= next_fsync
                if due or any(b is None for b in batch):
                    os.fsync(self._file.fileno())
                    unsynced = False
                    if next_fsync is not None:
                        next_fsync = time.monotonic() + every
            except (OSError, ValueError) as exc:  # the disk failed (full, removed): said by the next call
                with self._cond:
                    self._io_error = exc if isinstance(exc, OSError) else OSError(str(exc))
                    self._pending.clear()
                    self.pending_bytes = 0
                    self._cond.notify_all()
                return
            with self._cond:
                self.pending_bytes -= sum(len(b) for b in data)
                self._cond.notify_all()

    def _raise_io_error(self) -> None:
        if self._io_error is not None:
            raise OSError(f"writing {self.path} failed: {self._io_error}")

    def _drain(self) -> None:
        """Background mode: wait until the I/O thread has written everything queued and stop it."""
        with self._cond:
            self._io_stop = True
            self._cond.notify_all()
        self._io_thread.join()

    # --- the writer ---
    def register_json_schemas(self, schemas: dict[str, dict]) -> dict[str, int]:
        """Register each JSON schema (named by its ``title``), in order; key → schema id."""
        return {key: self._mcap.register_schema(schema["title"], "jsonschema", json.dumps(schema).encode())
                for key, schema in schemas.items()}

    def json_channel(self, topic: str, schema_id: int, metadata: dict[str, str] | None = None) -> int:
        """Register a channel of JSON messages; returns its id."""
        if metadata is None:
            return self._mcap.register_channel(topic, "json", schema_id)
        return self._mcap.register_channel(topic, "json", schema_id, metadata)

    def append(self, channel_id: int, log_time_ns: int, data: bytes, sequence: int) -> None:
        """One message (its own chunk; log time = publish time), handed to the OS before returning (background:
        queued for the I/O thread)."""
        if self._background:
            self._raise_io_error()
        self._mcap.add_message(channel_id, log_time_ns, data, log_time_ns, sequence & 0xFFFFFFFF)
        if not self._background:
            self._file.flush()

    def fsync(self) -> None:
        """Make what was appended durable (OSError or ValueError once the file is closed); background: request
        it of the I/O thread, after what is queued, without waiting."""
        if self._background:
            if self._closed:
                raise ValueError("recording is closed")
            self._raise_io_error()
            self._queue(None)
            return
        os.fsync(self._file.fileno())

    @contextmanager
    def appending(self):
        """Hold the lock for an ``append`` and its caller's bookkeeping; ValueError if the file is closed."""
        with self._lock:
            if self._closed:
                raise ValueError("recording is closed")
            yield

    def close(self, write_last: Callable[[], None]) -> None:
        """Under the lock: ``write_last()`` (it appends the end message), then the MCAP summary and footer, flush,
        fsync; the file is closed whatever fails. Idempotent (a second call does nothing). Background: what is
        queued is written first; a disk failure meanwhile is raised (OSError) after the file is closed."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                write_last()
                self._mcap.finish()
                if self._background:
                    self._drain()
                    self._raise_io_error()
                self._file.flush()
                os.fsync(self._file.fileno())
            finally:
                if self._background and self._io_thread.is_alive():
                    self._drain()
                self._file.close()


# --- reader ---------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Damage:
    """Bytes ``[offset, offset + length)`` of a recording that could not be read (a CRC failure, a corrupt record
    header), skipped up to the next intact record."""

    offset: int
    length: int
    reason: str
    #: MCAP log times (UTC ns): the latest of the readable messages before the damage, and the first one after it
    #: (None at the start or end of the file): where in the recording's time the loss is.
    before_ns: int | None = None
    after_ns: int | None = None

    def to_json(self) -> dict:
        return {"offset": self.offset, "length": self.length, "reason": self.reason, "before_ns": self.before_ns,
                "after_ns": self.after_ns}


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


class McapScan:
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
        #: per channel id: messages read, messages missing between them (gaps in the writer's 0, 1, 2… sequence),
        #: first and last MCAP log time (UTC ns).
        self.counts: dict[int, int] = {}
        self.gaps: dict[int, int] = {}
        self.first_ns: dict[int, int] = {}
        self.last_ns: dict[int, int] = {}
        #: messages per channel id the closed file's summary says were written (None without a summary).
        self.written: dict[int, int] | None = None
        #: offset where a cut file's last, incomplete record starts (None if the file is closed or ends cleanly).
        self.cut_at: int | None = None
        self.size = 0
        self.channels: dict[int, Channel] = {}
        self._next_seq: dict[int, int] = {}
        self._last_ns: int | None = None
        self._awaiting_after: list[int] = []

    def _count(self, msg: Message) -> None:
        """Book-keeping of one readable message (counts, sequence gaps, times, the damage it ends)."""
        cid = msg.channel_id
        self.counts[cid] = self.counts.get(cid, 0) + 1
        gap = (msg.sequence - self._next_seq.get(cid, 0)) & 0xFFFFFFFF
        if gap and gap < 0x80000000:
            self.gaps[cid] = self.gaps.get(cid, 0) + gap
        self._next_seq[cid] = (msg.sequence + 1) & 0xFFFFFFFF
        self.first_ns.setdefault(cid, msg.log_time)
        self.last_ns[cid] = msg.log_time
        self._last_ns = msg.log_time if self._last_ns is None else max(self._last_ns, msg.log_time)
        for i in self._awaiting_after:
            self.damaged[i] = replace(self.damaged[i], after_ns=msg.log_time)
        self._awaiting_after.clear()

    def tail_lost(self) -> dict[int, int]:
        """Per channel id, messages the summary says were written after the last readable one (closed files)."""
        if self.written is None:
            return {}
        return {cid: n - self._next_seq.get(cid, 0) for cid, n in self.written.items()
                if n - self._next_seq.get(cid, 0) > 0}

    def lost(self) -> dict[int, int]:
        """Per channel id, messages written but unreadable: sequence gaps plus, for a closed file, the tail."""
        out = dict(self.gaps)
        for cid, n in self.tail_lost().items():
            out[cid] = out.get(cid, 0) + n
        return {cid: n for cid, n in out.items() if n > 0}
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
        self.damaged.append(Damage(start, resume - start, reason, before_ns=self._last_ns))
        self._awaiting_after.append(len(self.damaged) - 1)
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
                elif opcode == 0x0B:
                    stats = Statistics.read(_stream(data[pos + 9:pos + 9 + length]))
                    self.written = {int(k): int(v) for k, v in stats.channel_message_counts.items()}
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
        here = self.fh.tell()
        self.fh.seek(0, os.SEEK_END)
        self.size = self.fh.tell()
        self.fh.seek(here)
        magic = self.fh.read(len(MCAP_MAGIC))
        if magic != MCAP_MAGIC:
            if MCAP_MAGIC.startswith(magic):
                self.truncated = True
                return
            raise RecordingError("not an MCAP file (bad magic bytes)")
        channels: dict[int, Channel] = self._summary_channels()
        self.channels = channels  # every channel known so far (filled in as the walk goes)
        in_summary = False
        while True:
            start = self.fh.tell()
            head = self.fh.read(9)
            if len(head) < 9:
                self.truncated = len(head) > 0 or not self.complete
                if len(head) > 0:
                    self.cut_at = start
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
                    self.cut_at = start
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
                            self._count(rec)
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
            self.cut_at = start
            return


def _stream(body: bytes):
    from mcap.data_stream import ReadDataStream

    return ReadDataStream(io.BytesIO(body))


def json_messages(scan: McapScan, path: str, *, skip_orphans: bool) -> Iterator[tuple[str, Any, Message]]:
    """``(topic, decoded JSON, message)`` for every readable message of ``scan``, in file order.

    A message on a channel never defined is a RecordingError, unless ``skip_orphans`` and the scan has met damage
    (its channel was defined in a damaged chunk of a file without a summary): then it is counted in
    ``scan.orphans`` and skipped."""
    for msg, channels in scan.messages():
        channel = channels.get(msg.channel_id)
        if channel is None:
            if skip_orphans and scan.damaged:
                scan.orphans += 1
                continue
            raise RecordingError(f"message on unknown channel {msg.channel_id} in {path}")
        try:
            obj = json.loads(msg.data)
        except ValueError:
            raise RecordingError(f"undecodable message on {channel.topic} in {path}") from None
        yield channel.topic, obj, msg
