"""Bench recordings on disk: the radar recording (MCAP, radar_hal.recording) plus a JSON sidecar.

A station's recording is ``NAME.mcap`` (both radars' raw frame payloads and configurations, hw_docs/recording-format.md)
and ``NAME.mcap.bench.json`` beside it::

    {"format": "mifly-bench-sidecar", "version": 1, "station": "station-1-2.0m",
     "tape_distance_m": 2.013, "on_axis": true,
     "lever_arm_m": {"H": [x, y, z], "V": [x, y, z]}, "f_mod_hz": {"H": 40000, "V": 66000},
     "attitude": {"t_fc_s": [...], "t_host_s": [...], "q_frd_ned": [[w, x, y, z], ...]}}

``attitude`` holds the flight controller's ATTITUDE_QUATERNION stream (body FRD → NED) with the FC's own sample
time and the host arrival time. (When the flight-recording format that carries MAVLink in the same file is
available, it replaces the sidecar.)
"""
from __future__ import annotations

import dataclasses
import json
import os

import numpy as np

from calibration.bench import BenchRecording
from mifly.frames import RADAR_NAMES
from radar_hal.config import ChirpConfig
from radar_hal.protocol.frame_message import encode_frame_message
from radar_hal.recording import RecordingError, RecordingReader, RecordingWriter

__all__ = ["write_bench_recording", "read_bench_recording", "sidecar_path", "SIDECAR_FORMAT"]

SIDECAR_FORMAT = "mifly-bench-sidecar"
SIDECAR_VERSION = 1


def sidecar_path(path) -> str:
    return f"{os.fspath(path)}.bench.json"


def _chirp_dict(cfg: ChirpConfig) -> dict:
    return {f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg)}


def write_bench_recording(path, rec: BenchRecording) -> None:
    """Write ``rec`` as ``path`` (MCAP radar recording) and its sidecar."""
    radars = {n: {"chirp_config": _chirp_dict(rec.radar_configs[n])} for n in RADAR_NAMES}
    with RecordingWriter(path, radars=radars, metadata={"bench_station": rec.name}, fsync_interval_s=None) as w:
        events = sorted(((f.timestamp_s, n, f) for n in RADAR_NAMES for f in rec.frames[n]), key=lambda e: e[0])
        for t, n, f in events:
            w.write_frame(n, encode_frame_message(f.frame_number, f.codes, rx_mask=f.rx_mask), t, f.frame_number)
    side = {"format": SIDECAR_FORMAT, "version": SIDECAR_VERSION, "station": rec.name,
            "tape_distance_m": rec.tape_distance_m, "on_axis": bool(rec.on_axis),
            "lever_arm_m": {n: [float(v) for v in rec.lever_arm_m[n]] for n in RADAR_NAMES},
            "f_mod_hz": {n: float(rec.f_mod_hz[n]) for n in RADAR_NAMES},
            "attitude": {"t_fc_s": np.asarray(rec.attitude_t_fc_s).tolist(),
                         "t_host_s": np.asarray(rec.attitude_t_host_s).tolist(),
                         "q_frd_ned": np.asarray(rec.attitude_q_frd_ned).tolist()}}
    with open(sidecar_path(path), "w", encoding="utf-8") as fh:
        json.dump(side, fh)


def read_bench_recording(path) -> BenchRecording:
    """Read a station recording written by :func:`write_bench_recording` (or captured by ``calibrate guide``).

    Raises ValueError (RecordingError) naming the file and what is wrong."""
    where = os.fspath(path)
    reader = RecordingReader(path)
    missing = [n for n in RADAR_NAMES if n not in reader.radars]
    if missing:
        raise RecordingError(f"{where}: no frames of radar {missing[0]} (a bench recording holds both H and V)")
    configs = {}
    for n in RADAR_NAMES:
        try:
            configs[n] = ChirpConfig(**reader.radars[n]["chirp_config"])
        except (KeyError, TypeError, ValueError) as exc:
            raise RecordingError(f"{where}: radar {n}: no usable chirp configuration ({exc})") from None
    frames = {n: [] for n in RADAR_NAMES}
    for rf in reader.frames():
        if rf.radar in frames:
            frames[rf.radar].append(rf.frame)
    side_path = sidecar_path(path)
    try:
        with open(side_path, encoding="utf-8") as fh:
            side = json.load(fh)
    except OSError:
        raise RecordingError(f"{where}: no attitude sidecar {side_path} (the flight controller's stream)") from None
    except ValueError:
        raise RecordingError(f"{side_path}: not valid JSON") from None
    if not isinstance(side, dict) or side.get("format") != SIDECAR_FORMAT or side.get("version") != SIDECAR_VERSION:
        raise RecordingError(f"{side_path}: not a {SIDECAR_FORMAT} version {SIDECAR_VERSION}")
    try:
        att = side["attitude"]
        t_fc = np.asarray(att["t_fc_s"], dtype=float)
        t_host = np.asarray(att["t_host_s"], dtype=float)
        q = np.asarray(att["q_frd_ned"], dtype=float).reshape(-1, 4)
        if not (t_fc.shape == t_host.shape == q.shape[:1]) or t_fc.size < 2:
            raise ValueError("attitude arrays must have the same length ≥ 2")
        tape = side.get("tape_distance_m")
        rec = BenchRecording(
            name=str(side.get("station") or os.path.basename(where)), frames=frames, radar_configs=configs,
            f_mod_hz={n: float(side["f_mod_hz"][n]) for n in RADAR_NAMES}, attitude_t_fc_s=t_fc,
            attitude_t_host_s=t_host, attitude_q_frd_ned=q, tape_distance_m=None if tape is None else float(tape),
            on_axis=bool(side.get("on_axis", False)),
            lever_arm_m={n: tuple(float(v) for v in side["lever_arm_m"][n]) for n in RADAR_NAMES})
    except (KeyError, TypeError, ValueError) as exc:
        raise RecordingError(f"{side_path}: malformed sidecar ({exc})") from None
    return rec
