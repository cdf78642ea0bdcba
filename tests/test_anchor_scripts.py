"""Quick-start scripts: a half-created .venv (no pip) is detected and repaired, not fatal.

The interpreters here are small stand-in scripts (a real ``python -m venv`` with pip takes ~20 s): ``good`` answers
``-m pip --version``, ``nopip`` does not, and the fake base ``python`` creates a ``.venv`` with either.
"""
import stat
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

GOOD = '#!/bin/sh\n[ "$1 $2" = "-m pip" ] && exit 0\nexit 3\n'
NOPIP = '#!/bin/sh\n[ "$1 $2" = "-m pip" ] && { echo "No module named pip" >&2; exit 1; }\nexit 3\n'


def _script(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    path.chmod(path.stat().st_mode | stat.S_IXUSR)


def _base_python(tmp_path: Path, makes: str) -> Path:
    """A fake interpreter whose `-m venv DIR` makes DIR/bin/python of kind `makes` and logs the call."""
    py = tmp_path / "base-python"
    body = GOOD if makes == "good" else NOPIP
    _script(py, f'#!/bin/sh\necho "$@" >> "{tmp_path}/calls"\n[ "$1 $2" = "-m venv" ] || exit 4\n'
                f'mkdir -p "$3/bin"\ncat > "$3/bin/python" <<\'X\'\n{body}X\nchmod +x "$3/bin/python"\n')
    return py


def _ensure(tmp_path: Path, py: Path):
    repo = tmp_path / "repo"
    repo.mkdir(exist_ok=True)
    return subprocess.run(["bash", "-c", f'set -euo pipefail; source "{ROOT}/scripts/venv.sh"; cd "{repo}"; '
                           f'PY="{py}" ensure_venv'], capture_output=True, text=True, timeout=60)


@pytest.mark.parametrize("script", ["demo.sh", "test.sh"])
def test_both_scripts_use_the_shared_venv_check(script):
    text = (ROOT / "scripts" / script).read_text()
    assert "scripts/venv.sh" in text and "ensure_venv" in text
    assert "[ -x .venv/bin/python ] ||" not in text         # the old check that trusted a half-created venv


def test_half_created_venv_is_rebuilt(tmp_path):
    _script(tmp_path / "repo/.venv/bin/python", NOPIP)
    proc = _ensure(tmp_path, _base_python(tmp_path, "good"))
    assert proc.returncode == 0, proc.stderr
    assert "no pip" in proc.stderr
    assert (tmp_path / "repo/.venv/bin/python").read_text() == GOOD
    assert (tmp_path / "calls").read_text().split() == ["-m", "venv", ".venv"]


def test_venv_without_python_is_rebuilt(tmp_path):
    (tmp_path / "repo/.venv/lib").mkdir(parents=True)
    proc = _ensure(tmp_path, _base_python(tmp_path, "good"))
    assert proc.returncode == 0 and "no working python" in proc.stderr, proc.stderr


def test_good_venv_is_kept(tmp_path):
    _script(tmp_path / "repo/.venv/bin/python", GOOD)
    (tmp_path / "repo/.venv/keep-me").write_text("x")
    proc = _ensure(tmp_path, _base_python(tmp_path, "good"))
    assert proc.returncode == 0, proc.stderr
    assert (tmp_path / "repo/.venv/keep-me").exists() and not (tmp_path / "calls").exists()


def test_interpreter_that_cannot_make_pip_fails_with_advice(tmp_path):
    proc = _ensure(tmp_path, _base_python(tmp_path, "nopip"))
    assert proc.returncode != 0
    assert "python3-venv" in proc.stderr
    assert not (tmp_path / "repo/.venv").exists()        # nothing half-made left behind
