"""User-facing CLI errors: one short line on stderr, a distinct exit code per kind (hw_docs/cli.md)."""
from __future__ import annotations

#: an error line's message is at most this long; longer ones (a 100 kB argument echoed back) are shortened.
MAX_ERROR_CHARS = 300
#: a single word (argument, path, value) longer than this is cut in its middle.
MAX_WORD_CHARS = 80


class CliError(Exception):
    """A failure the user can act on; ``exit_code`` is the process exit status (default 1)."""

    def __init__(self, message: str, exit_code: int = 1):
        super().__init__(message)
        self.exit_code = exit_code

    @staticmethod
    def describe(exc: BaseException) -> str:
        text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        if isinstance(exc, (CliError, ValueError)):
            return shorten(text)
        return shorten(f"{type(exc).__name__}: {text}")


def _cut(word: str, keep: int) -> str:
    head = keep * 2 // 3
    tail = keep - head
    return f"{word[:head]}…[{len(word) - head - tail} chars]…{word[len(word) - tail:]}"


def shorten(text: str, limit: int = MAX_ERROR_CHARS) -> str:
    """``text`` on one line of at most ``limit`` characters; what is cut out is replaced by ``…[N chars]…``."""
    text = " ".join(str(text).split())
    if len(text) <= limit:
        return text
    words = [_cut(w, MAX_WORD_CHARS) if len(w) > MAX_WORD_CHARS else w for w in text.split(" ")]
    text = " ".join(words)
    if len(text) <= limit:
        return text
    return _cut(text, limit - 20)


#: exit status of a command stopped by SIGINT or SIGTERM (after closing what it wrote): ``mifly: interrupted``.
EXIT_INTERRUPTED = 130

#: exit status of a PORT that exists but is not a serial port (a file, a directory, /dev/null, /dev/urandom), for
#: ``mifly radar`` and ``mifly anchor`` alike (hw_docs/cli.md §2): the same code as a device that does not answer
#: like the expected board.
EXIT_NOT_A_SERIAL_PORT = 5


def _tty_majors() -> set[int] | None:
    """Major device numbers of the kernel's tty drivers (/proc/tty/drivers), None where the OS does not say."""
    try:
        with open("/proc/tty/drivers", encoding="ascii", errors="replace") as fh:
            lines = fh.read().splitlines()
    except OSError:
        return None
    majors = set()
    for line in lines:
        parts = line.split()
        if len(parts) >= 4 and parts[-3].isdigit():
            majors.add(int(parts[-3]))
    return majors or None


def not_a_serial_port(port: str) -> str | None:
    """Why the local path ``port`` is not a serial port (a regular file, a directory, a character device no tty
    driver owns, as /dev/null), or None if it may be one (or is not a local path: ``auto``, ``sn:…``, a URL)."""
    import os
    import stat

    if "://" in port or ":" in port.split("/")[0] or not os.path.exists(port):
        return None
    try:
        st = os.stat(port)
    except OSError:
        return None
    if stat.S_ISDIR(st.st_mode):
        return "a directory"
    if stat.S_ISREG(st.st_mode):
        return "a regular file"
    if not stat.S_ISCHR(st.st_mode):
        return "not a character device"
    majors = _tty_majors()
    if majors is not None and os.major(st.st_rdev) not in majors:
        return f"character device {os.major(st.st_rdev)}:{os.minor(st.st_rdev)}, which no tty driver owns"
    return None


def refuse_non_serial_port(port: str, hint: str) -> None:
    """CliError (exit :data:`EXIT_NOT_A_SERIAL_PORT`) if ``port`` exists but is not a serial port; ``hint`` names
    the command that lists the boards."""
    why = not_a_serial_port(port)
    if why is not None:
        raise CliError(f"{port} is not a serial port ({why}): pass a board's port ({hint})", EXIT_NOT_A_SERIAL_PORT)


def exit_code_for(exc: BaseException) -> int:
    if isinstance(exc, CliError):
        return exc.exit_code
    if isinstance(exc, ValueError):
        return 2
    return 1
