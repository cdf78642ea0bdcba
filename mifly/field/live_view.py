"""The live view: what the pipeline does, streamed to the Foxglove app over its WebSocket protocol while it runs
(``mifly run --foxglove PORT``, ``mifly rehearse --foxglove PORT``; hw_docs/live-view.md).

:class:`FoxgloveView` is an output at the edge of the field shell. The pipeline hands it frames, outcomes and its
status through the observer hook of :class:`mifly.field.pipeline.LivePipeline` (``on_frame``, ``on_outcome``;
``on_status`` and ``on_start`` through :func:`mifly.field.session.run_field`); each of those only puts a reference
on a bounded queue and returns (a full queue drops the item and counts it), and the view's own thread builds and
publishes the messages — so a slow, absent or misbehaving client never slows or stops the loop. Nothing is built
for a topic nobody subscribes to.

Channels (``topic`` — schema, encoding):

* ``/pose`` — ``foxglove.PoseInFrame`` (protobuf): each fix, in the anchor frame (``frame_id`` "anchor", or "site"
  for a site), stamped with the fix instant.
* ``/tf`` — ``foxglove.FrameTransforms`` (protobuf): with each fix, anchor → ``body`` (the pose) and ``body`` →
  ``radar_H`` / ``radar_V`` (each radar's mounting and lever arm from the calibration).
* ``/radar/H/spectrum``, ``/radar/V/spectrum`` — JSON ``mifly.live.Spectrum``: a frame's magnitude against range
  (:func:`anchor_spectrum`), at most ``spectrum_hz`` per radar.
* ``/radar/H/detection``, ``/radar/V/detection`` — JSON ``mifly.live.Detection``: per pair, what the radar found
  of the anchor (range, angle, SNR, …) or why not (:func:`detections_of`).
* ``/status`` — JSON ``mifly.live.Status``: the live panel's status (pairs, fixes, drops by cause, latency,
  attitude rate, output message, …) at most every ``status_period_s``, plus the view's own counts.
* ``/truth/pose``, ``/setpoint/pose`` — ``foxglove.PoseInFrame``: published by a caller holding the view
  (:meth:`FoxgloveView.publish_truth_pose`, :meth:`FoxgloveView.publish_setpoint_pose`; a rehearsal publishes the
  simulated truth at each fix); ``/pose/error`` — JSON ``mifly.live.PoseError``: each fix against the truth, when
  one is known at the fix instant.

Times: the pipeline's host monotonic seconds, published as UTC (the offset between ``time.time_ns`` and
``time.monotonic`` taken once when the view starts, as the flight recording does).

Also here: :class:`ViewClient`, a minimal client of the protocol over a plain socket (subscribe, receive), for
tests, the benchmark and scripts that check a view without the app. (Over 600 lines for that reason: the server's
side and the client that checks it are kept in one place, so they speak the same protocol.)
"""
from __future__ import annotations

import base64
import json
import logging
import math
import queue
import random
import socket
import struct
import threading
import time
from typing import Callable

import numpy as np

from mifly.core.fix import NoFix, PoseFix, RadarObservation
from mifly.core.frames import RADAR_NAMES, matrix_to_quat

__all__ = ["FoxgloveView", "LiveViewError", "ViewClient", "anchor_spectrum", "detections_of", "check_port",
           "POSE_TOPIC", "TF_TOPIC", "STATUS_TOPIC", "TRUTH_TOPIC", "SETPOINT_TOPIC", "ERROR_TOPIC", "FILTER_TOPIC",
           "spectrum_topic", "detection_topic", "BODY_FRAME_ID", "radar_frame_id"]

log = logging.getLogger("mifly.field.live_view")

POSE_TOPIC = "/pose"
TF_TOPIC = "/tf"
STATUS_TOPIC = "/status"
TRUTH_TOPIC = "/truth/pose"
SETPOINT_TOPIC = "/setpoint/pose"
ERROR_TOPIC = "/pose/error"
FILTER_TOPIC = "/filter/pose"
BODY_FRAME_ID = "body"


def spectrum_topic(radar: str) -> str:
    return f"/radar/{radar}/spectrum"


def detection_topic(radar: str) -> str:
    return f"/radar/{radar}/detection"


def radar_frame_id(radar: str) -> str:
    return f"radar_{radar}"


_TIME = {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}}
_NUMS = {"type": "array", "items": {"type": "number"}}
_NUM = {"type": ["number", "null"]}
SPECTRUM_SCHEMA = {
    "title": "mifly.live.Spectrum", "type": "object",
    "description": "One radar frame's power against range: Hann window, mean over chirps and RX, dB re 1 ADC code² "
                   "per bin; lower_db / upper_db at the anchor's sidebands (beat ∓/± f_mod) for each range",
    "properties": {"timestamp": _TIME, "t_s": {"type": "number"}, "radar": {"type": "string"},
                   "frame_number": {"type": "integer"}, "f_mod_hz": _NUM, "range_m": _NUMS, "profile_db": _NUMS,
                   "lower_db": _NUMS, "upper_db": _NUMS},
}
_DETECTION_ITEM = {"type": "object", "properties": {
    "anchor": {"type": ["string", "null"]}, "range_m": _NUM, "angle_deg": _NUM, "sin_angle": _NUM, "snr_db": _NUM,
    "snr_post_fft_db": _NUM, "f_mod_measured_hz": _NUM, "radial_velocity_m_s": _NUM, "detection_ratio": _NUM}}
DETECTION_SCHEMA = {
    "title": "mifly.live.Detection", "type": "object",
    "description": "What one radar found of the anchor in one pair: found true (detections), false (this radar's "
                   "reason), null (the pair failed elsewhere); range_m, angle_deg, snr_db: the first detection's",
    "properties": {"timestamp": _TIME, "t_s": {"type": "number"}, "radar": {"type": "string"},
                   "found": {"type": ["boolean", "null"]}, "reason": {"type": ["string", "null"]},
                   "range_m": _NUM, "angle_deg": _NUM, "snr_db": _NUM,
                   "detections": {"type": "array", "items": _DETECTION_ITEM}},
}
STATUS_SCHEMA = {
    "title": "mifly.live.Status", "type": "object",
    "description": "The live status panel of mifly run (LivePipeline.status) and the view's own counts",
    "properties": {"timestamp": _TIME, "t_s": {"type": "number"}, "pairs": {"type": "integer"},
                   "fixes": {"type": "integer"}, "sent": {"type": "integer"}, "behind": {"type": "integer"},
                   "nofix": {"type": "object"}, "latency_ms": {"type": "object", "properties": {"p50": _NUM,
                                                                                                "p99": _NUM}},
                   "attitude_hz": _NUM, "output": {"type": ["string", "null"]}, "radars": {"type": "object"},
                   "live_view": {"type": "object"}},
}
ERROR_SCHEMA = {
    "title": "mifly.live.PoseError", "type": "object",
    "description": "A fix against the truth at its instant (anchor frame, m)",
    "properties": {"timestamp": _TIME, "t_s": {"type": "number"}, "error_m": {"type": "number"},
                   "error_xyz_m": _NUMS, "sent": {"type": "boolean"},
                   "source": {"type": "string", "enum": ["single", "filter"]}},
}


class LiveViewError(Exception):
    """The view cannot start: its port cannot be listened on (in use, not permitted) or its host is unknown."""


def check_port(port) -> int:
    """``port`` as an int in 0…65535 (0 = any free port), else ValueError naming it."""
    if isinstance(port, bool) or not isinstance(port, (int, np.integer)) or not 0 <= int(port) <= 65535:
        raise ValueError(f"port must be an integer within 0…65535 (0 = any free port), got {port!r}")
    return int(port)


# --- pure parts ------------------------------------------------------------------------------------------------------
def anchor_spectrum(frame, cfg, *, f_mod_hz: float | None = None, iq_sign: int = 1, max_range_m: float = 6.0,
                    pad: int = 4) -> dict:
    """One frame's power against range, for display: ``{"range_m", "profile_db", "lower_db", "upper_db"}`` (lists;
    the sidebands None without ``f_mod_hz``).

    Each chirp and RX: DC removed, I/Q sign applied (hw_docs/frames.md §6), Hann window, FFT zero-padded ×``pad``;
    power averaged over chirps and RX, in dB re 1 ADC code² per bin. ``range_m`` runs from 0 to ``max_range_m`` in
    steps of a padded bin; ``profile_db`` is the power at each range's beat frequency (clutter, leakage), and
    ``lower_db`` / ``upper_db`` the power at the anchor's sidebands for that range, ``f_b − f_mod`` and
    ``f_b + f_mod`` (interpolated on the circular spectrum): the anchor shows as a peak of both at its range."""
    if not isinstance(pad, int) or pad < 1:
        raise ValueError(f"pad must be a positive integer, got {pad!r}")
    if not (isinstance(max_range_m, (int, float)) and math.isfinite(max_range_m) and max_range_m > 0):
        raise ValueError(f"max_range_m must be a positive number, got {max_range_m!r}")
    if f_mod_hz is not None and not (isinstance(f_mod_hz, (int, float)) and math.isfinite(f_mod_hz)):
        raise ValueError(f"f_mod_hz must be a finite number or None, got {f_mod_hz!r}")
    import scipy.fft

    c = np.asarray(frame.codes, dtype=np.float32)  # (chirps, rx, I/Q, samples)
    x = (c[:, :, 0, :] + 1j * c[:, :, 1, :]).astype(np.complex64)
    x -= x.mean(axis=-1, keepdims=True)
    if iq_sign == -1:
        x = np.conj(x)
    n = x.shape[-1]
    L = n * pad
    spec = scipy.fft.fft(x * _hann32(n), n=L, axis=-1)
    power = np.mean(spec.real ** 2 + spec.imag ** 2, axis=(0, 1), dtype=np.float64)  # (L,) in FFT order
    step_m = cfg.range_resolution_m / pad
    k = np.arange(int(min(max_range_m, 0.5 * cfg.fs_hz / cfg.beat_hz_per_m) / step_m) + 1, dtype=float)
    idx = np.arange(L)

    def at(bins):
        return np.round(10.0 * np.log10(np.interp(bins, idx, power, period=L) + 1e-12), 2).tolist()

    out = {"range_m": np.round(k * step_m, 4).tolist(), "profile_db": at(k), "lower_db": None, "upper_db": None}
    if f_mod_hz is not None:
        km = float(f_mod_hz) / cfg.bin_hz * pad
        out["lower_db"], out["upper_db"] = at(k - km), at(k + km)
    return out


_HANN: dict = {}


def _hann32(n: int) -> np.ndarray:
    if n not in _HANN:
        _HANN[n] = np.hanning(n).astype(np.float32)
    return _HANN[n]


def _finite(v):
    v = float(v)
    return v if math.isfinite(v) else None


def _observation(obs: RadarObservation, anchor) -> dict:
    return {"anchor": anchor, "range_m": _finite(obs.range_m), "angle_deg": _finite(math.degrees(obs.angle_rad)),
            "sin_angle": _finite(obs.sin_angle), "snr_db": _finite(obs.snr_db),
            "snr_post_fft_db": _finite(obs.snr_post_fft_db), "f_mod_measured_hz": _finite(obs.f_mod_measured_hz),
            "radial_velocity_m_s": _finite(obs.radial_velocity_m_s), "detection_ratio": _finite(obs.detection_ratio)}


def detections_of(outcome) -> dict:
    """``{radar: {"found", "reason", "detections": [...]}}`` for one pair's outcome. A PoseFix: each radar's
    observation (a site's fix: one per anchor fused, named); a NoFix: ``found`` False with the radar's own reason
    where the radar is at fault, None (not known) where the pair failed for another reason."""
    out = {}
    if isinstance(outcome, PoseFix):
        obs = outcome.observations or {}
        for n in RADAR_NAMES:
            dets = []
            if isinstance(obs.get(n), RadarObservation):
                dets.append(_observation(obs[n], None))
            else:  # a site's fix: {anchor: {"H": obs, "V": obs}}
                for anchor, per in obs.items():
                    if isinstance(per, dict) and isinstance(per.get(n), RadarObservation):
                        dets.append(_observation(per[n], str(anchor)))
            out[n] = {"found": bool(dets), "reason": None, "detections": dets}
        return out
    if not isinstance(outcome, NoFix):
        raise ValueError(f"outcome must be a PoseFix or NoFix, got {type(outcome).__name__}")
    reasons = dict(outcome.reasons or {})
    if not reasons and outcome.radar in RADAR_NAMES:
        reasons = {outcome.radar: outcome.reason}
    for n in RADAR_NAMES:
        if n in reasons:
            detail = (outcome.details or {}).get(n)
            out[n] = {"found": False, "reason": reasons[n] + (f": {detail}" if detail else ""), "detections": []}
        else:
            out[n] = {"found": None, "reason": outcome.reason, "detections": []}
    return out


def _jsonable(v):
    """Plain JSON values: numpy scalars and arrays unwrapped, NaN and infinities as None (JSON has neither)."""
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, np.ndarray):
        return _jsonable(v.tolist())
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        return _finite(v)
    if v is None or isinstance(v, str):
        return v
    return str(v)


# --- the view --------------------------------------------------------------------------------------------------------
class _Listener:
    """The server's listener: counts subscribers per topic (called from the server's threads)."""

    def __init__(self, view):
        self.view = view

    def on_subscribe(self, client, channel) -> None:
        self.view._subscribed(channel.topic, +1)

    def on_unsubscribe(self, client, channel) -> None:
        self.view._subscribed(channel.topic, -1)


class FoxgloveView:
    """A Foxglove WebSocket server streaming the live pipeline (module docstring); a context manager.

    Args:
        port: TCP port, 0 = any free one (:attr:`port` is the one listened on).
        host: address to listen on (127.0.0.1: this machine only; 0.0.0.0: every interface).
        frame_id: the pose's frame until :meth:`on_start` says ("anchor", or "site" with a site).
        spectrum_hz: at most this many spectra per radar and second (the rest are counted in ``decimated``).
        pair_hz: at most this many pairs' outcomes per second (pose, transforms, detections, error; the rest are
            counted in ``decimated``): a display needs no more, and each costs the view's thread CPU.
        status_period_s: at most one status per this interval.
        queue_size: items waiting for the view's thread; beyond, new ones are dropped (``dropped``).
        truth: optional ``truth(t_s) → (position_m (3,), R_df_a (3, 3))`` in the pose's frame at host time t_s
            (:meth:`set_truth`).

    Raises LiveViewError when the port cannot be listened on, ValueError for a bad argument (named).
    """

    def __init__(self, port: int = 0, host: str = "127.0.0.1", *, frame_id: str = "anchor",
                 spectrum_hz: float = 10.0, pair_hz: float = 30.0, status_period_s: float = 0.2,
                 queue_size: int = 1024,
                 truth: Callable | None = None, clock: Callable[[], float] = time.monotonic):
        port = check_port(port)
        if not isinstance(host, str) or not host:
            raise ValueError(f"host must be a non-empty string, got {host!r}")
        for name, v in (("spectrum_hz", spectrum_hz), ("pair_hz", pair_hz), ("status_period_s", status_period_s)):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or math.isnan(v) or v <= 0:
                raise ValueError(f"{name} must be a positive number, got {v!r}")
        if isinstance(queue_size, bool) or not isinstance(queue_size, int) or queue_size < 1:
            raise ValueError(f"queue_size must be a positive integer, got {queue_size!r}")
        try:
            import foxglove
            from foxglove.channels import FrameTransformsChannel, PoseInFrameChannel
        except ImportError as exc:  # pragma: no cover - the SDK is a dependency
            raise LiveViewError(f"the Foxglove SDK is not installed (pip install foxglove-sdk): {exc}") from None
        # the server logs a client's own failures (a dropped connection) on the "foxglove" loggers: kept off the
        # terminal unless logging is configured for them (they are the client's business, not the run's)
        if not logging.getLogger("foxglove").handlers:
            logging.getLogger("foxglove").addHandler(logging.NullHandler())
        self.host, self.frame_id, self.clock = host, str(frame_id), clock
        self.spectrum_period_s = 1.0 / float(spectrum_hz)
        self.pair_period_s = 1.0 / float(pair_hz)
        self._last_pair = -math.inf
        self._last_filter = -math.inf
        self._tf_from_filter = False  # set by the first filter pose: /tf then follows the filter's poses
        self.status_period_s = float(status_period_s)
        self.truth = truth
        self.published = self.dropped = self.decimated = self.errors = 0
        self.cpu_s = 0.0  # CPU time the view's thread spent publishing
        self._count_lock = threading.Lock()
        self._subs: dict[str, int] = {}
        self._sub_cond = threading.Condition()
        self._wall0_ns, self._mono0_s = time.time_ns(), time.monotonic()
        self._last_spectrum = {n: -math.inf for n in RADAR_NAMES}
        self._last_status = -math.inf
        self._chirp: dict = {}
        self._f_mod: dict = {}
        self._iq_sign, self._max_range_m = 1, 6.0
        self._mounts: list = []  # [(radar, lever arm, quat wxyz)]
        self._ctx = foxglove.Context()
        self._channels = {
            POSE_TOPIC: PoseInFrameChannel(POSE_TOPIC, context=self._ctx),
            TF_TOPIC: FrameTransformsChannel(TF_TOPIC, context=self._ctx),
            TRUTH_TOPIC: PoseInFrameChannel(TRUTH_TOPIC, context=self._ctx),
            SETPOINT_TOPIC: PoseInFrameChannel(SETPOINT_TOPIC, context=self._ctx),
            FILTER_TOPIC: PoseInFrameChannel(FILTER_TOPIC, context=self._ctx),
            STATUS_TOPIC: foxglove.Channel(STATUS_TOPIC, schema=STATUS_SCHEMA, context=self._ctx),
            ERROR_TOPIC: foxglove.Channel(ERROR_TOPIC, schema=ERROR_SCHEMA, context=self._ctx),
        }
        for n in RADAR_NAMES:
            self._channels[spectrum_topic(n)] = foxglove.Channel(spectrum_topic(n), schema=SPECTRUM_SCHEMA,
                                                                 context=self._ctx)
            self._channels[detection_topic(n)] = foxglove.Channel(detection_topic(n), schema=DETECTION_SCHEMA,
                                                                  context=self._ctx)
        try:
            self._server = foxglove.start_server(name="mifly", host=host, port=port, context=self._ctx,
                                                 server_listener=_Listener(self))
        except (RuntimeError, OverflowError, OSError) as exc:
            self._close_channels()
            text = str(exc).removeprefix("FoxgloveError: ")
            raise LiveViewError(f"cannot listen on {host}:{port}: {text}") from None
        self.port = int(self._server.port)
        self._q: queue.Queue = queue.Queue(maxsize=queue_size)
        self._closed = threading.Event()
        self._thread = threading.Thread(target=self._work, name="mifly-live-view", daemon=True)
        self._thread.start()

    # --- the caller's side ---
    @property
    def url(self) -> str:
        """``ws://host:port`` (what the Foxglove app's "Open connection" → Foxglove WebSocket takes)."""
        return f"ws://{self.host}:{self.port}"

    def stats(self) -> dict:
        """``{"port", "published", "dropped", "decimated", "errors"}``: messages handed to the server, items the
        full queue refused, spectra and outcomes skipped for the rate limits, items that failed to publish."""
        return {"port": self.port, "published": self.published, "dropped": self.dropped,
                "decimated": self.decimated, "errors": self.errors}

    def subscribers(self, topic: str) -> int:
        """How many clients are subscribed to ``topic`` now."""
        return self._subs.get(topic, 0)

    def wait_subscribed(self, topic: str, timeout_s: float) -> bool:
        """Wait until a client subscribes to ``topic`` (True) or ``timeout_s`` passes (False)."""
        with self._sub_cond:
            return self._sub_cond.wait_for(lambda: self._subs.get(topic, 0) > 0, timeout=timeout_s)

    def set_truth(self, truth: Callable | None) -> None:
        """``truth(t_s) → (position_m, R_df_a)``: each fix is then published with the truth at its instant on
        ``/truth/pose`` and its error on ``/pose/error``."""
        self.truth = truth

    def publish_pose(self, topic: str, t_s: float, position_m, quat_wxyz, frame_id: str | None = None) -> None:
        """A pose (``position_m`` (3,), ``quat_wxyz`` body → frame, Hamilton scalar first) at host time ``t_s`` on
        one of the pose channels (:data:`POSE_TOPIC`, :data:`TRUTH_TOPIC`, :data:`SETPOINT_TOPIC`), in ``frame_id``
        (default: the pose's frame). Queued: returns at once; ValueError for a bad argument."""
        if topic not in (POSE_TOPIC, TRUTH_TOPIC, SETPOINT_TOPIC):
            raise ValueError(f"topic must be one of {POSE_TOPIC}, {TRUTH_TOPIC}, {SETPOINT_TOPIC}, got {topic!r}")
        p = np.asarray(position_m, dtype=float)
        q = np.asarray(quat_wxyz, dtype=float)
        if p.shape != (3,) or q.shape != (4,) or not (np.all(np.isfinite(p)) and np.all(np.isfinite(q))):
            raise ValueError(f"position_m must be 3 and quat_wxyz 4 finite numbers, got {position_m!r}, "
                             f"{quat_wxyz!r}")
        if not math.isfinite(float(t_s)):
            raise ValueError(f"t_s must be a finite number, got {t_s!r}")
        self._put(("pose", topic, float(t_s), p, q, frame_id))

    def publish_truth_pose(self, t_s: float, position_m, quat_wxyz, frame_id: str | None = None) -> None:
        """The true pose at ``t_s`` on ``/truth/pose`` (e.g. a simulator's; :meth:`publish_pose`)."""
        self.publish_pose(TRUTH_TOPIC, t_s, position_m, quat_wxyz, frame_id)

    def publish_setpoint_pose(self, t_s: float, position_m, quat_wxyz, frame_id: str | None = None) -> None:
        """The pose the vehicle is commanded to at ``t_s`` on ``/setpoint/pose`` (:meth:`publish_pose`)."""
        self.publish_pose(SETPOINT_TOPIC, t_s, position_m, quat_wxyz, frame_id)

    def publish_status(self, status: dict) -> None:
        """A status dict on ``/status`` now (not rate-limited; queued)."""
        if not isinstance(status, dict):
            raise ValueError(f"status must be a dict, got {type(status).__name__}")
        self._put(("status", self.clock(), status))

    # --- the pipeline's side (observer hook): never blocks, never raises ---
    def on_start(self, info: dict) -> None:
        """The session's settings (:func:`mifly.field.session.run_field`): ``calibration`` (the radars'
        mountings), ``chirp`` ({radar: ChirpConfig}), ``f_mod_hz`` ({radar: Hz} or None), ``site`` (None or the
        site: poses in its frame), ``localizer_config`` (I/Q sign, search range)."""
        try:
            if info.get("site") is not None:
                self.frame_id = "site"
            self._chirp = dict(info.get("chirp") or {})
            self._f_mod = dict(info.get("f_mod_hz") or {})
            lcfg = info.get("localizer_config")
            if lcfg is not None:
                self._iq_sign, self._max_range_m = int(lcfg.iq_sign), float(lcfg.max_range_m)
            cal = info.get("calibration")
            if cal is not None:
                self._mounts = [(n, np.asarray(cal.radars[n].lever_arm_m, dtype=float),
                                 matrix_to_quat(np.asarray(cal.radars[n].R_body_from_radar, dtype=float)))
                                for n in RADAR_NAMES]
        except Exception as exc:  # the view must never end the session
            self._failed("on_start", exc)

    def on_frame(self, radar: str, frame) -> None:
        """A radar frame as it arrives: its spectrum, at most ``spectrum_hz`` per radar, when someone watches."""
        if not self._subs.get(spectrum_topic(radar)):
            return
        now = self.clock()
        if 0.0 <= now - self._last_spectrum.get(radar, -math.inf) < self.spectrum_period_s:
            self.decimated += 1
            return
        self._last_spectrum[radar] = now
        self._put(("spectrum", radar, frame))

    def on_outcome(self, outcome, record: dict) -> None:
        """One pair's (or unpaired frame's) outcome and its fix record: pose, transforms, detections, error; at
        most ``pair_hz`` a second."""
        frames = record.get("frames") or {}
        if not any(self._subs.values()) or not (frames.get("H") and frames.get("V")):
            return  # nobody watches, or an unpaired frame (no pair: nothing to show)
        now = self.clock()
        if 0.0 <= now - self._last_pair < self.pair_period_s:
            self.decimated += 1
            return
        self._last_pair = now
        self._put(("outcome", outcome, record))

    def on_filter_pose(self, t_s: float, position_m, R_df_a, sent: bool) -> None:
        """One of the live filter's poses (``--method ekf``; :class:`mifly.field.filter_output.FilterOutput`), sent
        or held: on ``/filter/pose``, with ``/tf`` following it from then on (the single-shot fixes of the fallback
        stay on ``/pose``) and the truth and ``/pose/error`` (``source`` "filter") where a truth is known; at most
        ``pair_hz`` a second."""
        if not any(self._subs.values()):
            return
        now = self.clock()
        if 0.0 <= now - self._last_filter < self.pair_period_s:
            self.decimated += 1
            return
        self._last_filter = now
        self._tf_from_filter = True
        self._put(("filter_pose", float(t_s), np.array(position_m, dtype=float), np.array(R_df_a, dtype=float),
                   bool(sent)))

    def on_status(self, status: dict) -> None:
        """The pipeline's status, at most every ``status_period_s``."""
        now = self.clock()
        if 0.0 <= now - self._last_status < self.status_period_s or not self._subs.get(STATUS_TOPIC):
            return
        self._last_status = now
        self._put(("status", now, status))

    # --- closing ---
    def close(self, timeout_s: float = 2.0) -> None:
        """Publish what is queued (for at most ``timeout_s``), stop the server. Idempotent."""
        if self._closed.is_set():
            return
        self._closed.set()
        self._thread.join(timeout_s)
        try:
            self._server.stop()
        finally:
            self._close_channels()

    def __enter__(self) -> "FoxgloveView":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # --- internals ---
    def _close_channels(self) -> None:
        for ch in self._channels.values():
            try:
                ch.close()
            except Exception:  # noqa: BLE001 - closing is best effort
                pass

    def _subscribed(self, topic: str, delta: int) -> None:
        with self._sub_cond:
            self._subs[topic] = max(0, self._subs.get(topic, 0) + delta)
            self._sub_cond.notify_all()

    def _put(self, item) -> None:
        if self._closed.is_set():
            return
        try:
            self._q.put_nowait(item)
        except queue.Full:
            with self._count_lock:
                self.dropped += 1

    def _failed(self, what: str, exc: Exception) -> None:
        with self._count_lock:
            self.errors += 1
            n = self.errors
        if n <= 3:
            log.warning("live view: %s failed: %s: %s", what, type(exc).__name__, exc)

    def _ns(self, t_s: float) -> int:
        return max(0, self._wall0_ns + round((float(t_s) - self._mono0_s) * 1e9))

    def _stamp(self, t_s: float):
        from foxglove.messages import Timestamp

        ns = self._ns(t_s)
        return Timestamp(sec=ns // 1_000_000_000, nsec=ns % 1_000_000_000)

    def _time(self, t_s: float) -> dict:
        ns = self._ns(t_s)
        return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}

    def _log(self, topic: str, msg) -> None:
        self._channels[topic].log(msg)
        self.published += 1

    def _work(self) -> None:
        while True:
            try:
                item = self._q.get(timeout=0.05)
            except queue.Empty:
                if self._closed.is_set():
                    return
                continue
            c0 = time.thread_time()
            try:
                getattr(self, "_do_" + item[0])(*item[1:])
            except Exception as exc:  # noqa: BLE001 - one bad item never stops the view
                self._failed(f"publishing {item[0]}", exc)
            self.cpu_s += time.thread_time() - c0

    def _pose_msg(self, t_s, p, q, frame_id):
        from foxglove.messages import Pose, PoseInFrame, Quaternion, Vector3

        return PoseInFrame(timestamp=self._stamp(t_s), frame_id=frame_id or self.frame_id,
                           pose=Pose(position=Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2])),
                                     orientation=Quaternion(x=float(q[1]), y=float(q[2]), z=float(q[3]),
                                                            w=float(q[0]))))

    def _do_pose(self, topic, t_s, p, q, frame_id) -> None:
        self._log(topic, self._pose_msg(t_s, p, q, frame_id))

    def _transforms(self, t_s, p, q):
        from foxglove.messages import FrameTransform, FrameTransforms, Quaternion, Vector3

        stamp = self._stamp(t_s)

        def tf(parent, child, tr, rot):
            return FrameTransform(timestamp=stamp, parent_frame_id=parent, child_frame_id=child,
                                  translation=Vector3(x=float(tr[0]), y=float(tr[1]), z=float(tr[2])),
                                  rotation=Quaternion(x=float(rot[1]), y=float(rot[2]), z=float(rot[3]),
                                                      w=float(rot[0])))
        out = [tf(self.frame_id, BODY_FRAME_ID, p, q)]
        out += [tf(BODY_FRAME_ID, radar_frame_id(n), arm, rq) for n, arm, rq in self._mounts]
        return FrameTransforms(transforms=out)

    def _do_outcome(self, outcome, record: dict) -> None:
        t = float(outcome.t_s)
        if isinstance(outcome, PoseFix):
            p, q = np.asarray(outcome.position_m, dtype=float), np.asarray(outcome.quat_wxyz, dtype=float)
            if self._subs.get(POSE_TOPIC):
                self._log(POSE_TOPIC, self._pose_msg(t, p, q, None))
            if self._subs.get(TF_TOPIC) and not self._tf_from_filter:
                self._log(TF_TOPIC, self._transforms(t, p, q))
            self._truth_and_error(t, p, bool(record.get("sent")), "single")
        for n, d in detections_of(outcome).items():
            if not self._subs.get(detection_topic(n)):
                continue
            first = d["detections"][0] if d["detections"] else {}
            self._log(detection_topic(n), {"timestamp": self._time(t), "t_s": t, "radar": n, "found": d["found"],
                                           "reason": d["reason"], "range_m": first.get("range_m"),
                                           "angle_deg": first.get("angle_deg"), "snr_db": first.get("snr_db"),
                                           "detections": d["detections"]})

    def _do_filter_pose(self, t_s: float, p, R, sent: bool) -> None:
        q = matrix_to_quat(R)
        if self._subs.get(FILTER_TOPIC):
            self._log(FILTER_TOPIC, self._pose_msg(t_s, p, q, None))
        if self._subs.get(TF_TOPIC):
            self._log(TF_TOPIC, self._transforms(t_s, p, q))
        self._truth_and_error(t_s, p, sent, "filter")

    def _truth_and_error(self, t: float, p, sent: bool, source: str) -> None:
        """The truth at ``t`` on ``/truth/pose`` and ``p`` against it on ``/pose/error``, where a truth is known."""
        truth = self.truth
        if truth is None:
            return
        p_true, R_true = truth(t)
        p_true = np.asarray(p_true, dtype=float)
        if self._subs.get(TRUTH_TOPIC):
            self._log(TRUTH_TOPIC, self._pose_msg(t, p_true, matrix_to_quat(np.asarray(R_true, dtype=float)), None))
        if self._subs.get(ERROR_TOPIC):
            e = p - p_true
            self._log(ERROR_TOPIC, {"timestamp": self._time(t), "t_s": t, "error_m": float(np.linalg.norm(e)),
                                    "error_xyz_m": _jsonable(e), "sent": sent, "source": source})

    def _do_spectrum(self, radar: str, frame) -> None:
        cfg = self._chirp.get(radar)
        if cfg is None:
            return  # not configured yet (on_start not called): no range axis
        t = float(frame.timestamp_s)
        s = anchor_spectrum(frame, cfg, f_mod_hz=self._f_mod.get(radar), iq_sign=self._iq_sign,
                            max_range_m=self._max_range_m)
        self._log(spectrum_topic(radar), {"timestamp": self._time(t), "t_s": t, "radar": radar,
                                          "frame_number": int(frame.frame_number),
                                          "f_mod_hz": self._f_mod.get(radar), **s})

    def _do_status(self, t_s: float, status: dict) -> None:
        msg = _jsonable(status)
        msg.update(timestamp=self._time(t_s), t_s=t_s,
                   live_view={"published": self.published, "dropped": self.dropped, "decimated": self.decimated,
                              "errors": self.errors, "queued": self._q.qsize()})
        self._log(STATUS_TOPIC, msg)


# --- a minimal client ------------------------------------------------------------------------------------------------
#: The WebSocket subprotocols the client offers: the Foxglove WebSocket protocol under its current name (the only
#: one the SDK's server accepts, foxglove-sdk 0.30) and its former one (the same messages).
SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.websocket.v1")


class ViewClient:
    """A minimal client of the Foxglove WebSocket protocol (:data:`SUBPROTOCOLS`) over a plain socket: the HTTP
    upgrade, the server's ``advertise``, ``subscribe``, and the binary message data (opcode 0x01,
    uint32 subscription id, uint64 log time ns, payload; little-endian). Every read has a deadline (TimeoutError
    when it passes); closes on ``close()`` or as a context manager. Not thread-safe."""

    def __init__(self, host: str, port: int, timeout_s: float = 10.0, seed: int = 0):
        self._rng = random.Random(seed)  # the frame masks and the handshake key (any value will do)
        deadline = time.monotonic() + timeout_s
        self._sock = socket.create_connection((host, check_port(port)), timeout=timeout_s)
        key = base64.b64encode(bytes(self._rng.getrandbits(8) for _ in range(16))).decode()
        self._sock.sendall((f"GET / HTTP/1.1\r\nHost: {host}:{port}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n"
                            f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n"
                            f"Sec-WebSocket-Protocol: {', '.join(SUBPROTOCOLS)}\r\n\r\n").encode())
        self._buf = b""
        while b"\r\n\r\n" not in self._buf:
            self._fill(deadline)
        head, self._buf = self._buf.split(b"\r\n\r\n", 1)
        lines = head.decode("latin-1").split("\r\n")
        if " 101 " not in lines[0] + " ":
            raise ConnectionError(f"the server refused the upgrade: {lines[0]}")
        headers = {k.strip().lower(): v.strip() for k, _, v in (ln.partition(":") for ln in lines[1:])}
        self.subprotocol = headers.get("sec-websocket-protocol")
        if self.subprotocol not in SUBPROTOCOLS:
            raise ConnectionError(f"the server chose subprotocol {self.subprotocol!r}, not one of {SUBPROTOCOLS}")
        self.channels: dict[str, dict] = {}  # topic → the advertised channel
        self.server_info: dict | None = None
        self._subs: dict[int, str] = {}
        self._next_sub = 1
        self.received_bytes = 0

    # --- frames ---
    def _fill(self, deadline: float) -> None:
        left = deadline - time.monotonic()
        if left <= 0:
            raise TimeoutError("no data from the live view in time")
        self._sock.settimeout(left)
        try:
            chunk = self._sock.recv(65536)
        except socket.timeout:
            raise TimeoutError("no data from the live view in time") from None
        if not chunk:
            raise ConnectionError("the live view closed the connection")
        self._buf += chunk

    def _take(self, n: int, deadline: float) -> bytes:
        while len(self._buf) < n:
            self._fill(deadline)
        out, self._buf = self._buf[:n], self._buf[n:]
        return out

    def _send(self, opcode: int, payload: bytes) -> None:
        mask = bytes(self._rng.getrandbits(8) for _ in range(4))
        n = len(payload)
        head = bytes([0x80 | opcode])
        if n < 126:
            head += bytes([0x80 | n])
        elif n < 1 << 16:
            head += bytes([0x80 | 126]) + struct.pack(">H", n)
        else:
            head += bytes([0x80 | 127]) + struct.pack(">Q", n)
        masked = bytes(b ^ mask[i % 4] for i, b in enumerate(payload))
        self._sock.sendall(head + mask + masked)

    def _message(self, deadline: float) -> tuple[int, bytes]:
        """The next complete data message ``(opcode, payload)`` (pings answered, fragments joined)."""
        parts, first_op = [], None
        while True:
            b0, b1 = self._take(2, deadline)
            op, fin, n = b0 & 0x0F, bool(b0 & 0x80), b1 & 0x7F
            if n == 126:
                n = struct.unpack(">H", self._take(2, deadline))[0]
            elif n == 127:
                n = struct.unpack(">Q", self._take(8, deadline))[0]
            mask = self._take(4, deadline) if b1 & 0x80 else None
            data = self._take(n, deadline)
            if mask:
                data = bytes(b ^ mask[i % 4] for i, b in enumerate(data))
            self.received_bytes += 2 + n
            if op == 0x9:  # ping
                self._send(0xA, data)
                continue
            if op == 0xA:
                continue
            if op == 0x8:
                raise ConnectionError("the live view closed the connection")
            if op != 0:
                first_op = op
            parts.append(data)
            if fin:
                return first_op, b"".join(parts)

    def _handle_text(self, text: bytes) -> None:
        msg = json.loads(text)
        if msg.get("op") == "serverInfo":
            self.server_info = msg
        elif msg.get("op") == "advertise":
            for ch in msg.get("channels", []):
                self.channels[ch["topic"]] = ch
        elif msg.get("op") == "unadvertise":
            gone = set(msg.get("channelIds", []))
            self.channels = {t: c for t, c in self.channels.items() if c["id"] not in gone}

    # --- the protocol ---
    def wait_advertised(self, topics, timeout_s: float = 10.0) -> dict:
        """Read until every one of ``topics`` is advertised; returns ``{topic: channel}``."""
        deadline = time.monotonic() + timeout_s
        topics = list(topics)
        while not all(t in self.channels for t in topics):
            op, data = self._message(deadline)
            if op == 0x1:
                self._handle_text(data)
        return {t: self.channels[t] for t in topics}

    def subscribe(self, topics, timeout_s: float = 10.0) -> None:
        """Subscribe to ``topics`` (waiting for them to be advertised)."""
        chans = self.wait_advertised(topics, timeout_s)
        subs = []
        for t, ch in chans.items():
            self._subs[self._next_sub] = t
            subs.append({"id": self._next_sub, "channelId": ch["id"]})
            self._next_sub += 1
        self._send(0x1, json.dumps({"op": "subscribe", "subscriptions": subs}).encode())

    def next_message(self, timeout_s: float = 10.0, topic: str | None = None) -> tuple[str, int, bytes]:
        """The next message data ``(topic, log_time_ns, payload)`` (of ``topic`` if given); TimeoutError if none
        comes within ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while True:
            op, data = self._message(deadline)
            if op == 0x1:
                self._handle_text(data)
                continue
            if op != 0x2 or not data or data[0] != 0x01 or len(data) < 13:
                continue  # other binary server messages (time, …)
            sub, log_ns = struct.unpack_from("<IQ", data, 1)
            t = self._subs.get(sub)
            if t is not None and (topic is None or t == topic):
                return t, log_ns, data[13:]

    def decode(self, topic: str, payload: bytes):
        """A JSON channel's message as a dict; the raw bytes of any other encoding (protobuf)."""
        if self.channels[topic]["encoding"] == "json":
            return json.loads(payload)
        return payload

    def close(self) -> None:
        try:
            self._send(0x8, struct.pack(">H", 1000))
        except OSError:
            pass
        self._sock.close()

    def __enter__(self) -> "ViewClient":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

