"""hw_docs/cli.md §5 is the documented answer to hostile input: run every row of its anchor, radar and files
tables."""
import json
import re
import shlex
from pathlib import Path

import pytest

from anchor_fw.emulator import AnchorEmulator
from mifly.cli.main import main

DOC = Path(__file__).resolve().parents[1] / "hw_docs" / "cli.md"
ROW = re.compile(r"^\| `(?P<cmd>[^`]+)` \| (?P<input>[^|]+) \| (?P<code>\d+) \| `` (?P<err>.*?) ?`` \|$")


def _rows(section: str):
    text = DOC.read_text()
    body = text.split(f"<!-- hostile-table: {section} -->")[1].split(f"<!-- end hostile-table: {section} -->")[0]
    rows = [ROW.match(line) for line in body.splitlines() if line.startswith("| `")]
    assert rows and all(rows), "malformed row in hw_docs/cli.md"
    return [(m["cmd"], int(m["code"]), m["err"]) for m in rows]


ROWS = _rows("anchor")
RADAR_ROWS = _rows("radar")
FILE_ROWS = _rows("files")


@pytest.fixture(scope="module")
def places(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("hostile")
    emu = AnchorEmulator(tmp / "flash")
    emu.start()
    assert emu.wait_booted(1, timeout_s=10)
    (tmp / "existing").write_text("keep")
    (tmp / "dir").mkdir()
    (tmp / "plan2.json").write_text(json.dumps({"anchors": [{"id": 0, "f_h_hz": 40000.0, "f_v_hz": 146666.7},
                                                            {"id": 1, "f_h_hz": 66666.7, "f_v_hz": 173333.3}]}))
    (tmp / "refusal.json").write_text(json.dumps({"error": "no plan: 2 anchors at 0.3–5 m ..."}))
    yield {"APORT": emu.device, "NOFILE": str(tmp / "nope"), "EXISTING": str(tmp / "existing"),
           "HUGE": "x" * 100_000, "PLAN2": str(tmp / "plan2.json"), "REFUSAL": str(tmp / "refusal.json"),
           "DIR": str(tmp / "dir")}
    emu.stop()


@pytest.mark.parametrize("cmd, code, err", ROWS, ids=[r[0][:60] for r in ROWS])
def test_documented_row(places, capsys, cmd, code, err):
    argv = [places.get(a, a) for a in shlex.split(cmd)]
    assert argv[0] == "mifly"
    with pytest.raises(SystemExit) as exc:
        main(argv[1:])
    _, got = capsys.readouterr()
    first = got.strip().splitlines()[0] if got.strip() else ""
    for name, value in places.items():
        if name != "HUGE":
            first = first.replace(value, name)
    assert exc.value.code == code, got
    if err.endswith("…"):
        assert first.startswith(err[:-1]), first
    else:
        assert first == err
    if code != 0:
        assert got.count("\n") == 1 and "Traceback" not in got


@pytest.fixture(scope="module")
def radar_places(tmp_path_factory):
    from radar_hal import recording
    from radar_hal.emulator import Position2GoEmulator
    from radar_hal.pty_server import PtyServer
    from radar_hal.protocol import encode_frame_message

    tmp = tmp_path_factory.mktemp("hostile-radar")
    damaged = tmp / "damaged.mcap"
    rng = __import__("numpy").random.default_rng(1)
    with recording.RecordingWriter(damaged, radars={"H": {}, "V": {}}) as w:
        for i in range(30):
            w.write_frame("HV"[i % 2], encode_frame_message(i, rng.integers(0, 4096, (2, 2, 2, 32), dtype="uint16")),
                          10.0 + 0.01 * i, i // 2)
    data = bytearray(damaged.read_bytes())
    data[data.find(b'"payload"', len(data) // 3) + 40] ^= 1
    damaged.write_bytes(bytes(data))
    (tmp / "empty.mcap").write_bytes(b"")
    (tmp / "magic.mcap").write_bytes(recording.MCAP_MAGIC)
    (tmp / "existing").write_text("keep")
    with PtyServer(Position2GoEmulator(deaf_timeout_s=0.2)) as srv:
        yield {"PORT": srv.device_path, "OUT": str(tmp / "out.mcap"), "DAMAGED": str(damaged),
               "EMPTY": str(tmp / "empty.mcap"), "MAGICONLY": str(tmp / "magic.mcap"),
               "EXISTING": str(tmp / "existing"), "NOFILE": str(tmp / "nope"), "HUGE": "x" * 100_000}


@pytest.mark.parametrize("cmd, code, err", RADAR_ROWS, ids=[r[0][:60] for r in RADAR_ROWS])
def test_documented_radar_row(radar_places, capsys, cmd, code, err):
    argv = [radar_places.get(a, a) for a in shlex.split(cmd)]
    with pytest.raises(SystemExit) as exc:
        main(argv[1:])
    _, got = capsys.readouterr()
    lines = [line for line in got.strip().splitlines() if not line.startswith("capturing:")]
    first = lines[0] if lines else ""
    for name, value in radar_places.items():
        if name != "HUGE":
            first = first.replace(value, name)
    assert exc.value.code == code, got
    if err.endswith("…"):
        assert first.startswith(err[:-1]), first
    else:
        assert first == err
    assert len(lines) == 1 and "Traceback" not in got


@pytest.fixture(scope="module")
def file_places(tmp_path_factory):
    from calibration.file import save_calibration
    from mifly.core.calibration_record import Calibration
    from test_recording_cli import flip_bits, write_flight

    tmp = tmp_path_factory.mktemp("hostile-files")
    rec = write_flight(tmp / "rec.mcap")
    damaged = tmp / "damaged.mcap"
    damaged.write_bytes(rec.read_bytes())
    flip_bits(damaged)
    cut = tmp / "cut.mcap"
    cut.write_bytes(rec.read_bytes()[:rec.stat().st_size // 2])
    (tmp / "existing").write_text("keep")
    (tmp / "empty").write_bytes(b"")
    (tmp / "poses.csv").write_text("t_s,x_m,y_m,z_m,qw,qx,qy,qz,status\n0.0,0.0,-2.0,0.0,1.0,0.0,0.0,0.0,fix\n")
    save_calibration(tmp / "cal.yaml", Calibration.identity())
    text = (tmp / "cal.yaml").read_text()
    (tmp / "bigbias.yaml").write_text(text.replace("range_bias_m: 0.0", "range_bias_m: 1.0e9", 1))
    return {"REC": str(rec), "DAMAGED3": str(damaged), "CUTHALF": str(cut), "EXISTING": str(tmp / "existing"),
            "EMPTY": str(tmp / "empty"), "POSES": str(tmp / "poses.csv"), "BIGBIAS": str(tmp / "bigbias.yaml"),
            "NOFILE": str(tmp / "nope")}


@pytest.mark.parametrize("cmd, code, err", FILE_ROWS, ids=[r[0][:60] for r in FILE_ROWS])
def test_documented_file_row(file_places, capsys, cmd, code, err):
    argv = [file_places.get(a, a) for a in shlex.split(cmd)]
    with pytest.raises(SystemExit) as exc:
        main(argv[1:])
    _, got = capsys.readouterr()
    lines = got.strip().splitlines()
    first = lines[0] if lines else ""
    for name, value in sorted(file_places.items(), key=lambda kv: -len(kv[1])):
        first = first.replace(value, name)
    assert exc.value.code == code, got
    if err.endswith("…"):
        assert first.startswith(err[:-1]), first
    else:
        assert first == err
    assert "Traceback" not in got
    if code != 0:
        assert len(lines) == 1, got
