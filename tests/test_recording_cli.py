"""Damaged and cut flight recordings (format version 2): `mifly localize` recovers every intact chunk and says what was
lost and where (exit 9 for damage in the middle, a warning for a cut file); it says when its fix count differs from
the live run's; `mifly recording info|check` shows channels, counts, time span and damage."""
from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings, strategies as st

from mifly.cli.main import main
from mifly.core.calibration_record import Calibration
from mifly.flight_recording import FlightRecordingWriter, radar_config_from_chirp
from mifly.flight_recording.inspect import inspect_recording
from radar_hal.config import ChirpConfig
from radar_hal.protocol.frame_message import encode_frame_message
from radar_hal.recording import RecordingWriter

N_PAIRS = 24


def run(capsys, *argv):
    with pytest.raises(SystemExit) as exc:
        main(list(argv))
    out, err = capsys.readouterr()
    return exc.value.code, out, err


def _ref(index, fn, t):
    return {"index": index, "frame_number": fn, "timestamp_s": t, "arrival_s": t + 0.004}


def write_flight(path, n=N_PAIRS, *, close=True, live_fix_every=1):
    """A flight recording of ``n`` H/V frame pairs of noise (no anchor in them: every pair is a NoFix offline) whose
    live records say every ``live_fix_every``-th pair was a fix and the others were skipped as late."""
    cfg = ChirpConfig()
    rng = np.random.default_rng(5)
    clock = iter(np.arange(0.0, 1000.0, 0.0005) + 100.0)
    w = FlightRecordingWriter(path, radars={"H": radar_config_from_chirp(cfg), "V": radar_config_from_chirp(cfg)},
                              settings={"calibration": Calibration.identity().to_dict(),
                                        "f_mod_hz": {"H": 40000.0, "V": 66000.0}, "heading_deg": 0.0},
                              monotonic_s=lambda: next(clock), wall_clock_ns=lambda: 10 ** 18,
                              fsync_interval_s=None)
    for k in range(n):
        t = 100.0 + 0.02 * k
        for r in "HV":
            codes = rng.integers(0, 4096, (cfg.chirps_per_frame, 2, 2, cfg.samples_per_chirp), dtype=np.uint16)
            w.write_frame(r, encode_frame_message(k, codes), t + 0.004, k, timestamp_s=t)
        w.write_attitude({"t_s": t, "t_fc_s": 1.0 + 0.02 * k, "rpy_rad": [0.0, 0.0, 0.0]})
        frames = {"H": _ref(k, k, t), "V": _ref(k, k, t)}
        if k % live_fix_every == 0:
            w.write_fix({"status": "fix", "t_s": t, "position_m": [0.0, -2.0, 0.0], "quat_wxyz": [1.0, 0, 0, 0],
                         "covariance_m2": [1e-4] * 9, "sent": True, "frames": frames})
        else:
            w.write_fix({"status": "nofix", "t_s": t, "reason": "skipped: frames 300 ms old (pipeline behind)",
                         "reason_key": "skipped: frames", "frames": frames})
    if close:
        w.close()
    return path


def flip_bits(path, fractions=(0.3, 0.5, 0.7)):
    """Flip one bit inside a frame payload at each fraction of the file (three damaged chunks)."""
    data = bytearray(path.read_bytes())
    for f in fractions:
        data[data.find(b'"payload"', int(len(data) * f)) + 40] ^= 4
    path.write_bytes(bytes(data))
    return path


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    return write_flight(tmp_path_factory.mktemp("flight") / "flight.mcap")


def test_localize_of_a_damaged_recording_says_what_was_lost_and_where(flight, tmp_path, capsys):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(flight.read_bytes())
    flip_bits(bad)
    csv = tmp_path / "poses.csv"
    code, out, err = run(capsys, "localize", str(bad), "-o", str(csv), "--json")
    assert code == 9, err
    s = json.loads(out)                                  # the result of every intact pair first
    assert s["pairs"] == N_PAIRS - 3 and csv.exists()
    assert len(s["recording"]["damaged"]) == 3 and sum(s["recording"]["lost"].values()) == 3
    lines = [ln for ln in err.strip().splitlines() if not ln.startswith("mifly: warning:")]
    assert len(lines) == 1 and "Traceback" not in err
    assert lines[0].startswith(f"mifly: error: {bad}: corrupt recording: 3 message(s) lost (")
    assert "in 3 damaged region(s), the first: bytes " in lines[0] and "(chunk CRC mismatch)" in lines[0]
    assert " s (chunk CRC mismatch)" in lines[0]         # where in time, not only in bytes


def test_localize_of_a_recording_cut_in_half_warns_and_keeps_every_complete_pair(flight, tmp_path, capsys):
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(flight.read_bytes()[:flight.stat().st_size // 2])
    code, out, err = run(capsys, "localize", str(cut), "--json")
    assert code == 0, err
    s = json.loads(out)
    assert 0 < s["pairs"] < N_PAIRS and s["recording"]["complete"] is False and s["recording"]["cut_at"] > 0
    assert f"mifly: warning: {cut}: not closed: cut at byte " in err and "every complete message up to" in err


def test_localize_says_when_its_fix_count_differs_from_the_live_run(tmp_path, capsys):
    rec = write_flight(tmp_path / "f.mcap", live_fix_every=3)   # live: 8 fixes, 16 pairs skipped as late
    code, out, err = run(capsys, "localize", str(rec), "--json")
    assert code == 0, err
    s = json.loads(out)
    assert s["fixes"] == 0 and s["live"]["fixes"] == N_PAIRS // 3 and s["live"]["lost_fixes"] == N_PAIRS // 3
    assert err.startswith(f"mifly: warning: 0 fixes here but the live run made {N_PAIRS // 3} (of {N_PAIRS} pairs")
    assert "do not fix here" in err


def test_localize_output_follows_the_one_overwrite_rule(flight, tmp_path, capsys):
    csv = tmp_path / "poses.csv"
    csv.write_text("keep")
    code, out, err = run(capsys, "localize", str(flight), "-o", str(csv))
    assert code == 2 and err == f"mifly: error: -o {csv} exists: choose another file or pass --overwrite\n"
    assert csv.read_text() == "keep"
    code, out, err = run(capsys, "localize", str(flight), "-o", str(csv), "--overwrite")
    assert code == 0 and csv.read_text().startswith("t_s,")


def test_inspect_counts_channels_and_losses(flight, tmp_path):
    r = inspect_recording(flight)
    assert r.complete and not r.corrupt and r.version == 2 and r.frames == {"H": N_PAIRS, "V": N_PAIRS}
    assert r.channels["/localizer/fix"].messages == N_PAIRS and r.lost == {}
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(flight.read_bytes())
    flip_bits(bad, (0.5,))
    r = inspect_recording(bad)
    assert r.complete and r.corrupt and sum(r.lost.values()) == 1 and len(r.damaged) == 1
    assert sum(r.frames.values()) == 2 * N_PAIRS - 1


def test_recording_info_and_check(flight, tmp_path, capsys):
    code, out, err = run(capsys, "recording", "info", str(flight), "--json")
    assert code == 0, err
    s = json.loads(out)
    assert s["version"] == 2 and s["complete"] and s["frames"] == {"H": N_PAIRS, "V": N_PAIRS}
    assert s["channels"]["/radar/H/frame"]["messages"] == N_PAIRS and s["span_s"][1] > 0.4
    assert s["live"] == {"fix": N_PAIRS, "nofix": 0, "skipped": 0}
    code, out, err = run(capsys, "recording", "check", str(flight))
    assert code == 0 and "closed, intact" in out, (out, err)
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(flight.read_bytes())
    flip_bits(bad)
    code, out, err = run(capsys, "recording", "info", str(bad))
    assert code == 0 and "damaged" in out and err == ""
    code, out, err = run(capsys, "recording", "check", str(bad))
    assert code == 9 and err.startswith(f"mifly: error: {bad}: corrupt recording: 3 message(s) lost")
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(flight.read_bytes()[:flight.stat().st_size // 2])
    code, out, err = run(capsys, "recording", "check", str(cut))
    assert code == 9 and err.startswith(f"mifly: error: {cut}: not closed: cut at byte ")


def test_recording_info_reads_version_1(tmp_path, capsys):
    p = tmp_path / "v1.mcap"
    with RecordingWriter(p, radars={"H": {}}) as w:
        w.write_frame("H", encode_frame_message(0, np.zeros((1, 2, 2, 32), dtype=np.uint16)), 10.0, 0)
    code, out, err = run(capsys, "recording", "info", str(p), "--json")
    assert code == 0 and json.loads(out)["version"] == 1 and json.loads(out)["frames"] == {"H": 1}


def test_radar_replay_of_a_flight_recording_points_to_recording_info(flight, capsys):
    code, out, err = run(capsys, "radar", "replay", str(flight))
    assert code == 9 and err.strip().endswith("(a flight recording: `mifly recording info FILE` reads it)")


@pytest.fixture(scope="module")
def small_flight(tmp_path_factory):
    return write_flight(tmp_path_factory.mktemp("small") / "small.mcap", n=6)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_every_message_is_read_or_counted_lost_whatever_bits_flip(small_flight, tmp_path, data):
    """Random bit flips anywhere after the opening messages and before the summary of a closed recording: every
    message written is either read or counted lost on its channel, and a loss always comes with a damaged region."""
    raw = small_flight.read_bytes()
    clean = inspect_recording(small_flight)
    start = raw.find(b'"payload":"')                          # inside the first frame's chunk: past the opening
    summary_start = int.from_bytes(raw[-28:-20], "little")     # the footer's summary_start (footer: 29 bytes)
    end = summary_start - 13                                   # the data-end record precedes the summary
    flips = data.draw(st.lists(st.tuples(st.integers(start, end - 1), st.integers(0, 7)), min_size=1, max_size=4))
    bad = bytearray(raw)
    for off, bit in flips:
        bad[off] ^= 1 << bit
    p = tmp_path / "flipped.mcap"
    p.write_bytes(bytes(bad))
    rep = inspect_recording(p)
    assert rep.complete and rep.unknown_lost == 0
    for topic, c in clean.channels.items():
        got = rep.channels.get(topic)
        assert got is not None and got.messages + got.lost == c.messages, (topic, flips)
    assert bool(rep.lost) <= bool(rep.damaged)


@pytest.mark.parametrize("needle, said", [(b'"f_mod_hz":{"H"', "the flight's settings (the anchor modulation "
                                           "frequencies) cannot be read: damaged or missing near the start"),
                                          (b'{"radar":"V","config"', "found ['H'] (the recording lists ['H', 'V']: "
                                           "a configuration is damaged")])
def test_localize_names_damage_to_the_opening_messages(small_flight, tmp_path, capsys, needle, said):
    bad = bytearray(small_flight.read_bytes())
    bad[bad.find(needle) + 5] ^= 1
    p = tmp_path / "bad.mcap"
    p.write_bytes(bytes(bad))
    code, out, err = run(capsys, "localize", str(p))
    assert code == 9 and said in err and len(err.strip().splitlines()) == 1


def test_recording_check_decodes_every_frame(tmp_path, capsys):
    p = tmp_path / "undecodable.mcap"
    with FlightRecordingWriter(p, radars={"H": radar_config_from_chirp(ChirpConfig())}, settings={},
                               fsync_interval_s=None) as w:
        w.write_frame("H", b"\x00\x01\x02", 1.0, 0)
    code, out, err = run(capsys, "recording", "info", str(p))
    assert code == 0
    code, out, err = run(capsys, "recording", "check", str(p), "--json")
    assert code == 9 and json.loads(out)["undecodable_frames"] == 1
    assert err.startswith(f"mifly: error: {p}: 1 frame(s) do not decode; the first: H frame 0 (frame number 0): ")
