"""Latency of the live pipeline (`mifly run`'s code path): later frame of a pair arrived → its ODOMETRY bytes written.

Both radars at their 11 ms minimum frame interval (emulated boards on ptys, one process each, synthesizing the
flight), the emulated flight controller on loopback UDP, the pipeline pinned to one core (the boards and their
frame synthesis — standing in for the real boards — on the other core when there is one). Prints the latency
p50/p99, the localizer's share of it, and what was sent.

    .venv/bin/python benchmarks/bench_run_latency.py [--seconds 20] [--interval-ms 11] [--record]
"""
from __future__ import annotations

import argparse
import json
import os
import tempfile

import numpy as np


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--interval-ms", type=float, default=11.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--record", action="store_true", help="also write the flight recording (costs CPU)")
    args = ap.parse_args()
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    cpus = sorted(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {cpus[0]})
    board_cpus = {cpus[1]} if len(cpus) > 1 else None

    from mifly.rehearsal import rehearse

    rec = os.path.join(tempfile.mkdtemp(), "bench.mcap") if args.record else None
    r = rehearse(args.seconds, seed=args.seed, frame_interval_s=args.interval_ms / 1e3,
                 frame_interval_v_s=args.interval_ms / 1e3, record=rec, board_cpus=board_cpus)
    s = r.summary
    lat = np.asarray(s.latency_s) * 1e3
    loc = np.asarray(s.localizer_s) * 1e3
    out = {"seconds": round(s.seconds, 2), "interval_ms": args.interval_ms, "pairs": s.pairs, "fixes": s.fixes,
           "sent": s.sent, "stale_sent": s.stale_sent, "nofix": dict(sorted(s.nofix.items())),
           "latency_ms": {"p50": round(float(np.percentile(lat, 50)), 3) if lat.size else None,
                          "p90": round(float(np.percentile(lat, 90)), 3) if lat.size else None,
                          "p99": round(float(np.percentile(lat, 99)), 3) if lat.size else None},
           "localizer_ms": {"p50": round(float(np.percentile(loc, 50)), 3) if loc.size else None,
                            "p99": round(float(np.percentile(loc, 99)), 3) if loc.size else None},
           "localizer_share_of_latency_p50": round(float(np.percentile(loc, 50) / np.percentile(lat, 50)), 3)
           if lat.size and loc.size else None,
           "errors_3d_m": r.to_json()["errors"]["3d"], "pipeline_cpu": sorted(os.sched_getaffinity(0)),
           "board_cpus": sorted(board_cpus) if board_cpus else None, "load_avg_1min": os.getloadavg()[0]}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
