"""``mifly rehearse``: a field deployment without hardware — one simulated flight drives both radar emulators (on
pseudo-terminals, in real time) and an emulated flight controller (loopback UDP); ``mifly run``'s own code path
(:func:`mifly.field.session.run_field`) localizes and sends ODOMETRY; the flight controller compares what it received
with the truth at each message's ``time_usec``.

The flight: a 3D Lissajous trajectory (``mifly.sim.trajectory_3d``) in front of the anchor, the demo's channel and
SNR, the drone's calibration errors of ``mifly.sim.realistic_calibration`` (given to the localizer, as the demo
does), an anchor heading of 35° and the emulated FC's attitude noise. Each board synthesizes every frame for the
instant its chirps start (emulator clock = host monotonic clock, flight time 0 at ``t0``).

With a site (``site=NAME``, one of :data:`mifly.sim.site_scenarios.SITE_SCENARIOS`): the flight is that site
scenario's (several anchors, each with its own clutter and multipath, the trajectory and attitude in the site
frame), both boards synthesize every anchor's echo in each frame (:class:`mifly.sim.site_flight.SiteFrameSynthesizer`)
at 256 samples per chirp — the boards come up configured so, as an operator configures them for a site — and the
pipeline localizes over every anchor of the site (``run --site``'s path); the site frame's +y has the rehearsal's
heading, and the flight controller scores the site-frame poses against the site-frame truth.

Faults (s after streaming starts): ``unplug_at`` pulls the H radar's cable for ``outage_s`` (the pty disappears and comes
back, the board powers up again — as tests/test_driver.py does), ``attitude_gap_at`` stops ATTITUDE_QUATERNION for
``outage_s``, ``link_drop_at`` silences the MAVLink link both ways for ``outage_s``.
"""
from __future__ import annotations

import logging
import math
import os
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from mifly.field.pipeline import PipelineConfig

__all__ = ["RehearsalResult", "rehearse", "REHEARSAL_HEADING_DEG", "outage_report"]

REHEARSAL_HEADING_DEG = 35.0
#: Frames each emulated board keeps synthesized ahead (``Position2GoEmulator(prepare_depth=…)``): the rehearsal's
#: flight is scripted, so a frame can be made before its acquisition — a margin (44 ms of frames at the 11 ms
#: interval) for two boards that share a CPU against a burst of work there; with today's synthesis it was not seen to
#: matter (hw_docs/field.md §7).
BOARD_PREPARE_DEPTH = 4


@dataclass
class RehearsalResult:
    """The run's summary, the poses the flight controller received, the faults' windows, the record path."""

    summary: object  # mifly.field.pipeline.RunSummary
    received: list
    faults: dict
    t0_s: float
    fc_stats: dict
    seconds: float
    record: str | None
    outages: dict = field(default_factory=dict)
    mavlink: dict = field(default_factory=dict)  # the link's trust status at the end (never the key)
    imu: dict | None = None  # with imu_rate_hz: the HIGHRES_IMU stream (session.imu_report + the FC's "fc_sent")
    cpus: dict | None = None  # with split_cpus: {"pipeline": [cpu], "emulators": [cpus]} (None: not split)

    def errors_3d_m(self) -> np.ndarray:
        return np.array([r.position_error_m for r in self.received], dtype=float)

    def fc_stale(self) -> int:
        """Poses the flight controller received that were not newer than the one before (never should be)."""
        t = [r.time_usec for r in self.received]
        return int(sum(1 for a, b in zip(t, t[1:]) if b <= a))

    def to_json(self) -> dict:
        from mifly.field.records import percentile_ms
        from mifly.field.session import trust_json

        s = self.summary.to_json()
        e = self.errors_3d_m()
        extra = {} if self.imu is None else {"imu": dict(self.imu)}
        err = {k: (round(float(np.percentile(e, q)), 5) if e.size else None)
               for k, q in (("p10", 10), ("p50", 50), ("p90", 90))}
        return {"seconds": s["seconds"], "pairs": s["pairs"], "fixes": s["fixes"], "sent": s["sent"],
                "stale_sent": max(s["stale_sent"], self.fc_stale()), "resets": s["resets"], "errors": {"3d": err},
                "latency_ms": {"p50": percentile_ms(self.summary.latency_s, 50),
                               "p99": percentile_ms(self.summary.latency_s, 99)},
                "record": self.record, "stages_ms": s["stages_ms"], "attitude": s["attitude"], "behind": s["behind"],
                "nofix": s["nofix"], "mavlink": trust_json(self.mavlink, self.fc_stats), "velocity": s["velocity"],
                "output": s["output"], "priority": s["priority"], "cpus": self.cpus, **extra,
                **({"ekf": s["ekf"]} if "ekf" in s else {}), **({"gc": s["gc"]} if "gc" in s else {}),
                **({"site": s["site"]} if "site" in s else {})}



def outage_report(received: list, t0_s: float, start_s: float, duration_s: float, grace_s: float = 0.15) -> dict:
    """How the poses the FC received behaved around an outage at flight times ``[start, start + duration]``:
    ``during`` (poses received strictly inside it, after ``grace_s`` for what was in flight — for an attitude gap
    also the propagation horizon, within which a pose is still valid), ``resume_s``
    (first pose after its end − its end, None if none), ``reset_before``/``reset_after`` (reset_counter of the last
    pose before and the first after)."""
    a, b = t0_s + start_s, t0_s + start_s + duration_s
    before = [r for r in received if r.t_host_received_s < a]
    during = [r for r in received if a + grace_s < r.t_host_received_s < b]
    after = [r for r in received if r.t_host_received_s >= b]
    return {"during": len(during), "resume_s": (after[0].t_host_received_s - b) if after else None,
            "reset_before": before[-1].reset_counter if before else None,
            "reset_after": after[0].reset_counter if after else None}


def flight_for(seed: int, seconds: float):
    """``(scenario, trajectory, true calibration)`` of the rehearsal flight for ``seed`` (deterministic). A
    rehearsal recording's info metadata holds ``rehearsal: {seed, seconds, flight_t0_s}``: the truth of a fix at host
    time t is ``trajectory.pose(t − flight_t0_s)``."""
    from mifly.sim import Scenario, realistic_calibration, trajectory_3d
    from mifly.sim.anchor import AnchorModulation
    from mifly.sim.demo import DEMO_SNR_DB_AT_1M

    true_cal = realistic_calibration(seed)
    scenario = Scenario(anchor=AnchorModulation(clock_error_ppm=20.0), true_calibration=true_cal,
                        snr_db_at_1m=DEMO_SNR_DB_AT_1M, seed=seed * 100 + 4)
    trajectory = trajectory_3d(seed * 100 + 4, duration_s=max(seconds + 5.0, 1.0))
    return scenario, trajectory, true_cal


#: Samples per chirp of a site rehearsal's boards: what the site scenarios' anchor frequencies are planned for.
SITE_SAMPLES_PER_CHIRP = 256
#: The boards' frame interval in a site rehearsal when none is given, s (every anchor is searched in every frame).
SITE_FRAME_INTERVAL_S = 0.1


def site_flight_for(name: str, seed: int, seconds: float):
    """``(scenario, world, trajectory, true calibration, site)`` of a rehearsal through the site scenario ``name``
    (deterministic): :func:`mifly.sim.site_scenarios.site_scenario` with the clutter of ``seed``, its flight stretched
    to ``seconds`` + 5 s where it is shorter, the boards' chirp at :data:`SITE_SAMPLES_PER_CHIRP` samples, the
    demo's SNR and the drone's calibration errors of ``realistic_calibration(seed)``. The truth of a fix at host time
    t is ``trajectory.pose(t − flight_t0_s)`` in the site frame."""
    from mifly.sim import Scenario, realistic_calibration
    from mifly.sim.demo import DEMO_SNR_DB_AT_1M
    from mifly.sim.site_scenarios import site_scenario
    from radar_hal.config import ChirpConfig

    scen = site_scenario(name, seed=seed + 1)
    if scen.trajectory.duration_s < seconds + 5.0:
        scen = site_scenario(name, seed=seed + 1, duration_s=seconds + 5.0)
    true_cal = realistic_calibration(seed)
    scenario = Scenario(radar=ChirpConfig().with_(samples_per_chirp=SITE_SAMPLES_PER_CHIRP), true_calibration=true_cal,
                        snr_db_at_1m=DEMO_SNR_DB_AT_1M, seed=seed * 100 + 4)
    return scenario, scen.world, scen.trajectory, true_cal, scen.site


def _trajectory_for(seed: int, seconds: float, site: str | None):
    """The rehearsal flight's trajectory (site frame with ``site``, else the anchor frame)."""
    if site:
        return site_flight_for(site, seed, seconds)[2]
    return flight_for(seed, seconds)[1]


def board_main(argv=None) -> None:
    """Child process: one emulated board on a pty synthesizing the flight. Prints its device path, then obeys
    ``unplug`` / ``replug`` lines on stdin; ends at ``close`` or when stdin closes (the parent is gone)."""
    import signal
    import sys

    from mifly.sim import FrameSynthesizer

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a Ctrl-C reaches the whole group: the parent ends us via stdin
    from radar_hal.emulator import Position2GoEmulator
    from radar_hal.pty_server import PtyServer

    args = (argv or sys.argv[1:])
    name, seed, seconds, t0 = args[:4]
    site = args[4] if len(args) > 4 and args[4] else None
    seed, seconds, t0 = int(seed), float(seconds), float(t0)
    if site:
        from mifly.sim.site_flight import SiteFrameSynthesizer

        scenario, world, trajectory, _, _ = site_flight_for(site, seed, seconds)
        synth = SiteFrameSynthesizer(scenario, world, trajectory, radar=name)
    else:
        scenario, trajectory, _ = flight_for(seed, seconds)
        synth = FrameSynthesizer(scenario, trajectory, radar=name)

    def source(config, frame_number, t_ready_s):
        # the emulator gives the instant the frame became ready; the simulator wants its acquisition start, on the
        # flight's clock (the trajectory is defined before t0 as well, so no clamping: the FC uses the same truth)
        return synth(config, frame_number, t_ready_s - config.frame_duration_s - t0)

    emu = Position2GoEmulator(source, clock=time.monotonic, seed=seed * 2 + ("H", "V").index(name),
                              prepare_depth=BOARD_PREPARE_DEPTH)
    if site:  # configured for the site, as a set-frame-format leaves a board (radar_hal.config)
        from radar_hal.config import frame_format_adc_rate_hz

        emu.s.samples = SITE_SAMPLES_PER_CHIRP
        emu.s.adc_rate_hz = frame_format_adc_rate_hz(SITE_SAMPLES_PER_CHIRP, emu.s.chirp_time_us)
    server = PtyServer(emu).start()
    try:
        sys.stdout.write(server.device_path + "\n")
        sys.stdout.flush()
        for line in sys.stdin:
            cmd = line.strip()
            if cmd == "unplug":
                server.unplug()
            elif cmd == "replug":
                server.replug()
            elif cmd == "close":
                break
    finally:
        server.close()


class _Child:
    """A child process of the rehearsal (one emulated device) driven by lines on its stdin and answering with lines
    on its stdout; pinned to ``cpus`` if given. The device's own interpreter never competes with the pipeline's."""

    def __init__(self, what: str, code: str, args: list, cpus: set | None = None):
        import os
        import subprocess
        import sys

        self.what = what
        # one BLAS thread: an emulator's small matrix products gain nothing from more, and idle BLAS threads that
        # spin compete with the pipeline for this machine's cores (measured: two synthesizing boards 18 % faster)
        env = dict(os.environ, OPENBLAS_NUM_THREADS="1", OMP_NUM_THREADS="1", MKL_NUM_THREADS="1")
        self._proc = subprocess.Popen(
            [sys.executable, "-c", code, *args], stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env,
            preexec_fn=None if cpus is None else (lambda: os.sched_setaffinity(0, cpus)))
        self._lock = threading.Lock()

    def command(self, cmd: str) -> None:
        with self._lock:
            try:
                self._proc.stdin.write(cmd + "\n")
                self._proc.stdin.flush()
            except (OSError, ValueError):
                pass

    def read_line(self, timeout_s: float, failing: str) -> str:
        """The child's next stdout line, or RuntimeError ``failing`` when none comes within ``timeout_s``."""
        import select

        r, _, _ = select.select([self._proc.stdout], [], [], timeout_s)
        line = self._proc.stdout.readline() if r else ""
        if not line.strip():
            raise RuntimeError(f"{failing} (exit code {self._proc.poll()})")
        return line.strip()

    def close(self, last_command: str) -> list[str]:
        """Send ``last_command``, close its stdin, wait for it (killed after 10 s); returns the lines it printed
        that were not read yet."""
        import subprocess

        self.command(last_command)
        try:
            self._proc.stdin.close()
        except OSError:
            pass
        try:
            self._proc.wait(10.0)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait()
        try:
            rest = self._proc.stdout.read().splitlines()
        except (OSError, ValueError):
            rest = []
        self._proc.stdout.close()
        return rest


class BoardProcess(_Child):
    """An emulated Position2Go served by its own process (:func:`board_main`), with the cable pulled and plugged
    back on command."""

    def __init__(self, name: str, seed: int, seconds: float, t0: float, cpus: set | None = None,
                 site: str | None = None):
        super().__init__(f"emulated radar {name}", "from mifly.field.rehearsal import board_main; board_main()",
                         [name, str(seed), repr(float(seconds)), repr(float(t0)), site or ""], cpus)
        self.name = name
        self.device_path: str | None = None

    def wait_ready(self, timeout_s: float) -> str:
        self.device_path = self.read_line(timeout_s, f"emulated radar {self.name} did not start")
        return self.device_path

    def close(self) -> None:
        super().close("close")


def fc_main(argv=None) -> None:
    """Child process: the emulated flight controller of one rehearsal flight (as on its own hardware, it never
    competes with the pipeline for its interpreter). ``argv[0]``: its settings as JSON; the first stdin line is
    ``key HEX`` or ``key -`` (a signing key never goes on a command line); then it prints its connection string and
    obeys ``gap AT DUR``, ``drop AT DUR`` (flight times, s), ``dump`` (one line: the poses received and its stats,
    pickled, base64) and ``stop``."""
    import base64
    import json
    import pickle
    import signal
    import sys

    from mifly.field.mavlink.emulated_fc import EmulatedFlightController

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # a Ctrl-C reaches the whole group: the parent ends us via stdin
    cfg = json.loads((argv or sys.argv[1:])[0])
    key_line = sys.stdin.readline().split()
    key = None if len(key_line) < 2 or key_line[1] == "-" else bytes.fromhex(key_line[1])
    trajectory = _trajectory_for(int(cfg["seed"]), float(cfg["seconds"]), cfg.get("site"))
    fc = EmulatedFlightController(trajectory, heading_deg=cfg["heading_deg"], seed=cfg["seed"],
                                  flight_t0_host_s=cfg["t0"], max_attitude_rate_hz=cfg["attitude_rate_hz"],
                                  attitude_message=cfg["attitude_message"], signing_key=key,
                                  autopilot=cfg["autopilot"])
    fc.start()
    try:
        sys.stdout.write(fc.url_for_companion + "\n")
        sys.stdout.flush()
        for line in sys.stdin:
            words = line.split()
            if not words:
                continue
            if words[0] == "gap":
                fc.attitude_gap(float(words[1]), float(words[2]))
            elif words[0] == "drop":
                fc.link_drop(float(words[1]), float(words[2]))
            elif words[0] == "dump":
                blob = pickle.dumps({"received": fc.received(), "stats": fc.stats()})
                sys.stdout.write(base64.b64encode(blob).decode() + "\n")
                sys.stdout.flush()
            elif words[0] == "stop":
                break
    finally:
        fc.stop()


class FcProcess(_Child):
    """The emulated flight controller in its own process (:func:`fc_main`), with the part of
    :class:`~mifly.field.mavlink.emulated_fc.EmulatedFlightController`'s interface a rehearsal uses."""

    def __init__(self, *, seed: int, seconds: float, t0: float, heading_deg: float, attitude_rate_hz: float,
                 attitude_message: str, autopilot: str, signing_key: bytes | None, cpus: set | None = None,
                 timeout_s: float = 60.0, site: str | None = None):
        import json

        cfg = {"seed": seed, "seconds": seconds, "t0": t0, "heading_deg": heading_deg,
               "attitude_rate_hz": attitude_rate_hz, "attitude_message": attitude_message, "autopilot": autopilot,
               "site": site}
        super().__init__("emulated flight controller", "from mifly.field.rehearsal import fc_main; fc_main()",
                         [json.dumps(cfg)], cpus)
        self.command("key " + ("-" if signing_key is None else bytes(signing_key).hex()))
        self.url_for_companion = self.read_line(timeout_s, "emulated flight controller did not start")
        self._dump: dict | None = None

    def attitude_gap(self, at_s: float, duration_s: float) -> None:
        self.command(f"gap {float(at_s)!r} {float(duration_s)!r}")

    def link_drop(self, at_s: float, duration_s: float) -> None:
        self.command(f"drop {float(at_s)!r} {float(duration_s)!r}")

    def _fetch(self, timeout_s: float = 30.0) -> dict:
        import base64
        import pickle

        if self._dump is None:
            self.command("dump")
            line = self.read_line(timeout_s, "the emulated flight controller did not report what it received")
            self._dump = pickle.loads(base64.b64decode(line))  # our own child's output
        return self._dump

    def received(self) -> list:
        return list(self._fetch()["received"])

    def stats(self) -> dict:
        return dict(self._fetch()["stats"])

    def stop(self) -> None:
        self.close("stop")


def split_emulator_cpus(allowed=None) -> dict | None:
    """``{"pipeline": [c0], "emulators": [c1, …]}`` from the CPUs this process may run on (``allowed``, default
    ``os.sched_getaffinity(0)``): the lowest for the pipeline, the rest for the emulated devices; None with fewer
    than two (nothing to split) or where affinity is not supported.

    Why: the emulated boards synthesize every frame (the simulator's full model), the heaviest work of a rehearsal.
    On the pipeline's CPU they are preempted by its real-time thread, yet the loop's latency was higher there than
    with them on a CPU of their own (``mifly rehearse --json``'s ``latency_ms``: hw_docs/field.md §7 measures both)."""
    try:
        cpus = sorted(os.sched_getaffinity(0) if allowed is None else allowed)
    except (AttributeError, OSError):  # not Linux
        return None
    if len(cpus) < 2:
        return None
    return {"pipeline": cpus[:1], "emulators": cpus[1:]}


def rehearse(seconds: float = 20.0, *, seed: int = 0, unplug_at: float | None = None,
             attitude_gap_at: float | None = None, link_drop_at: float | None = None, outage_s: float = 1.0,
             record: str | None = None, frame_interval_s: float | None = 0.025, on_status=None,
             stop: threading.Event | None = None, heading_deg: float = REHEARSAL_HEADING_DEG,
             attitude_rate_hz: float = 100.0, frame_interval_v_s: float | None = None,
             board_cpus: set | None = None, board_access, attitude_message: str = "quaternion",
             pipeline_config: PipelineConfig | None = None, signing_key: bytes | None = None,
             link_id: int = 0, on_fc_started=None, fc_autopilot: str = "px4", fc_process: bool = False,
             fc_cpus: set | None = None, observers=(), imu_rate_hz: float = 0.0,
             on_notice=None, method: str = "single", site: str | None = None,
             site_settings=None, split_cpus: bool = False, filter_overrides: dict | None = None,
             command: list | None = None) -> RehearsalResult:
    """Fly one simulated flight through the live pipeline (see module docstring). ``board_access``: the
    :class:`mifly.field.session.BoardAccess` the session opens the emulated boards with; ``on_status``: called with
    the pipeline's status (e.g. a display). ``attitude_rate_hz``: what the link requests and the most the emulated
    flight controller grants; ``attitude_message``: "quaternion" or "euler" (ATTITUDE only). ``signing_key``: both
    the emulated flight controller and the link sign with it and accept only signed messages (our ``link_id``).
    ``on_fc_started(fc)``: called with the started emulated flight controller (fault injection, e.g. a forger
    writing through its socket). ``fc_autopilot``: "px4" or "ardupilot", what the emulated flight controller's
    heartbeat says it is (the pose message follows it: ``mifly.field.output_policy``). ``fc_process``: run the
    emulated flight controller in its own process (on ``fc_cpus``), as a real one runs on its own hardware, so its
    work does not share the pipeline's interpreter (not with ``on_fc_started``, which needs the object itself).
    ``observers``: as :func:`~mifly.field.session.run_field`'s (a live view); one with ``set_truth`` is given the
    flight's truth, ``truth(t_host_s) → (position_m, R_df_a)``. ``imu_rate_hz`` > 0: the link asks for
    HIGHRES_IMU at that rate (the emulated flight controller streams the flight's specific force and body rates, at
    most 250 Hz: :mod:`mifly.field.mavlink.emulated_fc`), the recording keeps every message, and the result's
    ``imu`` (JSON ``imu``) says ``{"requested_hz", "received", "interval_result", "fc_sent"}``. ``method`` "ekf":
    the live IMU–radar filter (:func:`~mifly.field.session.run_field`), HIGHRES_IMU at
    :data:`mifly.field.live_filter.IMU_RATE_FOR_EKF_HZ` unless ``imu_rate_hz`` says otherwise. ``site``: a site
    scenario's name (module docstring): poses in its site frame over every anchor, the boards at 256 samples per
    chirp, ``frame_interval_s`` None → :data:`SITE_FRAME_INTERVAL_S`; not with ``unplug_at`` (a board that powers up
    again is back at its power-on chirp, which the site's frequencies are not planned for) nor ``method`` "ekf"
    (the filter knows one anchor). ``site_settings``: with ``site``, the site localizer's parameters
    (:class:`~mifly.core.site_settings.SiteSettings`; None: the defaults), passed to the session and recorded.
    ``split_cpus``: where the process may run on two CPUs or more and neither ``board_cpus`` nor ``fc_cpus`` is
    given, the pipeline's threads keep the first of them and the emulated boards and flight controller get the
    others (:func:`split_emulator_cpus`), as real boards and a real autopilot run on hardware of their own; the
    calling thread's affinity is restored at the end. The result's ``cpus`` says what was used.
    ``filter_overrides``: with ``method`` "ekf", FilterConfig fields set over the IMU noise (``rehearse
    --filter-param``; :func:`~mifly.field.session.run_field`). ``command``: the command line the recording keeps
    (``mifly rehearse``'s own, every option given); None: one rebuilt from these arguments."""
    from mifly.core.calibration_record import Calibration
    from mifly.field.mavlink.emulated_fc import EmulatedFlightController
    from mifly.field.session import run_field

    if not (isinstance(seconds, (int, float)) and math.isfinite(seconds) and seconds > 0):
        raise ValueError(f"seconds must be a positive number, got {seconds!r}")
    if not isinstance(seed, int) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    if not (isinstance(imu_rate_hz, (int, float)) and math.isfinite(imu_rate_hz) and 0 <= imu_rate_hz <= 1000):
        raise ValueError(f"imu_rate_hz must be a number in [0, 1000], got {imu_rate_hz!r}")
    if method not in ("single", "ekf"):
        raise ValueError(f"method must be 'single' or 'ekf', got {method!r}")
    if site is not None:
        from mifly.sim.site_scenarios import SITE_SCENARIOS

        if site not in SITE_SCENARIOS:
            raise ValueError(f"site must be one of {', '.join(SITE_SCENARIOS)}, got {site!r}")
        if method == "ekf":
            raise ValueError("site: the filter (method 'ekf') knows one anchor; a site rehearses with 'single'")
        if unplug_at is not None:
            raise ValueError("unplug-at with a site: a board that powers up again is back at its power-on chirp (64 "
                             "samples), which the site's frequencies are not planned for")
        if frame_interval_s is None:
            frame_interval_s = SITE_FRAME_INTERVAL_S
    if method == "ekf" and not imu_rate_hz:
        from mifly.field.live_filter import IMU_RATE_FOR_EKF_HZ

        imu_rate_hz = IMU_RATE_FOR_EKF_HZ
    faults = {k: v for k, v in (("unplug", unplug_at), ("attitude_gap", attitude_gap_at), ("link_drop", link_drop_at))
              if v is not None}
    for k, v in faults.items():
        if not (isinstance(v, (int, float)) and 0 <= v and v + outage_s <= seconds):
            raise ValueError(f"{k.replace('_', '-')}-at must be within [0, seconds − {outage_s:g}], got {v!r}")
    from mifly.core.dsp import numba_kernels
    from mifly.field.session import warm_up_announced

    # compile (or load) the estimator before the flight's clock starts: a first compile takes about a minute, and
    # the boards and the flight controller fly the trajectory from t0 on
    warm_up_announced([numba_kernels.warm_up], on_notice or logging.getLogger("mifly.rehearse").warning)
    site_obj = None
    if site is not None:
        scenario, _, trajectory, true_cal, site_obj = site_flight_for(site, seed, seconds)
    else:
        scenario, trajectory, true_cal = flight_for(seed, seconds)
    # The attitude reaches the localizer on the host clock through TIMESYNC: no IMU clock offset to correct.
    # With the IMU streamed, the calibration also says the emulated IMU's noise (what `mifly calibrate imu` on a still
    # recording of it would find): `localize --method ekf` on the recording then uses it, and says so.
    imu_noise = None
    if imu_rate_hz:
        from mifly.core.calibration_record import IMU_NOISE_NAMES
        from mifly.sim.imu import InertialModel

        imu_noise = {k: getattr(InertialModel(), k) for k in IMU_NOISE_NAMES}
    calibration = Calibration(radars=true_cal.radars, imu_time_offset_s=0.0, heading_deg=heading_deg,
                              imu_noise=imu_noise)
    cpus = None
    if split_cpus and board_cpus is None and fc_cpus is None:
        cpus = split_emulator_cpus()
        if cpus is not None:
            board_cpus = fc_cpus = set(cpus["emulators"])
    t0 = time.monotonic()  # flight time 0 (the trajectory is defined for earlier times too)
    boards = {}
    fc = None
    timers: list[threading.Timer] = []
    done = stop or threading.Event()
    trust: dict = {}
    affinity_before = None
    try:
        if cpus is not None:  # this thread's (and so the pipeline's threads') CPU; the emulators get the others
            affinity_before = os.sched_getaffinity(0)
            os.sched_setaffinity(0, set(cpus["pipeline"]))
        for i, name in enumerate(("H", "V")):
            boards[name] = BoardProcess(name, seed, seconds, t0, cpus=board_cpus, site=site)
        for b in boards.values():
            b.wait_ready(timeout_s=60.0)
        if fc_process:
            if on_fc_started is not None:
                raise ValueError("on_fc_started needs the flight controller in this process (fc_process=False)")
            fc = FcProcess(seed=seed, seconds=seconds, t0=t0, heading_deg=heading_deg,
                           attitude_rate_hz=attitude_rate_hz, attitude_message=attitude_message,
                           autopilot=fc_autopilot, signing_key=signing_key, cpus=fc_cpus, site=site)
        else:
            fc = EmulatedFlightController(trajectory, heading_deg=heading_deg, seed=seed, flight_t0_host_s=t0,
                                          max_attitude_rate_hz=attitude_rate_hz, attitude_message=attitude_message,
                                          signing_key=signing_key, autopilot=fc_autopilot)
            fc.start()
        if on_fc_started is not None:
            on_fc_started(fc)
        started = {}

        def on_ready(pipeline):
            # Fault times count from the moment the pipeline starts streaming (start-up time varies with the load).
            base = time.monotonic() - t0
            started["base"] = base
            if attitude_gap_at is not None:
                fc.attitude_gap(base + attitude_gap_at, outage_s)
            if link_drop_at is not None:
                fc.link_drop(base + link_drop_at, outage_s)
            if unplug_at is None:
                return
            board = boards["H"]

            def at(t_run, fn):
                tm = threading.Timer(max(0.0, t0 + base + t_run - time.monotonic()), fn)
                tm.daemon = True
                tm.start()
                timers.append(tm)
            at(unplug_at, lambda: board.command("unplug"))
            at(unplug_at + outage_s, lambda: board.command("replug"))

        for o in observers:
            if hasattr(o, "set_truth"):
                o.set_truth(lambda t_s: trajectory.pose(t_s - t0))
        ports = {n: b.device_path for n, b in boards.items()}
        # V 4 % slower than H, so pairing meets every phase between them; with a site's long frames 0.2 % (a pair is
        # at most max_pair_dt_s = 50 ms apart, and both streams start within milliseconds of each other)
        ratio = 1.002 if site is not None else 1.04
        interval = None if frame_interval_s is None else {
            "H": frame_interval_s, "V": frame_interval_v_s if frame_interval_v_s is not None else frame_interval_s * ratio}
        summary = run_field(ports=ports, mavlink_url=fc.url_for_companion,
                            f_mod_hz=None if site_obj is not None else {"H": scenario.anchor.f_h_hz,
                                                                        "V": scenario.anchor.f_v_hz},
                            site=site_obj, site_settings=site_settings,
                            calibration=calibration, heading_deg=heading_deg, heading_source="rehearsal",
                            calibration_source="simulator (true calibration)", record=record,
                            seconds=seconds, board_access=board_access, frame_interval_s=interval,
                            command=list(command) if command is not None else
                            ["mifly", "rehearse", "--seconds", f"{seconds:g}", "--seed", str(seed)]
                            + (["--site", site] if site else [])
                            + (["--imu-hz", f"{imu_rate_hz:g}"] if imu_rate_hz else [])
                            + (["--method", "ekf"] if method == "ekf" else []),
                            stop=done, on_status=on_status, on_ready=on_ready,
                            radar_kwargs={"reconnect_timeout_s": 10.0, "deaf_timeout_s": 0.5},
                            link_kwargs={"link_timeout_s": 0.5, "attitude_rate_hz": attitude_rate_hz},
                            wait_link_s=10.0, pipeline_config=pipeline_config,
                            metadata={"rehearsal": {"seed": seed, "seconds": seconds, "flight_t0_s": t0,
                                                    "heading_deg": heading_deg, **({"site": site} if site else {}),
                                                    **({"imu_rate_hz": imu_rate_hz} if imu_rate_hz else {})}},
                            signing_key=signing_key, link_id=link_id, link_report=trust, observers=observers,
                            imu_rate_hz=imu_rate_hz, on_notice=on_notice,
                            **({"filter_overrides": filter_overrides} if filter_overrides else {}),
                            **({"method": method} if method != "single" else {}))
        received = fc.received()
        fc_stats = fc.stats()
        imu = None if not imu_rate_hz else {**trust.pop("imu", {}), "fc_sent": fc_stats.get("highres_imu_sent", 0)}
        result = RehearsalResult(summary=summary, received=received, faults=faults, t0_s=t0, fc_stats=fc_stats,
                                 seconds=seconds, record=record, mavlink=trust, imu=imu, cpus=cpus)
        base = started.get("base", 0.0)
        horizon = PipelineConfig().attitude_horizon_s
        result.outages = {k: outage_report(received, t0, base + v, outage_s,
                                           grace_s=0.15 + (horizon if k == "attitude_gap" else 0.0))
                          for k, v in faults.items()}
        return result
    finally:
        if affinity_before is not None:
            os.sched_setaffinity(0, affinity_before)
        for tm in timers:
            tm.cancel()
        if fc is not None:
            fc.stop()
        for b in boards.values():
            b.close()
