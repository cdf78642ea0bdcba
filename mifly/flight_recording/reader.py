"""``FlightRecordingReader``: read a flight recording (format version 2) or a radar recording (version 1), also one
cut short, through the damage-tolerant scan of ``radar_hal.recording.mcap_io``.

Frames come back as :class:`RecordedFlightFrame` (payload as received, host arrival time, the stamp used live),
MAVLink as :class:`MavlinkRecord`, the received attitude as :class:`AttitudeSamples` arrays; settings, attitude
samples given to the localizer, fixes and events as the dicts recorded (schemas in ``mifly.flight_recording.schemas``).
"""
from __future__ import annotations

import base64
import os
from dataclasses import dataclass
from typing import Iterator

import numpy as np

from mifly.flight_recording.schemas import (ATTITUDE_TOPIC, EKF_POSE_TOPIC, EKF_STEPS_TOPIC, EVENT_TOPIC, FIX_TOPIC,
                                            FLIGHT_FORMAT_VERSION, MAVLINK_TOPICS, POSE_TOPIC, SETTINGS_TOPIC)
from radar_hal.frame import RadarFrame
from radar_hal.recording.mcap_io import McapScan, RecordingError, json_messages
from radar_hal.recording.reader import RecordingReader, check_info_message
from radar_hal.recording.schemas import END_TOPIC, INFO_TOPIC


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
            for topic, obj, _ in json_messages(McapScan(fh), self.path, skip_orphans=False):
                if self.info is None:
                    self.info = check_info_message(self.path, topic, obj, (1, FLIGHT_FORMAT_VERSION),
                                                   f"versions 1 and {FLIGHT_FORMAT_VERSION}")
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

    def _topic(self, want) -> Iterator[tuple[str, dict]]:
        with open(self.path, "rb") as fh:
            for topic, obj, _ in json_messages(McapScan(fh), self.path, skip_orphans=False):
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

    def ekf_steps(self) -> list:
        """Every step the live IMU-radar filter took (``/ekf/steps``, EKF_STEPS_SCHEMA), in order; empty for a
        recording made without ``--method ekf``."""
        out: list = []
        for _, obj in self._topic(lambda t: t == EKF_STEPS_TOPIC):
            steps = obj.get("steps") if isinstance(obj, dict) else None
            if not isinstance(steps, list):
                raise RecordingError(f"malformed {EKF_STEPS_TOPIC} message in {self.path}: no steps list")
            out.extend(steps)
        return out

    def ekf_poses(self) -> list[dict]:
        """Every live filter output (``/ekf/pose``, EKF_POSE_SCHEMA), in order."""
        return [obj for _, obj in self._topic(lambda t: t == EKF_POSE_TOPIC)]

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
            scan = McapScan(fh)
            for topic, obj, _ in json_messages(scan, self.path, skip_orphans=False):
                counts[topic] = counts.get(topic, 0) + 1
                if topic == END_TOPIC:
                    end = obj
            return {"version": self.version, "topics": counts, "end": end, "complete": scan.complete,
                    "truncated": scan.truncated}


def open_v1(path) -> RecordingReader:
    """The version-1 reader of ``radar_hal.recording`` (kept for callers that need its exact API)."""
    return RecordingReader(path)
