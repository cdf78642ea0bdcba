"""The IMU–radar filter in the live loop: ``mifly rehearse --method ekf`` with HIGHRES_IMU at 200 Hz, then
``mifly localize --method ekf`` on its recording.

    .venv/bin/python benchmarks/bench_live_ekf.py [--seconds 20] [--seeds 3,4] [--frame-interval-ms 25]
        [--imu-hz 200] [--unplug-at S] [--mistuned measK]

Per run (each seed one rehearsal, the emulated boards and flight controller in their own processes, as `mifly
rehearse` runs them), it prints:

* **poses per radar frame**: poses sent / frames the filter observed, and whether the loop kept every frame —
  frames the drivers delivered (recorded) = frames observed by the filter, the drivers' dropped counts (frames the
  boards numbered but that never arrived), and the frames that arrived too late to be applied (``ekf.stale``:
  the boards, synthesizing on the same cores, fell behind);
* **accuracy live vs offline**: the 3D error the emulated flight controller measured on every pose it received
  (p50/p90), the error of the replayed poses against the flight's truth, whether ``localize --method ekf`` on the
  recording reproduced every live pose bit for bit (``identical`` of ``recorded``), and the single-shot fixes of
  ``mifly localize`` on the same recording against the same truth for comparison;
* **CPU** per IMU sample (the filter's propagation), per radar update (its update) and per observation (the
  localizer's per-frame DSP), thread CPU time of the pipeline thread measured live (p50/p99, µs);
* the load average before and after (the machine is shared).

``--mistuned measK`` runs each rehearsal with the live filter told measurement variances K times too small
(``measurement_variance_scale`` and the σ floors: ``meas5`` as tests/test_ekf_fallback.py does; ``meas2`` leaves the
monitor near its bound, so it switches back and forth), so that the consistency monitor says overconfident and the
poses fall back to single-shot fixes (hw_docs/fusion.md §10, the fallback). It adds, per run: the poses sent
from each source, the time in fallback, the switches (their position step in cm and in σ of the combined
covariance, with or without ``reset_counter`` + 1), the 3D error and position NEES (3 = honest) of the poses sent
from each source and of the filter's poses held meanwhile, the replay of the sent stream, and the CPU per
single-shot fix. (The filter's settings are changed in the rehearsal's own process, by replacing
``mifly.field.live_filter.filter_config_for``: rehearse has no option for a mis-tuned filter.)

``--cpu`` instead times the filter alone (the same synthetic flight, thread CPU time, three passes).
``--synthetic-outages`` instead drives the filter's step rule (mifly.core.ekf.live) with the seeded synthetic flight
of tests/test_ekf.py as a live loop would see it (tests/test_live_ekf.py's ``drive``), the H radar or both radars
silent for 1 s from 2.5 s, and prints how the poses behaved: how many were sent during the outage, the largest
position σ before, at the last valid pose and at most, when the poses stopped, and whether the first pose after
carried a reset.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
MIFLY = [sys.executable, "-m", "mifly.cli.main"]


def _errors(reader, rows) -> np.ndarray:
    """3D errors (m) of valid pose rows (t_s host clock) against the rehearsal flight's truth."""
    from mifly.field.rehearsal import flight_for

    info = reader.metadata()["info"]["rehearsal"]
    _, traj, _ = flight_for(int(info["seed"]), float(info["seconds"]))
    t0 = float(info["flight_t0_s"])
    ok = [r for r in rows if r["status"] == "fix"]
    if not ok:
        return np.zeros(0)
    t = np.array([r["t_s"] for r in ok]) - t0
    p = np.array([[r["x_m"], r["y_m"], r["z_m"]] for r in ok])
    return np.linalg.norm(p - traj.pose(t)[0], axis=1)


def pct(e: np.ndarray, q: float):
    return round(float(np.percentile(e, q)) * 100, 2) if e.size else None


#: the rehearsal's process with the live filter mis-tuned (--mistuned): argv[1] the variant, the rest mifly's argv
_MISTUNED = r"""
import math, sys
from dataclasses import replace
import mifly.field.live_filter as lf
orig, variant = lf.filter_config_for, sys.argv[1]
def mistuned(cal):
    cfg, src = orig(cal)
    k = 1.0 / float(variant[len("meas"):])
    cfg = replace(cfg, measurement_variance_scale=cfg.measurement_variance_scale * k,
                  range_sigma_floor_m=cfg.range_sigma_floor_m * math.sqrt(k),
                  sin_sigma_floor=cfg.sin_sigma_floor * math.sqrt(k),
                  radial_velocity_sigma_m_s=cfg.radial_velocity_sigma_m_s * math.sqrt(k),
                  radial_velocity_sigma_floor_m_s=cfg.radial_velocity_sigma_floor_m_s * math.sqrt(k))
    return cfg, src
lf.filter_config_for = mistuned
from mifly.cli.main import main
sys.argv = ["mifly"] + sys.argv[2:]
main(sys.argv[1:])
"""


def _rows_nees(reader, rows) -> float | None:
    """Mean 3-dof position NEES (3 = honest) of valid pose rows against the rehearsal flight's truth."""
    from mifly.field.rehearsal import flight_for

    info = reader.metadata()["info"]["rehearsal"]
    _, traj, _ = flight_for(int(info["seed"]), float(info["seconds"]))
    ok = [r for r in rows if r["status"] == "fix"]
    if not ok:
        return None
    t = np.array([r["t_s"] for r in ok]) - float(info["flight_t0_s"])
    e = np.array([[r["x_m"], r["y_m"], r["z_m"]] for r in ok]) - traj.pose(t)[0]
    keys = (("cov_xx_m2", "cov_xy_m2", "cov_xz_m2"), ("cov_xy_m2", "cov_yy_m2", "cov_yz_m2"),
            ("cov_xz_m2", "cov_yz_m2", "cov_zz_m2"))
    P = np.array([[[r[k] for k in row] for row in keys] for r in ok])
    return round(float(np.mean(np.einsum("ni,ni->n", e, np.linalg.solve(P, e[..., None])[..., 0]))), 2)


def fallback_report(reader, rows, s: dict, lf: dict) -> dict:
    """The fallback of one run (--mistuned): sources, switches, errors and NEES by source, the sent stream's replay."""
    fb = s["ekf"]["fallback"]
    by = {}
    for name in ("filter", "single", "held"):
        sel = [r for r in rows if r.get("output") == name]
        e = _errors(reader, sel)
        by[name] = {"n": len(sel), "p50_cm": pct(e, 50), "p90_cm": pct(e, 90), "nees": _rows_nees(reader, sel)}
    return {"sent": fb["sent"], "seconds_in_fallback": fb["seconds"], "switches": fb["switches"],
            "switch_resets": fb["switch_resets"],
            "switch_steps": [{"to": w["to"], "step_cm": None if w["step_m"] is None else round(w["step_m"] * 100, 2),
                              "sigma": None if w["mahalanobis"] is None else round(w["mahalanobis"], 2),
                              "reset": w["reset"]} for w in fb["recent_switches"]],
            "by_output": by, "sent_stream_replay": lf["sent_stream"], "fallback_replay": lf["fallback"],
            "cpu_per_single_fix_us": s["ekf"]["cpu_us"].get("per_single_fix")}


def one_run(seed: int, seconds: float, interval_ms: float, imu_hz: float, unplug_at: float | None,
            work: str, mistuned: str | None = None) -> dict:
    from mifly.flight_recording import FlightRecordingReader
    from mifly.offline.poses_csv import read_poses_csv

    rec = os.path.join(work, f"live-{seed}.mcap")
    cmd = ([sys.executable, "-c", _MISTUNED, mistuned] if mistuned else MIFLY) + ["rehearse", "--seconds", f"{seconds:g}", "--seed", str(seed), "--method", "ekf", "--imu-hz",
                   f"{imu_hz:g}", "--frame-interval-ms", f"{interval_ms:g}", "--record", rec, "--overwrite", "--json"]
    if unplug_at is not None:
        cmd += ["--unplug-at", f"{unplug_at:g}"]
    load0 = os.getloadavg()[0]
    live = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, timeout=seconds * 10 + 300)
    if live.returncode not in (0, 12):
        raise RuntimeError(f"rehearse failed ({live.returncode}): {live.stderr.strip()[-500:]}")
    s = json.loads(live.stdout)
    load1 = os.getloadavg()[0]
    ekf_csv, single_csv = os.path.join(work, f"ekf-{seed}.csv"), os.path.join(work, f"single-{seed}.csv")
    off = subprocess.run(MIFLY + ["localize", rec, "--method", "ekf", "-o", ekf_csv, "--overwrite", "--json"],
                         capture_output=True, text=True, cwd=ROOT, timeout=600)
    if off.returncode != 0:
        raise RuntimeError(f"localize --method ekf failed: {off.stderr.strip()}")
    o = json.loads(off.stdout)
    single = subprocess.run(MIFLY + ["localize", rec, "-o", single_csv, "--overwrite", "--json"],
                            capture_output=True, text=True, cwd=ROOT, timeout=600)
    if single.returncode != 0:
        raise RuntimeError(f"localize failed: {single.stderr.strip()}")
    reader = FlightRecordingReader(rec)
    end = reader.summary()["end"] or {}
    recorded_frames = end.get("frames", {})
    dropped = {n: st.get("dropped") for n, st in (end.get("stats") or {}).items()}
    e = s["ekf"]
    replay_err = _errors(reader, read_poses_csv(ekf_csv))
    single_err = _errors(reader, read_poses_csv(single_csv))
    poses = reader.ekf_poses()
    stale_refused = sum(1 for p in poses if p["valid"] and not p["sent"]
                        and str(p.get("not_sent_reason") or "").startswith("stale"))
    lf = o["live_filter"]
    return {
        "seed": seed, "seconds": s["seconds"], "load": [round(load0, 2), round(load1, 2)],
        "frames": {"recorded": recorded_frames, "observed": e["frames"], "driver_dropped": dropped,
                   "too_late": e.get("stale", 0),
                   "kept_every_frame": e["frames"] == sum(recorded_frames.values())
                   and not any(dropped.values()) and not e.get("stale", 0)},
        "poses_per_frame": round(s["sent"] / e["frames"], 4) if e["frames"] else None,
        "sent": s["sent"], "valid": e["valid"], "stale_sent": s["stale_sent"], "stale_refused": stale_refused,
        "nofix": s["nofix"], "resets": s["resets"],
        "imu": {"received": s["imu"]["received"], "integrated": e["imu_samples"], "late": e["imu_late"],
                "rate_hz": round(e["imu_samples"] / s["seconds"], 1)},
        "errors_cm": {"live_at_fc": {"p50": _cm(s["errors"]["3d"]["p50"]), "p90": _cm(s["errors"]["3d"]["p90"])},
                      "replayed": {"p50": pct(replay_err, 50), "p90": pct(replay_err, 90), "n": int(replay_err.size)},
                      "single_shot": {"p50": pct(single_err, 50), "p90": pct(single_err, 90),
                                      "n": int(single_err.size)}},
        "replay": {"poses": lf["poses"], "recorded": lf["recorded"], "identical": lf["identical"],
                   "differing": lf["differing"]},
        "cpu_us": e["cpu_us"], "latency_ms": s["latency_ms"],
        "from_acquisition_ms": s["stages_ms"]["from_acquisition"],
        "health": {k: e[k] for k in ("test_ratio", "accepted", "rejected", "initializations", "filter_resets")}
        | {"consistency": e["consistency"]["state"]},
        **({"fallback": fallback_report(reader, read_poses_csv(ekf_csv), s, lf)} if mistuned else {}),
    }


def _cm(v):
    return None if v is None else round(v * 100, 2)


def synthetic_outages() -> None:
    sys.path.insert(0, str(ROOT / "tests"))
    from test_ekf import simulated_world
    from test_live_ekf import drive

    world = simulated_world()
    for radar in ("H", None):
        poses, _, _, live = drive(world, drop=(2.5, 3.5), drop_radar=radar)
        inside = [p for p in poses if 2.5 <= p.t_s < 3.5]
        valid = [p for p in inside if p.valid]
        before = [p.position_sigma_m for p in poses if 2.3 < p.t_s < 2.5 and p.valid]
        after = [p for p in poses if p.t_s >= 3.5 and p.valid]
        print(json.dumps({"out": "H" if radar else "both", "valid_inside": len(valid),
                          "invalid_inside": len(inside) - len(valid),
                          "stopped_after_s": None if len(valid) == len(inside) else round(max(p.t_s for p in valid)
                                                                                          - 2.5, 3),
                          "sigma_cm": {"before": round(100 * float(np.mean(before)), 2),
                                       "last_valid": round(100 * valid[-1].position_sigma_m, 2),
                                       "max": round(100 * max(p.position_sigma_m for p in inside), 2)},
                          "reasons": sorted({re.split(r"\d", p.reason)[0].strip() for p in inside if not p.valid}),
                          "first_after_reset": bool(after[0].reset), "resets": sum(p.reset for p in poses)}))


def cpu_only() -> None:
    """The filter's own CPU per IMU sample and per radar update (thread CPU time), the synthetic flight of
    tests/test_ekf.py through the step rule, one thread, nothing else of the live loop (no DSP, no I/O)."""
    import time

    sys.path.insert(0, str(ROOT / "tests"))
    from test_ekf import simulated_world
    from test_live_ekf import drive

    world = simulated_world()
    for _ in range(3):
        _, _, _, live = drive(world, cpu_clock=time.thread_time)
        st = live.stats
        us = lambda v: {"p50": round(float(np.percentile(v, 50)) * 1e6, 1),  # noqa: E731
                        "p99": round(float(np.percentile(v, 99)) * 1e6, 1), "n": len(v)}
        print(json.dumps({"per_imu_sample_us": us(st.cpu_imu_s), "per_radar_update_us": us(st.cpu_update_s),
                          "load": round(os.getloadavg()[0], 2)}))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--seeds", default="3,4")
    ap.add_argument("--frame-interval-ms", type=float, default=25.0)
    ap.add_argument("--imu-hz", type=float, default=200.0)
    ap.add_argument("--unplug-at", type=float, default=None, help="pull the H radar for 1 s at this time")
    ap.add_argument("--synthetic-outages", action="store_true", help="the step rule on the synthetic flight, one "
                    "and both radars out for 1 s (no rehearsal)")
    ap.add_argument("--mistuned", default=None, metavar="measK", help="the live filter told measurement variances K "
                    "times too small (e.g. meas5, meas2): the fallback")
    ap.add_argument("--cpu", action="store_true", help="the filter's CPU per IMU sample and per radar update on "
                    "the synthetic flight, one thread, nothing else (no rehearsal)")
    a = ap.parse_args(argv)
    if a.mistuned is not None:
        try:
            if not a.mistuned.startswith("meas") or float(a.mistuned[4:]) <= 0:
                raise ValueError
        except ValueError:
            ap.error(f"--mistuned must be measK with K > 0 (e.g. meas5), got {a.mistuned!r}")
    if a.cpu:
        cpu_only()
        return 0
    if a.synthetic_outages:
        synthetic_outages()
        return 0
    seeds = [int(x) for x in a.seeds.split(",") if x.strip()]
    with tempfile.TemporaryDirectory() as work:
        for seed in seeds:
            r = one_run(seed, a.seconds, a.frame_interval_ms, a.imu_hz, a.unplug_at, work, a.mistuned)
            print(json.dumps(r))
            f, er, c = r["frames"], r["errors_cm"], r["cpu_us"]
            print(f"seed {seed}: {r['sent']} poses sent for {f['observed']} radar frames "
                  f"({r['poses_per_frame'] * 100:.1f} % per frame), kept every frame: {f['kept_every_frame']} "
                  f"(dropped {f['driver_dropped']}, too late to use {f['too_late']}), stale sent {r['stale_sent']}; "
                  f"3D error live at the FC p50/p90 "
                  f"{er['live_at_fc']['p50']}/{er['live_at_fc']['p90']} cm, replayed {er['replayed']['p50']}/"
                  f"{er['replayed']['p90']} cm, single-shot {er['single_shot']['p50']}/{er['single_shot']['p90']} cm;"
                  f" replay identical {r['replay']['identical']}/{r['replay']['recorded']}; CPU per IMU sample "
                  f"{c['per_imu_sample']['p50']}/{c['per_imu_sample']['p99']} µs, per radar update "
                  f"{c['per_radar_update']['p50']}/{c['per_radar_update']['p99']} µs, per observation "
                  f"{c['per_observation']['p50']}/{c['per_observation']['p99']} µs (p50/p99); load {r['load']}",
                  file=sys.stderr)
            if "fallback" in r:
                fb = r["fallback"]
                print(f"  fallback: sent {fb['sent']}, {fb['seconds_in_fallback']:.2f} s in fallback, "
                      f"{fb['switches']} switches ({fb['switch_resets']} with a reset), steps {fb['switch_steps']}; "
                      + "; ".join(f"{k} n {v['n']} p50/p90 {v['p50_cm']}/{v['p90_cm']} cm NEES {v['nees']}"
                                  for k, v in fb["by_output"].items())
                      + f"; sent stream replayed {fb['sent_stream_replay']['identical']}/"
                        f"{fb['sent_stream_replay']['sent']}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
