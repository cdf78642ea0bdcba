"""A site's frequency plan checked against its geometry (``mifly anchor plan --site``; pure): which anchors the drone
sees together anywhere in its flight volume, and whether their sidebands collide there.

**Visibility** of anchor k from a drone at ``p`` (site frame) whose radars look along the horizontal heading
``b(ψ) = (−sin ψ, cos ψ, 0)`` (yaw ψ, hw_docs/frames.md §4: at ψ = 0 the radars look along ``+y_s``): its range
``|t_k − p|`` is within ``[min_range_m, max_range_m]``, the anchor is within ``radar_half_fov_deg`` of the radars'
boresight, and the drone is within ``anchor_half_fov_deg`` of the anchor's boresight (``R_site_from_anchor ·
(0, −1, 0)``, the direction a drone in front of it stands). Defaults: ±45° both, 0.2–5 m — on the simulator a
single anchor is detected up to 45° off boresight at 2.5 m and never beyond (hw_docs/anchor-planning.md §7); on
hardware measure the cone and pass it. A set of anchors is **seen together** at ``p`` when, for some heading of the
given ones, all of them are visible.

**Collisions** (the planner's spectrum model, hw_docs/anchor-planning.md §1, at the ranges the geometry gives):
for every position and every two anchors seen together there, every used sideband ``s·f + β·r_k`` (s = ±1, or −1
only for ``sidebands="clean"``) of every channel must keep ``guard_bins`` from every other component ``n·f' + β·r_j``
(harmonics to ``max_harmonic`` above the −40 dB floor, the unmodulated copy n = 0, wrapped into the band) of every
channel of the anchors seen with it — its own included, as in the planner — and from the DC/clutter zone
``[0, β·clutter_range_m]`` and Nyquist. The ranges vary within a grid cell by up to half its diagonal: every band is
that wide. Where the planner's worst case over all ranges (``mifly site check``) is met, no position collides;
where it is not, this says whether the geometry keeps the colliding anchors apart.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = ["VisibilityModel", "SitePlanReport", "grid_positions", "visibility", "check_site_plan"]


@dataclass(frozen=True)
class VisibilityModel:
    """When the drone sees an anchor (module docstring). Angles in degrees, ranges in m."""

    radar_half_fov_deg: float = 45.0
    anchor_half_fov_deg: float = 45.0
    min_range_m: float = 0.2
    max_range_m: float = 5.0

    def __post_init__(self):
        for name in ("radar_half_fov_deg", "anchor_half_fov_deg"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not 0.0 < v <= 90.0:
                raise ValueError(f"{name} must be within (0, 90] degrees, got {v!r}")
        for name in ("min_range_m", "max_range_m"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
                raise ValueError(f"{name} must be a finite number ≥ 0, got {v!r}")
        if not self.max_range_m > self.min_range_m:
            raise ValueError(f"max_range_m must exceed min_range_m, got {self.max_range_m!r} ≤ {self.min_range_m!r}")


@dataclass
class SitePlanReport:
    """What :func:`check_site_plan` found.

    Attributes:
        positions: grid positions checked; step_m: the grid step, m; headings_deg: the drone yaws tried.
        volume_m: (2, 3) the flight volume's lowest and highest corner, m.
        covered: fraction of positions where at least one anchor is visible (for the best heading).
        multi: fraction where two or more are seen together.
        visible: {anchor id: fraction of positions where it is visible (some heading)}.
        together: {"A+B": positions where the two are seen together}, every pair seen together at least once.
        never_together: ["A+B", …] pairs never seen together anywhere (they could share frequencies).
        largest_set: the most anchors seen together at one position (ids).
        collisions: {"A.H+1 / B.V-3" style key: {"positions", "gap_bins" (the worst), "at_m" (worst position),
            "text"}} — one entry per (used sideband, obstacle) that collides somewhere.
        collision_positions: positions with at least one collision.
    """

    positions: int
    step_m: float
    headings_deg: list
    volume_m: np.ndarray
    covered: float
    multi: float
    visible: dict
    together: dict
    never_together: list
    largest_set: list
    collisions: dict = field(default_factory=dict)
    collision_positions: int = 0

    def to_json(self) -> dict:
        return {"positions": self.positions, "step_m": self.step_m, "headings_deg": list(self.headings_deg),
                "volume_m": [[float(v) for v in r] for r in self.volume_m], "covered": round(self.covered, 4),
                "multi": round(self.multi, 4), "visible": {k: round(v, 4) for k, v in self.visible.items()},
                "together": dict(self.together), "never_together": list(self.never_together),
                "largest_set": list(self.largest_set), "collision_positions": self.collision_positions,
                "collisions": {k: {**v, "gap_bins": round(v["gap_bins"], 3),
                                   "at_m": [round(float(x), 3) for x in v["at_m"]]}
                               for k, v in self.collisions.items()}}


def grid_positions(volume_m, step_m: float) -> np.ndarray:
    """(N, 3) grid over the box ``volume_m`` ((2, 3): lowest and highest corner, m), ``step_m`` apart, corners
    included."""
    v = np.asarray(volume_m, dtype=float)
    if v.shape != (2, 3) or not np.isfinite(v).all() or np.any(v[1] < v[0]):
        raise ValueError(f"volume_m must be (2, 3): the lowest then the highest corner, got {volume_m!r}")
    if isinstance(step_m, bool) or not isinstance(step_m, (int, float)) or not 0.01 <= step_m <= 10.0:
        raise ValueError(f"step_m must be within [0.01, 10] m, got {step_m!r}")
    axes = [np.linspace(lo, hi, max(int(round((hi - lo) / step_m)) + 1, 1)) for lo, hi in zip(v[0], v[1])]
    n = np.prod([a.size for a in axes])
    if n > 200_000:
        raise ValueError(f"step_m {step_m:g} m gives {n} positions over the volume (at most 200000): take a "
                         "larger step")
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)


def visibility(site, positions, headings_deg, model: VisibilityModel = VisibilityModel()) -> np.ndarray:
    """(H, N, K) bool: anchor k visible from ``positions`` (N, 3) at heading ``headings_deg[h]`` (module docstring)."""
    p = np.asarray(positions, dtype=float)
    t = np.stack([a.position_m for a in site.anchors])  # (K, 3)
    d = t[None, :, :] - p[:, None, :]  # drone → anchor, (N, K, 3)
    r = np.linalg.norm(d, axis=-1)
    u = d / np.maximum(r, 1e-9)[..., None]
    face = np.stack([a.R_site_from_anchor @ np.array([0.0, -1.0, 0.0]) for a in site.anchors])  # (K, 3)
    ok_range = (r >= model.min_range_m) & (r <= model.max_range_m)
    ok_anchor = np.einsum("nkc,kc->nk", -u, face) >= math.cos(math.radians(model.anchor_half_fov_deg))
    psi = np.radians(np.asarray(headings_deg, dtype=float))
    b = np.stack([-np.sin(psi), np.cos(psi), np.zeros_like(psi)], axis=-1)  # (H, 3)
    ok_radar = np.einsum("nkc,hc->hnk", u, b) >= math.cos(math.radians(model.radar_half_fov_deg))
    return ok_radar & (ok_range & ok_anchor)[None]


def _components(site, radar, max_harmonic: int, duty: float, sidebands: str):
    """Channels' components: arrays ``anchor (M,)``, ``channel label``, ``f_mod (M,)``, ``n (M,)``, ``used (M,)``,
    ``level ok`` — every harmonic above the planner's floor, per channel."""
    from anchor_fw.planner.model import HARMONIC_FLOOR, harmonic_level

    rows = []
    used_n = (1, -1) if sidebands == "both" else (-1,)
    for k, a in enumerate(site.anchors):
        for ch, f in (("H", a.f_h_hz), ("V", a.f_v_hz)):
            for n in range(-max_harmonic, max_harmonic + 1):
                if n == 0 or abs(n) == 1 or harmonic_level(n, duty) >= HARMONIC_FLOOR:
                    rows.append((k, f"{a.id}.{ch}", float(f), n, n in used_n))
    return rows


def _name(label: str, n: int) -> str:
    if n == 0:
        return f"{label} unmodulated copy"
    return f"{label} {'sideband' if abs(n) == 1 else 'harmonic'} {n:+d}"


def check_site_plan(site, volume_m, *, step_m: float = 0.25, headings_deg=None,
                    model: VisibilityModel = VisibilityModel(), radar=None, guard_bins: float = 1.0,
                    max_harmonic: int = 5, duty: float = 0.5, sidebands: str = "both", iq_sign: int = 1,
                    clutter_range_m: float | None = None) -> SitePlanReport:
    """Co-visibility and positional sideband collisions of ``site`` over the flight volume (module docstring).

    Args:
        site: a :class:`mifly.core.site.Site`.
        volume_m: (2, 3) the flight volume's lowest and highest corner, site frame, m.
        step_m: grid step, m. headings_deg: drone yaws to try (None: every 10°).
        model: the visibility model. radar: the chirp (``ChirpConfig``; None: the Position2Go's power-on chirp).
        guard_bins, max_harmonic, duty, sidebands, iq_sign, clutter_range_m: as the planner takes them
            (``clutter_range_m`` None: ``model.max_range_m``).
    """
    from anchor_fw.planner.model import RadarParams
    from radar_hal.config import POWER_ON_CHIRP

    if sidebands not in ("both", "clean"):
        raise ValueError(f"sidebands must be 'both' or 'clean', got {sidebands!r}")
    if iq_sign not in (1, -1):
        raise ValueError(f"iq_sign must be +1 or -1, got {iq_sign!r}")
    if isinstance(guard_bins, bool) or not isinstance(guard_bins, (int, float)) or not 0 <= guard_bins <= 20:
        raise ValueError(f"guard_bins must be within [0, 20], got {guard_bins!r}")
    if isinstance(max_harmonic, bool) or not isinstance(max_harmonic, int) or not 1 <= max_harmonic <= 99:
        raise ValueError(f"max_harmonic must be an integer within 1…99, got {max_harmonic!r}")
    if not (isinstance(duty, (int, float)) and 0.0 < duty < 1.0):
        raise ValueError(f"duty must be within (0, 1), got {duty!r}")
    headings = list(range(0, 360, 10)) if headings_deg is None else [float(h) for h in headings_deg]
    if not headings or not all(math.isfinite(h) for h in headings):
        raise ValueError(f"headings_deg must be finite degrees, got {headings_deg!r}")
    P = grid_positions(volume_m, step_m)
    ids = [a.id for a in site.anchors]
    K = len(ids)
    vis = visibility(site, P, headings, model)  # (H, N, K)
    any_vis = vis.any(axis=0)  # (N, K)
    together = np.zeros((P.shape[0], K, K), dtype=bool)
    for h in range(vis.shape[0]):
        together |= vis[h][:, :, None] & vis[h][:, None, :]
    count_best = vis.sum(axis=2).max(axis=0)  # (N,) most anchors seen at once, best heading
    tog, never = {}, []
    for i in range(K):
        for j in range(i + 1, K):
            c = int(together[:, i, j].sum())
            if c:
                tog[f"{ids[i]}+{ids[j]}"] = c
            else:
                never.append(f"{ids[i]}+{ids[j]}")
    n_best = int(np.argmax(count_best)) if P.shape[0] else 0
    h_best = int(np.argmax(vis[:, n_best].sum(axis=1)))
    largest = [ids[k] for k in range(K) if vis[h_best, n_best, k]]
    # collisions at the geometry's ranges
    rp = RadarParams.from_config(POWER_ON_CHIRP if radar is None else radar)
    beta, fs, bin_hz = rp.beat_hz_per_m, rp.fs_hz, rp.bin_hz
    rng = np.linalg.norm(np.stack([a.position_m for a in site.anchors])[None] - P[:, None], axis=-1)  # (N, K)
    half = beta * 0.5 * math.sqrt(3.0) * float(step_m) * 0.5  # range spread within a cell → band half-width
    wrap = lambda f: np.mod(f + 0.5 * fs, fs) - 0.5 * fs  # noqa: E731
    comps = _components(site, radar, max_harmonic, duty, sidebands)
    guard = guard_bins * bin_hz
    r_clutter = model.max_range_m if clutter_range_m is None else float(clutter_range_m)
    clutter_c, clutter_h = iq_sign * 0.5 * beta * r_clutter, 0.5 * beta * r_clutter
    pos = {c: wrap(iq_sign * (c[3] * c[2] + beta * rng[:, c[0]])) for c in comps}  # (N,) per component
    collisions, hit = {}, np.zeros(P.shape[0], dtype=bool)

    def record(key, text, gap, mask):
        if not mask.any():
            return
        g = np.where(mask, gap, np.inf)
        i = int(np.argmin(g))
        prev = collisions.get(key)
        n_pos = int(mask.sum())
        if prev is None or g[i] < prev["gap_bins"]:
            collisions[key] = {"positions": n_pos + (prev["positions"] if prev else 0), "gap_bins": float(g[i]),
                               "at_m": P[i].copy(), "text": text}
        else:
            prev["positions"] += n_pos
        hit[mask] = True

    for u in comps:
        if not u[4]:
            continue
        ku = u[0]
        seen_u = any_vis[:, ku]
        if not seen_u.any():
            continue
        for o in comps:
            if o is u:
                continue
            if o[1] == u[1]:  # the channel's own harmonic on the same position is coherent (the planner's rule)
                d_own = np.abs(wrap(np.asarray((o[3] - u[3]) * u[2])))
                if d_own <= 0.02 * bin_hz:
                    continue
            mask = together[:, ku, o[0]] if o[0] != ku else seen_u
            if not mask.any():
                continue
            gap = (np.abs(wrap(pos[u] - pos[o])) - 2 * half - guard) / bin_hz
            bad = mask & (gap < 0)
            record(f"{_name(u[1], u[3])} / {_name(o[1], o[3])}",
                   f"{_name(u[1], u[3])} meets {_name(o[1], o[3])}", gap + guard_bins, bad)
        gap_c = (np.abs(wrap(pos[u] - clutter_c)) - half - clutter_h - guard) / bin_hz
        record(f"{_name(u[1], u[3])} / DC-clutter", f"{_name(u[1], u[3])} meets the DC/clutter zone "
               f"(0…{r_clutter:g} m)", gap_c + guard_bins, seen_u & (gap_c < 0))
        gap_n = (np.abs(wrap(pos[u] - 0.5 * fs)) - half - guard) / bin_hz
        record(f"{_name(u[1], u[3])} / Nyquist", f"{_name(u[1], u[3])} meets Nyquist", gap_n + guard_bins,
               seen_u & (gap_n < 0))
    N = max(P.shape[0], 1)
    return SitePlanReport(positions=int(P.shape[0]), step_m=float(step_m), headings_deg=headings,
                          volume_m=np.asarray(volume_m, dtype=float), covered=float((count_best >= 1).sum() / N),
                          multi=float((count_best >= 2).sum() / N),
                          visible={ids[k]: float(any_vis[:, k].sum() / N) for k in range(K)}, together=tog,
                          never_together=never, largest_set=largest, collisions=collisions,
                          collision_positions=int(hit.sum()))
