"""MiFly's poses as the evaluation's input: the poses CSV of ``mifly localize`` / ``mifly run``.

The CSV's first columns are exactly ``t_s,x_m,y_m,z_m,qw,qx,qy,qz,status`` (anchor frame; body → anchor
quaternion, Hamilton, scalar first; ``status`` = ``fix`` or ``nofix:<reason>``); more columns may follow and are
ignored (format and reader: :mod:`mifly.offline.poses_csv`). :func:`load_poses` is the one entry point; it reads a poses
CSV or a flight recording's fix records (:mod:`mifly.flight_recording`) into a :class:`PoseTrack`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mifly.core.validate import as_finite_array

__all__ = ["PoseTrack", "POSES_COLUMNS", "load_poses", "write_poses", "track_from_records", "PosesFormatError"]

POSES_COLUMNS = ("t_s", "x_m", "y_m", "z_m", "qw", "qx", "qy", "qz", "status")


class PosesFormatError(ValueError):
    """A malformed poses file; the message names the file, line and field."""


@dataclass(frozen=True, eq=False)
class PoseTrack:
    """Every row of a flight's poses output.

    Attributes:
        t_s: (N,) row times (fix instant, localizer host clock), s; strictly increasing over the fixes (a no-fix
            row may carry one frame's stamp, a little before the previous fix's).
        fix: (N,) bool, True where the row is a fix.
        position_m: (N, 3) drone position in the anchor frame, m; NaN on no-fix rows.
        quat_wxyz: (N, 4) body → anchor attitude, scalar first; NaN on no-fix rows.
        reasons: (N,) "" for fixes, the no-fix reason otherwise.
        source: file name, for messages.
        anchor_sets: (N,) for a flight over a site (``mifly run --site``): the anchors each fix fused, "A0+A1"
            ("" on no-fix rows); empty for a single anchor. With them the positions are in the site frame.
    """

    t_s: np.ndarray
    fix: np.ndarray
    position_m: np.ndarray
    quat_wxyz: np.ndarray
    reasons: tuple = ()
    source: str = "<poses>"
    anchor_sets: tuple = ()

    @property
    def frame(self) -> str:
        """"site" for a flight over several anchors (``anchor_sets`` given), else "anchor"."""
        return "site" if self.anchor_sets else "anchor"

    def __post_init__(self):
        t = as_finite_array(self.t_s, "t_s", shape=(None,))
        n = t.shape[0]
        fix = np.asarray(self.fix, dtype=bool)
        if fix.shape != (n,):
            raise ValueError(f"fix must have shape ({n},), got {fix.shape}")
        p = np.asarray(self.position_m, dtype=float)
        q = np.asarray(self.quat_wxyz, dtype=float)
        if p.shape != (n, 3) or q.shape != (n, 4):
            raise ValueError("position_m must be (N, 3) and quat_wxyz (N, 4)")
        as_finite_array(p[fix], "position_m of fixes")
        as_finite_array(q[fix], "quat_wxyz of fixes")
        if self.anchor_sets and len(self.anchor_sets) != n:
            raise ValueError(f"anchor_sets must have one entry per row ({n}), got {len(self.anchor_sets)}")
        object.__setattr__(self, "anchor_sets", tuple(str(a) for a in self.anchor_sets))
        for k, v in (("t_s", t), ("fix", fix), ("position_m", p), ("quat_wxyz", q)):
            object.__setattr__(self, k, v)
        if not self.reasons:
            object.__setattr__(self, "reasons", tuple("" for _ in range(n)))

    def __len__(self) -> int:
        return int(self.t_s.shape[0])

    @property
    def availability(self) -> float:
        """Fraction of rows that are fixes (0 for an empty track)."""
        return float(self.fix.mean()) if len(self) else 0.0


def load_poses(path) -> PoseTrack:
    """Read a flight's poses: a poses CSV (the project's reader, :func:`mifly.offline.poses_csv.read_poses_csv`, then the
    checks of :func:`track_from_records`), or a flight recording (``.mcap``, its fix records)."""
    from mifly.offline.poses_csv import read_poses_csv

    p = Path(path)
    if p.suffix.lower() == ".mcap":
        return _poses_from_recording(p)
    try:
        rows = read_poses_csv(p)
    except UnicodeDecodeError:
        raise PosesFormatError(f"{path}: not a text poses CSV (a flight recording must end in .mcap)") from None
    except ValueError as exc:
        raise PosesFormatError(str(exc)) from None
    return track_from_records(rows, str(path), what="data row")


def write_poses(path, track: PoseTrack) -> int:
    """Write ``track`` as a poses CSV with the project's writer (:func:`mifly.offline.poses_csv.write_poses_csv`)."""
    from mifly.offline.poses_csv import write_poses_csv

    rows = []
    for k in range(len(track)):
        row = {"t_s": float(track.t_s[k])}
        if track.fix[k]:
            row.update(zip(POSES_COLUMNS[1:4], map(float, track.position_m[k])))
            row.update(zip(POSES_COLUMNS[4:8], map(float, track.quat_wxyz[k])))
            row["status"] = "fix"
        else:
            row["status"] = f"nofix:{track.reasons[k]}"
        rows.append(row)
    return write_poses_csv(path, rows)


def track_from_records(records, source: str, what: str = "record") -> PoseTrack:
    """A PoseTrack from fix records: dicts (``{"t_s", "status", "position_m", "quat_wxyz", "reason"}`` as a
    flight recording holds them, or poses-CSV rows ``{"t_s", "x_m" … "qz", "status"}``) or PoseFix / NoFix.

    ``what`` names a record in messages ("record 3", "data row 3").
    """
    from mifly.core.fix import PoseFix

    t, fix, pos, quat, reasons, sets = [], [], [], [], [], []
    last_fix_t = -math.inf
    for k, rec in enumerate(records):
        where = f"{source}: {what} {k + 1}"
        if isinstance(rec, dict):
            status = str(rec.get("status", ""))
            ok = status == "fix"
            if not ok and not status.startswith("nofix"):
                raise PosesFormatError(f"{where}: field status: {status!r} is neither 'fix' nor 'nofix:<reason>'")
            if "position_m" in rec:
                p_, q_ = rec.get("position_m"), rec.get("quat_wxyz")
            else:
                p_ = [rec.get(c) for c in POSES_COLUMNS[1:4]]
                q_ = [rec.get(c) for c in POSES_COLUMNS[4:8]]
            reason = str(rec.get("reason") or (status.split(":", 1)[1] if ":" in status else ""))
            ti = rec.get("t_s")
            used = rec.get("anchors")
        else:
            ok = isinstance(rec, PoseFix)
            p_, q_ = (rec.position_m, rec.quat_wxyz) if ok else (None, None)
            reason = "" if ok else str(getattr(rec, "reason", ""))
            ti = rec.t_s
            used = getattr(rec, "anchors", None)
        if used is not None and not isinstance(used, (list, tuple)):
            raise PosesFormatError(f"{where}: field anchors: {used!r} is not a list of anchor ids")
        sets.append("+".join(str(a) for a in used) if (ok and used) else ("" if used is None else "-"))
        try:
            ti = float(ti)
        except (TypeError, ValueError):
            raise PosesFormatError(f"{where}: field t_s: {ti!r} is not a number") from None
        if not math.isfinite(ti):
            raise PosesFormatError(f"{where}: field t_s is not finite")
        if ok and ti <= last_fix_t:  # no-fix rows may be stamped at one frame's time, a little earlier
            raise PosesFormatError(f"{where}: field t_s: {ti} is not after the previous fix's")
        if ok:
            last_fix_t = ti
            try:
                pv = np.asarray(p_, dtype=float).reshape(3)
                qv = np.asarray(q_, dtype=float).reshape(4)
            except (TypeError, ValueError):
                raise PosesFormatError(f"{where}: a fix without a full position and quaternion") from None
            if not (np.all(np.isfinite(pv)) and np.all(np.isfinite(qv))):
                raise PosesFormatError(f"{where}: a fix with an empty or non-finite position or quaternion")
            n = float(np.linalg.norm(qv))
            if abs(n - 1.0) > 1e-3:
                raise PosesFormatError(f"{where}: quaternion qw..qz has norm {n:.6f}, not 1")
            pos.append(pv)
            quat.append(qv / n)
        else:
            pos.append(np.full(3, np.nan))
            quat.append(np.full(4, np.nan))
        t.append(ti)
        fix.append(ok)
        reasons.append("" if ok else reason)
    # a site flight names the anchors of every fix (hw_docs/recording-format.md); "-" marked a record that had the
    # field but no fix, "" one without the field
    site = any(x not in ("", "-") for x in sets)
    return PoseTrack(t_s=np.array(t, dtype=float), fix=np.array(fix, dtype=bool),
                     position_m=np.array(pos, dtype=float).reshape(-1, 3),
                     quat_wxyz=np.array(quat, dtype=float).reshape(-1, 4), reasons=tuple(reasons), source=source,
                     anchor_sets=tuple("" if x == "-" else x for x in sets) if site else ())


def _poses_from_recording(path: Path) -> PoseTrack:
    from mifly.flight_recording import FlightRecordingReader

    records = list(FlightRecordingReader(path).fixes())
    if not records:
        raise PosesFormatError(f"{path}: the recording holds no fix records (a radar-only capture): run "
                               "'mifly localize' on it and evaluate the poses CSV")
    return track_from_records(records, str(path))
