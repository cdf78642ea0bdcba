"""MAVLink 2 message signing: the key file, and the check of every signed message received. Pure, except the file
functions.

MAVLink 2 signing (the MAVLink specification, "Message signing"): a message with the ``MAVLINK_IFLAG_SIGNED``
incompatibility flag carries 13 more bytes — a link id (1 byte), a 48-bit timestamp in 10 µs units since
2015-01-01 00:00 UTC, and the first 6 bytes of SHA-256(secret key ‖ header ‖ payload ‖ CRC ‖ link id ‖ timestamp).
Both ends share one 32-byte secret key.

:class:`SignatureCheck` decides about one received message and names the cause of a refusal:

* ``unsigned`` — no signature (a MAVLink 1 frame, or a MAVLink 2 frame without the flag);
* ``bad_signature`` — the 6 bytes do not match the key (a forger without the key, or another key);
* ``other_link_id`` — correctly signed, but with another link id than the one this sender signed with first (a
  message signed on another of the autopilot's links, e.g. its telemetry radio, played back here);
* ``replayed`` — correctly signed, but its timestamp is not newer than the last accepted one of its stream
  (link id, system, component), or, for a stream not heard before, more than one minute behind the local
  timestamp (the specification's rule for a new stream).

The signature is verified **before** the timestamp is looked at, and a stream's timestamp only ever advances on a
verified message: a forged message with a huge timestamp cannot lock the genuine stream out (pymavlink's own check
records the timestamp before it verifies the signature, which is why it is not used for receiving).

Key file (``mifly mavlink keygen -o FILE``): text, one line of 64 hexadecimal digits (the 32 key bytes), optional
``#`` comment lines and blank lines. :func:`load_key` refuses a file that its owner's group or other users may read
or write (mode ``& 0o077``), a file that is not a regular file, and an all-zero key (which, by the specification,
turns signing off). No error message ever contains the file's content.
"""
from __future__ import annotations

import hashlib
import hmac
import os
import secrets
import stat
import time

__all__ = ["KEY_BYTES", "KeyFileError", "SignatureCheck", "REFUSAL_CAUSES", "load_key", "parse_key_text",
           "format_key_text", "new_key", "write_key_file", "signing_timestamp", "signature_fields"]

KEY_BYTES = 32
#: 2015-01-01 00:00:00 UTC as a Unix time, the origin of the signing timestamp.
SIGNING_EPOCH_UNIX_S = 1420070400
#: a new stream's first timestamp may lie at most this far behind the local timestamp (the specification: 1 min).
NEW_STREAM_MAX_AGE_S = 60.0
REFUSAL_CAUSES = ("unsigned", "bad_signature", "replayed", "other_link_id")
_SIGNED_FLAG = 0x01
_SIGNATURE_LEN = 13
_MAX_KEY_FILE_BYTES = 4096


class KeyFileError(ValueError):
    """The key file is missing, unreadable, too open or malformed (the message names the file, never the key)."""


def signing_timestamp(unix_s: float | None = None) -> int:
    """The signing timestamp (10 µs units since 2015-01-01 UTC) at Unix time ``unix_s`` (default: now)."""
    t = time.time() if unix_s is None else float(unix_s)
    return max(0, int((t - SIGNING_EPOCH_UNIX_S) * 100_000))


def new_key() -> bytes:
    """32 random bytes from the operating system's cryptographic generator."""
    return secrets.token_bytes(KEY_BYTES)


def format_key_text(key: bytes) -> str:
    """The key file's text for ``key``."""
    _check_key(key)
    return ("# MiFly MAVLink 2 signing key: 32 bytes as 64 hexadecimal digits. Secret: keep it readable by its owner\n"
            "# only (chmod 600); install the same key on the flight controller (hw_docs/flight-controller.md).\n"
            f"{key.hex()}\n")


def parse_key_text(text: str, source: str = "key file") -> bytes:
    """The 32 key bytes of a key file's text. Raises :class:`KeyFileError` naming ``source`` and the line at fault
    (never its content)."""
    lines = [(i + 1, ln.strip()) for i, ln in enumerate(text.splitlines())]
    data = [(n, ln) for n, ln in lines if ln and not ln.startswith("#")]
    if not data:
        raise KeyFileError(f"{source} holds no key (expected one line of 64 hexadecimal digits)")
    if len(data) > 1:
        raise KeyFileError(f"{source} has {len(data)} non-comment lines (lines {', '.join(str(n) for n, _ in data[:5])}"
                           "); expected exactly one line of 64 hexadecimal digits")
    n, line = data[0]
    if len(line) != 2 * KEY_BYTES or any(c not in "0123456789abcdefABCDEF" for c in line):
        bad = sum(1 for c in line if c not in "0123456789abcdefABCDEF")
        raise KeyFileError(f"{source} line {n} is not 64 hexadecimal digits ({len(line)} characters, {bad} of them "
                           "not hexadecimal)")
    key = bytes.fromhex(line)
    if not any(key):
        raise KeyFileError(f"{source} holds the all-zero key, which turns MAVLink signing off: generate one with "
                           "`mifly mavlink keygen -o FILE`")
    return key


def _check_key(key) -> bytes:
    if not isinstance(key, (bytes, bytearray)) or len(key) != KEY_BYTES:
        raise ValueError(f"key must be {KEY_BYTES} bytes")
    if not any(key):
        raise ValueError("key must not be all zeros (that turns signing off)")
    return bytes(key)


def load_key(path: str) -> bytes:
    """The key in the key file ``path``, after checking that it is a regular file readable by its owner only."""
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError as exc:
        raise KeyFileError(f"cannot read key file {path}: {exc.strerror or exc}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise KeyFileError(f"key file {path} is not a regular file")
        if st.st_mode & 0o077:
            raise KeyFileError(f"key file {path} is accessible by group or others (mode {stat.S_IMODE(st.st_mode):04o})"
                               f": a signing key must be readable by its owner only — chmod 600 {path}")
        if st.st_size > _MAX_KEY_FILE_BYTES:
            raise KeyFileError(f"key file {path} is {st.st_size} bytes, too long for a key file")
        raw = os.read(fd, _MAX_KEY_FILE_BYTES + 1)
    except OSError as exc:
        raise KeyFileError(f"cannot read key file {path}: {exc.strerror or exc}") from None
    finally:
        os.close(fd)
    if any((b < 0x20 and b not in (0x09, 0x0A, 0x0D)) or b > 0x7E for b in raw):
        raise KeyFileError(f"key file {path} is not text (expected one line of 64 hexadecimal digits)")
    text = raw.decode("ascii")
    return parse_key_text(text, f"key file {path}")


def write_key_file(path: str, key: bytes, *, overwrite: bool = False) -> None:
    """Write ``key`` to ``path`` as a key file, mode 0600 from its creation on. An existing regular file is
    replaced only with ``overwrite`` (through a new file renamed over it); anything else there is refused."""
    key = _check_key(key)
    if os.path.lexists(path):
        st = os.stat(path) if os.path.exists(path) else None
        if st is None or not stat.S_ISREG(st.st_mode):
            raise KeyFileError(f"{path} exists and is not a regular file: choose another file")
        if not overwrite:
            raise KeyFileError(f"{path} exists: choose another file or pass --overwrite")
    folder = os.path.dirname(os.path.abspath(path))
    tmp = os.path.join(folder, f".{os.path.basename(path)}.{secrets.token_hex(4)}.tmp")
    try:
        fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except OSError as exc:
        raise KeyFileError(f"cannot write key file {path}: {exc.strerror or exc}") from None
    try:
        os.fchmod(fd, 0o600)
        os.write(fd, format_key_text(key).encode("ascii"))
        os.fsync(fd)
        os.close(fd)
        fd = -1
        os.replace(tmp, path)
    except OSError as exc:
        if fd >= 0:
            os.close(fd)
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise KeyFileError(f"cannot write key file {path}: {exc.strerror or exc}") from None


def signature_fields(msgbuf: bytes) -> tuple[int, int, bytes] | None:
    """``(link_id, timestamp, signature)`` of a signed MAVLink 2 frame, or None for an unsigned one."""
    b = bytes(msgbuf)
    if len(b) < 10 + 2 + _SIGNATURE_LEN or b[0] != 0xFD or not (b[2] & _SIGNED_FLAG):
        return None
    return b[-13], int.from_bytes(b[-12:-6], "little"), b[-6:]


class SignatureCheck:
    """Accepts or refuses each received MAVLink frame by its signature (module docstring).

    Args:
        key: the 32-byte secret key.
        link_ids: ``{(system, component): link_id}`` the given senders must sign with; a sender not listed is held
            to the link id of its first verified message.
        unix_clock: wall clock (s) for the local timestamp of the new-stream rule.
    """

    def __init__(self, key: bytes, *, link_ids: dict | None = None, unix_clock=time.time):
        self._key = _check_key(key)
        self._link_ids = dict(link_ids or {})
        self._clock = unix_clock
        self._streams: dict[tuple, int] = {}
        self.newest_timestamp = 0
        self.counts = {c: 0 for c in REFUSAL_CAUSES}
        self.accepted = 0

    def __repr__(self) -> str:  # never the key
        return f"SignatureCheck(accepted={self.accepted}, refused={self.counts})"

    def local_timestamp(self) -> int:
        """max(now, the newest verified timestamp), 10 µs units since 2015."""
        return max(signing_timestamp(self._clock()), self.newest_timestamp)

    def link_id_of(self, src: tuple) -> int | None:
        """The link id ``src`` is held to (given, or latched from its first verified message), or None."""
        return self._link_ids.get(tuple(src))

    def check(self, msgbuf: bytes) -> str | None:
        """None if the frame ``msgbuf`` (its bytes as received, signature included) is accepted, else the cause
        (one of :data:`REFUSAL_CAUSES`), counted in :attr:`counts`."""
        cause = self._cause(bytes(msgbuf))
        if cause is None:
            self.accepted += 1
        else:
            self.counts[cause] += 1
        return cause

    def _cause(self, b: bytes) -> str | None:
        sig = signature_fields(b)
        if sig is None:
            return "unsigned"
        link_id, ts, got = sig
        want = hashlib.sha256(self._key + b[:-6]).digest()[:6]
        if not hmac.compare_digest(want, got):
            return "bad_signature"
        src = (b[5], b[6])
        held = self._link_ids.get(src)
        if held is not None and held != link_id:
            return "other_link_id"
        stream = (link_id, src[0], src[1])
        last = self._streams.get(stream)
        if last is not None:
            if ts <= last:
                return "replayed"
        elif ts + int(NEW_STREAM_MAX_AGE_S * 100_000) < self.local_timestamp():
            return "replayed"
        if held is None:
            if len(self._link_ids) >= 1024:
                self._link_ids.pop(next(iter(self._link_ids)))
            self._link_ids[src] = link_id
        if last is None and len(self._streams) >= 1024:
            self._streams.pop(next(iter(self._streams)))
        self._streams[stream] = ts
        self.newest_timestamp = max(self.newest_timestamp, ts)
        return None
