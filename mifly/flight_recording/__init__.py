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

Modules: ``schemas`` (topics, the JSON schemas version 2 adds, the Foxglove pose messages), ``writer``
(:class:`FlightRecordingWriter`, :func:`radar_config_from_chirp`), ``reader`` (:class:`FlightRecordingReader` and
the records it returns). The container and format version 1 are ``radar_hal.recording``'s.
"""
from mifly.flight_recording.reader import (AttitudeSamples, FlightRecordingReader, MavlinkRecord, RecordedFlightFrame,
                                           make_radar_frame, open_v1)
from mifly.flight_recording.schemas import (ANCHOR_FRAME_ID, ATTITUDE_SCHEMA, ATTITUDE_TOPIC, BODY_FRAME_ID,
                                            EVENT_SCHEMA, EVENT_TOPIC, FIX_SCHEMA, FIX_TOPIC, FLIGHT_FORMAT_VERSION,
                                            FLIGHT_FRAME_SCHEMA, FRAME_TRANSFORM_SCHEMA, MAVLINK_SCHEMA,
                                            MAVLINK_TOPICS, POSE_IN_FRAME_SCHEMA, POSE_TOPIC, SETTINGS_SCHEMA,
                                            SETTINGS_TOPIC, TF_TOPIC, foxglove_time, frame_transform, pose_in_frame)
from mifly.flight_recording.writer import FlightRecordingWriter, radar_config_from_chirp
from radar_hal.recording.mcap_io import RecordingError

__all__ = ["FlightRecordingWriter", "FlightRecordingReader", "RecordedFlightFrame", "MavlinkRecord",
           "AttitudeSamples", "RecordingError", "FLIGHT_FORMAT_VERSION", "radar_config_from_chirp",
           "POSE_IN_FRAME_SCHEMA", "FRAME_TRANSFORM_SCHEMA", "FIX_SCHEMA", "ANCHOR_FRAME_ID", "BODY_FRAME_ID",
           "foxglove_time", "pose_in_frame", "frame_transform"]
