"""Single-shot (method "mifly"), the IMU–radar filter (method "ekf") and its fixed-interval RTS smoother on the same
seeded simulated flights: 3D position error p50/p90 and the position NEES (3 when the covariance is right).

    .venv/bin/python benchmarks/bench_smoother.py [--seconds 6] [--speeds 0.5 1 2] [--gap-ms 10] [--seeds 0 1 2]
                                                  [--imu-noise-scale 1] [--imu-noise FILE.yaml] [--json FILE]

The flights are those of benchmarks/bench_ekf.py (3D Lissajous figures 2.2–3.0 m in front of the anchor, the demo's
realistic calibration, both radars at 50 Hz, the V frames ``--gap-ms`` after the H frames, the flight controller's
attitude with its bias, the simulated 400 Hz gyro/accelerometer). The filter and the smoother get every frame's
observation (each Doppler row at its own variance), the IMU and the attitude; single-shot gets the H/V pairs.
Scored: single-shot over its fixes; filter and smoother over the same IMU-rate rows, from 0.5 s after the first
frame to the last frame (the smoother's last rows equal the filter's).
"""
from __future__ import annotations

import argparse
import json
import sys
import time

import numpy as np

from bench_ekf import chirps_of, localizer_for, make_flight, observations_of, pct, scaled_imu, single_shot
from mifly.core.ekf import FilterConfig, ImuRadarFilter, imu_noise_config
from mifly.core.ekf.smoother import smooth_track


def scores(flight, track, m) -> dict:
    off = flight.scenario.imu_clock_offset_s
    p_true, _ = flight.trajectory.pose(track.t_s[m] - off)
    d = track.position_m[m] - p_true
    e = np.linalg.norm(d, axis=1)
    nees = np.einsum("ni,nij,nj->n", d, np.linalg.inv(track.covariance[m][:, :3, :3]), d)
    return {"p50_m": pct(e, 50), "p90_m": pct(e, 90), "nees_mean": float(nees.mean()), "rows": int(m.sum())}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=6.0)
    ap.add_argument("--speeds", type=float, nargs="+", default=[0.5, 1.0, 2.0])
    ap.add_argument("--gap-ms", type=float, default=10.0)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--warmup", type=float, default=0.5)
    ap.add_argument("--imu-noise-scale", type=float, default=1.0,
                    help="multiply the simulated IMU's noise and bias walks (the filter keeps its settings)")
    ap.add_argument("--imu-noise", metavar="FILE.yaml", help="the filter's IMU noise settings from this file")
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    config = FilterConfig()
    if args.imu_noise:
        import yaml

        with open(args.imu_noise, encoding="utf-8") as fh:
            config = imu_noise_config(yaml.safe_load(fh), config, args.imu_noise)
    print(f"{'speed':>5} {'seed':>4} | {'single p50 p90':>15} | {'ekf p50 p90 NEES':>21} | {'smoothed p50 p90 NEES':>22}")
    rows = []
    for speed in args.speeds:
        for seed in args.seeds:
            flight, inertial = make_flight(speed, args.gap_ms * 1e-3, args.seconds, seed,
                                           inertial_model=scaled_imu(args.imu_noise_scale))
            loc = localizer_for(flight)
            ss = single_shot(flight, loc)
            obs = observations_of(flight, loc)
            cal = flight.scenario.true_calibration
            filt = ImuRadarFilter(cal, config, chirps_of(flight))
            t0 = time.perf_counter()
            track = filt.run(obs, inertial.samples, flight.imu, keep_smoother_data=True)
            t1 = time.perf_counter()
            sm = smooth_track(track)
            t2 = time.perf_counter()
            stamps = [f.timestamp_s for f in flight.frames["H"] + flight.frames["V"]]
            t_first = min(stamps) + cal.imu_time_offset_s + args.warmup
            t_last = max(stamps) + cal.imu_time_offset_s
            m = track.valid & (track.t_s >= t_first) & (track.t_s <= t_last)
            ek, sk = scores(flight, track, m), scores(flight, sm, m)
            rows.append({"speed_m_s": speed, "seed": seed, "single_shot": ss, "ekf": ek, "smoothed": sk,
                         "nodes": len(track.nodes), "forward_s": t1 - t0, "backward_s": t2 - t1})
            print(f"{speed:5.1f} {seed:4d} | {100 * ss['p50_m']:6.2f} {100 * ss['p90_m']:6.2f}   | "
                  f"{100 * ek['p50_m']:6.2f} {100 * ek['p90_m']:6.2f} {ek['nees_mean']:6.2f} | "
                  f"{100 * sk['p50_m']:6.2f} {100 * sk['p90_m']:6.2f} {sk['nees_mean']:6.2f}", flush=True)
    for name in ("single_shot", "ekf", "smoothed"):
        p50 = [r[name]["p50_m"] for r in rows]
        p90 = [r[name]["p90_m"] for r in rows]
        line = f"{name}: p50 median {100 * np.median(p50):.2f} cm ({100 * min(p50):.2f}…{100 * max(p50):.2f}), " \
               f"p90 median {100 * np.median(p90):.2f} cm ({100 * min(p90):.2f}…{100 * max(p90):.2f})"
        if name != "single_shot":
            nees = [r[name]["nees_mean"] for r in rows]
            line += f", NEES {min(nees):.2f}…{max(nees):.2f} (median {np.median(nees):.2f})"
        print(line)
    better = sum(r["smoothed"]["p50_m"] <= r["ekf"]["p50_m"] for r in rows)
    print(f"smoothed p50 ≤ filtered p50 on {better} of {len(rows)} flights; backward pass "
          f"{np.median([r['backward_s'] / r['nodes'] * 1e6 for r in rows]):.0f} µs per node, forward "
          f"{np.median([r['forward_s'] / r['nodes'] * 1e6 for r in rows]):.0f} µs per node (median)")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"args": vars(args), "rows": rows}, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
