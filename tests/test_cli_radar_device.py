"""`mifly radar info/capture/emulate` against emulated boards on pseudo-terminals, and their failure modes."""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading

import numpy as np
import pytest
import serial

from mifly.cli import radar_session as cli_radar
from mifly.cli.radar_emulate import _BoardTiming
from radar_hal.driver import Position2Go
from radar_hal.emulator import Position2GoEmulator
from radar_hal.pty_server import PtyServer
from radar_hal import recording
from radar_hal.recording import RecordingReader, RecordingWriter, record

from test_cli_radar import assert_one_line_error, run

FAST = ["--timeout-s", "0.3", "--deaf-timeout-s", "0.2"]


@pytest.fixture
def board():
    with PtyServer(Position2GoEmulator(seed=1)) as server:
        yield server


def test_info_json_and_text(board, capsys):
    code, out, err = run(["radar", "info", board.device_path, "--json"], capsys)
    assert code == 0, err
    cfg = json.loads(out)
    assert cfg["port"] == board.device_path
    assert cfg["firmware_info"]["description"].startswith("Position2Go")
    assert cfg["frame_format"]["chirps_per_frame"] == 16 and cfg["endpoints"]["RBAS"] == 1
    assert cfg["min_frame_interval_s"] == pytest.approx(0.011) and cfg["chirp_duration_s"] == pytest.approx(300e-6)
    code, out, err = run(["radar", "info", board.device_path], capsys)
    assert code == 0 and "firmware: major=1, minor=1" in out and "min frame interval s: 0.011" in out


def test_capture_json_summary_and_recording(board, tmp_path, capsys):
    path = tmp_path / "cap.mcap"
    code, out, err = run(["radar", "capture", board.device_path, "-o", str(path), "--seconds", "0.4", "--json",
                          "--frame-interval-ms", "20", "--name", "V"], capsys)
    assert code == 0, err
    summary = json.loads(out)  # stdout holds exactly this object
    assert set(summary) == {"frames", "dropped", "seconds", "file", "interrupted"} and not summary["interrupted"]
    assert summary["file"] == str(path) and 0.4 <= summary["seconds"] < 2.0
    assert 5 <= summary["frames"] <= 40
    assert "capturing:" in err  # the progress line went to stderr
    r = RecordingReader(path)
    assert set(r.radars) == {"V"} and r.radars["V"]["frame_interval_s"] == pytest.approx(0.02)
    assert r.radars["V"]["firmware_info"]["major"] == 1
    frames = list(r.frames())
    assert len(frames) == summary["frames"]
    assert all(f.frame.codes.shape == (16, 2, 2, 64) for f in frames)
    s = r.summary()
    assert s.complete and s.end["frames"]["V"] == summary["frames"]
    assert s.end["stats"]["V"]["dropped"] == summary["dropped"]


def test_capture_text_summary(board, tmp_path, capsys):
    code, out, err = run(["radar", "capture", board.device_path, "-o", str(tmp_path / "c.mcap"), "--seconds",
                          "0.2"], capsys)
    assert code == 0 and out.startswith("captured ") and "dropped" in out


def test_capture_strictly_one_request_at_a_time(board, tmp_path, capsys):
    path = tmp_path / "c0.mcap"
    code, out, err = run(["radar", "capture", board.device_path, "-o", str(path), "--seconds", "0.3", "--json",
                          "--frame-interval-ms", "20", "--pipeline-depth", "0"], capsys)
    assert code == 0, err
    summary = json.loads(out)
    assert summary["frames"] >= 3 and len(list(RecordingReader(path).frames())) == summary["frames"]


def test_capture_interval_below_minimum_is_refused(board, tmp_path, capsys):
    code, out, err = run(["radar", "capture", board.device_path, "-o", str(tmp_path / "c.mcap"), "--seconds", "1",
                          "--frame-interval-ms", "5"], capsys)
    assert_one_line_error(code, out, err, "below the board's minimum 11 ms", 2)


def test_recording_replays_exactly_what_the_driver_delivered(board, tmp_path):
    live = []

    class Tap:
        """Wraps the driver so the test sees every StreamedFrame handed to the writer."""

        def __init__(self, drv):
            self.drv = drv

        def start(self, callback, frame_interval_s=None):
            self.drv.start(lambda sf: (live.append(sf), callback(sf)), frame_interval_s=frame_interval_s)

        def __getattr__(self, name):
            return getattr(self.drv, name)

    path = tmp_path / "live.mcap"
    with Position2Go(board.device_path) as p:
        with RecordingWriter(path, radars={"H": {}}) as w:
            result = record(w, {"H": Tap(p)}, seconds=0.3, frame_interval_s=0.015)
    assert result.frames["H"] == len(live) > 5
    replay = list(RecordingReader(path).frames())
    assert len(replay) == len(live)
    for sf, rf in zip(live, replay):
        assert rf.payload == sf.payload and rf.arrival_s == sf.arrival_s
        assert rf.frame.frame_number == sf.frame.frame_number and rf.frame.timestamp_s == sf.frame.timestamp_s
        assert rf.frame.rx_mask == sf.frame.rx_mask
        assert rf.frame.codes.dtype == sf.frame.codes.dtype and np.array_equal(rf.frame.codes, sf.frame.codes)


# --- failures: one line, nonzero, no traceback ------------------------------------------------------------------------
@pytest.mark.parametrize("cmd", [["info"], ["capture", "-o", "OUT", "--seconds", "1"]])
def test_no_such_port(tmp_path, capsys, cmd):
    argv = ["radar", cmd[0], str(tmp_path / "ttyNOPE"), *[str(tmp_path / "o.mcap") if c == "OUT" else c
                                                          for c in cmd[1:]]]
    assert_one_line_error(*run(argv, capsys), "no such port", cli_radar.EXIT_NO_PORT)


def test_port_busy(board, capsys):
    holder = serial.Serial(board.device_path, exclusive=True)
    try:
        assert_one_line_error(*run(["radar", "info", board.device_path], capsys), "busy", cli_radar.EXIT_BUSY)
    finally:
        holder.close()


class PtyPeer:
    """A pseudo-terminal whose far end is a tiny fake device: ``respond(bytes) -> bytes`` (None = silent)."""

    def __init__(self, tmp_path, respond):
        self.master, self.slave = os.openpty()
        import tty
        tty.setraw(self.slave)
        self.path = str(tmp_path / "ttyFAKE")
        os.symlink(os.ttyname(self.slave), self.path)
        self.respond = respond
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self.loop, daemon=True)
        self.thread.start()

    def loop(self):
        import select
        while not self.stop.is_set():
            r, _, _ = select.select([self.master], [], [], 0.05)
            if r:
                try:
                    data = os.read(self.master, 4096)
                except OSError:
                    return
                reply = self.respond(data) if self.respond else None
                if reply:
                    os.write(self.master, reply)

    def close(self):
        self.stop.set()
        self.thread.join(timeout=5)
        os.close(self.master)
        os.close(self.slave)


@pytest.mark.parametrize("respond, name", [
    (None, "silent"),
    (lambda data: data, "echo"),                                  # answers every request with the request itself
    (lambda data: b"OK\r\nAT+CGMI\r\n" * 3, "modem"),              # a serial device speaking another protocol
])
def test_not_a_position2go(tmp_path, capsys, respond, name):
    peer = PtyPeer(tmp_path, respond)
    try:
        code, out, err = run(["radar", "info", peer.path, *FAST], capsys)
    finally:
        peer.close()
    # a note announces the silent wait a confused board needs; the error itself is one line
    notes = [line for line in err.strip().splitlines() if line.startswith("mifly: note:")]
    assert len(notes) <= 1
    err = "\n".join(line for line in err.strip().splitlines() if not line.startswith("mifly: note:")) + "\n"
    assert_one_line_error(code, out, err, "not a Position2Go", cli_radar.EXIT_NOT_P2G)


def test_unexpected_firmware_answer(tmp_path, capsys):
    emu = Position2GoEmulator(seed=2)
    rbas = emu.handlers["RBAS"]
    emu.handlers["RBAS"] = lambda ep, p: 0xFFFF if p[:1] == b"\x22" else rbas(ep, p)  # rejects get-device-info
    with PtyServer(emu) as server:
        code, out, err = run(["radar", "info", server.device_path, *FAST], capsys)
    assert_one_line_error(code, out, err, "unexpected firmware answer", cli_radar.EXIT_FIRMWARE)
    assert "0xFFFF" in err


def test_unwritable_output_is_one_line(board, tmp_path, capsys):
    argv = ["radar", "capture", board.device_path, "-o", str(tmp_path / "no" / "dir" / "c.mcap"), "--seconds", "1"]
    assert_one_line_error(*run(argv, capsys), "cannot be written: No such file or directory", 2)


# --- emulate (a real subprocess: signals, stdout lines) ---------------------------------------------------------------
def test_emulate_prints_paths_serves_and_stops_on_sigterm(tmp_path):
    cmd = [sys.executable, "-c", "from mifly.cli.main import main; main()", "radar", "emulate", "--count", "2",
           "--seed", "3", "--link-latency-ms", "30", "--link-bytes-per-s", "1e6", "--clock-drift-ppm", "20",
           "--clock-drift-ppm", "-35", "--readout-ms", "0.5"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        paths = []
        got = threading.Event()

        def read():
            for line in proc.stdout:
                paths.append(line.strip())
                if len(paths) == 2:
                    break
            got.set()
        threading.Thread(target=read, daemon=True).start()
        assert got.wait(timeout=30) and len(paths) == 2, proc.stderr.read() if proc.poll() is not None else paths
        frames = {}
        for name, path in zip("HV", paths):
            with Position2Go(path, timeout_s=2.0) as p:
                t = p._clock()
                p.frame_format()  # the reply comes through the board process's link: 30 ms and more
                assert p._clock() - t >= 0.030
                it = p.stream()
                frames[name] = [next(it) for _ in range(3)]
                it.close()
        # H and V come from the simulator's two radars: same shape, different content
        assert frames["H"][0].frame.codes.shape == frames["V"][0].frame.codes.shape == (16, 2, 2, 64)
        assert not np.array_equal(frames["H"][0].frame.codes, frames["V"][0].frame.codes)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0
        assert not any(os.path.exists(p) for p in paths)
        assert "Traceback" not in proc.stderr.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_emulate_timing_options_map_to_each_board(capsys):
    timing = _BoardTiming(0.5, (20.0, -35.0), 1e6, 1.0, 2.0)
    assert timing.emulator_kwargs(1) == {"readout_s": 0.0005, "clock_drift_ppm": -35.0, "link_bytes_per_s": 1e6,
                                         "link_latency_s": 0.001, "link_jitter_s": 0.002}
    assert _BoardTiming(clock_drift_ppm=(7.0,)).emulator_kwargs(1)["clock_drift_ppm"] == 7.0
    argv = ["radar", "emulate", "--count", "2", "--clock-drift-ppm", "1", "--clock-drift-ppm", "2",
            "--clock-drift-ppm", "3"]
    assert_one_line_error(*run(argv, capsys), "--clock-drift-ppm", 2)


def test_capture_refuses_to_overwrite_unless_asked(board, tmp_path, capsys):
    path = tmp_path / "c.mcap"
    path.write_bytes(b"precious")
    argv = ["radar", "capture", board.device_path, "-o", str(path), "--seconds", "0.1"]
    assert_one_line_error(*run(argv, capsys), "exists", 2)
    assert path.read_bytes() == b"precious"
    code, out, err = run(argv + ["--overwrite", "--json"], capsys)
    assert code == 0 and json.loads(out)["frames"] >= 1


def test_capture_ctrl_c_stops_early_and_closes_the_recording(board, tmp_path):
    path = tmp_path / "c.mcap"
    cmd = [sys.executable, "-c", "from mifly.cli.main import main; main()", "radar", "capture", board.device_path,
           "-o", str(path), "--seconds", "60", "--json"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        started = threading.Event()
        err_lines = []

        def watch():
            for line in proc.stderr:
                err_lines.append(line)
                if line.startswith("capturing:"):
                    started.set()
            started.set()
        threading.Thread(target=watch, daemon=True).start()
        assert started.wait(timeout=30) and proc.poll() is None, err_lines
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 130, err_lines  # hw_docs/cli.md §1: interrupted
    summary = json.loads(out)
    assert summary["frames"] >= 1 and summary["seconds"] < 30
    s = RecordingReader(path).summary()
    assert s.complete and s.frames["H"] == summary["frames"]
    assert not any("Traceback" in line for line in err_lines)


def _emulate(args):
    """Start `mifly radar emulate ARGS`; return (process, device paths) once it printed one path per board."""
    count = int(args[args.index("--count") + 1]) if "--count" in args else 1
    cmd = [sys.executable, "-c", "from mifly.cli.main import main; main()", "radar", "emulate"] + args
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    paths, got = [], threading.Event()

    def read():
        for line in proc.stdout:
            paths.append(line.strip())
            if len(paths) == count:
                break
        got.set()
    threading.Thread(target=read, daemon=True).start()
    got.wait(timeout=30)
    return proc, paths


def _stop(proc):
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


def test_emulate_exposes_the_firmware_generation_and_uncertain_points():
    proc, paths = _emulate(["--count", "2", "--frames", "noise", "--firmware", "1.0.3", "--reset-hook", "reboot",
                            "--no-fft-info"])
    try:
        assert len(paths) == 2, proc.stderr.read() if proc.poll() is not None else paths
        for path in paths:  # both per-board processes got the options
            with Position2Go(path, timeout_s=2.0) as p:
                assert (p.firmware_info().major, p.firmware_info().minor, p.firmware_info().build) == (1, 0, 3)
                assert sorted(p.endpoints) == ["RADX", "RBAS", "RCAL", "RFMC", "RIND", "RP2G"]
    finally:
        _stop(proc)


@pytest.mark.parametrize("args, text", [(["--firmware", "one"], "firmware must be"),
                                        (["--endpoints", "6", "--doppler-build", "--firmware", "bad"], "firmware")])
def test_emulate_refuses_bad_device_options_in_one_line(args, text):
    proc, _ = _emulate(args)
    try:
        assert proc.wait(timeout=20) == 2
        err = proc.stderr.read().strip().splitlines()
        assert len(err) == 1 and text in err[0] and "Traceback" not in err[0]
    finally:
        _stop(proc)


@pytest.mark.parametrize("args, text", [(["--seconds", "nan"], "--seconds"), (["--seconds", "inf"], "--seconds"),
                                        (["--seconds", "1", "--frame-interval-ms", "nan"], "--frame-interval-ms"),
                                        (["--seconds", "1", "--timeout-s", "nan"], "--timeout-s")])
def test_capture_refuses_nan_and_infinity_before_touching_the_board(board, tmp_path, capsys, args, text):
    path = tmp_path / "c.mcap"
    code, out, err = run(["radar", "capture", board.device_path, "-o", str(path)] + args, capsys)
    assert_one_line_error(code, out, err, text, 2)
    assert "finite number" in err and not path.exists()


def test_capture_into_proc_is_refused_as_bad_output_before_the_board_is_opened(tmp_path, capsys):
    code, out, err = run(["radar", "capture", "/dev/nonexistent-radar", "-o", "/proc/x", "--seconds", "1"], capsys)
    assert_one_line_error(code, out, err, "-o /proc/x cannot be written", 2)


def test_capture_on_a_full_disk_blames_the_file_not_the_radar(board, tmp_path, capsys, monkeypatch):
    import errno as errno_

    real = recording.RecordingWriter.write_frame
    calls = {"n": 0}

    def full(self, *a, **kw):
        calls["n"] += 1
        if calls["n"] > 3:
            raise OSError(errno_.ENOSPC, "No space left on device")
        return real(self, *a, **kw)
    monkeypatch.setattr(recording.RecordingWriter, "write_frame", full)
    path = tmp_path / "c.mcap"
    code, out, err = run(["radar", "capture", board.device_path, "-o", str(path), "--seconds", "5"], capsys)
    last = err.strip().splitlines()[-1]  # after the progress lines
    assert code == 1 and out == "" and last.startswith("mifly: error: cannot write") and "Traceback" not in err
    assert "No space left on device" in last and "3 frame(s) recorded before it failed" in last
    assert RecordingReader(path).summary().frames["H"] == 3


def test_two_radars_into_one_recording(tmp_path, capsys):
    from radar_hal.pty_server import PtyServer

    with PtyServer(Position2GoEmulator(deaf_timeout_s=0.2, seed=1)) as a, \
            PtyServer(Position2GoEmulator(deaf_timeout_s=0.2, seed=2)) as b:
        path = tmp_path / "two.mcap"
        code, out, err = run(["radar", "capture", "--radar", f"H={a.device_path}", "--radar", f"V={b.device_path}",
                              "-o", str(path), "--seconds", "0.5", "--json"], capsys)
        assert code == 0, err
        s = json.loads(out)
        assert set(s["frames"]) == {"H", "V"} and min(s["frames"].values()) >= 3 and set(s["dropped"]) == {"H", "V"}
        r = RecordingReader(path)
        assert set(r.radars) == {"H", "V"}
        assert r.summary().frames == s["frames"]
        code, out, err = run(["radar", "capture", "--radar", f"H={a.device_path}", "--radar", f"V={a.device_path}",
                              "-o", str(tmp_path / "x.mcap"), "--seconds", "0.5"], capsys)
        assert_one_line_error(code, out, err, "given for two radars", 2)
        code, out, err = run(["radar", "capture", a.device_path, "--radar", f"V={b.device_path}",
                              "-o", str(tmp_path / "x.mcap"), "--seconds", "0.5"], capsys)
        assert_one_line_error(code, out, err, "not both", 2)


def test_configure_sets_verifies_saves_and_capture_applies_it(board, tmp_path, capsys):
    saved = tmp_path / "chirp.yaml"
    code, out, err = run(["radar", "configure", board.device_path, "--samples", "32", "--chirps", "8",
                          "--rx-spacing-mm", "5.0", "--pga-level", "3", "--save", str(saved), "--json"], capsys)
    assert code == 0, err
    doc = json.loads(out)
    c = doc["chirp_config"]
    assert (c["samples_per_chirp"], c["chirps_per_frame"], c["rx_spacing_m"]) == (32, 8, 0.005)
    assert doc["pga_level"] == 3 and saved.exists()
    code, out, err = run(["radar", "configure", board.device_path, "--save", str(saved)], capsys)
    assert_one_line_error(code, out, err, "exists", 2)
    path = tmp_path / "c.mcap"
    code, out, err = run(["radar", "capture", board.device_path, "-o", str(path), "--seconds", "0.3",
                          "--chirp-config", str(saved), "--json"], capsys)
    assert code == 0, err
    cfg = RecordingReader(path).radars["H"]
    assert cfg["chirp_config"]["rx_spacing_m"] == 0.005 and cfg["frame_format"]["samples_per_chirp"] == 32
    frames = list(RecordingReader(path).frames())
    assert frames and frames[0].frame.codes.shape == (8, 2, 2, 32)
    code, out, err = run(["radar", "configure", board.device_path, "--chirps", "0"], capsys)
    assert code == 2 and "--chirps" in err


def test_capture_json_ctrl_c_says_interrupted_and_sigterm_closes_the_file(board, tmp_path):
    for sig in (signal.SIGINT, signal.SIGTERM):
        path = tmp_path / f"c{int(sig)}.mcap"
        cmd = [sys.executable, "-c", "from mifly.cli.main import main; main()", "radar", "capture",
               board.device_path, "-o", str(path), "--seconds", "60", "--json"]
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            started = threading.Event()

            def watch():
                for line in proc.stderr:
                    if line.startswith("capturing:"):
                        started.set()
                started.set()
            threading.Thread(target=watch, daemon=True).start()
            assert started.wait(timeout=30) and proc.poll() is None
            proc.send_signal(sig)
            out, _ = proc.communicate(timeout=20)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
        assert proc.returncode == 130  # hw_docs/cli.md §1: interrupted, whichever signal
        summary = json.loads(out)
        assert summary["interrupted"] is True and summary["seconds"] < 30
        s = RecordingReader(path).summary()
        assert s.complete and s.frames["H"] == summary["frames"]


def test_a_silent_port_says_it_waits_and_how_long_it_really_took(capsys):
    import re
    import tty
    master, slave = os.openpty()  # a serial port on which nothing ever answers
    tty.setraw(slave)
    try:
        code, out, err = run(["radar", "info", os.ttyname(slave), "--timeout-s", "0.2", "--deaf-timeout-s", "0.3"],
                             capsys)
    finally:
        os.close(master)
        os.close(slave)
    lines = err.strip().splitlines()
    assert code == cli_radar.EXIT_NOT_P2G and out == ""
    assert lines[0].startswith("mifly: note:") and "ignores input" in lines[0] and "waiting 0.3 s" in lines[0]
    took = float(re.search(r"no valid reply in ([0-9.]+) s", lines[-1]).group(1))
    assert took >= 0.3 and lines[-1].startswith("mifly: error:") and len(lines) == 2
