"""The survey by flying (`mifly site solve`): per anchor σ, truth error and z-score over several seeds, for two
anchors 3 m and 5 m apart, flown with the survey pattern of hw_docs/site.md §3 (simulated; seeds fixed).

Two anchors on one wall (``mifly.sim.site_flight.corridor_site(2, spacing)``, 256 samples per chirp, the planner's
frequencies); the drone flies ``mifly.sim.site_scenarios.survey_flight`` for ``--duration-s`` (a slow figure in
front of the midpoint, 0.75 × the spacing out and ±¼ of it in and out, turning ±20°), both radars every 100 ms; every pair is localized by
``SiteLocalizer`` and every anchor's single-anchor fix kept, with the attitude it was turned by, as `mifly site
solve` keeps them. The simulated autopilot has its constant attitude error (roll 0.3°, pitch −0.25°, heading 0.35°).
Three solves of the same fixes, all with ``--attitude-sigma-deg 0.5 0.5``:

* ``rigid``: the attitude error added as a rigid rotation about the reference, the fixes taken as independent
  (the solve before the survey procedure);
* ``autopilot``: the σ widened by the residuals' correlation time; the site's horizontal axes are the autopilot's
  heading (`mifly site solve` without `--align`);
* ``aligned``: the site's horizontal axes defined by the anchors (`--align A1`: the bearing from A0 to A1 kept
  from the site file), the autopilot's heading offset solved with the positions (`mifly site solve --align A1`);
* ``aligned_level``: as ``aligned``, and the level error solved too, from how the fixes change as the drone turns
  (``estimate_attitude="all"``; not what `mifly site solve` does: shown for its honesty).

    .venv/bin/python benchmarks/bench_site_survey.py [--spacings 3 5] [--seeds 1 2 3] [--duration-s 40]
        [--flight survey|corridor] [--room] [--helper]

``--helper`` puts a third anchor mid-way (the anchors ``spacing/2`` apart) and flies the pattern once per
neighbouring pair (two recordings); the far anchor is then linked to the reference through the helper, and it is
the one reported (``--align`` to it).

Prints one line per spacing, seed and solve, and one JSON summary (per spacing and solve: σ, |error| and |z| per
axis, the worst over the seeds; the bearing's and the separation's σ and error).
"""
from __future__ import annotations

import argparse
import json
import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402

SOLVES = {"rigid": dict(estimate_attitude="none", correlated=False),
          "autopilot": dict(estimate_attitude="heading", correlated=True),
          "aligned": dict(estimate_attitude="heading", correlated=True, align=True),
          "aligned_level": dict(estimate_attitude="all", correlated=True, align=True)}


def survey_fixes(spacing_m, seed, duration_s, flight_kind="survey", room=False, helper=False):
    """``(truth site, pairs)``: every pair's single-anchor fixes ``{id: (f, C, R_df^s)}`` of a simulated survey
    (``helper``: a third anchor mid-way, one survey flight per neighbouring pair, the pairs of both kept)."""
    from mifly.core.fix import NoFix
    from mifly.core.localizer_config import LocalizerConfig
    from mifly.core.site_localizer import SiteLocalizer
    from mifly.sim import Scenario
    from mifly.sim.demo import DEMO_SNR_DB_AT_1M
    from mifly.sim.site_flight import SiteWorld, corridor_flight, corridor_site, simulate_site_flight
    from mifly.sim.site_scenarios import anchor_clutter, anchor_multipath, survey_flight
    from radar_hal.config import ChirpConfig

    radar = ChirpConfig().with_(samples_per_chirp=256)
    sc = Scenario(radar=radar, snr_db_at_1m=DEMO_SNR_DB_AT_1M, seed=seed, frame_period_s={"H": 0.1, "V": 0.1},
                  frame_phase_s={"H": 0.001, "V": 0.011})
    truth = corridor_site(3, 0.5 * spacing_m) if helper else corridor_site(2, spacing_m)
    ids = [a.id for a in truth.anchors]
    if flight_kind == "survey":
        flights = [survey_flight(truth, a, b, duration_s=duration_s) for a, b in zip(ids, ids[1:])]
    else:
        flights = [corridor_flight(-1.0, spacing_m + 1.0, standoff_m=2.0)]
    kw = {"clutter": anchor_clutter(truth, seed), "multipath": anchor_multipath(truth)} if room else {}
    pairs = []
    for n, tr in enumerate(flights):  # one recording per flight, as a user flies them
        flight = simulate_site_flight(sc.with_(seed=seed + 1000 * n), SiteWorld(truth, **kw), tr)
        loc = SiteLocalizer({"H": radar, "V": radar}, truth, sc.true_calibration,
                            LocalizerConfig(iq_sign=sc.iq_sign))
        fv = flight.frames["V"]
        tv = np.array([f.timestamp_s for f in fv])
        for h in flight.frames["H"]:
            v = fv[int(np.argmin(np.abs(tv - h.timestamp_s)))]
            loc.fix(h, v, flight.imu)
            pairs.append({k: (np.asarray(f.position_m, dtype=float), np.asarray(f.covariance_m2, dtype=float),
                              np.asarray(f.R_df_a, dtype=float))
                          for k, f in loc.last_singles.items() if not isinstance(f, NoFix)})
    return truth, pairs


def solve(truth, pairs, how, attitude_sigma_deg=(0.5, 0.5)):
    from mifly.core.site_survey import solve_anchor_positions

    kw = dict(SOLVES[how])
    align = kw.pop("align", False)
    a0, a1 = truth.anchors[0], truth.anchors[-1]  # the reference and the farthest anchor (the helper between)
    # the prior the flight is solved from: the truth (only the reference's position and A1's bearing are used)
    r = solve_anchor_positions(pairs, a0.id, a0.position_m, [a.id for a in truth.anchors],
                               attitude_sigma_rad=tuple(np.radians(attitude_sigma_deg)),
                               align_id=a1.id if align else None, align_position_m=a1.position_m if align else None,
                               **kw)
    e = r.positions_m[a1.id] - a1.position_m
    C = r.covariance_m2[a1.id]
    s = np.sqrt(np.diag(C))
    d = r.positions_m[a1.id] - a0.position_m
    u = d / np.linalg.norm(d)
    w = np.array([-u[1], u[0], 0.0]) / np.linalg.norm(u[:2])  # horizontal, across the baseline
    sep_sigma = float(np.sqrt(max(float(u @ C @ u), 0.0)))
    bearing_sigma_deg = float(np.degrees(np.sqrt(max(float(w @ C @ w), 0.0)) / np.linalg.norm(d[:2])))
    free = s > 1e-9  # a coordinate the site's definition fixes (aligned: A1's offset across the baseline) has σ 0
    z = [round(float(e[i] / s[i]), 2) if free[i] else None for i in range(3)]
    nees = float(e[free] @ np.linalg.solve(C[np.ix_(free, free)], e[free]))
    return {"sigma_cm": [round(float(v) * 100, 2) for v in s], "error_cm": [round(float(v) * 100, 2) for v in e],
            "z": z, "nees": round(nees, 2), "nees_dof": int(free.sum()),
            "separation_error_cm": round(float(np.linalg.norm(d) - np.linalg.norm(a1.position_m - a0.position_m))
                                         * 100, 2),
            "separation_sigma_cm": round(sep_sigma * 100, 2),
            "bearing_error_deg": round(float(np.degrees(np.arctan2(d[1], d[0]))), 3),
            "bearing_sigma_deg": round(bearing_sigma_deg, 3),
            "anchor": a1.id, "pairs_used": r.pairs_used, "chi2_per_dof": round(r.residual_chi2 / max(r.dof, 1), 2),
            "correlation_time": round(r.correlation_time, 2),
            "attitude_offset_deg": [round(float(np.degrees(v)), 3) for v in r.attitude_offset_rad]
            if r.attitude_estimated else None,
            "attitude_offset_sigma_deg": [round(float(np.degrees(np.sqrt(r.attitude_offset_covariance_rad2[i, i]))),
                                                3) for i in range(3)] if r.attitude_estimated else None}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--spacings", type=float, nargs="+", default=[3.0, 5.0])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--duration-s", type=float, default=40.0)
    ap.add_argument("--flight", choices=("survey", "corridor"), default="survey",
                    help="survey: the survey pattern; corridor: once back and forth 2 m out, facing the wall")
    ap.add_argument("--room", action="store_true", help="each anchor's own clutter and multipath")
    ap.add_argument("--helper", action="store_true",
                    help="a third anchor mid-way, and one survey flight per neighbouring pair (the two anchors "
                         "--spacings apart are linked through it)")
    ap.add_argument("--attitude-sigma-deg", type=float, nargs=2, default=(0.5, 0.5), metavar=("TILT", "YAW"))
    args = ap.parse_args()
    from mifly.sim.scenario import ImuModel

    bias = [round(float(np.degrees(v)), 3) for v in ImuModel().bias_rad]
    print(f"the simulated autopilot's constant error: roll {bias[0]}°, pitch {bias[1]}°, yaw {bias[2]}°")
    out = {"true_attitude_bias_deg": bias, "flight": args.flight, "duration_s": args.duration_s, "room": args.room, "helper": args.helper,
           "attitude_sigma_deg": list(args.attitude_sigma_deg), "spacings": {}}
    for spacing in args.spacings:
        per = {how: [] for how in SOLVES}
        for seed in args.seeds:
            truth, pairs = survey_fixes(spacing, seed, args.duration_s, args.flight, args.room, args.helper)
            both = sum(len(p) >= 2 for p in pairs)
            for how in SOLVES:
                r = solve(truth, pairs, how, args.attitude_sigma_deg)
                r["seed"], r["pairs"], r["pairs_with_both"] = seed, len(pairs), both
                per[how].append(r)
                print(f"{spacing:g} m seed {seed} {how:13s}: σ {r['sigma_cm']} cm, error {r['error_cm']} cm, "
                      f"z {r['z']}, NEES {r['nees']}; bearing σ {r['bearing_sigma_deg']}°, separation σ "
                      f"{r['separation_sigma_cm']} cm; τ {r['correlation_time']}, χ²/dof {r['chi2_per_dof']}, "
                      f"{both}/{len(pairs)} pairs with both; offset {r['attitude_offset_deg']} ± "
                      f"{r['attitude_offset_sigma_deg']}°", flush=True)
        out["spacings"][f"{spacing:g}"] = {
            how: {"sigma_cm_max": [max(r["sigma_cm"][i] for r in rs) for i in range(3)],
                  "abs_error_cm_max": [max(abs(r["error_cm"][i]) for r in rs) for i in range(3)],
                  "abs_z_max": [max((abs(r["z"][i]) for r in rs if r["z"][i] is not None), default=None)
                                for i in range(3)],
                  "nees_max": max(r["nees"] for r in rs),
                  "within_3_sigma": all(max(abs(z) for z in r["z"] if z is not None) <= 3.0 for r in rs),
                  "bearing_sigma_deg_max": max(r["bearing_sigma_deg"] for r in rs),
                  "runs": rs} for how, rs in per.items()}
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
