"""Bench calibration over simulated seeds: accuracy against truth, σ against the Monte Carlo spread, RX-order flip,
and the localizer's accuracy with the estimated against the true calibration.

    .venv/bin/python benchmarks/bench_calibration.py [--seeds 100] [--first 0] [--flight-seeds N] [--no-flight]
        [--json OUT]        (or --merge A.json B.json: the summary over several runs' rows)

Per seed: the documented procedure (calibration.bench.PROCEDURE: three tripod stations) is simulated with a random
true calibration (calibration.bench.draw_truth), observed through the localizer's DSP, solved jointly; then one 7-s
3D flight is simulated with the same true errors and localized with the true and with the estimated calibration.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))

from calibration.bench import flight_errors, simulate_session, truth_parameters  # noqa: E402
from calibration.observe import bench_step  # noqa: E402
from calibration.measurement_model import SolveOptions  # noqa: E402
from calibration.solve import CalibrationRefused, solve  # noqa: E402

SCALARS = ("H.rx_phase_offset_rad", "V.rx_phase_offset_rad", "H.range_bias_m", "V.range_bias_m", "H.latency_s",
           "V.latency_s", "imu_time_offset_s", "heading_deg")
ROTATIONS = ("H.R_body_from_radar", "V.R_body_from_radar")


def parameter_errors(result, truth) -> dict:
    """{NAME: (error, sigma)}: scalar errors wrapped where angular; rotations: the baseline-direction angle (deg)."""
    tp = truth_parameters(truth)
    out = {}
    for name in SCALARS:
        v, s = result.parameters[name]["value"], result.parameters[name]["sigma"]
        e = v - tp[name]
        if name == "heading_deg":
            e = (e + 180.0) % 360.0 - 180.0
        elif name.endswith("_rad"):
            e = (e + math.pi) % (2 * math.pi) - math.pi
        out[name] = (float(e), float(s))
    for name in ROTATIONS:
        b = np.asarray(result.parameters[name]["value"])[:, 0]
        bt = np.asarray(tp[name])[:, 0]
        out[name] = (float(math.degrees(math.acos(np.clip(b @ bt, -1.0, 1.0)))), float(result.parameters[name]["sigma"]))
    return out


def run_seed(seed: int, flight: bool) -> dict:
    t0 = time.perf_counter()
    recs, truth = simulate_session(seed)
    steps = [bench_step(r) for r in recs]
    t1 = time.perf_counter()
    lever = {n: recs[0].lever_arm_m[n] for n in ("H", "V")}
    try:
        res = solve(steps, lever)
    except CalibrationRefused as exc:
        return {"seed": seed, "refused": str(exc)}
    t2 = time.perf_counter()
    flips_true = {n: bool(truth.radars[n].R_body_from_radar[:, 0] @ np.eye(3)[:, 0] < 0) if n == "H" else
                  bool(truth.radars[n].R_body_from_radar[:, 0] @ np.array([0.0, 0.0, 1.0]) < 0) for n in ("H", "V")}
    row = {"seed": seed, "errors": parameter_errors(res, truth), "flip_ok": flips_true == res.rx_order_reversed,
           "latency_floor_s": SolveOptions().latency_floor_s,
           "flips": flips_true, "chi2": res.residuals["chi2_per_dof"], "t_sim_obs_s": t1 - t0, "t_solve_s": t2 - t1}
    if flight:
        fe = flight_errors(truth, {"true": truth, "estimated": res.calibration}, seed)
        row["flight"] = {k: [float(np.percentile(v["error_m"], 50)), float(np.percentile(v["error_m"], 90)),
                             len(v["error_m"])] for k, v in fe.items()}
        row["flight_errors"] = {k: v["error_m"].tolist() for k, v in fe.items()}
    return row


def summarize(rows: list) -> dict:
    ok = [r for r in rows if "errors" in r]
    floor = SolveOptions().latency_floor_s
    for r in ok:
        # Rows written before the latency σ floor existed: add it (in quadrature, exactly what the solve now does).
        if "latency_floor_s" not in r:
            for n in ("H.latency_s", "V.latency_s"):
                e, s = r["errors"][n]
                r["errors"][n] = (e, math.hypot(s, floor))
            r["latency_floor_s"] = floor
    summary = {"seeds": len(rows), "refused": len(rows) - len(ok), "flip_found": sum(r["flip_ok"] for r in ok)}
    per = {}
    for name in SCALARS + ROTATIONS:
        e = np.array([r["errors"][name][0] for r in ok])
        s = np.array([r["errors"][name][1] for r in ok])
        if name in ROTATIONS:
            # A 2-D error: |e| ≤ 3σ_rms is the 3-σ statement; spread = RMS angle.
            within = np.mean(np.abs(e) <= 3 * s)
            spread = float(np.sqrt(np.mean(e ** 2)))
        else:
            within = np.mean(np.abs(e) <= 3 * s)
            spread = float(np.std(e))
        per[name] = {"within_3sigma": float(within), "mc_spread": spread, "median_sigma": float(np.median(s)),
                     "sigma_over_spread": float(np.median(s) / spread) if spread > 0 else math.inf,
                     "mean_error": float(np.mean(e))}
    summary["parameters"] = per
    fl = [r for r in ok if "flight" in r]
    if fl:
        et = np.concatenate([r["flight_errors"]["true"] for r in fl])
        ee = np.concatenate([r["flight_errors"]["estimated"] for r in fl])
        summary["flight"] = {
            "true_p50_m": float(np.percentile(et, 50)), "true_p90_m": float(np.percentile(et, 90)),
            "estimated_p50_m": float(np.percentile(ee, 50)), "estimated_p90_m": float(np.percentile(ee, 90)),
            "ratio_p50": float(np.percentile(ee, 50) / np.percentile(et, 50)),
            "ratio_p90": float(np.percentile(ee, 90) / np.percentile(et, 90)),
            "per_seed_ratio_p50_median": float(np.median([r["flight"]["estimated"][0] / r["flight"]["true"][0]
                                                          for r in fl])),
            "fixes_true": int(et.size), "fixes_estimated": int(ee.size)}
    return summary


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=100)
    ap.add_argument("--first", type=int, default=0)
    ap.add_argument("--flight-seeds", type=int, default=None,
                    help="fly the localizer check on only the first N seeds (default: all)")
    ap.add_argument("--no-flight", action="store_true")
    ap.add_argument("--json", help="write every seed's row and the summary here")
    ap.add_argument("--merge", nargs="+", metavar="JSON", help="only summarize the rows of earlier --json runs")
    args = ap.parse_args()
    if args.merge:
        rows = []
        for path in args.merge:
            with open(path) as f:
                rows += json.load(f)["rows"]
        print(json.dumps(summarize(rows), indent=1))
        return 0
    rows = []
    for seed in range(args.first, args.first + args.seeds):
        fly = not args.no_flight and (args.flight_seeds is None or seed - args.first < args.flight_seeds)
        row = run_seed(seed, fly)
        rows.append(row)
        if "refused" in row:
            print(f"seed {seed}: REFUSED {row['refused']}", flush=True)
            continue
        worst = max(row["errors"].items(), key=lambda kv: abs(kv[1][0]) / kv[1][1])
        fl = row.get("flight")
        fl_txt = "" if not fl else (f" flight p50 {fl['true'][0] * 100:.2f}/{fl['estimated'][0] * 100:.2f} cm"
                                    f" p90 {fl['true'][1] * 100:.2f}/{fl['estimated'][1] * 100:.2f} cm")
        print(f"seed {seed}: flip {'ok' if row['flip_ok'] else 'WRONG'} {row['flips']} χ² {row['chi2']:.2f} "
              f"worst {worst[0]} {abs(worst[1][0]) / worst[1][1]:.1f}σ solve {row['t_solve_s']:.1f} s{fl_txt}",
              flush=True)
        if args.json:
            with open(args.json, "w") as f:
                json.dump({"rows": rows, "summary": summarize(rows)}, f)
    s = summarize(rows)
    print(json.dumps(s, indent=1))
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"rows": rows, "summary": s}, f)
    return 0


if __name__ == "__main__":
    sys.exit(main())
