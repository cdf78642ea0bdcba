"""Site scenarios with several anchors (hw_docs/simulator.md §9, hw_docs/site.md): a corridor, an L-shaped hall and
two docking pads — each a true site (anchor poses and planned frequencies), a :class:`~mifly.sim.site_flight.
SiteWorld` in which every anchor has its own clutter (reflectors on its wall, drawn per anchor from the seed) and its
own multipath (the floor below it and the wall facing it), a flight through the site, and the site's flight
volume (what ``mifly anchor plan --site`` checks co-visibility over).

Geometry (site frame, z up; every anchor's face vertical, ``z_a`` up):

* **corridor** (:func:`mifly.sim.site_flight.corridor_site`): ``n`` anchors on the wall ``y_s = 0`` facing
  ``−y_s``, ``spacing_m`` apart from ``x_s = 0``; the drone flies back and forth ``standoff_m`` in front.
* **L-shaped hall** (:func:`l_hall_site`): leg 1 along ``x_s`` (anchors A0, A1 on the wall ``y_s = 0`` at
  ``x_s = 0, 3``, facing ``−y_s``), the corner at ``x_s = 5``, leg 2 along ``−y_s`` (anchor A2 on the wall
  ``x_s = 5`` at ``y_s = −5``, facing ``−x_s``: yaw −90°). The drone flies a quarter-ellipse from in front of A0
  round the corner to in front of A2, turning to face the wall it follows.
* **two docking pads** (:func:`docking_pads_site`): pad 1 at ``x_s = 0``, pad 2 at ``x_s = 4``, each marked by two
  anchors 1 m apart on a post face at ``y_s = 0`` facing ``−y_s``; the drone shuttles from hovering over pad 1
  (1.5 m in front of its anchors) to pad 2 and back.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mifly.core.site import Site
from mifly.sim.multipath import MultipathPlane
from mifly.sim.scenario import ClutterReflector
from mifly.sim.site_flight import SiteWorld, corridor_flight, corridor_site
from mifly.sim.trajectory import Trajectory

__all__ = ["SiteScenario", "SITE_SCENARIOS", "site_scenario", "l_hall_site", "docking_pads_site",
           "l_hall_flight", "docking_pads_flight", "anchor_clutter", "anchor_multipath", "survey_flight"]

#: The site scenarios by name (``mifly demo --site NAME``).
SITE_SCENARIOS = ("corridor", "l_hall", "docking_pads")


@dataclass(frozen=True, eq=False)
class SiteScenario:
    """One site scenario.

    Attributes:
        name: one of :data:`SITE_SCENARIOS`.
        site: the true site (anchor poses in the site frame, planned frequencies).
        world: the anchors as they are, each with its own clutter and multipath.
        trajectory: the flight through the site (site frame).
        flight_volume_m: (2, 3) the lowest and highest corner of the box the drone flies in, site frame, m.
        description: one line for reports.
    """

    name: str
    site: Site
    world: SiteWorld
    trajectory: Trajectory
    flight_volume_m: np.ndarray
    description: str


def _site(name: str, frame: str, poses: list, *, sigma_position_m: float = 0.003, radar=None,
          max_range_m: float = 5.0) -> Site:
    """A site of ``poses`` ``[(x, y, z, yaw_deg)]`` with the planner's frequencies for them (256 samples)."""
    from anchor_fw.planner import plan
    from mifly.core.site import site_from_document
    from radar_hal.config import ChirpConfig

    radar = ChirpConfig().with_(samples_per_chirp=256) if radar is None else radar
    p = plan(len(poses), float(max_range_m), radar=radar)
    return site_from_document({"version": 1, "site_frame": frame, "anchors": [
        {"id": f"A{k}", "f_h_hz": a.f_h_hz, "f_v_hz": a.f_v_hz, "position_m": [float(v) for v in pose[:3]],
         "yaw_deg": float(pose[3]), "sigma": {"position_m": float(sigma_position_m), "yaw_deg": 0.3}}
        for k, (a, pose) in enumerate(zip(p.anchors, poses))]}, name)


def l_hall_site(*, sigma_position_m: float = 0.003, radar=None, max_range_m: float = 5.0) -> Site:
    """The L-shaped hall's three anchors (module docstring), frequencies planned for ``radar`` (256 samples)."""
    return _site("l_hall", "L-shaped hall: origin at anchor A0 on the first leg's wall, x along that wall towards "
                 "the corner, z up; the second leg runs along -y from the corner at x = 5 m",
                 [(0.0, 0.0, 0.0, 0.0), (3.0, 0.0, 0.0, 0.0), (5.0, -5.0, 0.0, -90.0)],
                 sigma_position_m=sigma_position_m, radar=radar, max_range_m=max_range_m)


def docking_pads_site(*, sigma_position_m: float = 0.003, radar=None, max_range_m: float = 5.0) -> Site:
    """Two docking pads 4 m apart, two anchors 1 m apart at each (module docstring)."""
    return _site("docking_pads", "two docking pads: origin at pad 1's left anchor, x towards pad 2 along the anchors' "
                 "posts, z up", [(0.0, 0.0, 0.0, 0.0), (1.0, 0.0, 0.0, 0.0), (4.0, 0.0, 0.0, 0.0),
                                 (5.0, 0.0, 0.0, 0.0)],
                 sigma_position_m=sigma_position_m, radar=radar, max_range_m=max_range_m)


def l_hall_flight(duration_s: float = 12.0, name: str = "l_hall") -> Trajectory:
    """A quarter-ellipse round the hall's corner: from 2 m in front of A0 (``(0, −2, 0)``, facing the first wall,
    yaw 0) to 2 m in front of A2 (``(3, −5, 0)``, facing the second wall, yaw −90°), in ``duration_s``."""
    # x = 3 − 3 cos(θ), y = −2 − 3 sin(θ), θ from 0 to π/2 as a quarter period of a sinusoid of period 4·duration
    f = 1.0 / (4.0 * float(duration_s))
    return Trajectory(duration_s=float(duration_s), center_m=[3.0, -2.0, 0.0],
                      pos_amp_m=[[3.0, 3.0, 0.0], [0.0, 0.0, 0.1]], pos_freq_hz=[f, 0.2],
                      pos_phase_rad=[[-np.pi / 2, np.pi, 0.0], [0.0, 0.0, 0.0]],
                      rpy_amp_rad=[[0.0, 0.0, -np.pi / 2], [0.02, 0.02, 0.0]], rpy_freq_hz=[f, 0.15],
                      rpy_phase_rad=[[0.0, 0.0, 0.0], [0.0, 1.0, 0.0]], name=name)


def docking_pads_flight(duration_s: float | None = None, name: str = "docking_pads") -> Trajectory:
    """From hovering in front of pad 1 (``x_s = 0.5``, 1.5 m out) to pad 2 (``x_s = 4.5``) and back."""
    return corridor_flight(0.5, 4.5, standoff_m=1.5, peak_speed_m_s=0.8, duration_s=duration_s, name=name)


def survey_flight(site: Site, first_id: str, second_id: str, *, standoff_m: float | None = None,
                  duration_s: float = 40.0, yaw_sway_deg: float = 20.0, name: str = "survey") -> Trajectory:
    """A survey flight for two neighbouring anchors (hw_docs/site.md §3, the survey procedure): a slow figure in
    front of the midpoint between ``first_id`` and ``second_id``, where both cones overlap, facing their wall.
    The drone drifts ±¼ of the spacing along the anchors' line, ±¼ of it in and out (0.4–1 m) around ``standoff_m``
    (default 0.75 × the spacing, within 1.5–3.5 m: each anchor then 27–45° off the radars' boresight over the
    figure; the multipath's bias changes with the range, and the figure shows and averages it), ±0.3 m up and down,
    and turns ±``yaw_sway_deg`` about its facing heading, each at its own slow rate (periods 23–37 s), so the
    fixes see the pair from many ranges, angles and headings. The two anchors must face the same way (one wall)."""
    a, b = site.anchor(first_id), site.anchor(second_id)
    if abs(((a.yaw_deg - b.yaw_deg) + 180.0) % 360.0 - 180.0) > 1.0:
        raise ValueError(f"survey_flight: anchors {first_id} and {second_id} face different ways "
                         f"(yaw {a.yaw_deg:g}° and {b.yaw_deg:g}°): fly each wall's neighbours on their own")
    spacing = float(np.linalg.norm((b.position_m - a.position_m)[:2]))
    if not spacing >= 0.5:
        raise ValueError(f"survey_flight: anchors {first_id} and {second_id} are {spacing:.2f} m apart "
                         "horizontally: at least 0.5 m")
    d = float(np.clip(0.75 * spacing, 1.5, 3.5)) if standoff_m is None else float(standoff_m)
    sway = float(np.clip(0.25 * spacing, 0.4, 1.0))
    if not 0.8 <= d <= 5.0:
        raise ValueError(f"survey_flight: standoff_m must be within [0.8, 5] m, got {standoff_m!r}")
    if not 0.0 <= float(yaw_sway_deg) <= 40.0:
        raise ValueError(f"survey_flight: yaw_sway_deg must be within [0, 40]°, got {yaw_sway_deg!r}")
    R = a.R_site_from_anchor
    along = (b.position_m - a.position_m) / np.linalg.norm(b.position_m - a.position_m)
    front = -R[:, 1]  # the anchor's face looks along −y_a
    mid = 0.5 * (a.position_m + b.position_m) + d * front
    amp = [list(0.25 * spacing * along), list(sway * front), [0.0, 0.0, 0.3]]
    return Trajectory(duration_s=float(duration_s), center_m=mid, pos_amp_m=amp,
                      pos_freq_hz=[1 / 29.0, 1 / 37.0, 1 / 23.0],
                      pos_phase_rad=[[0.0] * 3, [0.7] * 3, [1.9] * 3],
                      rpy_center_rad=[0.0, 0.0, float(np.radians(a.yaw_deg))],
                      rpy_amp_rad=[[0.0, 0.0, float(np.radians(yaw_sway_deg))], [0.02, 0.02, 0.0]],
                      rpy_freq_hz=[1 / 31.0, 0.15], rpy_phase_rad=[[0.0, 0.0, 0.4], [0.0, 1.0, 0.0]], name=name)


def anchor_clutter(site: Site, seed: int) -> dict:
    """Each anchor's own static reflectors, in its frame: three on or near its wall (``0.05 ≤ y_a ≤ 0.4`` m behind
    its face, within 1.5 m to its sides and 1 m up or down; 24–31 dB post-FFT SNR at 1 m, like the scenario's
    default clutter), drawn from ``seed`` and the anchor's place in the site."""
    out = {}
    for k, a in enumerate(site.anchors):
        rng = np.random.default_rng([int(seed), 7919, k])
        out[a.id] = tuple(ClutterReflector((float(rng.uniform(-1.5, 1.5)), float(rng.uniform(0.05, 0.4)),
                                            float(rng.uniform(-1.0, 1.0))), float(rng.uniform(24.0, 31.0)))
                          for _ in range(3))
    return out


def anchor_multipath(site: Site, *, floor_below_m: float = 1.2, opposite_wall_m: float = 5.0) -> dict:
    """Each anchor's own multipath, in its frame: the floor ``floor_below_m`` below it (6 dB per reflection) and the
    wall facing it ``opposite_wall_m`` in front (the plane ``y_a = −opposite_wall_m``, 10 dB)."""
    return {a.id: (MultipathPlane(point_m=(0.0, 0.0, -float(floor_below_m)), normal=(0.0, 0.0, 1.0),
                                  reflection_loss_db=6.0),
                   MultipathPlane(point_m=(0.0, -float(opposite_wall_m), 0.0), normal=(0.0, 1.0, 0.0),
                                  reflection_loss_db=10.0))
            for a in site.anchors}


def site_scenario(name: str, *, seed: int = 1, duration_s: float | None = None) -> SiteScenario:
    """The site scenario ``name`` (one of :data:`SITE_SCENARIOS`): its site, world (per-anchor clutter from
    ``seed``, per-anchor multipath), flight (``duration_s``: None for the scenario's own) and flight volume.
    ``corridor`` is the 20 m corridor: four anchors (the most the planner fits at 256 samples) 5 m apart, the drone
    3 m out, once from 2.5 m before the first anchor to 2.5 m past the last (20 m; its own duration: one way at up
    to 1.5 m/s, 21 s)."""
    if name == "corridor":
        site = corridor_site(4, 5.0)
        tr = corridor_flight(-2.5, 17.5, standoff_m=3.0, peak_speed_m_s=1.5,
                             duration_s=np.pi * 10.0 / 1.5 if duration_s is None else duration_s)
        vol = np.array([[-2.5, -4.0, -0.5], [17.5, -1.0, 0.5]])
        text = "corridor: 4 anchors 5 m apart on one wall, the drone 3 m out along 20 m"
    elif name == "l_hall":
        site = l_hall_site()
        tr = l_hall_flight(12.0 if duration_s is None else duration_s)
        vol = np.array([[-1.0, -6.0, -0.5], [4.0, -1.0, 0.5]])
        text = "L-shaped hall: 2 anchors on the first leg, 1 round the corner; the drone turns the corner"
    elif name == "docking_pads":
        site = docking_pads_site()
        tr = docking_pads_flight(duration_s)
        vol = np.array([[-0.5, -2.5, -0.5], [5.5, -1.0, 0.5]])
        text = "two docking pads 4 m apart, two anchors each; the drone shuttles between them 1.5 m out"
    else:
        raise ValueError(f"name must be one of {', '.join(SITE_SCENARIOS)}, got {name!r}")
    world = SiteWorld(site, multipath=anchor_multipath(site), clutter=anchor_clutter(site, seed))
    return SiteScenario(name=name, site=site, world=world, trajectory=tr, flight_volume_m=vol, description=text)
