"""Flight recordings (format version 2): both radars' raw frames, the MAVLink traffic, every fix, the settings.

Specified completely in hw_docs/recording-format.md (§8 for what version 2 adds). A flight recording is the radar
recording of version 1 (same container, same crash safety: one CRC-checked chunk per message, flushed to the OS
before a write returns) with more channels: the settings the flight ran with (calibration, anchor modulation
frequencies, heading and its source, command line), MAVLink messages in both directions (raw bytes with host
arrival times, and decoded), the attitude samples the localizer was given, every fix and NoFix with its reason, and
each fix's pose as the Foxglove well-known schemas ``foxglove.PoseInFrame`` (``/pose``) and
``foxglove.FrameTransform`` (``/tf``), JSON-encoded, so a flight opens in Foxglove's 3D panel.

Writer (``mifly run --record``; a simulator can use it the same way, without devices)::

    from mifly.flight_recording import FlightRecordingWriter, radar_config_from_chirp
    with FlightRecordingWriter("flight.mcap", radars={"H": radar_config_from_chirp(cfg_h),
                                                       "V": radar_config_from_chirp(cfg_v)},
                               settings={"calibration": cal.to_dict(), "f_mod_hz": {"H": 40e3, "V": 66e3},
                                         "heading_deg": 30.0, "heading_source": "--anchor-heading-deg",
                                         "command": ["mifly", "run", ...]}) as w:
        w.write_frame("H", payload, arrival_s, frame_number, timestamp_s=None)   # raw frame-message payload
        w.write_mavlink("rx", t_host_s, raw_bytes, decoded_dict)                 # or "tx"
        w.write_attitude({...})                                                  # see ATTITUDE_SCHEMA
        w.write_fix({...})                                                       # see FIX_SCHEMA (+ /pose, /tf)
        w.write_event(t_s, kind, detail)

Reader (stable API; bench calibration and evaluation read recordings through it; version 1 files read too)::

    r = FlightRecordingReader("flight.mcap")
    r.version                       # 1 or 2
    r.radar_configs()               # {"H": config dict as recorded, "V": ...}
    r.chirp_configs()               # {"H": ChirpConfig, ...} from each config's "chirp_config"
    r.frames("H")                   # iterator of RadarFrame (timestamp_s = the stamp used live; arrival_s too)
    r.recorded_frames("H")          # iterator of RecordedFlightFrame (payload, arrival_s, timestamp_s, index, ...)
    r.metadata()                    # {"calibration": dict|None, "f_mod_hz": {"H","V"}|None, "anchor": ...,
                                    #  "heading_deg", "heading_source", "command", "localizer", "info": {...}}
    r.mavlink(direction=None)       # [MavlinkRecord(direction, t_host_s, raw, decoded)] ("rx", "tx" or both)
    r.attitude_samples()            # AttitudeSamples arrays from the received ATTITUDE_QUATERNION messages
    r.imu_samples()                 # the anchor-referred attitude samples as given to the localizer (dicts)
    r.fixes()                       # [dict] every fix and NoFix record, in order (FIX_SCHEMA)
    r.events()                      # [dict] discontinuities (radar reconnect, attitude gap, link lost, ...)
    r.summary()                     # counts per channel, complete / truncated

Times: every ``*_s`` field is the host monotonic clock, seconds, written as Python's shortest round-trip float
repr (reads back bit-identical). MCAP log times are UTC ns for display only (hw_docs/recording-format.md §3).
"""
from __future__ import annotations

import base64
import json
import math
import os
import threading
import time
from dataclasses import dataclass
from typing import Callable, Iterator

import numpy as np
from mcap.writer import CompressionType, IndexType, Writer

from radar_hal.frame import RadarFrame
from radar_hal.recording import (CONFIG_SCHEMA, END_SCHEMA, END_TOPIC, FORMAT_NAME, FRAME_SCHEMA, INFO_SCHEMA,
                                 INFO_TOPIC, PROFILE, RecordingError, RecordingReader, _json_bytes, _Scan,
                                 check_writer_args, config_topic, frame_topic)

__all__ = ["FlightRecordingWriter", "FlightRecordingReader", "RecordedFlightFrame", "MavlinkRecord",
           "AttitudeSamples", "RecordingError", "FLIGHT_FORMAT_VERSION", "radar_config_from_chirp",
           "POSE_IN_FRAME_SCHEMA", "FRAME_TRANSFORM_SCHEMA", "FIX_SCHEMA", "ANCHOR_FRAME_ID", "BODY_FRAME_ID",
           "foxglove_time", "pose_in_frame", "frame_transform"]

FLIGHT_FORMAT_VERSION = 2
SETTINGS_TOPIC = "/flight/settings"
EVENT_TOPIC = "/flight/event"
FIX_TOPIC = "/localizer/fix"
ATTITUDE_TOPIC = "/imu/attitude"
POSE_TOPIC = "/pose"
TF_TOPIC = "/tf"
MAVLINK_TOPICS = {"rx": "/mavlink/rx", "tx": "/mavlink/tx"}
ANCHOR_FRAME_ID = "anchor"
BODY_FRAME_ID = "body"
_S = "https://json-schema.org/draft/2020-12/schema"

# --- schemas --------------------------------------------------------------------------------------------------------
FLIGHT_FRAME_SCHEMA = {**FRAME_SCHEMA, "properties": {
    **FRAME_SCHEMA["properties"],
    "timestamp_s": {"type": "number", "description": "the frame's stamp as the live pipeline used it (host "
                                                     "monotonic s); absent: equal to arrival_s"},
    "session": {"type": "integer", "description": "driver reconnect count when the frame arrived"}}}

SETTINGS_SCHEMA = {
    "$schema": _S, "title": "mifly.flight.Settings",
    "description": "What the flight ran with: calibration, anchor, heading and its source, command line.",
    "type": "object",
    "properties": {
        "calibration": {"type": ["object", "null"], "description": "mifly.core.calibration_record.Calibration.to_dict()"},
        "calibration_source": {"type": ["string", "null"]},
        "f_mod_hz": {"type": ["object", "null"], "description": "{H, V}: anchor modulation frequencies, Hz"},
        "anchor": {"type": ["object", "null"], "description": "anchor settings (YAML of `mifly anchor dump`)"},
        "anchor_source": {"type": ["string", "null"]},
        "heading_deg": {"type": ["number", "null"], "description": "compass heading of the anchor frame's +y"},
        "heading_source": {"type": ["string", "null"]},
        "command": {"type": "array", "items": {"type": "string"}},
        "localizer": {"type": "object", "description": "LocalizerConfig fields"},
        "message": {"type": ["string", "null"], "description": "odometry or vision-position-estimate"},
        "mavlink": {"type": ["string", "null"], "description": "connection string"},
    },
    "required": ["calibration", "f_mod_hz", "heading_deg", "command"],
}

MAVLINK_SCHEMA = {
    "$schema": _S, "title": "mifly.mavlink.Message",
    "description": "One MAVLink message as received (rx) or sent (tx) by the companion computer.",
    "type": "object",
    "properties": {
        "direction": {"enum": ["rx", "tx"]},
        "t_host_s": {"type": "number", "description": "host monotonic s: rx = arrival, tx = bytes written"},
        "raw": {"type": "string", "contentEncoding": "base64", "description": "the message's bytes on the wire"},
        "msg_id": {"type": ["integer", "null"]},
        "name": {"type": ["string", "null"], "description": "e.g. ATTITUDE_QUATERNION"},
        "fields": {"type": ["object", "null"], "description": "decoded fields (pymavlink to_dict, bytes as hex)"},
    },
    "required": ["direction", "t_host_s", "raw"],
}

ATTITUDE_SCHEMA = {
    "$schema": _S, "title": "mifly.imu.Attitude",
    "description": "One attitude sample as given to the localizer (body df → anchor frame).",
    "type": "object",
    "properties": {
        "seq": {"type": "integer", "description": "0, 1, 2, ... in write order"},
        "t_s": {"type": "number", "description": "sample time on the host monotonic clock (FC time mapped), s"},
        "t_fc_s": {"type": ["number", "null"], "description": "the flight controller's own time stamp, s"},
        "arrival_s": {"type": ["number", "null"], "description": "host monotonic s when it arrived"},
        "q_frd_ned_wxyz": {"type": ["array", "null"], "items": {"type": "number"},
                           "description": "the FC's attitude, body FRD → NED, Hamilton w, x, y, z"},
        "rpy_rad": {"type": "array", "items": {"type": "number"},
                    "description": "roll, pitch, yaw of R_df^a (hw_docs/frames.md §4), rad"},
    },
    "required": ["seq", "t_s", "rpy_rad"],
}

FIX_SCHEMA = {
    "$schema": _S, "title": "mifly.localizer.Fix",
    "description": "One localizer outcome: a pose fix or a NoFix with its reason.",
    "type": "object",
    "properties": {
        "seq": {"type": "integer"},
        "status": {"enum": ["fix", "nofix"]},
        "t_s": {"type": ["number", "null"], "description": "fix instant, host monotonic s"},
        "reason": {"type": ["string", "null"]},
        "reason_key": {"type": ["string", "null"], "description": "reason without numbers (for counting)"},
        "radar": {"type": ["string", "null"]},
        "frames": {"type": "object", "description": "{H, V}: {index, frame_number, timestamp_s, arrival_s} or null"},
        "imu": {"type": ["object", "null"], "description": "{first, last}: attitude seq range given to the localizer"},
        "position_m": {"type": ["array", "null"], "items": {"type": "number"}},
        "quat_wxyz": {"type": ["array", "null"], "items": {"type": "number"}},
        "covariance_m2": {"type": ["array", "null"], "items": {"type": "number"}, "description": "3×3 row-major"},
        "snr_db": {"type": ["object", "null"]},
        "t_done_s": {"type": ["number", "null"], "description": "host s when the localizer returned"},
        "sent": {"type": "boolean"},
        "t_sent_s": {"type": ["number", "null"], "description": "host s when its MAVLink bytes were written"},
        "reset_counter": {"type": ["integer", "null"]},
    },
    "required": ["seq", "status", "t_s"],
}

EVENT_SCHEMA = {
    "$schema": _S, "title": "mifly.flight.Event",
    "description": "A discontinuity or state change of the live pipeline.",
    "type": "object",
    "properties": {"t_s": {"type": "number"}, "kind": {"type": "string"}, "detail": {"type": "string"},
                   "reset_counter": {"type": ["integer", "null"]}},
    "required": ["t_s", "kind"],
}

# The Foxglove well-known schemas, as published in foxglove/foxglove-sdk schemas/jsonschema/{PoseInFrame,
# FrameTransform}.json (required fields and types; optional lineage fields left out).
_TIME = {"type": "object", "title": "time", "properties": {
    "sec": {"type": "integer", "minimum": 0}, "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}
_VEC3 = {"title": "foxglove.Vector3", "type": "object",
         "properties": {k: {"type": "number"} for k in "xyz"}, "required": ["x", "y", "z"]}
_QUAT = {"title": "foxglove.Quaternion", "type": "object",
         "properties": {k: {"type": "number"} for k in "xyzw"}, "required": ["x", "y", "z", "w"]}
POSE_IN_FRAME_SCHEMA = {
    "title": "foxglove.PoseInFrame", "description": "A timestamped pose for an object or reference frame in 3D space",
    "type": "object",
    "properties": {"timestamp": _TIME, "frame_id": {"type": "string"},
                   "pose": {"title": "foxglove.Pose", "type": "object",
                            "properties": {"position": _VEC3, "orientation": _QUAT},
                            "required": ["position", "orientation"]}},
    "required": ["timestamp", "frame_id", "pose"],
}
FRAME_TRANSFORM_SCHEMA = {
    "title": "foxglove.FrameTransform", "description": "A transform between two reference frames in 3D space",
    "type": "object",
    "properties": {"timestamp": _TIME, "parent_frame_id": {"type": "string"}, "child_frame_id": {"type": "string"},
                   "translation": _VEC3, "rotation": _QUAT},
    "required": ["timestamp", "parent_frame_id", "child_frame_id", "translation", "rotation"],
}


def foxglove_time(ns: int) -> dict:
    """Foxglove ``time`` from UTC nanoseconds (≥ 0)."""
    ns = max(0, int(ns))
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


def pose_in_frame(ns: int, position_m, quat_wxyz) -> dict:
    """``foxglove.PoseInFrame`` of the drone in the anchor frame (quaternion body → anchor, x y z w)."""
    p = [float(v) for v in position_m]
    w, x, y, z = (float(v) for v in quat_wxyz)
    return {"timestamp": foxglove_time(ns), "frame_id": ANCHOR_FRAME_ID,
            "pose": {"position": {"x": p[0], "y": p[1], "z": p[2]}, "orientation": {"x": x, "y": y, "z": z, "w": w}}}


def frame_transform(ns: int, position_m, quat_wxyz) -> dict:
    """``foxglove.FrameTransform`` anchor → body: the body frame's origin and orientation in the anchor frame."""
    p = [float(v) for v in position_m]
    w, x, y, z = (float(v) for v in quat_wxyz)
    return {"timestamp": foxglove_time(ns), "parent_frame_id": ANCHOR_FRAME_ID, "child_frame_id": BODY_FRAME_ID,
            "translation": {"x": p[0], "y": p[1], "z": p[2]}, "rotation": {"x": x, "y": y, "z": z, "w": w}}


def radar_config_from_chirp(cfg, **extra) -> dict:
    """A radar configuration for the writer from a ``ChirpConfig`` alone (simulators): ``{"chirp_config": {...}}``
    plus ``extra`` keys (e.g. ``frame_interval_s``)."""
    import dataclasses

    return {"chirp_config": {f.name: getattr(cfg, f.name) for f in dataclasses.fields(cfg)}, **extra}


def _finite_or_none(v):
    if v is None:
        return None
    v = float(v)
    return v if math.isfinite(v) else None


def _plain(obj):
    """numpy arrays/scalars → lists/floats, NaN/inf → None, bytes → hex, recursively (JSON-safe)."""
    if obj is None or isinstance(obj, (bool, str)):
        return obj
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return _finite_or_none(obj)
    if isinstance(obj, (bytes, bytearray, memoryview)):
        return bytes(obj).hex()
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _plain(obj.tolist())
    return str(obj)


# --- writer ---------------------------------------------------------------------------------------------------------
class FlightRecordingWriter:
    """Append-only flight recording (format version 2). Thread-safe; every ``write_*`` is durable when it returns
    (handed to the OS; ``fsync`` at most every ``fsync_interval_s``, by a background thread when the interval is
    positive, so that a slow disk never delays a writer — the pipeline's latency stays off the disk).

    Args:
        path: file to create (replaced if it exists).
        radars: radar name (``H``, ``V``) → configuration as read from the device (plain JSON; must hold
            ``chirp_config`` — the ``ChirpConfig`` fields — for offline localization; see
            :func:`radar_config_from_chirp`).
        settings: the first ``/flight/settings`` message (SETTINGS_SCHEMA); ``write_settings`` adds later ones.
        metadata: free-form JSON in the info message (host, tool version, ...).
        fsync_interval_s: 0 = fsync after every message, None = never (the OS still has every message).
        wall_clock_ns, monotonic_s: clocks mapping host monotonic seconds to MCAP log times (UTC ns).
    """

    def __init__(self, path: str | os.PathLike, *, radars: dict[str, dict], settings: dict,
                 metadata: dict | None = None, fsync_interval_s: float | None = 1.0,
                 wall_clock_ns: Callable[[], int] = time.time_ns, monotonic_s: Callable[[], float] = time.monotonic):
        check_writer_args(radars, fsync_interval_s)
        if not isinstance(settings, dict):
            raise ValueError(f"settings must be a dict, got {type(settings).__name__}")
        settings = self._settings_doc(settings)
        config_blobs = {n: _json_bytes({"radar": n, "config": c}, f"radars[{n!r}]") for n, c in radars.items()}
        self._monotonic_s = monotonic_s
        self._wall_clock_ns = wall_clock_ns
        self._wall0_ns = int(wall_clock_ns())
        self._mono0_s = float(monotonic_s())
        info = {"format": FORMAT_NAME, "version": FLIGHT_FORMAT_VERSION, "radars": list(radars),
                "wall_time_ns_at_start": self._wall0_ns, "monotonic_s_at_start": self._mono0_s,
                "metadata": metadata or {}}
        info_blob = _json_bytes(info, "metadata")
        self.path = os.fspath(path)
        self._file = open(self.path, "wb")
        self._lock = threading.Lock()
        self._fsync_interval_s = fsync_interval_s
        self._closed = False
        self.frames_written: dict[str, int] = {n: 0 for n in radars}
        self._seq: dict[int, int] = {}
        self.counts: dict[str, int] = {}
        self._mcap = Writer(self._file, chunk_size=0, compression=CompressionType.NONE, index_types=IndexType.ALL,
                            use_chunking=True, enable_crcs=True)
        self._mcap.start(profile=PROFILE, library=f"{FORMAT_NAME}/{FLIGHT_FORMAT_VERSION}")
        schemas = {"info": INFO_SCHEMA, "config": CONFIG_SCHEMA, "frame": FLIGHT_FRAME_SCHEMA, "end": END_SCHEMA,
                   "settings": SETTINGS_SCHEMA, "mavlink": MAVLINK_SCHEMA, "attitude": ATTITUDE_SCHEMA,
                   "fix": FIX_SCHEMA, "event": EVENT_SCHEMA, "pose": POSE_IN_FRAME_SCHEMA,
                   "tf": FRAME_TRANSFORM_SCHEMA}
        ids = {k: self._mcap.register_schema(s["title"], "jsonschema", json.dumps(s).encode())
               for k, s in schemas.items()}
        reg = self._mcap.register_channel
        self._ch = {"info": reg(INFO_TOPIC, "json", ids["info"]), "end": reg(END_TOPIC, "json", ids["end"]),
                    "settings": reg(SETTINGS_TOPIC, "json", ids["settings"]),
                    "event": reg(EVENT_TOPIC, "json", ids["event"]), "fix": reg(FIX_TOPIC, "json", ids["fix"]),
                    "attitude": reg(ATTITUDE_TOPIC, "json", ids["attitude"]),
                    "pose": reg(POSE_TOPIC, "json", ids["pose"]), "tf": reg(TF_TOPIC, "json", ids["tf"]),
                    "rx": reg(MAVLINK_TOPICS["rx"], "json", ids["mavlink"]),
                    "tx": reg(MAVLINK_TOPICS["tx"], "json", ids["mavlink"])}
        self._config_ch = {n: reg(config_topic(n), "json", ids["config"], {"radar": n}) for n in radars}
        self._frame_ch = {n: reg(frame_topic(n), "json", ids["frame"], {"radar": n}) for n in radars}
        self._append(self._ch["info"], self._wall0_ns, info_blob)
        for n, blob in config_blobs.items():
            self._append(self._config_ch[n], self._wall0_ns, blob)
        self._append(self._ch["settings"], self._wall0_ns, _json_bytes(settings, "settings"))
        self._attitude_seq = 0
        self._fix_seq = 0
        os.fsync(self._file.fileno())
        self._fsync_stop = threading.Event()
        self._fsync_thread = None
        if fsync_interval_s:
            self._fsync_thread = threading.Thread(target=self._fsync_loop, name="mifly-recording-fsync", daemon=True)
            self._fsync_thread.start()

    def _fsync_loop(self) -> None:
        while not self._fsync_stop.wait(self._fsync_interval_s):
            try:
                os.fsync(self._file.fileno())
            except (OSError, ValueError):  # closed meanwhile
                return

    @staticmethod
    def _settings_doc(settings: dict) -> dict:
        doc = {"calibration": None, "f_mod_hz": None, "heading_deg": None, "command": [], **settings}
        return _plain(doc)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def log_time_ns(self, t_s: float) -> int:
        """MCAP log time (UTC ns) of host monotonic time ``t_s``."""
        return max(0, self._wall0_ns + round((t_s - self._mono0_s) * 1e9))

    def _append(self, channel_id: int, log_time_ns: int, data: bytes) -> None:
        seq = self._seq.get(channel_id, 0)
        self._seq[channel_id] = seq + 1
        self._mcap.add_message(channel_id, log_time_ns, data, log_time_ns, seq & 0xFFFFFFFF)
        self._file.flush()

    def _sync(self) -> None:
        if self._fsync_interval_s == 0:  # durable after every message, in the writer's thread
            os.fsync(self._file.fileno())

    def _put(self, key: str, channel_id: int, t_s: float, obj: dict, what: str) -> None:
        blob = _json_bytes(obj, what)
        with self._lock:
            if self._closed:
                raise ValueError("recording is closed")
            self._append(channel_id, self.log_time_ns(t_s), blob)
            self.counts[key] = self.counts.get(key, 0) + 1
            self._sync()

    @staticmethod
    def _time(t, name: str) -> float:
        if isinstance(t, bool) or not isinstance(t, (int, float, np.floating)) or not math.isfinite(t):
            raise ValueError(f"{name} must be a finite number, got {t!r}")
        return float(t)

    def write_frame(self, radar: str, payload: bytes, arrival_s: float, frame_number: int, *,
                    timestamp_s: float | None = None, session: int | None = None) -> None:
        """One raw frame: the frame message payload as received, host arrival time, the driver's frame number,
        and (if it differs from ``arrival_s``) the stamp the pipeline used."""
        if radar not in self._frame_ch:
            raise ValueError(f"radar must be one of {sorted(self._frame_ch)}, got {radar!r}")
        if not isinstance(payload, (bytes, bytearray, memoryview)) or len(payload) == 0:
            raise ValueError("payload must be non-empty bytes")
        arrival_s = self._time(arrival_s, "arrival_s")
        if isinstance(frame_number, bool) or not isinstance(frame_number, (int, np.integer)):
            raise ValueError(f"frame_number must be an integer, got {frame_number!r}")
        obj = {"radar": radar, "frame_number": int(frame_number), "arrival_s": arrival_s,
               "payload": base64.b64encode(bytes(payload)).decode("ascii")}
        if timestamp_s is not None:
            obj["timestamp_s"] = self._time(timestamp_s, "timestamp_s")
        if session is not None:
            obj["session"] = int(session)
        blob = _json_bytes(obj, "frame")
        with self._lock:
            if self._closed:
                raise ValueError("recording is closed")
            self._append(self._frame_ch[radar], self.log_time_ns(arrival_s), blob)
            self.frames_written[radar] += 1
            self._sync()

    def write_settings(self, t_s: float, settings: dict) -> None:
        """A later settings message (e.g. a calibration change); it applies to the fixes after it."""
        self._put("settings", self._ch["settings"], self._time(t_s, "t_s"), self._settings_doc(settings),
                  "settings")

    def write_mavlink(self, direction: str, t_host_s: float, raw: bytes, decoded: dict | None = None) -> None:
        """One MAVLink message: ``direction`` "rx" (received; ``t_host_s`` = arrival) or "tx" (sent; = written).
        ``decoded``: pymavlink ``to_dict()`` (``mavpackettype`` names it) or None."""
        if direction not in MAVLINK_TOPICS:
            raise ValueError(f"direction must be 'rx' or 'tx', got {direction!r}")
        if not isinstance(raw, (bytes, bytearray, memoryview)):
            raise ValueError("raw must be bytes")
        t = self._time(t_host_s, "t_host_s")
        fields = None if decoded is None else _plain({k: v for k, v in decoded.items() if k != "mavpackettype"})
        raw = bytes(raw)
        msg_id = None
        if len(raw) >= 10 and raw[0] == 0xFD:
            msg_id = raw[7] | raw[8] << 8 | raw[9] << 16
        elif len(raw) >= 6 and raw[0] == 0xFE:
            msg_id = raw[5]
        obj = {"direction": direction, "t_host_s": t, "raw": base64.b64encode(raw).decode("ascii"),
               "msg_id": msg_id, "name": None if decoded is None else decoded.get("mavpackettype"), "fields": fields}
        self._put(direction, self._ch[direction], t, obj, "mavlink")

    def write_attitude(self, sample: dict) -> int:
        """One attitude sample given to the localizer (ATTITUDE_SCHEMA without ``seq``); returns its ``seq``."""
        with self._lock:
            seq = self._attitude_seq
            self._attitude_seq += 1
        obj = _plain({**sample, "seq": seq})
        self._put("attitude", self._ch["attitude"], self._time(sample["t_s"], "t_s"), obj, "attitude")
        return seq

    def write_fix(self, record: dict) -> int:
        """One fix or NoFix record (FIX_SCHEMA without ``seq``); a fix also goes to ``/pose`` and ``/tf``.
        Returns its ``seq``."""
        if record.get("status") not in ("fix", "nofix"):
            raise ValueError(f"record['status'] must be 'fix' or 'nofix', got {record.get('status')!r}")
        with self._lock:
            seq = self._fix_seq
            self._fix_seq += 1
        obj = _plain({**record, "seq": seq})
        t_s = record.get("t_s")
        t_log = record.get("t_done_s") if t_s is None else t_s
        t_log = self._time(t_log if t_log is not None else self._monotonic_s(), "t_s")
        self._put("fix", self._ch["fix"], t_log, obj, "fix")
        if obj["status"] == "fix":
            ns = self.log_time_ns(t_log)
            self._put("pose", self._ch["pose"], t_log, pose_in_frame(ns, obj["position_m"], obj["quat_wxyz"]),
                      "pose")
            self._put("tf", self._ch["tf"], t_log, frame_transform(ns, obj["position_m"], obj["quat_wxyz"]), "tf")
        return seq

    def write_event(self, t_s: float, kind: str, detail: str = "", reset_counter: int | None = None) -> None:
        """A pipeline event: ``kind`` one of radar-lost, radar-reconnected, attitude-gap, attitude-resumed,
        link-lost, link-restored, reset (free text in ``detail``)."""
        t = self._time(t_s, "t_s")
        self._put("event", self._ch["event"], t, {"t_s": t, "kind": str(kind), "detail": str(detail),
                                                   "reset_counter": reset_counter}, "event")

    def close(self, *, stats: dict | None = None) -> None:
        """End message (frames per radar, ``stats``) and the MCAP summary; idempotent."""
        self._fsync_stop.set()
        if self._fsync_thread is not None:
            self._fsync_thread.join()
        with self._lock:
            if self._closed:
                return
            self._closed = True
            try:
                end = {"frames": dict(self.frames_written), "stats": _plain(stats or {}),
                       "wall_time_ns_at_end": int(self._wall_clock_ns())}
                self._append(self._ch["end"], end["wall_time_ns_at_end"], _json_bytes(end, "stats"))
                self._mcap.finish()
                self._file.flush()
                os.fsync(self._file.fileno())
            finally:
                self._file.close()


# --- reader ---------------------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class RecordedFlightFrame:
    """One recorded frame: ``payload`` as received, ``arrival_s`` (host s), ``timestamp_s`` (the stamp used live;
    = arrival_s in version 1), ``frame_number``, ``session`` (driver reconnect count, 0 if unknown), ``index``
    (0-based within this radar's stream)."""

    radar: str
    frame_number: int
    arrival_s: float
    timestamp_s: float
    payload: bytes
    index: int
    session: int = 0

    @property
    def frame(self) -> RadarFrame:
        """The payload decoded by the codec, stamped with ``timestamp_s`` (and ``arrival_s`` where supported)."""
        from radar_hal.protocol import decode_frame_message

        header, codes = decode_frame_message(self.payload)
        return make_radar_frame(self.frame_number, self.timestamp_s, codes, int(header.rx_mask), self.arrival_s)


def make_radar_frame(frame_number: int, timestamp_s: float, codes, rx_mask: int, arrival_s: float | None):
    """A RadarFrame carrying ``arrival_s`` when this version of RadarFrame has that field."""
    try:
        return RadarFrame(frame_number=frame_number, timestamp_s=timestamp_s, codes=codes, rx_mask=rx_mask,
                          arrival_s=arrival_s)
    except TypeError:
        return RadarFrame(frame_number=frame_number, timestamp_s=timestamp_s, codes=codes, rx_mask=rx_mask)


@dataclass(frozen=True)
class MavlinkRecord:
    """A recorded MAVLink message: ``direction`` "rx"/"tx", ``t_host_s``, ``raw`` bytes, ``decoded`` fields (with
    ``mavpackettype``) or None."""

    direction: str
    t_host_s: float
    raw: bytes
    decoded: dict | None


@dataclass(frozen=True, eq=False)
class AttitudeSamples:
    """Attitude from the recorded ATTITUDE_QUATERNION messages (received order).

    Attributes:
        t_fc_s: (N,) the flight controller's ``time_boot_ms`` / 1000, s.
        t_host_s: (N,) host monotonic arrival time of each message, s.
        q_frd_ned_wxyz: (N, 4) attitude body FRD → NED, Hamilton scalar first (``q1..q4``).
    """

    t_fc_s: np.ndarray
    t_host_s: np.ndarray
    q_frd_ned_wxyz: np.ndarray


class FlightRecordingReader:
    """Read a flight recording (version 2) or a radar recording (version 1); tolerant of a file cut short.

    Attributes: ``path``, ``version``, ``info`` (the info message).
    """

    def __init__(self, path: str | os.PathLike):
        self.path = os.fspath(path)
        if not os.path.isfile(self.path):
            raise RecordingError(f"no such recording: {self.path}")
        self.info: dict | None = None
        self._configs: dict[str, dict] = {}
        self._settings: list[dict] = []
        with open(self.path, "rb") as fh:
            for topic, obj, _ in self._objects(_Scan(fh)):
                if self.info is None:
                    if topic != INFO_TOPIC:
                        raise RecordingError(f"{self.path} does not start with a {INFO_TOPIC} message (found "
                                             f"{topic}): not a {FORMAT_NAME}")
                    if obj.get("format") != FORMAT_NAME:
                        raise RecordingError(f"{self.path} is an MCAP file but not a {FORMAT_NAME}")
                    if obj.get("version") not in (1, FLIGHT_FORMAT_VERSION):
                        raise RecordingError(f"{self.path} has recording format version {obj.get('version')!r}; "
                                             f"this reader understands versions 1 and {FLIGHT_FORMAT_VERSION}")
                    self.info = obj
                elif topic.startswith("/radar/") and topic.endswith("/config"):
                    self._configs[obj["radar"]] = obj["config"]
                elif topic == SETTINGS_TOPIC:
                    self._settings.append(obj)
                    break
                else:
                    break
        if self.info is None:
            raise RecordingError(f"{self.path} holds no {INFO_TOPIC} message (cut before it was written)")
        self.version = int(self.info["version"])

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return None

    def _objects(self, scan):
        for msg, channels in scan.messages():
            ch = channels.get(msg.channel_id)
            if ch is None:
                raise RecordingError(f"message on unknown channel {msg.channel_id} in {self.path}")
            try:
                obj = json.loads(msg.data)
            except ValueError:
                raise RecordingError(f"undecodable message on {ch.topic} in {self.path}") from None
            yield ch.topic, obj, msg

    def _topic(self, want) -> Iterator[tuple[str, dict]]:
        with open(self.path, "rb") as fh:
            for topic, obj, _ in self._objects(_Scan(fh)):
                if want(topic):
                    yield topic, obj

    # --- radar ---
    def radar_configs(self) -> dict[str, dict]:
        """Radar name → its configuration as recorded."""
        return dict(self._configs)

    def chirp_configs(self) -> dict:
        """Radar name → ``ChirpConfig`` from the recorded ``chirp_config`` (RecordingError if absent)."""
        from radar_hal.config import ChirpConfig

        out = {}
        for name, cfg in self._configs.items():
            cc = cfg.get("chirp_config")
            if not isinstance(cc, dict):
                raise RecordingError(f"{self.path}: radar {name}'s config has no chirp_config")
            known = {k: v for k, v in cc.items() if k in ChirpConfig.__dataclass_fields__}
            out[name] = ChirpConfig(**known)
        return out

    def recorded_frames(self, radar: str | None = None) -> Iterator[RecordedFlightFrame]:
        """Frames in file (arrival) order, all radars or only ``radar``'s."""
        if radar is not None and radar not in self._configs:
            raise ValueError(f"radar must be one of {sorted(self._configs)}, got {radar!r}")
        counts: dict[str, int] = {}
        for topic, obj in self._topic(lambda t: t.startswith("/radar/") and t.endswith("/frame")):
            name = obj.get("radar")
            if radar is not None and name != radar:
                continue
            try:
                arrival = float(obj["arrival_s"])
                ts = float(obj.get("timestamp_s", arrival))
                payload = base64.b64decode(obj["payload"], validate=True)
                fn = int(obj["frame_number"])
            except (KeyError, TypeError, ValueError) as exc:
                raise RecordingError(f"malformed frame message on {topic} in {self.path}: {exc!r}") from None
            i = counts.get(name, 0)
            counts[name] = i + 1
            yield RecordedFlightFrame(radar=name, frame_number=fn, arrival_s=arrival, timestamp_s=ts,
                                      payload=payload, index=i, session=int(obj.get("session", 0)))

    def frames(self, radar: str) -> Iterator[RadarFrame]:
        """``radar``'s frames as RadarFrame objects, in arrival order."""
        for f in self.recorded_frames(radar):
            yield f.frame

    # --- settings ---
    def settings(self) -> list[dict]:
        """Every ``/flight/settings`` message, in order (empty for version 1)."""
        if self.version == 1:
            return []
        return [obj for _, obj in self._topic(lambda t: t == SETTINGS_TOPIC)]

    def metadata(self) -> dict:
        """The flight's first settings (calibration dict, ``f_mod_hz``, anchor, heading and its source, command
        line, localizer config, message kind) plus ``info`` (the info message's metadata). Version 1: only
        ``info``, the rest None."""
        first = self._settings[0] if self._settings else {}
        base = {"calibration": None, "calibration_source": None, "f_mod_hz": None, "anchor": None,
                "anchor_source": None, "heading_deg": None, "heading_source": None, "command": None,
                "localizer": None, "message": None, "mavlink": None}
        return {**base, **first, "info": (self.info or {}).get("metadata", {})}

    # --- mavlink / attitude ---
    def mavlink(self, direction: str | None = None) -> list[MavlinkRecord]:
        """MAVLink messages received ("rx"), sent ("tx") or both (None), in file order."""
        if direction is not None and direction not in MAVLINK_TOPICS:
            raise ValueError(f"direction must be 'rx', 'tx' or None, got {direction!r}")
        topics = set(MAVLINK_TOPICS.values()) if direction is None else {MAVLINK_TOPICS[direction]}
        out = []
        for _, obj in self._topic(lambda t: t in topics):
            decoded = None
            if obj.get("fields") is not None or obj.get("name") is not None:
                decoded = {"mavpackettype": obj.get("name"), **(obj.get("fields") or {})}
            out.append(MavlinkRecord(obj["direction"], float(obj["t_host_s"]),
                                     base64.b64decode(obj["raw"]), decoded))
        return out

    def attitude_samples(self) -> AttitudeSamples:
        """Arrays from every received ATTITUDE_QUATERNION (see :class:`AttitudeSamples`)."""
        t_fc, t_host, q = [], [], []
        for m in self.mavlink("rx"):
            d = m.decoded
            if d is None or d.get("mavpackettype") != "ATTITUDE_QUATERNION":
                continue
            t_fc.append(float(d["time_boot_ms"]) / 1000.0)
            t_host.append(m.t_host_s)
            q.append([float(d["q1"]), float(d["q2"]), float(d["q3"]), float(d["q4"])])
        return AttitudeSamples(np.asarray(t_fc, dtype=float), np.asarray(t_host, dtype=float),
                               np.asarray(q, dtype=float).reshape(-1, 4))

    def imu_samples(self) -> list[dict]:
        """The anchor-referred attitude samples as given to the localizer (ATTITUDE_SCHEMA), in seq order."""
        return [obj for _, obj in self._topic(lambda t: t == ATTITUDE_TOPIC)]

    def imu_log(self):
        """All of :meth:`imu_samples` as one ``mifly.core.imu.ImuLog`` (duplicate/out-of-order times dropped)."""
        from mifly.core.imu import ImuLog

        t, rpy = [], []
        for s in self.imu_samples():
            if t and s["t_s"] <= t[-1]:
                continue
            t.append(s["t_s"])
            rpy.append(s["rpy_rad"])
        return ImuLog(np.asarray(t, dtype=float), np.asarray(rpy, dtype=float).reshape(-1, 3))

    # --- results ---
    def fixes(self) -> list[dict]:
        """Every fix / NoFix record (FIX_SCHEMA), in order."""
        return [obj for _, obj in self._topic(lambda t: t == FIX_TOPIC)]

    def events(self) -> list[dict]:
        return [obj for _, obj in self._topic(lambda t: t == EVENT_TOPIC)]

    def poses(self) -> list[dict]:
        """The ``/pose`` messages (foxglove.PoseInFrame)."""
        return [obj for _, obj in self._topic(lambda t: t == POSE_TOPIC)]

    def summary(self) -> dict:
        """Messages per topic, and whether the file was closed (``complete``) or cut (``truncated``)."""
        counts: dict[str, int] = {}
        end = None
        with open(self.path, "rb") as fh:
            scan = _Scan(fh)
            for topic, obj, _ in self._objects(scan):
                counts[topic] = counts.get(topic, 0) + 1
                if topic == END_TOPIC:
                    end = obj
            return {"version": self.version, "topics": counts, "end": end, "complete": scan.complete,
                    "truncated": scan.truncated}


def open_v1(path) -> RecordingReader:
    """The version-1 reader of ``radar_hal.recording`` (kept for callers that need its exact API)."""
    return RecordingReader(path)
