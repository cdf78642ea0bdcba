"""`mifly radar` commands that need no device: list, replay, usb-reset, error mapping, JSON conversion."""
from __future__ import annotations

import dataclasses
import enum
import errno
import json
from collections import namedtuple

import numpy as np
import pytest
import serial

from mifly.cli import radar_session as cli_radar
from mifly.cli.errors import CliError
from mifly.cli.main import main
from radar_hal import discovery, errors as hal, recording


def run(argv, capsys):
    """Run the real `mifly` entry point in-process: (exit code, stdout, stderr)."""
    with pytest.raises(SystemExit) as exc:
        main(argv)
    out = capsys.readouterr()
    return exc.value.code, out.out, out.err


def assert_one_line_error(code, out, err, pattern, expected_code=None):
    assert code != 0 and (expected_code is None or code == expected_code), (code, err)
    assert out == ""
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    assert pattern in lines[0], lines[0]


# --- list ------------------------------------------------------------------------------------------------------------
BOARD = discovery.BoardInfo("/dev/ttyACM0", "SN42", 0x058B, 0x0058, "IFX CDC", "1-1.2:1.0",
                            usb=discovery.UsbDetails(1, 5, (1, 2), "2.0", "1.0", "Infineon", "IFX CDC", "SN42",
                                                     "full (12 Mbit/s)"))


def test_list_json_and_text(monkeypatch, capsys):
    seen = {}

    def fake_list(**kw):
        seen.update(kw)
        return [BOARD, dataclasses.replace(BOARD, port="/dev/ttyACM1", usb=None, usb_note="libusb not available")]
    monkeypatch.setattr(discovery, "list_boards", fake_list)
    code, out, err = run(["radar", "list", "--json", "--vid", "0x1234", "--pid", "22"], capsys)
    assert code == 0 and seen == {"vid": 0x1234, "pid": 22}
    boards = json.loads(out)
    assert [b["port"] for b in boards] == ["/dev/ttyACM0", "/dev/ttyACM1"]
    assert boards[0]["serial_number"] == "SN42" and boards[0]["usb"]["bus"] == 1 and boards[1]["usb"] is None
    code, out, err = run(["radar", "list"], capsys)
    assert code == 0 and "/dev/ttyACM0  serial=SN42" in out and "note: libusb not available" in out


def test_list_none_found_is_not_an_error(monkeypatch, capsys):
    monkeypatch.setattr(discovery, "list_boards", lambda **kw: [])
    code, out, err = run(["radar", "list"], capsys)
    assert code == 0 and out == "" and "no Position2Go boards found" in err
    code, out, err = run(["radar", "list", "--json"], capsys)
    assert code == 0 and json.loads(out) == []


def test_list_bad_vid_is_a_usage_error(capsys):
    code, out, err = run(["radar", "list", "--vid", "xyz"], capsys)
    assert code == 2 and "USB id" in err and "Traceback" not in err


# --- usb-reset -------------------------------------------------------------------------------------------------------
def test_usb_reset_ok_and_error(monkeypatch, capsys):
    monkeypatch.setattr(discovery, "usb_reset", lambda sn, **kw: BOARD.usb)
    code, out, err = run(["radar", "usb-reset", "SN42"], capsys)
    assert code == 0 and "reset SN42" in out

    def fail(sn, **kw):
        raise discovery.DiscoveryError("cannot reset: libusb not available: install libusb-1.0")
    monkeypatch.setattr(discovery, "usb_reset", fail)
    assert_one_line_error(*run(["radar", "usb-reset", "SN42"], capsys), "libusb", cli_radar.EXIT_USB)


# --- replay ----------------------------------------------------------------------------------------------------------
def write_recording(path, n=10, close=True):
    from radar_hal.protocol import encode_frame_message

    rng = np.random.default_rng(1)
    w = recording.RecordingWriter(path, radars={"H": {"min_frame_interval_s": 0.011}, "V": {}})
    for i in range(n):
        payload = encode_frame_message(i, rng.integers(0, 4096, (2, 2, 2, 32), dtype=np.uint16))
        w.write_frame("HV"[i % 2], payload, 10.0 + 0.01 * i, i // 2)
    if close:
        w.close(stats={"H": {"dropped": 2}})
    return w


def test_replay_summary(tmp_path, capsys):
    path = tmp_path / "r.mcap"
    write_recording(path)
    code, out, err = run(["radar", "replay", str(path), "--json", "--decode"], capsys)
    assert code == 0, err
    s = json.loads(out)
    assert s["complete"] and not s["truncated"] and s["decoded"] == 10
    assert s["radars"]["H"] == {"frames": 5, "span_s": 0.08, "rate_hz": 50.0, "dropped": 2}
    assert s["radars"]["V"]["dropped"] is None
    code, out, err = run(["radar", "replay", str(path)], capsys)
    assert code == 0 and "closed" in out and "H: 5 frames" in out


def test_replay_cut_recording(tmp_path, capsys):
    path = tmp_path / "r.mcap"
    write_recording(path, close=False)
    data = path.read_bytes()
    path.write_bytes(data[:-100])
    code, out, err = run(["radar", "replay", str(path), "--json"], capsys)
    s = json.loads(out)
    assert code == 0 and s["truncated"] and not s["complete"] and s["radars"]["V"]["frames"] == 4


def test_replay_of_a_damaged_recording_reports_corruption_and_exits_nonzero(tmp_path, capsys):
    path = tmp_path / "r.mcap"
    write_recording(path, n=30)
    data = bytearray(path.read_bytes())
    third = len(data) // 3
    pos = data.find(b'"payload"', third) + 40  # inside a frame's payload a third of the way in
    data[pos] ^= 0x01
    path.write_bytes(bytes(data))
    code, out, err = run(["radar", "replay", str(path), "--json"], capsys)
    assert code == cli_radar.EXIT_RECORDING
    s = json.loads(out)
    assert s["corrupt"] and s["complete"] and sum(s["frames_lost"].values()) == 1 and len(s["damaged"]) == 1
    assert s["radars"]["H"]["frames"] + s["radars"]["V"]["frames"] == 29  # every intact frame, after it too
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "corrupt recording: 1 frame(s) lost" in lines[0] and "bytes" in lines[0]
    code, out, err = run(["radar", "replay", str(path)], capsys)
    assert code == cli_radar.EXIT_RECORDING and "damaged" in out


@pytest.mark.parametrize("content, pattern", [(None, "no such recording"), (b"garbage!", "not an MCAP"),
                                              (b"", "holds no recording"),
                                              (b"\x89MCAP0\r\n", "holds no recording")])
def test_replay_bad_file_is_one_line(tmp_path, capsys, content, pattern):
    path = tmp_path / "bad.mcap"
    if content is not None:
        path.write_bytes(content)
    assert_one_line_error(*run(["radar", "replay", str(path)], capsys), pattern, cli_radar.EXIT_RECORDING)


def test_replay_undecodable_payload_is_one_line(tmp_path, capsys):
    path = tmp_path / "r.mcap"
    with recording.RecordingWriter(path, radars={"H": {}}) as w:
        w.write_frame("H", b"\x00\x01\x02", 1.0, 0)
    assert_one_line_error(*run(["radar", "replay", str(path), "--decode"], capsys), "does not decode",
                          cli_radar.EXIT_RECORDING)


# --- error mapping ---------------------------------------------------------------------------------------------------
def raised(exc):
    with pytest.raises(CliError) as info:
        with cli_radar.device_errors("/dev/ttyX"):
            raise exc
    return info.value


@pytest.mark.parametrize("exc, code, text", [
    (serial.SerialException(errno.ENOENT, "could not open port /dev/ttyX: [Errno 2] No such file or directory"),
     cli_radar.EXIT_NO_PORT, "no such port"),
    (serial.SerialException(errno.EWOULDBLOCK, "Could not exclusively lock port /dev/ttyX: [Errno 11]"),
     cli_radar.EXIT_BUSY, "busy"),
    (serial.SerialException(errno.EBUSY, "could not open port: [Errno 16] Device or resource busy"),
     cli_radar.EXIT_BUSY, "busy"),
    (serial.SerialException(errno.EACCES, "could not open port: [Errno 13] Permission denied"),
     cli_radar.EXIT_BUSY, "udev"),
    (OSError(errno.EIO, "Input/output error"), cli_radar.EXIT_LOST, "re-plug"),
    (hal.NotAPosition2Go("no endpoint list"), cli_radar.EXIT_NOT_P2G, "not a Position2Go"),
    (hal.ReadTimeout("no reply", b"\x01"), cli_radar.EXIT_NOT_P2G, "did not answer"),
    (hal.DeviceGone("port vanished"), cli_radar.EXIT_LOST, "lost /dev/ttyX"),
    (hal.status_error(1, 0x0008, "set frame format"), cli_radar.EXIT_FIRMWARE, "unexpected firmware answer"),
    (hal.MalformedReply("firmware info: 3 bytes"), cli_radar.EXIT_FIRMWARE, "unexpected firmware answer"),
])
def test_device_errors_become_one_actionable_line(exc, code, text):
    err = raised(exc)
    assert err.exit_code == code and text in str(err) and "\n" not in str(err)


def test_device_errors_pass_cli_errors_and_others_through():
    assert str(raised(CliError("mine", 2))) == "mine"
    with pytest.raises(ZeroDivisionError):
        with cli_radar.device_errors("/dev/ttyX"):
            raise ZeroDivisionError


# --- jsonable --------------------------------------------------------------------------------------------------------
class Color(enum.Enum):
    RED = 1


@dataclasses.dataclass
class Inner:
    a: int
    b: bytes


NT = namedtuple("NT", "x y")


def test_jsonable_converts_reply_objects():
    obj = {"inner": Inner(1, b"\x01\xff"), "nt": NT(np.float32(0.5), [np.int64(3)]), "e": Color.RED,
           "nan": float("nan"), "arr": np.arange(3), 7: (True, None)}
    out = cli_radar.jsonable(obj)
    assert out == {"inner": {"a": 1, "b": "01ff"}, "nt": {"x": 0.5, "y": [3]}, "e": "RED", "nan": None,
                   "arr": [0, 1, 2], "7": [True, None]}
    json.dumps(out, allow_nan=False)


@pytest.mark.parametrize("exc", [serial.SerialException("Could not configure port: (25, 'Inappropriate ioctl for "
                                                        "device')"),
                                 serial.SerialException(errno.EISDIR, "could not open port /tmp: Is a directory")])
def test_not_a_serial_port(exc):
    err = raised(exc)
    assert err.exit_code == cli_radar.EXIT_NOT_P2G and "not a serial port" in str(err)


def test_port_auto_and_serial_number_resolution(monkeypatch, capsys):
    two = [BOARD, dataclasses.replace(BOARD, port="/dev/ttyACM1", serial_number="SN43")]
    monkeypatch.setattr(discovery, "list_boards", lambda **kw: two)
    assert cli_radar._validate_port("sn:SN43") == "/dev/ttyACM1"
    assert cli_radar._validate_port("/dev/x") == "/dev/x"
    assert_one_line_error(*run(["radar", "info", "auto"], capsys), "2 Position2Go boards", cli_radar.EXIT_NO_PORT)
    assert_one_line_error(*run(["radar", "info", "sn:NOPE"], capsys), "serial number 'NOPE'", cli_radar.EXIT_NO_PORT)
    monkeypatch.setattr(discovery, "list_boards", lambda **kw: [])
    assert_one_line_error(*run(["radar", "capture", "auto", "-o", "x.mcap", "--seconds", "1"], capsys),
                          "no Position2Go board found", cli_radar.EXIT_NO_PORT)
