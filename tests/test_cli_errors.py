"""The shared CLI error path: one line on stderr whatever the user typed, long arguments shortened."""
import pytest

from mifly.cli.errors import MAX_ERROR_CHARS, shorten
from mifly.cli.main import main

HUGE = "x" * 100_000


def run(capsys, *argv):
    with pytest.raises(SystemExit) as exc:
        main(list(argv))
    out, err = capsys.readouterr()
    return exc.value.code, out, err


@pytest.mark.parametrize("argv", [
    ["anchor", "set", "/dev/null", "--h", HUGE],                   # click usage error quoting the value
    ["anchor", "info", "/nonexistent/" + HUGE],                    # a port that does not exist
    ["anchor", "plan", "--from-radar", "/nonexistent/" + HUGE],    # planner reading a radar
    ["anchor", "plan", "--grid-hz", HUGE],
    ["anchor", HUGE],                                              # unknown command
    ["anchor", "info", "sn:" + HUGE],
])
def test_huge_arguments_give_one_short_line(capsys, argv):
    rc, out, err = run(capsys, *argv)
    assert rc not in (0, None)
    assert err.count("\n") == 1, err[:500]
    assert len(err) <= MAX_ERROR_CHARS + 40, len(err)
    assert "Traceback" not in err
    assert "chars" in err          # says that something was left out


def test_shorten_keeps_short_text_and_marks_what_it_cut():
    assert shorten("no such port: /dev/ttyACM0") == "no such port: /dev/ttyACM0"
    text = shorten("bad value " + "y" * 5000 + " for --h")
    assert len(text) <= MAX_ERROR_CHARS and text.startswith("bad value yyy") and text.endswith("for --h")
    assert "chars]…" in text
    assert len(shorten("z" * 10_000)) <= MAX_ERROR_CHARS
