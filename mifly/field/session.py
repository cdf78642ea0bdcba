"""One field session, as ``mifly run`` and ``mifly rehearse`` fly it: open both radars and the flight-controller
link, run :class:`mifly.field.pipeline.LivePipeline` (recording the flight when asked), close everything, and
return its :class:`mifly.field.pipeline.RunSummary`.

What the caller supplies beyond the settings: a :class:`BoardAccess` (how a board's failures are reported, and
how its settings are described as plain JSON — the CLI's own, so errors end as one line with an exit code) and,
optionally, callbacks for the status (``on_status(dict)``, e.g. the CLI's display) and the start of streaming
(``on_ready(pipeline)``). A session that cannot start for a reason the operator can act on raises
:class:`SessionError`.
"""
from __future__ import annotations

import json
import logging
import os
import threading
import time
from dataclasses import dataclass
from typing import Any, Callable, ContextManager

__all__ = ["BoardAccess", "SessionError", "open_radars", "run_field"]


class SessionError(Exception):
    """A session that cannot start. ``kind``: ``"settings"`` (the localizer refuses the calibration or anchor
    settings), ``"recording"`` (the recording file cannot be written), ``"mavlink"`` (the flight-controller
    connection cannot be opened)."""

    def __init__(self, message: str, kind: str):
        super().__init__(message)
        self.kind = kind


@dataclass(frozen=True)
class BoardAccess:
    """What the session needs from its caller to open and describe the radar boards.

    Attributes:
        errors: ``errors(port)`` → a context manager around every exchange with the board(s) named ``port``
            (the CLI's turns a driver error into one line with an exit code).
        describe: ``describe(driver)`` → the board's settings as plain JSON (recorded; holds
            ``min_frame_interval_s``); stops the automatic trigger.
        to_json: a driver reply or settings object (dataclass, named tuple, …) → plain JSON values.
    """

    errors: Callable[[str], ContextManager]
    describe: Callable[[Any], dict]
    to_json: Callable[[Any], Any]


def open_radars(ports: dict, access: BoardAccess, radars: dict, *, radar_kwargs: dict,
                frame_interval_s: dict | None = None) -> dict:
    """Open the Position2Go at ``ports[name]`` for H then V with ``radar_kwargs``, adding each to ``radars`` as soon
    as it is open (so the caller's clean-up closes what was opened when a later one fails). Returns each radar's
    settings: ``{"port", **describe(driver), "frame_interval_s"}`` (the given interval, else the board's minimum)."""
    from radar_hal.driver import Position2Go

    configs = {}
    for name in ("H", "V"):
        port = ports[name]
        with access.errors(port):
            p = Position2Go(port, **radar_kwargs)
            p.open()
            radars[name] = p
            cfg = access.describe(p)
        interval = (frame_interval_s or {}).get(name) or cfg["min_frame_interval_s"]
        configs[name] = {"port": port, **cfg, "frame_interval_s": interval}
    return configs


def run_field(*, ports: dict, mavlink_url: str, f_mod_hz: dict, calibration, heading_deg: float, heading_source: str,
              record: str | None, seconds: float | None, board_access: BoardAccess, message: str = "odometry",
              anchor_settings=None, anchor_source: str | None = None, calibration_source: str | None = None,
              frame_interval_s: dict | None = None, command: list | None = None, stop: threading.Event | None = None,
              on_status=None, on_ready=None, link_kwargs: dict | None = None, pipeline_config=None,
              localizer_config=None, radar_kwargs: dict | None = None, logger: logging.Logger | None = None,
              wait_link_s: float = 5.0, metadata: dict | None = None):
    """Open both radars and the flight-controller link, run :class:`mifly.field.pipeline.LivePipeline`, close
    everything; returns the :class:`RunSummary`. ``on_ready(pipeline)`` is called once streaming starts (rehearse
    uses it). Before streaming, waits up to ``wait_link_s`` for the flight controller's heartbeat and clock mapping
    (then runs anyway: poses are sent once the link is up). ``command``: the invoking command's words, recorded.
    Device and link errors propagate (through ``board_access.errors``); a session that cannot start raises
    :class:`SessionError`."""
    from mifly.core.localizer import Localizer, LocalizerConfig
    from mifly.field.mavlink.link import FlightControllerLink, LinkError
    from mifly.field.pipeline import LivePipeline
    from mifly.field.worker import call_with_timeout
    from mifly.flight_recording import FlightRecordingWriter

    lcfg = localizer_config or LocalizerConfig()
    radars = {}
    writer = link = None
    try:
        # a pulled cable is waited for (10 min) rather than ending the flight's localization
        configs = open_radars(ports, board_access, radars, frame_interval_s=frame_interval_s,
                              radar_kwargs={"reconnect_timeout_s": 600.0} if radar_kwargs is None else radar_kwargs)
        chirp = {n: radars[n].chirp_config() for n in radars}
        try:
            localizer = Localizer(chirp, f_mod_hz, calibration, lcfg)
        except ValueError as exc:
            raise SessionError(f"cannot localize with these settings: {exc}", "settings") from None
        if record is not None:
            settings = {"calibration": None if calibration is None else calibration.to_dict(),
                        "calibration_source": calibration_source, "f_mod_hz": f_mod_hz, "anchor": anchor_settings,
                        "anchor_source": anchor_source, "heading_deg": heading_deg, "heading_source": heading_source,
                        "command": command, "message": message, "mavlink": mavlink_url,
                        "localizer": board_access.to_json(lcfg)}
            try:
                writer = FlightRecordingWriter(record, radars=configs, settings=settings,
                                               metadata={"host": os.uname().nodename, **(metadata or {})})
            except OSError as exc:
                raise SessionError(f"cannot write {record}: {exc.strerror or exc}", "recording") from None
        pipeline = LivePipeline(radars, localizer, heading_deg=heading_deg, heading_source=heading_source,
                                recorder=writer, message=message, config=pipeline_config,
                                frame_interval_s={n: configs[n]["frame_interval_s"] for n in radars}, logger=logger)
        pipeline.warm_up(chirp)
        try:
            link = FlightControllerLink(mavlink_url, heading_deg=heading_deg, on_message=pipeline.on_mavlink,
                                        **({"link_timeout_s": 0.5} if link_kwargs is None else link_kwargs))
        except LinkError as exc:
            raise SessionError(str(exc), "mavlink") from None
        pipeline.link = link
        link.start()
        t_wait = time.monotonic()
        if not (link.wait_heartbeat(wait_link_s)
                and link.wait_synced(max(0.0, wait_link_s - (time.monotonic() - t_wait)))):
            (logger or logging.getLogger("mifly.run")).warning(
                "no flight controller clock mapping after %.1f s (%s): localizing and recording; poses are sent "
                "once the link is up", wait_link_s, link.state.reason)
        if on_ready is not None:
            on_ready(pipeline)
        with board_access.errors(f"{ports['H']} / {ports['V']}"):
            summary = pipeline.run(seconds, stop=stop, on_status=on_status)
        if writer is not None:
            writer.write_event(time.monotonic(), "end", json.dumps(summary.to_json()))
        return summary
    finally:
        if link is not None:
            link.stop()
        call_with_timeout([p.close for p in radars.values()], 5.0, logger or logging.getLogger("mifly.run"),
                          "close a radar")
        if writer is not None:
            writer.close(stats={n: board_access.to_json(p.stats) for n, p in radars.items()})
