"""The live pipeline of ``mifly run``: two radar streams → pairing → one fix at a time → ODOMETRY, recorded.

This is the device shell (:class:`LivePipeline`: driver threads queue frames; one thread pairs, localizes, sends,
records). It orchestrates the modules beside it. Its functional core — pure, injected clocks, unit-tested without
devices:

* ``mifly.field.pairing`` — :class:`~mifly.field.pairing.PairingCore` pairs the two radars' frames in arrival
  order; each frame is used at most once.
* ``mifly.field.attitude`` — :class:`~mifly.field.attitude.AttitudeHistory`, the flight controller's attitude
  referred to the anchor frame, on the host clock; its ``window`` gives the ``ImuLog`` for one fix, or the reason
  there is none.
* ``mifly.field.send_gate`` — :class:`~mifly.field.send_gate.SendGate` (never a stale pose; ``reset_counter``),
  ``StaleCheck``, ``DeliveryLag``.
* ``mifly.field.records`` — ``fix_record`` (the recorded form of a fix / NoFix), ``reason_key``,
  ``percentile_ms``.
* ``mifly.field.replay`` — ``localize_recording``: a recording through the same pairing and attitude windows.

Its parts (the names they define that callers import from here are re-exported):

* ``mifly.field.pipeline_config`` — :class:`~mifly.field.pipeline_config.PipelineConfig`, the loop's settings.
* ``mifly.field.run_summary`` — what a run reports: :class:`~mifly.field.run_summary.RunSummary`, each radar's
  ``RadarStatus``, the timed stages of a sent pose (``STAGES``, ``stages_ms``).
* ``mifly.field.filter_output`` — :class:`~mifly.field.filter_output.FilterOutput`, the ``--method ekf`` path: the
  live filter's poses and the fallback's single-shot fixes through this pipeline's send gate and recording.
* ``mifly.field.rt_priority`` — the real-time priority of the loop and its input threads while streaming.
* ``mifly.field.warm_up`` — one localization before streaming, so that the first real pair is not slow.

Real time (hw_docs/field.md): the loop never waits for the flight controller — a fix instant past the newest
attitude sample is reached by propagating it with its body rates, up to ``attitude_horizon_s`` — and every pair is
localized in order; only when more than ``max_backlog_pairs`` pairs wait does the oldest go, counted
("skipped: pipeline behind"). Each sent pose's stages are timed: the later frame's arrival → pair ready → processing
started → attitude → fix → bytes written (``stages_ms`` in the summary and the status).

Times: host monotonic seconds throughout (hw_docs/frames.md §8). Latency = the later frame of a pair arrived →
its ODOMETRY bytes written.
"""
from __future__ import annotations

import collections
import logging
import math
import queue
import threading
import time
from dataclasses import replace
from typing import Callable

from mifly.core.fix import NoFix, PoseFix
from mifly.core.frames import RADAR_NAMES
from mifly.field.attitude import (AttitudeHistory, attitude_sample, inflate_position_covariance,
                                  propagation_sigma_rad)
from mifly.field.filter_output import FilterOutput
from mifly.field.mavlink.trust import quat_from_euler_wxyz
from mifly.field.pairing import Pair, PairingCore
from mifly.field.pipeline_config import PipelineConfig
from mifly.field.quiet_heap import QuietHeap
from mifly.field.records import fix_record, frame_ref, percentiles_ms_fast, reason_key
from mifly.field.rt_priority import enter_rt_priority, leave_rt_priority
from mifly.field.run_summary import STAGES, RadarStatus, RunSummary, stages_ms
from mifly.field.send_gate import Decision, DeliveryLag, SendGate, StaleCheck
from mifly.field.output_policy import MESSAGES, PoseOutput, output_for
from mifly.field.velocity import VelocityConfig, VelocityTrack
from mifly.field.warm_up import warm_up
from mifly.field.worker import call_with_timeout

__all__ = ["PipelineConfig", "LivePipeline", "RunSummary", "RadarStatus", "STAGES", "stages_ms"]

log = logging.getLogger("mifly.field.pipeline")


class LivePipeline:
    """Streams both radars, pairs, localizes one pair at a time, sends ODOMETRY through ``link`` and records.

    Args:
        radars: {"H": Position2Go, "V": Position2Go} (opened, configured).
        localizer: ``mifly.core.localizer.Localizer``.
        link: a ``mifly.field.mavlink.link.FlightControllerLink`` (or anything with ``state.up``, ``send_odometry``,
            ``send_vision_position_estimate``, ``timesync``); may be set later (``pipeline.link = ...``), but
            before :meth:`run`. Its ``on_message`` must be :meth:`on_mavlink`.
        heading_deg: the anchor heading the attitude is referred with (logged with ``heading_source``).
        recorder: a ``FlightRecordingWriter`` or None.
        frame_interval_s: per radar automatic-trigger interval (None = the board's minimum).
        message: "auto" (from the autopilot's heartbeat: :mod:`mifly.field.output_policy`), "odometry" or
            "vision-position-estimate".
        live_filter: a :class:`mifly.field.live_filter.LiveFilterStage`: method "ekf" — every frame goes to the
            IMU–radar filter (no pairing), with the flight controller's HIGHRES_IMU and attitude, and its poses are
            sent (one per radar frame; ``pairs`` then counts frames, ``fixes`` the filter's valid poses). None
            (default): the single-shot method.
        observers: outputs at the edge (e.g. :class:`mifly.field.live_view.FoxgloveView`), called in the pipeline
            thread: ``on_frame(radar, RadarFrame)`` for every frame, ``on_outcome(PoseFix | NoFix, fix record)``
            for every outcome (each method optional). They must return at once; one that raises is logged, never
            ends the run.
    """

    def __init__(self, radars: dict, localizer, *, link=None, heading_deg: float = 0.0,
                 heading_source: str = "default", config: PipelineConfig | None = None, recorder=None,
                 frame_interval_s: dict | None = None, message: str = "odometry",
                 clock: Callable[[], float] = time.monotonic, logger: logging.Logger | None = None,
                 observers=(), live_filter=None):
        if set(radars) != set(RADAR_NAMES):
            raise ValueError(f"radars must be a dict with keys {RADAR_NAMES}")
        if message not in MESSAGES:
            raise ValueError(f"message must be one of {', '.join(MESSAGES)}, got {message!r}")
        self.radars, self.localizer, self.link = radars, localizer, link
        self.config = config or PipelineConfig(max_pair_dt_s=localizer.config.max_pair_dt_s)
        self.heading_deg, self.heading_source = float(heading_deg), heading_source
        self.recorder, self.message, self.clock = recorder, message, clock
        self.frame_interval_s = frame_interval_s or {}
        self.log = logger or log
        self._on_frame_obs = [o.on_frame for o in observers if hasattr(o, "on_frame")]
        self._on_outcome_obs = [o.on_outcome for o in observers if hasattr(o, "on_outcome")]
        self._on_filter_pose_obs = [o.on_filter_pose for o in observers if hasattr(o, "on_filter_pose")]
        c = self.config
        self.pairing = PairingCore(c.max_pair_dt_s)
        self.attitude = AttitudeHistory(max_gap_s=c.attitude_max_gap_s, history_s=c.attitude_history_s,
                                        horizon_s=c.attitude_horizon_s)
        self.gate = SendGate(reacquire_gap_s=c.reacquire_gap_s, max_fix_age_s=c.max_fix_age_s)
        self.stale = StaleCheck(2 * c.max_fix_age_s)
        self.velocity = VelocityTrack(VelocityConfig(window_s=c.velocity_window_s, accel_m_s2=c.velocity_accel_m_s2))
        self.velocity_sent = 0
        self.rate_limited = 0  # fixes not sent: closer to the last one sent than the autopilot uses
        self.anchor_use: collections.Counter = collections.Counter()  # site poses: fixes per anchor set
        self._output: PoseOutput | None = None
        self._last_sent_fix_s: float | None = None
        self.radar_status = {n: RadarStatus() for n in RADAR_NAMES}
        # the board's schedule is known only when the trigger interval is (else no lag check)
        self._lag = {n: DeliveryLag(self.frame_interval_s[n]) if self.frame_interval_s.get(n) else None
                     for n in RADAR_NAMES}
        self._frame_lag: dict[tuple, float] = {}
        self.nofix: collections.Counter = collections.Counter()
        self.fixes = self.sent = self.pairs = 0
        self.latency_s: list[float] = []
        self.localizer_s: list[float] = []
        self.stages_s: dict[str, list[float]] = {k: [] for k in STAGES}
        self.attitude_propagated = 0
        self.behind = 0  # pairs dropped because more than max_backlog_pairs waited
        self._attitude_arrivals: collections.deque = collections.deque(maxlen=1024)
        self._quat_seen_s = -math.inf
        self.reset_counters: list[int] = []
        self.events: list[dict] = []
        self.last_pose: dict | None = None
        self.link_up: bool | None = None
        self.attitude_samples = 0
        self.recording_error: OSError | None = None
        self._att_seq = 0
        self._att_lock = threading.Lock()
        # frames waiting for their partner, observed while the loop is idle (Localizer.observes_ahead): the pair's
        # fix then observes only the later frame (a frame's observation is half of a fix)
        self._ahead = bool(getattr(localizer, "observes_ahead", False))
        self._to_observe: dict = {}  # (radar, index) → StreamedFrame, in arrival order
        self._observed: dict = {}  # (radar, index) → what Localizer.observe returned
        self.observed_ahead = 0
        self.rt_priority_granted = 0
        self._ekf = live_filter
        self._ekf_out = None if live_filter is None else FilterOutput(self, live_filter)  # its poses' path
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._stop = threading.Event()
        self.log.info("anchor heading %.2f° (source: %s)", self.heading_deg, heading_source)

    # --- MAVLink side (called in the link's thread) ---
    def on_mavlink(self, event) -> None:
        """The link's ``on_message``: record every message; feed ATTITUDE_QUATERNION (or, from an autopilot that
        streams only that, ATTITUDE) to the attitude history."""
        direction = getattr(event, "direction", "rx")
        t = float(getattr(event, "t_host_s"))
        fields = getattr(event, "fields", None)
        name = getattr(event, "msg_type", None)
        if self.recorder is not None:
            decoded = None if fields is None else {"mavpackettype": name, **fields}
            self._rec("write_mavlink", direction, t, bytes(getattr(event, "data", b"")), decoded)
        if direction == "rx" and fields is not None:
            if name == "ATTITUDE_QUATERNION":
                self._quat_seen_s = t
                self._on_attitude(t, fields)
            elif name == "HIGHRES_IMU" and self._ekf is not None:
                self._on_highres_imu(fields)
            elif name == "ATTITUDE" and t - self._quat_seen_s > 1.0:  # Euler only while no quaternion arrives
                try:
                    q = _quat_from_euler_ned(float(fields["roll"]), float(fields["pitch"]), float(fields["yaw"]))
                except (KeyError, TypeError, ValueError):
                    return
                self._on_attitude(t, {**fields, "q1": q[0], "q2": q[1], "q3": q[2], "q4": q[3]})

    def _fc_to_host(self, t_fc_s: float) -> float | None:
        ts = getattr(self.link, "timesync", None)
        if ts is None or not getattr(ts, "synced", False):
            return None
        return float(ts.fc_to_host_s(t_fc_s))

    def _on_highres_imu(self, fields: dict) -> None:
        """A HIGHRES_IMU sample for the live filter: its ``time_usec`` on the host clock (TIMESYNC, as the attitude),
        gyro and specific force body FRD → ``df``; queued for the pipeline thread."""
        from mifly.field.mavlink.fc_frames import body_frd_to_body_one

        try:
            t_fc = float(fields["time_usec"]) * 1e-6
            g = body_frd_to_body_one((fields["xgyro"], fields["ygyro"], fields["zgyro"]))
            a = body_frd_to_body_one((fields["xacc"], fields["yacc"], fields["zacc"]))
        except (KeyError, TypeError, ValueError):
            return
        if g is None or a is None or not math.isfinite(t_fc):
            return
        t_host = self._fc_to_host(t_fc)
        if t_host is not None:
            self._q.put(("imu", (t_host, g, a)))

    def _on_attitude(self, arrival_s: float, fields: dict) -> None:
        from mifly.field.mavlink.fc_frames import attitude_from_fc_one, body_frd_to_body_one

        q = [fields["q1"], fields["q2"], fields["q3"], fields["q4"]]
        t_fc = float(fields["time_boot_ms"]) / 1000.0
        t_host = self._fc_to_host(t_fc)
        if t_host is None:
            return
        try:
            R = attitude_from_fc_one(q, self.heading_deg)
        except ValueError:
            return  # not a unit quaternion: a broken message never becomes an attitude
        rpy = attitude_sample(R)
        try:  # body rates FRD (rollspeed about forward, pitchspeed about right, yawspeed about down) → body df
            rate = body_frd_to_body_one((fields["rollspeed"], fields["pitchspeed"], fields["yawspeed"]))
        except (KeyError, TypeError, ValueError):
            rate = None
        with self._att_lock:
            if self.attitude.latest_s is not None and t_host <= self.attitude.latest_s:
                return
            seq = self._att_seq
            if self.recorder is not None:
                got = self._rec("write_attitude", {"t_s": t_host, "t_fc_s": t_fc, "arrival_s": arrival_s,
                                                   "q_frd_ned_wxyz": [float(v) for v in q],
                                                   "rpy_rad": [float(v) for v in rpy],
                                                   "rate_rad_s": None if rate is None else [float(v) for v in rate]})
                if got is not None:
                    seq = got
            self._att_seq = seq + 1
            self.attitude.add(t_host, rpy, seq, rate)
            if self._ekf is not None:  # the filter's heading reference, in order with the IMU samples
                self._q.put(("att", (t_host, R)))
            self.attitude_samples += 1
            self._attitude_arrivals.append(arrival_s)

    def _rec(self, method: str, *args, **kwargs):
        """A recording write (``method`` of the writer); a failing disk (full, removed) ends the recording, never
        the localization."""
        recorder = self.recorder
        if recorder is None:
            return None
        try:
            return getattr(recorder, method)(*args, **kwargs)
        except ValueError:
            return None  # closed at shutdown
        except OSError as exc:
            if self.recorder is not None:
                self.recording_error = exc
                self.recorder = None
                self.log.error("recording stopped: %s (localizing and sending go on)", exc)
            return None

    # --- events ---
    def _event(self, kind: str, detail: str) -> None:
        t = self.clock()
        ev = {"t_s": t, "kind": kind, "detail": detail}
        self.events.append(ev)
        self.log.info("%s: %s", kind, detail)
        if self.recorder is not None:
            self._rec("write_event", t, kind, detail, self.gate.reset_counter)

    # --- radar side ---
    def _on_frame(self, name: str, sf) -> None:
        self._q.put((name, sf))

    def _record_outcome(self, rec: dict, outcome=None) -> None:
        if self.recorder is not None:
            self._rec("write_fix", rec)
        for fn in self._on_outcome_obs:
            self._observe(fn, outcome, rec)

    def _observe(self, fn, *args) -> None:
        """An observer's call: its failure is logged, never the run's."""
        try:
            fn(*args)
        except Exception as exc:  # noqa: BLE001 - an output at the edge must not end the localization
            self.log.warning("observer %s failed: %s: %s", getattr(fn, "__qualname__", fn), type(exc).__name__, exc)

    def _nofix(self, outcome: NoFix, **kw) -> None:
        self.nofix[reason_key(outcome)] += 1
        if self.recorder is not None or self._on_outcome_obs:  # the record is built only for someone to read
            self._record_outcome(fix_record(outcome, **kw), outcome)

    def _handle_frame(self, name: str, sf) -> list:
        st = self.radar_status[name]
        frame = sf.frame
        arrival = float(sf.arrival_s)
        session = int(getattr(sf, "session", 0))
        if st.frames and session != st.session and self._lag[name] is not None:
            self._lag[name].reset()
            st.reconnects += 1
            if self._ekf is None:  # the filter is continuous across one radar's reconnect
                self.gate.discontinuity(f"radar {name} reconnected")
            self._event("radar-reconnected", f"{name} radar reconnected (session {session})")
        if st.silent:
            st.silent = False
            self._event("radar-resumed", f"{name} radar frames resumed")
        st.session, st.frames, st.last_arrival_s = session, st.frames + 1, arrival
        st.lag_s = 0.0 if self._lag[name] is None else self._lag[name].update(frame.frame_number, arrival)
        self._frame_lag[(name, st.frames - 1)] = st.lag_s  # the frame's index in the pairing
        self._frame_lag.pop((name, st.frames - 1001), None)  # a frame never paired is forgotten in time
        st.recent.append(arrival)
        if self.recorder is not None:
            ts = float(frame.timestamp_s)
            self._rec("write_frame", name, sf.payload, arrival, frame.frame_number,
                      timestamp_s=None if ts == arrival else ts, session=session)
        for fn in self._on_frame_obs:
            self._observe(fn, name, frame)
        if self._ekf is not None:
            return []
        events = self.pairing.push(name, sf, float(frame.timestamp_s), arrival, session)
        if self._ahead:
            index = st.frames - 1
            paired = {k for ev in events if isinstance(ev, Pair) for k in (("H", ev.index_h), ("V", ev.index_v))}
            unpaired = {("V" if ev.radar_missing == "H" else "H", ev.index) for ev in events
                        if not isinstance(ev, Pair)}
            for key in paired | unpaired:  # frames whose fate is decided need no observation ahead
                self._to_observe.pop(key, None)
            for key in unpaired:  # nor the observation of one that found no partner
                self._observed.pop(key, None)
            if (name, index) not in paired | unpaired:
                self._to_observe[(name, index)] = sf
                while len(self._to_observe) > 8:  # never more than a few wait; bounded whatever happens
                    self._to_observe.pop(next(iter(self._to_observe)))
        return events

    def _observe_one_ahead(self) -> None:
        """Observe the oldest frame still waiting for its partner (the loop is idle)."""
        key = next(iter(self._to_observe))
        sf = self._to_observe.pop(key)
        try:
            self._observed[key] = self.localizer.observe(key[0], sf.frame)
        except ValueError:
            return  # the pair's fix refuses the frame and says why
        self.observed_ahead += 1
        while len(self._observed) > 8:
            self._observed.pop(next(iter(self._observed)))

    def _check_silence(self, now: float) -> None:
        for name, st in self.radar_status.items():
            if st.silent or st.last_arrival_s is None:
                continue
            if now - st.last_arrival_s > self.config.radar_silence_s:
                st.silent = True
                if self._ekf is None:  # the filter goes on with the other radar and the IMU
                    self.gate.discontinuity(f"radar {name} silent")
                self._event("radar-silent", f"{name} radar: no frame for {now - st.last_arrival_s:.2f} s")

    def _check_link(self) -> bool:
        state = getattr(self.link, "state", None)
        up = bool(getattr(state, "up", False))
        if up != self.link_up:
            if self.link_up is not None or not up:
                self._event("link-up" if up else "link-lost", str(getattr(state, "reason", "")))
            if not up:
                self.gate.discontinuity("link lost")
            self.link_up = up
        return up

    def _refs(self, pair: Pair) -> dict:
        h, v = pair.h, pair.v
        return {"H": frame_ref(pair.index_h, h.frame.frame_number, pair.t_h_s, h.arrival_s),
                "V": frame_ref(pair.index_v, v.frame.frame_number, pair.t_v_s, v.arrival_s)}

    def _process_pair(self, pair: Pair, t_paired_s: float | None = None) -> None:
        self.pairs += 1
        t_start = self.clock()
        refs = self._refs(pair)
        t_imu = 0.5 * (pair.t_h_s + pair.t_v_s) + self.localizer.calibration.imu_time_offset_s
        win = self.attitude.window(t_imu)
        if isinstance(win, NoFix):
            if "gap" in win.reason or "none" in win.reason or "horizon" in win.reason or "rate" in win.reason:
                self.gate.discontinuity("attitude gap")
            self._nofix(win, frames=refs)
            return
        t_att = self.clock()
        lag = max(self._frame_lag.pop(("H", pair.index_h), 0.0), self._frame_lag.pop(("V", pair.index_v), 0.0))
        if lag > self.config.max_fix_age_s:  # delivered late against the board's schedule: old however it looks
            self.gate.discontinuity("frames delivered late")
            self._nofix(NoFix(0.5 * (pair.t_h_s + pair.t_v_s), f"stale: frames delivered {lag * 1e3:.0f} ms after "
                                                                "their board's schedule", None), frames=refs)
            return
        t0 = self.clock()
        if t0 - pair.t_ready_s > self.config.max_fix_age_s:  # fell behind: a fix from these frames would be stale
            self._nofix(NoFix(0.5 * (pair.t_h_s + pair.t_v_s), f"skipped: frames {(t0 - pair.t_ready_s) * 1e3:.0f} ms "
                                                                "old (pipeline behind)", None), frames=refs)
            return
        try:
            obs_h = self._observed.pop(("H", pair.index_h), None)
            obs_v = self._observed.pop(("V", pair.index_v), None)
            if obs_h is None and obs_v is None:  # (also any localizer without fix_observed: a site's)
                outcome = self.localizer.fix(pair.h.frame, pair.v.frame, win.imu)
            else:
                outcome = self.localizer.fix_observed(pair.h.frame, pair.v.frame, win.imu, obs_h, obs_v)
        except ValueError as exc:
            outcome = NoFix(0.5 * (pair.t_h_s + pair.t_v_s), f"localizer refused the pair: {exc}", None)
        sigma = None
        if isinstance(outcome, PoseFix) and win.propagated_s > 0.0:
            c = self.config
            sigma = propagation_sigma_rad(win.propagated_s, c.attitude_rate_sigma_rad_s, c.attitude_accel_rad_s2)
            outcome = replace(outcome, covariance_m2=inflate_position_covariance(outcome.covariance_m2,
                                                                                 outcome.position_m, sigma))
            self.attitude_propagated += 1
        t_done = self.clock()
        self.localizer_s.append(t_done - t0)
        if isinstance(outcome, NoFix):
            self._nofix(outcome, frames=refs, imu=win, t_done_s=t_done)
            return
        self.fixes += 1
        if getattr(outcome, "anchors", None):
            self.anchor_use["+".join(outcome.anchors)] += 1
        for n in RADAR_NAMES:
            self.radar_status[n].snr_db = outcome.snr_db.get(n)
        link_up = self._check_link()
        d = self.gate.decide(pair.seq, outcome.t_s, pair.t_ready_s, self.clock(), link_up)
        sent, t_sent, vel = False, None, None
        out = self.output()
        d = self._rate_limited(d, outcome.t_s, out)
        if d.send:
            if self.config.send_velocity and out.message == "odometry":
                vel = self.velocity.update(outcome.t_s, outcome.position_m, outcome.covariance_m2, restart=d.reset)
            res = self._send(outcome, d.reset_counter, vel, out)
            if res is not None and getattr(res, "sent", False):
                sent = True
                t_sent = float(res.t_write_s)
                self._written(d, pair.seq, outcome.t_s, pair.t_ready_s, t_sent, vel is not None)
                t_paired = pair.t_ready_s if t_paired_s is None else t_paired_s
                for k, v in (("pairing", t_paired - pair.t_ready_s), ("wait", t_start - t_paired),
                             ("attitude", t_att - t_start), ("fix", t_done - t_att), ("send", t_sent - t_done),
                             ("total", t_sent - pair.t_ready_s), ("from_ready", t_sent - t_paired),
                             ("from_acquisition", t_sent - max(pair.t_h_s, pair.t_v_s))):
                    self.stages_s[k].append(v)
            else:
                d = Decision(False, str(getattr(res, "reason", "send failed")), d.reset_counter)
                vel = None
        self.last_pose = {"t_s": outcome.t_s, "position_m": [float(v) for v in outcome.position_m],
                          "rpy_deg": [math.degrees(float(v)) for v in outcome.rpy_rad], "sent": sent}
        if self.recorder is None and not self._on_outcome_obs:
            return
        self._record_outcome(fix_record(outcome, frames=refs, imu=win, t_done_s=t_done, sent=sent, t_sent_s=t_sent,
                                        reset_counter=d.reset_counter if sent else None,
                                        not_sent_reason=None if sent else d.reason, attitude_sigma_rad=sigma,
                                        velocity=vel), outcome)

    def _rate_limited(self, d: Decision, t_s: float, out: PoseOutput) -> Decision:
        """``d``, or a refusal when a pose for ``t_s`` would come sooner after the last one sent than the autopilot
        uses them (``out.min_interval_s``; counted in ``rate_limited``)."""
        if d.send and out.min_interval_s and self._last_sent_fix_s is not None \
                and t_s - self._last_sent_fix_s < out.min_interval_s:
            self.rate_limited += 1
            return Decision(False, f"rate limit: {(t_s - self._last_sent_fix_s) * 1e3:.1f} ms after the last pose "
                                   f"sent (the autopilot uses one per {out.min_interval_s * 1e3:.0f} ms)",
                            d.reset_counter)
        return d

    def _written(self, d: Decision, seq: int, t_s: float, t_ready_s: float, t_sent_s: float, velocity: bool) -> None:
        """The bookkeeping of a pose whose bytes were written: the send gate's and the stale check's state, the
        counts, its latency and reset counter (an event when it is a reset)."""
        self.gate.commit(d, seq, t_s)
        self._last_sent_fix_s = t_s
        self.stale.written(seq, t_s, t_ready_s, t_sent_s)
        self.sent += 1
        self.velocity_sent += velocity
        self.latency_s.append(t_sent_s - t_ready_s)
        self.reset_counters.append(d.reset_counter)
        if d.reset:
            self._event("reset", f"reset_counter {d.reset_counter}: {d.reason}")

    def output(self) -> PoseOutput:
        """How poses go to the autopilot now (:func:`mifly.field.output_policy.output_for` for the autopilot the
        link has latched on and the requested message); a change is logged as an event."""
        autopilot = getattr(getattr(self.link, "state", None), "autopilot", None)
        if self._output is None or self._output.autopilot != autopilot:
            self._output = output_for(autopilot, self.message)
            if autopilot is not None:
                self._event("output", self._output.why)
                self.log.info("pose output: %s", self._output.why)
        return self._output

    def _send(self, fix: PoseFix, reset_counter: int, velocity=None, out: PoseOutput | None = None):
        link = self.link
        out = out or self.output()
        kw = {} if out.rotation_cov_rad2 is None else {"rotation_cov_rad2": out.rotation_cov_rad2}
        if out.message == "odometry":
            if velocity is not None:
                kw.update(velocity_m_s=velocity[0], velocity_cov_m2_s2=velocity[1])
            return link.send_odometry(fix.t_s, fix.position_m, fix.R_df_a, fix.covariance_m2,
                                      reset_counter=reset_counter, **kw)
        return link.send_vision_position_estimate(fix.t_s, fix.position_m, fix.R_df_a, fix.covariance_m2,
                                                  reset_counter=reset_counter, **kw)

    def warm_up(self, radar_configs: dict) -> dict:
        """Localize before streaming (:func:`mifly.field.warm_up.warm_up`): a simulated pair, then noise frames;
        ``{"seconds": s, "fix": bool}``."""
        return warm_up(self.localizer, radar_configs, self.log)

    # --- run ---
    def _enter_rt_priority(self):
        """The calling thread to SCHED_FIFO at ``config.rt_priority`` (0: nothing), the input threads one below
        (:func:`mifly.field.rt_priority.enter_rt_priority`); returns what to restore, or None. A refusal (no
        permission, not Linux) is logged once and the loop runs on at the normal priority."""
        self.rt_priority_granted = 0
        restore, self.rt_priority_granted = enter_rt_priority(self.config.rt_priority, self.radars, self.link,
                                                              self.log, self._event)
        return restore

    def _leave_rt_priority(self, restore) -> None:
        leave_rt_priority(restore, self.log)

    def stop(self) -> None:
        self._stop.set()

    def status(self) -> dict:
        """A snapshot for the live panel / log lines."""
        now = self.clock()
        radars = {}
        for n, st in self.radar_status.items():
            drv = self.radars[n]
            stats = getattr(drv, "stats", None)
            radars[n] = {"frames": st.frames, "rate_hz": st.rate_hz(now),
                         "dropped": int(getattr(stats, "dropped", 0)) if stats is not None else 0,
                         "reconnects": st.reconnects, "snr_db": st.snr_db, "silent": st.silent,
                         "lag_ms": round(st.lag_s * 1e3, 1)}
        recent = self.latency_s[-200:]
        state = getattr(self.link, "state", None)
        with self._att_lock:  # the link thread appends to it
            arrivals = list(self._attitude_arrivals)
        att_hz = float(sum(1 for t in arrivals if t > now - 1.0))
        return {"radars": radars, "pairs": self.pairs, "fixes": self.fixes, "sent": self.sent,
                "nofix": dict(self.nofix.most_common(5)), "last_pose": self.last_pose,
                "link": {"up": bool(getattr(state, "up", False)), "reason": str(getattr(state, "reason", ""))},
                "latency_ms": percentiles_ms_fast(recent),
                "resets": self.gate.resets, "reset_counter": self.gate.reset_counter,
                "heading_deg": self.heading_deg, "heading_source": self.heading_source,
                "attitude_hz": att_hz, "attitude_propagated": self.attitude_propagated, "behind": self.behind,
                "velocity_sent": self.velocity_sent, "output": self._output.why if self._output else None,
                "rate_limited": self.rate_limited, "observed_ahead": self.observed_ahead,
                "stages_ms": {k: percentiles_ms_fast(self.stages_s.get(k, [])[-200:]) for k in STAGES},
                **({"ekf": self._ekf.health(recent=2000)} if self._ekf is not None else {})}

    def run(self, seconds: float | None = None, *, stop: threading.Event | None = None,
            on_status: Callable[[dict], None] | None = None, status_period_s: float = 0.25) -> RunSummary:
        """Stream until ``seconds`` have passed (None = until ``stop``), then stop the radars; returns the summary.
        A radar whose stream fails for good (its driver gave up reconnecting) raises its error."""
        if self.link is None:
            raise ValueError("link must be set before run()")
        stop = stop or self._stop
        heap = QuietHeap().enter()  # start-up state frozen: no full collection of it while streaming
        t0 = self.clock()
        started = []
        error = None
        restore = None
        try:
            for name, drv in self.radars.items():
                drv.start(lambda sf, name=name: self._on_frame(name, sf),
                          frame_interval_s=self.frame_interval_s.get(name))
                started.append(drv)
            restore = self._enter_rt_priority()  # after the readers started: their threads exist to be raised
            last_status = -math.inf
            backlog: collections.deque = collections.deque()
            while True:
                now = self.clock()
                if (seconds is not None and now - t0 >= seconds) or stop.is_set() or self._stop.is_set():
                    break
                failed = next((d for d in started if d.stream_error is not None), None)
                if failed is not None:
                    error = failed.stream_error
                    break
                try:
                    first = self._q.get(timeout=0.0 if backlog else 0.05)
                except queue.Empty:
                    first = None
                items = [] if first is None else [first]
                while True:
                    try:
                        items.append(self._q.get_nowait())
                    except queue.Empty:
                        break
                if self._ekf is not None and items:  # queue what arrived, then apply it in time order
                    for name, sf in items:
                        self._ekf_out.item(name, sf)
                    self._ekf_out.emit(self._ekf.drain())
                    items = []
                for name, sf in items:
                    for ev in self._handle_frame(name, sf):
                        if isinstance(ev, Pair):
                            backlog.append((ev, self.clock()))
                        else:
                            other = "V" if ev.radar_missing == "H" else "H"
                            refs = {"H": None, "V": None}
                            refs[other] = frame_ref(ev.index, ev.item.frame.frame_number, ev.t_s, ev.item.arrival_s)
                            self._nofix(NoFix(ev.t_s, ev.reason, ev.radar_missing), frames=refs)
                while len(backlog) > self.config.max_backlog_pairs:  # truly behind: the oldest goes first
                    p, _ = backlog.popleft()
                    self.pairs += 1
                    self.behind += 1
                    self._nofix(NoFix(0.5 * (p.t_h_s + p.t_v_s), f"skipped: pipeline behind (more than "
                                      f"{self.config.max_backlog_pairs} pairs waiting)", None), frames=self._refs(p))
                if backlog:  # one pair per turn, so new frames and the link are looked at between fixes
                    p, t_paired = backlog.popleft()
                    self._process_pair(p, t_paired)
                elif self._to_observe and self._q.empty():  # idle: observe a frame that waits for its partner
                    self._observe_one_ahead()
                now = self.clock()
                if self._ekf is not None:
                    self._ekf_out.emit(self._ekf.tick(now))
                self._check_silence(now)
                self._check_link()
                # the status when due — while a frame or a pair waits, not before it (up to a period late)
                if on_status is not None and now - last_status >= status_period_s and (
                        (not backlog and self._q.empty()) or now - last_status >= 2.0 * status_period_s):
                    last_status = now
                    on_status(self.status())
        finally:
            self._leave_rt_priority(restore)
            heap.exit()
            call_with_timeout([d.stop for d in started], 3.0, self.log, "stop a radar stream")
            if self._ekf is not None:
                self._ekf.flush_steps(self.clock())
        if error is not None:
            raise error
        return RunSummary(seconds=self.clock() - t0, pairs=self.pairs, fixes=self.fixes, sent=self.sent,
                          nofix=dict(self.nofix), resets=self.gate.resets, stale_sent=self.stale.stale_sent,
                          latency_s=list(self.latency_s), record=getattr(self.recorder, "path", None),
                          reset_counters=list(self.reset_counters), events=list(self.events),
                          localizer_s=list(self.localizer_s), stages_s={k: list(v) for k, v in self.stages_s.items()},
                          attitude_samples=self.attitude_samples, attitude_propagated=self.attitude_propagated,
                          behind=self.behind, velocity_sent=self.velocity_sent,
                          output=self.output().to_json() if self.link is not None else None,
                          rate_limited=self.rate_limited, anchor_use=dict(self.anchor_use),
                          rt_priority={"asked": self.config.rt_priority, "granted": self.rt_priority_granted},
                          observed_ahead=self.observed_ahead,
                          ekf=None if self._ekf is None else self._ekf.health(), gc=heap.stats())


def _quat_from_euler_ned(roll_rad: float, pitch_rad: float, yaw_rad: float) -> tuple:
    """MAVLink ATTITUDE's Euler angles (body FRD → NED, yaw–pitch–roll, rad) as a Hamilton quaternion (w, x, y, z)
    (:func:`mifly.field.mavlink.trust.quat_from_euler_wxyz`); angles not all finite are refused (ValueError)."""
    if not all(math.isfinite(v) for v in (roll_rad, pitch_rad, yaw_rad)):
        raise ValueError("ATTITUDE angles must be finite")
    return quat_from_euler_wxyz(roll_rad, pitch_rad, yaw_rad)
