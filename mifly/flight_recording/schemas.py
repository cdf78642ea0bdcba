"""Format version 2, the flight recording: its topics and the JSON schemas of the channels it adds to version 1
(hw_docs/recording-format.md §8), and the Foxglove well-known schemas ``foxglove.PoseInFrame`` /
``foxglove.FrameTransform`` with the functions building those messages from a fix (position m, quaternion w x y z,
body → anchor). The schema titles (``mifly.flight.Settings``, ``mifly.imu.Attitude``, …) are names inside the file
format, not module paths.
"""
from __future__ import annotations

from radar_hal.recording.schemas import FRAME_SCHEMA

FLIGHT_FORMAT_VERSION = 2
SETTINGS_TOPIC = "/flight/settings"
EVENT_TOPIC = "/flight/event"
FIX_TOPIC = "/localizer/fix"
ATTITUDE_TOPIC = "/imu/attitude"
POSE_TOPIC = "/pose"
TF_TOPIC = "/tf"
MAVLINK_TOPICS = {"rx": "/mavlink/rx", "tx": "/mavlink/tx"}
EKF_STEPS_TOPIC = "/ekf/steps"
EKF_POSE_TOPIC = "/ekf/pose"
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
        "rate_rad_s": {"type": ["array", "null"], "items": {"type": "number"},
                       "description": "body rate sent with the sample, body frame df (x right, y forward, z up), "
                                      "rad/s; null when the autopilot sent none"},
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
        "imu": {"type": ["object", "null"], "description": "{first, last}: attitude seq range given to the localizer; "
                "with propagated_s, until_s, attitude_sigma_rad when the window was propagated past sample last"},
        "position_m": {"type": ["array", "null"], "items": {"type": "number"}},
        "quat_wxyz": {"type": ["array", "null"], "items": {"type": "number"}},
        "covariance_m2": {"type": ["array", "null"], "items": {"type": "number"}, "description": "3×3 row-major"},
        "snr_db": {"type": ["object", "null"]},
        "t_done_s": {"type": ["number", "null"], "description": "host s when the localizer returned"},
        "sent": {"type": "boolean"},
        "t_sent_s": {"type": ["number", "null"], "description": "host s when its MAVLink bytes were written"},
        "reset_counter": {"type": ["integer", "null"]},
        "velocity_m_s": {"type": "array", "items": {"type": "number"},
                         "description": "anchor-frame velocity sent with the fix (m/s), when one was"},
        "velocity_cov_m2_s2": {"type": "array", "items": {"type": "number"}, "description": "its 3×3, row-major"},
        "anchors": {"type": "array", "items": {"type": "string"},
                    "description": "a site-frame pose: the ids of the anchors fused into it"},
        "rejected": {"type": "object", "description": "a site-frame pose: {anchor id: why its fix was left out}"},
        "fallback": {"type": "boolean", "description": "--method ekf: a single-shot fix made while the filter's "
                     "covariance was not trusted (the fallback)"},
        "output": {"type": ["string", "null"], "description": "--method ekf fallback: 'single' when passed on to the "
                   "send gate in the filter's place"},
        "switch": {"type": ["object", "null"], "description": "--method ekf fallback: the switch of source this fix "
                   "reported (t_s, to, since_s, step_m, mahalanobis, reset, reason)"},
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

EKF_STEPS_SCHEMA = {
    "$schema": _S, "title": "mifly.ekf.Steps",
    "description": "The steps the live IMU-radar filter took (mifly run --method ekf), in order, since the previous "
                   "message: [\"imu\", t, gx, gy, gz, ax, ay, az] (IMU clock s, body df rad/s and m/s²), [\"att\", "
                   "t, R_df_a row-major (9)], [\"obs\", radar, index, frame_number, t_frame_s] (the frame's "
                   "observation is recomputed from the recorded frame), [\"exp\", t_limit] (the horizon expired), "
                   "[\"drn\"], [\"fix\", index_h, index_v, frame_number_h, frame_number_v, first, last, "
                   "propagated_s, until_s, attitude_sigma_rad] (a single-shot fix of the fallback).",
    "type": "object",
    "properties": {"t_s": {"type": "number", "description": "host time the batch was written"},
                   "steps": {"type": "array", "items": {"type": "array"}}},
    "required": ["t_s", "steps"],
}

EKF_POSE_SCHEMA = {
    "$schema": _S, "title": "mifly.ekf.Pose",
    "description": "One output of the live IMU-radar filter: after a radar frame, or from the IMU alone (coast).",
    "type": "object",
    "properties": {
        "seq": {"type": "integer"}, "t_s": {"type": "number", "description": "the pose instant, host clock"},
        "source": {"type": "string", "enum": ["H", "V", "coast"]},
        "frame": {"type": ["array", "null"], "description": "[radar, index] of the frame"},
        "valid": {"type": "boolean"}, "reason": {"type": "string"}, "reset": {"type": "boolean"},
        "position_m": {"type": "array"}, "velocity_m_s": {"type": "array"}, "quat_wxyz": {"type": "array"},
        "covariance": {"type": "array", "description": "6 × 6 of position and velocity, row-major"},
        "position_sigma_m": {"type": ["number", "null"]},
        "accepted": {"type": ["boolean", "null"]}, "nis": {"type": ["number", "null"]},
        "dof": {"type": ["integer", "null"]}, "update_reason": {"type": ["string", "null"]},
        "consistency": {"type": "string"}, "nis_window": {"type": ["number", "null"]},
        "sent": {"type": "boolean"}, "reset_counter": {"type": ["integer", "null"]},
        "t_sent_s": {"type": ["number", "null"]}, "not_sent_reason": {"type": ["string", "null"]},
        "output": {"type": ["string", "null"], "description": "'filter' when the fallback rule passed it on to the "
                   "send gate; null when held (single-shot fixes went out instead) or not valid"},
        "switch": {"type": ["object", "null"], "description": "the switch back from the fallback this pose reported"}},
    "required": ["seq", "t_s", "source", "valid"],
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
