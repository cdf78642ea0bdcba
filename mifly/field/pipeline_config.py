"""The live pipeline's settings (:class:`PipelineConfig`, seconds throughout): pairing, attitude windows and
propagation, backlog, re-acquisition, staleness, radar silence, the velocity sent, the real-time priority.

Read by :class:`mifly.field.pipeline.LivePipeline` (re-exported there) and by ``mifly localize`` for the replay.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

__all__ = ["PipelineConfig"]


@dataclass(frozen=True)
class PipelineConfig:
    """Live pipeline settings (s).

    Attributes:
        max_pair_dt_s: two frames further apart than this are not paired.
        attitude_max_gap_s: attitude samples further apart than this are a gap (no fix across it); above the
            spacing of the slowest attitude stream to be flown with (10 Hz: 0.1 s).
        attitude_history_s: attitude kept before the fix time for the localizer's rate window.
        attitude_horizon_s: a fix instant up to this far past the newest attitude sample is reached by propagating
            that sample with its body rates; further, a NoFix (the loop never waits for the autopilot).
        attitude_rate_sigma_rad_s: 1-σ error of the autopilot's body rates, rad/s (enters the pose covariance of a
            propagated fix as ``σ_ω τ``).
        attitude_accel_rad_s2: angular acceleration the propagation does not model, rad/s² (enters as ``½ α τ²``).
        max_backlog_pairs: at most this many pairs wait to be localized; when more do, the oldest are dropped
            (counted, "skipped: pipeline behind").
        reacquire_gap_s: a fix after this long without a sent fix is a re-acquisition (reset_counter + 1).
        max_fix_age_s: a fix whose later frame arrived, or whose fix instant lies, longer ago than this is stale:
            never sent (and a pair already this old when its turn comes is not localized).
        radar_silence_s: a radar without a frame for this long is reported silent (event, discontinuity).
        send_velocity: send the velocity fitted to the recent fixes (and its covariance) in ODOMETRY
            (:mod:`mifly.field.velocity`); False: NaN ("unknown").
        velocity_window_s: the fixes of the last this-long are fitted for the velocity.
        velocity_accel_m_s2: the acceleration the fitted line does not model, m/s² (enters its covariance).
        rt_priority: 0 (default): the loop runs at the normal priority; 1–99: the pipeline thread asks Linux for
            the real-time FIFO policy at this priority while it streams (``sched_setscheduler``; needs root or
            CAP_SYS_NICE / an rtprio limit — refused, it says so once and runs on at the normal priority), so no
            process of normal priority on the machine delays a fix once its frames are in. The threads that feed
            it (each radar's reader, the MAVLink receiver) run one priority below it meanwhile.
    """

    max_pair_dt_s: float = 0.05
    attitude_max_gap_s: float = 0.25
    attitude_history_s: float = 0.15
    attitude_horizon_s: float = 0.15
    attitude_rate_sigma_rad_s: float = 0.02
    attitude_accel_rad_s2: float = 5.0
    max_backlog_pairs: int = 8
    reacquire_gap_s: float = 0.25
    max_fix_age_s: float = 0.2
    radar_silence_s: float = 0.25
    send_velocity: bool = True
    velocity_window_s: float = 0.2
    velocity_accel_m_s2: float = 1.0
    rt_priority: int = 0

    def __post_init__(self):
        if not isinstance(self.send_velocity, bool):
            raise ValueError(f"send_velocity must be True or False, got {self.send_velocity!r}")
        if isinstance(self.rt_priority, bool) or not isinstance(self.rt_priority, int) \
                or not 0 <= self.rt_priority <= 99:
            raise ValueError(f"rt_priority must be an integer in 0–99 (0: normal priority), got {self.rt_priority!r}")
        for name in self.__dataclass_fields__:
            if name in ("send_velocity", "rt_priority"):
                continue
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ValueError(f"{name} must be a positive number, got {v!r}")
