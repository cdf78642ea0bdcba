"""The IMU–radar filter as the live loop runs it (``mifly run --method ekf``): one deterministic sequence of steps.

:class:`LiveFilter` wraps an :class:`~mifly.core.ekf.ImuRadarFilter`. The live loop hands it, in the order they
reach the loop, five kinds of step — an IMU sample (:meth:`LiveFilter.imu`), a radar frame's observation
(:meth:`LiveFilter.observation`), the flight controller's attitude (:meth:`LiveFilter.attitude`), each queued
(``drain=False``: what arrived together is queued first), a drain (:meth:`LiveFilter.drain`) and a horizon expiry
(:meth:`LiveFilter.expire`) — and it answers each with the poses that step completed (:class:`LivePose`).
Nothing here reads a clock: which step comes when is the caller's, and it records the steps
(:func:`step_record`), so that :func:`replay` of the same steps gives the same poses bit for bit
(``mifly localize --method ekf`` on the recording).

The rule (hw_docs/fusion.md §10): everything waits in one time-ordered queue (IMU clock).

* An observation (or an attitude sample) at ``t`` is applied once an IMU sample later than ``t`` is queued: the
  filter then integrates the samples up to ``t``, propagates with the held sample to ``t`` and updates there —
  exactly as the batch :meth:`~mifly.core.ekf.ImuRadarFilter.run` does.
* An IMU sample is integrated once an observation later than it is queued (the radars have moved past it), or when
  the horizon expires for it.
* :meth:`LiveFilter.expire` (``t_limit``): the caller's horizon — it calls it when the oldest waiting item has
  waited longer than its horizon (host clock), with the newest IMU-clock time that may be settled. Everything up
  to ``t_limit`` is then applied in time order, an observation past the newest IMU sample by propagating that
  sample (never waiting for the IMU stream) — but not further than ``max_imu_dt_s`` past it: with the IMU stream
  silent longer, a frame's pose is invalid ("IMU stream stalled", counted ``imu_stalled``), and the filter
  restarts when the samples resume (the gap resets it). A sample that arrives later for an instant already passed
  is dropped and counted (``imu_late``).

Poses: one per radar frame (observation or frame without a detection) at the filter's time after it (its own
instant; for an observation that came behind the filter's time — the other radar's later frame arrived first —
or at the instant of the pose before, at the next IMU sample not yet given one, so that no two poses share an
instant), and, when no frame gave one for ``coast_pose_period_s`` (both radars out), one per that period from the
IMU alone. A pose is *valid* (to be sent) while the filter is initialized, not coasting beyond ``max_coast_s``, its
largest position σ is at most ``max_position_sigma_m`` and has grown by at most ``max_coast_sigma_m`` since the last
accepted radar update; otherwise it is a :class:`LivePose` with ``valid`` False and the reason (also for a frame
too late to be applied: "stale: frame …"). The first valid pose, the first after a filter reset or re-initialization, and the first
after invalid ones carry ``reset`` (the caller bumps ``reset_counter``).
"""
from __future__ import annotations

import bisect
import math
from dataclasses import asdict, dataclass, field, replace

import numpy as np

from mifly.core.ekf.config import FilterConfig
from mifly.core.ekf.fallback import FILTER, SINGLE, Choice, FallbackConfig, FallbackRule
from mifly.core.ekf.imu_radar_filter import ImuRadarFilter
from mifly.core.ekf.state import UpdateResult
from mifly.core.fix import NoFix, RadarObservation
from mifly.core.frames import RADAR_NAMES, matrix_to_quat

__all__ = ["LiveFilterConfig", "LiveFilterSettings", "LivePose", "LiveFilter", "replay", "replay_outputs",
           "step_record", "STEP_KINDS", "pose_record", "observe_frame", "FixStep", "Output"]

#: The recorded step kinds (:func:`step_record`): ``["imu", t, gx, gy, gz, ax, ay, az]``, ``["att", t, R (9,
#: row-major)]``, ``["obs", radar, index, frame_number, t_frame_s]`` (the frame's observation is recomputed from
#: the recorded frame), ``["exp", t_limit]`` (:meth:`LiveFilter.expire`), ``["drn"]`` (:meth:`LiveFilter.drain`;
#: the steps before it were queued without draining), ``["fix", index_h, index_v, frame_number_h, frame_number_v,
#: first, last, propagated_s, until_s, attitude_sigma_rad]`` (a single-shot fix of that H/V pair made for the
#: fallback, :mod:`mifly.core.ekf.fallback`: the attitude window of samples ``first``–``last`` (recorded ``seq``),
#: propagated to ``until_s`` by ``propagated_s`` with ``attitude_sigma_rad`` — both null when not propagated; the
#: fix is recomputed from the recorded frames with the observations the ``obs`` steps made).
STEP_KINDS = ("imu", "att", "obs", "exp", "drn", "fix")

_RANK_UPDATE, _RANK_IMU = 0, 1  # at equal times an observation goes before the sample (as the batch run does)


@dataclass(frozen=True)
class LiveFilterConfig:
    """The live filter's output rules.

    Attributes:
        max_position_sigma_m: a pose whose largest position σ (the square root of the largest eigenvalue of its
            3 × 3 position covariance) exceeds this is not sent (invalid, saying so): 10 cm.
        max_coast_sigma_m: nor one whose largest position variance has grown by more than this squared since the
            last accepted radar update (``√(λ_now − λ_update)``: the uncertainty the IMU alone added, dead
            reckoning); 1 cm — with the simulator's IMU reached 0.51 s after both radars went quiet (hw_docs/fusion.md §10.1).
        coast_pose_period_s: with no radar frame for this long, a pose from the IMU alone every this long.
        attitude_period_s: the attitude source is applied at most this often (as the batch run does).
    """

    max_position_sigma_m: float = 0.10
    max_coast_sigma_m: float = 0.01
    coast_pose_period_s: float = 0.05
    attitude_period_s: float = 0.05

    def __post_init__(self):
        for name in self.__dataclass_fields__:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ValueError(f"{name} must be a positive number, got {v!r}")


@dataclass(frozen=True)
class LiveFilterSettings:
    """What the live filter runs with (recorded in the settings as ``ekf``; ``localize`` replays with it).

    Attributes:
        horizon_s: an item (IMU sample, observation, attitude) whose instant lies more than this far in the past
            (host clock) is applied now, whatever else has arrived (the IMU propagated from its newest sample):
            80 ms — frames delivered up to that late are still applied in their time order (later ones, up to the
            filter's ``max_lag_s`` more, behind it), and while no frame comes the IMU-only poses are that old when
            sent (the send gate's limit is 0.2 s).
        live: the output rules (:class:`~mifly.core.ekf.live.LiveFilterConfig`).
        filter: the filter's :class:`~mifly.core.ekf.FilterConfig` (its IMU noise from the calibration).
        imu_noise_source: "calibration" (the calibration's ``imu_noise``), "filter-param" (set on the command line)
            or "default" (the simulator's IMU).
        fallback: when single-shot fixes go out instead of the filter's poses
            (:class:`~mifly.core.ekf.fallback.FallbackConfig`); a recording made before the fallback existed reads
            as ``enabled=False``.
    """

    horizon_s: float = 0.08
    live: LiveFilterConfig = LiveFilterConfig()
    filter: FilterConfig = FilterConfig()
    imu_noise_source: str = "default"
    fallback: FallbackConfig = FallbackConfig()

    def __post_init__(self):
        h = self.horizon_s
        if isinstance(h, bool) or not isinstance(h, (int, float)) or not math.isfinite(h) or not 0 < h <= 1.0:
            raise ValueError(f"horizon_s must be a number in (0, 1] s, got {h!r}")
        if not isinstance(self.fallback, FallbackConfig):
            raise ValueError(f"fallback must be a FallbackConfig, got {type(self.fallback).__name__}")

    def to_json(self) -> dict:
        return {"horizon_s": self.horizon_s, "live": asdict(self.live), "filter": _config_json(self.filter),
                "imu_noise_source": self.imu_noise_source, "fallback": asdict(self.fallback)}

    @classmethod
    def from_json(cls, doc: dict) -> "LiveFilterSettings":
        """The settings a recording holds (ValueError naming a bad field)."""
        if not isinstance(doc, dict):
            raise ValueError(f"ekf settings must be a mapping, got {type(doc).__name__}")
        try:
            live = LiveFilterConfig(**doc.get("live", {}))
            fdoc = dict(doc.get("filter", {}))
            for k, v in fdoc.items():
                if isinstance(v, list):
                    fdoc[k] = tuple(v)
            filt = replace(FilterConfig(), **fdoc)
            fb = doc.get("fallback")
            fallback = FallbackConfig(enabled=False) if fb is None else FallbackConfig(**fb)
        except TypeError as exc:
            raise ValueError(f"ekf settings: {exc}") from None
        return cls(horizon_s=float(doc.get("horizon_s", 0.08)), live=live, filter=filt,
                   imu_noise_source=str(doc.get("imu_noise_source", "default")), fallback=fallback)


def _config_json(cfg: FilterConfig) -> dict:
    out = {}
    for k in cfg.__dataclass_fields__:
        v = getattr(cfg, k)
        out[k] = list(v) if isinstance(v, tuple) else v
    return out


@dataclass(frozen=True, eq=False)
class LivePose:
    """One output of the live filter.

    Attributes:
        t_s: the pose's instant on the host clock (filter time − ``imu_time_offset_s``).
        source: "H" / "V" (after that radar's frame) or "coast" (no frame: the IMU alone).
        frame: ``(radar, index)`` of the frame, None for a coast pose.
        valid: a pose to send; False: ``reason`` says why not.
        reason: why not valid (or "" ); for a valid ``reset`` pose, why it is a discontinuity.
        reset: the first valid pose after a discontinuity (``reset_counter`` + 1).
        position_m, velocity_m_s: (3,) anchor frame (NaN when the filter has no state).
        R_df_a: (3, 3); covariance: (6, 6) of position and velocity, m², m²/s², m²/s.
        position_sigma_m: the largest position σ.
        update: the radar update's :class:`~mifly.core.ekf.UpdateResult` (None for a coast pose).
        consistency: the consistency monitor's state; nis_window: its windowed mean NIS per dof.
    """

    t_s: float
    source: str
    frame: tuple | None
    valid: bool
    reason: str
    reset: bool
    position_m: np.ndarray
    velocity_m_s: np.ndarray
    R_df_a: np.ndarray
    covariance: np.ndarray
    position_sigma_m: float
    update: UpdateResult | None
    consistency: str
    nis_window: float


@dataclass
class LiveStats:
    """Counts and per-step CPU times of a live filter (CPU times only when a ``cpu_clock`` was given)."""

    imu_samples: int = 0
    imu_late: int = 0
    observations: int = 0
    no_detection: int = 0
    accepted: int = 0
    rejected: int = 0
    doppler_rejected: int = 0
    initializations: int = 0
    filter_resets: int = 0
    expiries: int = 0
    poses: int = 0
    valid: int = 0
    coast: int = 0
    above_bound: int = 0
    imu_stalled: int = 0
    stale: int = 0
    test_ratios: list = field(default_factory=list)
    cpu_imu_s: list = field(default_factory=list)
    cpu_update_s: list = field(default_factory=list)


class LiveFilter:
    """The filter driven step by step (module docstring). ``filt``: a fresh :class:`ImuRadarFilter` (its
    calibration's ``imu_time_offset_s`` maps host to IMU clock); ``cpu_clock``: optional ``() → s`` (e.g.
    ``time.thread_time``) to time each IMU sample and radar update."""

    def __init__(self, filt: ImuRadarFilter, config: LiveFilterConfig | None = None, cpu_clock=None):
        if not isinstance(filt, ImuRadarFilter):
            raise ValueError(f"filt must be an ImuRadarFilter, got {type(filt).__name__}")
        self.config = LiveFilterConfig() if config is None else config
        if not isinstance(self.config, LiveFilterConfig):
            raise ValueError(f"config must be a LiveFilterConfig, got {type(self.config).__name__}")
        self.filter = filt
        self.offset_s = float(filt.calibration.imu_time_offset_s)
        self._cpu = cpu_clock
        self._queue: list = []  # (t, rank, seq, kind, payload), sorted
        self._seq = 0
        self._newest_imu_t = -math.inf  # newest IMU sample queued or integrated
        self._newest_update_t = -math.inf  # newest observation queued
        self._next_att_t = -math.inf
        self._last_pose_t = -math.inf  # IMU clock
        self._need_reset = "first pose"
        self._lam_ref = math.inf  # largest position variance after the last accepted radar update
        self._deferred: list = []  # (frame, UpdateResult) of observations applied behind the filter time
        self._was_init = False
        self.stats = LiveStats()

    # -- steps ---------------------------------------------------------------------------------------------------
    def imu(self, t_s: float, gyro_rad_s, accel_m_s2, *, drain: bool = True) -> list[LivePose]:
        """An IMU sample (IMU clock ``t_s``, body-frame gyro rad/s and specific force m/s², df). ``drain`` False:
        queued only (the caller calls :meth:`drain` once it has queued what has arrived; so do the other steps)."""
        t = float(t_s)
        if not math.isfinite(t):
            raise ValueError(f"t_s must be finite, got {t_s!r}")
        g = np.asarray(gyro_rad_s, dtype=float).reshape(3)
        a = np.asarray(accel_m_s2, dtype=float).reshape(3)
        ft = self.filter.time_s
        if (ft is not None and t <= ft) or t <= self._newest_imu_t:
            self.stats.imu_late += 1  # an instant already passed (or a repeated stamp): dropped
            return []
        self._newest_imu_t = t
        self._push(t, _RANK_IMU, "imu", (g, a))
        return self._drain(None) if drain else []

    def observation(self, frame: tuple, outcome: RadarObservation | NoFix, t_frame_s: float, *,
                    drain: bool = True) -> list[LivePose]:
        """A radar frame's observation (``Localizer.observe``) or NoFix (no detection); ``frame``: ``(radar,
        index)``; ``t_frame_s``: the instant (host clock) a NoFix stands for (the observation's own ``t_s`` is used
        when it has one)."""
        if not (isinstance(frame, tuple) and len(frame) == 2 and frame[0] in RADAR_NAMES):
            raise ValueError(f"frame must be (radar, index) with radar H or V, got {frame!r}")
        if not isinstance(outcome, (RadarObservation, NoFix)):
            raise ValueError(f"outcome must be a RadarObservation or NoFix, got {type(outcome).__name__}")
        t_host = float(outcome.t_s) if isinstance(outcome, RadarObservation) else float(t_frame_s)
        if not math.isfinite(t_host):
            raise ValueError(f"t_frame_s must be finite, got {t_frame_s!r}")
        t = t_host + self.offset_s
        self._newest_update_t = max(self._newest_update_t, t)
        self._push(t, _RANK_UPDATE, "obs", (frame, outcome))
        return self._drain(None) if drain else []

    def attitude(self, t_s: float, R_df_a, *, drain: bool = True) -> list[LivePose]:
        """The flight controller's attitude at IMU-clock ``t_s`` (the heading reference), applied at most every
        ``attitude_period_s``."""
        t = float(t_s)
        if not math.isfinite(t) or t < self._next_att_t:
            return []
        self._next_att_t = t + self.config.attitude_period_s - 1e-9
        self._push(t, _RANK_UPDATE, "att", np.asarray(R_df_a, dtype=float).reshape(3, 3))
        return self._drain(None) if drain else []

    def drain(self) -> list[LivePose]:
        """Apply what the rule allows of what is queued (module docstring)."""
        return self._drain(None)

    def expire(self, t_limit_s: float) -> list[LivePose]:
        """The horizon: apply everything queued up to IMU-clock ``t_limit_s`` now."""
        t = float(t_limit_s)
        if not math.isfinite(t):
            raise ValueError(f"t_limit_s must be finite, got {t_limit_s!r}")
        self.stats.expiries += 1
        return self._drain(t)

    def oldest_waiting(self) -> float | None:
        """The IMU-clock time of the oldest queued item (None when nothing waits)."""
        return self._queue[0][0] if self._queue else None

    def waiting(self) -> int:
        return len(self._queue)

    # -- the queue -----------------------------------------------------------------------------------------------
    def _push(self, t: float, rank: int, kind: str, payload) -> None:
        item = (t, rank, self._seq, kind, payload)
        self._seq += 1
        bisect.insort(self._queue, item, key=lambda x: x[:3])

    def _drain(self, t_limit: float | None) -> list[LivePose]:
        out: list[LivePose] = []
        q = self._queue
        while q:
            t, rank, _, kind, payload = q[0]
            forced = t_limit is not None and t <= t_limit
            if kind == "imu":
                ready = forced or self._newest_update_t > t
            else:
                ready = forced or self._newest_imu_t > t
            if not ready:
                break
            q.pop(0)
            if kind == "imu":
                self._take_imu(t, payload, out)
            elif kind == "att":
                self.filter.update_attitude(t, payload)
                self._check_reinit(None)
            else:
                self._take_observation(payload[0], payload[1], t, out)
        return out

    def _take_imu(self, t: float, payload, out: list) -> None:
        ft = self.filter.time_s
        if ft is not None and t <= ft:  # passed by an observation applied at the horizon
            self.stats.imu_late += 1
            return
        c0 = self._cpu() if self._cpu else 0.0
        self.filter.propagate(t, payload[0], payload[1], state=False)
        if self._cpu:
            self.stats.cpu_imu_s.append(self._cpu() - c0)
        self.stats.imu_samples += 1
        if self._deferred:  # an observation that came behind the filter time: its pose at this sample (one each)
            frame, res = self._deferred.pop(0)
            if self.filter.initialized:
                out.append(self._pose(frame[0], frame, res))
            else:  # this sample reset the filter (an IMU gap): the frame still gets its outcome, with the reason
                out.append(self._invalid(t, frame[0], frame, res, "filter reset by an IMU gap before this frame's "
                                                                  "pose"))
        if self._was_init and not self.filter.initialized:
            self.stats.filter_resets += 1
            self._need_reset = "filter reset (IMU gap)"
        self._was_init = self.filter.initialized
        if self.filter.initialized and t - self._last_pose_t >= self.config.coast_pose_period_s:
            self.stats.coast += 1
            out.append(self._pose("coast", None, None))

    def _take_observation(self, frame: tuple, outcome, t: float, out: list) -> None:
        ft = self.filter.time_s
        behind = self.filter.initialized and ((ft is not None and t < ft) or t <= self._last_pose_t)
        held = self.filter._sample[0] if self.filter._sample is not None else None
        if self.filter.initialized and held is not None and t - held > self.filter.config.max_imu_dt_s:
            # applied at the horizon with the IMU stream silent: no propagation of one old sample that far
            self.stats.imu_stalled += 1
            out.append(self._invalid(t, frame[0], frame, UpdateResult(t, frame[0], False, reason="IMU stalled"),
                                     f"IMU stream stalled: its newest sample is {(t - held) * 1e3:.0f} ms older "
                                     f"than this frame (more than max_imu_dt_s {self.filter.config.max_imu_dt_s:g} s)"))
            self._need_reset = "IMU stream resumed"
            return
        if isinstance(outcome, NoFix):
            self.stats.no_detection += 1
            res = UpdateResult(t, frame[0], False, reason=outcome.reason)
        else:
            self.stats.observations += 1
            c0 = self._cpu() if self._cpu else 0.0
            d0 = self.filter.doppler_rejected
            res = self.filter.update(outcome)
            if self._cpu:
                self.stats.cpu_update_s.append(self._cpu() - c0)
            self.stats.doppler_rejected += self.filter.doppler_rejected - d0
            if res.dof and math.isfinite(res.nis):
                self.stats.test_ratios.append(res.nis / self.filter._gate[res.dof])
                if res.accepted:
                    self.stats.accepted += 1
                    self._lam_ref = _lam_max(self.filter._P)
                else:
                    self.stats.rejected += 1
            self._check_reinit(res)
            if res.initialized:
                self._lam_ref = _lam_max(self.filter._P)
        if res.reason.startswith("stale"):  # delivered too late to be used: lost to lateness, not a discontinuity
            self.stats.stale += 1
            out.append(self._invalid(t, frame[0], frame, res, f"stale: frame {res.reason[len('stale: '):]}",
                                     discontinuity=False))
        elif self.filter.initialized and behind:  # its pose would repeat the last instant: at the next IMU sample
            self._deferred.append((frame, res))
        elif self.filter.initialized:
            out.append(self._pose(frame[0], frame, res))
        else:
            out.append(self._invalid(t, frame[0], frame, res, "filter not initialized (waiting for an H/V pair "
                                                             "and the attitude)"))

    def _check_reinit(self, res: UpdateResult | None) -> None:
        if res is not None and res.initialized:
            self.stats.initializations += 1
            self._need_reset = "filter initialized" if not self._was_init else "filter re-initialized"
        self._was_init = self.filter.initialized

    def _pose(self, source: str, frame, res) -> LivePose:
        f = self.filter
        t = float(f.time_s)
        self._last_pose_t = t
        self.stats.poses += 1
        P = f._P
        lam = _lam_max(P)
        sigma = math.sqrt(lam)
        grown = math.sqrt(max(0.0, lam - self._lam_ref))
        verdict = f.consistency()
        valid, reason = True, ""
        if not f.valid():
            valid, reason = False, f"filter coasting beyond max_coast_s {f.config.max_coast_s:g} s (no radar update)"
        elif sigma > self.config.max_position_sigma_m:
            valid = False
            reason = (f"filter position σ {sigma * 100:.1f} cm above the {self.config.max_position_sigma_m * 100:g} cm "
                      "bound (no radar update for too long)")
            self.stats.above_bound += 1
        elif grown > self.config.max_coast_sigma_m:
            valid = False
            reason = (f"filter position σ grew by {grown * 100:.1f} cm since the last radar update, above the "
                      f"{self.config.max_coast_sigma_m * 100:g} cm bound (no radar update for too long)")
            self.stats.above_bound += 1
        reset = False
        if valid:
            if self._need_reset:
                reset, reason = True, self._need_reset
                self._need_reset = ""
            self.stats.valid += 1
        elif not self._need_reset:
            self._need_reset = "resumed after " + reason.split(" (")[0]
        return LivePose(t_s=t - self.offset_s, source=source, frame=frame, valid=valid, reason=reason, reset=reset,
                        position_m=f._p.copy(), velocity_m_s=f._v.copy(), R_df_a=f._R.copy(),
                        covariance=P[:6, :6].copy(), position_sigma_m=sigma, update=res,
                        consistency=verdict.state, nis_window=float(verdict.mean_per_dof))

    def _invalid(self, t: float, source: str, frame, res, reason: str, discontinuity: bool = True) -> LivePose:
        self.stats.poses += 1
        nan3 = np.full(3, np.nan)
        if discontinuity and not self._need_reset:
            self._need_reset = "filter initialized" if not self.filter.initialized else "resumed after " + reason
        verdict = self.filter.consistency()
        return LivePose(t_s=t - self.offset_s, source=source, frame=frame, valid=False, reason=reason, reset=False,
                        position_m=nan3, velocity_m_s=nan3.copy(), R_df_a=np.full((3, 3), np.nan),
                        covariance=np.full((6, 6), np.nan), position_sigma_m=float("nan"), update=res,
                        consistency=verdict.state, nis_window=float(verdict.mean_per_dof))

    # -- health --------------------------------------------------------------------------------------------------
    def health(self, recent: int | None = None) -> dict:
        """The filter's health for a status or summary: ``test_ratio`` p50/p99 (each radar update's NIS over its
        gate: above 1 = rejected), ``accepted``, ``rejected`` (gated), ``doppler_rejected``, ``initializations``,
        ``filter_resets`` (IMU gaps), ``consistency`` (state, mean NIS per dof, reason), counts of poses;
        ``frames_waiting``: radar frames queued for an IMU sample past them, or applied and waiting for the next
        sample for their pose (at the end of a run: never posed)."""
        s = self.stats
        r = np.asarray(s.test_ratios, dtype=float)
        v = self.filter.consistency()
        pct = (lambda q: round(float(np.percentile(r, q)), 4) if r.size else None)
        return {"test_ratio": {"p50": pct(50), "p99": pct(99)}, "accepted": s.accepted, "rejected": s.rejected,
                "doppler_rejected": s.doppler_rejected, "initializations": s.initializations,
                "filter_resets": s.filter_resets, "imu_samples": s.imu_samples, "imu_late": s.imu_late,
                "observations": s.observations, "no_detection": s.no_detection, "expiries": s.expiries,
                "poses": s.poses, "valid": s.valid, "coast": s.coast, "above_bound": s.above_bound,
                "imu_stalled": s.imu_stalled, "stale": s.stale,
                "frames_waiting": sum(1 for item in self._queue if item[3] == "obs") + len(self._deferred),
                "consistency": {"state": v.state,
                                "mean_nis_per_dof": None if not math.isfinite(v.mean_per_dof)
                                else round(float(v.mean_per_dof), 4),
                                "trusted": bool(v.trusted), "reason": v.reason}}


def pose_record(pose: LivePose, *, sent: bool = False, reset_counter: int | None = None,
                t_sent_s: float | None = None, not_sent_reason: str | None = None, output: str | None = None,
                switch=None) -> dict:
    """The recorded form of one live filter output (``/ekf/pose``, hw_docs/recording-format.md). ``output``:
    "filter" when the fallback rule passed it on to the send gate, None when not (held in the fallback, or not
    valid); ``switch``: the :class:`~mifly.core.ekf.fallback.Switch` it reports (the first filter pose after the
    fallback)."""
    u = pose.update
    rec = {"t_s": pose.t_s, "source": pose.source, "frame": None if pose.frame is None else list(pose.frame),
           "valid": pose.valid, "reason": pose.reason, "reset": pose.reset,
           "position_m": pose.position_m.tolist(), "velocity_m_s": pose.velocity_m_s.tolist(),
           "quat_wxyz": matrix_to_quat(pose.R_df_a).tolist() if pose.valid or not math.isnan(pose.R_df_a[0, 0])
           else [None] * 4,
           "covariance": pose.covariance.reshape(-1).tolist(), "position_sigma_m": pose.position_sigma_m,
           "accepted": None if u is None else bool(u.accepted), "nis": None if u is None else u.nis,
           "dof": None if u is None else u.dof, "update_reason": None if u is None else u.reason,
           "consistency": pose.consistency, "nis_window": pose.nis_window,
           "sent": bool(sent), "reset_counter": reset_counter, "t_sent_s": t_sent_s, "not_sent_reason": not_sent_reason,
           "output": output, "switch": None if switch is None else switch.to_json()}
    return rec


def observe_frame(localizer, radar: str, frame):
    """A frame's observation as the live filter takes it: ``localizer.observe``, or a NoFix at the frame's stamp
    when the localizer refuses the frame (ValueError), saying why."""
    try:
        return localizer.observe(radar, frame)
    except ValueError as exc:
        return NoFix(float(frame.timestamp_s), f"localizer refused the frame: {exc}", radar)


def _lam_max(P: np.ndarray) -> float:
    """The largest eigenvalue of the position block of the error-state covariance, m²."""
    return max(0.0, float(np.linalg.eigvalsh(P[:3, :3])[-1]))


def step_record(kind: str, *args) -> list:
    """One recorded step (:data:`STEP_KINDS`) as plain JSON values."""
    if kind == "imu":
        t, g, a = args
        return ["imu", float(t), *map(float, g), *map(float, a)]
    if kind == "att":
        t, R = args
        return ["att", float(t), *map(float, np.asarray(R, dtype=float).reshape(9))]
    if kind == "obs":
        radar, index, frame_number, t_frame = args
        return ["obs", str(radar), int(index), int(frame_number), float(t_frame)]
    if kind == "exp":
        return ["exp", float(args[0])]
    if kind == "drn":
        return ["drn"]
    if kind == "fix":
        ih, iv, fn_h, fn_v, first, last, propagated_s, until_s, sigma = args
        opt = (lambda v: None if v is None else float(v))
        return ["fix", int(ih), int(iv), int(fn_h), int(fn_v), int(first), int(last), float(propagated_s),
                opt(until_s), opt(sigma)]
    raise ValueError(f"kind must be one of {STEP_KINDS}, got {kind!r}")


@dataclass(frozen=True)
class FixStep:
    """A recorded ``fix`` step (:data:`STEP_KINDS`): the H/V pair's frame indexes and numbers, and the attitude
    window (``first``–``last`` recorded attitude ``seq``, ``propagated_s`` past the newest to ``until_s`` with
    ``attitude_sigma_rad``; 0 / None / None when not propagated)."""

    index_h: int
    index_v: int
    frame_number_h: int
    frame_number_v: int
    first: int
    last: int
    propagated_s: float
    until_s: float | None
    attitude_sigma_rad: float | None

    @classmethod
    def from_step(cls, s) -> "FixStep":
        if len(s) != 10:
            raise ValueError(f"a fix step has 10 entries, got {len(s)}")
        opt = (lambda v: None if v is None else float(v))
        return cls(int(s[1]), int(s[2]), int(s[3]), int(s[4]), int(s[5]), int(s[6]), float(s[7]), opt(s[8]),
                   opt(s[9]))


@dataclass(frozen=True)
class Output:
    """One output of a replay in order (:func:`replay_outputs`): ``source`` "filter" (``pose`` a
    :class:`LivePose`) or "single" (``pose`` the ``PoseFix``/``NoFix`` of ``fix``, a :class:`FixStep`), and the
    fallback rule's :class:`~mifly.core.ekf.fallback.Choice` (None without a rule)."""

    source: str
    pose: object
    choice: Choice | None
    fix: FixStep | None = None


def replay(live: LiveFilter, steps, observe) -> list[LivePose]:
    """The poses of recorded ``steps`` (:func:`step_record` lists, in order) through ``live``; ``observe(radar,
    index, frame_number, t_frame_s)`` → the frame's RadarObservation or NoFix (recomputed from the recorded frame).
    ``fix`` steps are skipped (they make no filter pose). Raises ValueError naming a malformed step."""
    return [o.pose for o in replay_outputs(live, steps, observe) if o.source == FILTER]


def replay_outputs(live: LiveFilter, steps, observe, *, rule: FallbackRule | None = None, fix=None) -> list[Output]:
    """Every output of recorded ``steps`` in the order the live loop made them: the filter's poses and, with a
    ``rule`` (:class:`~mifly.core.ekf.fallback.FallbackRule`), the single-shot fixes of the ``fix`` steps —
    ``fix(FixStep, obs_h, obs_v)`` → ``PoseFix``/``NoFix`` (recomputed from the recorded frames, with the
    observations the ``obs`` steps made of them; every pair's, as live, so the localizer's record of its recent
    fixes is the live one) — each fix the rule judged (:meth:`~mifly.core.ekf.fallback.FallbackRule.pair_fix`,
    :meth:`~mifly.core.ekf.fallback.FallbackRule.catch_up` after each batch of filter poses) with its
    :class:`Choice`, as live. Raises ValueError naming a malformed step."""
    out: list[Output] = []
    seen: dict = {}  # (radar, index) → the observation an obs step made, the last few
    latest = [None]  # the FixStep of the latest pair's fix

    def emit(poses):
        for p in poses:
            out.append(Output(FILTER, p, None if rule is None else rule.filter_pose(p)))
        if poses and rule is not None:  # the fallback just entered: the latest pair's fix, as live
            got = rule.catch_up()
            if got is not None:
                out.append(Output(SINGLE, got[0], got[1], latest[0]))

    for i, s in enumerate(steps):
        if not isinstance(s, (list, tuple)) or not s or s[0] not in STEP_KINDS:
            raise ValueError(f"steps[{i}] must be a recorded step ({', '.join(STEP_KINDS)}), got {s!r}")
        try:
            if s[0] == "imu":
                emit(live.imu(s[1], s[2:5], s[5:8], drain=False))
            elif s[0] == "att":
                emit(live.attitude(s[1], np.asarray(s[2:11], dtype=float).reshape(3, 3), drain=False))
            elif s[0] == "obs":
                outcome = observe(s[1], int(s[2]), int(s[3]), float(s[4]))
                seen[(s[1], int(s[2]))] = outcome
                while len(seen) > 64:
                    seen.pop(next(iter(seen)))
                emit(live.observation((s[1], int(s[2])), outcome, float(outcome.t_s), drain=False))
            elif s[0] == "exp":
                emit(live.expire(s[1]))
            elif s[0] == "drn":
                emit(live.drain())
            else:
                fs = FixStep.from_step(s)
                if rule is None or fix is None:
                    continue
                got = fix(fs, seen.get(("H", fs.index_h)), seen.get(("V", fs.index_v)))
                latest[0] = fs
                ch = rule.pair_fix(got)
                if ch is not None:
                    out.append(Output(SINGLE, got, ch, fs))
        except (TypeError, IndexError, ValueError) as exc:
            raise ValueError(f"steps[{i}] ({s[0]}): {exc}") from None
    return out
