"""The poses CSV: one line per fix or NoFix, anchor frame, written by ``mifly localize -o`` and read back here.

Columns (header line first; the first nine are fixed, in this order):

=========  ===========================================================================================
``t_s``    the fix instant on the recording's clock (host monotonic s, hw_docs/frames.md §8)
``x_m``    drone position in the anchor frame, m (``y_m``, ``z_m`` likewise); empty for a NoFix
``qw``…    attitude body → anchor, Hamilton, scalar first (``qw,qx,qy,qz``); empty for a NoFix
``status`` ``fix`` or ``nofix:<reason>`` (the reason text as the localizer gave it; commas are kept, the field
           is quoted by the CSV rules)
=========  ===========================================================================================

Further columns (readers must accept and may ignore any others): ``cov_xx_m2, cov_xy_m2, cov_xz_m2, cov_yy_m2,
cov_yz_m2, cov_zz_m2`` (position covariance, anchor frame, m²), ``snr_h_db, snr_v_db``, ``reset_counter``,
``sent`` (1/0: sent to the flight controller live). Numbers are written with Python's shortest round-trip repr,
so they read back as the identical float64.

API::

    write_poses_csv(path, rows)      # rows: iterable of dicts (keys = column names; fix records also accepted)
    rows = read_poses_csv(path)      # list of dicts: t_s, x_m … qz as float (NaN when empty), status str,
                                     # "ok" bool, "reason" str|None, extra columns as float where numeric
"""
from __future__ import annotations

import csv
import math
import os

__all__ = ["POSE_COLUMNS", "EXTRA_COLUMNS", "write_poses_csv", "read_poses_csv", "row_from_fix_record"]

POSE_COLUMNS = ("t_s", "x_m", "y_m", "z_m", "qw", "qx", "qy", "qz", "status")
EXTRA_COLUMNS = ("cov_xx_m2", "cov_xy_m2", "cov_xz_m2", "cov_yy_m2", "cov_yz_m2", "cov_zz_m2", "snr_h_db",
                 "snr_v_db", "reset_counter", "sent")
_COV_INDEX = {"cov_xx_m2": 0, "cov_xy_m2": 1, "cov_xz_m2": 2, "cov_yy_m2": 4, "cov_yz_m2": 5, "cov_zz_m2": 8}


def row_from_fix_record(rec: dict) -> dict:
    """A CSV row from a fix record (``mifly.field.records.fix_record`` / ``FlightRecordingReader.fixes()``)."""
    row = {"t_s": rec["t_s"]}
    if rec["status"] == "fix":
        row.update(zip(("x_m", "y_m", "z_m"), rec["position_m"]))
        row.update(zip(("qw", "qx", "qy", "qz"), rec["quat_wxyz"]))
        row["status"] = "fix"
        cov = rec.get("covariance_m2")
        if cov:
            row.update({k: cov[i] for k, i in _COV_INDEX.items()})
        snr = rec.get("snr_db") or {}
        row["snr_h_db"], row["snr_v_db"] = snr.get("H"), snr.get("V")
    else:
        row["status"] = f"nofix:{rec.get('reason') or 'unknown'}"
    row["reset_counter"] = rec.get("reset_counter")
    row["sent"] = int(bool(rec.get("sent")))
    return row


def _fmt(v) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return str(int(v))
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float) or hasattr(v, "dtype"):
        f = float(v)
        return "" if not math.isfinite(f) else repr(f)
    return str(v)


def write_poses_csv(path: str | os.PathLike, rows) -> int:
    """Write ``rows`` (dicts keyed by column name, or fix records with a ``position_m`` / ``reason`` field);
    returns the number of rows. Columns: POSE_COLUMNS, EXTRA_COLUMNS, then any other keys in first-seen order."""
    rows = [row_from_fix_record(r) if "position_m" in r or "reason_key" in r else dict(r) for r in rows]
    for i, r in enumerate(rows):
        st = r.get("status")
        if not isinstance(st, str) or not (st == "fix" or st.startswith("nofix:")):
            raise ValueError(f"rows[{i}]['status'] must be 'fix' or 'nofix:<reason>', got {st!r}")
        if "t_s" not in r:
            raise ValueError(f"rows[{i}] has no 't_s'")
    extra = [c for c in EXTRA_COLUMNS if any(c in r for r in rows)]
    others = []
    for r in rows:
        for k in r:
            if k not in POSE_COLUMNS and k not in EXTRA_COLUMNS and k not in others:
                others.append(k)
    columns = list(POSE_COLUMNS) + extra + others
    with open(path, "w", newline="") as fh:
        w = csv.writer(fh, lineterminator="\n")
        w.writerow(columns)
        for r in rows:
            w.writerow([_fmt(r.get(c)) for c in columns])
    return len(rows)


def _num(text: str) -> float:
    return math.nan if text == "" else float(text)


def read_poses_csv(path: str | os.PathLike) -> list[dict]:
    """Rows of a poses CSV as dicts (see module docstring); ValueError if the header's first columns are wrong."""
    with open(path, newline="") as fh:
        r = csv.reader(fh)
        try:
            header = next(r)
        except StopIteration:
            raise ValueError(f"{path}: empty file (no header)") from None
        if tuple(header[:len(POSE_COLUMNS)]) != POSE_COLUMNS:
            raise ValueError(f"{path}: header must start with {','.join(POSE_COLUMNS)}, got {','.join(header)}")
        out = []
        for n, fields in enumerate(r, start=2):
            if not fields:
                continue
            if len(fields) != len(header):
                raise ValueError(f"{path} line {n}: {len(fields)} fields, header has {len(header)}")
            row: dict = {}
            try:
                for k, v in zip(header, fields):
                    if k == "status":
                        row[k] = v
                    elif k in POSE_COLUMNS:
                        row[k] = _num(v)
                    else:
                        try:
                            row[k] = _num(v)
                        except ValueError:
                            row[k] = v
            except ValueError as exc:
                raise ValueError(f"{path} line {n}: {exc}") from None
            st = row["status"]
            if st != "fix" and not st.startswith("nofix:"):
                raise ValueError(f"{path} line {n}: status must be 'fix' or 'nofix:<reason>', got {st!r}")
            row["ok"] = st == "fix"
            row["reason"] = None if row["ok"] else st[len("nofix:"):]
            out.append(row)
    return out
