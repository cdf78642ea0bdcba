"""One or several flights evaluated against motion capture, in the paper's Table I layout.

Each flight (a poses track and a mocap track) is aligned on its own (:func:`mifly.offline.eval.align.align`); the mocap
truth is brought into the anchor frame, ``p_true^a = (R_a^m)^T (p_rb^m + R_rb^m l^rb − t_a^m)``,
``R_true^a = (R_a^m)^T R_rb^m R_df^rb``, and compared with every fix that has a tracked mocap sample around its
instant. Aggregated figures are percentiles over the concatenation of every flight's fixes (as the paper pools
its flights).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mifly.offline.eval.align import Alignment, align
from mifly.offline.eval.time_offset import MocapInterpolator
from mifly.offline.eval.transforms import RigidTransform
from mifly.offline.eval.mocap import MocapTrack
from mifly.offline.eval.poses import PoseTrack
from mifly.offline.error_stats import AXES, anchor_off_boresight_rad, percentile_table, pose_errors
from mifly.core.frames import quat_to_matrix

__all__ = ["FlightResult", "Evaluation", "evaluate_flight", "evaluate", "UP_TILT_WARN_DEG"]

#: Warn when the estimated anchor "up" (z_a) is further than this from the declared mocap up axis.
UP_TILT_WARN_DEG = 10.0
#: Plausibility bounds checked before any alignment (wrong units otherwise end in "no time offset found"): MiFly's
#: poses are within this many metres of the anchor (the radars see it to about 10 m) ...
MAX_POSE_RANGE_M = 50.0
#: ... a motion-capture volume's coordinates within this many metres of its origin ...
MAX_MOCAP_COORD_M = 200.0
#: ... the drone's reference point within this many metres of the rigid body's pivot ...
MAX_LEVER_ARM_M = 2.0
#: ... and the poses and the motion capture move over extents within this factor of each other; a pose comes at
#: least every this many seconds (the radars' frame interval is at most a second) and a mocap sample too.
MAX_EXTENT_RATIO = 100.0
MAX_POSE_STEP_S = 2.0
MAX_MOCAP_STEP_S = 1.0


def check_plausible(poses: PoseTrack, mocap: MocapTrack, lever_arm_m=None) -> None:
    """ValueError saying what looks wrong when the poses, the motion capture or the lever arm are off by a unit
    (millimetres read as metres, ×1000) or otherwise implausible; checked before the alignment."""
    p = poses.position_m[poses.fix]
    r = float(np.median(np.linalg.norm(p, axis=1))) if len(p) else 0.0
    if r > MAX_POSE_RANGE_M:
        raise ValueError(f"the poses are {r:.4g} m from the anchor (median): MiFly's fixes are within "
                         f"{MAX_POSE_RANGE_M:g} m; are they in millimetres? (the poses CSV is in metres)")
    m = mocap.position_m
    c = float(np.median(np.max(np.abs(m), axis=1))) if len(m) else 0.0
    if c > MAX_MOCAP_COORD_M:
        raise ValueError(f"the motion-capture positions are {c:.4g} m from its origin (median): a "
                         f"capture volume is within {MAX_MOCAP_COORD_M:g} m; are they in millimetres? (Motive's "
                         "'Length Units' line says which; TUM files are in metres)")
    if lever_arm_m is not None:
        arm = float(np.linalg.norm(np.asarray(lever_arm_m, dtype=float)))
        if not np.isfinite(arm) or arm > MAX_LEVER_ARM_M:
            raise ValueError(f"the lever arm is {arm:.4g} m long: the drone's reference point is within "
                             f"{MAX_LEVER_ARM_M:g} m of the rigid body's pivot; is it in millimetres?")
    if len(poses.t_s) >= 3:
        step = float(np.median(np.diff(poses.t_s)))
        if step > MAX_POSE_STEP_S:
            raise ValueError(f"the poses are {step:.4g} s apart (median): MiFly makes one every 11–1000 ms; are "
                             "their times in milliseconds? (t_s is in seconds)")
    if len(mocap.t_s) >= 3:
        step = float(np.median(np.diff(mocap.t_s)))
        if step > MAX_MOCAP_STEP_S:
            raise ValueError(f"the motion-capture samples are {step:.4g} s apart (median): a capture runs at tens "
                             "to hundreds of hertz; are its times in milliseconds? (Motive's 'Time (Seconds)' "
                             "column and TUM's first column are in seconds)")
    if len(p) >= 2 and len(m) >= 2:
        ep = float(np.linalg.norm(np.ptp(p, axis=0)))
        em = float(np.linalg.norm(np.ptp(m, axis=0)))
        if min(ep, em) > 1e-3 and max(ep / em, em / ep) > MAX_EXTENT_RATIO:
            raise ValueError(f"the poses move over {ep:.4g} m but the motion capture over {em:.4g} m "
                             f"(×{max(ep / em, em / ep):.0f}): their units differ (millimetres and metres?)")


@dataclass
class FlightResult:
    """One flight's evaluation.

    Attributes:
        name: label (the poses file's name).
        poses_source, mocap_source, rigid_body: where the data came from.
        pairs: pose rows (radar frame pairs); fixes: rows with a fix; evaluated: fixes with mocap truth.
        alignment: time offset and transforms with their σ.
        rows: (n,) indices of the evaluated fixes among the poses rows; t_s: (n,) their poses-clock times;
            position_m, truth_m: (n, 3) MiFly's and the mocap's positions, anchor frame (site frame for a flight
            over a site: ``frame``), m.
        errors: axis → (n,) absolute errors (m; degrees for roll, pitch, yaw), :func:`mifly.offline.error_stats.pose_errors`.
        range_m: (n,) true range to the anchor; off_boresight_deg: (n,) true anchor angle off the body y axis.
        truth_path_m: (K, 3) the mocap trajectory over the flight, anchor frame (for the top view).
        nofix_t_s: times of the no-fix rows; mocap_missing: mocap samples skipped (not tracked).
        warnings: sanity-check messages (e.g. the anchor's up axis far from the mocap's).
        frame: "anchor", or "site" for a flight over several anchors (the poses' and ``anchor_in_mocap``'s frame
            is then the site frame; ``range_m`` and ``off_boresight_deg`` are to the site's origin).
        anchor_sets: (n,) per evaluated fix of a site flight, the anchors it fused ("A0+A1"); empty otherwise.
    """

    name: str
    poses_source: str
    mocap_source: str
    rigid_body: str
    pairs: int
    fixes: int
    evaluated: int
    alignment: Alignment
    rows: np.ndarray
    t_s: np.ndarray
    position_m: np.ndarray
    truth_m: np.ndarray
    errors: dict
    range_m: np.ndarray
    off_boresight_deg: np.ndarray
    truth_path_m: np.ndarray
    nofix_t_s: np.ndarray
    mocap_missing: int = 0
    warnings: list = field(default_factory=list)
    frame: str = "anchor"
    anchor_sets: tuple = ()

    @property
    def availability(self) -> float:
        return self.fixes / self.pairs if self.pairs else 0.0

    def by_anchors(self) -> dict:
        """For a site flight: {anchor set "A0+A1": {"fixes", "p50_m", "p90_m"}} of the 3D error of the evaluated
        fixes each set gave (empty for a single anchor)."""
        return _by_anchors(self.anchor_sets, self.errors["3d"]) if self.anchor_sets else {}

    @property
    def table(self) -> dict:
        return percentile_table(self.errors)

    def to_json(self) -> dict:
        a = self.alignment
        return {"name": self.name, "poses": self.poses_source, "mocap": self.mocap_source,
                "rigid_body": self.rigid_body, "pairs": self.pairs, "fixes": self.fixes,
                "evaluated": self.evaluated, "availability": self.availability,
                "time_offset_s": a.time_offset_s, "time_offset_sigma_s": a.time_offset_sigma_s,
                "alignment": a.to_json(), "errors": self.table, "mocap_missing": self.mocap_missing,
                "warnings": list(self.warnings), **self._site_json()}

    def _site_json(self) -> dict:
        return {"frame": "site", "by_anchors": self.by_anchors()} if self.frame == "site" else {}


def _by_anchors(sets, err_3d) -> dict:
    out = {}
    sets = np.asarray(sets, dtype=object)
    for k in sorted(set(sets.tolist())):
        e = np.asarray(err_3d)[sets == k]
        out[k] = {"fixes": int(e.size), "p50_m": float(np.percentile(e, 50)), "p90_m": float(np.percentile(e, 90))}
    return out


def _truth(interp: MocapInterpolator, a: Alignment, t_s: np.ndarray):
    """Mocap truth in the anchor frame at poses times ``t_s``: ``(ok (n,), p (k, 3), R (k, 3, 3))``."""
    ok = interp.valid(t_s - a.time_offset_s)
    pm, qm = interp(t_s[ok] - a.time_offset_s)
    Rm = quat_to_matrix(qm)
    A, B = a.anchor_in_mocap, a.body_in_rigid
    p_ref = pm + np.einsum("nij,j->ni", Rm, B.t_m)
    return ok, (p_ref - A.t_m) @ A.R, np.einsum("ji,njk,kl->nil", A.R, Rm, B.R)


def evaluate_flight(poses: PoseTrack, mocap: MocapTrack, *, time_offset_s: float | None = None,
                    anchor_in_mocap: RigidTransform | None = None, body_in_rigid: RigidTransform | None = None,
                    body_rotation=None, lever_arm_m=None, estimate_lever_arm: bool = False,
                    max_offset_s: float = 60.0, name: str | None = None) -> FlightResult:
    """Align one flight and compute its errors.

    Args:
        poses, mocap: the flight's poses and the rigid body's mocap track.
        time_offset_s: given τ (``t_poses = t_mocap + τ``), or None to estimate.
        anchor_in_mocap: the anchor's pose in the mocap frame, or None to estimate.
        body_in_rigid: the body frame's pose in the rigid-body frame (rotation and lever arm), or None: then the
            rotation is ``body_rotation`` (3, 3) or estimated, and the lever arm is ``lever_arm_m`` (default zero:
            the rigid body's pivot at the drone's reference point), or estimated when ``estimate_lever_arm``.
    Raises:
        AlignmentError (a ValueError) when the flight cannot be aligned.
    """
    if not isinstance(poses, PoseTrack) or not isinstance(mocap, MocapTrack):
        raise ValueError("evaluate_flight needs a PoseTrack and a MocapTrack")
    if len(mocap) < 2:
        raise ValueError(f"{mocap.source}: fewer than 2 tracked motion-capture samples")
    fix = poses.fix
    if fix.sum() == 0:
        raise ValueError(f"{poses.source}: no fixes to evaluate")
    if body_in_rigid is not None:
        body_rotation, lever = body_in_rigid.R, body_in_rigid.t_m
    else:
        lever = None if estimate_lever_arm else (np.zeros(3) if lever_arm_m is None else np.asarray(lever_arm_m))
    check_plausible(poses, mocap, lever)
    interp = MocapInterpolator.of(mocap)
    t, p, q = poses.t_s[fix], poses.position_m[fix], poses.quat_wxyz[fix]
    a = align(t, p, q, interp, time_offset_s=time_offset_s, anchor_in_mocap=anchor_in_mocap,
              body_rotation=body_rotation, lever_arm_m=lever, max_offset_s=max_offset_s)
    ok, p_true, R_true = _truth(interp, a, t)
    R_est = quat_to_matrix(q[ok])
    errors = pose_errors(p[ok], R_est, p_true, R_true)
    span = (interp.t >= t[0] - a.time_offset_s) & (interp.t <= t[-1] - a.time_offset_s)
    path = ((interp.p[span] + np.einsum("nij,j->ni", quat_to_matrix(interp.q[span]), a.body_in_rigid.t_m)
             - a.anchor_in_mocap.t_m) @ a.anchor_in_mocap.R)
    warnings = []
    up = np.eye(3)[1 if mocap.up_axis == "y" else 2]
    tilt = float(np.degrees(np.arccos(np.clip(a.anchor_in_mocap.R[:, 2] @ up, -1.0, 1.0))))
    if tilt > UP_TILT_WARN_DEG:
        warnings.append(f"the anchor's up axis is {tilt:.0f}° from the mocap's {mocap.up_axis} axis: is the "
                        f"mocap frame really {mocap.up_axis.upper()}-up (--mocap-up), is the anchor level?")
    return FlightResult(
        name=name or poses.source, poses_source=poses.source, mocap_source=mocap.source, rigid_body=mocap.name,
        pairs=len(poses), fixes=int(fix.sum()), evaluated=int(ok.sum()), alignment=a,
        rows=np.nonzero(fix)[0][ok], t_s=t[ok], position_m=p[ok],
        truth_m=p_true, errors=errors, range_m=np.linalg.norm(p_true, axis=1),
        off_boresight_deg=np.degrees(anchor_off_boresight_rad(p_true, R_true)), truth_path_m=path,
        nofix_t_s=poses.t_s[~fix], mocap_missing=mocap.missing, warnings=warnings, frame=poses.frame,
        anchor_sets=tuple(np.asarray(poses.anchor_sets, dtype=object)[np.nonzero(fix)[0][ok]].tolist())
        if poses.anchor_sets else ())


@dataclass
class Evaluation:
    """Several flights and their pooled figures."""

    flights: list

    @property
    def pairs(self) -> int:
        return sum(f.pairs for f in self.flights)

    @property
    def availability(self) -> float:
        return sum(f.fixes for f in self.flights) / self.pairs if self.pairs else 0.0

    @property
    def errors(self) -> dict:
        return {k: np.concatenate([f.errors[k] for f in self.flights]) for k in AXES}

    @property
    def table(self) -> dict:
        return percentile_table(self.errors)

    def to_json(self) -> dict:
        """The ``mifly eval --json`` object (hw_docs/evaluation.md §6). Top-level ``time_offset_s`` and
        ``alignment`` are the first flight's; every flight's are under ``flights``."""
        first = self.flights[0]
        return {"units": {"position": "m", "rotation": "deg"}, "pairs": self.pairs,
                "availability": self.availability, "time_offset_s": first.alignment.time_offset_s,
                "alignment": first.alignment.to_json(), "errors": self.table,
                "evaluated": sum(f.evaluated for f in self.flights),
                "time_offset_sigma_s": first.alignment.time_offset_sigma_s,
                "flights": [f.to_json() for f in self.flights],
                "warnings": [w for f in self.flights for w in f.warnings], **self._site_json()}

    def _site_json(self) -> dict:
        """For flights over a site: the frame and the 3D error per anchor set over every flight."""
        site = [f for f in self.flights if f.frame == "site"]
        if not site:
            return {}
        return {"frame": "site" if len(site) == len(self.flights) else "mixed",
                "by_anchors": _by_anchors([s for f in site for s in f.anchor_sets],
                                          np.concatenate([f.errors["3d"] for f in site]))}


def evaluate(pairs, **kw) -> Evaluation:
    """:func:`evaluate_flight` for each ``(PoseTrack, MocapTrack)`` of ``pairs`` (same keyword arguments)."""
    flights = [evaluate_flight(p, m, **kw) for p, m in pairs]
    if not flights:
        raise ValueError("no flights to evaluate")
    return Evaluation(flights)
