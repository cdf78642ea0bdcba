"""The one rule for every file a ``mifly`` command writes (``-o``, ``--report``, ``--record``, ``--plot``, ``--save``,
``--modulation-file``), and the one way to write it atomically (hw_docs/cli.md §3).

:func:`check_output` runs **before any long work** (a solve, a simulation, opening a board) and decides what the
path is:

* ``-`` — stdout, where the command can print instead (``stdout_ok``); refused elsewhere.
* a new file — its directory must exist and accept a new file (probed by creating and removing one), else exit 2.
* an existing regular file — refused (exit 2) unless ``--overwrite``; replaced atomically with it.
* an existing character device or named pipe (``/dev/stdout``, ``/dev/null``, a FIFO) — written **in place**,
  never renamed over (a device node stays a device node); no ``--overwrite`` needed, nothing is replaced. Streamed
  outputs (recordings) refuse these: a recording must be a file.
* anything else (a directory, a block device, a socket, a dangling symbolic link) — refused, exit 2.

A symbolic link is followed: the file it points to is what is written, the link stays.

:func:`write_output` writes text or bytes; :func:`output_path` is a context manager yielding the path a path-based
writer (CSV, PNG, MCAP) should write to — a temporary sibling renamed into place when the block ends without an
error (a failed write leaves no half file and the old file untouched), or the device itself for an in-place target.
Just before the rename the target is checked again: a device node that appeared meanwhile is never renamed over.
"""
from __future__ import annotations

import errno
import os
import stat
import sys
import tempfile
from contextlib import contextmanager
from dataclasses import dataclass

from mifly.cli.errors import CliError

#: exit status of an output that is refused or cannot be created (bad input, hw_docs/cli.md §2).
EXIT_BAD_OUTPUT = 2
#: errno values that mean "this location is unusable" (exit 2) rather than "the write failed" (exit 1).
_BAD_PATH_ERRNOS = (errno.ENOENT, errno.EACCES, errno.EPERM, errno.ENOTDIR, errno.EISDIR, errno.EROFS, errno.ENAMETOOLONG,
                    errno.ELOOP)


@dataclass(frozen=True)
class Output:
    """A checked output: ``path`` as given, ``option`` that named it, ``kind`` one of ``stdout``, ``new``,
    ``replace``, ``in-place``, and ``real`` the path written (symbolic links resolved)."""

    path: str
    option: str
    kind: str
    real: str

    def written(self) -> "Output":
        """This output once this command has written it (a ``new`` file is then ours to replace again)."""
        return Output(self.path, self.option, "replace", self.real) if self.kind == "new" else self


def _fail(option: str, path: str, what: str, code: int = EXIT_BAD_OUTPUT):
    raise CliError(f"{option} {path} {what}", code)


def _probe_dir(folder: str, option: str, path: str) -> None:
    """The directory exists and accepts a new file (a probe file is created and removed), else CliError exit 2."""
    try:
        fd, probe = tempfile.mkstemp(prefix=".mifly-probe-", dir=folder)
    except OSError as exc:
        _fail(option, path, f"cannot be written: {exc.strerror or exc}")
    os.close(fd)
    os.unlink(probe)


def check_output(path, option: str, *, overwrite: bool = False, stdout_ok: bool = False,
                 stream: bool = False) -> Output:
    """Check the output ``path`` named by ``option`` before any work (the rules are in the module docstring).

    ``stream``: the writer streams into the file as it works (a recording), so devices and pipes are refused.
    Raises :class:`CliError` (exit 2) with one line naming the option and the path.
    """
    path = os.fspath(path)
    if path == "-":
        if stdout_ok:
            return Output(path, option, "stdout", "-")
        _fail(option, path, "is not a file name: this output cannot go to stdout, give a file")
    if not path:
        _fail(option, "''", "is not a file name")
    real = os.path.realpath(path)
    try:
        st = os.stat(path)   # through links, as the kernel does: /dev/stdout → /proc/self/fd/1 → a pipe or a tty
    except FileNotFoundError:
        if os.path.lexists(path):
            _fail(option, path, "is a symbolic link to a file that does not exist: remove it or choose another file")
        folder = os.path.dirname(real) or "."
        _probe_dir(folder, option, path)
        return Output(path, option, "new", real)
    except OSError as exc:
        _fail(option, path, f"cannot be written: {exc.strerror or exc}")
    mode = st.st_mode
    if stat.S_ISDIR(mode):
        _fail(option, path, "is a directory: give a file name")
    if stat.S_ISREG(mode):
        if not overwrite:
            _fail(option, path, "exists: choose another file or pass --overwrite")
        if stream:
            if not os.access(real, os.W_OK):
                _fail(option, path, "cannot be written: Permission denied")
        else:
            _probe_dir(os.path.dirname(real) or ".", option, path)
        return Output(path, option, "replace", real)
    if (stat.S_ISCHR(mode) or stat.S_ISFIFO(mode)) and not stream:
        if not os.access(path, os.W_OK):
            _fail(option, path, "cannot be written: Permission denied")
        return Output(path, option, "in-place", path)   # opened by its own name: the kernel follows the link
    kind = ("a character device or pipe (a recording must be a regular file)" if stream and
            (stat.S_ISCHR(mode) or stat.S_ISFIFO(mode)) else
            "a block device" if stat.S_ISBLK(mode) else "a socket" if stat.S_ISSOCK(mode) else "not a regular file")
    _fail(option, path, f"is {kind}: it is never written over; choose a file")


def refuse_inputs(out: Output, inputs, what: str = "an input of this command") -> None:
    """CliError (exit 2) when ``out`` is one of the files the command reads (``--overwrite`` would destroy it)."""
    if out.kind == "stdout":
        return
    for p in inputs:
        if p and os.path.exists(p) and os.path.realpath(p) == out.real:
            raise CliError(f"{out.option} {out.path} is {what} ({p}): write the output elsewhere", EXIT_BAD_OUTPUT)


def check_output_dir(path, option: str) -> str:
    """A directory for several outputs: created if missing, and probed for a new file (CliError exit 2 if it is not
    a directory or cannot take files). Returns the path; each file in it is then checked with :func:`check_output`."""
    path = os.fspath(path)
    if os.path.lexists(path) and not os.path.isdir(path):
        _fail(option, path, "exists and is not a directory")
    try:
        os.makedirs(path, exist_ok=True)
    except OSError as exc:
        _fail(option, path, f"cannot be created: {exc.strerror or exc}")
    _probe_dir(path, option, path)
    return path


def _write_error(out: Output, exc: OSError) -> CliError:
    code = EXIT_BAD_OUTPUT if exc.errno in _BAD_PATH_ERRNOS else 1
    return CliError(f"cannot write {out.option} {out.path}: {exc.strerror or exc}", code)


def _commit(out: Output, tmp: str) -> None:
    """Rename ``tmp`` over ``out.real`` unless the target has meanwhile become something other than a regular file."""
    try:
        st = os.lstat(out.real)
    except FileNotFoundError:
        st = None
    if st is not None and not stat.S_ISREG(st.st_mode):
        raise CliError(f"{out.option} {out.path} is no longer a regular file (something replaced it while this "
                       "command ran): nothing was written over it", EXIT_BAD_OUTPUT)
    if st is not None and out.kind == "new":
        raise CliError(f"{out.option} {out.path} was created by something else while this command ran: not "
                       "replaced (pass --overwrite to replace it)", EXIT_BAD_OUTPUT)
    os.replace(tmp, out.real)


def _mode_for(out: Output) -> int:
    if out.kind == "replace":
        try:
            return stat.S_IMODE(os.stat(out.real).st_mode)
        except OSError:
            pass
    umask = os.umask(0)
    os.umask(umask)
    return 0o666 & ~umask


@contextmanager
def output_path(out: Output):
    """Yield the path a path-based writer should write ``out`` to; commit it when the block ends without error.

    For ``new``/``replace``: a temporary file beside the target, fsynced and renamed into place on success and
    removed on failure. For ``in-place``: the device or pipe itself. ``stdout`` is not a path: ValueError.
    OSError inside the block or at the commit becomes a one-line CliError.
    """
    if out.kind == "stdout":
        raise ValueError(f"{out.option}: stdout is not a path; use write_output")
    if out.kind == "in-place":
        try:
            yield out.real
        except OSError as exc:
            raise _write_error(out, exc) from None
        return
    tmp = None
    try:
        fd, tmp = tempfile.mkstemp(prefix=".mifly-", suffix=os.path.splitext(out.real)[1],
                                   dir=os.path.dirname(out.real) or ".")
        os.fchmod(fd, _mode_for(out))
        os.close(fd)
        yield tmp
        fd = os.open(tmp, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
        _commit(out, tmp)
        tmp = None
    except OSError as exc:
        raise _write_error(out, exc) from None
    finally:
        if tmp is not None and os.path.lexists(tmp):
            os.unlink(tmp)


def write_output(out: Output, data) -> None:
    """Write ``data`` (str or bytes) to ``out``: stdout, in place, or atomically (see :func:`output_path`)."""
    blob = data.encode() if isinstance(data, str) else bytes(data)
    if out.kind == "stdout":
        stream = sys.stdout.buffer if hasattr(sys.stdout, "buffer") else None
        if stream is None:
            sys.stdout.write(blob.decode())
        else:
            sys.stdout.flush()
            stream.write(blob)
        sys.stdout.flush()
        return
    with output_path(out) as target:
        with open(target, "wb") as fh:
            fh.write(blob)
            fh.flush()


def write_file_atomic(path: str, text: str, option: str, *, overwrite: bool = True) -> None:
    """Check and write ``text`` to ``path`` in one call (for outputs already checked for existence)."""
    write_output(check_output(path, option, overwrite=overwrite), text)
