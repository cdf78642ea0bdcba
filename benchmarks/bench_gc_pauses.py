"""The garbage collector's pauses while `mifly rehearse` streams, with the start-up state frozen (what `run` and
`rehearse` do: :mod:`mifly.field.quiet_heap`) and without (the baseline: the same counting, no collection and no
freeze before the first frame), runs alternating in one process so that a load change hits both alike.

    .venv/bin/python benchmarks/bench_gc_pauses.py [--seconds 20] [--runs 2] [--frame-interval-ms 25]

Per run: the collections of each generation while streaming, the longest pause, the run's latency p99 (frame
arrival → bytes written) and pair-ready → bytes written p99; then the medians per arm. The emulated flight
controller runs in its own process and the pipeline at real-time priority 20, `rehearse`'s defaults: each run is
the real command, `mifly rehearse … --json`, in a process of its own (as a real run is: the collector's state
carries over from one run to the next within a process, and depends on what the process imported).
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys

from mifly.field import pipeline
from mifly.field.quiet_heap import QuietHeap


class _CountOnly(QuietHeap):
    """The baseline: the collector's pauses counted as by :class:`QuietHeap`, nothing collected or frozen."""

    def enter(self):
        import gc

        if not self._active:
            gc.callbacks.append(self._callback)
            self._active = True
        return self

    def exit(self):
        import gc

        if self._active:
            self._active = False
            gc.callbacks.remove(self._callback)


def child(arm: str, seconds: float, frame_interval_ms: float, seed: int) -> None:
    """One run of the real command (``mifly rehearse … --json``, its defaults: real-time priority 20, the autopilot
    in its own process) in this process, one JSON row on stdout."""
    import contextlib
    import io

    from mifly.cli.main import main as cli_main

    pipeline.QuietHeap = QuietHeap if arm == "frozen" else _CountOnly
    buf = io.StringIO()
    code = 0
    with contextlib.redirect_stdout(buf):
        try:
            cli_main(["rehearse", "--seconds", repr(seconds), "--seed", str(seed), "--frame-interval-ms",
                      repr(frame_interval_ms), "--json"])
        except SystemExit as exc:
            code = exc.code or 0
    if code not in (0, 12):  # 12: fell behind (the summary is printed first)
        raise SystemExit(f"mifly rehearse exited {code}")
    j = json.loads(buf.getvalue().strip().splitlines()[-1])
    g = j["gc"]
    print(json.dumps({"gen2": g["collections"][2], "gen1": g["collections"][1], "pause_ms": g["longest_pause_ms"],
                      "p99_ms": j["latency_ms"]["p99"], "from_ready_p99_ms": j["stages_ms"]["from_ready"]["p99"],
                      "pairs": j["pairs"], "sent": j["sent"]}))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--runs", type=int, default=2, help="runs per arm (alternating)")
    ap.add_argument("--frame-interval-ms", type=float, default=25.0)
    ap.add_argument("--child", choices=("frozen", "baseline"), help=argparse.SUPPRESS)
    ap.add_argument("--seed", type=int, default=0, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.child:
        child(args.child, args.seconds, args.frame_interval_ms, args.seed)
        return
    rows = {"frozen": [], "baseline": []}
    for k in range(args.runs):
        for arm in ("frozen", "baseline"):
            out = subprocess.run([sys.executable, __file__, "--child", arm, "--seconds", repr(args.seconds),
                                  "--frame-interval-ms", repr(args.frame_interval_ms), "--seed", str(k)],
                                 capture_output=True, text=True, timeout=args.seconds + 300)
            if out.returncode != 0:
                raise SystemExit(f"run {k} {arm} failed: {out.stderr.strip().splitlines()[-1:]}")
            row = json.loads(out.stdout.strip().splitlines()[-1])
            rows[arm].append(row)
            print(f"run {k} {arm:8s}: collections gen1 {row['gen1']}, gen2 {row['gen2']}; longest pause "
                  f"{row['pause_ms']:.1f} ms; latency p99 {row['p99_ms']} ms, from_ready p99 "
                  f"{row['from_ready_p99_ms']} ms; {row['sent']}/{row['pairs']} sent", flush=True)
    for arm, rs in rows.items():
        med = {k: statistics.median(r[k] for r in rs) for k in ("gen2", "pause_ms", "p99_ms", "from_ready_p99_ms")}
        print(f"{arm:8s} median over {len(rs)} runs: gen2 collections {med['gen2']:g}, longest pause "
              f"{med['pause_ms']:.1f} ms, latency p99 {med['p99_ms']:.2f} ms, from_ready p99 "
              f"{med['from_ready_p99_ms']:.2f} ms")
    print(f"load average at the end: {os.getloadavg()[0]:.1f} (on {os.cpu_count()} cores)")


if __name__ == "__main__":
    main()
