"""The output path of ``mifly run --method ekf``: the live filter's poses, and the fallback's single-shot fixes, to
the flight controller and the recording.

:class:`FilterOutput` runs in the pipeline thread, for :class:`mifly.field.pipeline.LivePipeline`, which owns the
send gate, the link, the counts and the recording; this module holds what only the filter's path keeps: each frame
whose pose is due, the sequence its poses pass the send gate with, the latest pair's single-shot fix. Every item
the loop dequeues goes to :meth:`FilterOutput.item`; each batch of the filter's poses to :meth:`FilterOutput.emit`,
which records the steps that made them first, then judges each pose (the fallback rule of
:mod:`mifly.core.ekf.fallback`: the filter's pose out, or held while single-shot fixes go out instead), sends what
goes out through the pipeline's send gate, and records every pose and fix.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from mifly.core.fix import NoFix, PoseFix
from mifly.field.attitude import attitude_sample, inflate_position_covariance, propagation_sigma_rad
from mifly.field.pairing import Pair
from mifly.field.records import fix_record, reason_key
from mifly.field.send_gate import Decision

__all__ = ["FilterOutput"]


class FilterOutput:
    """The ``--method ekf`` side of one pipeline (module docstring).

    Args:
        pipeline: the :class:`~mifly.field.pipeline.LivePipeline` whose send gate, link, counts and recording the
            poses go through.
        stage: its :class:`mifly.field.live_filter.LiveFilterStage`.
    """

    def __init__(self, pipeline, stage):
        self._p = pipeline
        self.stage = stage
        self._seq = 0
        self._frames: dict = {}  # (radar, index) → (arrival_s, acquisition t_s) of a frame whose pose is due
        self._latest: tuple | None = None  # the latest pair's single-shot fix (outcome, pair, window, σ, t_done)

    def item(self, name: str, item) -> None:
        """One queued item for the live filter: an IMU sample, an attitude sample or a radar frame."""
        p, stage = self._p, self.stage
        if name == "imu":
            poses = stage.imu(*item)
        elif name == "att":
            poses = stage.attitude(*item)
        else:
            p._handle_frame(name, item)
            index = p.radar_status[name].frames - 1
            p.pairs += 1
            self._frames[(name, index)] = (float(item.arrival_s), float(item.frame.timestamp_s))
            while len(self._frames) > 64:  # a frame whose pose never came (refused, not initialized) is forgotten
                self._frames.pop(next(iter(self._frames)))
            poses = stage.frame(name, index, item.frame)
            # paired as the single-shot method pairs, for the fallback's fixes (the pair's frames already observed)
            for ev in p.pairing.push(name, item, float(item.frame.timestamp_s), float(item.arrival_s),
                                     int(getattr(item, "session", 0))):
                if isinstance(ev, Pair):
                    self._pair_fix(ev)
        if poses:
            self.emit(poses)

    def emit(self, poses: list) -> None:
        """Send, count and record the live filter's poses (the steps that made them recorded first)."""
        if not poses and not self.stage._steps:
            return
        self.stage.flush_steps(self._p.clock())
        for pose in poses:
            self._pose(pose)
        got = self.stage.rule.catch_up() if poses else None
        if got is not None:  # just switched to the fallback: the latest pair's fix, newer than the last pose passed on
            self._single_out(got[1], *self._latest)

    def _pose(self, pose) -> None:
        from mifly.field.live_filter import pose_record

        p = self._p
        frame = self._frames.pop(pose.frame, None) if pose.frame is not None else None
        now = p.clock()
        t_ready = frame[0] if frame is not None else now
        rule = self.stage.rule
        was = rule.state
        choice = rule.filter_pose(pose)
        if rule.state != was:
            p._event("fallback", ("single-shot fixes sent: the filter's covariance is overconfident" if
                                  rule.state == "single" else "the filter's poses resume: its covariance trusted"
                                  f" for {rule.config.resume_updates} poses"))
        if not pose.valid:
            p.nofix[reason_key(pose.reason)] += 1
            p._rec("write_ekf_pose", pose_record(pose, not_sent_reason=pose.reason))
            return
        p.fixes += 1
        if not choice.out:  # held: single-shot fixes go out instead (the fallback)
            for fn in p._on_filter_pose_obs:
                p._observe(fn, pose.t_s, pose.position_m, pose.R_df_a, False)
            p._rec("write_ekf_pose", pose_record(pose, not_sent_reason=choice.reason))
            return
        if pose.reset:
            p.gate.discontinuity(pose.reason)
        if choice.switch is not None and choice.switch.reset:
            p.gate.discontinuity(choice.switch.reason)
        link_up = p._check_link()
        self._seq += 1
        d = p.gate.decide(self._seq, pose.t_s, t_ready, now, link_up)
        out = p.output()
        d = p._rate_limited(d, pose.t_s, out)
        sent, t_sent = False, None
        if d.send:
            fix = _FilterPose(pose.t_s, pose.position_m, pose.R_df_a, pose.covariance[:3, :3])
            vel = None
            if p.config.send_velocity and out.message == "odometry":
                vel = (pose.velocity_m_s, pose.covariance[3:6, 3:6])
            res = p._send(fix, d.reset_counter, vel, out)
            if res is not None and getattr(res, "sent", False):
                sent, t_sent = True, float(res.t_write_s)
                p._written(d, self._seq, pose.t_s, t_ready, t_sent, vel is not None)
                p.stages_s["total"].append(t_sent - t_ready)
                if frame is not None:
                    p.stages_s["from_acquisition"].append(t_sent - frame[1])
                self.stage.sent_by_source["filter"] += 1
            else:
                d = Decision(False, str(getattr(res, "reason", "send failed")), d.reset_counter)
        p.last_pose = {"t_s": pose.t_s, "position_m": [float(v) for v in pose.position_m],
                       "rpy_deg": [math.degrees(float(v)) for v in attitude_sample(pose.R_df_a)], "sent": sent}
        for fn in p._on_filter_pose_obs:  # the live view: the filter's pose, sent or not
            p._observe(fn, pose.t_s, pose.position_m, pose.R_df_a, sent)
        p._rec("write_ekf_pose", pose_record(pose, sent=sent, reset_counter=d.reset_counter if sent else None,
                                             t_sent_s=t_sent, not_sent_reason=None if sent else d.reason,
                                             output="filter", switch=choice.switch))

    def _pair_fix(self, pair: Pair) -> None:
        """The single-shot fix of an H/V pair for the fallback — the pair's Localizer fix with the observations the
        filter already made of its frames, as ``--method single`` makes it — recorded as a ``fix`` step and given to
        the fallback rule; sent when the rule passes it on (in the fallback), else kept as the latest."""
        p, stage = self._p, self.stage
        if not stage.rule.config.enabled:  # the filter's poses are sent whatever the monitor says
            return
        t_mid = 0.5 * (pair.t_h_s + pair.t_v_s)
        if p.clock() - pair.t_ready_s > p.config.max_fix_age_s:  # a fix from it would be stale
            stage.fallback_unfixed["stale pair"] = stage.fallback_unfixed.get("stale pair", 0) + 1
            return
        win = p.attitude.window(t_mid + p.localizer.calibration.imu_time_offset_s)
        if isinstance(win, NoFix):
            key = reason_key(win)
            stage.fallback_unfixed[key] = stage.fallback_unfixed.get(key, 0) + 1
            return
        t0, c0 = p.clock(), stage._cpu()
        obs_h = stage.observed.get(("H", pair.index_h))
        obs_v = stage.observed.get(("V", pair.index_v))
        try:
            outcome = p.localizer.fix_observed(pair.h.frame, pair.v.frame, win.imu, obs_h, obs_v)
        except ValueError as exc:
            outcome = NoFix(t_mid, f"localizer refused the pair: {exc}", None)
        sigma = None
        if win.propagated_s > 0.0:
            c = p.config
            sigma = propagation_sigma_rad(win.propagated_s, c.attitude_rate_sigma_rad_s, c.attitude_accel_rad_s2)
            if isinstance(outcome, PoseFix):
                outcome = replace(outcome, covariance_m2=inflate_position_covariance(
                    outcome.covariance_m2, outcome.position_m, sigma))
        t_done = p.clock()
        stage.cpu_fix_s.append(stage._cpu() - c0)
        p.localizer_s.append(t_done - t0)
        stage.fix_step(pair.index_h, pair.index_v, pair.h.frame.frame_number, pair.v.frame.frame_number, win, sigma)
        self._latest = (outcome, pair, win, sigma, t_done)
        choice = stage.rule.pair_fix(outcome)
        if choice is not None:
            self._single_out(choice, outcome, pair, win, sigma, t_done)

    def _single_out(self, choice, outcome, pair: Pair, win, sigma, t_done: float) -> None:
        """Send (through the send gate) and record a single-shot fix the fallback rule judged."""
        p, stage = self._p, self.stage
        refs = p._refs(pair)
        stage.flush_steps(p.clock())  # the fix step before the record of what it gave
        extra = {"output": "single" if choice.out else None, "fallback": True,
                 "switch": None if choice.switch is None else choice.switch.to_json()}
        if not choice.out:
            p._record_outcome({**fix_record(outcome, frames=refs, imu=win, t_done_s=t_done, not_sent_reason=
                                            choice.reason, attitude_sigma_rad=sigma), **extra}, outcome)
            return
        if choice.switch is not None and choice.switch.reset:
            p.gate.discontinuity(choice.switch.reason)
        vel = p.velocity.update(outcome.t_s, outcome.position_m, outcome.covariance_m2,
                                restart=choice.switch is not None)  # the fixes of this fallback only
        link_up = p._check_link()
        self._seq += 1
        d = p.gate.decide(self._seq, outcome.t_s, pair.t_ready_s, p.clock(), link_up)
        out = p.output()
        d = p._rate_limited(d, outcome.t_s, out)
        sent, t_sent = False, None
        send_vel = vel if p.config.send_velocity and out.message == "odometry" else None
        if d.send:
            res = p._send(outcome, d.reset_counter, send_vel, out)
            if res is not None and getattr(res, "sent", False):
                sent, t_sent = True, float(res.t_write_s)
                p._written(d, self._seq, outcome.t_s, pair.t_ready_s, t_sent, send_vel is not None)
                p.stages_s["total"].append(t_sent - pair.t_ready_s)
                p.stages_s["from_acquisition"].append(t_sent - max(pair.t_h_s, pair.t_v_s))
                stage.sent_by_source["single"] += 1
            else:
                d = Decision(False, str(getattr(res, "reason", "send failed")), d.reset_counter)
        p.last_pose = {"t_s": outcome.t_s, "position_m": [float(v) for v in outcome.position_m],
                       "rpy_deg": [math.degrees(float(v)) for v in outcome.rpy_rad], "sent": sent}
        p._record_outcome({**fix_record(outcome, frames=refs, imu=win, t_done_s=t_done, sent=sent,
                                        t_sent_s=t_sent, reset_counter=d.reset_counter if sent else None,
                                        not_sent_reason=None if sent else d.reason, attitude_sigma_rad=sigma,
                                        velocity=vel), **extra}, outcome)


@dataclass(frozen=True)
class _FilterPose:
    """What :meth:`LivePipeline._send` reads of a pose: the live filter's, as a fix."""

    t_s: float
    position_m: np.ndarray
    R_df_a: np.ndarray
    covariance_m2: np.ndarray
