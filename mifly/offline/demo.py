"""The demo evaluation: simulated flights modelled on the paper's, baseline and MiFly localizers on the same data,
and MiFly's observations fused with the simulated IMU (the error-state filter and its smoother) beside them.

No hardware is involved. Until calibration estimation exists, each localizer is handed the simulator's *true*
calibration (the errors the simulator applied), and the demo says so. The filter runs with its default
configuration (:class:`mifly.core.ekf.FilterConfig`), whose IMU noise is the simulator's default IMU's, on that
IMU's samples and the flight controller's attitude log: what `mifly localize --method ekf` / ``--smooth`` do on a
recording with the IMU in it.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from mifly.core.ekf import FilterConfig, ImuRadarFilter
from mifly.core.ekf.smoother import smooth_track
from mifly.core.localizer import Localizer, LocalizerConfig, PoseFix
from mifly.offline.error_stats import paper_table, percentile_table, pose_errors
from mifly.sim import demo_scenarios, simulate_flight
from mifly.sim.imu import simulate_inertial

#: The single-shot localizers (one pose per frame pair).
METHODS = ("baseline", "mifly")
#: MiFly's observations with the IMU: the forward filter and the fixed-interval smoother over it.
FILTER_METHODS = ("ekf", "smoother")
#: Every column of the demo, in its order.
ALL_METHODS = METHODS + FILTER_METHODS


@dataclass
class DemoResult:
    """Outcome of :func:`run_demo`.

    Attributes:
        fixes: number of frame pairs where every method produced a pose (the evaluated set): both single-shot
            localizers a fix, the filter and the smoother a valid estimate at the pair's instant.
        tables: method (:data:`ALL_METHODS`) → percentile table (m / degrees), on that common set.
        accepted: method → number of frame pairs the method gave a pose for (the filter and smoother: a valid
            estimate at the pair's instant).
        pairs: number of H/V frame pairs offered to each method.
        flights: per flight: name and number of common fixes.
        no_fix_reasons: method → {reason prefix: count} (the single-shot methods).
        own_3d: method → {"p50", "p90"} of the 3D error over all of that method's own poses at the pairs' instants,
            m.
    """

    fixes: int
    tables: dict
    accepted: dict
    pairs: int
    flights: list = field(default_factory=list)
    no_fix_reasons: dict = field(default_factory=dict)
    own_3d: dict = field(default_factory=dict)

    @property
    def availability(self) -> dict:
        """method → fraction of the offered frame pairs that gave a pose fix."""
        return {m: (self.accepted[m] / self.pairs if self.pairs else 0.0) for m in ALL_METHODS}

    def to_json(self) -> dict:
        return {"units": {"position": "m", "rotation": "deg"}, "fixes": int(self.fixes),
                "methods": {m: self.tables[m] for m in ALL_METHODS}, "paper": paper_table()}


def _radar_configs(scenario) -> dict:
    configs = getattr(scenario, "radar_configs", None)
    if configs:
        return dict(configs)
    return {"H": scenario.radar, "V": scenario.radar}


def _reason_key(no_fix) -> str:
    """The countable part of a NoFix reason (radar names and short reasons, no numbers)."""
    return no_fix.key


def _filter_poses(scenario, trajectory, flight, localizer: Localizer, t_pairs_host_s: np.ndarray) -> dict:
    """The filter and the smoother over MiFly's per-frame observations of ``flight`` and the simulated IMU: for each
    frame pair instant ``t_pairs_host_s (P,)`` (host clock) the estimate of the IMU-rate row nearest to the world
    instant the single-shot fixes refer to (``t − frame_latency_s``). Returns method → ``(valid (P,) bool,
    position_m (P, 3), R_df_a (P, 3, 3), t_true_s (P,))``, ``t_true_s`` the trajectory time of each row."""
    observations = [localizer.observe(name, f) for name in ("H", "V") for f in flight.frames[name]]
    inertial = simulate_inertial(scenario, trajectory, -0.05, trajectory.duration_s + 0.05)
    filt = ImuRadarFilter(scenario.true_calibration, FilterConfig(), {n: scenario.config_for(n) for n in ("H", "V")})
    track = filt.run(observations, inertial.samples, flight.imu, keep_smoother_data=True)
    out = {}
    off = scenario.imu_clock_offset_s
    t_want = t_pairs_host_s - scenario.frame_latency_s + off  # IMU clock
    row = np.clip(np.searchsorted(track.t_s, t_want), 1, len(track.t_s) - 1)
    row = np.where(np.abs(track.t_s[row - 1] - t_want) <= np.abs(track.t_s[row] - t_want), row - 1, row)
    half_period = 0.5 * float(np.median(np.diff(track.t_s)))
    near = np.abs(track.t_s[row] - t_want) <= half_period + 1e-9
    for method, tr in (("ekf", track), ("smoother", smooth_track(track))):
        out[method] = (tr.valid[row] & near, tr.position_m[row], tr.R_df_a[row], tr.t_s[row] - off)
    return out


def run_demo(seed: int = 0, progress: Callable[[str, int, int], None] | None = None, *,
             flights: list | None = None) -> DemoResult:
    """Simulate every demo flight, localize with both single-shot methods and with the filter and smoother, and
    tabulate errors on the frame pairs where every method has a pose.

    ``progress(stage, done, total)`` is called after each flight stage (for a progress display). ``flights``
    replaces :func:`mifly.sim.demo_scenarios` (a list of ``(name, Scenario, Trajectory)``).
    """
    flights = demo_scenarios(seed) if flights is None else list(flights)
    if not flights:
        raise ValueError("flights must hold at least one (name, Scenario, Trajectory)")
    total = len(flights) * (2 + len(METHODS))
    done = 0
    errors = {m: [] for m in ALL_METHODS}
    own = {m: [] for m in ALL_METHODS}
    accepted = {m: 0 for m in ALL_METHODS}
    reasons: dict = {m: {} for m in METHODS}
    pairs = 0
    per_flight = []
    for name, scenario, trajectory in flights:
        flight = simulate_flight(scenario, trajectory)
        done += 1
        if progress:
            progress(f"simulated {name}", done, total)
        results, localizers = {}, {}
        for method in METHODS:
            loc = Localizer(_radar_configs(scenario),
                            {"H": scenario.anchor.f_h_hz, "V": scenario.anchor.f_v_hz},
                            scenario.true_calibration,
                            LocalizerConfig(method=method, iq_sign=scenario.iq_sign))
            results[method] = loc.run(flight.frames["H"], flight.frames["V"], flight.imu)
            localizers[method] = loc
            done += 1
            if progress:
                progress(f"{method} on {name}", done, total)
        n = len(results[METHODS[0]])
        if any(len(r) != n for r in results.values()):
            raise RuntimeError("localizer methods returned different numbers of results for the same frames")
        pairs += n
        # every pair's instant (a NoFix carries the time of the pair or frame that failed)
        t_pairs = np.array([r.t_s for r in results["mifly"]], dtype=float)
        filtered = _filter_poses(scenario, trajectory, flight, localizers["mifly"], t_pairs)
        done += 1
        if progress:
            progress(f"filter and smoother on {name}", done, total)
        has = {m: np.array([isinstance(r, PoseFix) for r in results[m]], dtype=bool) for m in METHODS}
        has.update({m: filtered[m][0] for m in FILTER_METHODS})
        common_mask = np.logical_and.reduce([has[m] for m in ALL_METHODS])
        common = np.nonzero(common_mask)[0]
        per_flight.append({"name": name, "fixes": int(common.size), "pairs": n})
        for method in METHODS:
            for r in results[method]:
                if not isinstance(r, PoseFix):
                    key = _reason_key(r)
                    reasons[method][key] = reasons[method].get(key, 0) + 1
        for method in ALL_METHODS:
            mine = np.nonzero(has[method])[0]
            accepted[method] += int(mine.size)
            if not mine.size:
                continue
            if method in METHODS:
                res = results[method]
                p_true, R_true = flight.truth_at(np.array([res[i].t_s for i in mine]))
                e = pose_errors(np.array([res[i].position_m for i in mine]), np.array([res[i].R_df_a for i in mine]),
                                p_true, R_true)
            else:
                _, pos, R, t_true = filtered[method]
                p_true, R_true = trajectory.pose(t_true[mine])
                e = pose_errors(pos[mine], R[mine], p_true, R_true)
            own[method].append(e["3d"])
            keep = common_mask[mine]
            if keep.any():
                errors[method].append({k: v[keep] for k, v in e.items()})
    n_common = sum(f["fixes"] for f in per_flight)
    if n_common == 0:
        raise RuntimeError("no frame pair produced a pose with every method; the demo scenario is broken")
    tables = {}
    for method in ALL_METHODS:
        merged = {k: np.concatenate([e[k] for e in errors[method]]) for k in errors[method][0]}
        tables[method] = percentile_table(merged)
    own_3d = {m: {f"p{q}": float(np.percentile(np.concatenate(own[m]), q)) for q in (50, 90)} for m in ALL_METHODS}
    return DemoResult(fixes=n_common, tables=tables, accepted=accepted, pairs=pairs, flights=per_flight,
                      no_fix_reasons=reasons, own_3d=own_3d)
