"""SIGINT and SIGTERM during `mifly radar capture`: the file is closed and readable, the summary printed, then
`mifly: interrupted` and exit 130 (hw_docs/cli.md §1, §2) — it used to exit 0."""
import json
import signal
import subprocess
import sys
import threading

import pytest

from radar_hal.emulator import Position2GoEmulator
from radar_hal.pty_server import PtyServer
from radar_hal.recording import RecordingReader


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_capture_interrupted_exits_130_with_the_file_closed(tmp_path, sig):
    path = tmp_path / "c.mcap"
    with PtyServer(Position2GoEmulator(seed=1)) as board:
        cmd = [sys.executable, "-c", "from mifly.cli.main import main; main()", "radar", "capture",
               board.device_path, "-o", str(path), "--seconds", "60", "--json"]
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        lines, started = [], threading.Event()

        def watch():
            for line in proc.stderr:
                lines.append(line.rstrip("\n"))
                if line.startswith("capturing:"):
                    started.set()
            started.set()
        reader = threading.Thread(target=watch, daemon=True)
        reader.start()
        try:
            assert started.wait(timeout=30) and proc.poll() is None, lines
            proc.send_signal(sig)
            out = proc.stdout.read()
            proc.wait(timeout=20)
            reader.join(timeout=20)
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
    assert proc.returncode == 130, lines
    errors = [ln for ln in lines if not ln.startswith("capturing:")]
    assert errors == ["mifly: interrupted"]
    summary = json.loads(out)
    assert summary["interrupted"] is True
    s = RecordingReader(path).summary()
    assert s.complete and s.frames["H"] == summary["frames"]
