"""The closed loop with ArduCopter SITL: ``mifly sitl --ardupilot BUILD`` checked against its acceptance figures.

One flight (hw_docs/sitl-ardupilot.md): EKF3 uses our poses (external navigation) with GPS off, pre-arm clean, arms in
GUIDED, takes off to 1 m (the start point ``0,-2,0`` with the anchor 1 m up), holds 20 s, lands. Checked:

* EKF3 fused our poses (its "using external nav data" message and EKF_STATUS_REPORT position flags);
* EKF3's position against the expected one (the truth in its frame) p50 ≤ 1.5 cm, where the report has it
  (``ekf_position_error_m``); our poses against the truth p50 ≤ 3 cm;
* the hold: the true position against the setpoint p90 ≤ 10 cm;
* landed and disarmed (no ``events``).

Usage: ``python benchmarks/bench_sitl_ardupilot.py --build ardupilot/build/sitl [--seconds 20] [--json]``; the build
may also come from ``MIFLY_ARDUPILOT_BUILD``. Without a build it says so and exits 0 (nothing to measure here).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time


def _has_binary(build: str | None) -> bool:
    if not build:
        return False
    return any(os.path.isfile(p) for p in (build, os.path.join(build, "bin", "arducopter"),
                                           os.path.join(build, "build", "sitl", "bin", "arducopter")))


def checks(r: dict) -> dict:
    """The acceptance figures of one hover: ``{check: (value, passed)}``."""
    out = {}
    ev = r.get("ev") or {}
    out["EKF3 used our poses"] = (ev.get("first_fusion_s"), ev.get("first_fusion_s") is not None)
    ekf = (r.get("ekf_position_error_m") or {}).get("3d") or {}
    if ekf:
        out["EKF3 position p50 ≤ 1.5 cm"] = (ekf.get("p50"), ekf.get("p50") is not None and ekf["p50"] <= 0.015)
    pose, hold = r["pose_error_m"]["3d"], r["hold_error_m"]["3d"]
    out["pose p50 ≤ 3 cm"] = (pose["p50"], pose["p50"] is not None and pose["p50"] <= 0.03)
    out["hold p90 ≤ 10 cm"] = (hold["p90"], hold["p90"] is not None and hold["p90"] <= 0.10)
    out["landed, no events"] = (r.get("events"), not r.get("events"))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--build", default=os.environ.get("MIFLY_ARDUPILOT_BUILD"),
                    help="ArduCopter SITL: build/sitl directory, source tree or the arducopter binary")
    ap.add_argument("--seconds", type=float, default=20.0)
    ap.add_argument("--heading", type=float, default=30.0, help="anchor heading, deg (the vehicle starts facing it)")
    ap.add_argument("--plot", default=None)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    if not _has_binary(a.build):
        print("bench_sitl_ardupilot: no ArduCopter SITL build given (--build DIR or MIFLY_ARDUPILOT_BUILD; "
              "hw_docs/sitl-ardupilot.md §1): nothing run")
        return 0
    cmd = [sys.executable, "-m", "mifly.cli.main", "sitl", "--ardupilot", a.build,
           "--pattern", "hover", "--seconds", f"{a.seconds:g}", "--anchor-heading-deg", f"{a.heading:g}", "--json"]
    if a.plot:
        cmd += ["--plot", a.plot, "--overwrite"]
    t0 = time.monotonic()
    p = subprocess.run(cmd, capture_output=True, text=True)
    took = time.monotonic() - t0
    try:
        report = json.loads(p.stdout.strip().splitlines()[-1])
    except (ValueError, IndexError):
        print(f"hover: exit {p.returncode} after {took:.0f} s: {p.stderr.strip().splitlines()[-1:]}")
        return 1
    c = checks(report)
    if a.json:
        print(json.dumps({"exit": p.returncode, "seconds": round(took, 1), "checks": {k: v[0] for k, v in c.items()},
                          "passed": {k: v[1] for k, v in c.items()}, "report": report}))
    else:
        print(f"hover: exit {p.returncode}, {took:.0f} s")
        for k, (v, ok) in c.items():
            print(f"  {'ok  ' if ok else 'FAIL'} {k}: {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
