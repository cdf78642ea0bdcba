"""Anchor configuration record: CRC, encode/decode, and power loss at every write step of a save."""
import zlib

import pytest
from hypothesis import given, settings, strategies as st

from anchor_fw.emulator import load_firmware
from anchor_fw.fake_machine import FakeFlash, FakeMachine, FakeTime, PowerLoss


def _firmware(flash):
    return load_firmware(FakeMachine(), FakeTime(monotonic_fn=lambda: 0.0), flash)


@pytest.fixture
def store_mod(tmp_path):
    return _firmware(FakeFlash(tmp_path / "scratch"))["config_store"]


def _cfg(store_mod, f_h_mhz=40_000_000, f_v_mhz=66_000_000, anchor_id=1, enabled=1):
    cfg = store_mod.default_config()
    cfg["anchor_id"] = anchor_id
    cfg["h"].update(f_mhz=f_h_mhz, enabled=enabled)
    cfg["v"].update(f_mhz=f_v_mhz, enabled=enabled)
    return cfg


@given(data=st.binary(max_size=300))
def test_crc32_matches_zlib(tmp_path_factory, data):
    mod = _firmware(FakeFlash(tmp_path_factory.mktemp("f")))["config_store"]
    assert mod.crc32(data) == zlib.crc32(data)


@settings(max_examples=60, deadline=None)
@given(f_h=st.integers(100_000, 1_000_000_000), f_v=st.integers(100_000, 1_000_000_000),
       duty=st.integers(50_000, 950_000), anchor_id=st.integers(0, 255), seq=st.integers(0, 10**9),
       flip=st.integers(0, 10_000), bit=st.integers(0, 7))
def test_record_roundtrip_and_any_bit_flip_is_caught(tmp_path_factory, f_h, f_v, duty, anchor_id, seq, flip, bit):
    mod = _firmware(FakeFlash(tmp_path_factory.mktemp("f")))["config_store"]
    cfg = _cfg(mod, f_h, f_v, anchor_id)
    cfg["h"]["duty_ppm"] = duty
    rec = mod.encode(cfg, seq)
    assert mod.decode(rec) == (cfg, seq)
    bad = bytearray(rec)
    bad[flip % len(bad)] ^= 1 << bit
    try:
        got = mod.decode(bytes(bad))
    except ValueError:
        return
    # a flip the record cannot reject must not change what it means (e.g. inside a digit of the seq field
    # only the seq can change, which load() treats as a newer/older counter, never as settings)
    assert got[0] == cfg


@pytest.mark.parametrize("cut", [0, 1, 10, -2, -1])
def test_truncated_record_is_rejected(store_mod, cut):
    rec = store_mod.encode(_cfg(store_mod), 3)
    with pytest.raises(ValueError):
        store_mod.decode(rec[:cut] if cut else b"")


def test_decode_refuses_valid_crc_with_invalid_settings(store_mod):
    cfg = _cfg(store_mod)
    cfg["h"]["f_mhz"] = 5        # 5 mHz: outside the firmware's range
    with pytest.raises(ValueError, match="h_f_hz"):
        store_mod.decode(store_mod.encode(cfg, 1))


def _save_steps(tmp_path, atomic):
    """Number of write steps one save takes on a flash that already holds a record."""
    flash = FakeFlash(tmp_path / "count", atomic_rename=atomic)
    mod = _firmware(flash)["config_store"]
    store = mod.ConfigStore()
    store.save(_cfg(mod, anchor_id=1))
    before = flash.steps
    store.save(_cfg(mod, anchor_id=2))
    return flash.steps - before


@pytest.mark.parametrize("atomic", [True, False], ids=["littlefs-rename", "remove-then-rename"])
def test_power_loss_at_every_write_step_keeps_old_or_new(tmp_path, atomic):
    steps = _save_steps(tmp_path, atomic)
    assert steps >= 5
    outcomes = set()
    for k in range(1, steps + 1):
        flash = FakeFlash(tmp_path / f"cut{k}", atomic_rename=atomic)
        mod = _firmware(flash)["config_store"]
        old, new = _cfg(mod, anchor_id=1), _cfg(mod, 50_000_000, 80_000_000, anchor_id=2)
        mod.ConfigStore().save(old)
        store = mod.ConfigStore()
        store.load()
        flash.arm_power_loss(k)
        with pytest.raises(PowerLoss):
            store.save(new)
        flash.power_cycle()
        booted = _firmware(flash)["config_store"]     # a fresh boot: new RAM, same flash
        cfg, source, detail = booted.ConfigStore().load()
        assert source in ("flash", "flash_recovered"), (k, source, detail)
        assert cfg in (old, new), (k, cfg)
        outcomes.add(cfg["anchor_id"])
        # and the next save after the power loss works and wins
        again = booted.ConfigStore()
        again.load()
        third = _cfg(mod, 60_000_000, 90_000_000, anchor_id=3)
        again.save(third)
        assert booted.ConfigStore().load()[0] == third
    assert outcomes == {1, 2}      # cuts early keep the old record, cuts late the new one


def test_completed_save_survives_and_seq_grows(tmp_path):
    flash = FakeFlash(tmp_path / "f")
    mod = _firmware(flash)["config_store"]
    store = mod.ConfigStore()
    assert store.load()[1] == "default"
    assert [store.save(_cfg(mod, anchor_id=i)) for i in (1, 2, 3)] == [1, 2, 3]
    fresh = mod.ConfigStore()
    cfg, source, _ = fresh.load()
    assert source == "flash" and cfg["anchor_id"] == 3 and fresh.seq == 3
    assert sorted(flash.os.listdir()) == ["anchor.cfg"]


def _boot(flash_dir):
    machine = FakeMachine()
    t = FakeTime(monotonic_fn=lambda: 0.0)
    fw = load_firmware(machine, t, FakeFlash(flash_dir))
    app = fw["anchor_app"].AnchorApp(fw["port"].Port(machine, t), fw["config_store"].ConfigStore())
    lines = []
    app.boot(lines.append)
    return app, machine, lines


@pytest.mark.parametrize("damage", ["garbage", "flip", "truncate", "empty"])
def test_corrupt_record_boots_safe_default_outputs_off_and_says_so(tmp_path, damage):
    flash_dir = tmp_path / "flash"
    app, _, _ = _boot(flash_dir)
    app.handle_line(b"SET h_f_hz=50000 v_f_hz=70000 h_enabled=1 v_enabled=1")
    assert "OK" in app.handle_line(b"SAVE")
    path = flash_dir / "anchor.cfg"
    data = bytearray(path.read_bytes())
    if damage == "garbage":
        data = bytearray(b"\x00\xff" * 40)
    elif damage == "flip":
        data[len(data) // 2] ^= 0x04
    elif damage == "truncate":
        data = data[: len(data) - 7]
    else:
        data = bytearray()
    path.write_bytes(bytes(data))
    app2, machine, lines = _boot(flash_dir)
    assert "source=default_corrupt" in lines[0] and "outputs=off" in lines[0]
    assert lines[1].startswith("WARN code=config_corrupt") and "outputs off" in lines[1]
    for a, b in ((2, 3), (4, 5)):
        assert not machine.channel_wave(a, b)["modulating"]
    assert machine.pin_wave(6).level == 0
    assert "source=default_corrupt" in app2.handle_line(b"STATUS")


def test_complete_temporary_record_is_recovered_when_live_one_is_gone(tmp_path):
    flash_dir = tmp_path / "flash"
    app, _, _ = _boot(flash_dir)
    app.handle_line(b"SET h_f_hz=50000 h_enabled=1 anchor_id=4")
    app.handle_line(b"SAVE")
    (flash_dir / "anchor.cfg").rename(flash_dir / "anchor.tmp")   # as a remove-then-rename cut between the two
    app2, machine, lines = _boot(flash_dir)
    assert "source=flash_recovered" in lines[0] and "outputs=on" in lines[0]
    assert lines[1].startswith("WARN code=config_recovered")
    assert machine.channel_wave(2, 3)["f_hz"] == 50e3
