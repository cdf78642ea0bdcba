"""Offline localization of a flight recording (``mifly localize``) through the live pipeline's own pairing and
attitude windows, so that a recording reproduces the live fixes bit for bit.
"""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np

from mifly.core.fix import NoFix, PoseFix
from mifly.core.frames import RADAR_NAMES
from mifly.core.imu import ImuLog
from mifly.field.attitude import AttitudeHistory, AttitudeWindow, inflate_position_covariance, propagate_attitude
from mifly.field.pairing import PairingCore, Unpaired
from mifly.field.records import fix_record, frame_ref

__all__ = ["localize_recording"]


def localize_recording(reader, localizer, *, max_pair_dt_s: float | None = None) -> list[dict]:
    """Fix records for every pair of a flight recording, paired exactly as live (:class:`PairingCore` over the
    recorded frames in file order) and localized with the attitude window the live run used for that pair (its
    recorded seq range, propagated past its newest sample exactly as live when the live run did so), or, for a pair
    the live run did not localize, the window :class:`AttitudeHistory` gives over all recorded samples. Records are in pairing order; unpaired frames give NoFix records too.

    Args:
        reader: a ``FlightRecordingReader``.
        localizer: a ``mifly.core.localizer.Localizer`` with the same calibration and settings as live.
    """
    dt = localizer.config.max_pair_dt_s if max_pair_dt_s is None else max_pair_dt_s
    pairing = PairingCore(dt)
    live = {}
    for rec in reader.fixes():
        fr = rec.get("frames") or {}
        if fr.get("H") and fr.get("V") and rec.get("imu"):
            live[(fr["H"]["index"], fr["V"]["index"])] = rec["imu"]
    samples = reader.imu_samples()
    seq_pos = {s["seq"]: i for i, s in enumerate(samples)}
    hist = AttitudeHistory(keep_s=math.inf)
    for s in samples:
        hist.add(s["t_s"], s["rpy_rad"], s["seq"])
    offset = localizer.calibration.imu_time_offset_s
    out = []
    for f in reader.recorded_frames():
        if f.radar not in RADAR_NAMES:
            continue
        for ev in pairing.push(f.radar, f, f.timestamp_s, f.arrival_s, f.session):
            if isinstance(ev, Unpaired):
                nf = NoFix(ev.t_s, ev.reason, ev.radar_missing)
                frames = {"H": None, "V": None}
                frames["V" if ev.radar_missing == "H" else "H"] = frame_ref(ev.index, ev.item.frame_number,
                                                                            ev.item.timestamp_s, ev.item.arrival_s)
                out.append(fix_record(nf, frames=frames))
                continue
            h, v = ev.h, ev.v
            frames = {"H": frame_ref(ev.index_h, h.frame_number, h.timestamp_s, h.arrival_s),
                      "V": frame_ref(ev.index_v, v.frame_number, v.timestamp_s, v.arrival_s)}
            rng = live.get((ev.index_h, ev.index_v))
            win = None
            sigma = None
            if rng is not None and rng["first"] in seq_pos and rng["last"] in seq_pos:
                chunk = samples[seq_pos[rng["first"]]:seq_pos[rng["last"]] + 1]
                t = np.array([s["t_s"] for s in chunk], dtype=float)
                rpy = np.array([s["rpy_rad"] for s in chunk], dtype=float)
                if rng.get("propagated_s") and chunk[-1].get("rate_rad_s") is not None:
                    t, rpy = propagate_attitude(t, rpy, chunk[-1]["rate_rad_s"], rng["until_s"])
                    sigma = rng.get("attitude_sigma_rad")
                    win = AttitudeWindow(ImuLog(t, rpy), rng["first"], rng["last"], propagated_s=rng["propagated_s"],
                                         until_s=rng["until_s"])
                else:
                    win = AttitudeWindow(ImuLog(t, rpy), rng["first"], rng["last"])
            else:
                w = hist.window(0.5 * (ev.t_h_s + ev.t_v_s) + offset)
                if isinstance(w, NoFix):
                    out.append(fix_record(w, frames=frames))
                    continue
                win = w
            try:
                outcome = localizer.fix(h.frame, v.frame, win.imu)
            except ValueError as exc:
                outcome = NoFix(0.5 * (ev.t_h_s + ev.t_v_s), f"localizer refused the pair: {exc}", None)
            if isinstance(outcome, PoseFix) and sigma is not None:  # as live: the propagation's attitude σ
                outcome = replace(outcome, covariance_m2=inflate_position_covariance(outcome.covariance_m2,
                                                                                     outcome.position_m, sigma))
            out.append(fix_record(outcome, frames=frames, imu=win, attitude_sigma_rad=sigma))
    return out
