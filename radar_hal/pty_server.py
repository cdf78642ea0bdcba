"""Serve a Position2GoEmulator on a pseudo-terminal, so any host program opens it as a serial port.

``PtyServer(emulator).start()`` creates a pty (raw mode), a stable symlink ``device_path`` to its slave (like
/dev/serial/by-id/…), and a thread that moves bytes between the pty master and the emulator. ``unplug()``
closes the pty and removes the symlink (the host's open port fails, as with a pulled USB cable);
``replug()`` power-cycles the emulator and serves it on a fresh pty behind the same symlink. Whenever everything
has been written out, the thread lets the emulator synthesize its next frame ahead (``prepare_next_frame``).

Like a real ``/dev/ttyACM*``, which flushes on the last close, bytes still queued towards the host when it closes
the port never reach the next open: the server holds no descriptor of the slave side, sees the host's close as
EIO on the master, then flushes the slave's queues and drops what the device had not yet sent. While no host has
the port open the device keeps running and its output is discarded.
"""
from __future__ import annotations

import errno
import os
import select
import tempfile
import termios
import threading
import tty

from .emulator import Position2GoEmulator

_MAX_WAIT_S = 0.05
#: How often the server looks whether a host has opened the port while none has it open, s.
_CLOSED_POLL_S = 0.005


class PtyServer:
    """A pseudo-terminal serving ``emulator``; context manager (start/close).

    Args:
        emulator: the device logic.
        link_path: where to put the stable symlink; default a fresh temporary directory.
    """

    def __init__(self, emulator: Position2GoEmulator, *, link_path: str | None = None):
        self.emulator = emulator
        self._own_dir = None
        if link_path is None:
            self._own_dir = tempfile.mkdtemp(prefix="p2g-emu-")
            link_path = os.path.join(self._own_dir, "usb-Infineon_IFX_CDC-if00")
        self.device_path = link_path
        self._lock = threading.Lock()
        self._master = -1
        self._slave_path = ""
        self._host_open = False
        self.host_closes = 0
        self._wake_r, self._wake_w = os.pipe()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._plugged = False
        self._to_host_extra = bytearray()
        self._to_device_extra = bytearray()
        self.bytes_to_host = 0
        self.bytes_from_host = 0
        self.error: BaseException | None = None

    # --- lifecycle ----------------------------------------------------------------------------------------
    def start(self) -> "PtyServer":
        if self._thread is not None:
            raise RuntimeError("PtyServer already started")
        self._plug()
        self._thread = threading.Thread(target=self._run, name="p2g-pty", daemon=True)
        self._thread.start()
        return self

    def __enter__(self) -> "PtyServer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        self._stop.set()
        self._wake()
        if self._thread is not None:
            self._thread.join(timeout=5)
        with self._lock:
            self._unplug_locked()
        for fd in (self._wake_r, self._wake_w):
            try:
                os.close(fd)
            except OSError:
                pass
        self._wake_r = self._wake_w = -1
        if self._own_dir:
            try:
                os.rmdir(self._own_dir)
            except OSError:
                pass

    @property
    def slave_name(self) -> str:
        return os.readlink(self.device_path)

    @property
    def plugged(self) -> bool:
        return self._plugged

    def unplug(self) -> None:
        """Pull the cable: the pty disappears, the host's port fails, the symlink is removed."""
        with self._lock:
            self._unplug_locked()
        self._wake()

    def replug(self) -> None:
        """Plug back in: the emulator powers up (boot state) on a new pty behind the same symlink."""
        with self._lock:
            if self._plugged:
                return
            self.emulator.power_cycle()
            self._plug()
        self._wake()

    def inject_to_host(self, data: bytes) -> None:
        """Send raw bytes to the host as if produced by the device (line noise, stale data)."""
        with self._lock:
            self._to_host_extra += data
        self._wake()

    def inject_to_device(self, data: bytes) -> None:
        """Feed raw bytes to the emulator as if the host had written them."""
        with self._lock:
            self._to_device_extra += data
        self._wake()

    # --- internals ----------------------------------------------------------------------------------------
    def _plug(self) -> None:
        master, slave = os.openpty()
        tty.setraw(slave)
        self._slave_path = os.ttyname(slave)
        os.close(slave)  # holding it open would keep the host's queued bytes alive across its close (see above)
        os.set_blocking(master, False)
        self._master = master
        self._host_open = False
        tmp = self.device_path + ".new"
        if os.path.lexists(tmp):
            os.unlink(tmp)
        os.symlink(self._slave_path, tmp)
        os.replace(tmp, self.device_path)
        self._out = bytearray()
        self._plugged = True

    def _read_host_locked(self, master: int) -> bytes | None:
        """Bytes the host wrote (b"" if none), or None when no host has the port open (EIO on the master)."""
        try:
            return os.read(master, 65536)
        except OSError as exc:
            if exc.errno == errno.EAGAIN:
                return b""
            if exc.errno == errno.EIO:
                return None
            raise

    def _host_closed_locked(self) -> None:
        """The host's last close: flush both queues of the slave and drop what the device had not yet sent."""
        self._host_open = False
        self.host_closes += 1
        self._out.clear()
        try:
            fd = os.open(self._slave_path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        except OSError:
            return
        try:
            termios.tcflush(fd, termios.TCIOFLUSH)
        finally:
            os.close(fd)

    def _unplug_locked(self) -> None:
        if not self._plugged:
            return
        self._plugged = False
        try:
            os.unlink(self.device_path)
        except FileNotFoundError:
            pass
        try:
            os.close(self._master)
        except OSError:
            pass
        self._master = -1
        self._host_open = False

    def _wake(self) -> None:
        try:
            os.write(self._wake_w, b"x")
        except OSError:
            pass

    def _run(self) -> None:
        try:
            self._loop()
        except BaseException as exc:  # noqa: BLE001 — reported through .error for the test to see
            self.error = exc
            raise

    def _loop(self) -> None:
        emu = self.emulator
        while not self._stop.is_set():
            with self._lock:
                master = self._master if self._plugged else -1
                if master >= 0:
                    if self._to_device_extra:
                        emu.receive(bytes(self._to_device_extra))
                        self._to_device_extra.clear()
                    emu.poll()
                    if self._to_host_extra:
                        self._out += self._to_host_extra
                        self._to_host_extra.clear()
                    self._out += emu.read_output()
                    if not self._host_open:
                        data = self._read_host_locked(master)
                        if data is not None:  # a host has opened the port
                            self._host_open = True
                            if data:
                                self.bytes_from_host += len(data)
                                emu.receive(data)
                                self._out += emu.read_output()
                        else:
                            self._out.clear()  # nobody listening: a closed port drops the device's output
                host_open = master >= 0 and self._host_open
                deadline = emu.next_deadline() if master >= 0 else None
                want_write = host_open and bool(self._out)
            wait = _MAX_WAIT_S if host_open or master < 0 else _CLOSED_POLL_S
            if deadline is not None:
                wait = min(wait, max(0.0, deadline - emu.clock()))
            rlist = [self._wake_r] + ([master] if host_open else [])
            wlist = [master] if want_write else []
            try:
                r, w, _ = select.select(rlist, wlist, [], wait)
            except (OSError, ValueError):
                continue  # the pty was closed by unplug() meanwhile
            if self._wake_r in r:
                os.read(self._wake_r, 4096)
            with self._lock:
                if not self._plugged or self._master != master:
                    continue
                if self._to_device_extra:
                    emu.receive(bytes(self._to_device_extra))
                    self._to_device_extra.clear()
                    self._out += emu.read_output()
                if not self._host_open:
                    continue
                if master in r:
                    data = self._read_host_locked(master)
                    if data is None:
                        self._host_closed_locked()
                        continue
                    if data:
                        self.bytes_from_host += len(data)
                        emu.receive(data)
                        self._out += emu.read_output()
                if self._out and (master in w or not wlist):
                    try:
                        n = os.write(master, self._out)
                    except OSError as exc:
                        if exc.errno == errno.EIO:
                            self._host_closed_locked()
                            continue
                        if exc.errno != errno.EAGAIN:
                            raise
                        n = 0
                    self.bytes_to_host += n
                    del self._out[:n]
                if not self._out:
                    emu.prepare_next_frame()  # while idle, so that the next ready frame goes out at once
