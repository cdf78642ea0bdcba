"""`mifly anchor plan`: text, JSON, refusals, bad input, --plot and --from-radar (emulated Position2Go)."""
import json

import pytest

from mifly.cli.main import main
from radar_hal.config import frame_format_adc_rate_hz


def run(argv, capsys):
    with pytest.raises(SystemExit) as info:
        main(argv)
    out, err = capsys.readouterr()
    return info.value.code, out, err


def assert_one_line_error(err):
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert lines[0].startswith("mifly: error: ")
    assert "Traceback" not in err


def test_text_plan_at_defaults(capsys):
    code, out, err = run(["anchor", "plan"], capsys)
    assert code == 0, err
    assert "anchor 0: f_H = 40.000 kHz, f_V = 66.000 kHz (RP2040 sysclk 118.800 MHz, exact)" in out
    assert "DC/clutter" in out and "A0.H" in out and "#" in out


def test_json_plan_exact_shape(capsys):
    code, out, err = run(["anchor", "plan", "--anchors", "1", "--max-range", "5", "--json"], capsys)
    assert code == 0, err
    d = json.loads(out)                         # stdout holds only the JSON
    assert set(d) == {"anchors", "radar", "guard_bins"}
    assert d["anchors"] == [{"id": 0, "f_h_hz": 40000.0, "f_v_hz": 66000.0}]
    assert d["guard_bins"] == 1.0
    assert d["radar"]["samples_per_chirp"] == 64


def test_json_plan_radar_options(capsys):
    code, out, err = run(["anchor", "plan", "--anchors", "2", "--samples", "128", "--guard-bins", "1.5", "--json"],
                         capsys)
    assert code == 0, err
    d = json.loads(out)
    assert len(d["anchors"]) == 2 and d["guard_bins"] == 1.5
    assert d["radar"]["samples_per_chirp"] == 128
    assert d["radar"]["sample_rate_hz"] == frame_format_adc_rate_hz(128, 300.0)  # what the board sets for 128
    freqs = [a[k] for a in d["anchors"] for k in ("f_h_hz", "f_v_hz")]
    assert len(set(freqs)) == 4


def test_bandwidth_option_changes_the_slope(capsys):
    code, out, err = run(["anchor", "plan", "--bandwidth-hz", "100e6", "--json"], capsys)
    assert code == 0, err
    r = json.loads(out)["radar"]
    assert r["bandwidth_hz"] == pytest.approx(100e6)
    assert r["f_lower_hz"] + r["f_upper_hz"] == pytest.approx(2 * 24.125e9)


def test_refusal_json_and_stderr(capsys):
    code, out, err = run(["anchor", "plan", "--anchors", "3", "--max-range", "8", "--json"], capsys)
    assert code == 6                            # no plan (3 is the missing-port code)
    d = json.loads(out)
    assert set(d) == {"error"} and d["error"].startswith("no plan: 3 anchors at 0.3–8 m")
    assert "it would work with" in d["error"]
    assert_one_line_error(err)


def test_refusal_text(capsys):
    code, out, err = run(["anchor", "plan", "--anchors", "2"], capsys)
    assert code == 6 and out == ""
    assert_one_line_error(err)
    assert "128 samples per chirp" in err


@pytest.mark.parametrize("argv, needle", [
    (["--anchors", "0"], "--anchors"),
    (["--max-range", "-1"], "--max-range"),
    (["--guard-bins", "-2"], "--guard-bins"),
    (["--duty", "1.5"], "--duty"),
    (["--grid-hz", "0"], "--grid-hz"),
    (["--bandwidth-hz", "300e6"], "invalid radar options"),
    (["--bandwidth-hz", "100e6", "--f-lower-hz", "24.05e9", "--f-upper-hz", "24.2e9"], "--bandwidth-hz"),
    (["--from-radar", "/dev/null", "--samples", "64"], "--from-radar cannot be combined"),
    (["--antialias", "--if-lowpass-hz", "1e5"], "--antialias"),
])
def test_bad_input_one_line_exit_2(argv, needle, capsys):
    code, out, err = run(["anchor", "plan", *argv], capsys)
    assert code == 2, err
    assert_one_line_error(err)
    assert needle in err


def test_bad_input_with_json_prints_error_object(capsys):
    code, out, err = run(["anchor", "plan", "--anchors", "0", "--json"], capsys)
    assert code == 2
    assert json.loads(out) == {"error": "--anchors must be an integer within 1…16, got 0"}


def test_plot_written(tmp_path, capsys):
    path = tmp_path / "plan.png"
    code, out, err = run(["anchor", "plan", "--plot", str(path), "--json"], capsys)
    assert code == 0, err
    json.loads(out)
    assert path.read_bytes()[:4] == b"\x89PNG"


def test_plot_unwritable(tmp_path, capsys):
    code, out, err = run(["anchor", "plan", "--plot", str(tmp_path / "no" / "such" / "dir.png")], capsys)
    assert code == 2  # the location is checked before the plan is searched (hw_docs/cli.md §3)
    assert_one_line_error(err)
    assert "--plot" in err and "cannot be written" in err


def test_antialias_changes_the_plan(capsys):
    code, out, err = run(["anchor", "plan", "--antialias", "--json"], capsys)
    assert code == 0, err
    a = json.loads(out)["anchors"][0]
    assert (a["f_h_hz"], a["f_v_hz"]) != (40000.0, 66000.0)     # the aliasing harmonics no longer constrain it


def test_from_radar_reads_the_emulated_board(capsys):
    from radar_hal.emulator import Position2GoEmulator
    from radar_hal.pty_server import PtyServer

    with PtyServer(Position2GoEmulator(seed=3)) as server:
        code, out, err = run(["anchor", "plan", "--from-radar", server.device_path, "--json"], capsys)
    assert code == 0, err
    r = json.loads(out)["radar"]
    assert r["samples_per_chirp"] == 64
    assert r["sample_rate_hz"] == pytest.approx(213_675)      # the boot ADC rate the firmware reports
    assert r["ramp_time_s"] == pytest.approx(300e-6)


def test_from_radar_unreachable_port(tmp_path, capsys):
    code, out, err = run(["anchor", "plan", "--from-radar", str(tmp_path / "ttyNOPE"), "--json"], capsys)
    assert code == 3                            # the missing-port code of every command
    assert "error" in json.loads(out)
    assert_one_line_error(err)
    assert "cannot read the chirp configuration" in err
