"""The site localizer's settings (:class:`~mifly.core.site_localizer.SiteLocalizer`, hw_docs/site.md §5) as one
record: what ``mifly run --site`` / ``mifly rehearse --site`` fly with, what the flight recording keeps (settings
``site_localizer``) and what ``mifly localize`` rebuilds the live poses with. Pure (no numpy): the command line reads
its defaults and limits without importing the localizer.

Every field is a keyword of ``SiteLocalizer``; :meth:`SiteSettings.validate` is the one check of their values (the
localizer's own). ``confirm_within_s`` None means "derived from the site": the closest two anchors' distance over
``track_speed_m_s``, at most ``memory_s`` (:meth:`SiteSettings.confirm_within_for`); a given one is at most
``memory_s`` too.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields, replace

__all__ = ["SiteSettings", "CONSISTENCY_P", "LIMITS"]

#: the confidences the per-pair consistency test may use (its χ²(3) quantiles are tabulated).
CONSISTENCY_P = (0.99, 0.999, 0.9999)

#: field → (low, high, low excluded, high excluded) for the numbers; ``consistency_p`` is one of
#: :data:`CONSISTENCY_P`, ``evidence_min_pairs`` an integer, ``confirm_within_s`` may also be None.
LIMITS = {"memory_s": (0.0, 10.0, False, True), "track_speed_m_s": (0.0, 100.0, True, False),
          "scatter_window_s": (0.0, 10.0, False, False), "evidence_memory_s": (1.0, 3600.0, False, False),
          "bias_allowance_m": (0.0, 1.0, False, False), "fuse_min_margin": (1.0, 100.0, False, False),
          "confirm_within_s": (0.0, 10.0, False, False), "evidence_min_pairs": (1, 1000, False, False)}


def _range_text(lo, hi, lo_open, hi_open):
    return f"{'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"


@dataclass(frozen=True)
class SiteSettings:
    """The site localizer's parameters (each documented at :class:`~mifly.core.site_localizer.SiteLocalizer`).

    Attributes:
        consistency_p: confidence of the per-pair consistency test and of the track test.
        memory_s: how long the track (the last fused pose) is held, s.
        track_speed_m_s: the fastest the drone flies (how far from the track a pose may be per second of age), m/s.
        scatter_window_s: each anchor's fixes over this long show what its covariance leaves out (0: off), s.
        evidence_memory_s: two anchors' accumulated disagreement is forgotten over this long, s.
        bias_allowance_m: the mean offset two anchors' fixes may show without a fault, beyond the survey's σ, m.
        evidence_min_pairs: pairs seen together before two anchors are judged consistent or not.
        confirm_within_s: an unconfirmed anchor may take over alone from a pose at most this old, s; None: derived
            from the site (:meth:`confirm_within_for`).
        fuse_min_margin: a fix detected below this many times its threshold is not fused while another anchor is
            detected at or above it.
    """

    consistency_p: float = 0.999
    memory_s: float = 5.0
    track_speed_m_s: float = 2.0
    scatter_window_s: float = 1.0
    evidence_memory_s: float = 30.0
    bias_allowance_m: float = 0.05
    evidence_min_pairs: int = 5
    confirm_within_s: float | None = None
    fuse_min_margin: float = 2.0

    def validate(self) -> "SiteSettings":
        """Raise ValueError naming the first field out of its range (:data:`LIMITS`), or ``confirm_within_s`` above
        ``memory_s``; returns self."""
        if self.consistency_p not in CONSISTENCY_P:
            raise ValueError(f"consistency_p must be one of {list(CONSISTENCY_P)}, got {self.consistency_p!r}")
        for name, (lo, hi, lo_open, hi_open) in LIMITS.items():
            v = getattr(self, name)
            if name == "confirm_within_s" and v is None:
                continue
            if name == "evidence_min_pairs":
                if not (isinstance(v, int) and not isinstance(v, bool) and lo <= v <= hi):
                    raise ValueError(f"evidence_min_pairs must be an integer within [{lo}, {hi}], got {v!r}")
                continue
            ok = (isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)
                  and (v > lo if lo_open else v >= lo) and (v < hi if hi_open else v <= hi))
            if not ok:
                raise ValueError(f"{name} must be within {_range_text(lo, hi, lo_open, hi_open)}, got {v!r}")
        if self.confirm_within_s is not None and self.confirm_within_s > self.memory_s:
            raise ValueError(f"confirm_within_s must be at most memory_s ({self.memory_s:g} s: a take-over needs the "
                             f"track, which is held that long), got {self.confirm_within_s!r}")
        return self

    def confirm_within_for(self, site) -> float:
        """The take-over window these settings give for ``site`` (a :class:`~mifly.core.site.Site`), s: the given
        ``confirm_within_s``, else the closest two anchors' distance over ``track_speed_m_s`` (an entry holding
        another anchor's frequencies puts the drone as far off as two anchors are apart: a take-over refutes it
        while the track's reach is shorter than that), at most ``memory_s``."""
        if self.confirm_within_s is not None:
            return float(self.confirm_within_s)
        pos = [[float(c) for c in a.position_m] for a in site.anchors]
        closest = min((math.dist(p, q) for i, p in enumerate(pos) for q in pos[i + 1:]), default=math.inf)
        return min(float(self.memory_s), closest / float(self.track_speed_m_s))

    def kwargs(self) -> dict:
        """The keywords of ``SiteLocalizer`` (every field)."""
        return asdict(self)

    def to_json(self) -> dict:
        """Every field as plain JSON (``confirm_within_s`` null when derived from the site)."""
        return asdict(self)

    @classmethod
    def from_json(cls, doc, where: str = "site_localizer") -> "SiteSettings":
        """The settings of a JSON object (a recording's ``site_localizer``): the fields it holds, the defaults for
        the rest (a recording made before a field existed flew with its default), unknown keys ignored (a later
        version's); validated. None → the defaults. ValueError naming ``where`` and the field."""
        if doc is None:
            return cls()
        if not isinstance(doc, dict):
            raise ValueError(f"{where}: must be an object, got {type(doc).__name__}")
        known = {f.name for f in fields(cls)}
        out = cls(**{k: v for k, v in doc.items() if k in known})
        if isinstance(out.evidence_min_pairs, float) and out.evidence_min_pairs.is_integer():
            out = replace(out, evidence_min_pairs=int(out.evidence_min_pairs))
        try:
            return out.validate()
        except ValueError as exc:
            raise ValueError(f"{where}: {exc}") from None

    def with_(self, **changes) -> "SiteSettings":
        """A copy with the given fields changed (None values are left as they are); validated."""
        return replace(self, **{k: v for k, v in changes.items() if v is not None}).validate()
