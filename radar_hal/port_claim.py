"""Claiming a serial port for one program: an advisory exclusive lock, and a look for other processes that have the
same device open.

``claim(ser, port)`` is called by the Position2Go driver and the anchor client right after they open a port:

* **Lock.** ``fcntl.flock(LOCK_EX | LOCK_NB)`` on the open descriptor (what pyserial's ``exclusive=True`` does),
  retried for up to ``LOCK_WAIT_S`` so that a holder that is just closing (a previous command exiting, an emulator
  ending its session, ``radar_hal.pty_server``) is waited for; then :class:`PortBusy`. The lock is advisory: it
  keeps mifly programs (and others that lock, e.g. pyserial with ``exclusive=True``, ModemManager) apart.
* **Other holders.** Where the OS tells — Linux, whose ``/proc/PID/fd`` lists every process's open files — a
  process other than this one that has the same device node open is a holder, lock or not (a serial terminal, a
  ``cat``): :class:`PortBusy` names it. Processes this one may not look into are skipped (best effort; run as the
  same user or root to see them all), and so is a process that also holds the pty's master when the port is a
  pseudo-terminal: that is the device end (an emulator), not a competing host. Elsewhere the look is skipped.

Only a local device path can be claimed: a pyserial URL (``socket://``, ``rfc2217://``, ``loop://``) or an object
without a file descriptor is used as given. Holders inside this process are seen only through the lock.
"""
from __future__ import annotations

import errno
import os
import re
import stat
import time

import serial

try:
    import fcntl
except ImportError:  # not POSIX: no advisory locks
    fcntl = None

#: How long a held lock is waited for before the port counts as busy, s.
LOCK_WAIT_S = 0.5
_LOCK_RETRY_S = 0.005
_PTS = re.compile(r"^/dev/pts/(\d+)$")
_PTMX = ("/dev/ptmx", "/dev/pts/ptmx")


class PortBusy(serial.SerialException):
    """Another program has the port: its lock, or (``holders``) processes ``(pid, name)`` that have it open.
    ``errno`` is EBUSY."""

    def __init__(self, port: str, detail: str, holders: tuple[tuple[int, str], ...] = ()):
        self.port, self.holders = port, tuple(holders)
        self.message = f"port {port} is busy: {detail}"
        super().__init__(errno.EBUSY, self.message)

    def __str__(self) -> str:
        return self.message


def device_path(port: str) -> str | None:
    """The character device ``port`` names (symlinks resolved), or None for a URL or anything else."""
    if not isinstance(port, str) or "://" in port:
        return None
    try:
        path = os.path.realpath(port)
        if stat.S_ISCHR(os.stat(path).st_mode):
            return path
    except (OSError, ValueError):
        pass
    return None


def _fileno(ser) -> int | None:
    get = getattr(ser, "fileno", None)
    if get is None:
        return None
    try:
        fd = get()
    except (OSError, ValueError, AttributeError):
        # no descriptor to lock: loop:// raises io.UnsupportedOperation (an OSError and a ValueError), an unopened
        # socket:// an AttributeError, a port not open PortNotOpenError (a SerialException, itself an OSError)
        return None
    return fd if isinstance(fd, int) and fd >= 0 else None


def _comm(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/comm", encoding="utf-8", errors="replace") as f:
            return f.read().strip() or "?"
    except OSError:
        return "?"


def _pty_index(pid: int, fd: str) -> int | None:
    try:
        with open(f"/proc/{pid}/fdinfo/{fd}", encoding="ascii", errors="replace") as f:
            for line in f:
                if line.startswith("tty-index:"):
                    return int(line.split(":", 1)[1])
    except (OSError, ValueError):
        pass
    return None


def other_holders(path: str, *, proc: str = "/proc") -> list[tuple[int, str]]:
    """``(pid, name)`` of every other process that has device ``path`` open, as far as ``proc`` tells (empty where
    there is no such file system). A process that also holds the master of pty ``path`` is the device end, left out."""
    if not os.path.isdir(os.path.join(proc, "self", "fd")):
        return []
    m = _PTS.match(path)
    pts_index = int(m.group(1)) if m else None
    me = os.getpid()
    found = []
    try:
        entries = list(os.scandir(proc))
    except OSError:
        return []
    for entry in entries:
        if not entry.name.isdigit() or int(entry.name) == me:
            continue
        pid = int(entry.name)
        fd_dir = os.path.join(proc, entry.name, "fd")
        try:
            fds = os.listdir(fd_dir)
        except OSError:  # gone meanwhile, or not ours to look into
            continue
        holds = device_end = False
        for fd in fds:
            try:
                target = os.readlink(os.path.join(fd_dir, fd))
            except OSError:
                continue
            if target == path:
                holds = True
            elif pts_index is not None and target in _PTMX and _pty_index(pid, fd) == pts_index:
                device_end = True
        if holds and not device_end:
            found.append((pid, _comm(pid)))
    return found


def _lock(fd: int, port: str, wait_s: float) -> None:
    attempts = max(1, int(wait_s / _LOCK_RETRY_S) + 1)  # counted, not timed: no clock can make this loop forever
    for attempt in range(attempts):
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            return
        except OSError as exc:
            if exc.errno not in (errno.EAGAIN, errno.EWOULDBLOCK, errno.EACCES):
                return  # locks not supported here (ENOLCK, EINVAL, ENOTSUP): go on without one
        if attempt + 1 < attempts:
            time.sleep(_LOCK_RETRY_S)
    raise PortBusy(port, "another program holds its lock (another mifly command, or a program that opened it "
                         "exclusively)")


def claim(ser, port: str, *, wait_s: float = LOCK_WAIT_S) -> None:
    """Claim the open port ``ser`` (opened from ``port``): lock it and look for other holders; PortBusy if another
    program has it. Does nothing for a URL or an object without a file descriptor. The lock goes with the
    descriptor (closing the port releases it)."""
    path = device_path(port)
    fd = _fileno(ser) if path is not None else None
    if fd is None:
        return
    if fcntl is not None:
        _lock(fd, port, wait_s)
    holders = other_holders(path)
    if holders:
        who = ", ".join(f"process {pid} ({name})" for pid, name in holders[:3])
        more = f" and {len(holders) - 3} more" if len(holders) > 3 else ""
        raise PortBusy(port, f"{path} is open in {who}{more}", tuple(holders))
