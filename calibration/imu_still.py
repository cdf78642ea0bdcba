"""Still IMU recordings for ``mifly calibrate imu``: a plain CSV, or a flight recording with the flight controller's
HIGHRES_IMU messages (hw_docs/fusion.md §3.2 gives both formats).

CSV: one header line naming the columns, then one sample per line, comma-separated, ``#`` lines ignored::

    t_s,gx_rad_s,gy_rad_s,gz_rad_s,ax_m_s2,ay_m_s2,az_m_s2
    0.0000,0.00012,-0.00031,0.00004,0.013,-0.021,9.807
    0.0025,...

``t_s`` in seconds (any origin, strictly increasing), the body rates in rad/s, the specific force in m/s². The bare
names ``t_s,gx,gy,gz,ax,ay,az`` are read with the same units; the columns may come in any order and other
columns (a temperature, say) are ignored.

Flight recording (``mifly run --record`` with the drone standing still): the ``HIGHRES_IMU`` messages received from
the flight controller (``/mavlink/rx``), on their own clock ``time_usec`` (the IMU's sample instants, µs), axes as
the flight controller sends them (body FRD), ``xgyro…`` rad/s, ``xacc…`` m/s².
"""
from __future__ import annotations

import csv
import math
import os
from dataclasses import dataclass

import numpy as np

__all__ = ["StillRecording", "read_still_recording", "read_still_csv", "read_still_flight_recording",
           "parse_still_csv", "write_still_csv", "CSV_COLUMNS", "UnreadableRecording", "NoImuSamples"]

#: The CSV's columns (full names, units in the names) and the bare names read as the same.
CSV_COLUMNS = ("t_s", "gx_rad_s", "gy_rad_s", "gz_rad_s", "ax_m_s2", "ay_m_s2", "az_m_s2")
_BARE = {"t_s": "t_s", "gx": "gx_rad_s", "gy": "gy_rad_s", "gz": "gz_rad_s", "ax": "ax_m_s2", "ay": "ay_m_s2",
         "az": "az_m_s2"}
_MCAP_MAGIC = b"\x89MCAP"
_IMU_FIELDS = ("time_usec", "xgyro", "ygyro", "zgyro", "xacc", "yacc", "zacc")


class UnreadableRecording(ValueError):
    """The flight recording cannot be read at all (not a recording, a version this tool does not read)."""


class NoImuSamples(ValueError):
    """The flight recording is readable but holds no HIGHRES_IMU samples."""


@dataclass(frozen=True, eq=False)
class StillRecording:
    """Samples of a still IMU.

    Attributes:
        t_s: (N,) sample times, s; gyro_rad_s: (N, 3) rad/s; accel_m_s2: (N, 3) m/s².
        kind: "csv" or "flight-recording"; axes: what x, y, z are; t_name, gyro_name, accel_name: how errors
            name the inputs (the file's own column or field names).
        warnings: sentences about the input that do not stop the identification (a cut recording, say).
    """

    t_s: np.ndarray
    gyro_rad_s: np.ndarray
    accel_m_s2: np.ndarray
    kind: str
    axes: str
    t_name: str = "t_s"
    gyro_name: str = "gyro_rad_s"
    accel_name: str = "accel_m_s2"
    warnings: tuple = ()


def read_still_recording(path) -> StillRecording:
    """The still recording at ``path``: a flight recording (MCAP, by its magic bytes) or a CSV. Raises
    ValueError with one line naming the file and what is wrong."""
    where = os.fspath(path)
    try:
        with open(path, "rb") as fh:
            head = fh.read(len(_MCAP_MAGIC))
    except OSError as exc:
        raise ValueError(f"{where}: cannot read: {exc.strerror or exc}") from None
    if head == _MCAP_MAGIC:
        return read_still_flight_recording(path)
    return read_still_csv(path)


def read_still_csv(path) -> StillRecording:
    """:func:`parse_still_csv` of the file at ``path`` (ValueError naming the file)."""
    where = os.fspath(path)
    try:
        with open(path, encoding="utf-8", newline="") as fh:
            return parse_still_csv(fh, where)
    except OSError as exc:
        raise ValueError(f"{where}: cannot read: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise ValueError(f"{where}: not a text CSV (nor a flight recording)") from None


def parse_still_csv(lines, where: str = "csv") -> StillRecording:
    """Parse the CSV format of this module from an iterable of lines. Raises ValueError
    ``"<where>: line L: <column>: …"`` naming the line and the column (a missing column, a cell that is not a
    number, NaN or infinite values, times that do not increase are each refused)."""
    try:
        return _parse_csv(csv.reader(line for line in lines if not line.lstrip().startswith("#")), where)
    except csv.Error as exc:
        raise ValueError(f"{where}: not a CSV: {exc}") from None


def _parse_csv(reader, where: str) -> StillRecording:
    header = None
    for row in reader:
        if any(cell.strip() for cell in row):
            header = [cell.strip() for cell in row]
            break
    if header is None:
        raise ValueError(f"{where}: empty: expected a header line {','.join(CSV_COLUMNS)}")
    names = [_BARE.get(h, h) for h in header]
    index = {}
    for i, n in enumerate(names):
        if n in CSV_COLUMNS:
            if n in index:
                raise ValueError(f"{where}: header: column {n} appears twice")
            index[n] = i
    missing = [c for c in CSV_COLUMNS if c not in index]
    if missing:
        raise ValueError(f"{where}: header: missing column(s) {', '.join(missing)} (the header must name "
                         f"{','.join(CSV_COLUMNS)}; got {','.join(header)[:200]})")
    cols = [index[c] for c in CSV_COLUMNS]
    width = max(cols) + 1
    values, line_of = [], []
    for row in reader:
        if not row or not any(cell.strip() for cell in row):
            continue
        if len(row) < width:
            raise ValueError(f"{where}: line {reader.line_num}: {len(row)} cells, the header names {len(header)}")
        rec = []
        for c, name in zip(cols, CSV_COLUMNS):
            cell = row[c].strip()
            try:
                v = float(cell)
            except ValueError:
                raise ValueError(f"{where}: line {reader.line_num}: {name}: {cell[:40]!r} is not a number") from None
            if not math.isfinite(v):
                raise ValueError(f"{where}: line {reader.line_num}: {name}: {cell!r} (NaN or infinite)")
            rec.append(v)
        values.append(rec)
        line_of.append(reader.line_num)
    if not values:
        raise ValueError(f"{where}: no samples after the header")
    a = np.asarray(values, dtype=float)
    t = a[:, 0]
    bad = np.flatnonzero(np.diff(t) <= 0)
    if bad.size:
        i = int(bad[0]) + 1
        raise ValueError(f"{where}: line {line_of[i]}: t_s: not increasing ({t[i]!r} after {t[i - 1]!r})")
    return StillRecording(t_s=t, gyro_rad_s=a[:, 1:4], accel_m_s2=a[:, 4:7], kind="csv",
                          axes="the CSV's own x, y, z", t_name=f"{where}: t_s", gyro_name=f"{where}: gx/gy/gz",
                          accel_name=f"{where}: ax/ay/az")


def write_still_csv(path, t_s, gyro_rad_s, accel_m_s2) -> str:
    """Write samples in this module's CSV format (the full header; t_s to 12 significant digits, the rest to 9);
    returns ``path``."""
    a = np.column_stack([np.asarray(t_s, dtype=float), np.asarray(gyro_rad_s, dtype=float),
                         np.asarray(accel_m_s2, dtype=float)])
    if a.ndim != 2 or a.shape[1] != 7:
        raise ValueError("t_s (N,), gyro_rad_s (N, 3), accel_m_s2 (N, 3): shapes do not fit")
    with open(path, "w", encoding="utf-8") as fh:
        fh.write(",".join(CSV_COLUMNS) + "\n")
        np.savetxt(fh, a, fmt=["%.12g"] + ["%.9g"] * 6, delimiter=",")
    return os.fspath(path)


def read_still_flight_recording(path) -> StillRecording:
    """The HIGHRES_IMU samples received in the flight recording at ``path`` (streamed: a long recording is never
    held in memory as messages). Raises ValueError naming the file (not a recording, no HIGHRES_IMU, a
    flight-controller clock that goes back)."""
    from mifly.flight_recording import FlightRecordingReader, RecordingError
    from mifly.flight_recording.schemas import MAVLINK_TOPICS
    from radar_hal.recording.mcap_io import McapScan, json_messages

    where = os.fspath(path)
    try:
        FlightRecordingReader(path)     # the header: a flight (or radar) recording of a version this tool reads
        rows, names = [], {}
        with open(path, "rb") as fh:
            scan = McapScan(fh)
            for topic, obj, _ in json_messages(scan, where, skip_orphans=True):
                if topic != MAVLINK_TOPICS["rx"] or not isinstance(obj, dict):
                    continue
                name = obj.get("name")
                names[name] = names.get(name, 0) + 1
                f = obj.get("fields")
                if name != "HIGHRES_IMU" or not isinstance(f, dict):
                    continue
                if all(isinstance(f.get(k), (int, float)) and not isinstance(f.get(k), bool) for k in _IMU_FIELDS):
                    rows.append([float(f[k]) for k in _IMU_FIELDS])
    except RecordingError as exc:
        raise UnreadableRecording(f"{where}: cannot read the recording: {exc}") from None
    if len(rows) < 2:
        seen = ", ".join(f"{k} ×{v}" for k, v in sorted(names.items(), key=lambda kv: -kv[1])[:5] if k) or "none"
        raise NoImuSamples(f"{where}: no HIGHRES_IMU messages in the recording's received MAVLink (found: {seen}); "
                         "the flight controller must stream HIGHRES_IMU, or give a CSV (hw_docs/fusion.md §3.2)")
    a = np.asarray(rows, dtype=float)
    t = a[:, 0] * 1e-6
    back = np.flatnonzero(np.diff(t) <= 0)
    if back.size:
        i = int(back[0]) + 1
        raise ValueError(f"{where}: HIGHRES_IMU time_usec: not increasing at message {i + 1} of {len(t)} "
                         f"({int(a[i, 0])} µs after {int(a[i - 1, 0])} µs: a flight-controller reboot, or a "
                         "message received twice); cut the recording there or give a CSV")
    warnings = []
    if scan.damaged or not scan.complete:
        warnings.append(f"{where}: the recording is " + ("damaged" if scan.damaged else "cut short (not closed)")
                        + f"; its {len(t)} intact HIGHRES_IMU samples are used")
    return StillRecording(t_s=t, gyro_rad_s=a[:, 1:4], accel_m_s2=a[:, 4:7], kind="flight-recording",
                          axes="the flight controller's body axes (FRD), as HIGHRES_IMU sends them",
                          t_name=f"{where}: HIGHRES_IMU time_usec", gyro_name=f"{where}: HIGHRES_IMU x/y/zgyro",
                          accel_name=f"{where}: HIGHRES_IMU x/y/zacc", warnings=tuple(warnings))
