"""``mifly sitl``: a simulated PX4 flies on MiFly's poses alone.

One machine runs the whole loop (hw_docs/sitl.md): PX4 SITL with its SIH simulator (started here from a build, or
attached to), both Position2Go emulators in their own processes, and ``mifly run``'s own code path
(:func:`mifly.field.session.run_field`) on PX4's onboard MAVLink link. PX4's true state (HIL_STATE_QUATERNION on its
SIH link) goes only to the emulators, which synthesize every frame for the pose the vehicle really had during its
chirps; the localizer sees frames and PX4's own attitude estimate, nothing else. This module then flies the vehicle
as a ground station would — offboard position setpoints over the ground-station link: arm, climb to the start point
in front of the anchor, fly the pattern, land — and scores the flight from what it logged
(:mod:`mifly.field.sitl.report`).

The anchor is placed in SIH's world once PX4's estimator has settled: SIH always starts the vehicle at true yaw 0,
so PX4 is told a magnetic declination that makes its heading of the anchor equal ``anchor_heading_deg`` (what the
localizer is told, as an installer reads it off the drone's compass), and the anchor is put where a vehicle on the
ground at home, facing it, is at ``(start_x, start_y, −anchor_height)`` in the anchor frame (hw_docs/sitl.md §3).
"""
from __future__ import annotations

import math
import os
import re
import struct
import tempfile
import threading
import time
from dataclasses import dataclass

import numpy as np

from mifly.core.validate import as_finite_array, check_range
from mifly.field.sitl.board import SitlBoardProcess, truth_line
from mifly.field.sitl.patterns import PATTERNS, make_pattern
from mifly.field.sitl.links import AutopilotError
from mifly.field.sitl.px4 import Px4Error, Px4Links, Px4Process, px4_urls, sitl_parameters
from mifly.field.sitl.report import TruthLog, error_table, ev_fusion, field_of_view, leg_directions, outage_recovery
from mifly.field.sitl.truth import AnchorPlacement, TruthSmoother, truth_from_hil, truth_in_anchor_frame

__all__ = ["SitlSettings", "SitlResult", "sitl", "sitl_calibration", "RunProcess", "OUTAGE_S"]

#: How long ``unplug_at`` pulls the H radar's cable, s.
OUTAGE_S = 2.0
#: Half-power half-beamwidths of the simulated radar and anchor antennas (mifly.sim.Scenario defaults), deg.
RADAR_HALF_ANGLE_DEG = 35.0
ANCHOR_HALF_ANGLE_DEG = 45.0


@dataclass
class SitlSettings:
    """What ``mifly sitl`` flies (its options; hw_docs/sitl.md §2).

    Attributes:
        px4_build: a PX4 ``build/px4_sitl_sih`` directory to start PX4 from, or None to attach to a running one.
        seconds: the pattern's length (the hold for ``hover``), s.
        pattern: ``hover``, ``square`` or ``figure8``.
        anchor_heading_deg: the anchor's heading as the autopilot's compass gives it (told to the localizer).
        start_m: (3,) the start point in the anchor frame, m.
        anchor_height_m: height of the anchor's phase centre above the ground the vehicle starts on, m.
        unplug_at_s: pull the H radar's cable this long after the pattern began, for ``OUTAGE_S``; None = never.
        frame_interval_s: the H radar's frame interval (V's is 4 % longer), s.
        record: flight recording path (None: a temporary file, removed at the end).
        seed: the simulated radars' and anchor's seed.
        settle_s: hold at the start point before the pattern begins, s.
        yaw_settle_s: wait at least this long after PX4 answers before its heading is compared with the truth, s.
        yaw_settle_window_s, yaw_settled_deg, yaw_settle_max_s: then until PX4's heading offset from the truth has
            changed by less than ``yaw_settled_deg`` over the last ``yaw_settle_window_s``, at most
            ``yaw_settle_max_s`` in all (after the first 8 s PX4's heading was seen to move on by 0.65° before it
            settled, with the declination set for an anchor at 210°; hw_docs/sitl.md §3).
        calibration_file: the drone's calibration file ``mifly run`` is given (required; ``mifly sitl`` writes the
            simulated drone's true calibration, as ``mifly rehearse`` gives its localizer).
        run_foxglove: ``[HOST:]PORT`` for ``mifly run --foxglove`` (its live view), or None.
        autopilot: "px4" (PX4 SITL with SIH; ``px4_build`` its build directory) or "ardupilot" (ArduCopter SITL;
            ``px4_build`` its ``build/sitl`` directory; hw_docs/sitl-ardupilot.md).
        instance: the PX4 SITL instance (``px4 -i N``): its ports are the defaults' + N.
        gcs_url, truth_url, companion_url: the three links (pymavlink connection strings; None: those of PX4 SITL
            ``instance``, :func:`mifly.field.sitl.px4.px4_urls`; hw_docs/sitl.md §2).
    """

    px4_build: str | None
    seconds: float = 60.0
    pattern: str = "hover"
    anchor_heading_deg: float = 30.0
    start_m: tuple = (0.0, -2.0, 0.0)
    anchor_height_m: float = 1.0
    unplug_at_s: float | None = None
    frame_interval_s: float = 0.030
    record: str | None = None
    seed: int = 0
    settle_s: float = 5.0
    yaw_settle_s: float = 8.0
    yaw_settle_window_s: float = 5.0
    yaw_settled_deg: float = 0.2
    yaw_settle_max_s: float = 60.0
    attitude_rate_hz: float = 200.0
    truth_rate_hz: float = 100.0
    plot: str | None = None
    instance: int = 0
    autopilot: str = "px4"
    calibration_file: str | None = None
    run_foxglove: str | None = None
    gcs_url: str | None = None
    truth_url: str | None = None
    companion_url: str | None = None
    autopilot_params: tuple = ()

    def __post_init__(self):
        self.autopilot_params = autopilot_overrides(self.autopilot_params)
        check_range(self.seconds, "seconds", 1.0, 3600.0)
        if self.pattern not in PATTERNS:
            raise ValueError(f"pattern must be one of {', '.join(PATTERNS)}, got {self.pattern!r}")
        check_range(self.anchor_heading_deg, "anchor_heading_deg", -360.0, 360.0)
        s = as_finite_array(self.start_m, "start_m", shape=(3,))
        if not (s[1] < -0.5 and math.hypot(s[0], s[2]) < -s[1]):
            raise ValueError("start must be in front of the anchor (y < −0.5 m, within 45° of its boresight), got "
                             f"{tuple(float(v) for v in s)}")
        self.start_m = tuple(float(v) for v in s)
        check_range(self.anchor_height_m, "anchor_height_m", 0.2, 10.0)
        if self.start_m[2] <= -self.anchor_height_m + 0.3:
            raise ValueError(f"start z must be at least 0.3 m above the ground (z > {-self.anchor_height_m + 0.3:g} "
                             f"with the anchor {self.anchor_height_m:g} m up), got {self.start_m[2]:g}")
        if self.unplug_at_s is not None:
            check_range(self.unplug_at_s, "unplug_at_s", 0.0, self.seconds - OUTAGE_S)
        check_range(self.frame_interval_s, "frame_interval_s", 0.011, 1.0)
        check_range(self.yaw_settle_s, "yaw_settle_s", 0.0, 600.0)
        check_range(self.yaw_settle_window_s, "yaw_settle_window_s", 0.0, 60.0)
        check_range(self.yaw_settled_deg, "yaw_settled_deg", 0.0, 10.0)
        check_range(self.yaw_settle_max_s, "yaw_settle_max_s", self.yaw_settle_s, 3600.0)
        if not self.calibration_file or not os.path.isfile(self.calibration_file):
            raise ValueError(f"calibration_file must be an existing calibration file, got {self.calibration_file!r}")
        if self.autopilot not in ("px4", "ardupilot"):
            raise ValueError(f"autopilot must be 'px4' or 'ardupilot', got {self.autopilot!r}")
        if self.autopilot == "ardupilot":
            from mifly.field.sitl.ardupilot import instance_urls

            gcs, companion = instance_urls(self.instance)
            urls = {"gcs": gcs, "truth": gcs, "companion": companion}
        else:
            urls = px4_urls(self.instance)
        self.gcs_url = self.gcs_url or urls["gcs"]
        self.truth_url = self.truth_url or urls["truth"]
        self.companion_url = self.companion_url or urls["companion"]


#: The clock mapping's window for a simulated autopilot, s: PX4 SIH's clock ran 3 % slow against the host's over a
#: loaded 80-s flight and stepped by 0.5 s within seconds, which the 30-s default trailed by 0.15 s and more.
SITL_TIMESYNC_WINDOW_S = 3.0


def fell_behind(summary: dict | None, boards: dict) -> bool:
    """Whether the loop fell behind: `mifly run` lost pairs to lateness — a full backlog, too old when their turn
    came, or frames the boards delivered late against their schedule, as `run` itself counts it
    (:func:`mifly.field.records.late_pairs`) — or the emulators synthesized more than 5 % of their frames from
    truth propagated past the newest sample (``boards["propagated_share"]``)."""
    from mifly.field.records import late_pairs

    return bool(summary is not None and late_pairs(summary)) or bool((boards.get("propagated_share") or 0) > 0.05)


@dataclass
class SitlResult:
    report: dict
    summary: object = None
    px4_log: str | None = None
    behind: bool = False
    error: str | None = None  # why PX4 did not fly the whole flight (the report covers what it did)


class _Recorder:
    """The truth relay and log: every HIL_STATE_QUATERNION → the boards (once the anchor is placed) and the log."""

    def __init__(self, home: tuple, latency_s: float, to_sample=None):
        self.home = home
        self.to_sample = to_sample or (lambda msg, t, home, latency_s: truth_from_hil(msg, t, home=home,
                                                                                       latency_s=latency_s))
        self.latency_s = latency_s
        self.smoother = TruthSmoother()
        self.placement: AnchorPlacement | None = None
        self.boards: list = []
        self.lock = threading.Lock()
        self.ned: list = []  # (t, p_ned smoothed, q_ned_frd)
        self.anchor_frame: list = []  # (t, p_a, R_df_a)
        self.views: list = []  # live views shown the truth (every 5th sample)

    def __call__(self, msg, t_host_s: float) -> None:
        sample = self.to_sample(msg, t_host_s, self.home, self.latency_s)
        p = self.smoother.update(sample)
        with self.lock:
            self.ned.append((sample.t_s, p, sample.q_ned_frd))
            placement = self.placement
        if placement is None:
            return
        p_a, R, v_a, w = truth_in_anchor_frame(sample, placement, p)
        line = truth_line(sample.t_s, p_a, R, v_a, w)
        for b in self.boards:
            b.command(line)
        with self.lock:
            self.anchor_frame.append((sample.t_s, p_a, R))
            n = len(self.anchor_frame)
        if self.views and n % 5 == 0:
            from mifly.core.frames import matrix_to_quat

            q = matrix_to_quat(R)
            for view in self.views:
                view.publish_truth_pose(sample.t_s, p_a, q)

    def latest_ned(self):
        with self.lock:
            return self.ned[-1] if self.ned else None

    def truth_log(self) -> TruthLog:
        with self.lock:
            rows = list(self.anchor_frame)
        t, keep = [], []
        for i, r in enumerate(rows):
            if not t or r[0] > t[-1]:
                t.append(r[0])
                keep.append(i)
        return TruthLog(np.array(t), np.array([rows[i][1] for i in keep]).reshape(-1, 3),
                        np.array([rows[i][2] for i in keep]).reshape(-1, 3, 3))


def _yaw_deg(q) -> float:
    w, x, y, z = (float(v) for v in q)
    return math.degrees(math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)))


def _wrap_deg(a: float) -> float:
    return (a + 180.0) % 360.0 - 180.0


def sitl_calibration(seed: int, heading_deg: float):
    """The simulated drone's true calibration (its radars' as the emulators of ``seed`` build them), with the
    heading: what ``mifly sitl`` gives ``mifly run`` (``calibration.save_calibration`` writes it)."""
    from mifly.core.calibration_record import Calibration
    from mifly.field.rehearsal import flight_for

    _, _, true_cal = flight_for(int(seed), 1.0)
    return Calibration(radars=true_cal.radars, imu_time_offset_s=0.0, heading_deg=float(heading_deg))


def sitl(settings: SitlSettings, *, stop: threading.Event | None = None, observers=(), log=None) -> SitlResult:
    """Fly one closed-loop flight (module docstring); returns the report (hw_docs/sitl.md §5). ``log(line)``:
    progress lines for the operator (stderr in the CLI). Raises :class:`mifly.field.sitl.links.AutopilotError` when the autopilot cannot be started or
    does not fly (the message says which step)."""
    from mifly.field.mavlink.fc_frames import ned_from_anchor as ned_from_anchor_deg
    from mifly.field.rehearsal import flight_for

    say = log or (lambda line: None)
    stop = stop or threading.Event()
    D = float(settings.anchor_heading_deg)
    # the declination that makes PX4's heading of an anchor facing true north equal D (module docstring)
    px4 = None
    ardu = settings.autopilot == "ardupilot"
    if ardu:
        from mifly.field.sitl import ardupilot as ap
    if settings.px4_build is not None and ardu:
        # ArduCopter's SITL takes the heading it starts with: the vehicle faces the anchor, its compass reads D
        lat, lon, alt, _ = ap.DEFAULT_HOME
        px4 = ap.ArduPilotProcess(settings.px4_build, {**ap.sitl_parameters(), **dict(settings.autopilot_params)},
                                  home=(lat, lon, alt, D),
                                  instance=settings.instance)
    elif settings.px4_build is not None:
        px4 = Px4Process(settings.px4_build, {**sitl_parameters(mag_declination_deg=_wrap_deg(D)),
                                              **dict(settings.autopilot_params)},
                         instance=settings.instance)
    scenario, _, _ = flight_for(settings.seed, 1.0)
    home = None
    rec = None
    links = None
    boards: dict = {}
    tmp_record = None
    record = settings.record
    if record is None:
        fd, tmp_record = tempfile.mkstemp(prefix="mifly-sitl-", suffix=".mcap")
        os.close(fd)
        os.unlink(tmp_record)
        record = tmp_record
    run_out: dict = {}
    flight: dict = {"events": []}
    completed = False  # the flight ran to its end: the autopilot's working directory is not needed afterwards
    try:
        if px4 is not None:
            say(f"starting {'ArduCopter SITL' if ardu else 'PX4 SITL (SIH)'} from {px4.build_dir}; its console: "
                f"{px4.log_path}")
            px4.start()
        rec_holder: dict = {}
        on_truth = lambda m, t: rec_holder["rec"](m, t) if "rec" in rec_holder else None  # noqa: E731
        if ardu:
            links = ap.ArduPilotLinks(gcs_url=settings.gcs_url, on_truth=on_truth)
        else:
            links = Px4Links(gcs_url=settings.gcs_url, truth_url=settings.truth_url, on_truth=on_truth)
        links.start()
        links.wait_heartbeat(60.0)
        if px4 is not None and settings.autopilot_params:  # verify after write: a typo must not fly on the default
            verify_parameters(links, settings.autopilot_params, bytewise=not ardu)
            say("autopilot parameters read back: " + ", ".join(f"{n}={v:g}" for n, v in settings.autopilot_params))
        if ardu:  # the truth and the streams first: the home is where the truth began; then the EKF origin
            ap.request_streams(links, settings.truth_rate_hz)
            home = ap.home_of(links)
            ap.set_origin(links, *home)
            rec = _Recorder(home, latency_s=0.003,
                            to_sample=lambda m, t, h, lat: ap.truth_sample_from(m, t, h, latency_s=lat))
        else:
            home = _home(links)
            rec = _Recorder(home, latency_s=0.002)
        rec_holder["rec"] = rec
        if not ardu:
            links.set_message_interval(115, settings.truth_rate_hz, link=links.truth)  # HIL_STATE_QUATERNION
            links.set_message_interval(93, 0.0, link=links.truth)  # HIL_ACTUATOR_CONTROLS (200 Hz there): unread
            links.quiet_ground_station_link()
            for msg_id, hz in ((230, 10.0), (32, 10.0), (331, 10.0), (245, 2.0), (31, 20.0)):
                links.set_message_interval(msg_id, hz)
        links.wait_for(lambda: rec.latest_ned() is not None, 20.0, "the ground truth")
        # --- where the anchor goes: PX4's yaw against the true yaw, once its estimator has settled ----------------
        say(f"waiting for the autopilot's heading estimate to settle (at least {settings.yaw_settle_s:g} s, then "
            f"until its offset from the truth moves less than {settings.yaw_settled_deg:g}° in "
            f"{settings.yaw_settle_window_s:g} s, at most {settings.yaw_settle_max_s:g} s)")
        t_settle0 = time.monotonic()
        stop.wait(settings.yaw_settle_s)
        offsets: list = []  # (host s, PX4 yaw − true yaw, unwrapped about the first)
        while True:
            att = links.wait_for(lambda: _px4_attitude(links), 10.0, "PX4's attitude (ATTITUDE_QUATERNION)")
            truth_now = rec.latest_ned()
            offset = _wrap_deg(_yaw_deg(att) - _yaw_deg(truth_now[2]))
            now = time.monotonic()
            if offsets:
                offset = offsets[0][1] + _wrap_deg(offset - offsets[0][1])
            offsets.append((now, offset))
            recent = [o for t, o in offsets if t >= now - settings.yaw_settle_window_s]
            settled = (now - offsets[0][0] >= settings.yaw_settle_window_s
                       and max(recent) - min(recent) < settings.yaw_settled_deg)
            if settled or stop.is_set() or now - t_settle0 >= settings.yaw_settle_max_s:
                break
            stop.wait(0.5)
        offset = _wrap_deg(offset)
        yaw_settle = {"seconds": round(time.monotonic() - t_settle0, 2), "settled": bool(settled),
                      "moved_deg": round(offsets[-1][1] - offsets[0][1], 3)}
        if not settled:
            say(f"the autopilot's heading estimate did not settle within {settings.yaw_settle_max_s:g} s (it moved "
                f"{max(recent) - min(recent):.2f}° in the last {settings.yaw_settle_window_s:g} s): placing the "
                "anchor with the latest")
        h_true = _wrap_deg(D - offset)
        facing = _wrap_deg(h_true - _yaw_deg(truth_now[2]))
        if abs(facing) > 20.0:
            raise AutopilotError(f"the vehicle would not face the anchor: PX4's heading is {_yaw_deg(att):.1f}° where an "
                           f"anchor at {D:g}° needs about {D:g}°; start PX4 with EKF2_MAG_DECL so that it reads the "
                           "anchor heading while the vehicle faces it (hw_docs/sitl.md §3), or give --px4")
        start = np.array(settings.start_m)
        ground_a = np.array([start[0], start[1], -settings.anchor_height_m])
        p_anchor = np.asarray(truth_now[1]) - ned_from_anchor_deg(h_true) @ ground_a
        placement = AnchorPlacement(p_anchor, h_true)
        flight["placement"] = {"anchor_ned_m": [round(float(v), 4) for v in p_anchor],
                               "heading_true_deg": round(h_true, 3), "px4_yaw_offset_deg": round(offset, 3),
                               "yaw_settle": yaw_settle}
        say(f"anchor placed: true heading {h_true:.1f}° (the autopilot's yaw is {offset:+.1f}° from the truth), "
            f"at NED {np.round(p_anchor, 3).tolist()}")
        # --- the boards, fed with the truth from now on ---------------------------------------------------------
        for name in ("H", "V"):
            boards[name] = SitlBoardProcess(name, settings.seed)
        for b in boards.values():
            b.wait_ready(60.0)
        with rec.lock:
            rec.boards = list(boards.values())
            rec.placement = placement
        views = [o for o in observers if hasattr(o, "publish_setpoint_pose")]
        rec.views = views  # the loop's live view: the truth and the setpoints (the pipeline's: run's own)
        # --- mifly run itself, in its own process (as on a companion computer), on the onboard link -------------
        run_proc = RunProcess(_run_argv(settings, boards, scenario, record, D), say=say)
        run_out["process"] = run_proc
        say("mifly run started: " + " ".join(run_proc.argv[3:]))
        flight["t_stream_s"] = time.monotonic()
        try:
            _fly(settings, links, rec, boards, flight, stop, say, views)
        except AutopilotError as exc:  # PX4 did not fly: the report still says how far it got (exit 16 after it)
            flight["error"] = str(exc)
            say(f"stopped: {exc}")
            if links.armed():  # never leave it flying: land (an attached PX4 keeps running)
                try:
                    links.land()
                    links.wait_for(lambda: not links.armed(), 40.0, "disarming after the landing")
                except AutopilotError as exc2:
                    flight["events"].append(str(exc2))
        completed = "error" not in flight
    finally:
        px4_log = None
        if "process" in run_out:
            run_out["summary"], run_out["run_exit"] = run_out["process"].stop()
        for b in boards.values():
            b.close()
        if links is not None:
            links.close()
        if px4 is not None:
            px4.stop()
            if completed:  # its console and flight logs (~20 MB a minute) are kept only where a flight failed
                px4.discard()
            else:
                px4_log = px4.log_path
                say(f"the autopilot's console and logs are kept in {px4.workdir}")
    summary = run_out.get("summary")
    report = _report(settings, flight, rec, links, summary, record, boards)
    if tmp_record is not None:
        try:
            os.unlink(tmp_record)
        except OSError:
            pass
        report["record"] = None
    if settings.plot:
        _plot(settings.plot, settings, flight, rec, record_fixes=flight.get("fixes"))
        report["plot"] = settings.plot
    behind = fell_behind(summary, report["boards"])
    report["behind"] = behind
    report["error"] = flight.get("error")
    return SitlResult(report=report, summary=summary, px4_log=px4_log, behind=behind,
                      error=flight.get("error"))


def _run_argv(settings: SitlSettings, boards: dict, scenario, record: str, heading_deg: float) -> list:
    """``mifly run``'s arguments for this flight: the two emulated boards, PX4's onboard link, the anchor's
    frequencies, the calibration file, the heading, the frame interval, the recording, JSON at the end."""
    argv = ["--radar-h", boards["H"].device_path, "--radar-v", boards["V"].device_path,
            "--mavlink", settings.companion_url, "--anchor-h-hz", repr(float(scenario.anchor.f_h_hz)),
            "--anchor-v-hz", repr(float(scenario.anchor.f_v_hz)), "--calibration", settings.calibration_file,
            "--anchor-heading-deg", repr(float(heading_deg)),
            "--frame-interval-ms", repr(round(settings.frame_interval_s * 1e3, 6)),
            "--timesync-window-s", repr(float(SITL_TIMESYNC_WINDOW_S)),
            "--record", record, "--overwrite", "--json"]
    if settings.run_foxglove is not None:
        argv += ["--foxglove", settings.run_foxglove]
    return argv


class RunProcess:
    """``mifly run`` in a child process: its JSON summary on stdout, its status lines on stderr (kept in a file,
    shown on failure). :meth:`stop` interrupts it as Ctrl-C would and returns ``(summary dict or None, exit)``."""

    def __init__(self, argv: list, *, say=None):
        import subprocess
        import sys

        self.argv = [sys.executable, "-m", "mifly.cli.main", "run", *argv]
        fd, self.stderr_path = tempfile.mkstemp(prefix="mifly-sitl-run-", suffix=".log")
        os.close(fd)
        self._err = open(self.stderr_path, "w")
        env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
        self._proc = subprocess.Popen(self.argv, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE, stderr=self._err,
                                      text=True, env=env)
        self.say = say

    def alive(self) -> bool:
        return self._proc.poll() is None

    def stderr_tail(self, n: int = 5) -> str:
        try:
            with open(self.stderr_path, errors="replace") as fh:
                return " | ".join(line.strip() for line in fh.readlines()[-n:])
        except OSError:
            return ""

    def stop(self, timeout_s: float = 30.0):
        import json
        import signal
        import subprocess

        if self._proc.poll() is None:
            self._proc.send_signal(signal.SIGINT)
        try:
            out, _ = self._proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            out, _ = self._proc.communicate()
        self._err.close()
        summary = None
        for line in (out or "").splitlines():
            if line.startswith("{"):
                try:
                    summary = json.loads(line)
                except ValueError:
                    pass
        if summary is None:  # keep its log: the operator needs it
            if self.say is not None:
                self.say(f"mifly run ended (exit {self._proc.returncode}) without a summary: {self.stderr_tail()} "
                         f"(its log: {self.stderr_path})")
            return summary, self._proc.returncode
        try:
            os.unlink(self.stderr_path)
        except OSError:
            pass
        return summary, self._proc.returncode


def _home(links: Px4Links) -> tuple:
    """SIH's home (the projection's reference): its SIH_LOC_LAT0 / _LON0 / _H0 parameters."""
    out = read_parameters(links, ("SIH_LOC_LAT0", "SIH_LOC_LON0", "SIH_LOC_H0"), what="(is this SIH?)")
    return tuple(float(out[n].param_value) for n in ("SIH_LOC_LAT0", "SIH_LOC_LON0", "SIH_LOC_H0"))


def read_parameters(links, names, *, what: str = "") -> dict:
    """``{name: PARAM_VALUE message}`` read back from the autopilot (PARAM_REQUEST_READ, up to five tries of 1 s each
    per name).

    Raises:
        links.Error (an AutopilotError): a name the autopilot did not answer (``what`` is appended to the message).
    """
    out = {}
    for name in names:
        n0 = len(links.messages("PARAM_VALUE"))
        for _attempt in range(5):
            links.gcs.mav.param_request_read_send(links.target[0], links.target[1], name.encode(), -1)
            try:
                _, m = links.wait_for(lambda: next((x for x in links.messages("PARAM_VALUE")[n0:]
                                                   if x[1].param_id == name), None), 1.0, f"parameter {name}")
                out[name] = m
                break
            except AutopilotError:
                continue
        if name not in out:
            raise links.Error(f"the autopilot did not answer the parameter {name} {what}".rstrip())
    return out


def parameter_value(msg, *, bytewise: bool) -> float:
    """A PARAM_VALUE's value: integer types carried bytewise in the float's bits (PX4, ``bytewise``) or cast to
    float (ArduPilot); MAVLink's parameter protocol allows both (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE)."""
    v = float(msg.param_value)
    kind = int(getattr(msg, "param_type", 9))
    if bytewise and kind in _INT_PARAM_FORMATS:
        return float(struct.unpack(_INT_PARAM_FORMATS[kind], struct.pack("<f", v)[:struct.calcsize(
            _INT_PARAM_FORMATS[kind])])[0])
    return v


#: MAV_PARAM_TYPE → the little-endian struct format of its bytes at the start of the float's four
_INT_PARAM_FORMATS = {1: "<B", 2: "<b", 3: "<H", 4: "<h", 5: "<I", 6: "<i"}


def verify_parameters(links, params, *, bytewise: bool = True) -> None:
    """Read every ``(name, value)`` of ``params`` back and raise ``links.Error`` naming the first the autopilot does
    not hold (unknown to this build, or refused): a typo must not fly silently on the default. ``bytewise``: how
    the autopilot encodes integer parameters (:func:`parameter_value`)."""
    got = read_parameters(links, [n for n, _ in params], what="(unknown to this build?)")
    for name, value in params:
        held = parameter_value(got[name], bytewise=bytewise)
        if not math.isclose(held, float(value), rel_tol=1e-6, abs_tol=1e-6):
            raise links.Error(f"--autopilot-param {name}={value:g}: the autopilot holds {held:g}")


def autopilot_overrides(pairs) -> tuple:
    """``((NAME, value), ...)`` validated: names of upper-case letters, digits and underscores (≤ 16 characters, a
    MAVLink parameter id), values finite numbers (ints kept ints); a later duplicate replaces an earlier one.

    Raises:
        ValueError: naming ``autopilot_params`` and the bad entry.
    """
    out: dict = {}
    for item in pairs:
        if not (isinstance(item, (tuple, list)) and len(item) == 2):
            raise ValueError(f"autopilot_params entries must be (NAME, value), got {item!r}")
        name, value = item
        if not (isinstance(name, str) and 0 < len(name) <= 16 and re.fullmatch(r"[A-Z0-9_]+", name)):
            raise ValueError(f"autopilot_params: {name!r} is not a parameter name (A–Z, 0–9, _; at most 16)")
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ValueError(f"autopilot_params: {name} must be a finite number, got {value!r}")
        out[name] = value
    return tuple(out.items())


def _px4_attitude(links: Px4Links):
    """PX4's attitude estimate (w, x, y, z), body FRD → NED: its ATTITUDE_QUATERNION on the ground-station link
    (what the localizer gets on the onboard link)."""
    a = links.last("ATTITUDE_QUATERNION")
    return None if a is None else [a[1].q1, a[1].q2, a[1].q3, a[1].q4]


def _fly(settings: SitlSettings, links: Px4Links, rec: _Recorder, boards: dict, flight: dict,
         stop: threading.Event, say, views=()) -> None:
    """Wait for EV fusion, arm in offboard, climb, settle, fly the pattern (with the outage), land."""
    from mifly.field.mavlink.fc_frames import ned_from_anchor as ned_from_anchor_deg

    D = float(settings.anchor_heading_deg)
    R_ned_a = ned_from_anchor_deg(D)  # PX4's local frame is the anchor frame turned to NED (hw_docs/sitl.md §3)
    yaw = math.radians(D)
    start = np.array(settings.start_m)
    pattern = make_pattern(settings.pattern, start, settings.seconds)
    flight["pattern"] = pattern
    state = {"target": start.copy(), "vel": np.zeros(3), "t_pattern0": None, "run": True}

    def setpoints():
        while state["run"] and not stop.is_set():
            if state["t_pattern0"] is not None:
                p, v, a = pattern.setpoint_full(time.monotonic() - state["t_pattern0"])
            else:
                p, v, a = state["target"], state["vel"], np.zeros(3)
            if ardu:  # ArduCopter: position and velocity (its acceleration field is not what feeds its controller)
                links.send_setpoint(R_ned_a @ p, R_ned_a @ v, yaw)
            else:
                links.send_setpoint(R_ned_a @ p, R_ned_a @ v, yaw, R_ned_a @ a)
            for view in views:
                view.publish_setpoint_pose(time.monotonic(), p, (1.0, 0.0, 0.0, 0.0))
            time.sleep(0.05)

    ardu = settings.autopilot == "ardupilot"
    if ardu:
        from mifly.field.sitl import ardupilot as ap
    say("waiting for the autopilot to fuse the poses (horizontal and vertical position valid)")
    links.wait_for(lambda: (ap.fused(links) if ardu else _fused(links)), 60.0,
                   "external-vision fusion (no valid position from our poses)")
    flight["t_fused_s"] = time.monotonic()
    sender = threading.Thread(target=setpoints, name="sitl-setpoints", daemon=True)
    if not ardu:  # PX4 takes off towards the setpoints it is streamed before offboard; ArduCopter after its take-off
        sender.start()
    try:
        stop.wait(1.0)
        result = links.set_mode("offboard")
        if result != 0:
            raise AutopilotError(f"the autopilot refused offboard/GUIDED mode (MAV_RESULT {result}); its messages: "
                           f"{'; '.join(links.statustexts()[-3:])}")
        # a pre-flight check may fail for a while (a pose late, ArduCopter's "Gyros inconsistent" while its
        # simulated IMUs settle after boot): try again for up to 30 s, as a ground station's operator does
        for _attempt in range(30):
            result = links.arm(True)
            if result == 0 or stop.wait(1.0):
                break
        if result != 0:
            raise AutopilotError(f"the autopilot refused to arm (MAV_RESULT {result}); its messages: "
                           f"{'; '.join(links.statustexts()[-3:])}")
        flight["t_armed_s"] = time.monotonic()
        if ardu:  # GUIDED: the take-off command first; a position target during the take-off would end it
            result = ap.takeoff(links, float(settings.anchor_height_m + start[2]))
            if result != 0:
                raise AutopilotError(f"ArduCopter refused the take-off (MAV_RESULT {result}); its messages: "
                               f"{'; '.join(links.statustexts()[-3:])}")
            links.wait_for(lambda: ap.takeoff_complete(links), 40.0, "the take-off (EXTENDED_SYS_STATE in the air)")
            sender.start()
        say("armed; climbing to the start point")
        links.wait_for(lambda: _near(rec, start, 0.3), 40.0, "reaching the start point (within 30 cm)")
        flight["t_start_reached_s"] = time.monotonic()
        stop.wait(settings.settle_s)
        t0 = time.monotonic()
        state["t_pattern0"] = t0
        flight["t_pattern0_s"] = t0
        say(f"flying the {settings.pattern} pattern for {pattern.duration_s:.1f} s")
        if settings.unplug_at_s is not None:
            board = boards["H"]
            t_out = t0 + settings.unplug_at_s
            _sleep_until(t_out, stop)
            board.command("unplug")
            flight["t_unplug_s"] = time.monotonic()
            say(f"H radar unplugged for {OUTAGE_S:g} s")
            _sleep_until(t_out + OUTAGE_S, stop)
            board.command("replug")
            flight["t_replug_s"] = time.monotonic()
        _sleep_until(t0 + pattern.duration_s, stop)
        flight["t_pattern_end_s"] = time.monotonic()
        state["t_pattern0"] = None
        state["target"] = start.copy()
        say("landing")
        links.land()
        flight["t_land_s"] = time.monotonic()
        try:
            links.wait_for(lambda: not links.armed(), 40.0, "disarming after the landing")
        except AutopilotError as exc:
            flight["events"].append(str(exc))
        flight["t_end_s"] = time.monotonic()
    finally:
        state["run"] = False
        if sender.is_alive():
            sender.join(1.0)


def _sleep_until(t: float, stop: threading.Event) -> None:
    while not stop.is_set():
        left = t - time.monotonic()
        if left <= 0:
            return
        stop.wait(min(left, 0.2))


def _fused(links: Px4Links) -> bool:
    es = links.last("ESTIMATOR_STATUS")
    return bool(es and (es[1].flags & 24) and (es[1].flags & 32))


def _near(rec: _Recorder, target_a, within_m: float) -> bool:
    with rec.lock:
        last = rec.anchor_frame[-1] if rec.anchor_frame else None
    return last is not None and float(np.linalg.norm(last[1] - target_a)) <= within_m


def _report(settings: SitlSettings, flight: dict, rec: _Recorder | None, links: Px4Links | None, summary,
            record: str, boards: dict) -> dict:
    from mifly.flight_recording import FlightRecordingReader

    truth = rec.truth_log() if rec is not None else TruthLog(np.zeros(0), np.zeros((0, 3)), np.zeros((0, 3, 3)))
    out: dict = {"pattern": settings.pattern, "seconds": settings.seconds,
                 "anchor_heading_deg": settings.anchor_heading_deg, "start_m": list(settings.start_m),
                 "frame_interval_ms": round(settings.frame_interval_s * 1e3, 3),
                 "placement": flight.get("placement"), "events": flight.get("events", []),
                 "autopilot_params": dict(settings.autopilot_params)}
    # our poses against the truth at their fix instants
    fixes = []
    try:
        with FlightRecordingReader(record) as r:
            for f in r.fixes():
                if f.get("position_m") is not None and f.get("sent"):  # the poses PX4 was given
                    fixes.append((float(f["t_s"]), np.array(f["position_m"], dtype=float),
                                  int(f.get("reset_counter") or 0)))
    except (OSError, ValueError):
        pass
    flight["fixes"] = fixes
    t_fix = np.array([f[0] for f in fixes])
    ok = truth.covers(t_fix) if t_fix.size else np.zeros(0, bool)
    err = (np.array([f[1] for f in fixes])[ok] - truth.at(t_fix[ok])) if ok.any() else np.zeros((0, 3))
    out["pose_error_m"] = error_table(err)
    out["poses"] = {"fixes": len(fixes), "scored": int(ok.sum())}
    # the hold error of the truth against the setpoint, over the pattern
    pattern = flight.get("pattern")
    t0 = flight.get("t_pattern0_s")
    t1 = flight.get("t_pattern_end_s")
    if pattern is not None and t0 is not None and t1 is not None and len(truth):
        w = truth.window(t0, t1)
        if settings.unplug_at_s is not None:  # the outage and 3 s after it are scored separately
            w &= ~truth.window(t0 + settings.unplug_at_s, t0 + settings.unplug_at_s + OUTAGE_S + 3.0)
        sp = np.array([pattern.setpoint(t - t0)[0] for t in truth.t_s[w]]).reshape(-1, 3)
        out["hold_error_m"] = error_table(truth.position_m[w] - sp)
        out["field_of_view"] = field_of_view(truth, truth.window(flight.get("t_armed_s", t0), t1),
                                             radar_half_angle_deg=RADAR_HALF_ANGLE_DEG,
                                             anchor_half_angle_deg=ANCHOR_HALF_ANGLE_DEG)
        if pattern.legs:
            out["legs"] = leg_directions(pattern.legs, truth, t0)
        if settings.unplug_at_s is not None and "t_unplug_s" in flight:
            out["unplug"] = outage_recovery(truth, lambda t: pattern.setpoint(t - t0)[0], flight["t_unplug_s"],
                                            flight["t_replug_s"])
            out["unplug"]["stale_poses"] = int(sum(1 for f in fixes if flight["t_unplug_s"] + 0.15 < f[0]
                                                   < flight["t_replug_s"]))
            before = [f[2] for f in fixes if f[0] < flight["t_unplug_s"]]
            after = [f[2] for f in fixes if f[0] > flight["t_replug_s"]]
            out["unplug"]["reset_counter"] = {"before": before[-1] if before else None,
                                              "after": after[0] if after else None}
    else:
        out["hold_error_m"] = error_table(np.zeros((0, 3)))
    # PX4's side
    if links is not None:
        ardu = settings.autopilot == "ardupilot"
        es = links.messages("EKF_STATUS_REPORT" if ardu else "ESTIMATOR_STATUS")
        t_es = np.array([t for t, _ in es])
        flags = np.array([m.flags for _, m in es], dtype=np.int64)
        t_first_pose = fixes[0][0] if fixes else None
        out["ev"] = ev_fusion(t_es, flags, t_first_pose, flight.get("t_armed_s", np.inf), flight.get("t_land_s", 0.0))
        out["ev"]["first_fusion_s"] = (round(flight["t_fused_s"] - t_first_pose, 3)
                                       if "t_fused_s" in flight and t_first_pose is not None else None)
        w = (t_es >= flight.get("t_armed_s", np.inf)) & (t_es <= flight.get("t_land_s", 0.0))
        ratios = {}
        attrs = ((("horizontal", "pos_horiz_variance"), ("vertical", "pos_vert_variance")) if ardu else
                 (("horizontal", "pos_horiz_ratio"), ("vertical", "pos_vert_ratio")))
        for key, attr in attrs:  # EKF3's *_variance fields are the square roots of its test ratios
            v = np.array([getattr(m, attr) for _, m in es], dtype=float)[w] if w.any() else np.zeros(0)
            if ardu:
                v = v * v
            v = v[np.isfinite(v)]
            ratios[key] = ({"p50": round(float(np.percentile(v, 50)), 3), "p90": round(float(np.percentile(v, 90)), 3),
                            "max": round(float(v.max()), 3)} if v.size else None)
        out["ev_test_ratio"] = ratios
        out["px4_heading_error_deg"] = _heading_error(links.messages("ATTITUDE_QUATERNION"), rec, flight)
        out["ekf_position_error_m"] = _ekf_error(links.messages("LOCAL_POSITION_NED"), truth, settings, flight)
        out["autopilot"] = settings.autopilot
        out["resets"] = {"ours": int(summary["resets"]) if summary is not None else None}
        out["truth"] = {"samples": links.truth_count, "rejected": links.truth_bad,
                        "rate_hz": round(links.truth_count / max(1e-9, (flight.get("t_end_s") or time.monotonic())
                                                               - flight.get("t_stream_s", time.monotonic())), 1)
                        if "t_stream_s" in flight else None}
        out["px4_messages"] = links.statustexts()[-10:]
    out["timeline_s"] = {k[2:-2]: round(flight[k] - flight.get("t_stream_s", flight[k]), 3)
                         for k in ("t_fused_s", "t_armed_s", "t_start_reached_s", "t_pattern0_s", "t_unplug_s",
                                   "t_replug_s", "t_pattern_end_s", "t_land_s", "t_end_s") if k in flight}
    stats = {n: b.stats for n, b in boards.items()}
    frames = sum(s.get("frames", 0) for s in stats.values())
    prop = sum(s.get("propagated", 0) for s in stats.values())
    out["boards"] = {"per_radar": stats, "propagated_share": round(prop / frames, 4) if frames else None}
    out["run"] = summary
    out["record"] = record
    return out


def _ekf_error(local_positions: list, truth: TruthLog, settings: SitlSettings, flight: dict) -> dict:
    """The autopilot's own position estimate (LOCAL_POSITION_NED, its local frame = the anchor frame turned to NED
    by the anchor heading) against the truth at the message's arrival, while armed: ``error_table``."""
    from mifly.field.mavlink.fc_frames import ned_from_anchor

    t0, t1 = flight.get("t_armed_s", np.inf), flight.get("t_land_s", flight.get("t_end_s", 0.0))
    rows = [(t, np.array([m.x, m.y, m.z])) for t, m in local_positions if t0 <= t <= t1]
    if not rows or not len(truth):
        return error_table(np.zeros((0, 3)))
    t = np.array([r[0] for r in rows])
    ok = truth.covers(t)
    if not ok.any():
        return error_table(np.zeros((0, 3)))
    est_a = np.array([r[1] for r in rows])[ok] @ ned_from_anchor(settings.anchor_heading_deg)  # NED → anchor axes
    return error_table(est_a - truth.at(t[ok]))


def _heading_error(attitudes: list, rec: "_Recorder | None", flight: dict) -> dict | None:
    """How far PX4's heading strayed, while armed, from the offset it had when the anchor was placed: PX4's yaw
    (its ATTITUDE_QUATERNION, ground-station link) minus the true yaw at the same instant, minus that offset, deg. Our poses
    take PX4's attitude, so this error turns them about the anchor (at 2 m, 1° is 3.5 cm across)."""
    if rec is None or not attitudes or "placement" not in flight:
        return None
    with rec.lock:
        ned = list(rec.ned)
    if not ned:
        return None
    t_true = np.array([r[0] for r in ned])
    yaw_true = np.array([_yaw_deg(r[2]) for r in ned])
    t0, t1 = flight.get("t_armed_s", np.inf), flight.get("t_land_s", flight.get("t_end_s", 0.0))
    base = flight["placement"]["px4_yaw_offset_deg"]
    err = []
    for t, m in attitudes:
        if t0 <= t <= t1:
            i = int(np.clip(np.searchsorted(t_true, t), 0, t_true.size - 1))
            err.append(_wrap_deg(_yaw_deg((m.q1, m.q2, m.q3, m.q4)) - yaw_true[i] - base))
    if not err:
        return None
    e = np.abs(np.array(err))
    return {"p50": round(float(np.median(e)), 3), "p90": round(float(np.percentile(e, 90)), 3),
            "max": round(float(e.max()), 3), "mean_signed": round(float(np.mean(err)), 3)}


def _plot(path: str, settings: SitlSettings, flight: dict, rec: _Recorder | None, record_fixes) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    truth = rec.truth_log() if rec is not None else None
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.5))
    t0 = flight.get("t_pattern0_s")
    pattern = flight.get("pattern")
    if truth is not None and len(truth):
        axes[0].plot(truth.position_m[:, 0], truth.position_m[:, 1], lw=1.0, label="truth (PX4 SIH)")
    if record_fixes:
        P = np.array([f[1] for f in record_fixes])
        axes[0].plot(P[:, 0], P[:, 1], ".", ms=1.5, alpha=0.5, label="MiFly poses")
    if pattern is not None and t0 is not None:
        ts = np.linspace(0, pattern.duration_s, 400)
        S = np.array([pattern.setpoint(t)[0] for t in ts])
        axes[0].plot(S[:, 0], S[:, 1], "k--", lw=1.0, label="setpoint")
        if truth is not None and len(truth):
            w = truth.window(t0, t0 + pattern.duration_s)
            sp = np.array([pattern.setpoint(t - t0)[0] for t in truth.t_s[w]]).reshape(-1, 3)
            e = np.linalg.norm(truth.position_m[w] - sp, axis=1)
            axes[1].plot(truth.t_s[w] - t0, e * 100, lw=1.0, label="|truth − setpoint|")
        if record_fixes and truth is not None and len(truth):
            tf = np.array([f[0] for f in record_fixes])
            ok = truth.covers(tf) & (tf >= t0) & (tf <= t0 + pattern.duration_s)
            if ok.any():
                pe = np.linalg.norm(np.array([f[1] for f in record_fixes])[ok] - truth.at(tf[ok]), axis=1)
                axes[1].plot(tf[ok] - t0, pe * 100, ".", ms=1.5, alpha=0.5, label="|MiFly pose − truth|")
        if "t_unplug_s" in flight:
            axes[1].axvspan(flight["t_unplug_s"] - t0, flight["t_replug_s"] - t0, color="0.85", label="H radar out")
    axes[0].set_xlabel("x (anchor frame, m): along the anchor face")
    axes[0].set_ylabel("y (m): towards the anchor")
    axes[0].set_aspect("equal", adjustable="datalim")
    axes[0].legend(fontsize=8)
    axes[1].set_xlabel("time since the pattern began (s)")
    axes[1].set_ylabel("error (cm)")
    axes[1].legend(fontsize=8)
    fig.suptitle(f"mifly sitl --pattern {settings.pattern}, anchor heading {settings.anchor_heading_deg:g}°")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
