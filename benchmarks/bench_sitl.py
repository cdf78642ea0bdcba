"""The closed loop with a real PX4 SITL: ``mifly sitl`` flights checked against their acceptance figures.

Runs, one after the other (each starts its own PX4 from the build):

* ``hover`` 60 s at anchor heading 30°: EV fused within 5 s of the first pose and for ≥ 95 % of the flight, hold
  error (PX4's true state) p90 ≤ 10 cm, our pose error p50 ≤ 3 cm;
* ``square`` (1 m sides, 0.5 m/s) at anchor headings 30° and 210°: the truth follows within 15 cm p90, no wrong-way
  leg;
* ``hover`` with ``--unplug-at 30``: no stale pose, reset_counter + 1, back within 10 cm of the setpoint within 3 s.

Usage: ``python benchmarks/bench_sitl.py --px4 PX4-Autopilot/build/px4_sitl_sih [--seconds 60] [--only hover]
[--plots DIR] [--json]``; the build may also come from ``MIFLY_PX4_BUILD``. Without a build it says so and exits 0
(nothing to measure here). Each run's report is printed; ``--json`` prints them all as one object.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time

RUNS = {
    "hover": ["--pattern", "hover", "--anchor-heading-deg", "30"],
    "square30": ["--pattern", "square", "--anchor-heading-deg", "30"],
    "square210": ["--pattern", "square", "--anchor-heading-deg", "210"],
    "unplug": ["--pattern", "hover", "--anchor-heading-deg", "30", "--unplug-at", "30"],
}


def checks(name: str, r: dict) -> dict:
    """The acceptance figures of one run: ``{check: (value, passed)}``."""
    out = {}
    ev, hold, pose = r.get("ev") or {}, r["hold_error_m"]["3d"], r["pose_error_m"]["3d"]
    if name == "hover":
        out["first EV fusion ≤ 5 s"] = (ev.get("first_fusion_s"), ev.get("first_fusion_s") is not None
                                        and ev["first_fusion_s"] <= 5.0)
        out["EV fused ≥ 95 %"] = (ev.get("share"), ev.get("share") is not None and ev["share"] >= 0.95)
        out["hold p90 ≤ 10 cm"] = (hold["p90"], hold["p90"] is not None and hold["p90"] <= 0.10)
        out["pose p50 ≤ 3 cm"] = (pose["p50"], pose["p50"] is not None and pose["p50"] <= 0.03)
    elif name.startswith("square"):
        out["hold p90 ≤ 15 cm"] = (hold["p90"], hold["p90"] is not None and hold["p90"] <= 0.15)
        legs = r.get("legs") or {}
        out["no wrong-way leg"] = (legs.get("wrong_way"), legs.get("legs", 0) > 0 and legs.get("wrong_way") == 0)
    elif name == "unplug":
        u = r.get("unplug") or {}
        rc = u.get("reset_counter") or {}
        out["no stale pose"] = (u.get("stale_poses"), u.get("stale_poses") == 0)
        out["reset_counter + 1"] = ((rc.get("before"), rc.get("after")), rc.get("before") is not None
                                    and rc.get("after") == rc["before"] + 1)
        out["back within 10 cm ≤ 3 s"] = (u.get("recovery_s"), u.get("recovery_s") is not None
                                          and u["recovery_s"] <= 3.0)
    out["never left the field of view"] = ((r.get("field_of_view") or {}).get("left"),
                                           (r.get("field_of_view") or {}).get("left") is False)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--px4", default=os.environ.get("MIFLY_PX4_BUILD"), help="PX4 build/px4_sitl_sih directory")
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--only", choices=sorted(RUNS), action="append")
    ap.add_argument("--plots", default=None, help="write each run's figure to this directory")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    if not a.px4 or not os.path.isfile(os.path.join(a.px4, "bin", "px4")):
        print("bench_sitl: no PX4 SITL build given (--px4 DIR or MIFLY_PX4_BUILD; hw_docs/sitl.md §1): nothing run")
        return 0
    results = {}
    for name in a.only or list(RUNS):
        cmd = [sys.executable, "-m", "mifly.cli.main", "sitl", "--px4", a.px4, "--seconds", f"{a.seconds:g}",
               "--json", *RUNS[name]]
        if a.plots:
            os.makedirs(a.plots, exist_ok=True)
            cmd += ["--plot", os.path.join(a.plots, f"sitl-{name}.png"), "--overwrite"]
        t0 = time.monotonic()
        p = subprocess.run(cmd, capture_output=True, text=True)
        took = time.monotonic() - t0
        try:
            report = json.loads(p.stdout.strip().splitlines()[-1])
        except (ValueError, IndexError):
            print(f"{name}: exit {p.returncode} after {took:.0f} s: {p.stderr.strip().splitlines()[-1:]}")
            results[name] = {"exit": p.returncode, "stderr": p.stderr[-2000:]}
            continue
        c = checks(name, report)
        results[name] = {"exit": p.returncode, "seconds": round(took, 1), "checks": {k: v[0] for k, v in c.items()},
                         "passed": {k: v[1] for k, v in c.items()}, "report": report}
        if not a.json:
            print(f"{name}: exit {p.returncode}, {took:.0f} s")
            for k, (v, ok) in c.items():
                print(f"  {'ok  ' if ok else 'FAIL'} {k}: {v}")
            h, e = report["hold_error_m"]["3d"], report["pose_error_m"]["3d"]
            print(f"  hold p50/p90/max {h['p50']}/{h['p90']}/{h['max']} m; pose p50/p90 {e['p50']}/{e['p90']} m; "
                  f"EV test ratio {report.get('ev_test_ratio')}; resets {report.get('resets')}")
    if a.json:
        print(json.dumps(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
