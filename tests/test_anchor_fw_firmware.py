"""Anchor firmware sources: MicroPython compatibility, the command protocol, the PWM outputs, a fuzzed parser."""
import ast
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from anchor_fw.emulator import FIRMWARE_DIR, FIRMWARE_MODULES, MICROPYTHON_MODULES, load_firmware
from anchor_fw.fake_machine import FakeFlash, FakeMachine, FakeTime

SOURCES = sorted(FIRMWARE_DIR.glob("*.py"))


def test_firmware_file_set_is_the_documented_one():
    assert sorted(p.stem for p in SOURCES) == sorted(FIRMWARE_MODULES)


@pytest.mark.parametrize("path", SOURCES, ids=lambda p: p.name)
def test_source_stays_within_micropython(path):
    text = path.read_text()
    tree = ast.parse(text, filename=str(path))
    compile(text, str(path), "exec")
    allowed = MICROPYTHON_MODULES | set(FIRMWARE_MODULES)
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                assert alias.name in allowed, f"{path.name}:{node.lineno} imports {alias.name}"
        elif isinstance(node, ast.ImportFrom):
            assert node.level == 0 and node.module in allowed, f"{path.name}:{node.lineno} imports {node.module}"
        elif isinstance(node, (ast.AnnAssign, ast.Match, ast.AsyncFunctionDef)):
            raise AssertionError(f"{path.name}:{node.lineno}: {type(node).__name__} is outside the subset used")
        elif isinstance(node, (ast.FunctionDef, ast.Lambda)):
            args = node.args
            for a in args.args + args.kwonlyargs + args.posonlyargs:
                assert a.annotation is None, f"{path.name}:{node.lineno}: annotation"
            if isinstance(node, ast.FunctionDef):
                assert node.returns is None, f"{path.name}:{node.lineno}: return annotation"
                assert not node.decorator_list, f"{path.name}:{node.lineno}: decorator"
        elif isinstance(node, ast.JoinedStr):
            raise AssertionError(f"{path.name}:{node.lineno}: f-string (use % formatting on the board)")
        elif isinstance(node, ast.Name) and node.id in ("dataclass", "typing", "__future__"):
            raise AssertionError(f"{path.name}:{node.lineno}: {node.id}")
    assert not re.search(r"\bfrom __future__\b", text)


MPY_CROSS = shutil.which("mpy-cross") or shutil.which("mpy-cross", path=str(Path(sys.executable).parent))


@pytest.mark.skipif(MPY_CROSS is None, reason="mpy-cross (MicroPython's own compiler, PyPI mpy-cross) not installed")
@pytest.mark.parametrize("path", SOURCES, ids=lambda p: p.name)
def test_micropython_compiler_accepts_source(path, tmp_path):
    out = tmp_path / (path.stem + ".mpy")
    proc = subprocess.run([MPY_CROSS, "-o", str(out), str(path)], capture_output=True, text=True, timeout=30)
    assert proc.returncode == 0, proc.stderr
    assert out.stat().st_size > 0


class Board:
    """The firmware modules on fake hardware, driven line by line."""

    def __init__(self, flash_dir):
        self.machine = FakeMachine()
        self.time = FakeTime(monotonic_fn=lambda: 0.0)
        self.flash = FakeFlash(flash_dir)
        self.fw = load_firmware(self.machine, self.time, self.flash)
        self.port = self.fw["port"].Port(self.machine, self.time)
        self.app = self.fw["anchor_app"].AnchorApp(self.port, self.fw["config_store"].ConfigStore())
        self.boot_lines = []
        self.app.boot(self.boot_lines.append)

    def ask(self, line: str) -> dict:
        reply = self.app.handle_line(line.encode())
        assert reply.endswith("\n") and reply.count("\n") == 1
        head, *rest = reply.split(" ")
        fields = {}
        for i, tok in enumerate(rest):
            k, _, v = tok.strip().partition("=")
            if k == "msg":
                fields["msg"] = " ".join([v] + rest[i + 1:]).strip()
                break
            fields[k] = v
        fields["_kind"] = head.strip()
        return fields


@pytest.fixture
def board(tmp_path):
    return Board(tmp_path / "flash")


def test_emulator_pin_map_matches_the_firmware(board):
    from anchor_fw.emulator import AMP_EN_GPIO, CHANNEL_GPIOS
    assert board.fw["port"].CHANNEL_PINS == {ch.lower(): pins for ch, pins in CHANNEL_GPIOS.items()}
    assert board.fw["port"].AMP_EN_PIN == AMP_EN_GPIO


def test_first_boot_is_safe_default_outputs_off(board):
    assert board.boot_lines[0].startswith("READY proto=1 ")
    assert "source=default" in board.boot_lines[0] and "outputs=off" in board.boot_lines[0]
    assert board.boot_lines[1].startswith("WARN code=config_missing")
    for a, b in ((2, 3), (4, 5)):
        wave = board.machine.channel_wave(a, b)
        assert not wave["modulating"] and wave["complementary"]
        assert wave["a"].level == 0 and wave["b"].level == 1
    assert board.machine.pin_wave(6).level == 0          # amplifier supply off


@pytest.mark.parametrize("f_h, f_v", [(60000, 100000), (40000, 80000), (50000, 60000), (100000, 40000),
                                      (80000, 50000)])
def test_set_applies_complementary_exact_pwm(board, f_h, f_v):
    r = board.ask(f"req=7 SET h_f_hz={f_h} v_f_hz={f_v} h_enabled=1 v_enabled=1")
    assert r["_kind"] == "OK" and r["req"] == "7" and r["active"] == "1" and r["saved"] == "0"
    assert r["h_exact"] == "1" and r["v_exact"] == "1" and r["outputs"] == "off"
    assert board.ask("ENABLE")["modulating"] == "h,v"
    sysclk = board.machine.freq()
    assert sysclk == int(r["sysclk_hz"])
    for (a, b), f in (((2, 3), f_h), ((4, 5), f_v)):
        wave = board.machine.channel_wave(a, b)
        s = board.machine.slices[a // 2]
        assert wave["modulating"] and wave["complementary"] and wave["f_hz"] == f
        assert abs(wave["duty"] - 0.5) <= 0.5 / (s.top + 1) + 1e-12   # an odd period cannot split in half
        assert s.invert_b and not s.invert_a and s.div_frac == 0
    assert board.machine.pin_wave(6).level == 1
    st_ = board.ask("STATUS")
    assert st_["h_running"] == "1" and st_["h_achieved_hz"] == str(f_h) and st_["v_achieved_hz"] == str(f_v)
    assert st_["h_exact"] == "1" and st_["source"] == "default"


def test_bad_value_names_the_field_and_changes_nothing(board):
    board.ask("SET h_f_hz=50000 h_enabled=1")
    board.ask("ENABLE")
    before = (board.ask("GET"), [vars(s).copy() for s in board.machine.slices], board.machine.freq())
    for line, field in (("SET v_f_hz=60000 h_duty=1.5", "h_duty"), ("SET h_f_hz=12.3456", "h_f_hz"),
                        ("SET v_f_hz=2000000", "v_f_hz"), ("SET anchor_id=300", "anchor_id"),
                        ("SET sysclk_hz=124999000", "sysclk_hz"), ("SET h_enabled=maybe", "h_enabled"),
                        ("SET colour=red", "colour"), ("SET h_f_hz=1 h_f_hz=2", "h_f_hz")):
        r = board.ask(line)
        assert r["_kind"] == "ERR" and r["field"] == field, (line, r)
    after = (board.ask("GET"), [vars(s).copy() for s in board.machine.slices], board.machine.freq())
    assert after == before


def test_staged_set_apply_and_save_flags(board):
    r = board.ask("SET h_f_hz=45000 apply=0")
    assert r["active"] == "0" and r["saved"] == "0"
    assert board.ask("GET")["h_f_hz"] == "45000"
    assert board.ask("SAVE")["saved"] == "1"
    assert board.ask("GET")["active"] == "0"
    r = board.ask("APPLY")
    assert r["active"] == "1" and r["saved"] == "1"


def test_saved_config_boots_with_outputs_on(tmp_path):
    b = Board(tmp_path / "flash")
    b.ask("SET h_f_hz=40000 v_f_hz=66000 h_enabled=1 v_enabled=1 anchor_id=3")
    assert b.ask("SAVE")["seq"] == "1"
    again = Board(tmp_path / "flash")
    assert "source=flash" in again.boot_lines[0] and "outputs=on" in again.boot_lines[0]
    assert len(again.boot_lines) == 1
    assert again.machine.channel_wave(2, 3)["f_hz"] == 40e3
    assert again.machine.channel_wave(4, 5)["f_hz"] == 66e3
    assert again.ask("ID")["anchor_id"] == "3"


def test_reboot_resets_through_machine(board):
    from anchor_fw.fake_machine import MachineReset
    chunks = iter([b"R", b"E", b"B", b"O", b"O", b"T", b"\n"])
    out = []
    with pytest.raises(MachineReset):
        board.app.serve(lambda n: next(chunks, b""), out.append)
    assert out == ["OK rebooting=1 unsaved=1\n"]      # the default configuration was never saved


@pytest.mark.parametrize("raw, code", [(b"x" * 300, "too_long"), (b"GET \x00", "bad_encoding"),
                                       (b"\xc3\xa9", "bad_encoding"), (b"=", "bad_syntax"),
                                       (b"req= GET", "bad_syntax"), (b"nope", "unknown_command"),
                                       (b"GET now=1", "unknown_field"), (b"SET", "bad_syntax")])
def test_malformed_lines_get_one_err(board, raw, code):
    out = []
    data = iter([bytes([b]) for b in raw + b"\r\n"])
    board.app.serve(lambda n: next(data, b""), out.append)
    assert len(out) == 1 and out[0].startswith("ERR ") and f"code={code}" in out[0]


def test_line_endings_and_blank_lines(board):
    out = []
    data = iter([bytes([b]) for b in b"ID\r\nID\rID\n\r\n   \nreq=a ID"])
    board.app.serve(lambda n: next(data, b""), out.append)
    assert len(out) == 3 and all(o.startswith("OK proto=1") for o in out)   # the unterminated last line waits


_tokens = st.one_of(
    st.sampled_from(["ID", "GET", "SET", "APPLY", "SAVE", "STATUS", "ENABLE", "DISABLE", "HELP", "set", "req=1",
                     "h_f_hz=50000", "v_f_hz=66000.5", "h_duty=0.3", "apply=0", "h_enabled=1", "sysclk_hz=auto",
                     "anchor_id=9", "=", "==", "req=", "x=y", "h_f_hz=-1", "sysclk_hz=120000000"]),
    st.text(alphabet=st.characters(min_codepoint=0x21, max_codepoint=0x7E), min_size=1, max_size=12),
)


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(lines=st.lists(st.one_of(st.lists(_tokens, max_size=6).map(" ".join).map(str.encode),
                                st.binary(max_size=40).map(lambda b: b.replace(b"\n", b"").replace(b"\r", b"")),
                                st.just(b"A" * 250)), min_size=1, max_size=8),
       eol=st.sampled_from([b"\n", b"\r\n", b"\r"]))
def test_fuzzed_lines_each_get_exactly_one_reply(tmp_path_factory, lines, eol):
    b = Board(tmp_path_factory.mktemp("flash"))
    stream = iter([bytes([x]) for x in eol.join(lines) + eol])
    out = []
    b.app.serve(lambda n: next(stream, b""), out.append)
    expected = sum(1 for line in lines if line.strip(b" \t") or len(line) > 200)
    assert len(out) == expected
    for reply in out:
        assert re.fullmatch(r"(OK|ERR)( [ -~]*)?\n", reply), reply
        assert "code=internal" not in reply, reply
    status = b.ask("STATUS")                                  # and the board still works afterwards
    assert status["_kind"] == "OK"
    for a, bb in ((2, 3), (4, 5)):
        assert b.machine.channel_wave(a, bb)["complementary"]
