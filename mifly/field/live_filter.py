"""The IMU–radar filter in the live loop (``mifly run --method ekf``): the device side of
:class:`mifly.core.ekf.live.LiveFilter`.

:class:`LiveFilterStage` runs in the pipeline thread. It is handed the flight controller's HIGHRES_IMU samples and
attitude (already on the host clock through TIMESYNC, body frame ``df``) and every radar frame; it observes each
frame (``Localizer.observe``), applies the horizon rule on the host clock (:meth:`LiveFilterStage.tick`: anything
waiting whose instant lies more than ``horizon_s`` in the past is applied now, the IMU propagated from its newest
sample — the loop never waits for the IMU stream), and records every step it took (``/ekf/steps``) and every pose
(``/ekf/pose``), so that ``mifly localize --method ekf`` on the recording replays the same steps and gets the same
poses bit for bit (:func:`mifly.offline.smoothing.replay_live_filter`). hw_docs/fusion.md §10.

The fallback (:mod:`mifly.core.ekf.fallback`): the stage holds the :class:`~mifly.core.ekf.fallback.FallbackRule`
the pipeline asks which poses go out, keeps each frame's observation for the single-shot fixes of the fallback (each
frame is observed once), and records each such fix as a ``fix`` step; :func:`fallback_fixer` recomputes them from a
recording, :func:`fallback_status` puts the fallback in one status phrase.
"""
from __future__ import annotations

import time
from dataclasses import replace

from mifly.core.ekf import FilterConfig, ImuRadarFilter
from mifly.core.ekf.fallback import FallbackRule
from mifly.core.ekf.live import (LiveFilter, LiveFilterSettings, LivePose, observe_frame, pose_record,
                                 step_record)
from mifly.core.fix import NoFix

__all__ = ["LiveFilterStage", "LiveFilterSettings", "filter_config_for", "pose_record", "IMU_RATE_FOR_EKF_HZ",
           "fallback_fixer", "fallback_status"]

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
        self.rule = FallbackRule(self.settings.fallback)
        self.observed: dict = {}  # (radar, index) → its observation, the last few frames (the fallback's fixes)
        self.sent_by_source = {"filter": 0, "single": 0}
        self.fallback_unfixed: dict = {}  # reason → pairs the fallback wanted but could not localize
        self.write_steps = write_steps
        self._steps: list = []
        self.frames_observed = 0
        self.observe_refused = 0
        self.cpu_observe_s: list = []
        self.cpu_fix_s: list = []  # each H/V pair's single-shot fix (the fallback's), its observations given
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
        self.observed[(radar, int(index))] = outcome
        while len(self.observed) > 64:
            self.observed.pop(next(iter(self.observed)))
        self._steps.append(step_record("obs", radar, index, frame.frame_number, float(frame.timestamp_s)))
        return self.core.observation((radar, int(index)), outcome, float(outcome.t_s), drain=False)

    def fix_step(self, index_h: int, index_v: int, frame_number_h: int, frame_number_v: int, window,
                 attitude_sigma_rad: float | None) -> None:
        """Record a single-shot fix made for the fallback: the pair and its attitude window (``AttitudeWindow``)."""
        prop = float(window.propagated_s)
        self._steps.append(step_record("fix", index_h, index_v, frame_number_h, frame_number_v, window.first,
                                       window.last, prop, window.until_s if prop > 0.0 else None,
                                       attitude_sigma_rad if prop > 0.0 else None))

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
                       "per_observation": us(last(self.cpu_observe_s)),
                       "per_single_fix": us(last(self.cpu_fix_s))}
        h["imu_noise_source"] = self.settings.imu_noise_source
        fb = self.rule.summary()
        fb["sent"] = dict(self.sent_by_source)
        fb["unfixed"] = dict(self.fallback_unfixed)
        h["fallback"] = fb
        return h


def fallback_status(e: dict) -> str:
    """The fallback in one status phrase, from the ``ekf`` health (``e["fallback"]``): the source now, poses sent
    from each, time in fallback, the switches ("" without a fallback object)."""
    fb = (e or {}).get("fallback")
    if not fb:
        return ""
    sent = fb.get("sent") or {}
    now = "SINGLE-SHOT FIXES (fallback)" if fb.get("state") == "single" else "filter"
    resets = fb.get("switch_resets", 0)
    return (f"sending {now}; sent {sent.get('filter', 0)} filter / {sent.get('single', 0)} single-shot, "
            f"{fb.get('seconds', 0.0):.1f} s in fallback, {fb.get('switches', 0)} switches"
            + (f" ({resets} with reset_counter + 1)" if resets else "")
            + ("" if fb.get("enabled", True) else " (fallback off)"))


def fallback_fixer(reader, localizer, pipeline_config=None):
    """``fix(FixStep, obs_h, obs_v)`` → the single-shot fix a recorded ``fix`` step stands for, as the live loop
    made it: the recorded H and V frames, the attitude window of the recorded samples ``first``–``last``
    (propagated as recorded), :meth:`Localizer.fix_observed` with the observations given (None: observed now), the
    position covariance inflated by the recorded ``attitude_sigma_rad`` when propagated. ValueError when the step
    names frames or samples the recording does not hold."""
    import numpy as np

    from mifly.core.imu import ImuLog
    from mifly.field.attitude import inflate_position_covariance, propagate_attitude

    frames = {n: list(reader.recorded_frames(n)) for n in ("H", "V")}
    samples = reader.imu_samples()
    pos = {s["seq"]: i for i, s in enumerate(samples)}

    def frame(radar, index, number):
        got = frames.get(radar) or []
        if not 0 <= index < len(got) or got[index].frame_number != number:
            raise ValueError(f"a fix step names radar {radar}'s frame {index} (number {number}), which the "
                             "recording does not hold")
        return got[index].frame

    def fix(fs, obs_h, obs_v):
        from dataclasses import replace as _replace

        fh, fv = frame("H", fs.index_h, fs.frame_number_h), frame("V", fs.index_v, fs.frame_number_v)
        if fs.first not in pos or fs.last not in pos:
            raise ValueError(f"a fix step names attitude samples {fs.first}–{fs.last}, which the recording does "
                             "not hold")
        chunk = samples[pos[fs.first]:pos[fs.last] + 1]
        t = np.array([s["t_s"] for s in chunk], dtype=float)
        rpy = np.array([s["rpy_rad"] for s in chunk], dtype=float)
        if fs.propagated_s > 0.0:
            t, rpy = propagate_attitude(t, rpy, chunk[-1]["rate_rad_s"], fs.until_s)
        try:
            out = localizer.fix_observed(fh, fv, ImuLog(t, rpy), obs_h, obs_v)
        except ValueError as exc:
            return NoFix(0.5 * (float(fh.timestamp_s) + float(fv.timestamp_s)),
                         f"localizer refused the pair: {exc}", None)
        if fs.propagated_s > 0.0 and fs.attitude_sigma_rad is not None and not isinstance(out, NoFix):
            out = _replace(out, covariance_m2=inflate_position_covariance(out.covariance_m2, out.position_m,
                                                                          fs.attitude_sigma_rad))
        return out

    return fix
