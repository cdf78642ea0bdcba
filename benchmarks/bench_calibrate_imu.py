"""How well ``mifly calibrate imu`` (calibration.imu_noise) recovers a simulated IMU's noise from a still recording.

    .venv/bin/python benchmarks/bench_calibrate_imu.py [--scales 1 3 10] [--seeds 8] [--seconds 1800] [--rate 200]
                                                       [--json FILE]

For each scale and seed: the simulator's still IMU (``mifly.sim.imu.simulate_inertial`` on a static pose, its four
noise numbers × scale, ``--rate`` Hz, ``--seconds`` long), identified by :func:`identify_imu_noise`. Per sensor and
number, over all axes and seeds: the mean and standard deviation of the relative error (estimate / truth − 1), the
largest |error|, the share of axes within 3 of the tool's own σ, the standard deviation of the z-scores (the tool's
σ honest: ≈ 1), how many axes resolved the slope, and the filter value (the largest axis) over the truth.
"""
from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace

import numpy as np

from bench_ekf import scaled_imu
from calibration.imu_noise import AXES, SENSORS, identify_imu_noise
from mifly.sim import Scenario
from mifly.sim.imu import simulate_inertial
from mifly.sim.trajectory import trajectory_static


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scales", type=float, nargs="+", default=[1.0, 3.0, 10.0])
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--seconds", type=float, default=1800.0)
    ap.add_argument("--rate", type=float, default=200.0)
    ap.add_argument("--json", metavar="FILE")
    args = ap.parse_args()
    report = []
    for scale in args.scales:
        model = replace(scaled_imu(scale), rate_hz=args.rate)
        traj = trajectory_static((0.0, -2.0, 0.0), (0.02, -0.01, 0.3), duration_s=args.seconds)
        acc = {(s, q): {"rel": [], "z": [], "resolved": 0, "filter": []} for s in SENSORS
               for q in ("noise_density", "bias_walk")}
        t0 = time.perf_counter()
        for seed in range(args.seeds):
            smp = simulate_inertial(Scenario(seed=1000 + seed), traj, 0.0, args.seconds, model).samples
            r = identify_imu_noise(smp.t_s, smp.gyro_rad_s, smp.accel_m_s2)
            used = r.filter_values()
            for s in SENSORS:
                for q in ("noise_density", "bias_walk"):
                    true = getattr(model, f"{s}_{q}")
                    a = acc[(s, q)]
                    a["filter"].append(used[f"{s}_{q}"] / true)
                    for ax in AXES:
                        v = r.axes[s][ax]
                        val, sig, res = getattr(v, q), getattr(v, f"{q}_sigma"), getattr(v, f"{q}_resolved")
                        a["rel"].append(val / true - 1)
                        a["resolved"] += int(res)
                        if sig:
                            a["z"].append((val - true) / sig)
        elapsed = time.perf_counter() - t0
        print(f"scale ×{scale:g}: {args.seeds} seeds × {args.seconds:g} s at {args.rate:g} Hz "
              f"({elapsed / args.seeds:.1f} s per recording)")
        print(f"  {'':22s} {'rel. error mean':>15s} {'std':>7s} {'max |.|':>8s} {'≤3σ':>6s} {'z std':>6s} "
              f"{'resolved':>9s}  {'filter/true (min–max)':>22s}")
        for (s, q), a in acc.items():
            rel, z = np.array(a["rel"]), np.array(a["z"])
            within = float(np.mean(np.abs(z) <= 3)) if z.size else float("nan")
            row = {"scale": scale, "sensor": s, "quantity": q, "rel_mean": float(rel.mean()),
                   "rel_std": float(rel.std()), "rel_max_abs": float(np.abs(rel).max()), "within_3sigma": within,
                   "z_std": float(z.std()) if z.size else None, "resolved": a["resolved"], "axes": rel.size,
                   "filter_over_true_min": float(min(a["filter"])), "filter_over_true_max": float(max(a["filter"]))}
            report.append(row)
            print(f"  {s + ' ' + q:22s} {row['rel_mean'] * 100:14.2f}% {row['rel_std'] * 100:6.2f}% "
                  f"{row['rel_max_abs'] * 100:7.2f}% {within * 100:5.0f}% "
                  f"{(row['z_std'] if row['z_std'] is not None else float('nan')):6.2f} "
                  f"{a['resolved']:4d}/{rel.size:<4d}  {row['filter_over_true_min']:9.3f}–{row['filter_over_true_max']:.3f}")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as fh:
            json.dump({"args": vars(args), "rows": report}, fh, indent=1)


if __name__ == "__main__":
    main()
