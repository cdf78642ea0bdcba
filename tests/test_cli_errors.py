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


def test_not_a_serial_port_is_one_code_for_radar_and_anchor(tmp_path, monkeypatch, capsys):
    """/dev/null used to give `radar info` exit 5 and `anchor info` exit 3 with a raw errno tuple."""
    from anchor_fw import client as anchor_client
    from mifly.cli.errors import EXIT_NOT_A_SERIAL_PORT, not_a_serial_port

    assert not_a_serial_port(str(tmp_path)) == "a directory"
    (tmp_path / "f").write_text("")
    assert not_a_serial_port(str(tmp_path / "f")) == "a regular file"
    assert not_a_serial_port("/dev/null").startswith("character device 1:3")
    assert not_a_serial_port("auto") is None and not_a_serial_port("socket://localhost:1") is None
    for group in ("radar", "anchor"):
        with pytest.raises(SystemExit) as exc:
            main([group, "info", str(tmp_path)])
        assert exc.value.code == EXIT_NOT_A_SERIAL_PORT
        assert capsys.readouterr().err.startswith(f"mifly: error: {tmp_path} is not a serial port (a directory)")

    def refuse(self):  # what pyserial says of a character device that is not a tty, past the up-front check
        raise anchor_client.AnchorError("cannot open loop://: Could not configure port: (25, 'Inappropriate ioctl "
                                        "for device')")
    monkeypatch.setattr(anchor_client.AnchorClient, "open", refuse)
    with pytest.raises(SystemExit) as exc:
        main(["anchor", "info", "loop://"])
    assert exc.value.code == EXIT_NOT_A_SERIAL_PORT
    assert capsys.readouterr().err == "mifly: error: loop:// is not a serial port: pass a board's port (`mifly anchor list`)\n"
