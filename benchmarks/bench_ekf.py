"""Single-shot localizer (method "mifly") against the IMU/radar Kalman filter (method "ekf") on fast flights with
a controlled time gap between the two radars' frames, and the filter's recovery after the radars go silent.

    .venv/bin/python benchmarks/bench_ekf.py [--seconds 6] [--speeds 0.5 1 2] [--gaps-ms 0 10 25] [--seed 0]
                                             [--perfect-attitude] [--filter-option NAME=VALUE ...]
                                             [--fixed-doppler-sigma] [--snr-db-at-1m 35]
                                             [--imu-noise-scale 1] [--imu-noise FILE.yaml] [--json FILE]

Each flight is a 3D Lissajous figure in front of the anchor scaled to the given peak speed, with the tilt a
multirotor needs for its acceleration (roll = a_x/g, pitch = −a_y/g) and a slow yaw wobble; the drone and anchor
carry the demo's realistic calibration (mounting errors, lever arms, range biases, IMU time offset) and both
localizers are handed it. Both radars run at 50 Hz on one clock with the V radar's frames ``gap`` later than the H
radar's; the single-shot method gets exactly those pairs (``Localizer.fix(H_k, V_k)``), the filter gets every
frame's observation (``Localizer.observe``) at its own time, the simulated gyro/accelerometer (400 Hz) and the
flight controller's attitude log (its heading reference). The filter is given both radars' chirps, so every
observation's Doppler row carries its own variance from its SNR (``mifly.core.ekf.doppler``);
``--fixed-doppler-sigma`` gives every Doppler row the fixed ``radial_velocity_sigma_m_s`` instead (as before).

Errors: 3D position error against the truth at each output's time, and the rotation error (geodesic angle of
``R_trueᵀ R``). Single-shot: over its fixes, availability = fixes / pairs. Filter: over its IMU-rate outputs from
``--warmup`` s after the first frame on, availability = valid outputs / IMU samples in that span; NEES = mean of
``eᵀ P⁻¹ e`` over those outputs (e the position error, P its covariance: 3 when the covariance is right).

Gap recovery (flight at 1 m/s, 10 ms gap): all radar frames dropped for 1 s (and for 3 s, longer than the filter's
``max_coast_s``, which re-initializes): error and σ at the end of the gap, time from the gap's end until the 3D
error stays below 1.5× the filter's p90 over the second before the gap, and until its position σ is back within
1.5× its median over that second.
"""
from __future__ import annotations

import argparse
import ast
import json
import sys
import time

from dataclasses import replace

import numpy as np
from scipy.spatial.transform import Rotation

from mifly.core.ekf import FilterConfig, ImuRadarFilter, imu_noise_config, radar_measurement, with_doppler_variance
from mifly.core.fix import PoseFix, RadarObservation
from mifly.core.frames import matrix_to_euler
from mifly.core.imu import ImuLog
from mifly.core.localizer import Localizer, LocalizerConfig
from mifly.sim import Scenario, Trajectory, realistic_calibration, simulate_flight
from mifly.sim.anchor import AnchorModulation
from mifly.sim.imu import InertialModel, simulate_inertial

G = 9.81
FRAME_PERIOD_S = 0.020


def lissajous(speed_m_s: float, duration_s: float, seed: int) -> Trajectory:
    """A 3D Lissajous flight ~2.5 m in front of the anchor whose peak speed is ``speed_m_s``."""
    rng = np.random.default_rng([seed, 0xB0])
    amp = np.array([[0.9, 0.0, 0.0], [0.0, 0.35, 0.0], [0.0, 0.0, 0.15]])
    ratio = np.array([1.0, 1.37, 0.71])
    phase = np.tile(rng.uniform(0, 2 * np.pi, 3)[:, None], (1, 3))
    t = np.linspace(0.0, 60.0, 60001)
    a = np.diag(amp)
    base = 2 * np.pi * (ratio * a)[:, None] * np.cos(2 * np.pi * ratio[:, None] * t + phase[:, :1])  # (3, T)
    scale = speed_m_s / np.linalg.norm(base, axis=0).max()  # speeds scale with the frequencies
    freq = ratio * scale
    w2 = (2 * np.pi * freq) ** 2
    tilt = np.zeros((3, 3))
    tilt[:, 0] = -w2 * amp[:, 0] / G  # roll = a_x / g
    tilt[:, 1] = w2 * amp[:, 1] / G  # pitch = −a_y / g
    yaw = np.array([[0.0, 0.0, np.deg2rad(5.0)]])
    return Trajectory(duration_s=duration_s, center_m=np.array([0.0, -2.5, 0.0]), pos_amp_m=amp, pos_freq_hz=freq,
                      pos_phase_rad=phase, rpy_center_rad=np.array([0.0, 0.0, np.deg2rad(2.0)]),
                      rpy_amp_rad=np.concatenate([tilt, yaw]), rpy_freq_hz=np.concatenate([freq, [0.1]]),
                      rpy_phase_rad=np.concatenate([phase, rng.uniform(0, 2 * np.pi, (1, 3))]),
                      name=f"lissajous-{speed_m_s:g}mps")


def perfect_attitude(flight):
    """The flight with its attitude log replaced by the true attitude (same clock, same samples)."""
    off = flight.scenario.imu_clock_offset_s
    _, R = flight.trajectory.pose(flight.imu.t_s - off)
    log = ImuLog(t_s=flight.imu.t_s, rpy_rad=np.stack(matrix_to_euler(R), axis=-1))
    return replace(flight, imu=log)


def make_flight(speed: float, gap_s: float, seconds: float, seed: int, snr_db_at_1m: float = 35.0,
                inertial_model=None):
    cal = realistic_calibration(seed)
    scenario = Scenario(anchor=AnchorModulation(clock_error_ppm=20.0), true_calibration=cal, snr_db_at_1m=snr_db_at_1m,
                        frame_period_s={"H": FRAME_PERIOD_S, "V": FRAME_PERIOD_S},
                        frame_phase_s={"H": 0.002, "V": 0.002 + gap_s}, clock_drift_ppm={"H": 0.0, "V": 0.0},
                        seed=seed)
    trajectory = lissajous(speed, seconds, seed)
    flight = simulate_flight(scenario, trajectory)
    inertial = simulate_inertial(scenario, trajectory, -0.05, trajectory.duration_s + 0.05,
                                 **({} if inertial_model is None else {"model": inertial_model}))
    return flight, inertial


def scaled_imu(scale: float) -> InertialModel:
    """The simulator's default IMU with its white noise and bias random walks multiplied by ``scale``."""
    m = InertialModel()
    return replace(m, gyro_noise_density=m.gyro_noise_density * scale, accel_noise_density=m.accel_noise_density * scale,
                   gyro_bias_walk=m.gyro_bias_walk * scale, accel_bias_walk=m.accel_bias_walk * scale)


def localizer_for(flight) -> Localizer:
    sc = flight.scenario
    return Localizer({"H": sc.config_for("H"), "V": sc.config_for("V")}, {"H": sc.anchor.f_h_hz, "V": sc.anchor.f_v_hz},
                     sc.true_calibration, LocalizerConfig(method="mifly", iq_sign=sc.iq_sign))


def rotation_error_deg(R_est: np.ndarray, R_true: np.ndarray) -> np.ndarray:
    return np.degrees(np.linalg.norm(Rotation.from_matrix(np.einsum("nji,njk->nik", R_true, R_est)).as_rotvec(),
                                     axis=1))


def pct(x: np.ndarray, q: float) -> float:
    return float(np.percentile(x, q)) if len(x) else float("nan")


def single_shot(flight, loc: Localizer) -> dict:
    fh, fv = flight.frames["H"], flight.frames["V"]
    n = min(len(fh), len(fv))
    fixes = [loc.fix(fh[k], fv[k], flight.imu) for k in range(n)]
    ok = [f for f in fixes if isinstance(f, PoseFix)]
    if not ok:
        return {"availability": 0.0}
    p_true, R_true = flight.truth_at(np.array([f.t_s for f in ok]))
    e = np.linalg.norm(np.array([f.position_m for f in ok]) - p_true, axis=1)
    rot = rotation_error_deg(np.array([f.R_df_a for f in ok]), R_true)
    return {"availability": len(ok) / n, "p50_m": pct(e, 50), "p90_m": pct(e, 90), "rot_p50_deg": pct(rot, 50),
            "rot_p90_deg": pct(rot, 90), "outputs": len(ok)}


def track_errors(flight, track, t_from: float, t_to: float):
    """3D and rotation errors of the filter's valid outputs in IMU-clock span [t_from, t_to]."""
    off = flight.scenario.imu_clock_offset_s
    span = (track.t_s >= t_from) & (track.t_s <= t_to)
    m = span & track.valid
    p_true, R_true = flight.trajectory.pose(track.t_s[m] - off)
    e = np.linalg.norm(track.position_m[m] - p_true, axis=1)
    rot = rotation_error_deg(track.R_df_a[m], R_true)
    return span, m, e, rot


def chirps_of(flight, doppler_variance: bool = True):
    """The radars' chirps for the filter's per-observation Doppler variance (None: the fixed σ)."""
    sc = flight.scenario
    return {n: sc.config_for(n) for n in ("H", "V")} if doppler_variance else None


def filter_run(flight, inertial, observations, warmup_s: float, config: FilterConfig,
               doppler_variance: bool = True) -> dict:
    cal = flight.scenario.true_calibration
    filt = ImuRadarFilter(cal, config, chirps_of(flight, doppler_variance))
    t0 = time.perf_counter()
    track = filt.run(observations, inertial.samples, flight.imu)
    cost = time.perf_counter() - t0
    stamps = [f.timestamp_s for f in flight.frames["H"] + flight.frames["V"]]
    t_first = min(stamps) + cal.imu_time_offset_s
    t_last = max(stamps) + cal.imu_time_offset_s
    span, m, e, rot = track_errors(flight, track, t_first + warmup_s, t_last)
    off = flight.scenario.imu_clock_offset_s
    d = track.position_m[m] - flight.trajectory.pose(track.t_s[m] - off)[0]
    nees = np.einsum("ni,nij,nj->n", d, np.linalg.inv(track.covariance[m][:, :3, :3]), d)
    radar = [u for u in track.updates if u.source != "attitude"]
    n_radar = sum(1 for u in radar if u.accepted)
    return {"doppler_rejected": filt.doppler_rejected / max(n_radar, 1),"availability": float(m.sum() / max(span.sum(), 1)), "p50_m": pct(e, 50), "p90_m": pct(e, 90),
            "rot_p50_deg": pct(rot, 50), "rot_p90_deg": pct(rot, 90), "outputs": int(m.sum()),
            "position_nees_mean": float(nees.mean()) if len(nees) else float("nan"),
            "radar_accepted": float(np.mean([u.accepted for u in radar])) if radar else 0.0,
            "imu_samples_per_s": len(inertial.samples) / cost}


def observation_check(flight, observations) -> dict:
    """The localizer's observations against the truth at their acquisition mid-points: errors of range and
    direction cosine divided by their stated σ (mean, std), and the Doppler radial-velocity error (std, m/s)."""
    cal = flight.scenario.true_calibration
    rows = []
    for o in observations:
        if not isinstance(o, RadarObservation):
            continue
        o = with_doppler_variance(o, flight.scenario.config_for(o.radar))
        t = np.array([o.t_s - flight.scenario.frame_latency_s])
        p, R = flight.trajectory.pose(t)
        w = flight.trajectory.angular_velocity_body(t)
        rc = cal.radars[o.radar]
        h, _ = radar_measurement(p[0], flight.trajectory.velocity(t)[0], R[0], w[0], rc.R_body_from_radar[:, 0],
                                 rc.lever_arm_m)
        rows.append(((o.range_m - h[0]) / np.sqrt(o.var_range_m2), (o.sin_angle - h[1]) / np.sqrt(o.var_sin),
                     o.radial_velocity_m_s - h[2], np.sqrt(o.var_radial_velocity_m2_s2)))
    a = np.array(rows)
    dz = a[:, 2] / a[:, 3]
    return {"range_z_mean": float(a[:, 0].mean()), "range_z_std": float(a[:, 0].std()),
            "sin_z_mean": float(a[:, 1].mean()), "sin_z_std": float(a[:, 1].std()),
            "radial_velocity_err_std_m_s": float(np.nanstd(a[:, 2])),
            "radial_velocity_sigma_median_m_s": float(np.nanmedian(a[:, 3])),
            "radial_velocity_z_std": float(np.nanstd(dz)),
            "radial_velocity_z_abs_p99": float(np.nanpercentile(np.abs(dz), 99))}


def observations_of(flight, loc: Localizer) -> list:
    return [loc.observe(name, f) for name in ("H", "V") for f in flight.frames[name]]


def gap_recovery(flight, inertial, observations, gap_start_s: float, gap_s: float, config: FilterConfig,
                 doppler_variance: bool = True) -> dict:
    """Drop every observation stamped within [gap_start_s, gap_start_s + gap_s) (host clock)."""
    cal = flight.scenario.true_calibration
    kept = [o for o in observations if not gap_start_s <= o.t_s < gap_start_s + gap_s]
    filt = ImuRadarFilter(cal, config, chirps_of(flight, doppler_variance))
    track = filt.run(kept, inertial.samples, flight.imu)
    off_cal = cal.imu_time_offset_s
    g0, g1 = gap_start_s + off_cal, gap_start_s + gap_s + off_cal
    _, _, e_before, _ = track_errors(flight, track, g0 - 1.0, g0)
    threshold = max(1.5 * pct(e_before, 90), 0.005)
    off = flight.scenario.imu_clock_offset_s
    after = (track.t_s >= g1) & (track.t_s <= g1 + 2.0)
    p_true, _ = flight.trajectory.pose(track.t_s[after] - off)
    e_after = np.where(track.valid[after], np.linalg.norm(track.position_m[after] - p_true, axis=1), np.inf)
    soon = track.t_s[after] <= g1 + 0.5
    peak_after = float(e_after[soon & np.isfinite(e_after)].max())
    bad = np.nonzero(~(e_after < threshold))[0]
    t_after = track.t_s[after]
    if bad.size == 0:
        reconverge = 0.0
    elif bad[-1] == len(e_after) - 1:
        reconverge = float("inf")
    else:
        reconverge = float(t_after[bad[-1] + 1] - g1)
    in_gap = (track.t_s >= g0) & (track.t_s < g1) & track.valid
    p_gap, _ = flight.trajectory.pose(track.t_s[in_gap] - off)
    peak = float(np.linalg.norm(track.position_m[in_gap] - p_gap, axis=1).max()) if in_gap.any() else float("nan")
    k_end = int(np.searchsorted(track.t_s, g1) - 1)
    p_end, _ = flight.trajectory.pose(np.array([track.t_s[k_end] - off]))
    err_end = float(np.linalg.norm(track.position_m[k_end] - p_end[0]))  # coasting state, valid or not
    sigma_end = float(track.position_sigma_m()[k_end])
    reinit = sum(u.initialized for u in track.updates)
    sig = track.position_sigma_m()
    before = track.valid & (track.t_s >= g0 - 1.0) & (track.t_s < g0)
    sig_band = 1.5 * float(np.median(sig[before]))
    late = np.nonzero((track.t_s >= g1) & ~(sig <= sig_band))[0]
    sig_reconverge = float(track.t_s[late[-1] + 1] - g1) if late.size and late[-1] + 1 < len(sig) else 0.0
    return {"gap_s": gap_s, "error_at_gap_end_m": err_end, "peak_valid_error_in_gap_m": peak,
            "peak_error_after_gap_m": peak_after, "sigma_at_gap_end_m": sigma_end,
            "valid_at_gap_end": bool(track.valid[k_end]), "threshold_m": threshold,
            "reconverge_s": reconverge, "sigma_band_m": sig_band, "sigma_reconverge_s": sig_reconverge,
            "initializations": int(reinit)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seconds", type=float, default=6.0)
    ap.add_argument("--speeds", type=float, nargs="+", default=[0.5, 1.0, 2.0])
    ap.add_argument("--gaps-ms", type=float, nargs="+", default=[0.0, 10.0, 25.0])
    ap.add_argument("--warmup", type=float, default=0.5, help="filter outputs this long after the first frame "
                                                              "are not scored, s")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--perfect-attitude", action="store_true",
                    help="give both methods the true attitude instead of the flight controller's (isolates the "
                         "radar and motion errors from the attitude source's bias)")
    ap.add_argument("--filter-option", action="append", default=[], metavar="NAME=VALUE",
                    help="a FilterConfig field for the filter, VALUE a Python literal (repeatable), e.g. "
                         "attitude_axes='yaw' or use_radial_velocity=False")
    ap.add_argument("--snr-db-at-1m", type=float, default=35.0, help="the anchor's SNR at 1 m (default 35 dB)")
    ap.add_argument("--imu-noise-scale", type=float, default=1.0,
                    help="multiply the simulated IMU's white noise and bias walks by this (the filter keeps its "
                         "own settings: a user's IMU that is not the one configured)")
    ap.add_argument("--imu-noise", metavar="FILE.yaml",
                    help="the filter's IMU noise settings from this file (an imu: block, hw_docs/fusion.md §3.1)")
    ap.add_argument("--fixed-doppler-sigma", action="store_true",
                    help="the Doppler row at the fixed radial_velocity_sigma_m_s (the filter before the "
                         "per-observation Doppler variance) instead of each observation's own")
    ap.add_argument("--json", help="write the results here")
    args = ap.parse_args(argv)
    rows = []
    options = {}
    for item in args.filter_option:
        name, _, value = item.partition("=")
        try:
            options[name.strip()] = ast.literal_eval(value.strip())
        except (ValueError, SyntaxError):
            ap.error(f"--filter-option {item!r}: VALUE must be a Python literal")
    if args.perfect_attitude:  # a perfect attitude source is trusted as such
        options.setdefault("attitude_sigma_rad", (1e-4,) * 3)
        options.setdefault("attitude_bias_sigma_rad", (1e-4,) * 3)
    try:
        config = FilterConfig(**options)
    except (TypeError, ValueError) as exc:
        ap.error(f"--filter-option: {exc}")
    if args.imu_noise:
        import yaml

        try:
            with open(args.imu_noise, encoding="utf-8") as fh:
                config = imu_noise_config(yaml.safe_load(fh), config, args.imu_noise)
        except (OSError, yaml.YAMLError, ValueError) as exc:
            ap.error(f"--imu-noise: {exc}")
    print(f"{'speed':>6} {'gap':>5} | {'single-shot: avail  p50   p90  rot50':<38} | "
          f"{'ekf: avail  p50   p90  rot50  acc  NEES':<42}")
    print(f"{'m/s':>6} {'ms':>5} | {'':>14}%    cm    cm   deg   | {'':>8}%    cm    cm   deg    %   (3)")
    recovery_input = None
    for speed in args.speeds:
        for gap_ms in args.gaps_ms:
            flight, inertial = make_flight(speed, gap_ms * 1e-3, args.seconds, args.seed, args.snr_db_at_1m,
                                           scaled_imu(args.imu_noise_scale))
            if args.perfect_attitude:
                flight = perfect_attitude(flight)
            loc = localizer_for(flight)
            ss = single_shot(flight, loc)
            obs = observations_of(flight, loc)
            ek = filter_run(flight, inertial, obs, args.warmup, config, not args.fixed_doppler_sigma)
            rows.append({"speed_m_s": speed, "gap_ms": gap_ms, "single_shot": ss, "ekf": ek,
                         "observations": observation_check(flight, obs)})
            print(f"{speed:6.2f} {gap_ms:5.0f} | {100 * ss['availability']:18.1f} {100 * ss.get('p50_m', np.nan):5.2f} "
                  f"{100 * ss.get('p90_m', np.nan):5.2f} {ss.get('rot_p50_deg', np.nan):5.2f}   | "
                  f"{100 * ek['availability']:9.1f} {100 * ek['p50_m']:5.2f} {100 * ek['p90_m']:5.2f} "
                  f"{ek['rot_p50_deg']:5.2f} {100 * ek['radar_accepted']:5.1f} {ek['position_nees_mean']:5.2f}",
                  flush=True)
            if speed == 1.0 and gap_ms == 10.0:
                recovery_input = (flight, inertial, obs)
    recovery = []
    if recovery_input is None:
        flight, inertial = make_flight(1.0, 0.010, args.seconds, args.seed, args.snr_db_at_1m,
                                       scaled_imu(args.imu_noise_scale))
        if args.perfect_attitude:
            flight = perfect_attitude(flight)
        loc = localizer_for(flight)
        recovery_input = (flight, inertial, observations_of(flight, loc))
    start = min(2.0, 0.3 * args.seconds)
    for gap in (1.0, 3.0):
        if start + gap + 1.0 > args.seconds:
            continue
        r = gap_recovery(*recovery_input, start, gap, config, not args.fixed_doppler_sigma)
        recovery.append(r)
        print(f"gap {gap:.0f} s at 1 m/s: error at gap end {100 * r['error_at_gap_end_m']:.1f} cm, peak valid "
              f"{100 * r['peak_valid_error_in_gap_m']:.1f} cm, peak in the 0.5 s after "
              f"{100 * r['peak_error_after_gap_m']:.1f} cm "
              f"(σ {100 * r['sigma_at_gap_end_m']:.1f} cm, output {'valid' if r['valid_at_gap_end'] else 'invalid'}),"
              f" error below {100 * r['threshold_m']:.1f} cm for good {r['reconverge_s']:.2f} s after the gap, "
              f"σ back below {100 * r['sigma_band_m']:.1f} cm after {r['sigma_reconverge_s']:.2f} s, "
              f"{r['initializations']} initializations")
    if rows:
        oc = [r["observations"] for r in rows]
        print("observations against the truth, error/σ: range mean {:+.2f}…{:+.2f}, std {:.2f}…{:.2f}; direction "
              "cosine mean {:+.2f}…{:+.2f}, std {:.2f}…{:.2f}; Doppler radial velocity error std {:.1f}…{:.1f} cm/s"
              .format(*(f(o[k] * (100 if k.startswith("radial") else 1) for o in oc)
                        for k in ("range_z_mean", "range_z_std", "sin_z_mean", "sin_z_std",
                                  "radial_velocity_err_std_m_s") for f in (min, max))))
        print("Doppler error over its own σ (SNR, chirp; mifly.core.ekf.doppler): std {:.2f}…{:.2f}, |z| p99 "
              "{:.1f}…{:.1f}; σ median {:.1f}…{:.1f} cm/s; Doppler rows gated out {:.1f}…{:.1f} % of accepted "
              "observations".format(*(f(v) for vals in (
                  [o["radial_velocity_z_std"] for o in oc], [o["radial_velocity_z_abs_p99"] for o in oc],
                  [100 * o["radial_velocity_sigma_median_m_s"] for o in oc],
                  [100 * r["ekf"]["doppler_rejected"] for r in rows]) for f in (min, max, ) for v in [vals])))
    rates = [r["ekf"]["imu_samples_per_s"] for r in rows]
    if rates:
        print(f"filter cost: {np.median(rates):.0f} IMU samples/s (median over flights, with its radar updates)")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"args": vars(args), "rows": rows, "recovery": recovery}, fh, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
