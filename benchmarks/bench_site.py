"""Several anchors along a corridor: availability, accuracy, the gain where two anchors are in view, handoff steps,
and the consistency test against a wrong frequency and a moved anchor (simulated; seeds fixed).

The corridor (``mifly.sim.site_flight.corridor_site``): ``--anchors`` anchors on one wall, ``--spacing-m`` apart,
frequencies from the planner for 256 samples per chirp; the drone flies back and forth ``--standoff-m`` in front
of the wall from 1 m before the first anchor to 1 m past the last, at up to 1 m/s, level and facing the wall.
Every ``--stride``-th H frame is paired with the nearest V frame and localized by ``SiteLocalizer`` (every anchor
searched); each anchor's own single-anchor fix of the same pair (``SiteFix.per_anchor``) is "that anchor alone".

    .venv/bin/python benchmarks/bench_site.py --acceptance [--stride 4] [--seed 1] [--worlds nominal room]
        [--cache DIR]
    .venv/bin/python benchmarks/bench_site.py --handoffs --stride 4 --seeds 1 2 3 4 5 6 7 8 [--worlds nominal room]
        [--cache DIR]
    .venv/bin/python benchmarks/bench_site.py [--anchors 3] [--spacing-m 3] [--standoff-m 2] [--stride 2]
        [--seed 1] [--faults] [--survey] [--room]
    .venv/bin/python benchmarks/bench_site.py --cone [--standoff-m 2.5]
    .venv/bin/python benchmarks/bench_site.py --coverage [--anchors 3] [--spacing-m 3]
    .venv/bin/python benchmarks/bench_site.py --static-bias [--standoff-m 2] [--seed 2]

Prints a coverage map (anchors seen and availability per 0.5 m of corridor) and one JSON summary.
``--acceptance`` prints every acceptance figure of the corridor against its goal, for the nominal world and the
room (each anchor's own clutter and multipath): poses along the corridor; 3D p50/p90 against each pair's nearest
anchor flown alone (the same flight with the other anchors switched off, localized by the single-anchor
``Localizer``: the same frames, phases and noise); the gain where two anchors are in view; the handoff steps; a
swapped frequency and a moved anchor; and every single-anchor fix's NEES against its stated and its honest
covariance, per angle off boresight. ``--cache DIR`` keeps the simulated flights for the next run. ``--handoffs``
measures the handoff step over several seeds and splits it into the step had the anchor set stayed and what the
set change itself moved (:func:`handoff_decomposition`).
``--faults`` also runs the same flight with a site file whose middle anchor has another anchor's frequencies, and
with the middle anchor 30 cm from where the site file says. ``--room`` runs the nominal flight again with each
anchor's own clutter, its own multipath (the floor and the facing wall), and both (the simulated sites' room,
hw_docs/site.md §6). ``--survey`` solves the anchors' positions from the
nominal flight's single-anchor fixes (``mifly.core.site_survey``, the first anchor given) and prints each one's
error against the truth, its stated σ (random + the attitude's systematic part, ``--attitude-sigma-deg``) and
their ratio.
"""
from __future__ import annotations

import argparse
import copy
import json
import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402


def _pairs(flight, stride):
    fh, fv = flight.frames["H"], flight.frames["V"]
    tv = np.array([f.timestamp_s for f in fv])
    for h in fh[::stride]:
        v = fv[int(np.argmin(np.abs(tv - h.timestamp_s)))]
        yield h, v, flight.truth_at(0.5 * (h.timestamp_s + v.timestamp_s))[0]


def simulate(site_true, args, world_kw=None):
    """The corridor flight past the anchors of ``site_true`` (a :class:`SiteWorld` of ``world_kw``: their own
    clutter, multipath, anchors switched off), from 1 m before the first anchor to 1 m past the last. ``--cache
    DIR`` keeps each simulated flight (keyed by everything it depends on)."""
    import hashlib
    import pickle

    from mifly.core.site import site_document
    from mifly.sim import Scenario
    from mifly.sim.demo import DEMO_SNR_DB_AT_1M
    from mifly.sim.site_flight import SiteWorld, corridor_flight, simulate_site_flight
    from radar_hal.config import ChirpConfig

    radar = ChirpConfig().with_(samples_per_chirp=256)
    sc = Scenario(radar=radar, snr_db_at_1m=DEMO_SNR_DB_AT_1M, seed=args.seed)
    xs = [a.position_m[0] for a in site_true.anchors]
    lo, hi = min(xs) - 1.0, max(xs) + 1.0
    tr = corridor_flight(lo, hi, standoff_m=args.standoff_m)
    path = None
    if getattr(args, "cache", None):
        key = repr((site_document(site_true), sorted((k, repr(v)) for k, v in (world_kw or {}).items()), args.seed,
                    args.standoff_m, lo, hi))
        path = os.path.join(args.cache, hashlib.sha1(key.encode()).hexdigest()[:16] + ".pkl")
        if os.path.exists(path):
            with open(path, "rb") as f:
                return sc, radar, pickle.load(f)
    flight = simulate_site_flight(sc, SiteWorld(site_true, **(world_kw or {})), tr)
    if path is not None:
        os.makedirs(args.cache, exist_ok=True)
        with open(path, "wb") as f:
            pickle.dump(flight, f)
    return sc, radar, flight


def run(site_true, site_used, args, label, world_kw=None):
    from mifly.core.fix import NoFix
    from mifly.core.localizer_config import LocalizerConfig
    from mifly.core.site_localizer import SiteFix, SiteLocalizer

    sc, radar, flight = simulate(site_true, args, world_kw)
    loc = SiteLocalizer({"H": radar, "V": radar}, site_used, sc.true_calibration,
                        LocalizerConfig(iq_sign=sc.iq_sign))
    rows = []
    for h, v, truth in _pairs(flight, args.stride):
        out = loc.fix(h, v, flight.imu)
        alone = {}
        per = out.per_anchor if isinstance(out, SiteFix) else loc.last_per_anchor
        for k, p in per.items():
            alone[k] = None if isinstance(p, NoFix) else float(np.linalg.norm(p.position_m - truth))
        rows.append({"t": out.t_s, "x": float(truth[0]), "truth": truth, "fix": out,
                     "err": float(np.linalg.norm(out.position_m - truth)) if isinstance(out, SiteFix) else None,
                     "anchors": out.anchors if isinstance(out, SiteFix) else (), "alone": alone,
                     "rejected": dict(out.rejected) if isinstance(out, SiteFix) else {},
                     "singles": {k: (np.asarray(f.position_m), np.asarray(f.covariance_m2))
                                 for k, f in loc.last_singles.items() if not isinstance(f, NoFix)},
                     "honest": {k: np.asarray(f.covariance_m2) for k, f in per.items() if not isinstance(f, NoFix)}})
    return rows


def covariance_honesty(rows, site, bins=((0, 20), (20, 30), (30, 40), (40, 90))):
    """Per bin of the anchor's angle off the radars' boresight: every single-anchor fix's NEES against the covariance
    its localizer states (with the survey's σ) and against the site localizer's (plus what the anchor's recent fixes
    scatter beyond it), and the RMS error along the line of sight against the stated σ there. χ²(3): median 2.37."""
    out = []
    acc = {b: {"stated": [], "honest": [], "los": [], "sigma_los": []} for b in bins}
    for r in rows:
        for k, (p_rel, c) in r["singles"].items():
            a = site.anchor(k)
            rel = r["truth"] - a.position_m
            e = p_rel - rel
            ang = abs(float(np.degrees(np.arctan2(rel[0], -rel[1]))))
            b = next((b for b in bins if b[0] <= ang < b[1]), None)
            if b is None or k not in r["honest"]:
                continue
            cs = c + np.diag(np.asarray(a.sigma_position_m, dtype=float) ** 2)
            u = rel / np.linalg.norm(rel)
            acc[b]["stated"].append(float(e @ np.linalg.solve(cs, e)))
            acc[b]["honest"].append(float(e @ np.linalg.solve(r["honest"][k], e)))
            acc[b]["los"].append(float(e @ u))
            acc[b]["sigma_los"].append(float(np.sqrt(u @ c @ u)))
    for b in bins:
        d = acc[b]
        if d["stated"]:
            out.append({"off_boresight_deg": list(b), "fixes": len(d["stated"]),
                        "nees_stated_p50": round(float(np.median(d["stated"])), 1),
                        "nees_honest_p50": round(float(np.median(d["honest"])), 2),
                        "nees_honest_p90": round(float(np.percentile(d["honest"], 90)), 1),
                        "los_rms_m": round(float(np.sqrt(np.mean(np.square(d["los"])))), 4),
                        "stated_sigma_los_p50_m": round(float(np.median(d["sigma_los"])), 4)})
    return out


def summarize(rows, ids):
    errs = np.array([r["err"] for r in rows if r["err"] is not None])
    out = {"pairs": len(rows), "poses": int(errs.size), "availability": round(errs.size / len(rows), 4),
           "p50_m": round(float(np.percentile(errs, 50)), 4), "p90_m": round(float(np.percentile(errs, 90)), 4)}
    # each anchor alone on the same pairs: its availability (its own cone) and its errors where it has a fix
    out["alone"] = {}
    for k in ids:
        e = np.array([r["alone"][k] for r in rows if r["alone"].get(k) is not None])
        out["alone"][k] = {"availability": round(e.size / len(rows), 4),
                           "p50_m": round(float(np.median(e)), 4) if e.size else None}
    # where two or more anchors were fused: fused p50 against the better anchor alone on those pairs
    multi = [r for r in rows if len(r["anchors"]) >= 2]
    if multi:
        fused = np.median([r["err"] for r in multi])
        best = min(np.median([r["alone"][k] for r in multi if r["alone"].get(k) is not None] or [np.inf])
                   for k in ids)
        out["two_or_more"] = {"pairs": len(multi), "fused_p50_m": round(float(fused), 4),
                              "better_alone_p50_m": round(float(best), 4), "gain": round(float(best / fused), 3)}
    # handoffs: consecutive poses whose anchor sets differ; step = change of the error vector (the truth's motion
    # taken out), against the local p50 (poses within ±0.5 s)
    steps, same = [], []
    posed = [r for r in rows if r["err"] is not None]
    for a, b in zip(posed, posed[1:]):
        if b["t"] - a["t"] < 0.2:
            step = float(np.linalg.norm((b["fix"].position_m - b["truth"]) - (a["fix"].position_m - a["truth"])))
            local = np.median([r["err"] for r in posed if abs(r["t"] - b["t"]) <= 0.5])
            (steps if set(a["anchors"]) != set(b["anchors"]) else same).append((step, float(local), a["x"]))
    if steps:
        worst = max(steps, key=lambda s: s[0] / s[1])
        out["handoffs"] = {"count": len(steps), "largest_step_m": round(max(s[0] for s in steps), 4),
                           "worst_step_over_local_p50": round(worst[0] / worst[1], 2), "at_x_m": round(worst[2], 2)}
        # the same with the pair-to-pair noise averaged: the mean error of the 3 poses after the change against
        # that of the 3 before (within 0.5 s), against the local p50
        ev = [r["fix"].position_m - r["truth"] for r in posed]
        ts = [r["t"] for r in posed]
        mean_steps, mean_same = [], []
        for i in range(3, len(posed) - 2):
            if ts[i + 2] - ts[i - 3] > 0.6:
                continue
            step = float(np.linalg.norm(np.mean(ev[i:i + 3], axis=0) - np.mean(ev[i - 3:i], axis=0)))
            local = float(np.median([r["err"] for r in posed if abs(r["t"] - ts[i]) <= 0.5]))
            changed = set(posed[i - 1]["anchors"]) != set(posed[i]["anchors"])
            (mean_steps if changed else mean_same).append(step / local)
        if mean_steps:
            out["handoffs"]["three_pose_mean_step_over_local_p50"] = round(max(mean_steps), 2)
            if mean_same:
                out["handoffs"]["three_pose_mean_step_same_set_p99"] = round(float(np.percentile(mean_same, 99)), 2)
        if same:  # for comparison: the steps between consecutive poses from the same anchors
            r = np.array([s[0] / s[1] for s in same])
            out["handoffs"]["same_set_steps"] = {"count": len(same), "p50_over_local_p50": round(float(np.median(r)), 2),
                                                 "p99_over_local_p50": round(float(np.percentile(r, 99)), 2),
                                                 "largest_over_local_p50": round(float(r.max()), 2)}
    return out


def _fuse(fixes):
    """The information mean and covariance of ``[(position, covariance)]`` (as ``fuse_site_fixes`` fuses a set)."""
    infos = [np.linalg.inv(c) for _, c in fixes]
    cov = np.linalg.inv(np.sum(infos, axis=0))
    return cov @ np.sum([i @ p for i, (p, _) in zip(infos, fixes)], axis=0), cov


def handoff_decomposition(rows):
    """Every handoff of :func:`run`'s ``rows`` (consecutive poses, < 0.2 s apart, whose anchor sets differ), its step
    (as :func:`summarize` measures it: the change of the error vector, against the local p50) split in two, from
    the per-anchor fixes of the later pair (``SiteFix.per_anchor``, with the site localizer's covariances):

    * ``stayed``: the step had the anchor set stayed as it was (the earlier pose's anchors fused in the later pair)
      — the pair-to-pair noise the handoff happens to fall on;
    * ``set_change``: how far changing the set moved the pose in the later pair (new set − old set), and its d²
      against the covariance the change has with independent errors (the smaller set's minus the larger's): χ²(3)
      when the anchors' fixes are unbiased and honestly weighted, larger when the set change adds an offset
      (an inter-anchor bias, an anchor let in with a biased fix).

    Returns ``{"handoffs": [{"x_m", "from", "to", "step", "stayed", "set_change", "set_change_d2"}] (ratios to the
    local p50; None where an anchor of the larger set has no fix), "same_set": [step ratios between poses from one
    anchor set]}``."""
    from mifly.core.fix import NoFix

    posed = [r for r in rows if r["err"] is not None]
    out, same = [], []
    for a, b in zip(posed, posed[1:]):
        if b["t"] - a["t"] >= 0.2:
            continue
        local = float(np.median([r["err"] for r in posed if abs(r["t"] - b["t"]) <= 0.5]))
        ea = a["fix"].position_m - a["truth"]
        step = float(np.linalg.norm(b["fix"].position_m - b["truth"] - ea)) / local
        if set(a["anchors"]) == set(b["anchors"]):
            same.append(step)
            continue
        per = b["fix"].per_anchor
        old, new = set(a["anchors"]), set(b["anchors"])
        entry = {"x_m": round(float(b["x"]), 2), "from": "+".join(a["anchors"]), "to": "+".join(b["anchors"]),
                 "step": round(step, 3), "stayed": None, "set_change": None, "set_change_d2": None}
        if all(not isinstance(per[k], NoFix) for k in old | new):
            p_old, c_old = _fuse([(per[k].position_m, per[k].covariance_m2) for k in sorted(old)])
            p_new, c_new = _fuse([(per[k].position_m, per[k].covariance_m2) for k in sorted(new)])
            d = p_new - p_old
            entry["stayed"] = round(float(np.linalg.norm(p_old - b["truth"] - ea)) / local, 3)
            entry["set_change"] = round(float(np.linalg.norm(d)) / local, 3)
            if old < new or new < old:  # nested sets: the change's covariance is the smaller's minus the larger's
                c = (c_old - c_new) if old < new else (c_new - c_old)
                entry["set_change_d2"] = round(float(d @ np.linalg.solve(c, d)), 3)
        out.append(entry)
    return {"handoffs": out, "same_set": same}


def nees_by_margin(rows, bins=(1.5, 2.0, 3.0, 5.0, 10.0, np.inf)):
    """Every single-anchor fix of ``rows`` binned by its detection margin (the smaller of H's and V's statistic over
    its threshold, as the site localizer judges "barely detected"): its NEES against the site localizer's covariance
    (``SiteFix.per_anchor``: with the scatter excess and the survey σ). ``{upper bound: [NEES]}``."""
    from mifly.core.fix import NoFix

    out = {b: [] for b in bins}
    for r in rows:
        for k, p in (getattr(r["fix"], "per_anchor", None) or {}).items():
            if isinstance(p, NoFix):
                continue
            m = min(float(getattr(p.observations.get(n), "detection_ratio", np.nan)) for n in ("H", "V"))
            if np.isnan(m):
                continue
            e = np.asarray(p.position_m) - r["truth"]
            out[next(b for b in bins if m < b)].append(float(e @ np.linalg.solve(p.covariance_m2, e)))
    return out


def handoffs(args):
    """``--handoffs``: the handoff step of the corridor over ``--seeds`` and ``--worlds`` — per run the largest step
    against the local p50 (the acceptance figure), the step had the set stayed and what the set change moved, and
    pooled: how often a step exceeds ×3 at a handoff, had the set stayed, and between poses of one anchor set; the
    set change's d² against χ²(3) (:func:`handoff_decomposition`)."""
    from mifly.core.dsp.spectra import chi2_ppf
    from mifly.sim.site_flight import corridor_site
    from mifly.sim.site_scenarios import anchor_clutter, anchor_multipath

    site = corridor_site(args.anchors, args.spacing_m)
    result = {"anchors": args.anchors, "spacing_m": args.spacing_m, "standoff_m": args.standoff_m,
              "stride": args.stride, "seeds": args.seeds, "runs": {}, "pooled": {}}
    for name in args.worlds:
        pooled, same, nees = [], [], {}
        for seed in args.seeds:
            a = copy.copy(args)
            a.seed = seed
            kw = {} if name == "nominal" else {"clutter": anchor_clutter(site, seed),
                                               "multipath": anchor_multipath(site)}
            rows = run(site, site, a, name, kw)
            for b, v in nees_by_margin(rows).items():
                nees.setdefault(b, []).extend(v)
            dec = handoff_decomposition(rows)
            flagged = sorted({k for r in rows for k, why in r["rejected"].items()
                              if "inconsistent with the site" in why})
            h = dec["handoffs"]
            worst = max(h, key=lambda e: e["step"])
            s = np.array(dec["same_set"])
            run_out = {"handoffs": len(h), "worst": worst, "over_3": sum(e["step"] > 3 for e in h),
                       "flagged_inconsistent": flagged, "largest_error_m": round(max(r["err"] or 0.0 for r in rows), 4),
                       "same_set": {"steps": int(s.size), "over_3": int(np.sum(s > 3)),
                                    "p99": round(float(np.percentile(s, 99)), 2), "largest": round(float(s.max()), 2)}}
            result["runs"][f"{name} {seed}"] = run_out
            print(f"{name} seed {seed}: {len(h)} handoffs, largest step ×{worst['step']:.2f} the local p50 "
                  f"({worst['from']} → {worst['to']} at x {worst['x_m']:.2f} m; had the set stayed "
                  + ("—" if worst["stayed"] is None else f"×{worst['stayed']:.2f}") + ", the set change moved it "
                  + ("—" if worst["set_change"] is None else f"×{worst['set_change']:.2f}") + "); same anchors: "
                  f"{run_out['same_set']['over_3']} of {s.size} steps over ×3, p99 ×{run_out['same_set']['p99']:.2f}; "
                  f"largest pose error {run_out['largest_error_m'] * 100:.1f} cm; anchors flagged inconsistent with "
                  f"the (correct) site: {', '.join(flagged) or 'none'}", flush=True)
            pooled += h
            same += dec["same_set"]
        steps = np.array([e["step"] for e in pooled])
        stayed = np.array([e["stayed"] for e in pooled if e["stayed"] is not None])
        change = np.array([e["set_change"] for e in pooled if e["set_change"] is not None])
        d2 = np.array([e["set_change_d2"] for e in pooled if e["set_change_d2"] is not None])
        s = np.array(same)
        runs_over = sum(result["runs"][f"{name} {seed}"]["worst"]["step"] >= 3 for seed in args.seeds)
        p = {"runs": len(args.seeds), "runs_over_3": int(runs_over), "handoffs": int(steps.size),
             "step_p50": round(float(np.median(steps)), 2), "step_p90": round(float(np.percentile(steps, 90)), 2),
             "steps_over_3": int(np.sum(steps > 3)),
             "stayed": {"n": int(stayed.size), "p50": round(float(np.median(stayed)), 2),
                        "over_3": int(np.sum(stayed > 3))},
             "set_change": {"n": int(change.size), "p50": round(float(np.median(change)), 2),
                            "p90": round(float(np.percentile(change, 90)), 2), "largest": round(float(change.max()), 2)},
             "set_change_d2": {"n": int(d2.size), "p50": round(float(np.median(d2)), 2),
                               "p90": round(float(np.percentile(d2, 90)), 2),
                               "over_chi2_3_0.99": int(np.sum(d2 > chi2_ppf(0.99, 3))),
                               "chi2_3": {"p50": round(chi2_ppf(0.5, 3), 2), "p90": round(chi2_ppf(0.9, 3), 2)}},
             "same_set": {"steps": int(s.size), "p50": round(float(np.median(s)), 2),
                          "over_3_share": round(float(np.mean(s > 3)), 4)}}
        p["nees_by_margin"] = {("below %g" % b if np.isfinite(b) else "above 10"): {
            "fixes": len(v), "p50": round(float(np.median(v)), 2) if v else None,
            "p90": round(float(np.percentile(v, 90)), 1) if v else None} for b, v in sorted(nees.items())}
        result["pooled"][name] = p
        print(f"{name}, {len(args.seeds)} seeds: largest handoff step ≥ ×3 in {runs_over} runs; {steps.size} handoffs: "
              f"step p50 ×{p['step_p50']:.2f}, p90 ×{p['step_p90']:.2f}, {p['steps_over_3']} over ×3; had the set "
              f"stayed: p50 ×{p['stayed']['p50']:.2f}, {p['stayed']['over_3']} over ×3; the set change moved the pose "
              f"p50 ×{p['set_change']['p50']:.2f}, p90 ×{p['set_change']['p90']:.2f}, its d² p50 "
              f"{p['set_change_d2']['p50']:.2f}, p90 {p['set_change_d2']['p90']:.2f} (χ²(3): 2.37, 6.25), "
              f"{p['set_change_d2']['over_chi2_3_0.99']} of {d2.size} beyond χ²(3)'s 0.99 quantile; same anchors: "
              f"p50 ×{p['same_set']['p50']:.2f}, {p['same_set']['over_3_share']:.1%} of {s.size} steps over ×3",
              flush=True)
        print("  single-anchor fixes' NEES (χ²(3): p50 2.37, p90 6.25) by detection margin: " + "; ".join(
            f"{k} {v['fixes']} fixes p50 {v['p50']} p90 {v['p90']}" for k, v in p["nees_by_margin"].items()))
    print(json.dumps(result, indent=1))


def coverage_map(rows, ids, bin_m=0.5):
    lo = np.floor(min(r["x"] for r in rows) / bin_m) * bin_m
    lines = ["x (m)   seen  poses  " + " ".join(f"{k:>5}" for k in ids)]
    x = lo
    while x <= max(r["x"] for r in rows):
        sel = [r for r in rows if x <= r["x"] < x + bin_m]
        if sel:
            seen = np.median([sum(v is not None for v in r["alone"].values()) for r in sel]) if sel else 0
            avail = np.mean([r["err"] is not None for r in sel])
            per = [np.mean([r["alone"].get(k) is not None for r in sel]) for k in ids]
            lines.append(f"{x:5.1f}   {seen:4.1f}  {avail:5.0%}  " + " ".join(f"{p:5.0%}" for p in per))
        x += bin_m
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--anchors", type=int, default=3)
    ap.add_argument("--spacing-m", type=float, default=3.0)
    ap.add_argument("--standoff-m", type=float, default=2.0)
    ap.add_argument("--stride", type=int, default=2, help="localize every N-th H frame")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--faults", action="store_true", help="also a wrong frequency and a moved anchor")
    ap.add_argument("--survey", action="store_true", help="also solve the anchor positions from the fixes")
    ap.add_argument("--room", action="store_true",
                    help="also the same flight with each anchor's own clutter, multipath, and both "
                         "(mifly.sim.site_scenarios: anchor_clutter, anchor_multipath)")
    ap.add_argument("--attitude-sigma-deg", type=float, nargs=2, default=(0.5, 0.5), metavar=("TILT", "YAW"),
                    help="the survey's constant attitude error σ (as `mifly site solve --attitude-sigma-deg`)")
    ap.add_argument("--static-bias", action="store_true",
                    help="only: one anchor's fixes of a hovering drone in a noise-free simulation, 0–37° off "
                         "boresight: the mean error the localizer and the simulator leave between them")
    ap.add_argument("--acceptance", action="store_true",
                    help="only: every acceptance figure against its goal, single-anchor baselines flown alone")
    ap.add_argument("--worlds", nargs="+", choices=("nominal", "room"), default=("nominal", "room"),
                    help="with --acceptance: the worlds to fly (room: each anchor's own clutter and multipath)")
    ap.add_argument("--cache", metavar="DIR", help="keep the simulated flights in DIR and reuse them")
    ap.add_argument("--handoffs", action="store_true",
                    help="only: the handoff step over --seeds and --worlds, split into the step had the anchor set "
                         "stayed and what the set change moved")
    ap.add_argument("--seeds", type=int, nargs="+", default=(1, 2, 3), help="with --handoffs: the seeds to fly")
    ap.add_argument("--coverage", action="store_true",
                    help="only: how many anchors each point in front of the wall sees (the planner's visibility "
                         "model), for --anchors and --spacing-m")
    ap.add_argument("--cone", action="store_true",
                    help="only: one anchor's detection cone (a pass across it --standoff-m in front, facing its wall)")
    args = ap.parse_args()
    if args.acceptance:
        acceptance(args)
        return
    if args.handoffs:
        args.seeds = list(args.seeds)
        handoffs(args)
        return
    if args.coverage:
        from mifly.sim.site_flight import corridor_site

        text, counts = geometric_coverage(corridor_site(args.anchors, args.spacing_m))
        print(f"{args.anchors} anchors {args.spacing_m:g} m apart: anchors seen, facing the wall")
        print(text)
        print(json.dumps({"anchors": args.anchors, "spacing_m": args.spacing_m,
                          "counts": {str(k): v for k, v in counts.items()}}))
        return
    if args.cone:
        cone(args)
        return
    if args.static_bias:
        static_bias(args)
        return

    from mifly.core.site import site_document, site_from_document
    from mifly.sim.site_flight import corridor_site

    site = corridor_site(args.anchors, args.spacing_m)
    ids = [a.id for a in site.anchors]
    rows = run(site, site, args, "nominal")
    print(f"corridor: {args.anchors} anchors {args.spacing_m:g} m apart, standoff {args.standoff_m:g} m, "
          f"{len(rows)} pairs")
    print(coverage_map(rows, ids))
    result = {"anchors": args.anchors, "spacing_m": args.spacing_m, "standoff_m": args.standoff_m,
              "nominal": summarize(rows, ids)}
    if args.survey:
        from mifly.core.site_survey import solve_anchor_positions

        a0 = site.anchors[0]
        r = solve_anchor_positions([row["singles"] for row in rows], a0.id, a0.position_m, ids,
                                   attitude_sigma_rad=tuple(np.radians(args.attitude_sigma_deg)))

        def _entry(a):
            e = r.positions_m[a.id] - a.position_m
            s = np.sqrt(np.diag(r.covariance_m2[a.id]))
            return {"error_m": [round(float(v), 4) for v in e], "sigma_m": [round(float(v), 4) for v in s],
                    "sigma_random_m": [round(float(v), 4) for v in np.sqrt(np.diag(r.covariance_random_m2[a.id]))],
                    "error_over_sigma": [round(float(v), 2) for v in e / s],
                    "nees": round(float(e @ np.linalg.solve(r.covariance_m2[a.id], e)), 2)}

        result["survey"] = {"pairs_used": r.pairs_used, "pairs_rejected": r.pairs_rejected,
                            "chi2_per_dof": round(r.residual_chi2 / max(r.dof, 1), 2), "scale": round(r.scale, 3),
                            "attitude_sigma_deg": list(args.attitude_sigma_deg), "unobservable": r.unobservable,
                            "anchors": {a.id: _entry(a) for a in site.anchors[1:] if a.id in r.positions_m}}
    if args.room:
        from mifly.sim.site_scenarios import anchor_clutter, anchor_multipath

        for name, kw in (("clutter", {"clutter": anchor_clutter(site, args.seed)}),
                         ("multipath", {"multipath": anchor_multipath(site)}),
                         ("clutter_and_multipath", {"clutter": anchor_clutter(site, args.seed),
                                                    "multipath": anchor_multipath(site)})):
            result.setdefault("room", {})[name] = summarize(run(site, site, args, name, kw), ids)
    if args.faults:
        mid = args.anchors // 2
        doc = site_document(site)
        wrong = copy.deepcopy(doc)  # the middle anchor's entry holds the next anchor's frequencies (swapped)
        nxt = (mid + 1) % args.anchors
        for key in ("f_h_hz", "f_v_hz"):
            wrong["anchors"][mid][key], wrong["anchors"][nxt][key] = doc["anchors"][nxt][key], \
                doc["anchors"][mid][key]
        r = run(site, site_from_document(wrong), args, "swapped")
        result["swapped_frequencies"] = dict(summarize(r, ids), **_fault_counts(r, [ids[mid], ids[nxt]]))
        moved = copy.deepcopy(doc)
        moved["anchors"][mid]["position_m"][0] += 0.3
        r = run(site_from_document(moved), site, args, "moved")
        result["moved_30cm"] = dict(summarize(r, ids), **_fault_counts(r, [ids[mid]]))
    print(json.dumps(result, indent=1))


def single_anchor_errors(site, anchor_id, args, world_kw=None):
    """Anchor ``anchor_id`` of ``site`` alone in the world (its own clutter and multipath from ``world_kw``; the other
    anchors switched off, so its echo, its square-wave phases and the thermal noise are those of the corridor run,
    frame for frame), the same flight, localized by the single-anchor ``Localizer`` (as ``--anchor`` does): per pair
    (the same pairs as :func:`run`) the 3D error of its fix in the site frame, or None."""
    from mifly.core.fix import NoFix
    from mifly.core.localizer import Localizer
    from mifly.core.localizer_config import LocalizerConfig

    kw = {name: {anchor_id: d[anchor_id]} for name, d in (world_kw or {}).items() if anchor_id in d}
    kw["off"] = tuple(a.id for a in site.anchors if a.id != anchor_id)
    sc, radar, flight = simulate(site, args, kw)
    a = site.anchor(anchor_id)
    loc = Localizer({"H": radar, "V": radar}, {"H": a.f_h_hz, "V": a.f_v_hz}, sc.true_calibration,
                    LocalizerConfig(iq_sign=sc.iq_sign))
    out = []
    for h, v, truth in _pairs(flight, args.stride):
        f = loc.fix(h, v, flight.imu)
        out.append(None if isinstance(f, NoFix) else float(np.linalg.norm(f.position_m + a.position_m - truth)))
    return out


def acceptance_figures(rows, base, site):
    """The corridor's acceptance figures against their goals: ``rows`` from :func:`run`, ``base`` {anchor id:
    :func:`single_anchor_errors`} on the same pairs. "At the same ranges": per pair, the anchor nearest the drone
    flown alone (its single-anchor fix, or none outside its cone)."""
    ids = [a.id for a in site.anchors]
    pos = {a.id: a.position_m for a in site.anchors}
    n = len(rows)
    fused = [r["err"] for r in rows]
    near = [min(ids, key=lambda k: np.linalg.norm(r["truth"] - pos[k])) for r in rows]
    near_range = [float(np.linalg.norm(r["truth"] - pos[k])) for r, k in zip(rows, near)]
    b = [base[k][i] for i, k in enumerate(near)]
    both = [i for i in range(n) if b[i] is not None and fused[i] is not None]
    pct = lambda v, q: round(float(np.percentile(v, q)), 4) if len(v) else None  # noqa: E731
    f_all = [e for e in fused if e is not None]
    out = {"pairs": n, "availability": round(len(f_all) / n, 4),
           "alone_availability": {k: round(sum(e is not None for e in base[k]) / n, 4) for k in ids},
           "p50_m": pct(f_all, 50), "p90_m": pct(f_all, 90),
           "baseline_nearest_alone": {"pairs": sum(e is not None for e in b),
                                      "p50_m": pct([e for e in b if e is not None], 50),
                                      "p90_m": pct([e for e in b if e is not None], 90)},
           "same_pairs": {"pairs": len(both), "fused_p50_m": pct([fused[i] for i in both], 50),
                          "fused_p90_m": pct([fused[i] for i in both], 90),
                          "alone_p50_m": pct([b[i] for i in both], 50), "alone_p90_m": pct([b[i] for i in both], 90)}}
    bins = []
    for lo, hi in ((0.0, 2.1), (2.1, 2.3), (2.3, 2.6), (2.6, 9.9)):
        sel = [i for i in both if lo <= near_range[i] < hi]
        if sel:
            bins.append({"nearest_range_m": [lo, hi], "pairs": len(sel),
                         "fused_p50_m": pct([fused[i] for i in sel], 50), "alone_p50_m": pct([b[i] for i in sel], 50),
                         "fused_p90_m": pct([fused[i] for i in sel], 90), "alone_p90_m": pct([b[i] for i in sel], 90)})
    out["by_nearest_range"] = bins
    # two anchors in view: two or more anchors gave a single-anchor fix in this pair
    two = [r for r in rows if sum(v is not None for v in r["alone"].values()) >= 2 and r["err"] is not None]
    if two:
        ix = [rows.index(r) for r in two]
        fused_p50 = float(np.median([r["err"] for r in two]))
        here = min(float(np.median(e)) for e in ([r["alone"][k] for r in two if r["alone"].get(k) is not None]
                                                  for k in ids) if e)
        own = min(float(np.median(e)) for e in ([base[k][i] for i in ix if base[k][i] is not None] for k in ids)
                  if e)
        out["two_in_view"] = {"pairs": len(two), "fused_p50_m": round(fused_p50, 4),
                              "better_alone_same_frames_p50_m": round(here, 4), "gain_same_frames": round(here / fused_p50, 3),
                              "better_alone_own_world_p50_m": round(own, 4), "gain_own_world": round(own / fused_p50, 3)}
    out["handoffs"] = summarize(rows, ids).get("handoffs")
    return out


def print_acceptance(name, acc, faults=None):
    """One line per acceptance figure: measured, goal, met."""
    def line(what, value, goal, ok):
        print(f"  {what:<58} {value:<28} {goal:<18} {'met' if ok else 'NOT MET'}")

    print(f"acceptance, {name} ({acc['pairs']} pairs):")
    line("poses along the whole corridor", f"{acc['availability']:.1%}", "≥ 95 %", acc["availability"] >= 0.95)
    print("    each anchor alone (its own cone): " + ", ".join(f"{k} {v:.0%}" for k, v in
                                                          acc["alone_availability"].items()))
    sp = acc["same_pairs"]
    line("3D p50, fused vs nearest anchor alone (same pairs)",
         f"{sp['fused_p50_m'] * 100:.2f} vs {sp['alone_p50_m'] * 100:.2f} cm", "no worse",
         sp["fused_p50_m"] <= sp["alone_p50_m"])
    line("3D p90, fused vs nearest anchor alone (same pairs)",
         f"{sp['fused_p90_m'] * 100:.2f} vs {sp['alone_p90_m'] * 100:.2f} cm", "no worse",
         sp["fused_p90_m"] <= sp["alone_p90_m"])
    for bn in acc["by_nearest_range"]:
        print(f"    nearest anchor {bn['nearest_range_m'][0]:.1f}–{bn['nearest_range_m'][1]:.1f} m, {bn['pairs']} "
              f"pairs: p50 {bn['fused_p50_m'] * 100:.2f} vs {bn['alone_p50_m'] * 100:.2f} cm, p90 "
              f"{bn['fused_p90_m'] * 100:.2f} vs {bn['alone_p90_m'] * 100:.2f} cm")
    t = acc.get("two_in_view")
    if t:
        line(f"two in view ({t['pairs']} pairs): better alone (same frames) / fused",
             f"{t['better_alone_same_frames_p50_m'] * 100:.2f} / {t['fused_p50_m'] * 100:.2f} cm = ×{t['gain_same_frames']:.2f}",
             "≥ ×1.2", t["gain_same_frames"] >= 1.2)
        line("  the same, the better anchor flown alone in its own world",
             f"{t['better_alone_own_world_p50_m'] * 100:.2f} / {t['fused_p50_m'] * 100:.2f} cm = ×{t['gain_own_world']:.2f}",
             "≥ ×1.2", t["gain_own_world"] >= 1.2)
    h = acc.get("handoffs")
    if h:
        line(f"largest handoff step / local p50 ({h['count']} handoffs)",
             f"×{h['worst_step_over_local_p50']:.2f} (largest {h['largest_step_m'] * 100:.1f} cm)", "< ×3",
             h["worst_step_over_local_p50"] < 3.0)
        if "three_pose_mean_step_over_local_p50" in h:
            line("  the same, mean of the 3 poses after against the 3 before",
                 f"×{h['three_pose_mean_step_over_local_p50']:.2f} (same anchors: p99 "
                 f"×{h.get('three_pose_mean_step_same_set_p99', float('nan')):.2f})", "< ×3",
                 h["three_pose_mean_step_over_local_p50"] < 3.0)
        if "same_set_steps" in h:
            q = h["same_set_steps"]
            print(f"    steps between poses from the same anchors ({q['count']}): p50 ×{q['p50_over_local_p50']:.2f}, "
                  f"p99 ×{q['p99_over_local_p50']:.2f}, largest ×{q['largest_over_local_p50']:.2f} the local p50")
    for fname, fc in (faults or {}).items():
        for where, c in fc["faulty"].items():
            line(f"{fname}, {where.replace('_', ' ')}: faulty fix averaged in",
                 f"{c['fused']} of {c['pairs']} (rejected {c['rejected']}, refused {c['refused']})", "0",
                 c["fused"] == 0)


def acceptance(args):
    """The corridor acceptance (module docstring): nominal and room worlds, single-anchor baselines flown alone in the
    same run, a swapped frequency and a moved anchor."""
    from mifly.core.site import site_document, site_from_document
    from mifly.sim.site_flight import corridor_site
    from mifly.sim.site_scenarios import anchor_clutter, anchor_multipath

    site = corridor_site(args.anchors, args.spacing_m)
    ids = [a.id for a in site.anchors]
    worlds = {"nominal": {}, "room": {"clutter": anchor_clutter(site, args.seed), "multipath": anchor_multipath(site)}}
    result = {"anchors": args.anchors, "spacing_m": args.spacing_m, "standoff_m": args.standoff_m,
              "seed": args.seed, "stride": args.stride}
    for name in args.worlds:
        kw = worlds[name]
        rows = run(site, site, args, name, kw)
        print(f"{name}: {args.anchors} anchors {args.spacing_m:g} m apart, standoff {args.standoff_m:g} m, "
              f"{len(rows)} pairs; coverage (anchors seen, poses, each anchor's detections per 0.5 m):")
        print(coverage_map(rows, ids))
        base = {k: single_anchor_errors(site, k, args, kw) for k in ids}
        acc = acceptance_figures(rows, base, site)
        acc["covariance"] = covariance_honesty(rows, site)
        print("single-anchor fixes, NEES (χ²(3) median 2.37) against the stated covariance and the site localizer's:")
        for c in acc["covariance"]:
            print(f"  {c['off_boresight_deg'][0]:2d}–{c['off_boresight_deg'][1]:2d}° off boresight, {c['fixes']:3d} "
                  f"fixes: stated p50 {c['nees_stated_p50']:7.1f}, honest p50 {c['nees_honest_p50']:5.2f} p90 "
                  f"{c['nees_honest_p90']:5.1f}; along the line of sight RMS {c['los_rms_m'] * 100:.2f} cm against "
                  f"a stated σ {c['stated_sigma_los_p50_m'] * 100:.2f} cm")
        mid = args.anchors // 2
        doc = site_document(site)
        wrong = copy.deepcopy(doc)
        nxt = (mid + 1) % args.anchors
        for key in ("f_h_hz", "f_v_hz"):
            wrong["anchors"][mid][key], wrong["anchors"][nxt][key] = doc["anchors"][nxt][key], doc["anchors"][mid][key]
        faults = {"swapped frequencies": _fault_counts(run(site, site_from_document(wrong), args, "swapped", kw),
                                                       [ids[mid], ids[nxt]])}
        moved = copy.deepcopy(doc)
        moved["anchors"][mid]["position_m"][0] += 0.3
        moved_site = site_from_document(moved)
        faults["anchor moved 30 cm"] = _fault_counts(run(moved_site, site, args, "moved", kw), [ids[mid]])
        acc["faults"] = faults
        print_acceptance(name, acc, faults)
        result[name] = acc
    print(json.dumps(result, indent=1))


def geometric_coverage(site, standoffs_m=(1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0), step_m=0.5):
    """How many anchors each point in front of the wall sees, by the planner's visibility model (``mifly anchor
    plan --site``: within ±45° of the radars' boresight and of the anchor's, 0.2–5 m), the drone level and facing
    the wall: one row per standoff, one column per ``step_m`` along the wall from 1 m before the first anchor to
    1 m past the last. Returns (text, {standoff: [counts]})."""
    from mifly.core.site_plan import visibility

    xs = [a.position_m[0] for a in site.anchors]
    grid = np.arange(min(xs) - 1.0, max(xs) + 1.0 + 1e-9, step_m)
    lines = ["standoff (m) \\ x (m) " + " ".join(f"{x:4.1f}" for x in grid)]
    out = {}
    for d in standoffs_m:
        pos = np.stack([grid, np.full_like(grid, -d), np.zeros_like(grid)], axis=1)
        n = visibility(site, pos, [0.0]).sum(axis=-1)[0]
        out[d] = [int(v) for v in n]
        lines.append(f"{d:12.1f}        " + " ".join(f"{v:4d}" for v in n))
    return "\n".join(lines), out


def cone(args, bin_deg=5.0):
    """One anchor, the drone flying across it ``--standoff-m`` in front (facing the wall, level) from 1.2 standoffs
    + 1 m to one side to as far to the other, frames every 0.1 s: the share of pairs with a single-anchor fix and
    their p50 error per ``bin_deg`` of the anchor's angle off the radars' boresight."""
    from mifly.core.fix import NoFix
    from mifly.core.localizer_config import LocalizerConfig
    from mifly.core.site_localizer import SiteLocalizer
    from mifly.sim import Scenario
    from mifly.sim.demo import DEMO_SNR_DB_AT_1M
    from mifly.sim.site_flight import SiteWorld, corridor_flight, corridor_site, simulate_site_flight
    from radar_hal.config import ChirpConfig

    radar = ChirpConfig().with_(samples_per_chirp=256)
    sc = Scenario(radar=radar, snr_db_at_1m=DEMO_SNR_DB_AT_1M, seed=args.seed, frame_period_s={"H": 0.1, "V": 0.1},
                  frame_phase_s={"H": 0.001, "V": 0.011})
    site = corridor_site(1)
    reach = 1.2 * args.standoff_m + 1.0
    half = corridor_flight(-reach, reach, standoff_m=args.standoff_m, peak_speed_m_s=1.5)
    tr = corridor_flight(-reach, reach, standoff_m=args.standoff_m, peak_speed_m_s=1.5,
                         duration_s=0.5 * half.duration_s)  # one way
    flight = simulate_site_flight(sc, SiteWorld(site), tr)
    loc = SiteLocalizer({"H": radar, "V": radar}, site, sc.true_calibration, LocalizerConfig(iq_sign=sc.iq_sign))
    rows = []
    for h, v, truth in _pairs(flight, 1):
        loc.fix(h, v, flight.imu)
        f = loc.last_singles["A0"]
        ang = float(np.degrees(np.arctan2(truth[0], -truth[1])))
        rows.append((ang, None if isinstance(f, NoFix) else float(np.linalg.norm(f.position_m - truth))))
    print(f"one anchor, the drone {args.standoff_m:g} m in front, {len(rows)} pairs")
    print("angle (deg)  pairs  fixes  p50 (cm)")
    out = []
    for lo in np.arange(-90.0, 90.0, bin_deg):
        sel = [e for a, e in rows if lo <= a < lo + bin_deg]
        if sel:
            ok = [e for e in sel if e is not None]
            p50 = float(np.median(ok)) if ok else None
            print(f"{lo:+5.0f}…{lo + bin_deg:+3.0f}  {len(sel):5d}  {len(ok) / len(sel):5.0%}  "
                  + ("—" if p50 is None else f"{p50 * 100:.1f}"))
            out.append({"from_deg": float(lo), "pairs": len(sel), "fixes": len(ok),
                        "p50_m": None if p50 is None else round(p50, 4)})
    print(json.dumps({"standoff_m": args.standoff_m, "bins": out}))


def static_bias(args):
    """The drone hovering ``--standoff-m`` in front of one anchor's wall, level and facing it, at 0, ±1 and ±1.5 m to
    the side, 5 s each (100 pairs), in a noise-free simulation (no thermal noise, clutter, leakage, DC offset, I/Q imbalance, IMU
    noise or bias): every single-anchor fix's error, its mean and spread per position — what the simulator and the
    localizer leave between them (a survey by flying inherits it: hw_docs/site.md §3). Then two anchors 3 m apart
    with the drone between them (x = 1.5 m: both at the same range; 1.2 m): A0's fix with A1's echo in the same
    frames and with A1 switched off, noise-free and with the thermal noise."""
    from mifly.core.fix import NoFix
    from mifly.core.localizer_config import LocalizerConfig
    from mifly.core.site_localizer import SiteLocalizer
    from mifly.sim import Scenario, trajectory_static
    from mifly.sim.demo import DEMO_SNR_DB_AT_1M
    from mifly.sim.site_flight import SiteWorld, corridor_site, simulate_site_flight
    from radar_hal.config import ChirpConfig

    radar = ChirpConfig().with_(samples_per_chirp=256)
    site = corridor_site(1)
    out = []
    for x in (-1.5, -1.0, 0.0, 1.0, 1.5):
        sc = Scenario(radar=radar, snr_db_at_1m=DEMO_SNR_DB_AT_1M, seed=args.seed, noise_free=True,
                      frame_period_s={"H": 0.05, "V": 0.05}, frame_phase_s={"H": 0.001, "V": 0.011})
        flight = simulate_site_flight(sc, SiteWorld(site), trajectory_static((x, -args.standoff_m, 0.0),
                                                                             duration_s=5.0))
        loc = SiteLocalizer({"H": radar, "V": radar}, site, sc.true_calibration, LocalizerConfig(iq_sign=sc.iq_sign))
        e = []
        for h, v, truth in _pairs(flight, 1):
            loc.fix(h, v, flight.imu)
            f = loc.last_singles["A0"]
            if not isinstance(f, NoFix):
                e.append(np.asarray(f.position_m) - truth)
        e = np.array(e)
        ang = float(np.degrees(np.arctan2(x, args.standoff_m)))
        row = {"x_m": x, "off_boresight_deg": round(ang, 1), "fixes": len(e),
               "mean_error_m": [round(float(v), 5) for v in e.mean(axis=0)],
               "spread_m": [round(float(v), 5) for v in e.std(axis=0)],
               "mean_sigma_m": [round(float(v), 5) for v in e.std(axis=0) / np.sqrt(max(len(e), 1))]}
        print(f"x {x:+.1f} m ({ang:+.0f}°): {len(e)} fixes, mean error (cm) "
              + ", ".join(f"{v * 100:+.2f}" for v in row["mean_error_m"])
              + " (± " + ", ".join(f"{v * 100:.2f}" for v in row["mean_sigma_m"]) + "); spread "
              + ", ".join(f"{v * 100:.2f}" for v in row["spread_m"]))
        out.append(row)
    # two anchors 3 m apart, the drone between them: A0's fix with A1's echo in the frames and with A1 switched off
    # (the same frames otherwise), noise-free and with the thermal noise: what the neighbour's echo adds
    pair_site = corridor_site(2, 3.0)
    two = []
    for noise_free in (True, False):
        for x in (1.5, 1.2):
            sc = Scenario(radar=radar, snr_db_at_1m=DEMO_SNR_DB_AT_1M, seed=args.seed, noise_free=noise_free,
                          frame_period_s={"H": 0.05, "V": 0.05}, frame_phase_s={"H": 0.001, "V": 0.011})
            row = {"x_m": x, "noise_free": noise_free, "A0": {}}
            for label, off in (("with_A1", ()), ("A1_off", ("A1",))):
                flight = simulate_site_flight(sc, SiteWorld(pair_site, off=off),
                                              trajectory_static((x, -args.standoff_m, 0.0), duration_s=5.0))
                loc = SiteLocalizer({"H": radar, "V": radar}, pair_site, sc.true_calibration,
                                    LocalizerConfig(iq_sign=sc.iq_sign))
                e = []
                for h, v, truth in _pairs(flight, 1):
                    loc.fix(h, v, flight.imu)
                    f = loc.last_singles["A0"]
                    if not isinstance(f, NoFix):
                        e.append(np.asarray(f.position_m) - (truth - pair_site.anchor("A0").position_m))
                e = np.array(e)
                row["A0"][label] = {"fixes": len(e), "mean_error_m": [round(float(c), 5) for c in e.mean(axis=0)],
                                    "mean_sigma_m": [round(float(c), 5) for c in e.std(axis=0) / np.sqrt(len(e))]}
                print(f"two anchors 3 m apart, x {x:+.1f} m, {'noise-free' if noise_free else 'thermal noise'}, "
                      f"A1 {'on' if not off else 'off'}: A0 {len(e)} fixes, mean error (cm) "
                      + ", ".join(f"{c * 100:+.2f}" for c in e.mean(axis=0)) + " (± "
                      + ", ".join(f"{c * 100:.2f}" for c in e.std(axis=0) / np.sqrt(len(e))) + ")")
            two.append(row)
    print(json.dumps({"standoff_m": args.standoff_m, "positions": out, "two_anchors": two}))


def _fault_counts(rows, bad_ids):
    """Pairs where a faulty anchor gave a single-anchor fix, split by whether another anchor gave one too: how often
    a faulty one was fused, rejected (named in the SiteFix), or the pair refused (a NoFix: anchors disagree, or the
    pose jumps from the track); each pair counted once (fused wins over rejected), and the pose error there."""
    from mifly.core.fix import NoFix

    out = {}
    for name, pick in (("with_another", lambda r: sum(v is not None for v in r["alone"].values()) >= 2),
                       ("alone", lambda r: sum(v is not None for v in r["alone"].values()) == 1)):
        seen = [r for r in rows if any(r["alone"].get(k) is not None for k in bad_ids) and pick(r)]
        fused = [r for r in seen if set(bad_ids) & set(r["anchors"])]
        rejected = [r for r in seen if r not in fused and set(bad_ids) & set(r["rejected"])]
        refused = [r for r in seen if isinstance(r["fix"], NoFix)]
        e = [r["err"] for r in fused]
        out[name] = {"pairs": len(seen), "fused": len(fused), "rejected": len(rejected), "refused": len(refused),
                     "fused_err_p50_m": round(float(np.median(e)), 3) if e else None}
    # the first time a faulty anchor was named inconsistent with the site, in the localizer's words
    named = next((f"{k}: {why}" for r in rows for k, why in r["rejected"].items()
                  if k in bad_ids and "inconsistent with the site" in why), None)
    return {"faulty": out, "first_named": named}


if __name__ == "__main__":
    main()
