"""Cost of the live view (``--foxglove``) to the live pipeline, per pair, against a baseline in the same process.

A simulated flight's frames (both radars at their 11 ms minimum interval, as ``bench_run_latency.py --cpu``) go
through ``LivePipeline``'s own per-frame and per-pair code (``_handle_frame``, ``_process_pair``: pairing, attitude
window, ``Localizer.fix``, ODOMETRY to a stand-in link, the fix record, the observer hook; the status computed every
0.25 s of flight time, as ``run`` does for its panel) as fast as one thread can, on the flight's own clock (so the
view's rate limits see flight time, as live). Four modes, interleaved round by round so that a drifting
host load falls on all alike:

* ``baseline`` — no view (the default path);
* ``view, no client`` — a view attached, nobody connected;
* ``view, client`` — a client in another process (as the Foxglove app is) subscribed to every channel, reading;
* ``view, stalled client`` — a client subscribed to every channel that never reads (its socket fills).

Prints per mode the pipeline thread's wall and CPU time per pair (median of the rounds' means) and the ratio to the
baseline, the process CPU per pair (the view's own thread and the server's included) and the view's thread's own, what
the view published, dropped (queue full) and decimated (spectra and outcomes over the rate limits) per flight second,
what the reading client received (messages, bytes per flight second); then, with ``--capacity``, how many spectra
per second the view can publish to a reading client when nothing is decimated.

    .venv/bin/python benchmarks/bench_live_view.py [--seconds 4] [--rounds 5] [--spectrum-hz 10] [--pair-hz 30]
        [--capacity]
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

CLIENT = r"""
import json, sys, threading
from mifly.field.live_view import ViewClient
port, mode, topics = int(sys.argv[1]), sys.argv[2], json.loads(sys.argv[3])
c = ViewClient("127.0.0.1", port, timeout_s=60)
c.subscribe(topics)
print("subscribed", flush=True)
done = threading.Event()
threading.Thread(target=lambda: (sys.stdin.readline(), done.set()), daemon=True).start()
n = nbytes = 0
if mode == "stall":
    done.wait()
else:
    while True:
        try:
            t, ns, p = c.next_message(0.5)
            n += 1
            nbytes += len(p)
        except TimeoutError:
            if done.is_set():
                break
        except ConnectionError:
            break
print(json.dumps({"messages": n, "bytes": nbytes}), flush=True)
"""


class _Clock:
    """The flight's clock (the pipeline's); ``continued`` runs on across rounds (the view's: its rate limits)."""

    def __init__(self):
        self.t = self.offset = 0.0

    def __call__(self):
        return self.t

    def continued(self):
        return self.offset + self.t


class _Radar:
    stream_error = None
    stats = None

    def start(self, callback, frame_interval_s=None):
        pass

    def stop(self):
        pass


class _State:
    up, reason, autopilot = True, "", None


class _Link:
    """Up; encodes every ODOMETRY as the real link does, writes nowhere."""

    state = _State()

    class timesync:  # noqa: N801 - mimics the link's attribute
        synced = True

        @staticmethod
        def fc_to_host_s(t):
            return t

    def __init__(self, clock):
        self.clock = clock

    def send_odometry(self, t_fix, position, R, cov, *, reset_counter, velocity_m_s=None, velocity_cov_m2_s2=None,
                      **kw):
        from mifly.field.mavlink.odometry import encode, odometry_message

        encode(odometry_message(int(t_fix * 1e6), position, R, cov, reset_counter=reset_counter))
        return type("R", (), {"sent": True, "t_write_s": self.clock(), "reason": None})()


class _Client:
    """A client process subscribed to ``topics`` of the view on ``port`` (reading, or ``stall``: never reading)."""

    def __init__(self, port: int, topics: list, mode: str):
        self.proc = subprocess.Popen([sys.executable, "-c", CLIENT, str(port), mode, json.dumps(topics)],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                                     cwd=os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
        if self.proc.stdout.readline().strip() != "subscribed":
            raise RuntimeError("the benchmark's client did not subscribe")

    def finish(self) -> dict:
        self.proc.stdin.write("done\n")
        self.proc.stdin.flush()
        out = json.loads(self.proc.stdout.readline())
        self.proc.wait(30)
        return out


def flight_frames(seconds: float, seed: int):
    import dataclasses

    from mifly.core.calibration_record import Calibration
    from mifly.core.localizer import Localizer
    from mifly.field.rehearsal import flight_for
    from mifly.sim import simulate_flight
    from radar_hal.protocol.frame_message import encode_frame_message
    from radar_hal.streaming import StreamedFrame

    scenario, trajectory, cal = flight_for(seed, seconds)
    trajectory = dataclasses.replace(trajectory, duration_s=seconds)
    scenario = scenario.with_(frame_period_s={"H": 0.011, "V": 0.011})
    flight = simulate_flight(scenario, trajectory)
    calibration = Calibration(radars=cal.radars, imu_time_offset_s=0.0)
    chirp = {n: scenario.config_for(n) for n in "HV"}
    f_mod = {"H": scenario.anchor.f_h_hz, "V": scenario.anchor.f_v_hz}
    loc = Localizer(chirp, f_mod, calibration)
    events = sorted([(f.timestamp_s, n, StreamedFrame(f, encode_frame_message(f.frame_number, f.codes),
                                                      f.timestamp_s, 0))
                     for n in "HV" for f in flight.frames[n]], key=lambda e: e[0])
    imu = [(t - scenario.imu_clock_offset_s, rpy) for t, rpy in zip(flight.imu.t_s, flight.imu.rpy_rad)]
    return loc, events, imu, {"calibration": calibration, "chirp": chirp, "f_mod_hz": f_mod, "site": None,
                              "localizer_config": loc.config}, trajectory


def one_round(loc, events, imu, view, clock: _Clock) -> dict:
    cpu0 = 0.0 if view is None else view.cpu_s
    clock.offset += events[-1][0] - events[0][0] + 1.0
    """The flight's frames through a fresh pipeline; the pipeline thread's wall and CPU time per pair."""
    from mifly.field.pairing import Pair
    from mifly.field.pipeline import LivePipeline, PipelineConfig

    p = LivePipeline({"H": _Radar(), "V": _Radar()}, loc, link=_Link(clock), heading_deg=0.0, clock=clock,
                     config=PipelineConfig(max_fix_age_s=1e9, reacquire_gap_s=1e9),
                     observers=() if view is None else [view])
    for i, (t, rpy) in enumerate(imu):
        p.attitude.add(t, rpy, i)
    pairs, last_status = 0, -1e9
    wall = cpu = 0.0
    p0 = time.process_time()
    for t, name, sf in events:
        clock.t = t
        w0, c0 = time.perf_counter(), time.thread_time()
        for ev in p._handle_frame(name, sf):
            if isinstance(ev, Pair):
                p._process_pair(ev)
                pairs += 1
        if t - last_status >= 0.25:
            last_status = t
            s = p.status()
            if view is not None:
                view.on_status(s)
        wall += time.perf_counter() - w0
        cpu += time.thread_time() - c0
    return {"pairs": pairs, "fixes": p.fixes, "wall_ms": wall / pairs * 1e3, "cpu_ms": cpu / pairs * 1e3,
            "process_cpu_ms": (time.process_time() - p0) / pairs * 1e3,
            "view_thread_cpu_ms": (0.0 if view is None else view.cpu_s - cpu0) / pairs * 1e3}


def capacity(n: int = 2000) -> dict:
    """Spectra per second the view publishes to a reading client with nothing decimated."""
    from mifly.field import live_view as lv
    from mifly.sim import Scenario, simulate_flight, trajectory_static

    scenario = Scenario(seed=1, frame_period_s={"H": 0.011, "V": 0.011})
    flight = simulate_flight(scenario, trajectory_static((0.1, -2.0, 0.1), duration_s=0.2))
    frame = flight.frames["H"][0]
    with lv.FoxgloveView(0, spectrum_hz=1e9, queue_size=n + 10) as view:
        client = _Client(view.port, [lv.spectrum_topic("H")], "read")
        view.wait_subscribed(lv.spectrum_topic("H"), 30.0)
        view.on_start({"chirp": {"H": scenario.config_for("H")}, "f_mod_hz": {"H": scenario.anchor.f_h_hz}})
        t0 = time.perf_counter()
        for _ in range(n):
            view.on_frame("H", frame)
        while view._q.qsize() or view.published < n - view.dropped - view.errors:
            time.sleep(0.001)
        dt = time.perf_counter() - t0
        published = view.published
        got = client.finish()
    return {"spectra": n, "published": published, "seconds": round(dt, 3), "spectra_per_s": round(published / dt),
            "client_received": got["messages"], "bytes_per_spectrum": round(got["bytes"] / max(got["messages"], 1))}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=4.0, help="flight length per round")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--spectrum-hz", type=float, default=10.0)
    ap.add_argument("--pair-hz", type=float, default=30.0)
    ap.add_argument("--capacity", action="store_true", help="also measure the spectra per second the view can publish")
    args = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    from mifly.field import live_view as lv

    loc, events, imu, info, trajectory = flight_frames(args.seconds, args.seed)
    from mifly.core.imu import ImuLog

    loc.fix(events[0][2].frame, events[1][2].frame, ImuLog(np.array([t for t, _ in imu]),
                                                           np.array([r for _, r in imu])))  # warm-up
    topics = [lv.POSE_TOPIC, lv.TF_TOPIC, lv.STATUS_TOPIC, lv.TRUTH_TOPIC, lv.ERROR_TOPIC,
              *[f(n) for n in "HV" for f in (lv.spectrum_topic, lv.detection_topic)]]
    clocks = {m: _Clock() for m in ("view, no client", "view, client", "view, stalled client")}
    views = {m: lv.FoxgloveView(0, spectrum_hz=args.spectrum_hz, pair_hz=args.pair_hz,
                                   clock=clocks[m].continued) for m in clocks}
    for v in views.values():
        v.on_start(info)
        v.set_truth(lambda t: trajectory.pose(t))
    clients = {"view, client": _Client(views["view, client"].port, topics, "read"),
               "view, stalled client": _Client(views["view, stalled client"].port, topics, "stall")}
    for m, c in clients.items():
        for t in topics:
            views[m].wait_subscribed(t, 30.0)
    modes = ["baseline", *clocks]
    rounds: dict = {m: [] for m in modes}
    for r in range(args.rounds):
        for m in (modes if r % 2 == 0 else modes[::-1]):
            rounds[m].append(one_round(loc, events, imu, views.get(m), clocks.get(m, _Clock())))
    for v in views.values():  # what is queued goes out before the clients stop reading
        while v._q.qsize():
            time.sleep(0.01)
    received = {m: c.finish() for m, c in clients.items()}
    counts = {}
    for m, v in views.items():
        v.close(timeout_s=30.0)
        counts[m] = v.stats()
    flight_s = args.seconds * args.rounds
    base = {k: float(np.median([x[k] for x in rounds["baseline"]])) for k in ("wall_ms", "cpu_ms", "process_cpu_ms")}
    out = {"pairs_per_round": rounds["baseline"][0]["pairs"], "fixes_per_round": rounds["baseline"][0]["fixes"],
           "rounds": args.rounds, "spectrum_hz": args.spectrum_hz, "pair_hz": args.pair_hz,
           "load_avg_1min": round(os.getloadavg()[0], 2),
           "modes": {}}
    for m in modes:
        med = {k: float(np.median([x[k] for x in rounds[m]]))
               for k in ("wall_ms", "cpu_ms", "process_cpu_ms", "view_thread_cpu_ms")}
        row = {**{k: round(v, 3) for k, v in med.items()},
               "ratio_wall": round(med["wall_ms"] / base["wall_ms"], 3),
               "ratio_cpu": round(med["cpu_ms"] / base["cpu_ms"], 3),
               "ratio_process_cpu": round(med["process_cpu_ms"] / base["process_cpu_ms"], 3)}
        if m in counts:
            c = counts[m]
            row.update(published_per_s=round(c["published"] / flight_s, 1), dropped=c["dropped"],
                       decimated_per_s=round(c["decimated"] / flight_s, 1), errors=c["errors"])
        if m in received:
            row.update(received_per_s=round(received[m]["messages"] / flight_s, 1),
                       received_kB_per_s=round(received[m]["bytes"] / flight_s / 1e3, 1))
        out["modes"][m] = row
    if args.capacity:
        out["capacity"] = capacity()
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
