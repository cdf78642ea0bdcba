"""``mifly calibrate guide``: the bench procedure (hw_docs/calibration.md §4) told to the technician step by step,
each station recorded live, the motion's coverage shown, then the joint solve.

Pure part: what to say for each station (:func:`station_parts`, :func:`part_instruction`), how much of the motion a
station's attitude stream covers (:func:`coverage`, the solve's own :func:`calibration.advice.motion_summary`) and
what is missing (:func:`missing_motion`, the solve's own advice, so the live verdict and the solve's refusal say the
same). Shell part: :class:`StationRecorder` writes one station as a flight recording (format version 2, exactly
what ``mifly calibrate solve`` reads: ``calibration.recording_io``) from radars and a flight-controller link opened
by the caller; :func:`run_guide` drives the whole session with injectable prompts.
"""
from __future__ import annotations

import math
import os
import threading
import time
from dataclasses import dataclass

import numpy as np

from calibration.bench import PROCEDURE, Station
from mifly.core.frames import RADAR_NAMES

__all__ = ["Part", "station_parts", "part_instruction", "coverage", "coverage_line", "wanted_motion",
           "missing_motion", "StationRecorder", "GuideOutcome", "run_guide"]

#: The motion words of the solve's advice ("no pan: …") → the sweep they ask for.
_TIP_MOTION = {"no pan": "pan", "no tilt": "tilt", "no roll": "roll", "sweeps too slow": "rate"}
#: Parameters whose advice covers every motion of the procedure (pan/roll → H, tilt/roll → V, speed → latencies).
_ADVICE_PARAMETERS = ("H.R_body_from_radar", "V.R_body_from_radar", "H.latency_s", "V.latency_s")


@dataclass(frozen=True)
class Part:
    """Consecutive segments of a station with one label: ``start_s`` from the station's start, ``duration_s``,
    ``rpy_deg`` (K, 3) the keyframes (roll, pitch, yaw relative to facing the anchor) it moves through."""

    label: str
    start_s: float
    duration_s: float
    rpy_deg: tuple


def station_parts(station: Station) -> list[Part]:
    """The station's segments grouped by label, in order (hold, pan, tilt, roll, mixed)."""
    parts, t = [], 0.0
    for seg in station.segments:
        if parts and parts[-1].label == seg.label:
            p = parts[-1]
            parts[-1] = Part(p.label, p.start_s, p.duration_s + seg.duration_s, p.rpy_deg + (tuple(seg.rpy_deg),))
        else:
            parts.append(Part(seg.label, t, seg.duration_s, (tuple(seg.rpy_deg),)))
        t += seg.duration_s
    return parts


def part_instruction(part: Part) -> str:
    """What the technician does during ``part``, in the words of hw_docs/calibration.md §4."""
    k = np.asarray(part.rpy_deg, dtype=float)
    amp = np.abs(k).max(axis=0)  # roll, pitch, yaw amplitudes, deg
    d = f"({part.duration_s:g} s)"
    if not amp.any():
        return f"hold level and still, facing the anchor {d}"
    moving = [i for i in range(3) if amp[i] > 0]
    words = ("roll", "tilt (pitch)", "pan")
    if len(moving) == 1:
        i = moving[0]
        a = amp[i]
        return f"{words[i]} 0 → +{a:g}° → −{a:g}° → 0, smoothly, stop at the ends {d}"
    return (f"mixed: all three together, ±{amp[0]:g}° roll, ±{amp[1]:g}° pitch, ±{amp[2]:g}° pan, two "
            f"figure-eights {d}")


def wanted_motion(station: Station) -> set:
    """The motions the station's segments contain: subset of {"pan", "tilt", "roll", "rate"} ("rate": any sweep,
    which must be fast enough for the latencies)."""
    k = np.abs(np.array([s.rpy_deg for s in station.segments], dtype=float))
    out = {name for name, i in (("roll", 0), ("tilt", 1), ("pan", 2)) if k[:, i].max() > 0}
    return out | ({"rate"} if out else set())


def _attitude_step(t_fc_s, t_host_s, q_frd_ned):
    """A BenchStep holding only the attitude (what :func:`calibration.advice.motion_summary` reads)."""
    from calibration.data import BenchStep, RadarSeries
    from calibration.observe import attitude_series

    empty = RadarSeries(np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0), 1.0)
    return BenchStep(name="live", radars={n: empty for n in RADAR_NAMES},
                     attitude=attitude_series(t_fc_s, t_host_s, q_frd_ned))


def coverage(t_fc_s, t_host_s, q_frd_ned) -> dict | None:
    """The motion a station's ATTITUDE_QUATERNION samples cover (``calibration.advice.motion_summary``: roll /
    pitch / yaw spans, deg; peak rate, deg/s), or None with fewer than 2 distinct samples.

    Args: (N,) FC times, (N,) host arrival times, (N, 4) quaternions (w, x, y, z) body FRD → NED."""
    from calibration.advice import motion_summary

    t = np.asarray(t_fc_s, dtype=float)
    if t.size < 2 or np.unique(t).size < 2:
        return None
    return motion_summary([_attitude_step(t, t_host_s, q_frd_ned)])


def missing_motion(motion: dict, wanted: set) -> list[str]:
    """What of ``wanted`` the ``motion`` (a :func:`coverage`) lacks, as the solve's own advice lines (its
    thresholds: the same words as a refusal of ``mifly calibrate solve``)."""
    from calibration.advice import motion_to_add  # the solve's observability advice: one place for its thresholds

    tips: dict = {}
    for name in _ADVICE_PARAMETERS:
        for tip in motion_to_add(name, motion).split("; "):
            kind = next((m for w, m in _TIP_MOTION.items() if tip.startswith(w)), None)
            if kind in wanted and kind not in tips:
                tips[kind] = tip
    return list(tips.values())


def coverage_line(motion: dict | None) -> str:
    """One line: the spans covered per axis and the peak rate."""
    if motion is None:
        return "covered: no attitude from the flight controller yet"
    return (f"covered: pan {motion['yaw_span_deg']:.0f}°, tilt {motion['pitch_span_deg']:.0f}°, roll "
            f"{motion['roll_span_deg']:.0f}°, peak {motion['peak_rate_deg_s']:.0f}°/s")


# --------------------------------------------------------------------------------------------------- the shell
class StationRecorder:
    """Records stations from opened radars and a flight-controller link into bench recordings.

    Args:
        radars: {"H": Position2Go, "V": Position2Go}, opened and configured (the caller owns them).
        radar_configs: {"H": dict, "V": dict} as a flight recording stores them (``mifly run``'s configs).
        f_mod_hz: {"H": Hz, "V": Hz} the anchor's modulation frequencies.
        lever_arm_m: {"H": (3,), "V": (3,)} measured on the airframe, m.
        frame_interval_s: {"H": s, "V": s} automatic-trigger intervals (None = the board's minimum).
        settings: extra settings stored in every recording (e.g. the command line).
        clock: host monotonic clock.

    The link's ``on_message`` must be :meth:`on_mavlink`. Every MAVLink message (both directions) is recorded while
    a station records; ATTITUDE_QUATERNION samples are also kept for the live coverage."""

    def __init__(self, radars: dict, radar_configs: dict, f_mod_hz: dict, lever_arm_m: dict, *,
                 frame_interval_s: dict | None = None, settings: dict | None = None, clock=time.monotonic):
        if set(radars) != set(RADAR_NAMES):
            raise ValueError(f"radars must be a dict with keys {RADAR_NAMES}")
        self.radars, self.radar_configs = radars, radar_configs
        self.f_mod_hz = {n: float(f_mod_hz[n]) for n in RADAR_NAMES}
        self.lever_arm_m = {n: [float(v) for v in lever_arm_m[n]] for n in RADAR_NAMES}
        self.frame_interval_s = frame_interval_s or {}
        self.settings = dict(settings or {})
        self.clock = clock
        self._lock = threading.Lock()
        self._writer = None
        self._att: list = []
        self.frames = {n: 0 for n in RADAR_NAMES}
        self.error: Exception | None = None

    def on_mavlink(self, event) -> None:
        """The link's ``on_message`` (link threads)."""
        with self._lock:
            w = self._writer
            if w is None:
                return
            fields = getattr(event, "fields", None)
            name = getattr(event, "msg_type", None)
            decoded = None if fields is None else {"mavpackettype": name, **fields}
            try:
                w.write_mavlink(event.direction, float(event.t_host_s), bytes(event.data), decoded)
            except (ValueError, OSError) as exc:
                self.error = self.error or exc
                return
            if event.direction == "rx" and name == "ATTITUDE_QUATERNION" and fields is not None:
                self._att.append((float(fields["time_boot_ms"]) / 1000.0, float(event.t_host_s),
                                  [float(fields[k]) for k in ("q1", "q2", "q3", "q4")]))

    def _on_frame(self, name: str, sf) -> None:
        with self._lock:
            w = self._writer
            if w is None:
                return
            ts = float(sf.frame.timestamp_s)
            try:
                w.write_frame(name, sf.payload, float(sf.arrival_s), sf.frame.frame_number,
                              timestamp_s=None if ts == float(sf.arrival_s) else ts,
                              session=int(getattr(sf, "session", 0)))
            except (ValueError, OSError) as exc:
                self.error = self.error or exc
                return
            self.frames[name] += 1

    def attitude(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The current station's attitude samples so far: (N,) FC times, (N,) host times, (N, 4) quaternions."""
        with self._lock:
            a = list(self._att)
        if not a:
            return np.zeros(0), np.zeros(0), np.zeros((0, 4))
        return (np.array([x[0] for x in a]), np.array([x[1] for x in a]), np.array([x[2] for x in a]))

    def start(self, path: str, station: str, tape_distance_m: float, on_axis: bool = True) -> float:
        """Open ``path`` and start both radars; returns the host time recording started."""
        from mifly.flight_recording import FlightRecordingWriter

        bench = {"station": station, "tape_distance_m": float(tape_distance_m), "on_axis": bool(on_axis),
                 "lever_arm_m": self.lever_arm_m}
        settings = {**self.settings, "f_mod_hz": self.f_mod_hz}
        writer = FlightRecordingWriter(path, radars=self.radar_configs, settings=settings,
                                       metadata={"host": os.uname().nodename, "bench": bench})
        with self._lock:
            self._writer, self._att, self.error = writer, [], None
            self.frames = {n: 0 for n in RADAR_NAMES}
        t0 = self.clock()
        started = []
        try:
            for n in RADAR_NAMES:
                self.radars[n].start(lambda sf, n=n: self._on_frame(n, sf),
                                     frame_interval_s=self.frame_interval_s.get(n))
                started.append(self.radars[n])
        except Exception:
            for d in started:
                d.stop()
            self._close()
            raise
        return t0

    def stream_error(self):
        """The first radar stream error or recording error, if any."""
        for n in RADAR_NAMES:
            e = getattr(self.radars[n], "stream_error", None)
            if e is not None:
                return e
        return self.error

    def stop(self) -> None:
        """Stop both radars and close the recording."""
        for n in RADAR_NAMES:
            try:
                self.radars[n].stop()
            except Exception:  # a board gone at the end: the recording so far is still closed and kept
                pass
        self._close()

    def _close(self) -> None:
        with self._lock:
            w, self._writer = self._writer, None
        if w is not None:
            w.close()


@dataclass
class GuideOutcome:
    """What the session produced: the recordings, the solve result (None if refused) or the refusal text, and
    ``imu_clock``: how the FC's attitude times were referred to the host clock ("timesync" or "fc")."""

    recordings: list
    result: object = None
    refusal: str | None = None
    imu_clock: str = "timesync"




def _read_step(path: str, iq_sign: int):
    from calibration.observe import bench_step
    from calibration.recording_io import read_bench_recording

    rec = read_bench_recording(path)
    step = bench_step(rec, iq_sign)
    return rec, step


def run_guide(recorder: StationRecorder, out_dir: str, *, prompt, confirm, echo, stations=PROCEDURE,
              iq_sign: int = 1, status_period_s: float = 1.0, on_recording=None, wait=None,
              max_tries: int = 3) -> GuideOutcome:
    """The session: for each station, tell the set-up, take the tape reading, record the motion while telling each
    part and showing the coverage, judge the coverage (repeat the station if asked), then solve all stations.

    Args:
        recorder: a :class:`StationRecorder` (radars and link opened by the caller).
        out_dir: where the station recordings go (``station-1-2.0m.mcap``, …).
        prompt(text, type) / confirm(text, default) / echo(text): the technician's console (click's, or scripted).
        stations: the procedure (default: hw_docs/calibration.md §4).
        on_recording(station_index, t_host_start_s): called when a station's recording starts (emulators use it).
        wait(seconds) -> bool: waits up to ``seconds``; True = stop early (default: a plain timed wait).
        max_tries: recordings of one station at most.
    Returns a :class:`GuideOutcome`; raises ``calibration.solve.CalibrationRefused`` never (it is in the outcome).
    """
    from calibration.solve import CalibrationRefused, solve

    stop_ev = threading.Event()
    wait = wait or (lambda s: stop_ev.wait(s))
    os.makedirs(out_dir, exist_ok=True)
    paths, steps, lever = [], [], None
    for i, st in enumerate(stations):
        parts = station_parts(st)
        echo(f"Station {i + 1} of {len(stations)}: put the tripod at {st.distance_m:g} m on the line (the anchor's "
             f"axis), the drone's reference point above it at the anchor's height, radars facing the anchor.")
        tape = prompt(f"Station {i + 1}: with the drone level and still, enter the tape distance anchor phase "
                      f"centre → reference point in metres", float)
        if not (isinstance(tape, (int, float)) and math.isfinite(tape) and 0.1 <= tape <= 50.0):
            raise ValueError(f"tape distance must be within 0.1–50 m, got {tape!r}")
        path = os.path.join(out_dir, f"{st.name}.mcap")
        for attempt in range(1, max_tries + 1):
            echo(f"Station {i + 1}: {st.duration_s:g} s: " + "; then ".join(
                f"{p.label} {p.duration_s:g} s" for p in parts))
            prompt(f"press Enter to start recording station {i + 1} ({st.duration_s:g} s)", str)
            if os.path.exists(path):
                os.remove(path)
            t0 = recorder.start(path, st.name, float(tape), on_axis=True)
            try:
                if on_recording is not None:
                    on_recording(i, t0)
                _record_station(recorder, parts, st.duration_s, t0, echo, wait, status_period_s)
            finally:
                recorder.stop()
            err = recorder.stream_error()
            if err is not None:
                raise err
            t_fc, t_host, q = recorder.attitude()
            motion = coverage(t_fc, t_host, q)
            echo(f"Station {i + 1} recorded: {recorder.frames['H']} H + {recorder.frames['V']} V frames, "
                 f"{len(t_fc)} attitude samples → {path}")
            echo(coverage_line(motion))
            lacks = ["no attitude from the flight controller"] if motion is None else \
                missing_motion(motion, wanted_motion(st))
            seen = ""
            if not lacks:
                rec, step = _read_step(path, iq_sign)
                seen = ", ".join(f"{n} saw the anchor in {len(step.radars[n])} of {len(rec.frames[n])} frames"
                                 for n in RADAR_NAMES)
                echo(seen)
                blind = [n for n in RADAR_NAMES if len(step.radars[n]) < 10]
                if blind:
                    lacks = [f"radar {n} hardly saw the anchor: check the anchor is on and in view" for n in blind]
            if not lacks:
                echo(f"Station {i + 1}: enough")
                break
            echo(f"Station {i + 1}: not enough: " + "; ".join(lacks))
            if attempt == max_tries or not confirm(f"Record station {i + 1} again?", True):
                rec, step = _read_step(path, iq_sign)
                break
        paths.append(path)
        step = type(step)(name=os.path.basename(path), radars=step.radars, attitude=step.attitude,
                          tape_distance_m=step.tape_distance_m, on_axis=step.on_axis)
        steps.append(step)  # its attitude times are already TIMESYNC-mapped (calibration.observe.bench_step)
        lever = rec.lever_arm_m
    echo(f"Solving over {len(steps)} station(s)…")
    try:
        result = solve(steps, lever)
    except CalibrationRefused as exc:
        return GuideOutcome(paths, None, str(exc), "timesync")
    return GuideOutcome(paths, result, None, "timesync")


def _record_station(recorder, parts, duration_s, t0, echo, wait, status_period_s) -> None:
    """Tell each part at its start time and print a coverage line every ``status_period_s`` until the end."""
    clock = recorder.clock
    k = 0
    next_status = t0 + status_period_s
    while True:
        now = clock()
        el = now - t0
        if el >= duration_s:
            return
        if recorder.stream_error() is not None:
            return
        while k < len(parts) and el >= parts[k].start_s:
            echo(f"  now: {part_instruction(parts[k])}")
            k += 1
        if now >= next_status:
            next_status += status_period_s
            t_fc, t_host, q = recorder.attitude()
            echo(f"  {el:4.0f}/{duration_s:g} s  {coverage_line(coverage(t_fc, t_host, q))}")
        nxt = min(t0 + duration_s, next_status, t0 + parts[k].start_s if k < len(parts) else math.inf)
        if wait(max(0.0, nxt - clock())):
            return
