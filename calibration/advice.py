"""What bench recordings' motion holds, and the motion to add when the solve cannot determine a parameter.

:func:`motion_summary` reduces the steps' attitude streams to roll / pitch / yaw spans (deg), the peak rotation
rate (deg/s) and the tape / on-axis station counts; :func:`motion_to_add` turns that summary into the advice of a
refusal (:class:`calibration.solve.CalibrationRefused`). One place for the thresholds: the solve's refusals and the
guide's live verdict (:mod:`calibration.guide`) say the same.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from mifly.core.frames import matrix_to_euler

__all__ = ["motion_summary", "motion_to_add"]


def motion_summary(steps: list) -> dict:
    """What the recordings' motion contains: roll/pitch/yaw spans (deg), peak rate (deg/s), tape/axis stations."""
    spans, rates = [], []
    for s in steps:
        R = s.attitude.R_body_enu
        roll, pitch, yaw = matrix_to_euler(R)
        yaw = np.unwrap(yaw)
        spans.append([np.ptp(roll), np.ptp(pitch), np.ptp(yaw)])
        t = s.attitude.t_s
        if len(t) > 10:
            k = max(1, int(round(0.05 / max(np.median(np.diff(t)), 1e-6))))
            dR = np.einsum("nji,njk->nik", R[:-k], R[k:])
            ang = np.linalg.norm(Rotation.from_matrix(dR).as_rotvec(), axis=1) / (t[k:] - t[:-k])
            rates.append(np.percentile(ang, 99))
    spans = np.degrees(np.max(spans, axis=0)) if spans else np.zeros(3)
    return {"roll_span_deg": float(spans[0]), "pitch_span_deg": float(spans[1]), "yaw_span_deg": float(spans[2]),
            "peak_rate_deg_s": float(np.degrees(max(rates))) if rates else 0.0,
            "tape_stations": int(sum(s.tape_distance_m is not None for s in steps)),
            "axis_stations": int(sum(bool(s.on_axis) for s in steps))}


def motion_to_add(name: str, motion: dict) -> str:
    """The motion to add for an undetermined parameter ``name``, from what the recordings lack."""
    radar, _, what = name.partition(".")
    tips = []
    no_tilt = motion["pitch_span_deg"] < 15.0
    no_roll = motion["roll_span_deg"] < 15.0
    no_pan = motion["yaw_span_deg"] < 20.0
    if name == "heading_deg":
        if motion["axis_stations"] == 0:
            tips.append("no station on the anchor's axis: place the drone on the anchor's normal axis (tape-check "
                        "equal distances to the anchor's edges) for one station")
        if no_tilt and no_roll:
            tips.append("no tilt: add a pitch sweep of ±15° and a roll sweep of ±15° (heading separates from the "
                        "H radar's yaw mounting only when the drone tilts)")
    elif what == "range_bias_m":
        if motion["tape_stations"] == 0:
            tips.append("no tape reading: measure the distance anchor → drone reference point with the tape at "
                        "one station at least (better three, at different distances)")
    elif what == "latency_s":
        if radar == "V" and no_tilt:
            tips.append("no tilt: add a pitch sweep of ±15° at 20–40°/s (the V radar's timing shows only when "
                        "its direction cosine changes)")
        if radar == "H" and no_pan:
            tips.append("no pan: add a pan sweep of ±30° at 20–40°/s")
        if motion["peak_rate_deg_s"] < 20.0:
            tips.append(f"sweeps too slow (peak {motion['peak_rate_deg_s']:.0f}°/s): sweep at 20–40°/s")
    elif what in ("rx_phase_offset_rad", "R_body_from_radar"):
        if radar == "V" and no_tilt:
            tips.append("no tilt: add a pitch sweep of ±15°")
        if radar == "H" and no_pan:
            tips.append("no pan: add a pan sweep of ±30°")
        if no_roll:
            tips.append("no roll: add a roll sweep of ±15°")
    if not tips:
        tips.append("add the full sweep station of hw_docs/calibration.md (pan ±30°, tilt ±20°, roll ±20°)")
    return "; ".join(tips)
