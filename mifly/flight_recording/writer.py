"""``FlightRecordingWriter``: write a flight recording (format version 2) as the live pipeline or a simulator runs.

The container is version 1's (``radar_hal.recording.mcap_io``: one CRC-checked chunk per message, handed to the
OS before a ``write_*`` returns); this module adds the flight's channels and turns numpy values into plain JSON
(NaN and infinity become ``null``). Times passed in are host monotonic seconds.
"""
from __future__ import annotations

import base64
import math
import os
import threading
import time
from typing import Callable

import numpy as np

from mifly.flight_recording.schemas import (ATTITUDE_SCHEMA, ATTITUDE_TOPIC, EKF_POSE_SCHEMA, EKF_POSE_TOPIC,
                                            EKF_STEPS_SCHEMA, EKF_STEPS_TOPIC, EVENT_SCHEMA, EVENT_TOPIC, FIX_SCHEMA,
                                            FIX_TOPIC, FLIGHT_FORMAT_VERSION, FLIGHT_FRAME_SCHEMA,
                                            FRAME_TRANSFORM_SCHEMA, MAVLINK_SCHEMA, MAVLINK_TOPICS,
                                            POSE_IN_FRAME_SCHEMA, POSE_TOPIC, SETTINGS_SCHEMA, SETTINGS_TOPIC,
                                            TF_TOPIC, frame_transform, pose_in_frame)
from radar_hal.recording.mcap_io import ChunkedMcapWriter, json_bytes
from radar_hal.recording.schemas import (CONFIG_SCHEMA, END_SCHEMA, END_TOPIC, FORMAT_NAME, INFO_SCHEMA, INFO_TOPIC,
                                         PROFILE, config_topic, frame_topic)
from radar_hal.recording.writer import check_writer_args, opening_messages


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
    positive). With ``io_thread`` every system call on the file (write, flush, the periodic fsync) runs in the
    writer's own I/O thread instead (:class:`radar_hal.recording.mcap_io.ChunkedMcapWriter` ``background``), so that the disk never
    delays the thread that writes — the live loop: on ext4 a write waits while an fsync of the same file commits,
    whichever thread fsyncs; ``write_*`` then returns once the message is built and queued, and the OS has it as soon
    as the disk allows.

    Args:
        path: file to create (replaced if it exists).
        radars: radar name (``H``, ``V``) → configuration as read from the device (plain JSON; must hold
            ``chirp_config`` — the ``ChirpConfig`` fields — for offline localization; see
            :func:`radar_config_from_chirp`).
        settings: the first ``/flight/settings`` message (SETTINGS_SCHEMA); ``write_settings`` adds later ones.
        metadata: free-form JSON in the info message (host, tool version, ...).
        fsync_interval_s: 0 = fsync after every message, None = never (the OS still has every message).
        wall_clock_ns, monotonic_s: clocks mapping host monotonic seconds to MCAP log times (UTC ns).
        ekf: also the live IMU-radar filter's channels ``/ekf/steps`` and ``/ekf/pose`` (``write_ekf_steps``,
            ``write_ekf_pose``).
        io_thread: the file's system calls in an I/O thread of the writer (above); not with ``fsync_interval_s`` 0.
    """

    def __init__(self, path: str | os.PathLike, *, radars: dict[str, dict], settings: dict,
                 metadata: dict | None = None, fsync_interval_s: float | None = 1.0,
                 wall_clock_ns: Callable[[], int] = time.time_ns, monotonic_s: Callable[[], float] = time.monotonic,
                 ekf: bool = False, io_thread: bool = False):
        check_writer_args(radars, fsync_interval_s)
        if io_thread and fsync_interval_s == 0:
            raise ValueError("io_thread: fsync_interval_s 0 (durable after every message) needs the writer's own "
                             "thread; give a positive interval or None")
        if not isinstance(settings, dict):
            raise ValueError(f"settings must be a dict, got {type(settings).__name__}")
        settings = self._settings_doc(settings)
        self._wall0_ns, self._mono0_s, info_blob, config_blobs = opening_messages(
            radars, metadata, FLIGHT_FORMAT_VERSION, wall_clock_ns, monotonic_s)
        self._monotonic_s = monotonic_s
        self._wall_clock_ns = wall_clock_ns
        self.path = os.fspath(path)
        self._counter_lock = threading.Lock()  # the attitude and fix seq counters
        self._fsync_interval_s = fsync_interval_s
        self.frames_written: dict[str, int] = {n: 0 for n in radars}
        self._seq: dict[int, int] = {}
        self.counts: dict[str, int] = {}
        # io_thread: its I/O thread also does the periodic fsync (no second thread that only asks for one)
        self._mcap = ChunkedMcapWriter(self.path, profile=PROFILE, library=f"{FORMAT_NAME}/{FLIGHT_FORMAT_VERSION}",
                                       background=io_thread, fsync_interval_s=fsync_interval_s if io_thread else None)
        ids = self._mcap.register_json_schemas({
            "info": INFO_SCHEMA, "config": CONFIG_SCHEMA, "frame": FLIGHT_FRAME_SCHEMA, "end": END_SCHEMA,
            "settings": SETTINGS_SCHEMA, "mavlink": MAVLINK_SCHEMA, "attitude": ATTITUDE_SCHEMA, "fix": FIX_SCHEMA,
            "event": EVENT_SCHEMA, "pose": POSE_IN_FRAME_SCHEMA, "tf": FRAME_TRANSFORM_SCHEMA})
        reg = self._mcap.json_channel
        self._ch = {"info": reg(INFO_TOPIC, ids["info"]), "end": reg(END_TOPIC, ids["end"]),
                    "settings": reg(SETTINGS_TOPIC, ids["settings"]), "event": reg(EVENT_TOPIC, ids["event"]),
                    "fix": reg(FIX_TOPIC, ids["fix"]), "attitude": reg(ATTITUDE_TOPIC, ids["attitude"]),
                    "pose": reg(POSE_TOPIC, ids["pose"]), "tf": reg(TF_TOPIC, ids["tf"]),
                    "rx": reg(MAVLINK_TOPICS["rx"], ids["mavlink"]), "tx": reg(MAVLINK_TOPICS["tx"], ids["mavlink"])}
        if ekf:  # the live filter's channels (mifly run --method ekf); other recordings have none
            eids = self._mcap.register_json_schemas({"ekf_steps": EKF_STEPS_SCHEMA, "ekf_pose": EKF_POSE_SCHEMA})
            self._ch["ekf_steps"] = reg(EKF_STEPS_TOPIC, eids["ekf_steps"])
            self._ch["ekf_pose"] = reg(EKF_POSE_TOPIC, eids["ekf_pose"])
        self._config_ch = {n: reg(config_topic(n), ids["config"], {"radar": n}) for n in radars}
        self._frame_ch = {n: reg(frame_topic(n), ids["frame"], {"radar": n}) for n in radars}
        self._append(self._ch["info"], self._wall0_ns, info_blob)
        for n, blob in config_blobs.items():
            self._append(self._config_ch[n], self._wall0_ns, blob)
        self._append(self._ch["settings"], self._wall0_ns, json_bytes(settings, "settings"))
        self._attitude_seq = 0
        self._fix_seq = 0
        self._ekf_seq = 0
        self._mcap.fsync()
        self._fsync_stop = threading.Event()
        self._fsync_thread = None
        if fsync_interval_s and not io_thread:
            self._fsync_thread = threading.Thread(target=self._fsync_loop, name="mifly-recording-fsync", daemon=True)
            self._fsync_thread.start()

    def _fsync_loop(self) -> None:
        while not self._fsync_stop.wait(self._fsync_interval_s):
            try:
                self._mcap.fsync()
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
        self._mcap.append(channel_id, log_time_ns, data, seq)

    def _sync(self) -> None:
        if self._fsync_interval_s == 0:  # durable after every message, in the writer's thread
            self._mcap.fsync()

    def _put(self, key: str, channel_id: int, t_s: float, obj: dict, what: str) -> None:
        blob = json_bytes(obj, what)
        with self._mcap.appending():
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
        blob = json_bytes(obj, "frame")
        with self._mcap.appending():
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
        with self._counter_lock:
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
        with self._counter_lock:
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

    def _ekf_channel(self, key: str) -> int:
        if key not in self._ch:
            raise ValueError("this recording was opened without the live filter's channels (ekf=True)")
        return self._ch[key]

    def write_ekf_steps(self, t_s: float, steps: list) -> None:
        """A batch of the live filter's steps (EKF_STEPS_SCHEMA), in the order they were taken."""
        if not isinstance(steps, list):
            raise ValueError(f"steps must be a list, got {type(steps).__name__}")
        t = self._time(t_s, "t_s")
        self._put("ekf_steps", self._ekf_channel("ekf_steps"), t, {"t_s": t, "steps": steps}, "ekf steps")

    def write_ekf_pose(self, record: dict) -> int:
        """One live filter output (EKF_POSE_SCHEMA without ``seq``); a valid one also goes to ``/pose`` and
        ``/tf``. Returns its ``seq``."""
        with self._counter_lock:
            seq = self._ekf_seq
            self._ekf_seq += 1
        obj = _plain({**record, "seq": seq})
        t = self._time(record["t_s"], "t_s")
        self._put("ekf_pose", self._ekf_channel("ekf_pose"), t, obj, "ekf pose")
        if obj.get("valid"):
            ns = self.log_time_ns(t)
            self._put("pose", self._ch["pose"], t, pose_in_frame(ns, obj["position_m"], obj["quat_wxyz"]), "pose")
            self._put("tf", self._ch["tf"], t, frame_transform(ns, obj["position_m"], obj["quat_wxyz"]), "tf")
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

        def write_end() -> None:
            end = {"frames": dict(self.frames_written), "stats": _plain(stats or {}),
                   "wall_time_ns_at_end": int(self._wall_clock_ns())}
            self._append(self._ch["end"], end["wall_time_ns_at_end"], json_bytes(end, "stats"))

        self._mcap.close(write_end)
