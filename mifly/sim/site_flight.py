"""Flights past several anchors: one site frame, every anchor's echo in every frame (hw_docs/simulator.md §9).

A :class:`SiteWorld` places the anchors of a :class:`mifly.core.site.Site` (their *true* poses and frequencies —
a test may hand the localizer a different, wrong, site) in the site frame ``s`` (z up). The drone's trajectory and
attitude are in the site frame (``R_df^s``), the scenario's clutter too. Each radar frame holds, summed:

* every anchor's modulated echo (with that anchor's own multipath planes, clock error and square-wave phases),
  computed by :class:`mifly.sim.synth.FrameSynthesizer`'s own anchor model in that anchor's frame — the radar's
  positions and axes at every sample taken there through ``p^a = R_site_from_anchorᵀ (p^s − position_m)``, the
  echo's geometry brought back to the site frame (delays do not depend on the frame);
* the static clutter, the TX→RX leakage, thermal noise, DC offsets and I/Q imbalance once, as for one anchor.

Not modelled here: the two radars' mutual interference via an anchor (``Scenario.interference`` is refused).

The IMU log is ``R_df^s`` (what an autopilot whose yaw is referred to the site frame reports).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mifly.core.site import Site
from mifly.sim.anchor import AnchorModulation
from mifly.sim.flight import Flight, simulate_flight
from mifly.sim.scenario import Scenario
from mifly.sim.synth import FrameSynthesizer, Scatterer
from mifly.sim.trajectory import Trajectory

__all__ = ["SiteWorld", "SiteFrameSynthesizer", "simulate_site_flight", "corridor_site", "corridor_flight"]


@dataclass(frozen=True, eq=False)
class SiteWorld:
    """The anchors as they really are.

    Attributes:
        site: the true anchor poses (site frame) and modulation frequencies.
        multipath: {anchor id: tuple of :class:`mifly.sim.multipath.MultipathPlane`} in that anchor's frame
            (missing ids: none).
        clock_error_ppm: {anchor id: the anchor clock's error} (missing: 0).
        duty: the anchors' switching duty (both channels).
        clutter: {anchor id: tuple of :class:`mifly.sim.scenario.ClutterReflector` in that anchor's frame} — the
            static reflectors around each anchor (its wall, a door frame, a cabinet), added to the scenario's own
            clutter (which is in the site frame); missing ids: none.
        off: ids of anchors switched off (taken down): no echo of theirs. The others keep everything they have
            with the whole site (their own square-wave phases, drawn per anchor), so one anchor flown with the
            rest off is that anchor alone, frame for frame.
    """

    site: Site
    multipath: dict = field(default_factory=dict)
    clock_error_ppm: dict = field(default_factory=dict)
    duty: float = 0.5
    clutter: dict = field(default_factory=dict)
    off: tuple = ()

    def __post_init__(self):
        if not isinstance(self.site, Site):
            raise ValueError("site must be a mifly.core.site.Site")
        ids = {a.id for a in self.site.anchors}
        for name in ("multipath", "clock_error_ppm", "clutter"):
            d = getattr(self, name)
            if not isinstance(d, dict) or not set(d) <= ids:
                raise ValueError(f"{name} must map anchor ids of the site ({', '.join(sorted(ids))}) to values, "
                                 f"got {d!r}")
        if not (isinstance(self.off, tuple) and set(self.off) <= ids):
            raise ValueError(f"off must be a tuple of anchor ids of the site ({', '.join(sorted(ids))}), "
                             f"got {self.off!r}")

    def clutter_in_site(self) -> tuple:
        """Every anchor's own clutter reflectors, moved to the site frame (tuple of ``ClutterReflector``)."""
        from mifly.sim.scenario import ClutterReflector

        out = []
        for a in self.site.anchors:
            for c in self.clutter.get(a.id, ()):
                if not isinstance(c, ClutterReflector):
                    raise ValueError(f"clutter[{a.id!r}] must hold mifly.sim.scenario.ClutterReflector")
                out.append(ClutterReflector(tuple(float(v) for v in a.to_site(c.position_m)), c.snr_db_at_1m))
        return tuple(out)

    def modulation(self, anchor_id: str) -> AnchorModulation:
        a = self.site.anchor(anchor_id)
        return AnchorModulation(f_h_hz=a.f_h_hz, f_v_hz=a.f_v_hz, duty_h=self.duty, duty_v=self.duty,
                                clock_error_ppm=float(self.clock_error_ppm.get(anchor_id, 0.0)))


class SiteFrameSynthesizer(FrameSynthesizer):
    """Raw frames of one radar flying ``trajectory`` (site frame) past every anchor of ``world``; otherwise as
    :class:`~mifly.sim.synth.FrameSynthesizer` (``scenario.anchor`` and ``scenario.multipath`` are not used: the
    world's anchors are)."""

    def __init__(self, scenario: Scenario, world: SiteWorld, trajectory: Trajectory, radar: str = "H"):
        if not isinstance(world, SiteWorld):
            raise ValueError("world must be a mifly.sim.site_flight.SiteWorld")
        if scenario.interference is not None:
            raise ValueError("scenario.interference is not modelled with several anchors: set it to None")
        extra = world.clutter_in_site()
        if extra:
            scenario = scenario.with_(clutter=tuple(scenario.clutter) + extra)
        super().__init__(scenario, trajectory, radar)
        self.world = world
        self._anchors = []
        for k, a in enumerate(world.site.anchors):
            if a.id in world.off:
                continue
            sub = scenario.with_(anchor=world.modulation(a.id), multipath=tuple(world.multipath.get(a.id, ())),
                                 seed=int(scenario.seed) * 64 + k + 1)  # its own square-wave phases
            self._anchors.append((a.R_site_from_anchor, a.position_m, FrameSynthesizer(sub, trajectory, radar)))

    def _anchor_scatterers(self, config, t_abs: np.ndarray, origin: np.ndarray, R_a_r: np.ndarray) -> list:
        """Every anchor's echo paths; ``origin (C, N, 3)`` and ``R_a_r (C, N, 3, 3)`` are in the site frame."""
        out = []
        for R, t, synth in self._anchors:
            origin_k = (origin - t) @ R  # Rᵀ (p − t), row-wise
            R_k = np.einsum("ji,...jk->...ik", R, R_a_r)  # Rᵀ · R_site_radar
            for s in synth._anchor_scatterers(config, t_abs, origin_k, R_k):
                rx = None if s.rx_position_m is None else np.asarray(s.rx_position_m, dtype=float) @ R.T + t
                out.append(Scatterer(np.asarray(s.position_m, dtype=float) @ R.T + t, s.gain,
                                     extra_delay_s=s.extra_delay_s, rx_position_m=rx))
        return out


def simulate_site_flight(scenario: Scenario, world: SiteWorld, trajectory: Trajectory) -> Flight:
    """:func:`mifly.sim.simulate_flight` past every anchor of ``world``: the trajectory, the truth and the IMU's
    attitude in the site frame."""
    return simulate_flight(scenario, trajectory,
                           synthesizer=lambda sc, tr, radar: SiteFrameSynthesizer(sc, world, tr, radar))



def corridor_site(n_anchors: int = 3, spacing_m: float = 3.0, *, sigma_position_m: float = 0.003, radar=None,
                  max_range_m: float = 5.0) -> Site:
    """A corridor: ``n_anchors`` anchors on one wall (the plane ``y_s = 0``, facing ``−y_s``, ``yaw_deg`` 0) at
    ``x_s = 0, spacing_m, 2·spacing_m, …`` and ``z_s = 0``, with the frequency planner's plan for them
    (:func:`anchor_fw.planner.plan` for the chirp ``radar``, default 256 samples per chirp, ranges up to
    ``max_range_m``), surveyed to ``sigma_position_m`` per axis."""
    from anchor_fw.planner import plan
    from mifly.core.site import site_from_document
    from radar_hal.config import ChirpConfig

    radar = ChirpConfig().with_(samples_per_chirp=256) if radar is None else radar
    p = plan(int(n_anchors), float(max_range_m), radar=radar)
    return site_from_document({"version": 1, "site_frame": "corridor: x along the anchors' wall, y away from it "
                               "into the wall, z up; origin at the first anchor", "anchors": [
                                   {"id": f"A{k}", "f_h_hz": a.f_h_hz, "f_v_hz": a.f_v_hz,
                                    "position_m": [k * float(spacing_m), 0.0, 0.0], "yaw_deg": 0.0,
                                    "sigma": {"position_m": float(sigma_position_m), "yaw_deg": 0.3}}
                                   for k, a in enumerate(p.anchors)]}, "corridor")


def corridor_flight(x_from_m: float, x_to_m: float, *, standoff_m: float = 2.0, peak_speed_m_s: float = 1.0,
                    duration_s: float | None = None, name: str = "corridor") -> Trajectory:
    """Back and forth along the corridor: ``x_s`` from ``x_from_m`` to ``x_to_m`` and back (a sinusoid reaching
    ``peak_speed_m_s`` mid-way), ``standoff_m`` in front of the wall (``y_s = −standoff_m``), level and facing the
    wall (``R_df^s = I``, the radars looking along ``+y_s``), a gentle height and yaw sway. One full sweep there
    and back by default."""
    half = 0.5 * (float(x_to_m) - float(x_from_m))
    if not half > 0:
        raise ValueError(f"x_to_m must exceed x_from_m, got {x_from_m!r} and {x_to_m!r}")
    w = float(peak_speed_m_s) / half  # rad/s
    period = 2.0 * np.pi / w
    return Trajectory(duration_s=period if duration_s is None else float(duration_s),
                      center_m=[float(x_from_m) + half, -float(standoff_m), 0.0],
                      pos_amp_m=[[half, 0.0, 0.0], [0.0, 0.0, 0.1]], pos_freq_hz=[w / (2 * np.pi), 0.2],
                      pos_phase_rad=[[-np.pi / 2, 0.0, 0.0], [0.0, 0.0, 0.0]],
                      rpy_amp_rad=[[0.02, 0.02, 0.08]], rpy_freq_hz=[0.15], rpy_phase_rad=[[0.0, 1.0, 2.0]], name=name)

