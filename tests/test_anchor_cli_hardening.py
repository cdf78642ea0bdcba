"""`mifly anchor` under hostile input (hw_docs/cli.md, hostile-input table): each case one line, a documented code."""
import json
import os
import subprocess
import sys

import pytest

from anchor_fw.client import AnchorClient
from mifly.cli.main import main


from anchor_cli_support import run


def one_line(err):
    assert err.count("\n") == 1 and err.startswith("mifly: "), err
    assert "Traceback" not in err
    return err


# --- item 7: emulate with an unusable modulation file or flash directory -------------------------------------

@pytest.mark.parametrize("opt, value, needle", [
    ("--modulation-file", "/proc/x", "--modulation-file"),
    ("--modulation-file", "/nonexistent/dir/mod.json", "--modulation-file"),
    ("--flash-dir", "/proc/x", "--flash-dir"),
])
def test_emulate_refuses_unusable_files_before_serving(tmp_path, opt, value, needle):
    argv = [sys.executable, "-c", "from mifly.cli.main import main; main()", "anchor", "emulate", opt, value]
    if opt != "--flash-dir":
        argv += ["--flash-dir", str(tmp_path / "flash")]
    proc = subprocess.run(argv, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert proc.stdout == ""                      # no device path: nothing was served
    one_line(proc.stderr)
    assert needle in proc.stderr and value in proc.stderr


# --- item 11: what is stored, and the planner judging the duty the PWM really makes ---------------------------

def test_duty_within_rounding_of_half_is_planned_as_the_achieved_duty(emu, capsys):
    rc, out, err = run(capsys, "set", emu.device, "--h", "40000", "--v", "66000", "--duty", "0.5000001")
    assert rc == 0, err
    assert "duty 0.5000001 is stored as 0.5" in err
    assert emu.modulation()["H"]["duty"] == 0.5


def test_frequency_rounded_to_millihertz_says_what_was_stored(emu, capsys):
    rc, out, err = run(capsys, "set", emu.device, "--h", "40000.0006", "--v", "66000", "--force")
    assert rc == 0, err
    assert "--h 40000.0006 Hz is stored as 40000.001 Hz" in err and "1 mHz" in err
    assert "H: 40000 Hz (NOT exact: 40000.001 Hz requested" in out


# --- item 12: negative or non-finite durations -------------------------------------------------------------------

@pytest.mark.parametrize("argv", [
    ["reboot", "PORT", "--reconnect-timeout", "-1"],
    ["reboot", "PORT", "--wait-s", "-1"],
    ["verify", "PORT", "--wait-s", "-1"],
    ["verify", "PORT", "--timeout-s", "-1"],
    ["set", "PORT", "--h", "40000", "--verify-timeout", "-1"],
    ["set", "PORT", "--h", "40000", "--wait-s", "nan"],
    ["apply", "PORT", "f.yaml", "--wait-s", "0"],
    ["info", "PORT", "--timeout-s", "inf"],
    ["--timeout-s", "-0.5", "info", "PORT"],
])
def test_bad_durations_are_refused_before_any_port_is_opened(capsys, argv):
    rc, out, err = run(capsys, *argv)
    assert rc == 2, err
    one_line(err)
    assert "seconds" in err


# --- item 13: plan --from-radar on a missing port -----------------------------------------------------------

def test_plan_from_missing_radar_port_is_the_missing_port_code(tmp_path, capsys):
    rc, out, err = run(capsys, "plan", "--from-radar", str(tmp_path / "nope"))
    assert rc == 3, err
    one_line(err)
    assert "no such port" in err


def test_no_plan_is_no_longer_the_missing_port_code(capsys):
    rc, out, err = run(capsys, "plan", "--anchors", "3", "--max-range", "8")
    assert rc == 6, err


# --- item 14: one overwrite rule -----------------------------------------------------------------------------

def test_dump_refuses_to_overwrite_without_the_flag(emu, capsys, tmp_path):
    path = tmp_path / "a.yaml"
    path.write_text("precious\n")
    rc, out, err = run(capsys, "dump", emu.device, "-o", str(path))
    assert rc == 2 and "--overwrite" in one_line(err)
    assert path.read_text() == "precious\n"
    rc, out, err = run(capsys, "dump", emu.device, "-o", str(path), "--overwrite")
    assert rc == 0, err
    assert "settings:" in path.read_text()


def test_plot_refuses_to_overwrite_without_the_flag(capsys, tmp_path):
    path = tmp_path / "p.png"
    path.write_bytes(b"precious")
    rc, out, err = run(capsys, "plan", "--plot", str(path))
    assert rc == 2 and "--overwrite" in one_line(err)
    assert path.read_bytes() == b"precious"
    rc, out, err = run(capsys, "plan", "--plot", str(path), "--overwrite")
    assert rc == 0, err
    assert path.read_bytes()[:4] == b"\x89PNG"


# --- item 20: one port syntax, one timeout name, --json everywhere, typed info -----------------------------

def test_sn_port_syntax_reaches_discovery(capsys):
    rc, out, err = run(capsys, "info", "sn:NOSUCHSERIAL")
    assert rc == 3
    assert "serial number NOSUCHSERIAL" in one_line(err)


def test_json_on_every_reporting_command(emu, capsys, tmp_path):
    rc, out, err = run(capsys, "set", emu.device, "--h", "40000", "--v", "66000", "--json")
    assert rc == 0, err
    d = json.loads(out)
    assert d["confirmed"] is True and d["saved"] is True and d["port"] == emu.device
    assert d["channels"]["H"] == {"running": True, "achieved_hz": 40000.0, "achieved_duty": 0.5, "exact": True}
    assert d["settings"]["channels"]["V"]["f_hz"] == 66000

    rc, out, err = run(capsys, "verify", emu.device, "--h", "40000", "--v", "66000", "--json")
    assert rc == 0, err
    d = json.loads(out)
    assert d["confirmed"] is True and d["mismatches"] == [] and d["attempts"] >= 1

    rc, out, err = run(capsys, "verify", emu.device, "--h", "40000", "--v", "67000", "--wait-s", "0.2", "--json")
    assert rc == 40
    d = json.loads(out)
    assert d["confirmed"] is False and any("67000" in m for m in d["mismatches"])
    one_line(err)

    rc, out, err = run(capsys, "outputs", emu.device, "off", "--json")
    assert rc == 0 and json.loads(out) == {"port": emu.device, "outputs": "off", "modulating": []}
    rc, out, err = run(capsys, "outputs", emu.device, "on", "--json")
    assert json.loads(out)["modulating"] == ["H", "V"]

    rc, out, err = run(capsys, "reboot", emu.device, "--json", "--wait-s", "20")
    assert rc == 0, err
    d = json.loads(out)
    assert d["id"]["anchor_id"] == 0 and d["id"]["proto"] == 1 and d["source"] == "flash" and d["outputs"] == "on"

    plan = tmp_path / "plan.json"
    plan.write_text(json.dumps({"anchors": [{"id": 0, "f_h_hz": 40000.0, "f_v_hz": 66000.0}]}))
    rc, out, err = run(capsys, "apply", emu.device, "--plan", str(plan), "--json")
    assert rc == 0, err
    assert json.loads(out)["confirmed"] is True


def test_info_json_values_are_typed(emu, capsys):
    assert run(capsys, "set", emu.device, "--h", "40000", "--v", "66000")[0] == 0
    rc, out, err = run(capsys, "info", emu.device, "--json")
    assert rc == 0, err
    d = json.loads(out)
    s = d["status"]
    assert s["sysclk_hz"] == 118_800_000 and isinstance(s["uptime_ms"], int)
    assert s["h_achieved_hz"] == 40000.0 and s["h_achieved_duty"] == 0.5
    assert s["h_running"] is True and s["saved"] is True and s["outputs"] == "on"
    assert d["id"]["proto"] == 1 and d["id"]["anchor_id"] == 0 and d["id"]["uid"] == "e6614103e7452d2f"


def test_per_command_timeout_option_and_deprecated_aliases(emu, capsys):
    rc, out, err = run(capsys, "info", emu.device, "--timeout-s", "2")
    assert rc == 0, err
    rc, out, err = run(capsys, "--timeout", "2", "info", emu.device)
    assert rc == 0, err
    rc, out, err = run(capsys, "reboot", emu.device, "--reconnect-timeout", "20")
    assert rc == 0, err
    with pytest.raises(SystemExit):
        main(["anchor", "reboot", "--help"])
    help_text = capsys.readouterr().out
    assert "--wait-s" in help_text and "--reconnect-timeout" not in help_text


# --- item 21: plan → provisioning ------------------------------------------------------------------------------

def test_apply_plan_writes_the_chosen_anchor(emu, capsys, tmp_path):
    rc, out, err = run(capsys, "plan", "--anchors", "2", "--samples", "128", "--json")
    assert rc == 0, err
    plan = json.loads(out)
    path = tmp_path / "plan.json"
    path.write_text(out)
    rc, out, err = run(capsys, "apply", emu.device, "--plan", str(path))
    assert rc == 2 and "--anchor-id" in one_line(err)          # two anchors: which one?
    rc, out, err = run(capsys, "apply", emu.device, "--plan", str(path), "--anchor-id", "1", "--samples", "128")
    assert rc == 0, err
    want = plan["anchors"][1]
    mod = emu.modulation()
    assert mod["H"]["f_hz"] == pytest.approx(want["f_h_hz"], abs=2e-3)
    assert mod["V"]["f_hz"] == pytest.approx(want["f_v_hz"], abs=2e-3)
    with AnchorClient(emu.device) as c:
        assert c.get()["anchor_id"] == "1"
    rc, out, err = run(capsys, "apply", emu.device, "--plan", str(path), "--anchor-id", "5")
    assert rc == 2 and "anchor 5" in one_line(err)


@pytest.mark.parametrize("text, needle", [
    ("not json", "not JSON"),
    ('{"anchors": []}', "no anchors"),
    ('{"anchors": [{"id": 0, "f_h_hz": "x", "f_v_hz": 1}]}', "f_h_hz"),
    ('{"error": "no plan: ..."}', "no plan"),
])
def test_apply_plan_refuses_bad_plans(capsys, tmp_path, text, needle):
    path = tmp_path / "plan.json"
    path.write_text(text)
    rc, out, err = run(capsys, "apply", "/dev/null", "--plan", str(path))
    assert rc == 2
    assert needle in one_line(err)


def test_apply_needs_exactly_one_of_file_and_plan(capsys, tmp_path):
    rc, out, err = run(capsys, "apply", "/dev/null")
    assert rc == 2 and "--plan" in one_line(err)


def test_plan_calls_exact_only_what_the_firmware_calls_exact(emu, capsys):
    from anchor_fw.planner import plan as make_plan
    from radar_hal.config import ChirpConfig

    p = make_plan(1, 5.0, radar=ChirpConfig(), grid_hz=20000 / 3)    # 73.333 kHz lies on this grid
    a = p.anchors[0]
    for f in (a.f_h_hz, a.f_v_hz):
        rc, out, err = run(capsys, "set", emu.device, "--h", f"{f:.3f}", "--force", "--json")
        assert rc == 0, err
        fw_exact = json.loads(out)["channels"]["H"]["exact"]
        assert not (a.exact and not fw_exact), (f, a)
    from anchor_fw.planner.search import _anchor_pwm
    assert not _anchor_pwm(40000.0, 220000 / 3, 0.5).exact      # 73.333 kHz: the firmware never calls it exact


def test_dump_on_a_full_disk_leaves_no_file(emu, capsys, tmp_path, monkeypatch):
    import errno

    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(os, "fsync", full)
    path = tmp_path / "a.yaml"
    rc, out, err = run(capsys, "dump", emu.device, "-o", str(path))
    assert rc == 1 and "No space left" in one_line(err)
    assert not path.exists() and os.listdir(tmp_path) == ["flash"]      # no empty file, no temporary left
