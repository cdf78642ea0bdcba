"""User-facing CLI errors: one line on stderr, a distinct exit code per kind."""
from __future__ import annotations


class CliError(Exception):
    """A failure the user can act on; ``exit_code`` is the process exit status (default 1)."""

    def __init__(self, message: str, exit_code: int = 1):
        super().__init__(message)
        self.exit_code = exit_code

    @staticmethod
    def describe(exc: BaseException) -> str:
        text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        if isinstance(exc, (CliError, ValueError)):
            return text
        return f"{type(exc).__name__}: {text}"


def exit_code_for(exc: BaseException) -> int:
    if isinstance(exc, CliError):
        return exc.exit_code
    if isinstance(exc, ValueError):
        return 2
    return 1
