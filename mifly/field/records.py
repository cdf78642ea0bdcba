"""The recorded form of the live pipeline's outcomes (FIX_SCHEMA of ``mifly.flight_recording``; also the poses
CSV's source): :func:`fix_record` for a PoseFix / NoFix, :func:`frame_ref` for the frames it came from,
:func:`reason_key` (a NoFix reason without its numbers, for counting) and :func:`percentile_ms` (latencies in s →
a percentile in ms). Pure functions.
"""
from __future__ import annotations

import math
import re

import numpy as np

from mifly.core.fix import NoFix, PoseFix
from mifly.field.attitude import AttitudeWindow

__all__ = ["reason_key", "frame_ref", "fix_record", "percentile_ms", "late_pairs"]

_NUM = re.compile(r"[0-9(\[]")


def reason_key(reason) -> str:
    """A NoFix (or its reason text) → a short key without numbers: the text up to its first digit, ``(`` or
    ``[``, e.g. ``"H: anchor sideband SNR 1.2 dB below threshold 3.0 dB"`` → ``"H: anchor sideband SNR"``. A NoFix
    with a ``code`` attribute (newer localizers) gives ``"<radar>: <code>"``."""
    if isinstance(reason, NoFix):
        code = getattr(reason, "code", None)
        if code:
            return f"{reason.radar}: {code}" if reason.radar else str(code)
        reason = reason.reason
    text = str(reason)
    m = _NUM.search(text)
    key = (text[:m.start()] if m else text).strip().rstrip(":,;=").strip()
    return key or text.strip()


def frame_ref(index, frame_number, timestamp_s, arrival_s) -> dict:
    """One frame of a fix record: its index in the pairing, frame number, stamp and arrival (s)."""
    return {"index": int(index), "frame_number": int(frame_number), "timestamp_s": float(timestamp_s),
            "arrival_s": None if arrival_s is None else float(arrival_s)}


def fix_record(outcome: PoseFix | NoFix, *, frames: dict | None = None, imu: AttitudeWindow | None = None,
               t_done_s: float | None = None, sent: bool = False, t_sent_s: float | None = None,
               reset_counter: int | None = None, not_sent_reason: str | None = None,
               attitude_sigma_rad: float | None = None, velocity: tuple | None = None) -> dict:
    """The recorded form (FIX_SCHEMA of mifly.flight_recording) of one localizer outcome. A window propagated past
    its newest sample adds ``propagated_s``, ``until_s`` and the attitude σ its fix's covariance took
    (``attitude_sigma_rad``) to ``imu``, so a replay rebuilds the same window and covariance. ``velocity``: the
    ``(velocity_m_s (3,), covariance_m2_s2 (3, 3))`` sent with the fix (anchor frame), recorded as
    ``velocity_m_s`` and ``velocity_cov_m2_s2`` (row-major)."""
    imu_rec = None
    if imu is not None:
        imu_rec = {"first": imu.first, "last": imu.last}
        if imu.propagated_s > 0.0:
            imu_rec.update(propagated_s=float(imu.propagated_s), until_s=float(imu.until_s),
                           attitude_sigma_rad=None if attitude_sigma_rad is None else float(attitude_sigma_rad))
    rec: dict = {"t_s": float(outcome.t_s), "frames": frames or {"H": None, "V": None},
                 "imu": imu_rec,
                 "t_done_s": t_done_s, "sent": bool(sent), "t_sent_s": t_sent_s, "reset_counter": reset_counter}
    if isinstance(outcome, PoseFix):
        rec.update(status="fix", reason=None, reason_key=None, radar=None,
                   position_m=[float(v) for v in outcome.position_m],
                   quat_wxyz=[float(v) for v in outcome.quat_wxyz],
                   covariance_m2=[float(v) for v in np.asarray(outcome.covariance_m2).reshape(-1)],
                   snr_db={k: float(v) for k, v in outcome.snr_db.items()})
        if not_sent_reason:
            rec["not_sent_reason"] = not_sent_reason
        if getattr(outcome, "anchors", None):  # a site-frame pose: which anchors it fused, which it left out
            rec["anchors"] = list(outcome.anchors)
            if outcome.rejected:
                rec["rejected"] = dict(outcome.rejected)
        if velocity is not None:
            rec["velocity_m_s"] = [float(v) for v in velocity[0]]
            rec["velocity_cov_m2_s2"] = [float(v) for v in np.asarray(velocity[1]).reshape(-1)]
    else:
        rec.update(status="nofix", reason=outcome.reason, reason_key=reason_key(outcome), radar=outcome.radar,
                   position_m=None, quat_wxyz=None, covariance_m2=None, snr_db=None)
    return rec


def percentile_ms(values_s, q: float) -> float | None:
    """The q-th percentile of latencies in s, as ms rounded to 0.001 ms; None when there are none."""
    if len(values_s) == 0:
        return None
    return round(float(np.percentile(np.asarray(values_s, dtype=float), q)) * 1e3, 3)


def percentiles_ms_fast(values_s, qs=(50.0, 99.0)) -> dict:
    """``{"p50": ms, "p99": ms}`` (one key per ``qs``) as :func:`percentile_ms` gives them, without numpy's per-call
    cost (~25 µs a call), for the live status of a few hundred values: one sort, then numpy's linear interpolation
    between the order statistics written out (its virtual index and its two-sided interpolation, so the values are
    the same); None values when there are none."""
    n = len(values_s)
    out = {}
    a = sorted(values_s) if n else []
    for q in qs:
        key = f"p{q:g}"
        if n == 0:
            out[key] = None
            continue
        f = q / 100.0
        v = n * f + (1.0 - f) - 1.0  # numpy's virtual index for the linear method
        lo = min(max(int(math.floor(v)), 0), n - 1)
        hi = min(lo + 1, n - 1)
        t = v - math.floor(v)
        x0, x1 = float(a[lo]), float(a[hi])
        d = x1 - x0
        out[key] = round((x1 - d * (1.0 - t) if t >= 0.5 else x0 + d * t) * 1e3, 3)
    return out


def late_pairs(summary: dict) -> int:
    """Pairs a run lost to lateness, from its JSON summary: dropped from a full backlog, skipped as too old when
    their turn came, or delivered late against their board's schedule (its ``nofix`` counts of "skipped…" and
    "stale…", else its ``behind``). Non-zero: the run fell behind (exit 12)."""
    late = sum(int(v) for k, v in (summary.get("nofix") or {}).items() if k.startswith(("skipped", "stale")))
    return late if late else int(summary.get("behind") or 0)
