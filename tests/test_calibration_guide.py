"""`mifly calibrate guide`: the step logic (pure), and the session end to end against the radar emulators on
pseudo-terminals and the emulated flight controller, all driven by one bench motion (calibration.bench), the
technician's answers scripted.

End to end here: one station (station 2: hold + mixed, 11 s) → solved, file written; one hold-only station → the
live verdict says what to add and the solve refuses. The full three-station session (≈ 50 s of recording) is not
run as a test.
"""
import math
import threading
import time

import numpy as np
import pytest

from calibration.bench import PROCEDURE, Segment, Station, draw_truth, simulate_station, station_motion, TrueErrors
from calibration.guide import (coverage, coverage_line, missing_motion, part_instruction, station_parts,
                               wanted_motion)

TIMEOUT_S = 60.0


# ------------------------------------------------------------------------------------------------ pure logic
def test_parts_follow_the_documented_procedure():
    p = station_parts(PROCEDURE[0])
    assert [x.label for x in p] == ["hold level (tape reading)", "pan ±30°", "tilt ±20°", "roll ±20°", "mixed"]
    assert [x.start_s for x in p] == [0.0, 4.0, 10.0, 16.0, 22.0]
    assert sum(x.duration_s for x in p) == pytest.approx(PROCEDURE[0].duration_s)
    texts = [part_instruction(x) for x in p]
    assert texts[0].startswith("hold level and still")
    assert texts[1].startswith("pan 0 → +30° → −30° → 0") and texts[2].startswith("tilt (pitch) 0 → +20°")
    assert texts[3].startswith("roll 0 → +20°") and "±15° roll, ±12° pitch, ±20° pan" in texts[4]
    assert [x.label for x in station_parts(PROCEDURE[1])] == ["hold level (tape reading)", "mixed"]
    assert wanted_motion(PROCEDURE[1]) == {"pan", "tilt", "roll", "rate"}
    assert wanted_motion(Station("hold", 2.0, (Segment(4.0),))) == set()


def _att(rec, frac=1.0):
    n = max(2, int(len(rec.attitude_t_fc_s) * frac))
    return rec.attitude_t_fc_s[:n], rec.attitude_t_host_s[:n], rec.attitude_q_frd_ned[:n]


def test_coverage_is_the_solves_motion_summary_and_names_what_is_missing():
    from calibration.observe import attitude_series
    from calibration.data import BenchStep
    from calibration.advice import motion_summary

    rec, _ = simulate_station(PROCEDURE[1], draw_truth(4), 4, 1)
    m = coverage(*_att(rec))
    step = BenchStep("x", _empty_radars(), attitude_series(*_att(rec)))
    assert m == motion_summary([step])
    assert m["yaw_span_deg"] > 30 and m["pitch_span_deg"] > 20 and m["roll_span_deg"] > 25
    assert missing_motion(m, wanted_motion(PROCEDURE[1])) == []
    assert coverage_line(m).startswith(f"covered: pan {m['yaw_span_deg']:.0f}°, tilt")
    # the hold part only: everything is missing, in the solve's words
    held = coverage(*_att(rec, 4.0 / PROCEDURE[1].duration_s * 0.9))
    tips = missing_motion(held, {"pan", "tilt", "roll", "rate"})
    assert [t.split(":")[0] for t in tips] == ["no pan", "no roll", "no tilt", "sweeps too slow (peak "
                                               f"{held['peak_rate_deg_s']:.0f}°/s)"]
    assert missing_motion(held, {"tilt"}) == ["no tilt: add a pitch sweep of ±15°"]
    assert coverage([1.0], [1.0], [[1, 0, 0, 0]]) is None
    assert coverage_line(None).startswith("covered: no attitude")


def _empty_radars():
    from calibration.data import RadarSeries

    e = RadarSeries(np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0), 1.0)
    return {"H": e, "V": e}


# ------------------------------------------------------------------------------------------------ end to end
class _World:
    """One bench motion for both radar emulators and the FC; its t = 0 is set when a station's recording starts
    (before: held level, as the technician holds the drone before pressing Enter)."""

    def __init__(self, seed: int):
        from calibration.bench import bench_scenario

        self.truth = draw_truth(seed, TrueErrors(max_mounting_error_deg=5.0))
        self.scenario, _ = bench_scenario(self.truth, seed)
        self.center = np.array([0.004, -math.sqrt(1.52 ** 2 - 0.1 ** 2 - 0.004 ** 2), 0.1])
        self.t0 = time.monotonic()
        self.motion = station_motion(PROCEDURE[1], self.center)
        self.lock = threading.Lock()

    def start(self, station: Station, t0: float) -> None:
        with self.lock:
            self.motion, self.t0 = station_motion(station, self.center), t0

    def pose(self, t_host_s):
        with self.lock:
            m, t0 = self.motion, self.t0
        return m.pose(float(t_host_s) - t0)

    def source(self, radar: str):
        from mifly.sim import FrameSynthesizer

        synths = {}

        def src(config, frame_number, t_ready_s):
            with self.lock:
                m, t0 = self.motion, self.t0
            s = synths.get(id(m))
            if s is None:
                s = synths[id(m)] = FrameSynthesizer(self.scenario, m, radar)
            return s(config, frame_number, t_ready_s - config.frame_duration_s - t0)
        return src


@pytest.fixture(scope="module")
def bench():
    from mifly.field.mavlink.emulated_fc import EmulatedFlightController
    from radar_hal.emulator import Position2GoEmulator
    from radar_hal.pty_server import PtyServer

    world = _World(5)
    servers = {n: PtyServer(Position2GoEmulator(world.source(n), clock=time.monotonic, seed=i + 1)).start()
               for i, n in enumerate(("H", "V"))}
    # the FC's boot clock (73 s at start, 40 ppm fast) is nowhere near the host's: the guide refers it through
    # TIMESYNC
    fc = EmulatedFlightController(world, heading_deg=float(world.truth.heading_deg), seed=5, flight_t0_host_s=0.0,
                                  default_attitude_rate_hz=100.0)
    fc.start()
    try:
        yield world, {n: s.device_path for n, s in servers.items()}, fc
    finally:
        fc.stop()
        for s in servers.values():
            s.close()


def _session(bench, tmp_path, stations, answers, confirms):
    from mifly.cli.calibrate import guide_session
    from calibration.bench import DRONE_LEVER_ARMS_M

    world, ports, fc = bench
    said, asked = [], []
    answers, confirms = list(answers), list(confirms)

    def prompt(text, type_):
        asked.append(text)
        return type_(answers.pop(0))

    def confirm(text, default):
        asked.append(text)
        return confirms.pop(0)

    t_start = time.monotonic()
    out = tmp_path / "cal.yaml"
    outcome = guide_session(
        ports=ports, mavlink_url=fc.url_for_companion,
        f_mod_hz={"H": world.scenario.anchor.f_h_hz, "V": world.scenario.anchor.f_v_hz},
        lever_arm_m=DRONE_LEVER_ARMS_M, out_path=str(out), record_dir=str(tmp_path / "stations"), prompt=prompt,
        confirm=confirm, echo=said.append, stations=stations, frame_interval_s={"H": 0.050, "V": 0.053},
        radar_kwargs={"timeout_s": 2.0}, link_kwargs={"link_timeout_s": 1.0, "attitude_rate_hz": 100.0},
        wait_link_s=10.0, on_recording=lambda i, t0: world.start(stations[i], t0), command=["mifly", "test"])
    assert time.monotonic() - t_start < TIMEOUT_S
    return outcome, out, said, asked


def test_guide_one_station_end_to_end(bench, tmp_path, capsys, monkeypatch):
    """Through the command line, the technician's answers on stdin."""
    import io

    from calibration.file import load_calibration_file
    from calibration.guide import StationRecorder
    from calibration.recording_io import read_bench_recording

    world, ports, fc = bench
    station = PROCEDURE[1]
    # the emulated world starts the station's motion when the recording starts (the technician follows the
    # announcements); station 2 only (hold + mixed, 11 s)
    started = []
    original = StationRecorder.start

    def start(self, path, name, tape, on_axis=True):
        t0 = original(self, path, name, tape, on_axis)
        world.start(station, t0)
        started.append(name)
        return t0
    monkeypatch.setattr(StationRecorder, "start", start)
    monkeypatch.setattr("sys.stdin", io.StringIO("1.52\n\n"))
    out = tmp_path / "cal.yaml"
    t_start = time.monotonic()
    code, stdout, err = _cli(["calibrate", "guide", "--radar-h", ports["H"], "--radar-v", ports["V"], "--mavlink",
                              fc.url_for_companion, "-o", str(out), "--lever-arm", "H=0.03,0.04,0.01",
                              "--lever-arm", "V=-0.03,0.04,-0.01", "--anchor-h-hz", str(world.scenario.anchor.f_h_hz),
                              "--anchor-v-hz", str(world.scenario.anchor.f_v_hz), "--frame-interval-ms", "50", "--station", "2"], capsys)
    assert time.monotonic() - t_start < TIMEOUT_S
    assert code in (0, None), err
    assert started == [station.name]
    assert "Station 1: with the drone level and still, enter the tape distance" in stdout
    assert f"press Enter to start recording station 1 ({station.duration_s:g} s)" in stdout
    assert "  now: mixed: all three together" in stdout and "/11 s  covered: pan" in stdout
    assert "Station 1: enough" in stdout, stdout
    assert f"calibration written to {out}" in stdout
    f = load_calibration_file(str(out))
    assert f.provenance["imu_clock"] == "timesync"
    # the emulated FC's stamps are its exact clock; the link's transport adds ≤ a few ms: small residual
    assert abs(f.calibration.imu_time_offset_s) < 0.01 and f.sigma["imu_time_offset_s"] >= 1e-3 / math.sqrt(12)
    rec_path = tmp_path / "cal-stations" / "station-2-1.5m.mcap"
    assert f.provenance["recordings"] == [str(rec_path)]
    rec = read_bench_recording(str(rec_path))
    assert rec.tape_distance_m == 1.52 and rec.on_axis and rec.lever_arm_m["V"] == (-0.03, 0.04, -0.01)
    assert len(rec.frames["H"]) > 100 and len(rec.attitude_t_fc_s) > 500
    # the solve ran on the live recording: the RX order, the mountings and the heading of the emulated world come
    # out (a sign, clock or frame error in the guide's plumbing is tens of degrees off; the solve's own accuracy is
    # tested on simulated recordings in test_calibration_solve.py; here, over 5 runs, 0.7–3.2°, 1.5–5σ)
    errs = {}
    for n in ("H", "V"):
        b_true = world.truth.radars[n].R_body_from_radar[:, 0]
        errs[n] = math.degrees(math.acos(min(1.0, f.calibration.radars[n].R_body_from_radar[:, 0] @ b_true)))
    errs["heading"] = abs((f.calibration.heading_deg - world.truth.heading_deg + 180.0) % 360.0 - 180.0)
    assert max(errs.values()) < 8.0, errs


def test_guide_refuses_when_the_motion_is_too_small(bench, tmp_path):
    hold = Station("station-hold", 1.5, (Segment(4.0, (0.0, 0.0, 0.0), "hold level (tape reading)"),
                                         Segment(0.5, (0.0, 0.0, 1.0), "pan ±30°")))
    outcome, out, said, asked = _session(bench, tmp_path, (hold,), ["1.52", ""], [False])
    verdict = next(s for s in said if s.startswith("Station 1: not enough: "))
    assert "no pan: add a pan sweep of ±30°" in verdict
    assert asked[-1] == "Record station 1 again?"
    assert outcome.result is None and not out.exists()
    assert "is not determined by these recordings" in outcome.refusal


def _cli(argv, capsys):
    from mifly.cli.main import main

    with pytest.raises(SystemExit) as exc:
        main(argv)
    out = capsys.readouterr()
    return exc.value.code, out.out, out.err


def test_guide_cli_usage_errors_are_one_line(tmp_path, capsys):
    base = ["calibrate", "guide", "--radar-h", str(tmp_path / "x"), "--radar-v", str(tmp_path / "y"), "--mavlink",
            "udpin:127.0.0.1:0", "-o", str(tmp_path / "c.yaml"), "--anchor-h-hz", "40000", "--anchor-v-hz", "66000"]
    for arms, code, what in ((["H=0.03,0.04", "V=0,0,0"], 2, "--lever-arm"), (["H=0.03,0.04,0.01"], 2, "both radars"),
                             (["H=0.03,0.04,0.01", "V=0,0,0"], 3, str(tmp_path / "x"))):
        got, out, err = _cli(base + [w for a in arms for w in ("--lever-arm", a)], capsys)
        assert got == code and out == "" and "Traceback" not in err, (got, err)
        assert what in err.strip().splitlines()[-1], err
    assert not (tmp_path / "c.yaml").exists()


# ------------------------------------------------------------------------------------------------ session logic, fakes
class _FakeRecorder:
    """Plays simulated station recordings (calibration.bench) instead of devices: ``start`` writes nothing, ``stop``
    writes the next queued recording to the path — what the technician's motion would have produced."""

    def __init__(self, recs):
        from calibration.bench import DRONE_LEVER_ARMS_M

        self.queue = list(recs)
        self.frames = {"H": 0, "V": 0}
        self.lever_arm_m = DRONE_LEVER_ARMS_M
        self.t = 0.0
        self.tapes = []

    def clock(self):
        return self.t

    def start(self, path, station, tape, on_axis=True):
        self.path, self.tapes = path, self.tapes + [tape]
        self.rec = self.queue.pop(0)
        return self.t

    def attitude(self):
        r = self.rec
        return r.attitude_t_fc_s, r.attitude_t_host_s, r.attitude_q_frd_ned

    def stream_error(self):
        return None

    def stop(self):
        from dataclasses import replace

        from calibration.recording_io import write_bench_recording

        rec = replace(self.rec, tape_distance_m=self.tapes[-1])
        write_bench_recording(self.path, rec)
        self.frames = {n: len(rec.frames[n]) for n in ("H", "V")}


def test_guide_repeats_a_station_whose_motion_was_not_enough(tmp_path):
    from calibration.guide import run_guide

    truth = draw_truth(7)
    full, _ = simulate_station(PROCEDURE[0], truth, 7, 0)
    still = Station(PROCEDURE[0].name, 2.0, (Segment(6.0, (0.0, 0.0, 0.0), "hold level (tape reading)"),))
    held, _ = simulate_station(still, truth, 7, 0)
    rec = _FakeRecorder([held, full])

    def wait(s):  # virtual time: each wait advances the fake clock
        rec.t += max(s, 1e-3)
        return False
    said, asked = [], []
    answers = ["2.01", "", ""]
    out = run_guide(rec, str(tmp_path), prompt=lambda t, ty: (asked.append(t), ty(answers.pop(0)))[1],
                    confirm=lambda t, d: (asked.append(t), True)[1], echo=said.append, stations=(PROCEDURE[0],),
                    wait=wait)
    assert rec.tapes == [2.01, 2.01]
    nowsaid = [s for s in said if s.startswith("  now: ")]
    assert [s.split(":")[1].split()[0] for s in nowsaid] == ["hold", "pan", "tilt", "roll", "mixed"] * 2
    verdicts = [s for s in said if s.startswith("Station 1: ") and ("enough" in s)]
    assert verdicts[0].startswith("Station 1: not enough: no pan: add a pan sweep of ±30°") and "no tilt" in verdicts[0]
    assert verdicts[1] == "Station 1: enough"
    assert "Record station 1 again?" in asked
    assert out.refusal is None and out.imu_clock == "timesync"  # the recordings' TIMESYNC maps the FC clock
    got = out.result.calibration
    assert abs(got.imu_time_offset_s - truth.imu_time_offset_s) < 3e-3
    for n in ("H", "V"):
        assert got.radars[n].R_body_from_radar[:, 0] @ truth.radars[n].R_body_from_radar[:, 0] > 0.99
