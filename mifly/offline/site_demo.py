"""The site demo (``mifly demo --site NAME``): a simulated flight through a site scenario
(:func:`mifly.sim.site_scenarios.site_scenario`), every frame pair localized over every anchor of the site
(:class:`mifly.core.site_localizer.SiteLocalizer`, given the simulator's true calibration), and per metre flown:
the availability (pairs with a pose), the 3D error (p50, p90) and which anchors contributed.

No hardware is involved; the figures are the simulator's (hw_docs/site.md §5).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable

import numpy as np

__all__ = ["SiteDemoResult", "run_site_demo"]


@dataclass
class SiteDemoResult:
    """Outcome of :func:`run_site_demo`.

    Attributes:
        scenario: the scenario's name; description: its one line.
        anchors: the site's anchor ids.
        pairs: frame pairs localized; poses: those with a pose.
        p50_m, p90_m: 3D error over every pose, m (None without poses).
        bins: one dict per ``bin_m`` of distance flown: ``from_m``, ``to_m`` (distance along the flight, m),
            ``x_m``, ``y_m`` (the bin's mean site-frame position), ``pairs``, ``availability``, ``p50_m``,
            ``p90_m`` (None without poses), ``anchors`` ({anchor set "A0+A1": pairs fused from it}),
            ``detected`` ({anchor id: pairs in which its own single-anchor fix succeeded}).
        by_anchors: {anchor set: poses fused from it} over the flight.
        no_fix_reasons: {reason: count}.
        t_s, truth_m, position_m: per pair: time (s), truth (3,) and pose (3,) (NaN without a pose), m.
    """

    scenario: str
    description: str
    anchors: list
    pairs: int
    poses: int
    p50_m: float | None
    p90_m: float | None
    bins: list
    by_anchors: dict
    no_fix_reasons: dict = field(default_factory=dict)
    t_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    truth_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    position_m: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))

    @property
    def availability(self) -> float:
        return self.poses / self.pairs if self.pairs else 0.0

    def to_json(self) -> dict:
        r = lambda v: None if v is None else round(float(v), 5)  # noqa: E731
        return {"scenario": self.scenario, "description": self.description, "units": {"position": "m"},
                "anchors": list(self.anchors), "pairs": self.pairs, "poses": self.poses,
                "availability": r(self.availability), "p50_m": r(self.p50_m), "p90_m": r(self.p90_m),
                "by_anchors": dict(self.by_anchors), "no_fix_reasons": dict(self.no_fix_reasons),
                "bins": [{**b, **{k: r(b[k]) for k in ("from_m", "to_m", "x_m", "y_m", "availability", "p50_m",
                                                      "p90_m")}} for b in self.bins]}


def run_site_demo(name: str = "corridor", *, seed: int = 1, frame_interval_s: float = 0.1,
                  duration_s: float | None = None, bin_m: float = 1.0,
                  progress: Callable[[str, int, int], None] | None = None) -> SiteDemoResult:
    """Fly the site scenario ``name`` (both radars' frames every ``frame_interval_s``, V 10 ms after H; ``duration_s`` None: the
    scenario's own flight), localize every pair, and tabulate per ``bin_m`` of distance flown (module docstring).
    ``progress(stage, done, total)`` is called as the pairs are localized."""
    from mifly.core.fix import NoFix
    from mifly.core.localizer_config import LocalizerConfig
    from mifly.core.site_localizer import SiteFix, SiteLocalizer
    from mifly.sim import Scenario
    from mifly.sim.demo import DEMO_SNR_DB_AT_1M
    from mifly.sim.site_flight import simulate_site_flight
    from mifly.sim.site_scenarios import site_scenario
    from radar_hal.config import ChirpConfig

    if not (isinstance(frame_interval_s, (int, float)) and 0.011 <= frame_interval_s <= 1.0):
        raise ValueError(f"frame_interval_s must be within [0.011, 1] s, got {frame_interval_s!r}")
    if not (isinstance(bin_m, (int, float)) and 0.1 <= bin_m <= 10.0):
        raise ValueError(f"bin_m must be within [0.1, 10] m, got {bin_m!r}")
    scen = site_scenario(name, seed=seed, duration_s=duration_s)
    radar = ChirpConfig().with_(samples_per_chirp=256)
    fi = float(frame_interval_s)
    sc = Scenario(radar=radar, snr_db_at_1m=DEMO_SNR_DB_AT_1M, seed=int(seed),
                  frame_period_s={"H": fi, "V": fi}, frame_phase_s={"H": 0.001, "V": 0.011})
    if progress:
        progress(f"simulating {name}", 0, 1)
    flight = simulate_site_flight(sc, scen.world, scen.trajectory)
    # the search window the frequencies were planned for (5 m): the planner keeps them clear up to there only
    loc = SiteLocalizer({"H": radar, "V": radar}, scen.site, sc.true_calibration,
                        LocalizerConfig(iq_sign=sc.iq_sign, max_range_m=5.0))
    fh, fv = flight.frames["H"], flight.frames["V"]
    tv = np.array([f.timestamp_s for f in fv])
    ids = [a.id for a in scen.site.anchors]
    rows, reasons = [], {}
    for n, h in enumerate(fh):
        v = fv[int(np.argmin(np.abs(tv - h.timestamp_s)))]
        out = loc.fix(h, v, flight.imu)
        truth = flight.truth_at(out.t_s)[0]
        detected = tuple(k for k, f in loc.last_singles.items() if not isinstance(f, NoFix))
        if isinstance(out, SiteFix):
            rows.append((out.t_s, truth, np.asarray(out.position_m, dtype=float), "+".join(out.anchors), detected))
        else:
            rows.append((out.t_s, truth, np.full(3, np.nan), None, detected))
            key = out.key if isinstance(out, NoFix) else str(out)
            reasons[key] = reasons.get(key, 0) + 1
        if progress:
            progress(f"localizing {name}", n + 1, len(fh))
    t = np.array([r[0] for r in rows])
    truth = np.array([r[1] for r in rows])
    pos = np.array([r[2] for r in rows])
    err = np.linalg.norm(pos - truth, axis=1)
    # distance flown, along the true path sampled finely
    ts = np.linspace(0.0, scen.trajectory.duration_s, 2001)
    ps = scen.trajectory.position(ts)
    s_cum = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(ps, axis=0), axis=1))]
    s_pair = np.interp(t - sc.frame_latency_s, ts, s_cum)
    bins = []
    edges = np.arange(0.0, s_cum[-1] + bin_m, bin_m)
    for lo, hi in zip(edges[:-1], edges[1:]):
        sel = (s_pair >= lo) & (s_pair < hi)
        if not sel.any():
            continue
        e = err[sel][np.isfinite(err[sel])]
        sets, det = {}, {k: 0 for k in ids}
        for i in np.flatnonzero(sel):
            if rows[i][3] is not None:
                sets[rows[i][3]] = sets.get(rows[i][3], 0) + 1
            for k in rows[i][4]:
                det[k] += 1
        bins.append({"from_m": float(lo), "to_m": float(hi), "x_m": float(truth[sel, 0].mean()),
                     "y_m": float(truth[sel, 1].mean()), "pairs": int(sel.sum()),
                     "availability": float(e.size / sel.sum()),
                     "p50_m": float(np.percentile(e, 50)) if e.size else None,
                     "p90_m": float(np.percentile(e, 90)) if e.size else None, "anchors": sets, "detected": det})
    by = {}
    for r in rows:
        if r[3] is not None:
            by[r[3]] = by.get(r[3], 0) + 1
    good = err[np.isfinite(err)]
    return SiteDemoResult(scenario=name, description=scen.description, anchors=ids, pairs=len(rows),
                          poses=int(good.size), p50_m=float(np.percentile(good, 50)) if good.size else None,
                          p90_m=float(np.percentile(good, 90)) if good.size else None, bins=bins, by_anchors=by,
                          no_fix_reasons=reasons, t_s=t, truth_m=truth, position_m=pos)
