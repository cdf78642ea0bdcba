"""The demo evaluation: simulated flights modelled on the paper's, baseline and MiFly localizers on the same data.

No hardware is involved. Until calibration estimation exists, each localizer is handed the simulator's *true*
calibration (the errors the simulator applied), and the demo says so.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from mifly.offline.error_stats import paper_table, percentile_table, pose_errors
from mifly.core.localizer import Localizer, LocalizerConfig, PoseFix
from mifly.sim import demo_scenarios, simulate_flight

METHODS = ("baseline", "mifly")


@dataclass
class DemoResult:
    """Outcome of :func:`run_demo`.

    Attributes:
        fixes: number of frame pairs where both methods produced a pose (the evaluated set).
        tables: method → percentile table (m / degrees), on that common set.
        accepted: method → number of pose fixes the method produced over all pairs.
        pairs: number of H/V frame pairs offered to each method.
        flights: per flight: name and number of common fixes.
        no_fix_reasons: method → {reason prefix: count}.
        own_3d: method → {"p50", "p90"} of the 3D error over all of that method's own fixes, m.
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
        return {m: (self.accepted[m] / self.pairs if self.pairs else 0.0) for m in METHODS}

    def to_json(self) -> dict:
        return {"units": {"position": "m", "rotation": "deg"}, "fixes": int(self.fixes),
                "methods": {m: self.tables[m] for m in METHODS}, "paper": paper_table()}


def _radar_configs(scenario) -> dict:
    configs = getattr(scenario, "radar_configs", None)
    if configs:
        return dict(configs)
    return {"H": scenario.radar, "V": scenario.radar}


def _reason_key(no_fix) -> str:
    """The countable part of a NoFix reason (radar names and short reasons, no numbers)."""
    return no_fix.key


def run_demo(seed: int = 0, progress: Callable[[str, int, int], None] | None = None, *,
             flights: list | None = None) -> DemoResult:
    """Simulate every demo flight, localize with both methods, and tabulate errors on the common fixes.

    ``progress(stage, done, total)`` is called after each flight stage (for a progress display). ``flights``
    replaces :func:`mifly.sim.demo_scenarios` (a list of ``(name, Scenario, Trajectory)``).
    """
    flights = demo_scenarios(seed) if flights is None else list(flights)
    if not flights:
        raise ValueError("flights must hold at least one (name, Scenario, Trajectory)")
    total = len(flights) * (1 + len(METHODS))
    done = 0
    errors = {m: [] for m in METHODS}
    own = {m: [] for m in METHODS}
    accepted = {m: 0 for m in METHODS}
    reasons: dict = {m: {} for m in METHODS}
    pairs = 0
    per_flight = []
    for name, scenario, trajectory in flights:
        flight = simulate_flight(scenario, trajectory)
        done += 1
        if progress:
            progress(f"simulated {name}", done, total)
        results = {}
        for method in METHODS:
            loc = Localizer(_radar_configs(scenario),
                            {"H": scenario.anchor.f_h_hz, "V": scenario.anchor.f_v_hz},
                            scenario.true_calibration,
                            LocalizerConfig(method=method, iq_sign=scenario.iq_sign))
            results[method] = loc.run(flight.frames["H"], flight.frames["V"], flight.imu)
            done += 1
            if progress:
                progress(f"{method} on {name}", done, total)
        n = len(results[METHODS[0]])
        if any(len(r) != n for r in results.values()):
            raise RuntimeError("localizer methods returned different numbers of results for the same frames")
        pairs += n
        common = [i for i in range(n) if all(isinstance(results[m][i], PoseFix) for m in METHODS)]
        per_flight.append({"name": name, "fixes": len(common), "pairs": n})
        for method in METHODS:
            res = results[method]
            accepted[method] += sum(isinstance(r, PoseFix) for r in res)
            for r in res:
                if not isinstance(r, PoseFix):
                    key = _reason_key(r)
                    reasons[method][key] = reasons[method].get(key, 0) + 1
            mine = [i for i, r in enumerate(res) if isinstance(r, PoseFix)]
            if not mine:
                continue
            t = np.array([res[i].t_s for i in mine])
            p_true, R_true = flight.truth_at(t)
            e = pose_errors(np.array([res[i].position_m for i in mine]), np.array([res[i].R_df_a for i in mine]),
                            p_true, R_true)
            own[method].append(e["3d"])
            keep = np.isin(mine, common)
            if keep.any():
                errors[method].append({k: v[keep] for k, v in e.items()})
    n_common = sum(f["fixes"] for f in per_flight)
    if n_common == 0:
        raise RuntimeError("no frame pair produced a fix with both methods; the demo scenario is broken")
    tables = {}
    for method in METHODS:
        merged = {k: np.concatenate([e[k] for e in errors[method]]) for k in errors[method][0]}
        tables[method] = percentile_table(merged)
    own_3d = {m: {f"p{q}": float(np.percentile(np.concatenate(own[m]), q)) for q in (50, 90)} for m in METHODS}
    return DemoResult(fixes=n_common, tables=tables, accepted=accepted, pairs=pairs, flights=per_flight,
                      no_fix_reasons=reasons, own_3d=own_3d)
