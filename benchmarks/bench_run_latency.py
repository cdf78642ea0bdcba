"""Latency of the live pipeline (`mifly run`'s code path): later frame of a pair arrived → its ODOMETRY bytes written.

Both radars at their 11 ms minimum frame interval (emulated boards on ptys, one process each, synthesizing the
flight), the emulated flight controller on loopback UDP in its own process on the boards' core, as `mifly
rehearse` runs it and a real autopilot is its own hardware (``--fc-in-process``: as threads of the pipeline's
process), the pipeline pinned to one core (the boards and their frame synthesis — standing in for real hardware —
on the other core when there is one) at real-time priority 20 as `mifly run` asks by default (``--rt-priority 0``:
the normal priority). Prints the latency
p50/p99, the localizer's share of it, and what was sent.

    .venv/bin/python benchmarks/bench_run_latency.py [--seconds 20] [--interval-ms 11] [--attitude-hz 20,50,200]
        [--record] [--compare-offline] [--fc-in-process] [--rt-priority N]

One run per attitude rate (the link asks for it, the emulated flight controller grants at most it): poses per pair,
the stages of each sent pose (``stages_ms``: pairing, wait, attitude, fix, send; ``from_ready`` pair decided →
bytes written; ``from_acquisition`` later frame's acquisition mid-point → bytes written), how many fixes used a
propagated attitude, the velocity the FC received against the flight's true velocity (error p50/p90 and its NEES,
3 = covariance honest), and with ``--compare-offline`` the FC's errors against ``mifly localize`` on the recording.

``--cpu`` measures instead the pipeline's own work per pair, in CPU time of the one thread doing it (so a loaded
machine's waiting for a core does not count): pairing, the attitude window, ``Localizer.fix``, encoding ODOMETRY
and the fix record — over a simulated flight's frames, replayed as fast as possible. On an idle core the live
latency is this plus the transfer from the boards.
"""
from __future__ import annotations

import argparse
import json
import os
import tempfile

import numpy as np


def cpu_per_pair(seconds: float, seed: int) -> dict:
    """CPU time of the per-pair work (see module docstring), ms."""
    import time

    from mifly.core.calibration_record import Calibration
    from mifly.core.localizer import Localizer
    from mifly.field.mavlink.odometry import encode, odometry_message
    from mifly.field.attitude import AttitudeHistory
    from mifly.field.pairing import Pair, PairingCore
    from mifly.field.records import fix_record
    from mifly.field.rehearsal import flight_for
    from mifly.sim import simulate_flight

    scenario, trajectory, cal = flight_for(seed, seconds)
    import dataclasses

    trajectory = dataclasses.replace(trajectory, duration_s=seconds)
    scenario = scenario.with_(frame_period_s={"H": 0.011, "V": 0.011})
    flight = simulate_flight(scenario, trajectory)
    loc = Localizer({n: scenario.config_for(n) for n in "HV"}, {"H": scenario.anchor.f_h_hz,
                                                                "V": scenario.anchor.f_v_hz},
                    Calibration(radars=cal.radars, imu_time_offset_s=cal.imu_time_offset_s))
    hist = AttitudeHistory(keep_s=1e9)
    for i, (t, rpy) in enumerate(zip(flight.imu.t_s, flight.imu.rpy_rad)):
        hist.add(t - scenario.imu_clock_offset_s + cal.imu_time_offset_s, rpy, i)
    events = sorted([(f.timestamp_s, n, f) for n in "HV" for f in flight.frames[n]], key=lambda e: e[0])
    pairing = PairingCore(loc.config.max_pair_dt_s)
    per_pair, localizer, fixes = [], [], 0
    loc.fix(flight.frames["H"][0], flight.frames["V"][0], flight.imu)  # warm-up
    clk = time.thread_time
    for t, n, f in events:
        c0 = clk()
        out = pairing.push(n, f, f.timestamp_s, f.timestamp_s)
        spent = clk() - c0
        for ev in out:
            if not isinstance(ev, Pair):
                continue
            c1 = clk()
            win = hist.window(0.5 * (ev.t_h_s + ev.t_v_s) + cal.imu_time_offset_s)
            c2 = clk()
            fix = loc.fix(ev.h, ev.v, win.imu)
            c3 = clk()
            if fix.ok:
                fixes += 1
                msg = odometry_message(int(fix.t_s * 1e6), fix.position_m, fix.R_df_a, fix.covariance_m2,
                                       reset_counter=1)
                encode(msg)
            fix_record(fix, imu=win)
            c4 = clk()
            per_pair.append(spent + (c4 - c1))
            localizer.append(c3 - c2)
            spent = 0.0
    per_pair, localizer = np.asarray(per_pair) * 1e3, np.asarray(localizer) * 1e3
    return {"mode": "cpu", "pairs": len(per_pair), "fixes": fixes,
            "per_pair_cpu_ms": {q: round(float(np.percentile(per_pair, int(q[1:]))), 3) for q in ("p50", "p90", "p99")},
            "localizer_cpu_ms": {q: round(float(np.percentile(localizer, int(q[1:]))), 3)
                                 for q in ("p50", "p90", "p99")},
            "localizer_share_p50": round(float(np.median(localizer) / np.median(per_pair)), 3),
            "load_avg_1min": os.getloadavg()[0]}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--interval-ms", type=float, default=11.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--record", action="store_true", help="also write the flight recording (costs CPU)")
    ap.add_argument("--cpu", action="store_true", help="CPU time of the per-pair work only (see docstring)")
    ap.add_argument("--attitude-hz", default="20,50,200",
                    help="comma-separated attitude rates, one run each (the link asks, the emulated FC grants)")
    ap.add_argument("--fc-process", dest="fc_process", action="store_true", default=True,
                    help="run the emulated flight controller in its own process on the boards' core, as `mifly "
                         "rehearse` does by default and a real autopilot is its own hardware (the default)")
    ap.add_argument("--fc-in-process", dest="fc_process", action="store_false",
                    help="run it as threads of the pipeline's process, whose interpreter and core they then share")
    ap.add_argument("--rt-priority", type=int, default=20,
                    help="the pipeline thread at this real-time FIFO priority (1–99; its input threads one below) "
                         "while streaming, as `mifly run --rt-priority` (0: normal priority; needs root or "
                         "CAP_SYS_NICE, else refused and said so)")
    ap.add_argument("--compare-offline", action="store_true",
                    help="record each run and compare the FC's errors with `mifly localize` on the recording")
    args = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    from mifly.field.rehearsal import split_emulator_cpus

    split = split_emulator_cpus()  # as `mifly rehearse --split-cpus`: the pipeline on one CPU, the emulators on the rest
    board_cpus = None
    if split is not None:
        os.sched_setaffinity(0, set(split["pipeline"]))
        board_cpus = set(split["emulators"])

    if args.cpu:
        print(json.dumps(cpu_per_pair(min(args.seconds, 3.0), args.seed), indent=1))
        return
    from mifly.cli.run import cli_board_access
    from mifly.core.localizer import LocalizerConfig
    from mifly.field.pipeline import PipelineConfig
    from mifly.field.rehearsal import rehearse

    pipeline_config = PipelineConfig(max_pair_dt_s=LocalizerConfig().max_pair_dt_s, rt_priority=args.rt_priority)

    rates = [float(v) for v in args.attitude_hz.split(",")]
    results = []
    for hz in rates:
        rec = os.path.join(tempfile.mkdtemp(), "bench.mcap") if (args.record or args.compare_offline) else None
        r = rehearse(args.seconds, seed=args.seed, frame_interval_s=args.interval_ms / 1e3,
                     frame_interval_v_s=args.interval_ms / 1e3, record=rec, board_cpus=board_cpus,
                     board_access=cli_board_access(), attitude_rate_hz=hz, fc_process=args.fc_process,
                     fc_cpus=board_cpus, pipeline_config=pipeline_config)
        s = r.summary
        lat = np.asarray(s.latency_s) * 1e3
        loc = np.asarray(s.localizer_s) * 1e3
        j = r.to_json()
        out = {"attitude_hz_asked": hz, "attitude_hz_received": j["attitude"]["rate_hz"],
               "propagated_fixes": j["attitude"]["propagated_fixes"],
               "seconds": round(s.seconds, 2), "interval_ms": args.interval_ms, "pairs": s.pairs, "fixes": s.fixes,
               "sent": s.sent, "poses_per_pair": round(s.sent / s.pairs, 4) if s.pairs else None,
               "stale_sent": s.stale_sent, "behind": s.behind, "nofix": dict(sorted(s.nofix.items())),
               "latency_ms": {"p50": round(float(np.percentile(lat, 50)), 3) if lat.size else None,
                              "p90": round(float(np.percentile(lat, 90)), 3) if lat.size else None,
                              "p99": round(float(np.percentile(lat, 99)), 3) if lat.size else None},
               "stages_ms": j["stages_ms"],
               "localizer_ms": {"p50": round(float(np.percentile(loc, 50)), 3) if loc.size else None,
                                "p99": round(float(np.percentile(loc, 99)), 3) if loc.size else None},
               "errors_3d_m": j["errors"]["3d"], "pipeline_cpu": sorted(os.sched_getaffinity(0)),
               "board_cpus": sorted(board_cpus) if board_cpus else None, "fc_process": args.fc_process,
               "rt_priority": args.rt_priority,
               "observed_ahead_share": round(s.observed_ahead / s.pairs, 3) if s.pairs else None,
               "priority_events": [e["detail"] for e in s.events if e.get("kind") == "priority"],
               "gc": dict(s.gc),
               "load_avg_1min": os.getloadavg()[0]}
        out["velocity"] = velocity_errors(r, args.seed, args.seconds)
        if args.compare_offline:
            out["offline"] = offline_errors(rec)
            p50 = out["errors_3d_m"]["p50"]
            out["live_over_offline_p50"] = round(p50 / out["offline"]["p50"], 3) if p50 and out["offline"]["p50"] \
                else None
        results.append(out)
        print(json.dumps(out, indent=1), flush=True)


def velocity_errors(r, seed: int, seconds: float) -> dict:
    """The ODOMETRY velocity the emulated FC received against the flight's true velocity at each message's stamp
    (central difference of the trajectory over ±1 ms), in LOCAL_FRD: how many poses carried one, the 3D error
    p50/p90 (m/s), and the NEES ``eᵀ C⁻¹ e`` (mean and median; 3 and 2.37 for an honest Gaussian covariance)."""
    from mifly.field.mavlink.fc_frames import anchor_to_local_frd
    from mifly.field.rehearsal import flight_for

    _, trajectory, _ = flight_for(seed, seconds)
    err, nees = [], []
    for p in r.received:
        f = p.fields
        v_body = np.array([f.get("vx", np.nan), f.get("vy", np.nan), f.get("vz", np.nan)], dtype=float)
        if p.msg_type != "ODOMETRY" or not np.isfinite(v_body).all():
            continue
        t = p.t_host_of_stamp_s - r.t0_s
        (pa, _), (pb, _) = trajectory.pose(np.array([t - 1e-3])), trajectory.pose(np.array([t + 1e-3]))
        v_true = anchor_to_local_frd((pb[0] - pa[0]) / 2e-3)
        v = p.R_local_body @ v_body
        full = np.zeros((6, 6))
        full[np.triu_indices(6)] = np.asarray(f["velocity_covariance"], dtype=float)
        c_body = np.triu(full)[:3, :3]
        c_body = c_body + np.triu(c_body, 1).T
        c = p.R_local_body @ c_body @ p.R_local_body.T
        e = v - v_true
        err.append(float(np.linalg.norm(e)))
        nees.append(float(e @ np.linalg.solve(c, e)))
    if not err:
        return {"poses_with_velocity": 0}
    return {"poses_with_velocity": len(err),
            "error_3d_m_s": {k: round(float(np.percentile(err, q)), 4) for k, q in (("p50", 50), ("p90", 90))},
            "nees": {"mean": round(float(np.mean(nees)), 2), "p50": round(float(np.median(nees)), 2)}}


def offline_errors(path: str) -> dict:
    """``mifly localize``'s fixes of a rehearsal recording against the flight's truth: 3D error p10/p50/p90 (m)
    over every fix offline (pairs the live run lost included)."""
    from mifly.cli.localize import localize_file
    from mifly.field.rehearsal import flight_for
    from mifly.flight_recording import FlightRecordingReader

    records, _ = localize_file(path)
    info = FlightRecordingReader(path).metadata()["info"]["rehearsal"]
    _, trajectory, _ = flight_for(info["seed"], info["seconds"])
    fixes = [r for r in records if r["status"] == "fix"]
    truth, _ = trajectory.pose(np.array([f["t_s"] for f in fixes]) - info["flight_t0_s"])
    e = np.linalg.norm(np.array([f["position_m"] for f in fixes]) - truth, axis=1)
    return {"fixes": len(fixes), **{k: round(float(np.percentile(e, q)), 5) for k, q in
                                    (("p10", 10), ("p50", 50), ("p90", 90))}}


if __name__ == "__main__":
    main()
