"""Bench recordings on disk.

A station's recording is a flight recording (format version 2, ``mifly.flight_recording``; hw_docs/
recording-format.md): both radars' raw frames and configurations, the flight controller's ATTITUDE_QUATERNION
messages as received (raw bytes, host arrival time, FC ``time_boot_ms``), the TIMESYNC exchanges (the host's
requests as sent, the FC's answers as received: what maps the FC clock to the host's, as live), the anchor's modulation frequencies in the
settings, and the bench facts in the info metadata under ``"bench"``::

    {"station": "station-1-2.0m", "tape_distance_m": 2.013, "on_axis": true,
     "lever_arm_m": {"H": [x, y, z], "V": [x, y, z]}}

Also read (written by earlier versions of this tool): a radar recording (format version 1) with a JSON sidecar
``NAME.mcap.bench.json`` beside it::

    {"format": "mifly-bench-sidecar", "version": 1, "station": "station-1-2.0m",
     "tape_distance_m": 2.013, "on_axis": true,
     "lever_arm_m": {"H": [x, y, z], "V": [x, y, z]}, "f_mod_hz": {"H": 40000, "V": 66000},
     "attitude": {"t_fc_s": [...], "t_host_s": [...], "q_frd_ned": [[w, x, y, z], ...]},
     "timesync": [[t_host_sent_s, tc1_s, t_host_received_s], ...]}

``attitude`` holds the flight controller's ATTITUDE_QUATERNION stream (body FRD → NED) with the FC's own sample
time and the host arrival time; ``timesync`` the TIMESYNC exchanges (without them the FC's times cannot be mapped
to the host clock and the solve refuses the recording).
"""
from __future__ import annotations

import json
import os

import numpy as np

from calibration.bench import BenchRecording
from mifly.core.frames import RADAR_NAMES
from radar_hal.config import ChirpConfig
from radar_hal.protocol.frame_message import encode_frame_message
from radar_hal.recording import RecordingError, RecordingReader

__all__ = ["write_bench_recording", "read_bench_recording", "sidecar_path", "SIDECAR_FORMAT", "CLOCK_ORIGIN_S",
           "timesync_exchanges"]

SIDECAR_FORMAT = "mifly-bench-sidecar"
SIDECAR_VERSION = 1


def sidecar_path(path) -> str:
    return f"{os.fspath(path)}.bench.json"


#: The simulated host and FC clocks are relabelled by this much on disk (MAVLink's time_boot_ms is unsigned).
CLOCK_ORIGIN_S = 100.0


def write_bench_recording(path, rec: BenchRecording) -> None:
    """Write ``rec`` as a flight recording (version 2) at ``path``.

    Both clocks are shifted by :data:`CLOCK_ORIGIN_S` (offsets between them unchanged); FC attitude times are
    rounded to the millisecond as MAVLink carries them, TIMESYNC times to the nanosecond."""
    from pymavlink.dialects.v20 import common as mavlink2

    from mifly.flight_recording import FlightRecordingWriter, radar_config_from_chirp

    radars = {n: radar_config_from_chirp(rec.radar_configs[n]) for n in RADAR_NAMES}
    bench = {"station": rec.name, "tape_distance_m": rec.tape_distance_m, "on_axis": bool(rec.on_axis),
             "lever_arm_m": {n: [float(v) for v in rec.lever_arm_m[n]] for n in RADAR_NAMES}}
    settings = {"f_mod_hz": {n: float(rec.f_mod_hz[n]) for n in RADAR_NAMES},
                "command": ["mifly", "calibrate", "simulate"]}
    mav = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    o = CLOCK_ORIGIN_S
    events = [(f.timestamp_s + o, 0, n, f) for n in RADAR_NAMES for f in rec.frames[n]]
    q = np.asarray(rec.attitude_q_frd_ned, dtype=float)
    events += [(float(t) + o, 1, float(tf) + o, q[i]) for i, (t, tf) in
               enumerate(zip(rec.attitude_t_host_s, rec.attitude_t_fc_s))]
    for sent, tc1, received in np.asarray(rec.timesync, dtype=float).reshape(-1, 3):
        ts1 = int(round((sent + o) * 1e9))
        events.append((float(sent) + o, 2, ts1, 0))
        events.append((float(received) + o, 3, ts1, int(round((tc1 + o) * 1e9))))
    events.sort(key=lambda e: (e[0], e[1]))
    with FlightRecordingWriter(path, radars=radars, settings=settings, metadata={"bench": bench},
                               fsync_interval_s=None) as w:
        for t, kind, a, b in events:
            if kind == 0:
                w.write_frame(a, encode_frame_message(b.frame_number, b.codes, rx_mask=b.rx_mask), t, b.frame_number)
            elif kind in (2, 3):
                msg = mavlink2.MAVLink_timesync_message(tc1=b, ts1=a)
                w.write_mavlink("tx" if kind == 2 else "rx", t, msg.pack(mav), msg.to_dict())
            else:
                msg = mavlink2.MAVLink_attitude_quaternion_message(
                    int(round(a * 1000.0)), float(b[0]), float(b[1]), float(b[2]), float(b[3]), 0.0, 0.0, 0.0,
                    [0.0, 0.0, 0.0, 0.0])
                w.write_mavlink("rx", t, msg.pack(mav), msg.to_dict())


def read_bench_recording(path) -> BenchRecording:
    """Read a station recording written by :func:`write_bench_recording` (or captured by ``calibrate guide``).

    Raises ValueError (RecordingError) naming the file and what is wrong."""
    where = os.fspath(path)
    from mifly.flight_recording import FlightRecordingReader

    if FlightRecordingReader(path).version == 2:
        return _read_v2(path)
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
            lever_arm_m={n: tuple(float(v) for v in side["lever_arm_m"][n]) for n in RADAR_NAMES},
            timesync=np.asarray(side.get("timesync", []), dtype=float).reshape(-1, 3))
    except (KeyError, TypeError, ValueError) as exc:
        raise RecordingError(f"{side_path}: malformed sidecar ({exc})") from None
    return rec


def _read_v2(path) -> BenchRecording:
    from mifly.flight_recording import FlightRecordingReader

    where = os.fspath(path)
    r = FlightRecordingReader(path)
    try:
        configs = r.chirp_configs()
    except (TypeError, ValueError) as exc:
        raise RecordingError(f"{where}: no usable chirp configuration ({exc})") from None
    missing = [n for n in RADAR_NAMES if n not in configs]
    if missing:
        raise RecordingError(f"{where}: no radar {missing[0]} (a bench recording holds both H and V)")
    meta = r.metadata()
    f_mod = meta.get("f_mod_hz")
    if not isinstance(f_mod, dict) or not all(n in f_mod for n in RADAR_NAMES):
        raise RecordingError(f"{where}: the settings carry no f_mod_hz for H and V (the anchor's modulation)")
    bench = (meta.get("info") or {}).get("bench") or {}
    att = r.attitude_samples()
    if att.t_fc_s.size < 2:
        raise RecordingError(f"{where}: fewer than 2 ATTITUDE_QUATERNION messages (the flight controller's attitude)")
    try:
        tape = bench.get("tape_distance_m")
        arms = bench.get("lever_arm_m") or {n: [0.0, 0.0, 0.0] for n in RADAR_NAMES}
        return BenchRecording(
            name=str(bench.get("station") or os.path.basename(where)),
            frames={n: list(r.frames(n)) for n in RADAR_NAMES}, radar_configs={n: configs[n] for n in RADAR_NAMES},
            f_mod_hz={n: float(f_mod[n]) for n in RADAR_NAMES}, attitude_t_fc_s=att.t_fc_s,
            attitude_t_host_s=att.t_host_s, attitude_q_frd_ned=att.q_frd_ned_wxyz,
            tape_distance_m=None if tape is None else float(tape), on_axis=bool(bench.get("on_axis", False)),
            lever_arm_m={n: tuple(float(v) for v in arms[n]) for n in RADAR_NAMES},
            timesync=timesync_exchanges(r.mavlink()))
    except (KeyError, TypeError, ValueError) as exc:
        raise RecordingError(f"{where}: malformed bench metadata ({exc})") from None


def timesync_exchanges(records) -> np.ndarray:
    """``(K, 3)`` TIMESYNC exchanges (host send, FC ``tc1`` s, host receive) from a recording's MAVLink messages
    (``FlightRecordingReader.mavlink()``), matched as ``mifly.field.mavlink.link`` matches them: our request
    ``tc1 = 0`` (sent, "tx") and the FC's answer carrying the request's ``ts1`` back (received, "rx")."""
    pending, out = {}, []
    for m in records:
        d = m.decoded
        if d is None or d.get("mavpackettype") != "TIMESYNC":
            continue
        tc1, ts1 = int(d.get("tc1", 0)), int(d.get("ts1", 0))
        if m.direction == "tx" and tc1 == 0:
            pending[ts1] = m.t_host_s
        elif m.direction == "rx" and tc1 != 0 and ts1 in pending:
            out.append((pending.pop(ts1), tc1 * 1e-9, m.t_host_s))
    return np.asarray(out, dtype=float).reshape(-1, 3)
