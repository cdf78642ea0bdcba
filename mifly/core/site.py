"""A site: several frequency-coded anchors placed in one site frame (hw_docs/site.md). Pure: the record, its
checks, and the document form the site file (YAML, ``version: 1``) holds — reading and writing the file is the
caller's (the CLI's) business.

Conventions (hw_docs/frames.md §2 and hw_docs/site.md §1):

* the **site frame** ``s`` is right-handed with ``z_s`` up (against gravity); its origin and horizontal axes are the
  surveyor's choice (a corner of the hall, the first anchor, a total-station set-up);
* every anchor's frame ``a`` has ``z_a`` up by definition, so an anchor's orientation in the site is one angle:
  ``yaw_deg``, the counter-clockwise angle (seen from above) from ``x_s`` to ``x_a``:
  ``R_site_from_anchor = Rz(yaw)``; ``p^s = R_site_from_anchor · p^a + position_m``;
* ``heading_deg`` (optional): compass heading of the site's ``+y`` axis (what ODOMETRY's LOCAL_FRD is turned by).

The checks refuse, naming the anchor and the field: duplicate ids, duplicate or colliding modulation frequencies
(every channel of every anchor against every other, with the frequency planner's spectrum model:
:func:`anchor_fw.planner.check_frequencies`), a frequency the radars' chirp cannot resolve, a rotation that is not
one (or not level), two anchors closer than :data:`MIN_ANCHOR_SEPARATION_M`, non-finite or negative σ.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field

import numpy as np

__all__ = ["SITE_FILE_VERSION", "MIN_ANCHOR_SEPARATION_M", "SiteAnchor", "Site", "SiteError", "site_from_document",
           "site_document", "check_site_frequencies"]

SITE_FILE_VERSION = 1
#: Two anchors closer than this (m) are refused: two entries for one anchor, or a survey typo.
MIN_ANCHOR_SEPARATION_M = 0.1
#: A given ``R_site_from_anchor`` whose z axis is further than this from the site's up axis is refused, degrees.
MAX_TILT_DEG = 1.0
_ID = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,31}$")
_TOP_FIELDS = ("version", "site_frame", "heading_deg", "anchors", "provenance")
_ANCHOR_FIELDS = ("id", "f_h_hz", "f_v_hz", "position_m", "yaw_deg", "R_site_from_anchor", "sigma", "source")
_SIGMA_FIELDS = ("position_m", "yaw_deg")
_SOURCES = ("surveyed", "solved")


class SiteError(ValueError):
    """A site that cannot be used; the message names the file (when known), the anchor and the field."""


@dataclass(frozen=True, eq=False)
class SiteAnchor:
    """One anchor of a site.

    Attributes:
        id: a short name (letters, digits, ``_ . -``; at most 32 characters).
        f_h_hz, f_v_hz: its H and V modulation frequencies, Hz.
        position_m: (3,) its phase centre in the site frame, m.
        yaw_deg: its orientation, degrees (module docstring).
        sigma_position_m: (3,) 1-σ of ``position_m`` per site axis, m.
        sigma_yaw_deg: 1-σ of ``yaw_deg``, degrees.
        source: "surveyed" or "solved".
    """

    id: str
    f_h_hz: float
    f_v_hz: float
    position_m: np.ndarray
    yaw_deg: float
    sigma_position_m: np.ndarray
    sigma_yaw_deg: float
    source: str = "surveyed"

    @property
    def R_site_from_anchor(self) -> np.ndarray:
        """(3, 3) ``Rz(yaw)``: anchor-frame coordinates → site-frame coordinates."""
        c, s = math.cos(math.radians(self.yaw_deg)), math.sin(math.radians(self.yaw_deg))
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    def to_site(self, p_anchor_m) -> np.ndarray:
        """Anchor-frame points ``(..., 3)`` → site frame ``(..., 3)``, m."""
        return np.asarray(p_anchor_m, dtype=float) @ self.R_site_from_anchor.T + self.position_m

    def to_anchor(self, p_site_m) -> np.ndarray:
        """Site-frame points ``(..., 3)`` → this anchor's frame ``(..., 3)``, m."""
        return (np.asarray(p_site_m, dtype=float) - self.position_m) @ self.R_site_from_anchor


@dataclass(frozen=True, eq=False)
class Site:
    """The anchors of one site (at least one), with the site frame's description and heading.

    Attributes:
        anchors: tuple of :class:`SiteAnchor`, in file order.
        site_frame: the surveyor's description of the site frame (origin, axes), free text.
        heading_deg: compass heading of the site's +y axis, degrees, or None.
        provenance: free mapping (survey date, instrument, solve residuals).
    """

    anchors: tuple
    site_frame: str = ""
    heading_deg: float | None = None
    provenance: dict = field(default_factory=dict)

    def anchor(self, anchor_id: str) -> SiteAnchor:
        for a in self.anchors:
            if a.id == anchor_id:
                return a
        raise KeyError(anchor_id)

    def separations_m(self) -> np.ndarray:
        """(n, n) distances between the anchors' phase centres, m."""
        p = np.stack([a.position_m for a in self.anchors])
        return np.linalg.norm(p[:, None, :] - p[None, :, :], axis=-1)



#: The farthest range a site's frequencies are planned and checked for by default (``mifly anchor plan``'s), m: a
#: live run searches its anchors up to here when no localizer configuration says otherwise.
PLANNED_MAX_RANGE_M = 5.0


def _fail(where: str, field_name: str, msg: str):
    raise SiteError(f"{where}: {field_name}: {msg}")


def _number(v, where: str, name: str, *, lo: float | None = None, lo_open: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)):
        _fail(where, name, f"must be a number, got {v!r}")
    v = float(v)
    if not math.isfinite(v):
        _fail(where, name, f"must be finite, got {v!r}")
    if lo is not None and (v <= lo if lo_open else v < lo):
        _fail(where, name, f"must be {'>' if lo_open else '≥'} {lo:g}, got {v:g}")
    return v


def _vector(v, where: str, name: str, n: int = 3, lo: float | None = None) -> np.ndarray:
    if not isinstance(v, (list, tuple)) or len(v) != n:
        _fail(where, name, f"must be a list of {n} numbers, got {v!r}")
    return np.array([_number(x, where, f"{name}[{i}]", lo=lo) for i, x in enumerate(v)])


def _yaw_from_matrix(R, where: str, name: str) -> float:
    if not isinstance(R, (list, tuple)) or len(R) != 3 or not all(isinstance(r, (list, tuple)) and len(r) == 3
                                                                  for r in R):
        _fail(where, name, f"must be a 3×3 list of rows, got {R!r}")
    M = np.array([[_number(x, where, f"{name}[{i}][{j}]") for j, x in enumerate(r)] for i, r in enumerate(R)])
    if np.abs(M @ M.T - np.eye(3)).max() > 1e-6 or np.linalg.det(M) < 0:
        _fail(where, name, "is not a rotation (rows must be orthonormal with determinant +1)")
    tilt = math.degrees(math.acos(min(1.0, max(-1.0, float(M[2, 2])))))
    if tilt > MAX_TILT_DEG:
        _fail(where, name, f"tilts the anchor's z axis {tilt:.1f}° from the site's up axis (an anchor frame is level "
                           f"by definition, z up: give its yaw_deg)")
    return math.degrees(math.atan2(M[1, 0], M[0, 0]))


def site_from_document(doc, where: str = "site") -> Site:
    """Validate a parsed site document (a mapping) and return the :class:`Site`; raises :class:`SiteError` naming
    ``where``, the anchor and the field. Frequencies are checked for duplicates here; their spectral collisions
    against the radars' chirp by :func:`check_site_frequencies`."""
    if not isinstance(doc, dict):
        raise SiteError(f"{where}: not a site file (expected a mapping with 'version: {SITE_FILE_VERSION}' and "
                        "'anchors')")
    unknown = sorted(set(map(str, doc)) - set(_TOP_FIELDS))
    if unknown:
        _fail(where, unknown[0], f"unknown field (allowed: {', '.join(_TOP_FIELDS)})")
    if "version" not in doc:
        _fail(where, "version", "missing")
    if doc["version"] != SITE_FILE_VERSION or isinstance(doc["version"], bool):
        _fail(where, "version", f"unsupported version {doc['version']!r} (this tool reads version "
                                f"{SITE_FILE_VERSION})")
    frame = doc.get("site_frame", "")
    if frame is None:
        frame = ""
    if not isinstance(frame, str):
        _fail(where, "site_frame", "must be text (the site frame's origin and axes, in words)")
    heading = doc.get("heading_deg")
    if heading is not None:
        heading = _number(heading, where, "heading_deg")
        if not -360.0 <= heading <= 360.0:
            _fail(where, "heading_deg", f"must be within [-360, 360], got {heading:g}")
    prov = doc.get("provenance") or {}
    if not isinstance(prov, dict):
        _fail(where, "provenance", "must be a mapping")
    items = doc.get("anchors")
    if not isinstance(items, list) or not items:
        _fail(where, "anchors", "missing or not a non-empty list of anchors")
    anchors, seen_ids, seen_f = [], {}, {}
    for i, a in enumerate(items):
        base = f"anchors[{i}]"
        if not isinstance(a, dict):
            _fail(where, base, "must be a mapping")
        aid = a.get("id")
        if isinstance(aid, (int, np.integer)) and not isinstance(aid, bool):
            aid = str(aid)
        if not isinstance(aid, str) or not _ID.match(aid):
            _fail(where, f"{base}.id", f"must be a short name (letters, digits, _ . -; at most 32), got {aid!r}")
        label = f"anchor {aid}"
        if aid in seen_ids:
            _fail(where, f"{label}.id", f"duplicate: anchors[{seen_ids[aid]}] has the same id")
        seen_ids[aid] = i
        extra = sorted(set(map(str, a)) - set(_ANCHOR_FIELDS))
        if extra:
            _fail(where, f"{label}.{extra[0]}", f"unknown field (allowed: {', '.join(_ANCHOR_FIELDS)})")
        f = {}
        for key in ("f_h_hz", "f_v_hz"):
            if key not in a:
                _fail(where, f"{label}.{key}", "missing")
            f[key] = _number(a[key], where, f"{label}.{key}", lo=0.0, lo_open=True)
            other = seen_f.get(round(f[key], 3))
            if other is not None:
                _fail(where, f"{label}.{key}", f"{f[key]:g} Hz is already used by {other}: every channel of every "
                                               "anchor needs its own frequency")
            seen_f[round(f[key], 3)] = f"anchor {aid} {key}"
        if "position_m" not in a:
            _fail(where, f"{label}.position_m", "missing")
        pos = _vector(a["position_m"], where, f"{label}.position_m")
        has_yaw, has_R = "yaw_deg" in a, "R_site_from_anchor" in a
        if has_yaw == has_R:
            _fail(where, f"{label}.yaw_deg", "give exactly one of yaw_deg and R_site_from_anchor")
        yaw = _number(a["yaw_deg"], where, f"{label}.yaw_deg") if has_yaw else \
            _yaw_from_matrix(a["R_site_from_anchor"], where, f"{label}.R_site_from_anchor")
        if not -360.0 <= yaw <= 360.0:
            _fail(where, f"{label}.yaw_deg", f"must be within [-360, 360], got {yaw:g}")
        sig = a.get("sigma")
        if not isinstance(sig, dict):
            _fail(where, f"{label}.sigma", "missing or not a mapping with position_m and yaw_deg (1-σ)")
        extra = sorted(set(map(str, sig)) - set(_SIGMA_FIELDS))
        if extra:
            _fail(where, f"{label}.sigma.{extra[0]}", f"unknown field (allowed: {', '.join(_SIGMA_FIELDS)})")
        for key in _SIGMA_FIELDS:
            if key not in sig:
                _fail(where, f"{label}.sigma.{key}", "missing")
        sp = sig["position_m"]
        sp = _vector(sp, where, f"{label}.sigma.position_m", lo=0.0) if isinstance(sp, (list, tuple)) else \
            np.full(3, _number(sp, where, f"{label}.sigma.position_m", lo=0.0))
        sy = _number(sig["yaw_deg"], where, f"{label}.sigma.yaw_deg", lo=0.0)
        src = a.get("source", "surveyed")
        if src not in _SOURCES:
            _fail(where, f"{label}.source", f"must be one of {', '.join(_SOURCES)}, got {src!r}")
        anchors.append(SiteAnchor(id=aid, f_h_hz=f["f_h_hz"], f_v_hz=f["f_v_hz"], position_m=pos, yaw_deg=yaw,
                                  sigma_position_m=sp, sigma_yaw_deg=sy, source=src))
    site = Site(anchors=tuple(anchors), site_frame=frame, heading_deg=heading, provenance=prov)
    if len(anchors) > 1:
        d = site.separations_m()
        np.fill_diagonal(d, np.inf)
        i, j = np.unravel_index(int(np.argmin(d)), d.shape)
        if d[i, j] < MIN_ANCHOR_SEPARATION_M:
            _fail(where, f"anchor {anchors[max(i, j)].id}.position_m",
                  f"{d[i, j]:.3f} m from anchor {anchors[min(i, j)].id} (at least {MIN_ANCHOR_SEPARATION_M:g} m "
                  "apart: two entries for one anchor, or a survey typo?)")
    return site


def check_site_frequencies(site: Site, radar=None, *, max_range_m: float = PLANNED_MAX_RANGE_M, where: str = "site",
                           **planner_options) -> None:
    """Refuse (:class:`SiteError`) a site whose anchors' frequencies collide or that the radars' chirp ``radar``
    (a ``radar_hal.config.ChirpConfig``; None: the planner's default) cannot resolve up to ``max_range_m``: every
    anchor against all the others, with the planner's model (``planner_options`` as
    :func:`anchor_fw.planner.check_frequencies` takes them). The message names the anchor and its problem."""
    from anchor_fw.planner import check_frequencies

    for k, a in enumerate(site.anchors):
        others = [(b.f_h_hz, b.f_v_hz) for j, b in enumerate(site.anchors) if j != k]
        problems = check_frequencies(a.f_h_hz, a.f_v_hz, radar, max_range_m=max_range_m, other_anchors=others,
                                     **planner_options)
        if problems:
            # the planner numbers the others "anchor 1, 2, …" in the order given: name them by id
            ids = [b.id for j, b in enumerate(site.anchors) if j != k]
            text = problems[0]
            for n in range(len(ids), 0, -1):
                text = text.replace(f"anchor {n} ", f"anchor {ids[n - 1]} ")
            more = f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
            field_name = "f_v_hz" if text.startswith("V ") else "f_h_hz"
            _fail(where, f"anchor {a.id}.{field_name}", text + more)


def site_document(site: Site) -> dict:
    """The site file's document (``version: 1``) for ``site``: plain lists and numbers, YAML-ready."""
    doc = {"version": SITE_FILE_VERSION, "site_frame": site.site_frame, "heading_deg": site.heading_deg,
           "anchors": [{"id": a.id, "f_h_hz": float(a.f_h_hz), "f_v_hz": float(a.f_v_hz),
                        "position_m": [float(v) for v in a.position_m], "yaw_deg": float(a.yaw_deg),
                        "sigma": {"position_m": [float(v) for v in a.sigma_position_m],
                                  "yaw_deg": float(a.sigma_yaw_deg)},
                        "source": a.source} for a in site.anchors]}
    if site.provenance:
        doc["provenance"] = dict(site.provenance)
    return doc
