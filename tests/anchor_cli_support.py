"""What the `mifly anchor` test modules share: the CLI run in-process (the emulator fixture ``emu`` is in
conftest.py)."""
import pytest

from mifly.cli.main import main


def run(capsys, *argv):
    """``mifly anchor ARGV…`` in-process: ``(exit code, stdout, stderr)``."""
    with pytest.raises(SystemExit) as exc:
        main(["anchor", *argv])
    out, err = capsys.readouterr()
    return exc.value.code, out, err
