"""MiFly's poses as the evaluation's input: the poses CSV of ``mifly localize`` / ``mifly run``.

The CSV's first columns are exactly ``t_s,x_m,y_m,z_m,qw,qx,qy,qz,status`` (anchor frame; body → anchor
quaternion, Hamilton, scalar first; ``status`` = ``fix`` or ``nofix:<reason>``); more columns may follow and are
ignored. :func:`load_poses` is the one entry point; it reads a poses CSV (or a flight recording, when the
recording reader is available) into a :class:`PoseTrack`.
"""
from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mifly.validate import as_finite_array

__all__ = ["PoseTrack", "POSES_COLUMNS", "parse_poses_csv", "format_poses_csv", "load_poses", "PosesFormatError"]

POSES_COLUMNS = ("t_s", "x_m", "y_m", "z_m", "qw", "qx", "qy", "qz", "status")


class PosesFormatError(ValueError):
    """A malformed poses file; the message names the file, line and field."""


@dataclass(frozen=True, eq=False)
class PoseTrack:
    """Every row of a flight's poses output.

    Attributes:
        t_s: (N,) row times (fix instant, localizer host clock), s.
        fix: (N,) bool, True where the row is a fix.
        position_m: (N, 3) drone position in the anchor frame, m; NaN on no-fix rows.
        quat_wxyz: (N, 4) body → anchor attitude, scalar first; NaN on no-fix rows.
        reasons: (N,) "" for fixes, the no-fix reason otherwise.
        source: file name, for messages.
    """

    t_s: np.ndarray
    fix: np.ndarray
    position_m: np.ndarray
    quat_wxyz: np.ndarray
    reasons: tuple = ()
    source: str = "<poses>"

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


def parse_poses_csv(text: str, source: str = "<poses csv>") -> PoseTrack:
    """Parse a poses CSV (see the module docstring). Raises PosesFormatError naming the line and field."""
    reader = csv.reader(io.StringIO(text))
    try:
        header = next(reader)
    except StopIteration:
        raise PosesFormatError(f"{source}: empty file") from None
    got = tuple(h.strip() for h in header[:len(POSES_COLUMNS)])
    if got != POSES_COLUMNS:
        raise PosesFormatError(f"{source}: line 1: the header must start with {','.join(POSES_COLUMNS)}, "
                               f"got {','.join(got)}")
    t, fix, pos, quat, reasons = [], [], [], [], []
    for line, row in enumerate(reader, start=2):
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) < len(POSES_COLUMNS):
            raise PosesFormatError(f"{source}: line {line}: {len(row)} fields, expected at least "
                                   f"{len(POSES_COLUMNS)}")
        status = row[8].strip()

        def num(k, required):
            cell = row[k].strip()
            if not cell:
                if required:
                    raise PosesFormatError(f"{source}: line {line}: field {POSES_COLUMNS[k]} is empty on a fix")
                return math.nan
            try:
                v = float(cell)
            except ValueError:
                raise PosesFormatError(f"{source}: line {line}: field {POSES_COLUMNS[k]}: {cell!r} is not a "
                                       "number") from None
            if required and not math.isfinite(v):
                raise PosesFormatError(f"{source}: line {line}: field {POSES_COLUMNS[k]} is {cell!r} on a fix")
            return v

        if status == "fix":
            ok = True
        elif status.startswith("nofix"):
            ok = False
        else:
            raise PosesFormatError(f"{source}: line {line}: field status: {status!r} is neither 'fix' nor "
                                   "'nofix:<reason>'")
        ti = num(0, True)
        if t and ti < t[-1]:
            raise PosesFormatError(f"{source}: line {line}: field t_s: {ti} goes back in time")
        vals = [num(k, ok) for k in range(1, 8)]
        if ok:
            n = math.sqrt(sum(v * v for v in vals[3:]))
            if abs(n - 1.0) > 1e-3:
                raise PosesFormatError(f"{source}: line {line}: quaternion qw..qz has norm {n:.6f}, not 1")
            vals[3:] = [v / n for v in vals[3:]]
        t.append(ti)
        fix.append(ok)
        pos.append(vals[:3] if ok else [math.nan] * 3)
        quat.append(vals[3:] if ok else [math.nan] * 4)
        reasons.append("" if ok else status.split(":", 1)[1].strip() if ":" in status else "")
    return PoseTrack(t_s=np.array(t, dtype=float), fix=np.array(fix, dtype=bool),
                     position_m=np.array(pos, dtype=float).reshape(-1, 3),
                     quat_wxyz=np.array(quat, dtype=float).reshape(-1, 4), reasons=tuple(reasons), source=source)


def format_poses_csv(track: PoseTrack) -> str:
    """The poses CSV of ``track`` (the same columns ``mifly localize`` writes), as text."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(POSES_COLUMNS)
    for k in range(len(track)):
        if track.fix[k]:
            w.writerow([f"{track.t_s[k]:.6f}"] + [f"{v:.6f}" for v in track.position_m[k]]
                       + [f"{v:.9f}" for v in track.quat_wxyz[k]] + ["fix"])
        else:
            w.writerow([f"{track.t_s[k]:.6f}"] + [""] * 7 + [f"nofix:{track.reasons[k]}"])
    return buf.getvalue()


def load_poses(path) -> PoseTrack:
    """Read a flight's poses: a poses CSV, or a flight recording (``.mcap``) when ``mifly.flight_recording``
    is available in this build."""
    p = Path(path)
    if p.suffix.lower() == ".mcap":
        return _poses_from_recording(p)
    try:
        text = p.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError:
        raise PosesFormatError(f"{path}: not a text poses CSV (a flight recording must end in .mcap)") from None
    return parse_poses_csv(text, source=str(path))


def _poses_from_recording(path: Path) -> PoseTrack:
    try:
        from mifly.flight_recording import FlightRecordingReader  # written in parallel (field deployment)
    except ImportError:
        raise PosesFormatError(f"{path}: reading flight recordings needs mifly.flight_recording, which this "
                               "build does not have; run 'mifly localize' to get a poses CSV") from None
    from mifly.fix import PoseFix

    fixes = list(FlightRecordingReader(path).fixes())
    n = len(fixes)
    t = np.array([f.t_s for f in fixes], dtype=float)
    ok = np.array([isinstance(f, PoseFix) for f in fixes], dtype=bool)
    pos = np.full((n, 3), np.nan)
    quat = np.full((n, 4), np.nan)
    for k, f in enumerate(fixes):
        if ok[k]:
            pos[k] = f.position_m
            quat[k] = f.quat_wxyz
    reasons = tuple("" if ok[k] else str(fixes[k].reason) for k in range(n))
    return PoseTrack(t_s=t, fix=ok, position_m=pos, quat_wxyz=quat, reasons=reasons, source=str(path))
