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


def refuse_existing(path: str, overwrite: bool, option: str) -> None:
    """An existing file is replaced only with ``--overwrite`` (exit 2). The whole rule for outputs — devices and
    pipes never renamed over, the location probed before the work, the atomic write — is
    :func:`mifly.cli.outputs.check_output`, which new code uses instead."""
    import os

    if path != "-" and os.path.lexists(path) and not overwrite:
        raise CliError(f"{option} {path} exists: choose another file or pass --overwrite", 2)


def exit_code_for(exc: BaseException) -> int:
    if isinstance(exc, CliError):
        return exc.exit_code
    if isinstance(exc, ValueError):
        return 2
    return 1
