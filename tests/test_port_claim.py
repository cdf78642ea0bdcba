"""One program per port (hw_docs/position2go.md §2.1): the radar driver and the anchor client claim a port the same
way — an advisory exclusive lock, and no other process holding the device node — and refuse a busy one with the
documented exit code of their command group (radar 4, anchor 3)."""
from __future__ import annotations

import errno
import os
import subprocess
import sys
import tty

import pytest
import serial

from anchor_cli_support import run as run_anchor
from anchor_fw.client import AnchorClient, AnchorError
from mifly.cli.main import main
from radar_hal import port_claim
from radar_hal.driver import Position2Go
from radar_hal.emulator import Position2GoEmulator
from radar_hal.pty_server import PtyServer

# A program that is not mifly: opens the port read-write with no lock, says so, and holds it until stdin closes.
_HOLDER = ("import os, sys\n"
           "fd = os.open(sys.argv[1], os.O_RDWR | os.O_NOCTTY)\n"
           "print('ready', flush=True)\n"
           "sys.stdin.read()\n")
# The device end of a pty (an emulator): holds the master and the slave.
_DEVICE_END = ("import os, sys\n"
               "m, s = os.openpty()\n"
               "print(os.ttyname(s), flush=True)\n"
               "sys.stdin.read()\n")

linux_proc = pytest.mark.skipif(not os.path.isdir("/proc/self/fd"), reason="needs /proc/PID/fd (Linux)")


class Process:
    """A child process running ``code`` with ``args``; its first stdout line is kept (it is ready then)."""

    def __init__(self, code: str, *args: str):
        self.p = subprocess.Popen([sys.executable, "-c", code, *args], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                  text=True)
        self.line = self.p.stdout.readline().strip()  # blocks until the child has done its part
        assert self.line, "the child process did not start"

    def close(self) -> None:
        self.p.stdin.close()
        self.p.wait(timeout=10)
        self.p.stdout.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


@pytest.fixture
def plain_pty(tmp_path):
    """A pseudo-terminal nobody answers on: its slave's path (this process keeps the master)."""
    master, slave = os.openpty()
    tty.setraw(slave)
    path = os.ttyname(slave)
    os.close(slave)
    yield path
    os.close(master)


def run_radar(capsys, *argv):
    with pytest.raises(SystemExit) as exc:
        main(["radar", *argv])
    out, err = capsys.readouterr()
    return exc.value.code, out, err


# --- the anchor client --------------------------------------------------------------------------------------------
def test_a_second_anchor_client_is_refused_while_the_first_holds_the_port(emu):
    with AnchorClient(emu.device) as first:
        first.identify()
        with pytest.raises(AnchorError, match="busy"):
            AnchorClient(emu.device).open()
        first.identify()  # the holder is not disturbed
    with AnchorClient(emu.device) as again:  # free once the first has closed
        assert again.identify()["proto"] == "1"


def test_anchor_info_exits_3_while_another_command_holds_the_port(emu, capsys):
    with AnchorClient(emu.device) as holder:
        holder.identify()
        code, out, err = run_anchor(capsys, "info", emu.device, "--timeout-s", "2")
    assert code == 3 and out == ""
    assert err.startswith("mifly: error: ") and "busy" in err and len(err.strip().splitlines()) == 1
    code, out, _ = run_anchor(capsys, "info", emu.device, "--timeout-s", "2")
    assert code == 0


@linux_proc
def test_anchor_client_names_a_program_that_holds_the_port_without_a_lock(emu):
    with Process(_HOLDER, emu.device) as holder:
        with pytest.raises(AnchorError) as exc:
            AnchorClient(emu.device).open()
        assert f"process {holder.p.pid} (python" in str(exc.value) and "busy" in str(exc.value)
    with AnchorClient(emu.device) as c:
        assert c.identify()["proto"] == "1"


# --- the radar driver ---------------------------------------------------------------------------------------------
@linux_proc
def test_radar_driver_refuses_a_port_another_program_holds(plain_pty):
    with Process(_HOLDER, plain_pty) as holder:
        with pytest.raises(port_claim.PortBusy) as exc:
            Position2Go(plain_pty, timeout_s=0.2).open()
        assert exc.value.errno == errno.EBUSY and exc.value.holders[0][0] == holder.p.pid


@linux_proc
def test_radar_info_exits_4_naming_busy_when_another_program_holds_the_port(plain_pty, capsys):
    with Process(_HOLDER, plain_pty) as holder:
        code, out, err = run_radar(capsys, "info", plain_pty, "--timeout-s", "0.2")
    assert code == 4 and "busy" in err and len(err.strip().splitlines()) == 1
    assert f"process {holder.p.pid}" in err  # the holder is named, as the anchor commands do


def test_radar_driver_refuses_a_locked_port_and_takes_it_once_released(plain_pty):
    holder = serial.Serial(plain_pty, exclusive=True)  # another program's lock (here: this process's other open)
    try:
        with pytest.raises(port_claim.PortBusy, match="lock"):
            Position2Go(plain_pty, timeout_s=0.2).open()
    finally:
        holder.close()
    ser = serial.Serial(plain_pty)
    try:
        port_claim.claim(ser, plain_pty)  # free now
    finally:
        ser.close()


def test_emulated_board_in_use_is_busy_for_a_second_driver_and_free_at_once_after():
    """On an emulated board a second mifly host is refused while a session is live (the server holds the next pty
    locked); a host that closes and opens again at once gets the port (the lock wait covers the server's release)."""
    with PtyServer(Position2GoEmulator(deaf_timeout_s=0.2)) as srv:
        first = Position2Go(srv.device_path, timeout_s=0.5, reconnect=False)
        first.open()
        try:
            with pytest.raises(port_claim.PortBusy):
                Position2Go(srv.device_path, timeout_s=0.5, reconnect=False).open()
        finally:
            first.close()
        second = Position2Go(srv.device_path, timeout_s=0.5, reconnect=False)
        second.open()
        try:
            assert second.firmware_info().version == "1.1.0"
        finally:
            second.close()
        assert srv.error is None


# --- the claim itself ---------------------------------------------------------------------------------------------
@linux_proc
def test_the_device_end_of_a_pty_is_not_a_holder():
    with Process(_DEVICE_END) as device:
        assert port_claim.other_holders(device.line) == []
        with Process(_HOLDER, device.line) as host:
            assert [pid for pid, _ in port_claim.other_holders(device.line)] == [host.p.pid]


def test_urls_and_objects_without_a_descriptor_are_used_as_given():
    assert port_claim.device_path("loop://") is None and port_claim.device_path("socket://localhost:7") is None
    assert port_claim.device_path("/nonexistent/ttyX") is None
    loop = serial.serial_for_url("loop://", timeout=0.1)
    try:
        port_claim.claim(loop, "loop://")  # nothing to lock: no error
        port_claim.claim(object(), "/dev/null")  # no descriptor: nothing to lock
    finally:
        loop.close()


def test_port_busy_is_a_serial_error_with_ebusy():
    exc = port_claim.PortBusy("/dev/ttyX", "held", ((12, "screen"),))
    assert isinstance(exc, serial.SerialException) and exc.errno == errno.EBUSY
    assert str(exc) == "port /dev/ttyX is busy: held" and exc.holders == ((12, "screen"),)


def test_no_proc_means_no_holders(tmp_path):
    assert port_claim.other_holders("/dev/ttyACM0", proc=str(tmp_path)) == []


def test_a_board_behind_a_pyserial_url_is_used_unclaimed():
    """A URL cannot be locked or looked up in /proc: the driver opens it as given and talks to the board."""
    import socket
    import threading

    emu = Position2GoEmulator(deaf_timeout_s=0.2)
    listener = socket.create_server(("127.0.0.1", 0))
    port = listener.getsockname()[1]
    done = threading.Event()

    def serve():
        conn, _ = listener.accept()
        conn.settimeout(0.01)
        with conn:
            while not done.is_set():
                try:
                    data = conn.recv(4096)
                    if not data:
                        return  # the host closed
                except socket.timeout:
                    data = b""
                out = emu.process(data)
                if out:
                    conn.sendall(out)

    t = threading.Thread(target=serve, daemon=True)
    t.start()
    try:
        url = f"socket://127.0.0.1:{port}"
        assert port_claim.device_path(url) is None
        with Position2Go(url, timeout_s=1.0, reconnect=False) as p:
            assert p.firmware_info().version == "1.1.0"
    finally:
        done.set()
        t.join(timeout=5)
        listener.close()
    assert not t.is_alive()
