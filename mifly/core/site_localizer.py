"""The localizer over several anchors of a site: every anchor searched in every frame pair, one pose in the site frame.

For each anchor of the :class:`~mifly.core.site.Site` a :class:`~mifly.core.localizer.Localizer` at that anchor's
frequencies looks for it in the pair (detection at its stated false-alarm probability, per anchor: with n anchors a
pair's chance of one false detection is about n times it; the other anchors' sidebands are strong tones that its
interferer search models and subtracts, like clutter). Each detection gives a single-anchor fix.

**Why the anchors' yaw does not enter the position.** The attitude comes from the IMU referred to the site frame
(``R_df^s``, via the site's heading), and a single-anchor fix is the anchor's position seen in the body frame,
``p_anch^df``, turned by the attitude: the drone sits at ``p^s = position_m(anchor) − R_df^s p_anch^df``. So each
anchor's localizer is given the site-frame attitude (its "anchor frame" is then the site's axes centred on the
anchor) and its position plus the anchor's surveyed position is the site-frame fix; the anchor's own orientation
shapes only what it can see (its antenna pattern), not where the drone is. Its covariance is the fix's plus the
survey's ``diag(σ_position²)``.

**An honest covariance** (``scatter_window_s``, :func:`scatter_excess`). A single-anchor fix states the noise of its
own frame pair; multipath adds an error the estimator does not model (in the simulated room of the corridor
benchmark, fixes within 20° of boresight have a median NEES of 116 against their stated covariance, χ²(3)'s being
2.37: ``benchmarks/bench_site.py --acceptance``) and which changes from pair to pair as the paths' phases do. Each
anchor's fixes over the last second are fitted with a quadratic in time (the drone's own motion); what their
residuals scatter beyond the stated covariances (the positive part of the difference) is added to every new fix's
covariance, so the fusion weighs the anchors by what they really give.

**Fusion** (``fuse_site_fixes``): covariance-weighted (information) mean of the anchors' site-frame fixes. With
three or more, the set's residual χ² (3(n−1) degrees of freedom) is tested at ``consistency_p``; while it fails, the
anchor whose removal leaves the most consistent rest is rejected (a reflection taken for the anchor, a wrong
frequency or pose in the site file). With two that disagree, the one that agrees with the track is kept; without
one, the pair is a NoFix naming both.

**Barely detected** (``fuse_min_margin``). At the edge of an anchor's cone its detection statistic is barely above
the threshold, where an estimator's errors leave their Cramér–Rao bound and the stated covariance (and even the
scatter's) is too small in the tails. Such a fix (below twice the threshold, H or V) is not fused while another
anchor is detected clearly; alone, it is used. An anchor fused in the last pose stays while above ¾ of that (1.5×),
so the anchor set does not flicker at a cone's edge.

**Consistency over the flight** (``evidence_memory_s``, ``bias_allowance_m``, ``evidence_min_pairs``). One pair's
test cannot see a 30 cm survey error where two anchors overlap at the edges of their cones (each fix is 10–20 cm
uncertain there). Every two anchors seen together therefore accumulate their fixes' difference (information
weighted, forgotten over ``evidence_memory_s``); its mean is tested against its covariance plus both anchors' survey
σ and ``bias_allowance_m`` (what multipath and the fixes at the cones' edges leave that does not average out).
Near the edge of a cone a fix's errors outgrow its covariance, and a dozen such pairs can pass for a survey error of
a correct site: the mean's covariance is scaled by how much the differences scatter about their mean beyond what
they state (their residual χ² per degree of freedom, when above 1) before an anchor is found inconsistent, and
taken as stated before one is found consistent (and confirmed) — neither verdict on the benefit of the doubt.
Beyond the 0.9999 quantile, after ``evidence_min_pairs`` pairs, one of the two is *inconsistent with the site*: the
one also inconsistent with another anchor, or else the one whose partner agrees with a confirmed third, or else the
one farther from the track over those pairs. It is left out of every pose from then on and named (``rejected``, or a
NoFix "anchors inconsistent with the site"), until its fixes agree again.

**Confirmation** (``confirm_within_s``). The anchors of the flight's first pose are *confirmed*; so is every anchor
later found consistent with a confirmed one over ``evidence_min_pairs`` pairs seen together, or taking over (alone)
from a pose at most ``confirm_within_s`` old within the track's reach — by default the closest two anchors' distance
over ``track_speed_m_s``: an entry with another anchor's frequencies puts the drone as far off as two anchors are
apart, beyond the reach of so recent a pose. While a confirmed anchor is in view, an unconfirmed one is compared
with it but not fused ("not fused yet"). An unconfirmed anchor with no confirmed one in view and no recent pose to
take over from gives no pose (NoFix "anchors not confirmed"): a wrong entry — another anchor's frequencies, a moved
anchor — would show nowhere else. So the anchors beyond a faulty one along a corridor are not confirmed either in
that flight, and the NoFix says why.

**The track** (``SiteLocalizer``): the last fused pose, held for ``memory_s``; the drone may have flown up to
``track_speed_m_s · Δt`` since (a hard radius: the part of a difference beyond it is tested against both
covariances). A fused pose that jumps from the track beyond the same χ²(3) quantile is refused (NoFix "pose jumps
from the track", naming the anchors) unless one of its anchors alone agrees with the track; after ``memory_s``
without a pose the next one starts a new track (a re-acquisition). The fused covariance is the information sum's
inverse: it says how many anchors contributed (and which: the fix's ``anchors``). The anchors' errors are treated
as independent (the attitude error they share is small against the survey's).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mifly.core.calibration_record import Calibration
from mifly.core.dsp.spectra import chi2_ppf
from mifly.core.fix import NoFix, PoseFix
from mifly.core.imu import ImuLog
from mifly.core.localizer import Localizer
from mifly.core.localizer_config import LocalizerConfig
from mifly.core.site import Site
from mifly.core.site_settings import SiteSettings
from radar_hal.frame import RadarFrame

__all__ = ["SiteFix", "SiteLocalizer", "fuse_site_fixes", "CHI2_3"]

#: χ²(3) quantiles: P(d² ≤ q) for 3 degrees of freedom.
CHI2_3 = {0.99: 11.345, 0.999: 16.266, 0.9999: 21.108}
#: An anchor fused in the last pose stays in the set while detected at this share of ``fuse_min_margin`` (hysteresis).
KEEP_MARGIN_SHARE = 0.75


@dataclass(frozen=True, eq=False)
class SiteFix(PoseFix):
    """A pose in the site frame from one or more anchors (:class:`~mifly.core.fix.PoseFix` with ``position_m`` and
    ``R_df_a`` in the site frame ``s``; ``anchor_in_body_m`` is that of the first contributing anchor).

    Attributes (besides PoseFix's):
        anchors: ids of the anchors whose fixes were fused, in site order.
        rejected: {anchor id: why its fix was left out} (failed the consistency test).
        per_anchor: {anchor id: its single-anchor PoseFix (site frame) or NoFix}, every anchor of the site.
    """

    anchors: tuple = ()
    rejected: dict = field(default_factory=dict)
    per_anchor: dict = field(default_factory=dict)


def _site_frame_fix(fix: PoseFix, anchor) -> tuple[np.ndarray, np.ndarray]:
    """A single-anchor fix (attitude in the site frame) → ``(position (3,), covariance (3, 3))`` in the site frame."""
    p = np.asarray(fix.position_m, dtype=float) + anchor.position_m
    c = np.asarray(fix.covariance_m2, dtype=float) + np.diag(np.asarray(anchor.sigma_position_m, dtype=float) ** 2)
    return p, c


def _information_mean(ps: list, cs: list) -> tuple[np.ndarray, np.ndarray]:
    infos = [np.linalg.inv(c) for c in cs]
    info = np.sum(infos, axis=0)
    cov = np.linalg.inv(info)
    mean = cov @ np.sum([I @ p for I, p in zip(infos, ps)], axis=0)
    return mean, 0.5 * (cov + cov.T)


def _chi2(ids: list, fixes: dict) -> tuple[float, np.ndarray]:
    """The fused mean of ``ids`` and its residual χ² ``Σ_j (p_j − p̄)ᵀ C_j⁻¹ (p_j − p̄)`` (3(n−1) degrees of freedom)."""
    p, _ = _information_mean([fixes[j][0] for j in ids], [fixes[j][1] for j in ids])
    return float(sum((fixes[j][0] - p) @ np.linalg.solve(fixes[j][1], fixes[j][0] - p) for j in ids)), p


def fuse_site_fixes(fixes: dict, *, consistency_p: float = 0.999, previous: tuple | None = None) -> tuple:
    """Fuse site-frame fixes ``{anchor id: (position (3,), covariance (3, 3))}`` (module docstring).

    With three or more the set's residual χ² is tested against its 3(n−1)-degree quantile at ``consistency_p``;
    while it fails, the anchor whose removal leaves the most consistent set (smallest χ²) is rejected — not simply
    the one farthest from the rest, since two anchors at wide angles can combine into a precise, and wrong, mean.
    ``previous``: ``(position (3,), covariance (3, 3), reach_m)`` of the track (the last fused pose and how far the
    drone may have flown since), or None (used only to choose between two anchors that disagree).

    Returns ``(position (3,), covariance (3, 3), used ids (tuple), rejected {id: reason})``; position None when two
    anchors disagree and nothing tells which is right (``rejected`` then names both).
    """
    if consistency_p not in CHI2_3:
        raise ValueError(f"consistency_p must be one of {sorted(CHI2_3)}, got {consistency_p!r}")
    ids = list(fixes)
    if not ids:
        raise ValueError("fixes must hold at least one anchor's fix")
    rejected = {}
    while len(ids) >= 3:
        x2, _ = _chi2(ids, fixes)
        limit = chi2_ppf(consistency_p, 3 * (len(ids) - 1))
        if x2 <= limit:
            break
        best = min(ids, key=lambda k: _chi2([j for j in ids if j != k], fixes)[0])
        rest = [j for j in ids if j != best]
        _, pr = _chi2(rest, fixes)
        rejected[best] = (f"disagrees with anchors {', '.join(rest)} by {np.linalg.norm(fixes[best][0] - pr):.3f} m "
                          f"(the {len(ids)} fixes' χ² {x2:.1f} > {limit:.1f}; without it the rest agree best)")
        ids = rest
    q = CHI2_3[consistency_p]
    if len(ids) == 2:
        a, b = ids
        e = fixes[a][0] - fixes[b][0]
        d2 = float(e @ np.linalg.solve(fixes[a][1] + fixes[b][1], e))
        if d2 > q:
            why = f"anchors {a} and {b} disagree by {np.linalg.norm(e):.3f} m (d² {d2:.1f} > {q:.1f})"
            if previous is None:
                return None, None, (), {a: why, b: why}
            da = [_jump_d2(fixes[k][0], fixes[k][1], previous) for k in (a, b)]
            keep = a if da[0] <= da[1] else b
            drop = b if keep == a else a
            if min(da) > q:  # neither agrees with the track either
                return None, None, (), {a: why, b: why}
            rejected[drop] = why + f"; {keep} agrees with the previous pose"
            ids = [keep]
    p, c = _information_mean([fixes[j][0] for j in ids], [fixes[j][1] for j in ids])
    return p, c, tuple(ids), rejected


def _jump_d2(p: np.ndarray, c: np.ndarray, previous: tuple) -> float:
    """Mahalanobis d² of ``p`` from the track ``(position, covariance, reach_m)``: the part of the difference beyond
    the distance ``reach_m`` the drone may have flown, against both covariances."""
    e = p - previous[0]
    n = float(np.linalg.norm(e))
    if n > 0.0:
        e = e * max(0.0, 1.0 - previous[2] / n)
    return float(e @ np.linalg.solve(c + previous[1], e))


def _psd_part(m: np.ndarray) -> np.ndarray:
    """The positive semi-definite part of a symmetric matrix (its negative eigenvalues set to 0)."""
    w, v = np.linalg.eigh(0.5 * (m + m.T))
    return (v * np.clip(w, 0.0, None)) @ v.T


def scatter_excess(history: list, *, min_fixes: int = 6) -> np.ndarray | None:
    """The covariance one anchor's recent fixes show beyond what they state: ``history`` ``[(t_s, position (3,),
    covariance (3, 3))]`` of that anchor's fixes within the window, the newest included. A quadratic in time is
    fitted to the positions (the drone's own motion over the window); the residuals' sample covariance, less the
    fixes' mean stated covariance, positive part, is what the stated covariance leaves out — multipath, whose
    error changes from pair to pair as the paths' phases do, a reflection's wandering pull. None with fewer than
    ``min_fixes`` fixes (the fit leaves too few degrees of freedom)."""
    n = len(history)
    if n < max(int(min_fixes), 4):
        return None
    t = np.array([h[0] for h in history], dtype=float)
    t = t - t[-1]
    span = float(t[-1] - t[0])
    if not span > 0.0:
        return None
    tau = t / span
    A = np.stack([np.ones(n), tau, tau * tau], axis=1)
    P = np.array([h[1] for h in history], dtype=float)
    coef, *_ = np.linalg.lstsq(A, P, rcond=None)
    r = P - A @ coef
    sample = r.T @ r / (n - 3)
    stated = np.mean([h[2] for h in history], axis=0)
    return _psd_part(sample - stated)


@dataclass
class _PairEvidence:
    """What two anchors seen together say about each other over the flight: the information-weighted sum of their
    fixes' differences (forgotten with the evidence memory), how many pairs, and how far each was from the track."""

    info: np.ndarray = field(default_factory=lambda: np.zeros((3, 3)))
    b: np.ndarray = field(default_factory=lambda: np.zeros(3))
    n: float = 0.0
    track: np.ndarray = field(default_factory=lambda: np.zeros(2))  # Σ d² from the track of the first, second
    t_s: float | None = None
    q: float = 0.0  # Σ dᵀ W d (the differences' scatter about their mean, with info and b)

    def add(self, t_s: float, d: np.ndarray, cov: np.ndarray, memory_s: float, track_d2: tuple | None) -> None:
        if self.t_s is not None:
            k = float(np.exp(-max(0.0, t_s - self.t_s) / memory_s))
            self.info, self.b, self.n, self.track = k * self.info, k * self.b, k * self.n, k * self.track
            self.q *= k
        self.t_s = t_s
        w = np.linalg.inv(cov)
        self.info = self.info + w
        self.b = self.b + w @ d
        self.q += float(d @ w @ d)
        self.n += 1.0
        if track_d2 is not None:
            self.track = self.track + np.minimum(np.asarray(track_d2, dtype=float), 1e6)

    def offset(self, systematic: np.ndarray) -> tuple[np.ndarray, float, float]:
        """The mean difference (first − second), its χ² against its covariance plus ``systematic``, and the same
        with the covariance scaled by how much the differences scatter about the mean beyond what they state (their
        residual χ² per degree of freedom, when above 1: edge-of-cone fixes whose errors outgrow their covariance)."""
        cov = np.linalg.inv(self.info)
        mean = cov @ self.b
        x2 = float(mean @ np.linalg.solve(cov + systematic, mean))
        dof = 3.0 * (self.n - 1.0)
        scale = max(1.0, (self.q - float(self.b @ mean)) / dof) if dof >= 3.0 else 1.0
        return mean, x2, x2 if scale == 1.0 else float(mean @ np.linalg.solve(scale * cov + systematic, mean))


class SiteLocalizer:
    """Single-shot poses in the site frame from an H and a V frame and the IMU (module docstring).

    Args:
        radar_configs: {"H": ChirpConfig, "V": ChirpConfig}.
        site: the :class:`~mifly.core.site.Site` (anchor ids, frequencies, surveyed positions with σ).
        calibration: the drone's calibration (as for :class:`~mifly.core.localizer.Localizer`).
        config: the :class:`~mifly.core.localizer_config.LocalizerConfig` every anchor's localizer uses.
        consistency_p: confidence of the consistency test (a key of :data:`CHI2_3`).
        memory_s: the track (the last fused pose) is held this long, s.
        track_speed_m_s: the fastest the drone flies: how far from the track a new pose may be, per second of age.
        scatter_window_s: each anchor's fixes over this long show what its covariance leaves out (0: not used), s.
        evidence_memory_s: what two anchors seen together say about each other is forgotten over this long, s.
        bias_allowance_m: what the mean difference of two anchors' fixes may be without a fault (multipath, the
            cones' edges: what does not average out), m, on top of the survey's σ.
        evidence_min_pairs: pairs seen together before two anchors are found consistent or not.
        fuse_min_margin: a fix whose detection statistic is below this many times its threshold (H or V) is not
            fused while another anchor's is at or above it (¾ of it for an anchor fused in the last pose).
        confirm_within_s: an unconfirmed anchor may take over alone from a pose at most this old, s (None: the
            closest two anchors' distance over ``track_speed_m_s``, at most ``memory_s``).
    """

    def __init__(self, radar_configs: dict, site: Site, calibration: Calibration | None = None,
                 config: LocalizerConfig | None = None, *, consistency_p: float = 0.999, memory_s: float = 5.0,
                 track_speed_m_s: float = 2.0, scatter_window_s: float = 1.0, evidence_memory_s: float = 30.0,
                 bias_allowance_m: float = 0.05, evidence_min_pairs: int = 5, confirm_within_s: float | None = None,
                 fuse_min_margin: float = 2.0):
        if not isinstance(site, Site):
            raise ValueError(f"site must be a mifly.core.site.Site, got {type(site).__name__}")
        #: the parameters as given (confirm_within_s None: derived from the site) — what a recording keeps
        self.settings = SiteSettings(consistency_p=consistency_p, memory_s=memory_s, track_speed_m_s=track_speed_m_s,
                                     scatter_window_s=scatter_window_s, evidence_memory_s=evidence_memory_s,
                                     bias_allowance_m=bias_allowance_m, evidence_min_pairs=evidence_min_pairs,
                                     confirm_within_s=confirm_within_s, fuse_min_margin=fuse_min_margin).validate()
        self.site = site
        self.consistency_p, self.memory_s = consistency_p, float(memory_s)
        self.track_speed_m_s = float(track_speed_m_s)
        self.scatter_window_s = float(scatter_window_s)
        self.evidence_memory_s, self.bias_allowance_m = float(evidence_memory_s), float(bias_allowance_m)
        self.evidence_min_pairs = int(evidence_min_pairs)
        self.fuse_min_margin = float(fuse_min_margin)
        # a wrong frequency puts the drone where another anchor's fix would: as far off as two anchors are apart; a
        # take-over refutes it while the track's reach is shorter than the closest two (SiteSettings)
        self.confirm_within_s = self.settings.confirm_within_for(site)
        self.localizers = {a.id: Localizer(radar_configs, {"H": a.f_h_hz, "V": a.f_v_hz}, calibration, config)
                           for a in site.anchors}
        self._previous: tuple | None = None  # (t_s, position, covariance) of the last fused pose
        self._history: dict = {a.id: [] for a in site.anchors}  # recent (t, position, covariance) per anchor
        self._evidence: dict = {}  # {(id, id) in site order: _PairEvidence}
        self._last_used: set = set()  # the anchors of the last pose
        #: {anchor id: why it is left out} — anchors whose fixes disagree with the others' over many pairs
        self.inconsistent: dict = {}
        #: {anchor id: how it was confirmed} — the anchors of the flight's first pose, and every anchor since found
        #: consistent with a confirmed one (seen together, or taking over from a pose at most confirm_within_s old)
        self.confirmed: dict = {}
        #: {anchor id: single-anchor PoseFix (site frame) or NoFix} of the last pair, whatever its outcome
        self.last_per_anchor: dict = {}
        #: {anchor id: its localizer's own PoseFix or NoFix} of the last pair: the position relative to the anchor,
        #: site axes, without the survey's σ (what mifly.core.site_survey solves from)
        self.last_singles: dict = {}

    @classmethod
    def with_settings(cls, radar_configs: dict, site: Site, calibration: Calibration | None = None,
                      config: LocalizerConfig | None = None, settings: SiteSettings | None = None) -> "SiteLocalizer":
        """The localizer with the parameters of ``settings`` (a :class:`~mifly.core.site_settings.SiteSettings`;
        None: the defaults)."""
        return cls(radar_configs, site, calibration, config, **(settings or SiteSettings()).kwargs())

    @property
    def config(self) -> LocalizerConfig:
        return next(iter(self.localizers.values())).config

    @property
    def calibration(self) -> Calibration:
        return next(iter(self.localizers.values())).calibration

    def _honest(self, anchor_id: str, t_s: float, p: np.ndarray, c_fix: np.ndarray) -> np.ndarray:
        """The fix's covariance plus what this anchor's recent fixes scatter beyond their stated covariance
        (:func:`scatter_excess` over ``scatter_window_s``); the fix joins the anchor's history."""
        h = [e for e in self._history[anchor_id] if 0.0 < t_s - e[0] <= self.scatter_window_s]
        h.append((t_s, p, c_fix))
        self._history[anchor_id] = h
        q = scatter_excess(h) if self.scatter_window_s > 0 else None
        return c_fix if q is None else c_fix + q

    def _weigh_evidence(self, t_s: float, fixes: dict, prev: tuple | None) -> None:
        """Every two anchors seen together add their fixes' difference to their evidence; then every pair of anchors
        whose mean difference exceeds its covariance plus the survey's σ and ``bias_allowance_m`` (χ² beyond the
        0.9999 quantile, after ``evidence_min_pairs`` pairs) marks one of them inconsistent with the site: the one
        also inconsistent with another anchor, or whose partner agrees with a third, or else the one farther from
        the track over those pairs (``self.inconsistent``, with the reason; an anchor that agrees again is
        restored)."""
        ids = [a.id for a in self.site.anchors if a.id in fixes]
        for i, j in enumerate(ids):
            for k in ids[i + 1:]:
                (pj, cj), (pk, ck) = fixes[j], fixes[k]
                td = None if prev is None else (_jump_d2(pj, cj[1], prev), _jump_d2(pk, ck[1], prev))
                self._evidence.setdefault((j, k), _PairEvidence()).add(t_s, pj - pk, cj[0] + ck[0],
                                                                       self.evidence_memory_s, td)
        bad, good = [], set()
        for (j, k), ev in self._evidence.items():
            if ev.n < self.evidence_min_pairs:
                continue
            sj, sk = (np.asarray(self.site.anchor(x).sigma_position_m, dtype=float) ** 2 for x in (j, k))
            # inconsistent: even with the covariance the differences' own scatter shows; consistent (confirming):
            # at the covariance they state — neither verdict is given on the benefit of the doubt
            mean, x2, x2_scattered = ev.offset(np.diag(sj + sk) + self.bias_allowance_m ** 2 * np.eye(3))
            if x2_scattered > CHI2_3[0.9999]:
                bad.append((j, k, mean, x2_scattered, ev))
            elif x2 <= CHI2_3[0.99]:
                good.update(((j, k), (k, j)))
                for a, b in ((j, k), (k, j)):
                    if a in self.confirmed and b not in self.confirmed:
                        self.confirmed[b] = f"consistent with {a} over {ev.n:.0f} pairs seen together"
        count = {}
        for j, k, *_ in bad:
            count[j], count[k] = count.get(j, 0) + 1, count.get(k, 0) + 1
        vouched = {a for a, _ in good if a in self.confirmed} or {a for a, _ in good}
        found = {}
        for j, k, mean, x2, ev in bad:
            if count[j] != count[k]:
                who = j if count[j] > count[k] else k
            elif (j in vouched) != (k in vouched):
                who = k if j in vouched else j
            else:
                who = j if ev.track[0] > ev.track[1] else k
            other = k if who == j else j
            found.setdefault(who, []).append(f"over {ev.n:.0f} pairs seen together with {other} its fixes sit "
                                             f"{np.linalg.norm(mean):.3f} m from {other}'s (χ² {x2:.1f} > "
                                             f"{CHI2_3[0.9999]:.1f})")
        self.inconsistent = {who: "inconsistent with the site: " + "; ".join(parts) + " — a wrong frequency or "
                             "anchor pose in the site file?" for who, parts in found.items()}

    def fix(self, frame_h: RadarFrame, frame_v: RadarFrame, imu_site: ImuLog) -> SiteFix | NoFix:
        """One site-frame pose from a pair; ``imu_site`` is the attitude ``R_df^s`` (the IMU referred to the site
        frame). NoFix names every anchor searched and why none gave a usable fix."""
        singles, site_fixes, parts = {}, {}, {}
        for a in self.site.anchors:
            out = self.localizers[a.id].fix(frame_h, frame_v, imu_site)
            singles[a.id] = out
            if isinstance(out, PoseFix):
                p, c = _site_frame_fix(out, a)
                c_fix = c - np.diag(np.asarray(a.sigma_position_m, dtype=float) ** 2)
                c_rand = self._honest(a.id, float(out.t_s), p, np.asarray(out.covariance_m2, dtype=float))
                site_fixes[a.id] = (p, c + (c_rand - c_fix))
                parts[a.id] = c_rand
        per_anchor = {}
        for k, v in singles.items():
            if isinstance(v, PoseFix):
                ps, cs = site_fixes[k]
                per_anchor[k] = PoseFix(t_s=v.t_s, position_m=ps, R_df_a=v.R_df_a, rpy_rad=v.rpy_rad,
                                        quat_wxyz=v.quat_wxyz, anchor_in_body_m=v.anchor_in_body_m,
                                        covariance_m2=cs, snr_db=v.snr_db, observations=v.observations,
                                        method=v.method)
            else:
                per_anchor[k] = v
        self.last_per_anchor = per_anchor
        self.last_singles = dict(singles)
        t_fix = next(iter(singles.values())).t_s
        if not site_fixes:
            parts_text = "; ".join(f"{k}: {v.key}" for k, v in singles.items())
            return NoFix(float(t_fix), f"no anchor of the site gave a fix ({parts_text})", None,
                         {k: v.key for k, v in singles.items()}, {k: v.reason for k, v in singles.items()})
        prev = None
        if self._previous is not None and 0.0 < t_fix - self._previous[0] <= self.memory_s:
            # the drone may have flown up to track_speed_m_s·Δt since: a hard radius around the last pose
            prev = (self._previous[1], self._previous[2], self.track_speed_m_s * (t_fix - self._previous[0]))
        margin = {}  # the smaller of H's and V's detection statistic over its threshold; NaN (the baseline): not judged
        for k in site_fixes:
            r = [float(getattr(singles[k].observations.get(n), "detection_ratio", np.nan)) for n in ("H", "V")]
            margin[k] = float("nan") if any(np.isnan(r)) else min(r)
        self._weigh_evidence(float(t_fix), {k: (site_fixes[k][0], (parts[k], site_fixes[k][1]))
                                            for k in site_fixes}, prev)
        left_out = {k: self.inconsistent[k] for k in site_fixes if k in self.inconsistent}
        if len(left_out) == len(site_fixes):
            return NoFix.of(float(t_fix), "pair", "anchors inconsistent with the site",
                            "; ".join(f"{k}: {why}" for k, why in left_out.items()))
        fresh = prev is not None and t_fix - self._previous[0] <= self.confirm_within_s
        if self.confirmed and not fresh and not any(k in self.confirmed for k in site_fixes if k not in left_out):
            # nothing confirmed in view and no recent pose to take over from: an anchor never checked against a
            # confirmed one could be a wrong entry (its frequency, its pose) and nothing would show it
            age = "no pose yet" if self._previous is None else f"the last pose {t_fix - self._previous[0]:.2f} s ago"
            for k in site_fixes:
                left_out.setdefault(k, f"not confirmed: never found consistent with a confirmed anchor "
                                       f"({', '.join(self.confirmed)}), and {age} (more than "
                                       f"{self.confirm_within_s:g} s) to take over from")
            if len(left_out) == len(site_fixes):
                return NoFix.of(float(t_fix), "pair", "anchors not confirmed",
                                "; ".join(f"{k}: {why}" for k, why in left_out.items()))
        if any(k in self.confirmed for k in site_fixes if k not in left_out):
            # a confirmed anchor in view: an unconfirmed one is compared with it (its evidence), not yet fused
            for k in site_fixes:
                if k not in left_out and k not in self.confirmed:
                    n = max((ev.n for (a, b), ev in self._evidence.items() if k in (a, b)
                             and (b if a == k else a) in self.confirmed), default=0.0)
                    left_out[k] = (f"not fused yet: being checked against the confirmed anchors in view "
                                   f"({n:.0f} of {self.evidence_min_pairs} pairs)")
        # a fix detected barely above the threshold (the edge of its anchor's cone) has heavier tails than its
        # covariance: it is not fused with one detected clearly
        # hysteresis: an anchor fused in the last pose stays while above ¾ of the margin (no flicker at the edge)
        need = {k: self.fuse_min_margin * (KEEP_MARGIN_SHARE if k in self._last_used else 1.0)
                for k in site_fixes}
        if any(margin[k] >= self.fuse_min_margin for k in site_fixes if k not in left_out):
            for k in site_fixes:
                if k not in left_out and margin[k] < need[k]:
                    left_out[k] = (f"not fused: detected at {margin[k]:.2f}× its threshold, with an anchor detected "
                                   f"above {self.fuse_min_margin:g}× in view")
        usable = {k: v for k, v in site_fixes.items() if k not in left_out}
        p, c, used, rejected = fuse_site_fixes(usable, consistency_p=self.consistency_p, previous=prev)
        rejected = dict(left_out, **rejected)
        if p is None:
            why = next(iter(rejected.values()))
            return NoFix.of(float(t_fix), "pair", "anchors disagree", why)
        if prev is not None and _jump_d2(p, c, prev) > CHI2_3[self.consistency_p]:
            # the fused pose leaves the track: keep an anchor that agrees with it alone, else refuse the pair
            ok = [k for k in used if _jump_d2(*site_fixes[k], prev) <= CHI2_3[self.consistency_p]]
            if not ok:
                jump = float(np.linalg.norm(p - prev[0]))
                return NoFix.of(float(t_fix), "pair", "pose jumps from the track",
                                f"{jump:.3f} m from the pose {t_fix - self._previous[0]:.3f} s before, with anchors "
                                f"{', '.join(used)} (a wrong frequency or anchor pose in the site file?)")
            for k in used:
                if k not in ok:
                    rejected[k] = f"its fix leaves the track by {np.linalg.norm(site_fixes[k][0] - prev[0]):.3f} m"
            used = tuple(ok)
            p, c = _information_mean([site_fixes[k][0] for k in used], [site_fixes[k][1] for k in used])
        first = singles[used[0]]
        if not self.confirmed:
            self.confirmed = {k: "the flight's first pose" for k in used}
        elif fresh:
            for k in used:
                if k not in self.confirmed:
                    self.confirmed[k] = (f"took over from the pose {t_fix - self._previous[0]:.2f} s before, "
                                         "within its reach")
        self._previous = (float(t_fix), p, c)
        self._last_used = set(used)
        snr = {n: max(float(singles[k].snr_db[n]) for k in used) for n in ("H", "V")}
        return SiteFix(t_s=float(t_fix), position_m=p, R_df_a=first.R_df_a, rpy_rad=first.rpy_rad,
                       quat_wxyz=first.quat_wxyz, anchor_in_body_m=first.anchor_in_body_m, covariance_m2=c,
                       snr_db=snr, observations={k: singles[k].observations for k in used}, method=first.method,
                       anchors=used, rejected=rejected, per_anchor=per_anchor)
