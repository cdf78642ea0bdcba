"""`mifly anchor` against the firmware emulator over a pseudo-terminal, and its error handling."""
import json
import os
import select
import signal
import subprocess
import sys

import pytest
import yaml

from anchor_fw.client import AnchorClient, AnchorReplyError


from anchor_cli_support import run


def test_set_save_reboot_read_back_verify(emu, capsys, tmp_path):
    rc, out, err = run(capsys, "set", emu.device, "--h", "40000", "--v", "66000", "--anchor-id", "7")
    assert rc == 0, err
    assert "confirmed, saved to flash" in out and "H: 40000 Hz (exact)" in out and "V: 66000 Hz (exact)" in out
    mod = emu.modulation()
    assert mod["H"]["enabled"] and mod["H"]["f_hz"] == 40e3 and mod["H"]["duty"] == pytest.approx(0.5, abs=1e-3)
    assert mod["V"]["enabled"] and mod["V"]["f_hz"] == 66e3 and mod["H"]["complementary"]

    rc, out, err = run(capsys, "reboot", emu.device)
    assert rc == 0, err
    assert "config source flash, outputs on" in out
    assert emu.boots == 2
    assert emu.modulation()["V"]["f_hz"] == 66e3          # fresh registers, restored from the emulated flash

    rc, out, _ = run(capsys, "get", emu.device, "--json")
    got = json.loads(out)
    assert rc == 0 and got["saved"] and got["active"] and got["settings"]["anchor_id"] == 7
    assert got["settings"]["channels"]["V"] == {"f_hz": 66000, "duty": 0.5, "enabled": True}

    rc, out, err = run(capsys, "verify", emu.device, "--h", "40000", "--v", "66000")
    assert rc == 0 and "confirmed" in out, err
    rc, _, err = run(capsys, "verify", emu.device, "--h", "40000", "--v", "67000", "--wait-s", "0.3")
    assert rc == 40 and err.count("\n") == 1 and "v_f_hz is 66000, want 67000" in err

    dump = tmp_path / "anchor.yaml"
    rc, _, _ = run(capsys, "dump", emu.device, "-o", str(dump))
    doc = yaml.safe_load(dump.read_text())
    assert rc == 0 and doc["status"]["config_source"] == "flash" and doc["source"]["port"] == emu.device
    doc["settings"]["channels"]["H"]["f_hz"] = 42000
    dump.write_text(yaml.safe_dump(doc))
    rc, out, err = run(capsys, "apply", emu.device, str(dump), "--force")
    assert rc == 0 and "H: 42000 Hz" in out, err
    rc, _, _ = run(capsys, "verify", emu.device, str(dump))
    assert rc == 0


def test_bad_value_gets_err_naming_the_field_and_nothing_changes(emu, capsys):
    assert run(capsys, "set", emu.device, "--h", "40000", "--v", "66000")[0] == 0
    with AnchorClient(emu.device) as c:
        before = (emu.modulation(), c.get())
        for fields, name in (({"h_f_hz": "40000", "v_duty": "1.5"}, "v_duty"), ({"v_f_hz": "12.34567"}, "v_f_hz"),
                             ({"sysclk_hz": "124999000"}, "sysclk_hz"), ({"h_f_hz": "0x10"}, "h_f_hz")):
            with pytest.raises(AnchorReplyError) as e:
                c.set(fields)
            assert e.value.code == "bad_value" and e.value.field == name
        assert c.get() == before[1]
    assert emu.modulation() == before[0]
    rc, _, err = run(capsys, "set", emu.device, "--sysclk-hz", "124999000", "--force")
    assert rc == 4 and err.count("\n") == 1 and "field=sysclk_hz" in err
    assert emu.modulation() == before[0]


def test_planner_refusal_and_force(emu, capsys):
    rc, _, err = run(capsys, "set", emu.device, "--h", "40000", "--v", "41000")
    assert rc == 6 and err.count("\n") == 1 and "--force" in err
    assert not emu.modulation()["H"]["enabled"]                     # nothing was written
    rc, out, err = run(capsys, "set", emu.device, "--h", "40000", "--v", "41000", "--force")
    assert rc == 0 and "warning (--force)" in err and emu.modulation()["V"]["f_hz"] == 41e3


@pytest.mark.parametrize("argv", [
    ["set", "/dev/null"],
    ["set", "PORT", "--h", "abc"],
    ["set", "PORT", "--h", "5"],
    ["set", "PORT", "--h", "40000", "--duty", "1.2"],
    ["set", "PORT", "--duty", "0.5", "--h-duty", "0.4"],
    ["info", "/nonexistent/tty"],
    ["info", "serial:NOPE"],
    ["verify", "/dev/null", "/nonexistent.yaml"],
    ["--timeout", "0", "info", "/dev/null"],
    ["frobnicate"],
])
def test_bad_input_is_one_line_on_stderr_without_traceback(capsys, argv):
    rc, out, err = run(capsys, *argv)
    assert rc not in (0, None)
    assert err.count("\n") == 1 and err.strip(), err
    assert "Traceback" not in err + out


def test_silent_port_times_out_with_exit_5(capsys, tmp_path):
    master, slave = os.openpty()
    try:
        rc, _, err = run(capsys, "--timeout", "0.2", "--retries", "0", "info", os.ttyname(slave))
    finally:
        os.close(master)
        os.close(slave)
    assert rc == 5 and err.count("\n") == 1 and "no reply" in err


def test_emulate_command_prints_device_first_and_stops_on_sigterm(tmp_path):
    mod_file = tmp_path / "mod.json"
    proc = subprocess.Popen([sys.executable, "-c", "from mifly.cli.main import main; main()", "anchor", "emulate",
                             "--flash-dir", str(tmp_path / "flash"), "--modulation-file", str(mod_file)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        ready, _, _ = select.select([proc.stdout], [], [], 30)
        assert ready, "emulator printed nothing"
        device = proc.stdout.readline().strip()
        assert os.path.exists(device)
        with AnchorClient(device, timeout_s=5) as c:
            assert c.identify()["board"] == "rp2040"
            c.set({"h_f_hz": "50000", "h_enabled": "1"})
            c.enable_outputs()
            status = c.status()
        assert status["h_achieved_hz"] == "50000"
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0
        assert json.loads(mod_file.read_text())["H"]["f_hz"] == 50e3
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
