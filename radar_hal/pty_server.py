"""Serve a Position2GoEmulator on a pseudo-terminal, so any host program opens it as a serial port.

``PtyServer(emulator).start()`` creates a pty (raw mode), a stable symlink ``device_path`` to its slave (like
/dev/serial/by-id/…), and a thread that moves bytes between the pty master and the emulator. ``unplug()``
closes the pty and removes the symlink (the host's open port fails, as with a pulled USB cable);
``replug()`` power-cycles the emulator and serves it on a fresh pty behind the same symlink. Whenever everything
has been written out, the thread lets the emulator synthesize its next frame ahead (``prepare_next_frame``).

**One pty per host session.** A real ``/dev/ttyACM*`` drops unread input at its last close, so a host that closes
the port and opens it again reads only replies to what it sends next. A pty keeps its buffers across closes, and a
host that reopens at once (a C library's disconnect + connect takes microseconds) would read them before any server
could flush them. So the server never lets a pty be opened twice: when a host opens the pty behind ``device_path``,
the server — before it answers anything on it — creates the next pty and points the symlink there. The session's
pty is served until its host closes it (EIO on the master: the server holds no descriptor of that slave), then the
server closes it, with everything in it, and drops what the device had not yet sent
(``Position2GoEmulator.host_closed``). A host that opens ``device_path`` again gets the fresh pty. While a session
is live the fresh pty is held by the server under an exclusive ``flock``: a second program that locks the port
(every mifly command does) finds the device busy, as it would on a board in use; once the session ends the lock is
released (a host that reopened at once waits for that, ``radar_hal.port_claim``). A host must open
``device_path``, not the pty it points to (``slave_name``), which is gone after one session. While no host has the
port open the device keeps running and its output is discarded.
"""
from __future__ import annotations

import errno
import os
import select
import tempfile
import termios
import threading
import tty

try:
    import fcntl
except ImportError:  # no flock: the fresh pty is not locked
    fcntl = None

from .emulator import Position2GoEmulator

_MAX_WAIT_S = 0.05
#: How often the server looks whether a host has opened the port while none has it open, s.
_CLOSED_POLL_S = 0.005


class _Pty:
    """One pseudo-terminal: the master, the slave's name and, while the server holds it, a slave descriptor."""

    def __init__(self, *, hold: bool):
        self.master, slave = os.openpty()
        try:
            tty.setraw(slave)
            self.path = os.ttyname(slave)
        except BaseException:
            os.close(self.master)
            os.close(slave)
            raise
        self.held = -1
        if hold:  # kept open and locked until the session before it ends
            self.held = slave
            if fcntl is not None:
                try:
                    fcntl.flock(slave, fcntl.LOCK_EX | fcntl.LOCK_NB)
                except OSError:
                    pass
        else:
            os.close(slave)  # held open, the master would never see a host's close
        os.set_blocking(self.master, False)

    def release(self) -> None:
        """Let go of the slave (and its lock): from now on EIO on the master means no host has it open."""
        if self.held >= 0:
            os.close(self.held)
            self.held = -1

    def close(self) -> None:
        self.release()
        try:
            os.close(self.master)
        except OSError:
            pass
        self.master = -1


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
        self._served: _Pty | None = None  # the session's pty, or (no session) the one device_path points to
        self._fresh: _Pty | None = None  # while a session is live: the pty device_path points to, held
        self._host_open = False  # a session is live: a host has the served pty open
        self.host_closes = 0  # sessions ended (a host closed the port)
        self.sessions = 0  # sessions started (a host opened the port)
        self._wake_r, self._wake_w = os.pipe()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._plugged = False
        self._to_host_extra = bytearray()
        self._to_device_extra = bytearray()
        self._out = bytearray()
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
        """The pty the next host to open ``device_path`` gets (gone after that host's session)."""
        return os.readlink(self.device_path)

    @property
    def plugged(self) -> bool:
        return self._plugged

    @property
    def host_open(self) -> bool:
        """A host has the port open (a session is live)."""
        return self._host_open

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
    def _publish(self, pty: _Pty) -> None:
        """Point ``device_path`` at ``pty`` (atomically: a host opening meanwhile gets the old or the new one)."""
        tmp = self.device_path + ".new"
        if os.path.lexists(tmp):
            os.unlink(tmp)
        os.symlink(pty.path, tmp)
        os.replace(tmp, self.device_path)

    def _plug(self) -> None:
        self._served = _Pty(hold=False)
        self._fresh = None
        self._host_open = False
        self._publish(self._served)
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

    def _session_started_locked(self) -> None:
        """A host opened the served pty: before anything is answered on it, the next host is given a fresh one."""
        self._host_open = True
        self.sessions += 1
        try:
            fresh = _Pty(hold=True)
        except OSError:  # no pty left: this one is served again after the session (flushed, see below)
            return
        try:
            self._publish(fresh)
        except OSError:
            fresh.close()
            return
        self._fresh = fresh

    def _session_ended_locked(self) -> None:
        """The host closed the served pty: it goes with everything in it, and so does what the device had not yet
        sent; the fresh pty (maybe opened already by a host that reconnected at once) is let go and served next."""
        self._host_open = False
        self.host_closes += 1
        self._out.clear()
        self.emulator.host_closed()
        if self._fresh is None:  # fallback (no second pty could be made): flush what reached the pty unread
            self._flush_input(self._served.path)
            return
        self._served.close()
        self._served, self._fresh = self._fresh, None
        self._served.release()

    @staticmethod
    def _flush_input(path: str) -> None:
        try:
            fd = os.open(path, os.O_RDONLY | os.O_NOCTTY | os.O_NONBLOCK)
        except OSError:
            return
        try:
            termios.tcflush(fd, termios.TCIFLUSH)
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
        for pty in (self._served, self._fresh):
            if pty is not None:
                pty.close()
        self._served = self._fresh = None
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
                master = self._served.master if self._plugged else -1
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
                            self._session_started_locked()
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
                if not self._plugged or self._served.master != master:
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
                        self._session_ended_locked()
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
                            self._session_ended_locked()
                            continue
                        if exc.errno != errno.EAGAIN:
                            raise
                        n = 0
                    self.bytes_to_host += n
                    del self._out[:n]
                if not self._out:
                    emu.prepare_next_frame()  # while idle, so that the next ready frame goes out at once
