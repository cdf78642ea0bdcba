"""A host that closes the emulated board's port loses what the board had queued for it (issue: Infineon's host
library reconnecting after a firmware reset read the reset's second status first and failed to connect).

Over a real pseudo-terminal, opened as a C host opens a serial port (``open`` + raw I/O, no input flush), and at
the emulator's byte level (no I/O, fake clock)."""
import os
import select
import time

import pytest

from radar_hal.emulator import Position2GoEmulator
from radar_hal.protocol import (EndpointList, PayloadMessage, Rbas, StatusMessage, StreamDecoder,
                                encode_payload_message)
from radar_hal.pty_server import PtyServer

QUERY_ENDPOINTS = encode_payload_message(0, b"\x00")
FIRMWARE_RESET = encode_payload_message(0, b"\x02")
FIRMWARE_INFO = encode_payload_message(0, b"\x01")
STOP_TRIGGER = encode_payload_message(1, Rbas.set_automatic_trigger(0))


def _open(path: str) -> int:
    return os.open(path, os.O_RDWR | os.O_NOCTTY)


def _read_exactly(fd: int, n: int, timeout_s: float = 5.0) -> bytes:
    """``n`` bytes from ``fd``, waiting for each arrival (select) up to ``timeout_s`` in all."""
    out = bytearray()
    deadline = time.monotonic() + timeout_s
    while len(out) < n:
        left = deadline - time.monotonic()
        if left <= 0:
            break
        ready, _, _ = select.select([fd], [], [], left)
        if ready:
            out += os.read(fd, n - len(out))
    return bytes(out)


def _messages(raw: bytes):
    dec = StreamDecoder()
    dec.feed(raw)
    return dec.messages()


def _endpoint_reply_length() -> int:
    emu = Position2GoEmulator()
    return len(emu.process(QUERY_ENDPOINTS))


def test_reopening_at_once_after_a_firmware_reset_reads_the_reply_to_the_new_request():
    """ComLib's sequence: firmware reset (two OK statuses on the P2G), read one, disconnect, connect, query the
    endpoints. The second status must not be the first thing the new connection reads.

    The server is held (its lock) across close → open → write, so the host's close and reopen both happen before the
    server looks again: the quick reconnect of a C library, made certain instead of likely."""
    want = _endpoint_reply_length()
    with PtyServer(Position2GoEmulator(deaf_timeout_s=0.2)) as srv:
        fd = _open(srv.device_path)
        try:
            os.write(fd, FIRMWARE_RESET)
            assert _read_exactly(fd, 4) == bytes([0x5B, 0x00, 0x00, 0x00])  # the first OK; the second is queued
        except BaseException:
            os.close(fd)
            raise
        with srv._lock:  # the server thread waits here
            os.close(fd)
            fd = _open(srv.device_path)
            os.write(fd, QUERY_ENDPOINTS)
        try:
            raw = _read_exactly(fd, want)
        finally:
            os.close(fd)
        msgs = _messages(raw)
        assert raw[:1] == b"\x5A", f"first bytes after reconnecting: {raw[:8].hex(' ')}"
        assert isinstance(msgs[0], PayloadMessage) and msgs[0].endpoint == 0
        assert [e.tag for e in EndpointList.decode(msgs[0].payload).endpoints][0] == "RBAS"
        assert msgs[1:] == [StatusMessage(0, 0)]
        assert srv.host_closes >= 1 and srv.error is None


def test_reply_still_on_its_way_when_the_host_closes_is_dropped():
    """Bytes the emulator had produced but not yet handed to the pty (its own queue) go too, not only those in the
    pty: the host closes while the server is held, after the emulator answered but before the server wrote."""
    want = _endpoint_reply_length()
    with PtyServer(Position2GoEmulator(deaf_timeout_s=0.2)) as srv:
        fd = _open(srv.device_path)
        try:
            os.write(fd, QUERY_ENDPOINTS)
            assert len(_read_exactly(fd, want)) == want  # the server has seen this host
        except BaseException:
            os.close(fd)
            raise
        with srv._lock:
            srv.emulator.receive(FIRMWARE_INFO)  # answered into the emulator's output, not yet written
            os.close(fd)
            fd = _open(srv.device_path)
            os.write(fd, QUERY_ENDPOINTS)
        try:
            raw = _read_exactly(fd, want)
            os.write(fd, STOP_TRIGGER)
            after = _read_exactly(fd, 4)
        finally:
            os.close(fd)
        msgs = _messages(raw)
        assert isinstance(msgs[0], PayloadMessage) and msgs[0].code == 0 and msgs[1:] == [StatusMessage(0, 0)]
        assert after == bytes([0x5B, 0x01, 0x00, 0x00])  # in step: no firmware-info reply came in between


def test_emulator_discards_output_still_in_its_link():
    """At the byte level: ``host_closed()`` drops the messages on their way through the emulated USB link; requests
    it received later are answered as usual."""
    t = [10.0]
    emu = Position2GoEmulator(clock=lambda: t[0], link_latency_s=0.01, deaf_timeout_s=0.5)
    emu.receive(QUERY_ENDPOINTS)
    assert emu.read_output() == b""  # still in the link
    emu.host_closed()
    t[0] += 0.02
    assert emu.read_output() == b""
    emu.receive(encode_payload_message(0, b"\x01"))  # firmware info
    t[0] += 0.02
    msgs = _messages(emu.read_output())
    assert [type(m) for m in msgs] == [PayloadMessage, StatusMessage] and msgs[0].code == 1


@pytest.mark.parametrize("cycles", [3])
def test_repeated_quick_reconnects_each_start_clean(cycles):
    """Every reconnect reads only its own reply, however many times the host closes with a reply unread."""
    want = _endpoint_reply_length()
    with PtyServer(Position2GoEmulator(deaf_timeout_s=0.2)) as srv:
        fd = _open(srv.device_path)
        try:
            for _ in range(cycles):
                os.write(fd, FIRMWARE_RESET)
                assert _read_exactly(fd, 4) == bytes([0x5B, 0x00, 0x00, 0x00])
                with srv._lock:
                    os.close(fd)
                    fd = _open(srv.device_path)
                    os.write(fd, QUERY_ENDPOINTS)
                raw = _read_exactly(fd, want)
                assert raw[:1] == b"\x5A" and _messages(raw)[-1] == StatusMessage(0, 0)
        finally:
            os.close(fd)
