"""Motion-capture trajectories: OptiTrack Motive CSV exports (format 1.2x) and TUM trajectory files.

Pure parsers from text (and the matching writers, which the simulator and the round-trip tests use). A
:class:`MocapTrack` holds one rigid body: time on the motion-capture clock, position in the motion-capture frame
``m`` in metres, orientation ``R_rb^m`` (rigid body → mocap frame) as a Hamilton quaternion, scalar first
(hw_docs/frames.md §4). The mocap frame is the file's own frame; it is not converted (Motive exports Y-up by
default, a custom axis convention may make it Z-up; the alignment to the anchor frame is a full rotation either way).

Motive CSV layout (hw_docs/evaluation.md §3): a metadata line of key,value pairs (``Format Version``, the frame
rates, ``Rotation Type``, ``Length Units`` …), a blank line, the ``Type`` / ``Name`` / ``ID`` rows (first cell
empty), the data-type row (``Rotation`` / ``Position`` …), the ``Frame,Time (Seconds),X,Y,Z,W,X,Y,Z`` row, then
one row per frame. A rigid body that was not tracked in a frame has empty cells there: that sample is skipped
(counted in ``MocapTrack.missing``), never read as zeros.
"""
from __future__ import annotations

import csv
import io
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from mifly.core.validate import as_finite_array

__all__ = ["MocapTrack", "MotiveTake", "MocapFormatError", "LENGTH_UNITS", "parse_motive_csv", "format_motive_csv",
           "read_motive_csv", "parse_tum", "format_tum", "read_tum", "read_mocap", "sniff_format"]

#: Motive's ``Length Units`` values → metres per unit.
LENGTH_UNITS = {"Meters": 1.0, "Centimeters": 0.01, "Millimeters": 0.001}

_ROT_AXES = ("X", "Y", "Z", "W")  # Motive writes quaternions scalar last
_POS_AXES = ("X", "Y", "Z")
_QUAT_NORM_TOL = 1e-3


class MocapFormatError(ValueError):
    """A malformed motion-capture file; the message names the file, the line (1-based) and the field."""

    def __init__(self, source: str, message: str, line: int | None = None):
        where = f"{source}: line {line}: " if line is not None else f"{source}: "
        super().__init__(where + message)
        self.source = source
        self.line = line


@dataclass(frozen=True, eq=False)
class MocapTrack:
    """One rigid body's trajectory from a motion-capture system.

    Attributes:
        t_s: (M,) strictly increasing sample times on the motion-capture clock, s.
        position_m: (M, 3) rigid-body pivot in the mocap frame, m.
        quat_wxyz: (M, 4) unit quaternions of ``R_rb^m`` (rigid body → mocap), scalar first.
        name: rigid body name ("" for a TUM file).
        frame_rate_hz: the export's frame rate, Hz (None when the file does not say).
        missing: samples skipped because the rigid body was not tracked (empty cells).
        up_axis: "y" or "z", the mocap frame's up axis as the user declared it (used for a sanity check only).
        source: where it came from (file name), for messages.
    """

    t_s: np.ndarray
    position_m: np.ndarray
    quat_wxyz: np.ndarray
    name: str = ""
    frame_rate_hz: float | None = None
    missing: int = 0
    up_axis: str = "y"
    source: str = "<mocap>"

    def __post_init__(self):
        t = as_finite_array(self.t_s, "t_s", shape=(None,))
        m = t.shape[0]
        object.__setattr__(self, "t_s", t)
        object.__setattr__(self, "position_m", as_finite_array(self.position_m, "position_m", shape=(m, 3)))
        q = as_finite_array(self.quat_wxyz, "quat_wxyz", shape=(m, 4))
        object.__setattr__(self, "quat_wxyz", q)
        if m > 1 and np.any(np.diff(t) <= 0):
            raise ValueError("t_s must be strictly increasing")
        if self.up_axis not in ("y", "z"):
            raise ValueError(f"up_axis must be 'y' or 'z', got {self.up_axis!r}")

    def __len__(self) -> int:
        return int(self.t_s.shape[0])


@dataclass(frozen=True, eq=False)
class MotiveTake:
    """What a Motive CSV export holds, for writing: every rigid body and marker on one frame grid.

    Attributes:
        frame_rate_hz: export frame rate, Hz; frame k is at ``t_s[k]``.
        t_s: (M,) frame times, s (Motive: ``frame / frame_rate_hz`` from the take's start).
        bodies: name → ``(position_m (M, 3), quat_wxyz (M, 4))``; a row of NaN position = not tracked then.
        markers: name → (M, 3) marker positions, m (NaN = occluded); written as ``Marker`` columns.
        frame0: number of the first frame.
        take_name: the ``Take Name`` metadata value.
    """

    frame_rate_hz: float
    t_s: np.ndarray
    bodies: dict
    markers: dict = field(default_factory=dict)
    frame0: int = 0
    take_name: str = "Take"


def _fmt(v: float, digits: int) -> str:
    return "" if not math.isfinite(v) else f"{v:.{digits}f}"


def format_motive_csv(take: MotiveTake, length_units: str = "Meters", digits: int = 6) -> str:
    """A Motive 1.23 CSV export of ``take`` (quaternion rotation, ``length_units`` positions), as text.

    Each rigid body gets Motive's eight columns (Rotation X Y Z W, Position X Y Z, Mean Marker Error); each
    marker three (Position X Y Z). Not-tracked samples are empty cells.
    """
    if length_units not in LENGTH_UNITS:
        raise ValueError(f"length_units must be one of {sorted(LENGTH_UNITS)}, got {length_units!r}")
    scale = 1.0 / LENGTH_UNITS[length_units]
    t = np.asarray(take.t_s, dtype=float)
    m = t.shape[0]
    rate = float(take.frame_rate_hz)
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["Format Version", "1.23", "Take Name", take.take_name, "Capture Frame Rate", f"{rate:.6f}",
                "Export Frame Rate", f"{rate:.6f}", "Capture Start Time", "2026-12-15 10.00.00.000 AM",
                "Total Frames in Take", str(m), "Total Exported Frames", str(m), "Rotation Type", "Quaternion",
                "Length Units", length_units, "Coordinate Space", "Global"])
    w.writerow([])
    types, names, ids, kinds, axes = ["", "Type"], ["", "Name"], ["", "ID"], ["", ""], ["Frame", "Time (Seconds)"]
    for k, name in enumerate(take.bodies, start=1):
        for kind, ax in [("Rotation", a) for a in _ROT_AXES] + [("Position", a) for a in _POS_AXES] + [
                ("Mean Marker Error", "")]:
            types.append("Rigid Body"), names.append(name), ids.append(str(k)), kinds.append(kind), axes.append(ax)
    for j, name in enumerate(take.markers):
        for ax in _POS_AXES:
            types.append("Marker"), names.append(name), ids.append(f"Marker{j + 1}"), kinds.append("Position")
            axes.append(ax)
    for row in (types, names, ids, kinds, axes):
        w.writerow(row)
    columns = []
    for name, (pos, quat) in take.bodies.items():
        pos = np.asarray(pos, dtype=float).reshape(m, 3)
        quat = np.asarray(quat, dtype=float).reshape(m, 4)
        lost = ~np.all(np.isfinite(pos), axis=1) | ~np.all(np.isfinite(quat), axis=1)
        block = np.concatenate([quat[:, 1:], quat[:, :1], pos * scale, np.full((m, 1), 0.00021 * scale)], axis=1)
        block[lost] = np.nan
        columns.append(block)
    for pos in take.markers.values():
        columns.append(np.asarray(pos, dtype=float).reshape(m, 3) * scale)
    data = np.concatenate(columns, axis=1) if columns else np.zeros((m, 0))
    for k in range(m):
        w.writerow([str(take.frame0 + k), f"{t[k]:.6f}"] + [_fmt(v, digits) for v in data[k]])
    return buf.getvalue()


def _metadata(row: list[str], source: str) -> dict:
    meta = {}
    for i in range(0, len(row) - 1, 2):
        key = row[i].strip()
        if key:
            meta[key] = row[i + 1].strip()
    if row and row[0].strip() != "Format Version":
        raise MocapFormatError(source, "not a Motive CSV export: the first line must start with 'Format Version'", 1)
    try:
        version = float(meta.get("Format Version", ""))
    except ValueError:
        raise MocapFormatError(source, f"Format Version {meta.get('Format Version')!r} is not a number", 1) from None
    if not 1.2 <= version < 2.0:
        raise MocapFormatError(source, f"Format Version {version:g} is not supported (1.2x expected)", 1)
    return meta


def _parse_float(cell: str, source: str, line: int, what: str) -> float:
    try:
        v = float(cell)
    except ValueError:
        raise MocapFormatError(source, f"{what}: {cell!r} is not a number", line) from None
    if not math.isfinite(v):
        raise MocapFormatError(source, f"{what}: {cell!r} is not finite", line)
    return v


def parse_motive_csv(text, rigid_body: str | None = None, *, up_axis: str = "y",
                     source: str = "<motive csv>") -> MocapTrack:
    """Parse a Motive CSV export and return one rigid body's trajectory.

    Args:
        text: the whole file, or an open text file (read line by line: a long take need not fit in memory).
        rigid_body: the rigid body's name; may be omitted when the export holds exactly one.
        up_axis: "y" (Motive's default) or "z" (a custom export axis convention).
    Raises:
        MocapFormatError naming the line and field of the first problem.
    """
    reader = csv.reader(io.StringIO(text) if isinstance(text, str) else text)
    rows = []  # the header rows only; data rows are streamed (a long take has hundreds of thousands)
    for row in reader:
        rows.append(row)
        if (row and row[0].strip() == "Frame") or len(rows) >= 24:
            break
    if not rows or not rows[0]:
        raise MocapFormatError(source, "empty file")
    meta = _metadata(rows[0], source)
    rotation_type = meta.get("Rotation Type")
    if rotation_type is None:
        raise MocapFormatError(source, "the metadata line has no 'Rotation Type'", 1)
    if rotation_type != "Quaternion":
        raise MocapFormatError(source, f"Rotation Type is {rotation_type!r}: export with Rotation Type = "
                                       "Quaternion", 1)
    units = meta.get("Length Units")
    if units is None:
        raise MocapFormatError(source, "the metadata line has no 'Length Units'", 1)
    if units not in LENGTH_UNITS:
        raise MocapFormatError(source, f"Length Units {units!r} not supported (one of {sorted(LENGTH_UNITS)})", 1)
    space = meta.get("Coordinate Space", "Global")
    if space != "Global":
        raise MocapFormatError(source, f"Coordinate Space is {space!r}: export in Global coordinates", 1)
    rate = None
    for key in ("Export Frame Rate", "Capture Frame Rate"):
        if key in meta:
            rate = _parse_float(meta[key], source, 1, key)
            break
    header: dict[str, int] = {}
    axis_row = None
    for i in range(1, min(len(rows), 24)):
        row = rows[i]
        if len(row) >= 2 and row[0].strip() == "" and row[1].strip() in ("Type", "Name", "ID"):
            header[row[1].strip()] = i
        elif row and row[0].strip() == "Frame":
            axis_row = i
            break
    if axis_row is None:
        raise MocapFormatError(source, "no 'Frame,Time (Seconds),…' header row")
    for key in ("Type", "Name"):
        if key not in header:
            raise MocapFormatError(source, f"no '{key}' header row before line {axis_row + 1}")
    if len(rows[axis_row]) < 2 or not rows[axis_row][1].strip().startswith("Time"):
        raise MocapFormatError(source, "the second column must be 'Time (Seconds)'", axis_row + 1)
    types, names = rows[header["Type"]], rows[header["Name"]]
    kinds, axes = rows[axis_row - 1], rows[axis_row]

    def cell(row, c):
        return row[c].strip() if c < len(row) else ""

    bodies: dict[str, dict] = {}
    for c in range(2, max(len(types), len(names))):
        if cell(types, c) == "Rigid Body":
            bodies.setdefault(cell(names, c), {})[(cell(kinds, c), cell(axes, c))] = c
    if not bodies:
        raise MocapFormatError(source, "no Rigid Body columns (enable Rigid Bodies in the CSV export)",
                               header["Type"] + 1)
    if rigid_body is None:
        if len(bodies) > 1:
            raise MocapFormatError(source, f"{len(bodies)} rigid bodies ({', '.join(sorted(bodies))}): choose one "
                                           "with --rigid-body NAME")
        rigid_body = next(iter(bodies))
    if rigid_body not in bodies:
        raise MocapFormatError(source, f"no rigid body named {rigid_body!r} (the export has: "
                                       f"{', '.join(sorted(bodies))})")
    cols = bodies[rigid_body]
    want = [("Rotation", a) for a in _ROT_AXES] + [("Position", a) for a in _POS_AXES]
    for key in want:
        if key not in cols:
            raise MocapFormatError(source, f"rigid body {rigid_body!r} has no '{key[0]} {key[1]}' column",
                                   axis_row + 1)
    idx = [cols[k] for k in want]
    labels = [f"{k} {a} of {rigid_body!r}" for k, a in want]
    t, vals = [], []
    missing = 0
    last_t = -math.inf
    for i, row in enumerate(reader, start=axis_row + 1):
        line = i + 1
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) < 2:
            raise MocapFormatError(source, "a data row needs at least Frame and Time", line)
        _parse_float(row[0], source, line, "Frame")
        ti = _parse_float(row[1], source, line, "Time (Seconds)")
        cells = [cell(row, c) for c in idx]
        if any(not c for c in cells):  # not tracked in this frame (Motive leaves the cells empty)
            missing += 1
            continue
        v = [_parse_float(c, source, line, lab) for c, lab in zip(cells, labels)]
        if ti <= last_t:
            raise MocapFormatError(source, f"Time (Seconds) {ti} does not increase", line)
        norm = math.sqrt(sum(x * x for x in v[:4]))
        if abs(norm - 1.0) > _QUAT_NORM_TOL:
            raise MocapFormatError(source, f"rotation quaternion of {rigid_body!r} has norm {norm:.6f}, not 1", line)
        last_t = ti
        t.append(ti)
        vals.append(v)
    if not t:
        raise MocapFormatError(source, f"rigid body {rigid_body!r} has no tracked sample")
    a = np.array(vals)
    quat = np.concatenate([a[:, 3:4], a[:, 0:3]], axis=1)
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    return MocapTrack(t_s=np.array(t), position_m=a[:, 4:7] * LENGTH_UNITS[units], quat_wxyz=quat,
                      name=rigid_body, frame_rate_hz=rate, missing=missing, up_axis=up_axis, source=source)


_TUM_FIELDS = ("timestamp", "tx", "ty", "tz", "qx", "qy", "qz", "qw")


def format_tum(t_s, position_m, quat_wxyz, digits: int = 9) -> str:
    """TUM trajectory text: one ``timestamp tx ty tz qx qy qz qw`` line per sample (rows with NaN are left out)."""
    t = np.asarray(t_s, dtype=float)
    p = np.asarray(position_m, dtype=float).reshape(t.shape[0], 3)
    q = np.asarray(quat_wxyz, dtype=float).reshape(t.shape[0], 4)
    lines = ["# timestamp tx ty tz qx qy qz qw"]
    for k in range(t.shape[0]):
        row = [t[k], *p[k], *q[k, 1:], q[k, 0]]
        if all(math.isfinite(v) for v in row):
            lines.append(" ".join(f"{v:.{digits}f}" for v in row))
    return "\n".join(lines) + "\n"


def parse_tum(text: str, *, up_axis: str = "z", source: str = "<tum>") -> MocapTrack:
    """Parse a TUM trajectory (``timestamp tx ty tz qx qy qz qw``, metres, ``#`` comments). A line with a NaN
    field is a missing sample and is skipped."""
    t, vals = [], []
    missing = 0
    last_t = -math.inf
    for i, raw in enumerate(text.splitlines(), start=1):
        s = raw.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.replace(",", " ").split()
        if len(parts) != 8:
            raise MocapFormatError(source, f"expected 8 fields ({' '.join(_TUM_FIELDS)}), got {len(parts)}", i)
        v = []
        for name, p in zip(_TUM_FIELDS, parts):
            try:
                v.append(float(p))
            except ValueError:
                raise MocapFormatError(source, f"field {name}: {p!r} is not a number", i) from None
        if any(math.isnan(x) for x in v):
            missing += 1
            continue
        if any(math.isinf(x) for x in v):
            raise MocapFormatError(source, "a field is infinite", i)
        if v[0] <= last_t:
            raise MocapFormatError(source, f"timestamp {v[0]} does not increase", i)
        norm = math.sqrt(sum(x * x for x in v[4:]))
        if abs(norm - 1.0) > _QUAT_NORM_TOL:
            raise MocapFormatError(source, f"quaternion norm {norm:.6f}, not 1", i)
        last_t = v[0]
        t.append(v[0])
        vals.append(v)
    if not t:
        raise MocapFormatError(source, "no samples")
    a = np.array(vals)
    quat = np.concatenate([a[:, 7:8], a[:, 4:7]], axis=1)
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    return MocapTrack(t_s=a[:, 0], position_m=a[:, 1:4], quat_wxyz=quat, missing=missing, up_axis=up_axis,
                      source=source)


def sniff_format(text: str) -> str:
    """"motive" when the text starts like a Motive CSV export, else "tum"."""
    return "motive" if text.lstrip("\ufeff").startswith("Format Version") else "tum"


def _read_text(path) -> str:
    p = Path(path)
    try:
        return p.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError as exc:
        raise MocapFormatError(str(path), f"not a text file ({exc.reason})") from None


def _first_line(path) -> str:
    try:
        with open(path, encoding="utf-8-sig", newline="") as fh:
            return fh.readline()
    except UnicodeDecodeError as exc:
        raise MocapFormatError(str(path), f"not a text file ({exc.reason})") from None


def read_motive_csv(path, rigid_body: str | None = None, *, up_axis: str = "y") -> MocapTrack:
    """:func:`parse_motive_csv` of a file, streamed."""
    try:
        with open(path, encoding="utf-8-sig", newline="") as fh:
            return parse_motive_csv(fh, rigid_body, up_axis=up_axis, source=str(path))
    except UnicodeDecodeError as exc:
        raise MocapFormatError(str(path), f"not a text file ({exc.reason})") from None


def read_tum(path, *, up_axis: str = "z") -> MocapTrack:
    """:func:`parse_tum` of a file."""
    return parse_tum(_read_text(path), up_axis=up_axis, source=str(path))


def read_mocap(path, rigid_body: str | None = None, *, up_axis: str | None = None) -> MocapTrack:
    """A Motive CSV export or a TUM file, told apart by the first line. ``up_axis`` None = the format's usual
    one (Motive "y", TUM "z")."""
    first = _first_line(path)
    if sniff_format(first) == "motive":
        return read_motive_csv(path, rigid_body, up_axis=up_axis or "y")
    if not first.strip() and not _read_text(path).strip():
        raise MocapFormatError(str(path), "the file is empty (expected a Motive CSV export or a TUM trajectory)")
    if rigid_body is not None:
        raise MocapFormatError(str(path), "--rigid-body applies to Motive CSV exports; this is a TUM file (its first "
                               "line does not start with 'Format Version')")
    return parse_tum(_read_text(path), up_axis=up_axis or "z", source=str(path))
