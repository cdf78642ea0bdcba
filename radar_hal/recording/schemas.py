"""Format version 1 of the radar recording: its name, profile, topics and the JSON schemas of its four channels
(hw_docs/recording-format.md §2). The flight recordings of version 2 (``mifly.flight_recording``) reuse all of them
and add channels. The schema titles (``mifly.radar.Frame``, …) are names inside the file format."""
from __future__ import annotations

FORMAT_NAME = "mifly-radar-recording"
FORMAT_VERSION = 1
PROFILE = "mifly-radar"

INFO_TOPIC = "/recording/info"
END_TOPIC = "/recording/end"


def frame_topic(radar: str) -> str:
    return f"/radar/{radar}/frame"


def config_topic(radar: str) -> str:
    return f"/radar/{radar}/config"


# --- JSON schemas (draft 2020-12, as Foxglove expects for "jsonschema" channels) ------------------------------------
FRAME_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "mifly.radar.Frame",
    "description": "One Position2Go frame message payload exactly as received, with its host arrival time.",
    "type": "object",
    "properties": {
        "radar": {"type": "string", "description": "radar name, e.g. H or V"},
        "frame_number": {"type": "integer", "description": "frame counter as the driver delivered it"},
        "arrival_s": {"type": "number", "description": "host monotonic clock when the message finished arriving, s"},
        "payload": {"type": "string", "contentEncoding": "base64",
                    "description": "frame message payload (code 0x00, 18-byte header, packed 12-bit samples)"},
        "timing": {"type": "object",
                   "description": "the stamp's other inputs (radar_hal.timebase.FrameTiming.to_dict): trigger run "
                                  "epoch (null = manual), frame_interval_s, acquisition_s, readout_s, "
                                  "link_latency_s, link_bytes_per_s (null = instantaneous)"},
    },
    "required": ["radar", "frame_number", "arrival_s", "payload"],
}
CONFIG_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "mifly.radar.Config",
    "description": "A radar's configuration as read from the device before capturing.",
    "type": "object",
    "properties": {
        "radar": {"type": "string"},
        "config": {"type": "object", "description": "firmware info, device info, frame format, FMCW, ADC, timing"},
    },
    "required": ["radar", "config"],
}
INFO_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "mifly.recording.Info",
    "type": "object",
    "properties": {
        "format": {"const": FORMAT_NAME},
        "version": {"type": "integer"},
        "radars": {"type": "array", "items": {"type": "string"}},
        "wall_time_ns_at_start": {"type": "integer", "description": "host UTC clock at open, ns since Unix epoch"},
        "monotonic_s_at_start": {"type": "number", "description": "host monotonic clock at open, s"},
        "metadata": {"type": "object"},
    },
    "required": ["format", "version", "radars", "wall_time_ns_at_start", "monotonic_s_at_start"],
}
END_SCHEMA = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "mifly.recording.End",
    "type": "object",
    "properties": {
        "frames": {"type": "object", "additionalProperties": {"type": "integer"},
                   "description": "frames written per radar"},
        "stats": {"type": "object", "description": "capture statistics per radar (frames, dropped, ...)"},
        "wall_time_ns_at_end": {"type": "integer"},
    },
    "required": ["frames", "wall_time_ns_at_end"],
}
