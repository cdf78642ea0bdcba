"""The filter on an IMU noisier than its defaults, configured with that IMU's own (matched) noise: single-shot,
filter and smoother on the simulator's flights at 0.5–2 m/s, including a high-elevation and a far, low-SNR flight
(hw_docs/fusion.md §9.4).

    .venv/bin/python benchmarks/bench_ekf_imu_noise.py [--scales 3 10] [--seconds 6] [--seed 0] [--flights NAME ...]
                                                      [--variant "LABEL; NAME=VALUE; ..."] [--json FILE]
                                                      [--attitude-bias-sigma-deg S --draws N]

The IMU: the simulator's gyro/accelerometer (``mifly.sim.imu.InertialModel``, 400 Hz) with its white-noise densities
and bias random walks multiplied by each of ``--scales``. The filter: ``FilterConfig()`` with its four IMU noise
fields set to exactly those generating values — what a user has after identifying the IMU (an Allan-variance fit of
a still recording) — and printed. ``--variant`` adds another filter configuration run on the same flights
(before/after comparisons in one run); ``matched=False`` in it leaves the filter's IMU noise at its defaults (the
simulator's quiet IMU: the mismatch a user has who does not identify the IMU).

Flights (bench_ekf.py's 3D Lissajous figures, peak speed as given, 6 s, the demo's realistic calibration, both
radars at 50 Hz, V frames 10 ms after the H frames, the flight controller's attitude with its bias):

* nominal: centred 2.5 m in front of the anchor at its height, the anchor's SNR 35 dB at 1 m — at 0.5, 1 and 2 m/s;
* high elevation: 1 m/s centred 2.2 m out and 1.25 m above the anchor (the anchor 30° below the radars' boresight,
  off the beam: post-FFT SNR ≈ 8 dB, Doppler σ ≈ 5 cm/s);
* far, low SNR: 1 m/s centred 4 m out, 29 dB at 1 m (post-FFT SNR ≈ 5 dB, Doppler σ ≈ 9 cm/s).

The flight controller's attitude: the simulator's (``mifly.sim.scenario.ImuModel``), whose constant bias is the same
in every flight (0.3°, −0.25°, 0.35°). The filter carries that bias as a state it can barely observe in front of one
anchor, so across the line of sight and in height one flight's NEES compares that one bias with the filter's prior.
``--attitude-bias-sigma-deg S --draws N`` flies each flight N times instead (seeds ``--seed`` … ``--seed`` + N − 1),
each with its own bias drawn from a normal distribution of σ ``S`` per axis, and adds each flight's NEES pooled over
the draws (the mean of the draws' NEES and its range): the test of a covariance whose prior is right when ``S`` is the
filter's ``attitude_bias_sigma_rad`` (0.5° by default), and of a prior that is wrong when it is not.

Scored per flight, from 0.5 s after the first frame to the last (IMU clock): single-shot over its fixes (3D error,
p50), filter and smoother over the same valid IMU-rate rows (p50, its ratio to the single-shot p50 — goals ≤ 0.7 and
≤ 0.5 — and the mean NEES of the 3-dof position error, goal 2–4, 3 honest); the consistency monitor's verdict share
over the filter's rows and the NEES verdict over the flight (bounds from the effective number of independent
samples); availability = radar frames with a detection (a RadarObservation from either radar) at whose instant the
filter has a valid pose (goal ≥ 99 %), and the same for the consumer that falls back to single-shot fixes where the
monitor finds the covariance overconfident (a fix within one frame period counts); the consumer's p50 over its poses
(``mifly.offline.smoothing.track_rows`` with the fixes as fallback, 100 rows/s).
"""
from __future__ import annotations

import argparse
import ast
import json
import sys
import time
from dataclasses import replace

import numpy as np

from bench_ekf import FRAME_PERIOD_S, chirps_of, lissajous, localizer_for, observations_of, pct, scaled_imu
from mifly.core.ekf import CONSISTENCY_STATES, FilterConfig, ImuRadarFilter, nees_verdict
from mifly.core.ekf.smoother import smooth_track
from mifly.core.fix import PoseFix, RadarObservation
from mifly.offline.smoothing import track_rows
from mifly.sim import Scenario, realistic_calibration, simulate_flight
from mifly.sim.scenario import ImuModel
from mifly.sim.anchor import AnchorModulation
from mifly.sim.imu import simulate_inertial

#: (name, peak speed m/s, centre in the anchor frame m, the anchor's SNR at 1 m dB)
FLIGHTS = [
    ("nominal 0.5", 0.5, (0.0, -2.5, 0.0), 35.0),
    ("nominal 1", 1.0, (0.0, -2.5, 0.0), 35.0),
    ("nominal 2", 2.0, (0.0, -2.5, 0.0), 35.0),
    ("high-elev 1", 1.0, (0.0, -2.2, 1.25), 35.0),
    ("far-lowSNR 1", 1.0, (0.0, -4.0, 0.0), 29.0),
]
GAP_S = 0.010
GOALS = {"filter_ratio": 0.7, "smoother_ratio": 0.5, "nees": (2.0, 4.0), "availability": 0.99}


def make_flight(speed: float, center, snr_db_at_1m: float, seconds: float, seed: int, model,
                attitude_bias_rad=None):
    """bench_ekf.make_flight's flight with its Lissajous figure moved to ``center``; ``attitude_bias_rad`` (3,): the
    flight controller's attitude bias (None: the simulator's default)."""
    cal = realistic_calibration(seed)
    imu = ImuModel() if attitude_bias_rad is None else ImuModel(bias_rad=tuple(float(b) for b in attitude_bias_rad))
    scenario = Scenario(anchor=AnchorModulation(clock_error_ppm=20.0), true_calibration=cal, snr_db_at_1m=snr_db_at_1m,
                        imu=imu,
                        frame_period_s={"H": FRAME_PERIOD_S, "V": FRAME_PERIOD_S},
                        frame_phase_s={"H": 0.002, "V": 0.002 + GAP_S}, clock_drift_ppm={"H": 0.0, "V": 0.0},
                        seed=seed)
    trajectory = replace(lissajous(speed, seconds, seed), center_m=np.asarray(center, dtype=float))
    flight = simulate_flight(scenario, trajectory)
    inertial = simulate_inertial(scenario, trajectory, -0.05, trajectory.duration_s + 0.05, model=model)
    return flight, inertial


def matched_config(model, base: FilterConfig) -> FilterConfig:
    """``base`` with the four IMU noise settings equal to the generating model's."""
    return replace(base, gyro_noise_density=model.gyro_noise_density, accel_noise_density=model.accel_noise_density,
                   gyro_bias_walk=model.gyro_bias_walk, accel_bias_walk=model.accel_bias_walk)


def position_scores(flight, track, m) -> dict:
    off = flight.scenario.imu_clock_offset_s
    p_true, _ = flight.trajectory.pose(track.t_s[m] - off)
    d = track.position_m[m] - p_true
    e = np.linalg.norm(d, axis=1)
    P = track.covariance[m][:, :3, :3]
    nees = np.einsum("ni,nij,nj->n", d, np.linalg.inv(P), d)
    v = nees_verdict(d, P)
    return {"p50_m": pct(e, 50), "p90_m": pct(e, 90), "nees_mean": float(nees.mean()), "nees_verdict": v.state,
            "nees_effective_samples": v.dof / 3.0}


def run_filter(flight, inertial, obs, fixes, config: FilterConfig, warmup_s: float) -> dict:
    cal = flight.scenario.true_calibration
    filt = ImuRadarFilter(cal, config, chirps_of(flight))
    t0 = time.perf_counter()
    track = filt.run(obs, inertial.samples, flight.imu, keep_smoother_data=True)
    sm = smooth_track(track)
    cost = time.perf_counter() - t0
    stamps = [f.timestamp_s for f in flight.frames["H"] + flight.frames["V"]]
    t_from = min(stamps) + cal.imu_time_offset_s + warmup_s
    t_to = max(stamps) + cal.imu_time_offset_s
    span = (track.t_s >= t_from) & (track.t_s <= t_to)
    m = span & track.valid
    ek, sk = position_scores(flight, track, m), position_scores(flight, sm, m)
    share = {name: float(np.mean(track.consistency[span] == i)) for i, name in enumerate(CONSISTENCY_STATES)}
    # availability per detected radar frame: a valid filter pose at its instant; with the single-shot fallback
    t_obs = np.array([filt.observation_time_s(o) for o in obs if isinstance(o, RadarObservation)])
    t_obs = t_obs[(t_obs >= t_from) & (t_obs <= t_to)]
    k = np.minimum(np.searchsorted(track.t_s, t_obs, side="left"), len(track.t_s) - 1)
    t_fix = np.array([f.t_s + cal.imu_time_offset_s for f in fixes])
    near_fix = np.array([t_fix.size > 0 and np.min(np.abs(t_fix - t)) <= FRAME_PERIOD_S for t in t_obs])
    trusted = track.trusted()
    avail = float(np.mean(track.valid[k])) if k.size else float("nan")
    avail_fb = float(np.mean(trusted[k] | (track.valid[k] & near_fix))) if k.size else float("nan")
    rows = track_rows(track, cal.imu_time_offset_s, 100.0, "ekf", fallback=fixes)
    t_rows = np.array([r["t_s"] for r in rows if r["status"] == "fix"])
    in_span = (t_rows + cal.imu_time_offset_s >= t_from) & (t_rows + cal.imu_time_offset_s <= t_to)
    ok = [r for r in rows if r["status"] == "fix"]
    ok = [r for r, keep in zip(ok, in_span) if keep]
    p_rows = np.array([[r["x_m"], r["y_m"], r["z_m"]] for r in ok]).reshape(-1, 3)
    p_true_rows, _ = flight.truth_at(np.array([r["t_s"] for r in ok]))
    e_rows = np.linalg.norm(p_rows - p_true_rows, axis=1)
    radar = [u for u in track.updates if u.source != "attitude"]
    n_acc = sum(u.accepted for u in radar)
    scored = [u for u in radar if u.accepted and u.rows and t_from <= u.t_s <= t_to]
    row_nis = {n: float(np.mean([u.row_nis[u.rows.index(n)] for u in scored if n in u.rows] or [np.nan]))
               for n in ("range", "sin", "doppler")}
    return {"ekf": ek, "smoothed": sk, "verdict_share": share, "availability": avail,
            "availability_with_fallback": avail_fb, "consumer_p50_m": pct(e_rows, 50),
            "consumer_single_share": float(np.mean([r["method"] == "single" for r in ok])) if ok else float("nan"),
            "radar_accepted": n_acc / max(len(radar), 1), "doppler_rows_dropped": filt.doppler_rejected / max(n_acc, 1),
            "initializations": sum(u.initialized for u in track.updates), "row_nis": row_nis,
            "worst_verdict": max((v for v in track.verdicts if v.state != "unknown"),
                                 key=lambda v: v.mean_per_dof, default=None),
            "cost_s": cost}


def parse_variant(text: str, ap) -> tuple[str, dict]:
    label, *items = [x.strip() for x in text.split(";")]
    options = {}
    for item in items:
        if not item:
            continue
        name, _, value = item.partition("=")
        try:
            options[name.strip()] = ast.literal_eval(value.strip())
        except (ValueError, SyntaxError):
            ap.error(f"--variant {text!r}: {item!r}: VALUE must be a Python literal")
    return label, options


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scales", type=float, nargs="+", default=[3.0, 10.0],
                    help="the simulated IMU's noise densities and bias walks × these")
    ap.add_argument("--seconds", type=float, default=6.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--warmup", type=float, default=0.5)
    ap.add_argument("--flights", nargs="+", default=[f[0] for f in FLIGHTS], choices=[f[0] for f in FLIGHTS],
                    metavar="NAME", help="a subset of: " + ", ".join(repr(f[0]) for f in FLIGHTS))
    ap.add_argument("--variant", action="append", default=[], metavar="'LABEL; NAME=VALUE; ...'",
                    help="also run the filter with these FilterConfig fields changed (on top of the matched IMU)")
    ap.add_argument("--attitude-bias-sigma-deg", type=float, default=None, metavar="S",
                    help="draw the flight controller's attitude bias per flight, σ S per axis (module docstring)")
    ap.add_argument("--draws", type=int, default=1, metavar="N",
                    help="with --attitude-bias-sigma-deg: flights per flight name (seeds --seed … --seed + N − 1)")
    ap.add_argument("--json")
    args = ap.parse_args(argv)
    if args.draws < 1 or (args.draws > 1 and args.attitude_bias_sigma_deg is None):
        ap.error("--draws N (N ≥ 1) draws the attitude bias: give --attitude-bias-sigma-deg S with it")
    if args.attitude_bias_sigma_deg is not None and not 0.0 <= args.attitude_bias_sigma_deg <= 10.0:
        ap.error("--attitude-bias-sigma-deg must be within [0, 10]")
    variants = [("matched", {})] + [parse_variant(v, ap) for v in args.variant]
    for label, options in variants:
        if not isinstance(options.get("matched", True), bool):
            ap.error(f"--variant {label}: matched must be True or False")
        try:
            FilterConfig(**{k: v for k, v in options.items() if k != "matched"})
        except (TypeError, ValueError) as exc:
            ap.error(f"--variant {label}: {exc}")
    results = []
    hdr = (f"{'flight':<13} {'IMU':>4} {'config':<10} | {'single':>6} | {'ekf':>5} {'ratio':>5} {'NEES':>5} | "
           f"{'smooth':>6} {'ratio':>5} {'NEES':>5} | {'avail':>5} {'+fb':>5} | {'cons/over/under/unk %':<21} | "
           f"{'NEES verdict':<14} | {'gate':>5} {'dopX':>4} {'init':>4} | {'row y²/S':<14} | {'cons.':>5} {'single':>6}")
    units = (f"{'':<13} {'×':>4} {'':<10} | {'p50 cm':>6} | {'p50':>5} {'':>5} {'(3)':>5} | {'p50':>6} {'':>5} "
             f"{'(3)':>5} | {'%':>5} {'%':>5} | {'':<21} | {'(one run)':<14} | {'acc %':>5} {'%':>4} {'':>4} | "
             f"{'rng/sin/dop':<14} | {'p50':>5} {'%':>6}")
    for scale in args.scales:
        model = scaled_imu(scale)
        print(f"IMU ×{scale:g}: the filter's IMU noise set to the generating values: gyro_noise_density "
              f"{model.gyro_noise_density:.3g} rad/s/√Hz, accel_noise_density {model.accel_noise_density:.3g} "
              f"m/s²/√Hz, gyro_bias_walk {model.gyro_bias_walk:.3g} rad/s²/√Hz, accel_bias_walk "
              f"{model.accel_bias_walk:.3g} m/s³/√Hz", flush=True)
    print(hdr)
    print(units, flush=True)
    for scale in args.scales:
        model = scaled_imu(scale)
        for (name, speed, center, snr), draw in [(f, d) for f in FLIGHTS for d in range(args.draws)]:
            if name not in args.flights:
                continue
            seed = args.seed + draw
            bias = None
            if args.attitude_bias_sigma_deg is not None:
                bias = np.deg2rad(args.attitude_bias_sigma_deg) * np.random.default_rng([seed, 7]).standard_normal(3)
            flight, inertial = make_flight(speed, center, snr, args.seconds, seed, model, bias)
            loc = localizer_for(flight)
            fh, fv = flight.frames["H"], flight.frames["V"]
            outcomes = [loc.fix(fh[k], fv[k], flight.imu) for k in range(min(len(fh), len(fv)))]
            fixes = [f for f in outcomes if isinstance(f, PoseFix)]
            p_true, _ = flight.truth_at(np.array([f.t_s for f in fixes]))
            e_ss = np.linalg.norm(np.array([f.position_m for f in fixes]) - p_true, axis=1)
            ss = {"p50_m": pct(e_ss, 50), "p90_m": pct(e_ss, 90), "availability": len(fixes) / max(len(outcomes), 1)}
            obs = observations_of(flight, loc)
            for label, options in variants:
                fields = {k: v for k, v in options.items() if k != "matched"}
                config = replace(FilterConfig(), **fields)
                if options.get("matched", True):
                    config = matched_config(model, config)
                r = run_filter(flight, inertial, obs, fixes, config, args.warmup)
                ek, sk = r["ekf"], r["smoothed"]
                sh = r["verdict_share"]
                rn = "/".join(f"{r['row_nis'][n]:.2f}" for n in ("range", "sin", "doppler"))
                row = {"flight": name, "imu_scale": scale, "config": label, "options": options, "single_shot": ss,
                       "seed": seed, "attitude_bias_deg": None if bias is None else np.rad2deg(bias).round(4).tolist(),
                       **{k: v for k, v in r.items() if k != "worst_verdict"},
                       "worst_verdict": None if r["worst_verdict"] is None else r["worst_verdict"].reason,
                       "filter_ratio": ek["p50_m"] / ss["p50_m"], "smoother_ratio": sk["p50_m"] / ss["p50_m"]}
                results.append(row)
                shown = name if args.draws == 1 else f"{name} #{draw}"
                print(f"{shown:<13} {scale:4g} {label:<10} | {100 * ss['p50_m']:6.2f} | {100 * ek['p50_m']:5.2f} "
                      f"{row['filter_ratio']:5.2f} {ek['nees_mean']:5.2f} | {100 * sk['p50_m']:6.2f} "
                      f"{row['smoother_ratio']:5.2f} {sk['nees_mean']:5.2f} | {100 * r['availability']:5.1f} "
                      f"{100 * r['availability_with_fallback']:5.1f} | "
                      f"{'/'.join(f'{100 * sh[s]:.0f}' for s in CONSISTENCY_STATES):<21} | {ek['nees_verdict']:<14} | "
                      f"{100 * r['radar_accepted']:5.1f} {100 * r['doppler_rows_dropped']:4.1f} "
                      f"{r['initializations']:4d} | {rn:<14} | {100 * r['consumer_p50_m']:5.2f} "
                      f"{100 * r['consumer_single_share']:6.1f}", flush=True)
    print("single/ekf/smooth p50 in cm; ratio = p50 / single-shot p50 (goals ≤ 0.7 filter, ≤ 0.5 smoother); NEES = "
          "mean of the 3-dof position NEES (goal 2–4); avail = detected radar frames with a valid filter pose (goal "
          "≥ 99 %), +fb with the single-shot fallback; cons/over/under/unk = the monitor's verdict share over the "
          "filter's rows; gate acc = radar observations accepted; dopX = Doppler rows dropped alone; init = "
          "(re-)initializations; row y²/S = each row's mean normalised innovation (1 when its noise model is right); "
          "cons. = the consumer's poses (filter, single-shot where overconfident) and the single-shot share")
    if args.draws > 1:
        print(f"NEES pooled over {args.draws} draws of the attitude bias (σ {args.attitude_bias_sigma_deg:g}° per axis): "
              "mean (range of the draws); goal 2–4")
        for label, _ in variants:
            for scale in args.scales:
                for name in [f[0] for f in FLIGHTS if f[0] in args.flights]:
                    rs = [r for r in results if r["config"] == label and r["imu_scale"] == scale and r["flight"] == name]
                    for what in ("ekf", "smoothed"):
                        v = np.array([r[what]["nees_mean"] for r in rs])
                        print(f"  [{label}] {name:<13} ×{scale:g} {what:<8} NEES {v.mean():5.2f} "
                              f"({v.min():.2f}–{v.max():.2f})"
                              + ("" if GOALS["nees"][0] <= v.mean() <= GOALS["nees"][1] else "  ✘"))
    for label, _ in variants:
        rows = [r for r in results if r["config"] == label]
        if not rows:
            continue
        miss = {"filter ≤ 0.7×": [r for r in rows if not r["filter_ratio"] <= GOALS["filter_ratio"]],
                "smoother ≤ 0.5×": [r for r in rows if not r["smoother_ratio"] <= GOALS["smoother_ratio"]],
                "NEES 2–4": [r for r in rows if not GOALS["nees"][0] <= r["ekf"]["nees_mean"] <= GOALS["nees"][1]],
                "availability ≥ 99 %": [r for r in rows if not r["availability"] >= GOALS["availability"]]}
        print(f"[{label}] goals: " + "; ".join(
            f"{g}: {len(rows) - len(m)}/{len(rows)}" + (" (missed: " + ", ".join(
                f"{r['flight']} ×{r['imu_scale']:g}" for r in m) + ")" if m else "") for g, m in miss.items()))
        worst = [r for r in rows if r["worst_verdict"] and r["worst_verdict"].startswith("overconfident")]
        for r in worst:
            print(f"[{label}] {r['flight']} ×{r['imu_scale']:g}: worst window — {r['worst_verdict']}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"args": vars(args), "rows": results}, fh, indent=1, default=str)
    return 0


if __name__ == "__main__":
    sys.exit(main())
