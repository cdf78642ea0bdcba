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

__all__ = ["BoardAccess", "SessionError", "open_radars", "run_field", "REFUSED_EVENTS_PER_CAUSE", "signing_note",
           "trust_json"]

#: refused MAVLink messages recorded as events, per cause (the rest are counted in the end event).
REFUSED_EVENTS_PER_CAUSE = 20


def trust_json(trust: dict, fc_stats: dict | None = None) -> dict:
    """A run's MAVLink trust for its JSON summary (``signing``, ``link_id``, ``fc_link_id``, ``fc``,
    ``fc_chosen_by``, ``refused`` by cause, ``refused_total``) — never the key; with ``fc_stats`` (an emulated flight
    controller's) also ``fc_refused_signature``, what it refused for a bad or missing signature."""
    out = {k: trust.get(k) for k in ("signing", "link_id", "fc_link_id", "fc", "fc_chosen_by", "refused",
                                     "refused_total")}
    if fc_stats is not None:
        out["fc_refused_signature"] = fc_stats.get("rx_refused_signature", 0)
    return out


def imu_report(link, requested_hz: float) -> dict:
    """The HIGHRES_IMU stream of a link: ``{"requested_hz", "received", "interval_result"}`` (messages received;
    the MAV_RESULT the flight controller answered the interval request with, None if it never answered)."""
    from pymavlink.dialects.v20 import common as mavlink2

    st = link.stats()
    return {"requested_hz": float(requested_hz), "received": int(st.get("highres_imu", 0)),
            "interval_result": st.get("message_interval_result", {}).get(mavlink2.MAVLINK_MSG_ID_HIGHRES_IMU)}


def signing_note(signing_key: bytes | None, link_id: int) -> dict:
    """What a recording notes about signing: ``{"enabled": bool, "link_id": int | None}`` — never the key."""
    return {"enabled": signing_key is not None, "link_id": int(link_id) if signing_key is not None else None}


class _RefusedEvents:
    """The link's ``on_refused``: the first :data:`REFUSED_EVENTS_PER_CAUSE` refusals of each cause become
    recording events (kind ``mavlink-refused``; message type, sender, cause — never the bytes' meaning trusted)."""

    def __init__(self, writer):
        self.writer = writer
        self.counts: dict = {}

    def __call__(self, event, cause: str) -> None:
        n = self.counts.get(cause, 0)
        self.counts[cause] = n + 1
        if self.writer is None or n >= REFUSED_EVENTS_PER_CAUSE:
            return
        src = "" if event.src is None else f" from system {event.src[0]} component {event.src[1]}"
        try:
            self.writer.write_event(float(event.t_host_s), "mavlink-refused", f"{cause}: {event.msg_type}{src}")
        except (ValueError, OSError):
            pass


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


#: A warm-up (the estimator's compile or cache load) longer than this, s, is a compile: the person is told.
COMPILE_NOTICE_AFTER_S = 3.0


def warm_up_announced(calls, notice) -> None:
    """Run the warm-up ``calls`` (each compiles or loads the estimator's kernels); one that outlasts
    :data:`COMPILE_NOTICE_AFTER_S` is a compile (the first run after an install or an update takes about a
    minute), which ``notice(message)`` tells the person instead of a silent wait."""
    timer = threading.Timer(COMPILE_NOTICE_AFTER_S, notice, args=(
        "compiling the localizer's estimator (the first run after an install or an update takes about a minute; "
        "later runs load it from numba's cache)",))
    timer.daemon = True
    timer.start()
    try:
        for call in calls:
            call()
    finally:
        timer.cancel()


def run_field(*, ports: dict, mavlink_url: str, f_mod_hz: dict, calibration, heading_deg: float, heading_source: str,
              record: str | None, seconds: float | None, board_access: BoardAccess, message: str = "auto",
              anchor_settings=None, anchor_source: str | None = None, calibration_source: str | None = None,
              frame_interval_s: dict | None = None, command: list | None = None, stop: threading.Event | None = None,
              on_status=None, on_ready=None, link_kwargs: dict | None = None, pipeline_config=None,
              localizer_config=None, radar_kwargs: dict | None = None, logger: logging.Logger | None = None,
              wait_link_s: float = 5.0, metadata: dict | None = None, signing_key: bytes | None = None,
              link_id: int = 0, target: tuple | None = None, link_report: dict | None = None,
              origin: tuple | None = None, site=None, observers=(), imu_rate_hz: float = 0.0,
              on_notice=None, method: str = "single", site_settings=None, filter_overrides: dict | None = None):
    """Open both radars and the flight-controller link, run :class:`mifly.field.pipeline.LivePipeline`, close
    everything; returns the :class:`RunSummary`. ``on_ready(pipeline)`` is called once streaming starts (rehearse
    uses it). Before streaming, waits up to ``wait_link_s`` for the flight controller's heartbeat and clock mapping
    (then runs anyway: poses are sent once the link is up). ``command``: the invoking command's words, recorded.
    Device and link errors propagate (through ``board_access.errors``); a session that cannot start raises
    :class:`SessionError`.

    Link security: ``signing_key`` (32 bytes) signs the link and accepts only signed messages, with our
    ``link_id``; ``target`` ``(system, component)`` names the autopilot (else the first autopilot heartbeat). The
    recording notes whether signing was on and the link id (settings ``mavlink_signing``), never the key; every
    refused message becomes an event (``mavlink-refused``, at most :data:`REFUSED_EVENTS_PER_CAUSE` per cause) and the
    end event ``mavlink-trust`` holds the counts. The status given to ``on_status`` carries ``mavlink_trust``
    (:meth:`mifly.field.mavlink.link.FlightControllerLink.trust_status`); ``link_report``, if given, is filled with
    the same at the end (and also when the link was opened but the run failed).

    ``observers`` (e.g. :class:`mifly.field.live_view.FoxgloveView`): given to the pipeline (``on_frame``,
    ``on_outcome``); also, where they have them, ``on_start(info)`` once before streaming, with ``info`` =
    ``{"calibration", "chirp", "f_mod_hz", "site", "localizer_config"}``, and ``on_status(status)`` with each status
    (as ``on_status``). Each must return at once.

    ``imu_rate_hz`` > 0: the link also asks the flight controller for HIGHRES_IMU at that rate (as for the attitude:
    MAV_CMD_SET_MESSAGE_INTERVAL, again after the link comes back); every message received is recorded, so the
    recording holds the IMU ``mifly localize --method ekf`` needs. ``link_report`` then also gets ``imu``:
    ``{"requested_hz", "received", "interval_result"}`` (HIGHRES_IMU messages received; the COMMAND_ACK result of
    the request, None if none came).

    ``method`` "ekf": the live IMU–radar filter (:mod:`mifly.field.live_filter`) instead of single-shot fixes — a
    pose per radar frame from the flight controller's HIGHRES_IMU (ask for it with ``imu_rate_hz``), its attitude and
    every frame; the filter's IMU noise is the calibration's ``imu_noise`` (else the simulator's IMU, logged). The
    recording then also holds the filter's steps and poses (``/ekf/steps``, ``/ekf/pose``) and its settings
    (``ekf``), and the summary its health (``ekf``). ``filter_overrides``: FilterConfig fields set over the
    calibration's IMU noise (``run --filter-param``; the IMU noise source then "filter-param" if any IMU noise field
    is among them).

    ``site_settings`` (with ``site``): the site localizer's parameters, a
    :class:`~mifly.core.site_settings.SiteSettings` (None: the defaults); the recording keeps them (settings
    ``site_localizer``), so ``mifly localize`` rebuilds the same poses."""
    from mifly.core.localizer import Localizer, LocalizerConfig
    from mifly.field.mavlink.link import FlightControllerLink, LinkError
    from mifly.field.pipeline import LivePipeline
    from mifly.field.worker import call_with_timeout
    from mifly.flight_recording import FlightRecordingWriter

    if method not in ("single", "ekf"):
        raise ValueError(f"method must be 'single' or 'ekf', got {method!r}")
    if method == "ekf" and site is not None:
        raise SessionError("--method ekf: a site (several anchors) is not supported, the filter knows one anchor; "
                           "use --method single", "settings")
    # a site's frequencies are planned and checked (below) for a search window up to PLANNED_MAX_RANGE_M: the
    # localizer searches that window, not the single-anchor default's
    if localizer_config is None and site is not None:
        from mifly.core.site import PLANNED_MAX_RANGE_M

        localizer_config = LocalizerConfig(max_range_m=PLANNED_MAX_RANGE_M)
    lcfg = localizer_config or LocalizerConfig()
    radars = {}
    writer = link = None
    try:
        # a pulled cable is waited for (10 min) rather than ending the flight's localization
        configs = open_radars(ports, board_access, radars, frame_interval_s=frame_interval_s,
                              radar_kwargs={"reconnect_timeout_s": 600.0} if radar_kwargs is None else radar_kwargs)
        chirp = {n: radars[n].chirp_config() for n in radars}
        try:
            if site is not None:  # several anchors: poses in the site frame (mifly.core.site_localizer)
                from mifly.core.site import check_site_frequencies
                from mifly.core.site_localizer import SiteLocalizer

                for n in sorted(chirp):  # the site's frequencies against the chirp the boards really run
                    check_site_frequencies(site, chirp[n], max_range_m=lcfg.max_range_m,
                                           where=f"site (radar {n}'s chirp)")
                localizer = SiteLocalizer.with_settings(chirp, site, calibration, lcfg, site_settings)
            else:
                localizer = Localizer(chirp, f_mod_hz, calibration, lcfg)
        except ValueError as exc:
            raise SessionError(f"cannot localize with these settings: {exc}", "settings") from None
        # the compiled estimator compiled (or loaded from numba's cache) before the first frame
        warm_up_announced([one.warm_up for one in getattr(localizer, "localizers", {"": localizer}).values()],
                          on_notice or (logger or logging.getLogger("mifly.run")).warning)
        stage = None
        if method == "ekf":
            from mifly.field.live_filter import LiveFilterSettings, LiveFilterStage, filter_config_for

            fcfg, noise_source = filter_config_for(localizer.calibration)
            if filter_overrides:  # run --filter-param: over the calibration's IMU noise; the recording keeps them
                from mifly.core.ekf import with_overrides

                try:
                    fcfg, noise_set = with_overrides(fcfg, filter_overrides)
                except (TypeError, ValueError) as exc:
                    raise SessionError(f"--filter-param: {str(exc).splitlines()[0]}", "settings") from None
                noise_source = "filter-param" if noise_set else noise_source
            if noise_source == "default":  # a person must see this without -v
                (on_notice or (logger or logging.getLogger("mifly.run")).warning)(
                    "--method ekf: no imu_noise in the calibration: the filter assumes the simulator's IMU (run "
                    "`mifly calibrate imu` on a still recording)")
            stage = LiveFilterStage(localizer, chirp, LiveFilterSettings(filter=fcfg, imu_noise_source=noise_source))
        if record is not None:
            settings = {"calibration": None if calibration is None else calibration.to_dict(),
                        "calibration_source": calibration_source, "f_mod_hz": f_mod_hz, "anchor": anchor_settings,
                        "anchor_source": anchor_source, "heading_deg": heading_deg, "heading_source": heading_source,
                        "command": command, "message": message, "mavlink": mavlink_url,
                        "mavlink_signing": signing_note(signing_key, link_id),
                        "mavlink_target": None if target is None else list(target),
                        "localizer": board_access.to_json(lcfg)}
            if stage is not None:
                settings["method"] = "ekf"
                settings["ekf"] = stage.settings.to_json()
            if site is not None:
                from mifly.core.site import site_document

                settings["site"] = site_document(site)
                settings["site_localizer"] = localizer.settings.to_json()
            try:
                # io_thread: the disk's stalls (an fsync commit holds up every write) stay off the live loop
                writer = FlightRecordingWriter(record, radars=configs, settings=settings,
                                               metadata={"host": os.uname().nodename, **(metadata or {})},
                                               io_thread=True, **({"ekf": True} if stage is not None else {}))
            except OSError as exc:
                raise SessionError(f"cannot write {record}: {exc.strerror or exc}", "recording") from None
        pipeline = LivePipeline(radars, localizer, heading_deg=heading_deg, heading_source=heading_source,
                                recorder=writer, message=message, config=pipeline_config,
                                frame_interval_s={n: configs[n]["frame_interval_s"] for n in radars}, logger=logger,
                                observers=observers, **({"live_filter": stage} if stage is not None else {}))
        if stage is not None and writer is not None:
            stage.write_steps = lambda t, steps, _p=pipeline: _p._rec("write_ekf_steps", t, steps)
        pipeline.warm_up(chirp)
        kwargs = {"link_timeout_s": 0.5} if link_kwargs is None else dict(link_kwargs)
        if imu_rate_hz:
            kwargs["highres_imu_rate_hz"] = float(imu_rate_hz)
        try:
            link = FlightControllerLink(mavlink_url, heading_deg=heading_deg, on_message=pipeline.on_mavlink,
                                        on_refused=_RefusedEvents(writer), signing_key=signing_key, link_id=link_id,
                                        target=target, origin=origin, **kwargs)
        except LinkError as exc:
            raise SessionError(str(exc), "mavlink") from None
        pipeline.link = link
        if writer is not None:
            note = signing_note(signing_key, link_id)
            writer.write_event(time.monotonic(), "mavlink-signing", "on, link id %d" % note["link_id"]
                               if note["enabled"] else "off")
        watchers = [o.on_status for o in observers if hasattr(o, "on_status")]
        if on_status is not None or watchers:
            status_callback = on_status

            def on_status(s, _link=link):
                if s is not None:
                    s = {**s, "mavlink_trust": _link.trust_status()}
                    if status_callback is not None:
                        status_callback(s)
                    for w in watchers:
                        w(s)
        link.start()
        t_wait = time.monotonic()
        if not (link.wait_heartbeat(wait_link_s)
                and link.wait_synced(max(0.0, wait_link_s - (time.monotonic() - t_wait)))):
            (logger or logging.getLogger("mifly.run")).warning(
                "no flight controller clock mapping after %.1f s (%s): localizing and recording; poses are sent "
                "once the link is up", wait_link_s, link.state.reason)
        for o in observers:
            if hasattr(o, "on_start"):
                o.on_start({"calibration": localizer.calibration, "chirp": chirp, "f_mod_hz": f_mod_hz, "site": site,
                            "localizer_config": lcfg})
        if on_ready is not None:
            on_ready(pipeline)
        with board_access.errors(f"{ports['H']} / {ports['V']}"):
            summary = pipeline.run(seconds, stop=stop, on_status=on_status)
        if writer is not None:
            writer.write_event(time.monotonic(), "mavlink-trust", json.dumps(link.trust_status()))
            writer.write_event(time.monotonic(), "end", json.dumps(summary.to_json()))
        return summary
    finally:
        if link is not None:
            link.stop()
            if link_report is not None:
                link_report.update(link.trust_status())
                if imu_rate_hz:
                    link_report["imu"] = imu_report(link, imu_rate_hz)
                if origin is not None:
                    link_report["origin"] = link.origin_status()
        call_with_timeout([p.close for p in radars.values()], 5.0, logger or logging.getLogger("mifly.run"),
                          "close a radar")
        if writer is not None:
            writer.close(stats={n: board_access.to_json(p.stats) for n, p in radars.items()})
