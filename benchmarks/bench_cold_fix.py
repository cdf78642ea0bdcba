"""One live fix's CPU time hot and cold: ``Localizer.fix_observed`` (the pair's earlier frame observed ahead, as the
live loop does; compiled estimator) called back to back, and after a gap of ``--gap-ms`` in which the thread
sleeps or spins (what the live loop does between pairs: waits for the next frame).

Why: live, the fix stage takes 0.8–0.9 ms p50 while ``bench_run_latency.py --cpu`` (the same work back to back)
says about 0.5 ms for the whole pair. This measures that difference on its own, in one process with nothing else
running: the thread CPU time of the same call on the same frames, the kinds interleaved round by round so a load
change hits all alike.

    .venv/bin/python benchmarks/bench_cold_fix.py [--seconds 3] [--gap-ms 25] [--rounds 2]

Prints per kind (``back_to_back``, ``after_sleep``, ``after_spin``) the p50 / p90 over every pair of the flight.
"""
from __future__ import annotations

import argparse
import dataclasses
import json
import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import time  # noqa: E402

import numpy as np  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=3.0, help="simulated flight (the rehearsal's, seed 0)")
    ap.add_argument("--gap-ms", type=float, default=25.0, help="the gap before each cold call (the default: "
                                                                "rehearse's frame interval)")
    ap.add_argument("--rounds", type=int, default=2)
    args = ap.parse_args()

    from mifly.core.calibration_record import Calibration
    from mifly.core.localizer import Localizer
    from mifly.field.rehearsal import flight_for
    from mifly.sim import simulate_flight

    sc, tr, cal = flight_for(0, args.seconds)
    fl = simulate_flight(sc, dataclasses.replace(tr, duration_s=args.seconds))
    loc = Localizer({n: sc.config_for(n) for n in "HV"}, {"H": sc.anchor.f_h_hz, "V": sc.anchor.f_v_hz},
                    Calibration(radars=cal.radars, imu_time_offset_s=cal.imu_time_offset_s))
    loc.warm_up()
    fh, fv = fl.frames["H"], fl.frames["V"]
    n = min(len(fh), len(fv))
    gap = args.gap_ms / 1e3

    def one_pass(kind: str) -> list:
        out = []
        for i in range(n):
            obs_h = loc.observe("H", fh[i])
            if kind == "after_sleep":
                time.sleep(gap)
            elif kind == "after_spin":
                end = time.perf_counter() + gap
                while time.perf_counter() < end:
                    pass
            c0 = time.thread_time()
            loc.fix_observed(fh[i], fv[i], fl.imu, obs_h, None)
            out.append(time.thread_time() - c0)
        return out

    kinds = ("back_to_back", "after_sleep", "after_spin")
    got = {k: [] for k in kinds}
    one_pass("back_to_back")  # warm-up
    for _ in range(args.rounds):
        for k in kinds:
            got[k] += one_pass(k)
    res = {"pairs": n, "gap_ms": args.gap_ms, "kernels": loc.kernels_status,
           "load_avg_1min": round(os.getloadavg()[0], 2)}
    for k in kinds:
        a = np.asarray(got[k]) * 1e3
        res[k] = {"p50_ms": round(float(np.percentile(a, 50)), 3), "p90_ms": round(float(np.percentile(a, 90)), 3)}
    print(json.dumps(res, indent=1))


if __name__ == "__main__":
    main()
