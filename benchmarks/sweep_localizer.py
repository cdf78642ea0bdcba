"""Scenario sweep of ours ("mifly") in the project simulator: availability and accuracy against the CRB per cell,
false alarms on anchor-free frames, and the motion between the two radars' frames.

Cells: hovering drones (``trajectory_static``) at range 0.5–5 m, anchor 0–40° off boresight in azimuth and
elevation (body frame), roll/pitch up to 20°, one-way NLOS 0–8 dB; for each geometry the link is set so that the
**weaker radar's** per-chirp, per-RX, per-sideband post-FFT SNR (co-pol first-order sideband, from the
simulator's link budget) is 0, 3, 6, 10, 15 or 25 dB. Everything else is the simulator's default world (clutter,
leakage, DC offsets, I/Q imbalance, cross-pol and harmonics, free-running radars). The IMU is ideal and the error
is that of the anchor position in the body frame, so the figures are the radar localizer's alone; the CRB is
the position covariance from the CRB-style range and direction-cosine variances at the link's true SNR,
propagated through the exact geometry (hw_docs/localizer.md §7), its 3D-error percentiles by Monte Carlo.

    .venv/bin/python benchmarks/sweep_localizer.py [--pairs 40] [--seed 1] [--plot hw_docs/localizer-availability.png]
        [--quick] [--no-motion] [--no-false-alarms] [--fidelity]
"""
from __future__ import annotations

import argparse
import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import math  # noqa: E402
import time  # noqa: E402
from collections import Counter  # noqa: E402

import numpy as np  # noqa: E402

from mifly.core import geometry  # noqa: E402
from mifly.core.frames import DEFAULT_MOUNTING, RADAR_NAMES, euler_to_matrix  # noqa: E402
from mifly.core.localizer import Localizer, LocalizerConfig, PoseFix  # noqa: E402
from mifly.sim import Scenario, simulate_flight, trajectory_linear, trajectory_static  # noqa: E402
from mifly.sim.anchor import AnchorModulation  # noqa: E402
from mifly.sim.link import ANCHOR_POLARIZATION, pattern_power_gain, polarization_coupling  # noqa: E402
from mifly.sim.scenario import ImuModel, realistic_fidelity  # noqa: E402

SNR_DB = (0.0, 1.5, 3.0, 6.0, 10.0, 15.0, 25.0)
#: (name, range m, azimuth deg, elevation deg, roll deg, pitch deg, one-way NLOS dB)
GEOMETRIES = [
    ("nominal 2 m", 2.0, 0, 0, 0, 0, 0),
    ("0.5 m", 0.5, 0, 0, 0, 0, 0),
    ("1 m", 1.0, 0, 0, 0, 0, 0),
    ("3.5 m", 3.5, 0, 0, 0, 0, 0),
    ("5 m", 5.0, 0, 0, 0, 0, 0),
    ("az 20°", 2.0, 20, 0, 0, 0, 0),
    ("az 40°", 2.0, 40, 0, 0, 0, 0),
    ("el 20°", 2.0, 0, 20, 0, 0, 0),
    ("el 40°", 2.0, 0, 40, 0, 0, 0),
    ("az 30° el 30°", 2.0, 30, 30, 0, 0, 0),
    ("roll 20°", 2.0, 10, 10, 20, 0, 0),
    ("pitch 20°", 2.0, 10, 10, 0, 20, 0),
    ("roll 15° pitch 15°, 3.5 m", 3.5, 15, -10, 15, 15, 0),
    ("NLOS 4 dB", 2.0, 10, 0, 0, 0, 4),
    ("NLOS 8 dB, 3 m", 3.0, 0, 10, 0, 0, 8),
]
QUICK = {"nominal 2 m", "0.5 m", "5 m", "az 40°", "el 40°", "roll 20°", "NLOS 8 dB, 3 m"}
IDEAL_IMU = ImuModel(noise_rad=0.0, bias_rad=(0.0, 0.0, 0.0))


def pose_for(range_m, az_deg, el_deg, roll_deg, pitch_deg):
    """Drone position (anchor frame) and rpy that put the anchor at (az, el) in the body frame."""
    az, el = math.radians(az_deg), math.radians(el_deg)
    u = np.array([math.sin(az) * math.cos(el), math.cos(az) * math.cos(el), math.sin(el)])
    rpy = np.array([math.radians(roll_deg), math.radians(pitch_deg), 0.0])
    R = euler_to_matrix(*rpy)
    return -R @ (range_m * u), rpy, range_m * u


def link_eta_db(sc: Scenario, p_drone, R_df_a, radar: str) -> float:
    """Co-pol first-order sideband SNR per chirp and RX (dB) from the simulator's own link-budget functions."""
    cal = sc.true_calibration.radars[radar]
    R_a_r = R_df_a @ cal.R_body_from_radar
    o = p_drone + R_df_a @ cal.lever_arm_m
    r = np.linalg.norm(o)
    u = -o / r
    g = pattern_power_gain(u @ R_a_r[:, 1], sc.radar_beamwidth_deg) * pattern_power_gain(u[1], sc.anchor_beamwidth_deg)
    pol = polarization_coupling(u, R_a_r[:, 0], ANCHOR_POLARIZATION[radar], sc.cross_pol_isolation_db)
    return float(sc.snr_db_at_1m + 20 * np.log10(g * pol) - 40 * np.log10(r) - 2 * sc.occlusion_db)


def crb_percentiles(p_df, eta_lin: dict, cfg, rng, n=20000):
    """3D-error p50/p90 of the CRB-style covariance at the true geometry and SNR (body frame), m."""
    R_mount = np.stack([DEFAULT_MOUNTING[n_][0] for n_ in RADAR_NAMES])
    N, M = cfg.samples_per_chirp, cfg.chirps_per_frame
    Q = 2 * M
    crb_bins2 = 6.0 * N * N / (4.0 * np.pi ** 2 * (N * N - 1.0))
    r = np.full((1, 2), np.linalg.norm(p_df))
    s = np.array([[R_mount[i][:, 0] @ p_df / r[0, 0] for i in range(2)]])
    sin_per_rad = cfg.wavelength_m / (2.0 * np.pi * cfg.rx_spacing_m)
    vr = np.array([[cfg.range_resolution_m ** 2 / 4.0 * 2.0 * crb_bins2 / (eta_lin[k] * Q) for k in RADAR_NAMES]])
    vs = np.array([[sin_per_rad ** 2 / (M * 2.0 * eta_lin[k]) for k in RADAR_NAMES]])
    _, cov, _, _ = geometry.solve_anchor_position(r, s, vr, vs, R_mount, np.zeros((2, 3)))
    e = rng.multivariate_normal(np.zeros(3), cov[0], size=n)
    d = np.linalg.norm(e, axis=1)
    return float(np.percentile(d, 50)), float(np.percentile(d, 90))


def localizer_for(sc: Scenario, **cfg) -> Localizer:
    cfgs = sc.radar_configs or {"H": sc.radar, "V": sc.radar}
    return Localizer(cfgs, {"H": sc.anchor.f_h_hz, "V": sc.anchor.f_v_hz}, sc.true_calibration,
                     LocalizerConfig(iq_sign=sc.iq_sign, **cfg))


def run_cell(geom, snr_db, pairs, seed, rng, fidelity=False):
    name, rng_m, az, el, roll, pitch, nlos = geom
    p, rpy, p_df = pose_for(rng_m, az, el, roll, pitch)
    R = euler_to_matrix(*rpy)
    base = Scenario(imu=IDEAL_IMU, occlusion_db=float(nlos), seed=seed)
    if fidelity:  # IF chain, the other radar's chirps, a floor 1.2 m below the anchor or the drone, whichever
        base = realistic_fidelity(base, floor_m=min(0.0, float(p[2])) - 1.2)  # is lower (simulator.md §14)
    eta0 = {k: link_eta_db(base, p, R, k) for k in RADAR_NAMES}
    shift = snr_db - min(eta0.values())
    sc = base.with_(snr_db_at_1m=float(np.clip(base.snr_db_at_1m + shift, -30.0, 120.0)))
    eta = {k: link_eta_db(sc, p, R, k) for k in RADAR_NAMES}
    flight = simulate_flight(sc, trajectory_static(p, rpy, duration_s=pairs * sc.frame_period_s["H"] + 0.03))
    out = localizer_for(sc).run(flight.frames["H"], flight.frames["V"], flight.imu)
    # an H frame at the end of the flight without a V frame is not a pair: availability is over real pairs
    out = [o for o in out if isinstance(o, PoseFix) or o.reasons != {"V": "no V frame close in time"}]
    fixes = [o for o in out if isinstance(o, PoseFix)]
    reasons = Counter(o.key for o in out if not isinstance(o, PoseFix))
    err = np.array([np.linalg.norm(o.anchor_in_body_m - p_df) for o in fixes])
    c50, c90 = crb_percentiles(p_df, {k: 10 ** (v / 10) for k, v in eta.items()}, sc.radar, rng)
    return dict(name=name, snr=snr_db, eta=eta, n=len(out), fixes=len(fixes),
                p50=float(np.percentile(err, 50)) if len(err) else math.nan,
                p90=float(np.percentile(err, 90)) if len(err) else math.nan, crb50=c50, crb90=c90,
                reasons=reasons)


def false_alarms(frames_per_radar: int, seed: int) -> list:
    """Observations that pass detection on frames without the anchor's own channel (the other one on, or both
    off), at the default Pfa and at 1e-2."""
    rows = []
    p, rpy, _ = pose_for(2.0, 10, 5, 0, 0)
    for label, anchor in (("anchor absent", AnchorModulation(enabled_h=False, enabled_v=False)),
                          ("own channel off, other on", None)):
        for pfa in (1e-4, 1e-2):
            count = {k: 0 for k in RADAR_NAMES}
            total = 0
            for radar in RADAR_NAMES:
                an = anchor or AnchorModulation(enabled_h=(radar != "H"), enabled_v=(radar != "V"))
                sc = Scenario(imu=IDEAL_IMU, anchor=an, snr_db_at_1m=40.0, seed=seed + 7)
                fl = simulate_flight(sc, trajectory_static(p, rpy, duration_s=frames_per_radar * 0.021 + 0.03))
                loc = localizer_for(sc, false_alarm_probability=pfa)
                frames = fl.frames[radar][:frames_per_radar]
                obs = loc._observer.observe_batch(radar, frames)
                count[radar] = sum(1 for o in obs if not hasattr(o, "reason")
                                   or "anchor not detected" not in o.reason)
                total += len(frames)
            rows.append(dict(label=label, pfa=pfa, frames=total, alarms=sum(count.values()), per_radar=count))
    return rows


def motion(seed: int) -> list:
    """Lateral flights at 2 m: error with full motion compensation, Doppler only, and none, vs pair gap."""
    rows = []
    for speed in (0.5, 1.0, 2.0):
        for gap_ms in (0.0, 10.0, 25.0):
            sc = Scenario(imu=IDEAL_IMU, snr_db_at_1m=35.0, seed=seed + 11,
                          frame_period_s={"H": 0.02, "V": 0.02}, clock_drift_ppm={"H": 0.0, "V": 0.0},
                          frame_phase_s={"H": 0.001, "V": 0.001 + gap_ms / 1000.0})
            tr = trajectory_linear(np.array([-0.6, -2.0, 0.1]), np.array([speed, 0.0, 0.0]),
                                   duration_s=max(0.6, min(1.2, 1.2 / speed)))
            fl = simulate_flight(sc, tr)
            row = dict(speed=speed, gap_ms=gap_ms)
            for label, cfg in (("full", {}), ("doppler only", {"velocity_window_s": 0.0}),
                               ("none", {"motion_compensation": False})):
                loc = localizer_for(sc, **cfg)
                out = [o for o in loc.run(fl.frames["H"], fl.frames["V"], fl.imu) if isinstance(o, PoseFix)]
                out = out[6:]  # the velocity fit needs a few earlier fixes
                truth, _ = fl.truth_at(np.array([o.t_s for o in out]))
                e = np.linalg.norm(np.array([o.position_m for o in out]) - truth, axis=1)
                row[label] = (float(np.median(e)), float(np.percentile(e, 90)))
            loc = localizer_for(sc)
            one = [loc.fix(h, v, fl.imu) for h, v in zip(fl.frames["H"], fl.frames["V"])]
            one = [o for o in one if isinstance(o, PoseFix)][6:]
            truth, _ = fl.truth_at(np.array([o.t_s for o in one]))
            e = np.linalg.norm(np.array([o.position_m for o in one]) - truth, axis=1)
            row["full, one at a time"] = (float(np.median(e)), float(np.percentile(e, 90)))
            rows.append(row)
    return rows


def plot(rows, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(dict.fromkeys(r["name"] for r in rows))
    fig, ax = plt.subplots(figsize=(8, 4.8))
    for name in names:
        rr = [r for r in rows if r["name"] == name]
        ax.plot([r["snr"] for r in rr], [100.0 * r["fixes"] / r["n"] for r in rr], marker="o", label=name)
    ax.axvline(3.0, color="k", ls=":", lw=1)
    ax.axhline(95.0, color="k", ls=":", lw=1)
    ax.set_xlabel("weaker radar's SNR per chirp, RX and sideband (dB)")
    ax.set_ylabel("frame pairs with a fix (%)")
    ax.set_title("Localizer availability in the simulator sweep (benchmarks/sweep_localizer.py)")
    ax.legend(fontsize=7, ncol=2)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=40, help="frame pairs per cell")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--plot", default=None, help="write the availability plot (PNG) here")
    ap.add_argument("--quick", action="store_true", help="a subset of the geometries")
    ap.add_argument("--fa-frames", type=int, default=1500, help="anchor-free frames per radar and setting")
    ap.add_argument("--no-motion", action="store_true")
    ap.add_argument("--no-false-alarms", action="store_true")
    ap.add_argument("--fidelity", action="store_true",
                    help="cells with the IF chain, the other radar's chirps and floor multipath (simulator.md §14); "
                         "the SNR column stays the link budget before the IF filter")
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)
    t0 = time.perf_counter()
    rows = []
    geoms = [g for g in GEOMETRIES if not args.quick or g[0] in QUICK]
    for gi, g in enumerate(geoms):
        for snr in SNR_DB:
            rows.append(run_cell(g, snr, args.pairs, args.seed * 1000 + gi * 10 + int(snr), rng, args.fidelity))
    print(f"| cell | SNR dB (H / V) | fixes | availability | p50 / CRB p50 (cm) | p90 / CRB p90 (cm) | "
          f"ratio p50 / p90 | goal | main NoFix reasons |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        avail = r["fixes"] / r["n"]
        ratio50, ratio90 = r["p50"] / r["crb50"], r["p90"] / r["crb90"]
        in_goal = min(r["eta"].values()) >= 3.0 - 1e-9
        ok = (avail >= 0.95 and ratio50 <= 1.3 and ratio90 <= 1.3) if in_goal else None
        reasons = ", ".join(f"{k} ×{v}" for k, v in r["reasons"].most_common(2))
        print(f"| {r['name']} | {r['eta']['H']:.1f} / {r['eta']['V']:.1f} | {r['fixes']}/{r['n']} | "
              f"{100 * avail:.0f} % | {100 * r['p50']:.2f} / {100 * r['crb50']:.2f} | "
              f"{100 * r['p90']:.2f} / {100 * r['crb90']:.2f} | {ratio50:.2f} / {ratio90:.2f} | "
              f"{'—' if ok is None else ('met' if ok else '**not met**')} | {reasons} |")
    print(f"\nsweep: {len(rows)} cells, {time.perf_counter() - t0:.0f} s")
    if args.plot:
        plot(rows, args.plot)
        print(f"plot: {args.plot}")
    if not args.no_false_alarms:
        t1 = time.perf_counter()
        print("\n| anchor-free frames | stated Pfa | frames | passed detection (H, V) | measured rate |")
        print("|---|---|---|---|---|")
        for r in false_alarms(args.fa_frames, args.seed):
            print(f"| {r['label']} | {r['pfa']:.0e} | {r['frames']} | {r['alarms']} ({r['per_radar']['H']}, "
                  f"{r['per_radar']['V']}) | {r['alarms'] / r['frames']:.1e} |")
        print(f"false alarms: {time.perf_counter() - t1:.0f} s")
    if not args.no_motion:
        t1 = time.perf_counter()
        print("\n| speed m/s | pair gap ms | full p50 / p90 (cm) | Doppler only | none | full, one at a time |")
        print("|---|---|---|---|---|---|")
        for r in motion(args.seed):
            cells = " | ".join(f"{100 * r[k][0]:.2f} / {100 * r[k][1]:.2f}"
                               for k in ("full", "doppler only", "none", "full, one at a time"))
            print(f"| {r['speed']:.1f} | {r['gap_ms']:.0f} | {cells} |")
        print(f"motion: {time.perf_counter() - t1:.0f} s")


if __name__ == "__main__":
    main()
