"""The IMU–radar filter in the live loop (``mifly run --method ekf``): the device side of
:class:`mifly.core.ekf.live.LiveFilter`.

:class:`LiveFilterStage` runs in the pipeline thread. It is handed the flight controller's HIGHRES_IMU samples and
attitude (already on the host clock through TIMESYNC, body frame ``df``) and every radar frame; it observes each
frame (``Localizer.observe``), applies the horizon rule on the host clock (:meth:`LiveFilterStage.tick`: anything
waiting whose instant lies more than ``horizon_s`` in the past is applied now, the IMU propagated from its newest
sample — the loop never waits for the IMU stream), and records every step it took (``/ekf/steps``) and every pose
(``/ekf/pose``), so that ``mifly localize --method ekf`` on the recording replays the same steps and gets the same
poses bit for bit (:func:`mifly.offline.smoothing.replay_live_filter`). hw_docs/fusion.md §10.
"""
from __future__ import annotations

import time
from dataclasses import replace

from mifly.core.ekf import FilterConfig, ImuRadarFilter
from mifly.core.ekf.live import (LiveFilter, LiveFilterSettings, LivePose, observe_frame, pose_record,
                                 step_record)
from mifly.core.fix import NoFix

__all__ = ["LiveFilterStage", "LiveFilterSettings", "filter_config_for", "pose_record", "IMU_RATE_FOR_EKF_HZ"]

#: The HIGHRES_IMU rate ``--method ekf`` asks for when ``--imu-hz`` is not given (the filter propagates per sample).
IMU_RATE_FOR_EKF_HZ = 200.0


def filter_config_for(calibration) -> tuple[FilterConfig, str]:
    """The filter's settings for a calibration: its ``imu_noise`` (from ``mifly calibrate imu``) when it has one
    (source "calibration"), else the simulator's IMU (source "default")."""
    noise = getattr(calibration, "imu_noise", None)
    if noise:
        return replace(FilterConfig(), **noise), "calibration"
    return FilterConfig(), "default"


class LiveFilterStage:
    """The live filter of one run (module docstring).

    Args:
        localizer: the run's ``Localizer`` (its ``observe`` gives each frame's observation; its calibration maps
            host to IMU clock).
        chirp_configs: ``{"H": ChirpConfig, "V": ChirpConfig}``: each observation's Doppler variance.
        settings: :class:`LiveFilterSettings`.
        write_steps: ``(t_s, steps)`` → None: records a batch of steps (None: not recorded).
        cpu_clock: per-step CPU time (default ``time.thread_time``).
    """

    def __init__(self, localizer, chirp_configs: dict, settings: LiveFilterSettings | None = None, *,
                 write_steps=None, cpu_clock=time.thread_time):
        self.settings = settings or LiveFilterSettings()
        if not isinstance(self.settings, LiveFilterSettings):
            raise ValueError(f"settings must be a LiveFilterSettings, got {type(self.settings).__name__}")
        self.localizer = localizer
        self.calibration = localizer.calibration
        self.offset_s = float(self.calibration.imu_time_offset_s)
        self.core = LiveFilter(ImuRadarFilter(self.calibration, self.settings.filter,
                                              {n: chirp_configs[n] for n in ("H", "V")}),
                               self.settings.live, cpu_clock=cpu_clock)
        self.write_steps = write_steps
        self._steps: list = []
        self.frames_observed = 0
        self.observe_refused = 0
        self.cpu_observe_s: list = []
        self._cpu = cpu_clock

    # --- inputs (pipeline thread) ---
    def imu(self, t_s: float, gyro_df, accel_df) -> list[LivePose]:
        """A HIGHRES_IMU sample, its instant on the host clock (TIMESYNC) and its vectors in body ``df`` (queued)."""
        t = float(t_s) + self.offset_s
        self._steps.append(step_record("imu", t, gyro_df, accel_df))
        return self.core.imu(t, gyro_df, accel_df, drain=False)

    def attitude(self, t_s: float, R_df_a) -> list[LivePose]:
        """The flight controller's attitude (host clock) as the heading reference."""
        t = float(t_s) + self.offset_s
        if t < self.core._next_att_t:  # the core takes one per attitude_period_s: unrecorded steps change nothing
            return []
        self._steps.append(step_record("att", t, R_df_a))
        return self.core.attitude(t, R_df_a, drain=False)

    def frame(self, radar: str, index: int, frame) -> list[LivePose]:
        """One radar frame (its index in that radar's stream, as the recording counts them)."""
        c0 = self._cpu()
        outcome = observe_frame(self.localizer, radar, frame)
        self.observe_refused += isinstance(outcome, NoFix) and outcome.reason.startswith("localizer refused")
        self.cpu_observe_s.append(self._cpu() - c0)
        self.frames_observed += 1
        self._steps.append(step_record("obs", radar, index, frame.frame_number, float(frame.timestamp_s)))
        return self.core.observation((radar, int(index)), outcome, float(outcome.t_s), drain=False)

    def drain(self) -> list[LivePose]:
        """After the items that had arrived were queued (:meth:`imu`, :meth:`attitude`, :meth:`frame` queue only):
        apply what the rule allows — so two frames that arrived together are applied in their time order."""
        if not self.core.waiting():
            return []
        self._steps.append(step_record("drn"))
        return self.core.drain()

    def tick(self, now_s: float) -> list[LivePose]:
        """The horizon rule at host time ``now_s``: what waits for an instant more than ``horizon_s`` ago is
        applied now."""
        oldest = self.core.oldest_waiting()
        limit = float(now_s) + self.offset_s - self.settings.horizon_s
        if oldest is None or oldest > limit:
            return []
        self._steps.append(step_record("exp", limit))
        return self.core.expire(limit)

    def flush_steps(self, t_s: float) -> None:
        """Record the steps taken since the last call (before the poses they produced are recorded)."""
        if self._steps and self.write_steps is not None:
            steps, self._steps = self._steps, []
            self.write_steps(float(t_s), steps)
        elif self.write_steps is None:
            self._steps.clear()

    def health(self, recent: int | None = None) -> dict:
        """:meth:`mifly.core.ekf.live.LiveFilter.health` plus the frames observed and the CPU per step (µs);
        ``recent``: over the last this many steps only (the live status)."""
        import numpy as np

        h = self.core.health(recent)
        st = self.core.stats

        def us(v):
            a = np.asarray(v, dtype=float)
            return {"p50": round(float(np.percentile(a, 50)) * 1e6, 1), "p99": round(float(np.percentile(a, 99)) * 1e6, 1),
                    "n": int(a.size)} if a.size else {"p50": None, "p99": None, "n": 0}

        h["frames"] = self.frames_observed
        last = (lambda v: v) if recent is None else (lambda v: v[-recent:])
        h["cpu_us"] = {"per_imu_sample": us(last(st.cpu_imu_s)), "per_radar_update": us(last(st.cpu_update_s)),
                       "per_observation": us(last(self.cpu_observe_s))}
        h["imu_noise_source"] = self.settings.imu_noise_source
        return h
