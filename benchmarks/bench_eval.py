"""mifly eval against simulated motion capture: how close the estimated clock offset and alignment come to the
truth, and how fast, over several seeded flights. Run: .venv/bin/python benchmarks/bench_eval.py [--seeds N]

Each flight: a 3D flight, poses at 50 Hz = truth + Gaussian noise σ = (10, 4, 8) mm and (0.5, 0.5, 1.0)° (the
`mifly eval simulate` defaults), Motive export at 240 Hz with 0.2 mm / 0.03° noise and tracking losses, Y-up room.
"""
import argparse
import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import time  # noqa: E402

import numpy as np  # noqa: E402

from mifly.offline.eval.mocap import format_motive_csv, parse_motive_csv  # noqa: E402
from mifly.offline.eval.session import evaluate_flight  # noqa: E402
from mifly.offline.eval.mocap_sim import simulate_session  # noqa: E402


def _angle_deg(Ra, Rb):
    return float(np.degrees(np.arccos(np.clip((np.trace(Ra.T @ Rb) - 1) / 2, -1, 1))))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, default=8)
    ap.add_argument("--seconds", type=float, default=30.0)
    args = ap.parse_args()
    rows = []
    for seed in range(args.seeds):
        s = simulate_session(seed, args.seconds)
        t0 = time.perf_counter()
        text = format_motive_csv(s.take)
        t1 = time.perf_counter()
        track = parse_motive_csv(text, "drone")
        t2 = time.perf_counter()
        r = evaluate_flight(s.poses, track, lever_arm_m=s.setup.body_in_rigid.t_m)
        t3 = time.perf_counter()
        a, truth = r.alignment, s.setup
        rows.append((abs(a.time_offset_s - truth.clock_offset_s) * 1e3, a.time_offset_sigma_s * 1e3,
                     _angle_deg(a.anchor_in_mocap.R, truth.anchor_in_mocap.R),
                     np.max(np.abs(a.anchor_in_mocap.t_m - truth.anchor_in_mocap.t_m)) * 1e3,
                     np.max(a.anchor_sigma_m) * 1e3, r.evaluated, len(track), t1 - t0, t2 - t1, t3 - t2,
                     np.linalg.norm(a.anchor_sigma_deg)))
        print(f"seed {seed}: |Δτ| {rows[-1][0]:.3f} ms (σ {rows[-1][1]:.3f}), "
              f"rotation {rows[-1][2]:.4f}° (σ {rows[-1][10]:.4f}), "
              f"translation {rows[-1][3]:.3f} mm (σ ≤ {rows[-1][4]:.3f}), {r.evaluated} fixes, "
              f"{len(track)} mocap samples; write {rows[-1][7]:.2f} s, parse {rows[-1][8]:.2f} s, "
              f"align+evaluate {rows[-1][9]:.2f} s")
    a = np.array(rows)
    print(f"worst of {len(rows)}: |Δτ| {a[:, 0].max():.3f} ms, rotation {a[:, 2].max():.4f}°, translation "
          f"{a[:, 3].max():.3f} mm; median align+evaluate {np.median(a[:, 9]):.2f} s for "
          f"{int(np.median(a[:, 5]))} fixes, parse {np.median(a[:, 6] / a[:, 8]):.0f} mocap rows/s")


if __name__ == "__main__":
    main()
