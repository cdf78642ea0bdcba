"""Firmware and emulator fidelity: the config record is checked like SET, written canonically, replies carry no host
paths, and bytes sent after REBOOT are lost as on a real reset."""
import functools
import json
import os
import select
import tempfile
import zlib

import pytest
from hypothesis import given, settings, strategies as st

from anchor_fw.emulator import AnchorEmulator, load_firmware
from anchor_fw.fake_machine import FakeFlash, FakeMachine, FakeTime


def _firmware(flash):
    return load_firmware(FakeMachine(), FakeTime(monotonic_fn=lambda: 0.0), flash)


@pytest.fixture
def store_mod(tmp_path):
    return _firmware(FakeFlash(tmp_path / "scratch"))["config_store"]


def _record(body: bytes, seq: int = 1) -> bytes:
    return b"MIFLYCFG 1 %d %d %08x " % (seq, len(body), zlib.crc32(body)) + body + b"\n"


GOOD = (b'{"anchor_id": 1, "sysclk_hz": 0, "h": {"f_mhz": 40000000, "duty_ppm": 500000, "enabled": 1}, '
        b'"v": {"f_mhz": 66000000, "duty_ppm": 500000, "enabled": 1}}')


def test_good_record_decodes(store_mod):
    cfg, seq = store_mod.decode(_record(GOOD, 4))
    assert seq == 4 and cfg["h"]["f_mhz"] == 40_000_000 and cfg["anchor_id"] == 1


@pytest.mark.parametrize("sysclk", [200_000_000, 125_000_500, 133_000_001, 134_000_000, 47_000_000, 1])
def test_record_clock_is_checked_like_set(store_mod, sysclk):
    body = GOOD.replace(b'"sysclk_hz": 0', b'"sysclk_hz": %d' % sysclk)
    with pytest.raises(ValueError, match="sysclk_hz"):
        store_mod.decode(_record(body))


def test_record_clock_the_pll_makes_is_accepted(store_mod):
    body = GOOD.replace(b'"sysclk_hz": 0', b'"sysclk_hz": 120000000')
    assert store_mod.decode(_record(body))[0]["sysclk_hz"] == 120_000_000


@pytest.mark.parametrize("body", [
    GOOD[:-1] + b", }",                                               # trailing comma (MicroPython json takes it)
    GOOD.replace(b'"anchor_id": 1', b'"anchor_id": 01'),               # leading zero
    GOOD.replace(b'"anchor_id": 1, ', b'"anchor_id": 1 '),             # missing comma
    GOOD.replace(b'"anchor_id": 1', b'"anchor_id" 1'),                 # missing colon
    GOOD.replace(b'"anchor_id": 1', b'"anchor_id": 1, "anchor_id": 2'),  # duplicate key
    GOOD.replace(b'"anchor_id": 1', b'"anchor_id": 1, "extra": 0'),    # unknown key
    GOOD.replace(b'"enabled": 1}, "v"', b'"enabled": true}, "v"'),     # not 0/1
    GOOD.replace(b'"anchor_id": 1', b'"anchor_id": 1.0'),              # not an integer
    GOOD.replace(b'"anchor_id": 1', b'"anchor_id": -1'),
    GOOD + b" x",
    b"[1, 2]",
])
def test_record_structure_is_checked_explicitly(store_mod, body):
    with pytest.raises(ValueError):
        store_mod.decode(_record(body))


def test_records_are_canonical_whatever_the_dict_order(store_mod):
    cfg = store_mod.default_config()
    shuffled = {"v": dict(reversed(list(cfg["v"].items()))), "h": dict(reversed(list(cfg["h"].items()))),
                "sysclk_hz": cfg["sysclk_hz"], "anchor_id": cfg["anchor_id"]}
    assert store_mod.encode(shuffled, 3) == store_mod.encode(cfg, 3)
    rec = store_mod.encode(cfg, 3)
    assert rec == _record(rec.split(b" ", 5)[5][:-1], 3)
    assert store_mod.decode(rec) == (cfg, 3)


def _lines_until(fd, needle: bytes, timeout_s=10.0) -> bytes:
    buf = b""
    while needle not in buf:
        ready, _, _ = select.select([fd], [], [], timeout_s)
        assert ready, f"no {needle!r} in {buf!r}"
        buf += os.read(fd, 4096)
    return buf


def _reply(fd, req: bytes) -> bytes:
    buf = _lines_until(fd, req)
    while b"\n" not in buf[buf.index(req):]:
        buf += _lines_until(fd, b"\n")
    return buf


def test_host_paths_never_reach_replies(tmp_path):
    flash = tmp_path / "flash"
    flash.mkdir()
    (flash / "anchor.cfg").mkdir()          # unreadable "record"
    (flash / "anchor.tmp").mkdir()          # and the save cannot create its temporary file
    with AnchorEmulator(flash) as emu:
        assert emu.wait_booted(1, timeout_s=10)
        fd = os.open(emu.device, os.O_RDWR | os.O_NOCTTY)
        try:
            os.write(fd, b"req=1 SAVE\r\n")
            text = _reply(fd, b"req=1")
        finally:
            os.close(fd)
    assert b"code=flash_error" in text, text
    assert str(tmp_path).encode() not in text and b"/" not in text.split(b"code=flash_error")[1], text


def test_boot_warning_carries_no_host_path(tmp_path):
    flash = tmp_path / "flash"
    flash.mkdir()
    (flash / "anchor.cfg").mkdir()
    m, t = FakeMachine(), FakeTime(monotonic_fn=lambda: 0.0)
    fw = load_firmware(m, t, FakeFlash(flash))
    app = fw["anchor_app"].AnchorApp(fw["port"].Port(m, t), fw["config_store"].ConfigStore())
    out = []
    app.boot(out.append)
    assert "WARN code=config_corrupt" in "".join(out)
    assert str(tmp_path) not in "".join(out), out


def test_bytes_sent_after_reboot_are_dropped_like_a_real_reset(tmp_path):
    with AnchorEmulator(tmp_path / "flash") as emu:
        assert emu.wait_booted(1, timeout_s=10)
        fd = os.open(emu.device, os.O_RDWR | os.O_NOCTTY)
        try:
            os.write(fd, b"req=1 REBOOT\r\nreq=2 ID\r\nreq=3 GET\r\n")
            first = _lines_until(fd, b"req=1")
            assert emu.wait_booted(2, timeout_s=10)
            os.write(fd, b"req=4 ID\r\n")
            # on a loaded machine the first read can already hold the restarted firmware's READY: keep what came
            # after the REBOOT reply
            text = first[first.index(b"req=1"):] + _lines_until(fd, b"req=4")
        finally:
            os.close(fd)
    assert b"req=2" not in text and b"req=3" not in text, text
    assert b"READY" in text


ACCEPTED: list = []


@functools.lru_cache(maxsize=1)
def _store_module():
    # the pure functions only (parse_body, canonical_body): one load serves every example
    return _firmware(FakeFlash(tempfile.mkdtemp(prefix="mifly-store-")))["config_store"]


_KEYS = st.sampled_from(["h", "v", "anchor_id", "f_mhz", "a_b"])
_OBJECTS = st.dictionaries(_KEYS, st.recursive(st.integers(-10**6, 10**12),
                                               lambda kids: st.dictionaries(_KEYS, kids, max_size=3), max_leaves=6),
                           max_size=4)


@st.composite
def _near_json(draw):
    """A JSON object (random spacing), then maybe one character deleted or inserted."""
    sep = draw(st.sampled_from([(",", ":"), (", ", ": "), (" , ", " : ")]))
    text = json.dumps(draw(_OBJECTS), separators=sep)
    op = draw(st.sampled_from(["keep", "keep", "delete", "insert"]))
    i = draw(st.integers(0, len(text)))
    if op == "delete" and i < len(text):
        text = text[:i] + text[i + 1:]
    elif op == "insert":
        text = text[:i] + draw(st.sampled_from(list('{}":,0 -x'))) + text[i:]
    return text


@settings(max_examples=300, deadline=None)
@given(text=st.one_of(st.text(alphabet='{}":, 0123456789-abhv_', max_size=60), _near_json()))
def test_strict_parser_accepts_only_what_json_reads_the_same_way(text):
    mod = _store_module()
    try:
        got = mod.parse_body(text)
    except ValueError:
        return
    ACCEPTED.append(text)
    assert got == json.loads(text)           # never a reading plain JSON would disagree with
    assert isinstance(got, dict)


@settings(max_examples=100, deadline=None)
@given(anchor_id=st.integers(0, 255), f=st.integers(100_000, 1_000_000_000), duty=st.integers(50_000, 950_000),
       enabled=st.integers(0, 1), clock=st.sampled_from([0, 48_000_000, 120_000_000, 125_000_000, 133_000_000]))
def test_canonical_body_round_trips(anchor_id, f, duty, enabled, clock):
    mod = _store_module()
    cfg = {"anchor_id": anchor_id, "sysclk_hz": clock, "h": {"f_mhz": f, "duty_ppm": duty, "enabled": enabled},
           "v": {"f_mhz": f, "duty_ppm": duty, "enabled": 1 - enabled}}
    body = mod.canonical_body(cfg)
    assert mod.parse_body(body) == cfg and json.loads(body) == cfg


def test_the_parser_property_saw_accepted_bodies():
    # runs after the property (file order): it must have exercised acceptance, not only refusals
    assert any(t.strip() not in ("{}",) for t in ACCEPTED), ACCEPTED[:5]
