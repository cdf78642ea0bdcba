"""Which poses go to the autopilot with ``--method ekf``: the filter's, or — while the consistency monitor says the
filter's covariance is overconfident — the single-shot fixes (hw_docs/fusion.md §10, "the fallback").

:class:`FallbackRule` is pure: it sees, in the order the live loop made them, every pose of the live filter
(:meth:`FallbackRule.filter_pose`) and the single-shot fix of every H/V pair (:meth:`FallbackRule.pair_fix`,
:meth:`FallbackRule.catch_up`), and answers each with a :class:`Choice`: pass it on to the send gate or hold it,
and, for the first pose of a source after a switch, the :class:`Switch` with the position step and whether it needs
``reset_counter`` + 1. The same
sequence (recorded: the filter's steps and the ``fix`` steps, :mod:`mifly.core.ekf.live`) gives the same choices —
``mifly localize --method ekf`` reproduces the stream sent, the fallback included.

The rule:

* **Single-shot fixes** of every H/V pair (paired as ``--method single`` pairs, with the observations the filter
  already made of the frames) reach the rule (:meth:`FallbackRule.pair_fix`) whatever the state, so the
  localizer's record of its recent fixes (its translation compensation) is the single-shot method's and the latest
  pair's fix is ready when the fallback begins.
* **Into the fallback** at the first valid filter pose whose verdict is overconfident: that pose and every filter
  pose after it are held. The latest pair's fix goes next if it is newer than the last pose passed on
  (:meth:`FallbackRule.catch_up`, after the poses of that drain), then every pair's fix as it comes.
* **Out of it** once ``resume_updates`` consecutive valid filter poses are trusted (not overconfident): the monitor
  judges a window of 100 radar updates, so a verdict hovering at its bound would otherwise flap. The first filter
  pose newer than the last fix passed on goes next.
* **No stale pose, no jump beyond the noise.** Nothing is passed on that is not newer than the last pose passed on;
  no pose is blended or made up — each is one source's own estimate of its own instant. The step at a switch is
  the difference of the two sources' estimates at the single-shot fix's instant (the filter's position carried
  there with its velocity): ``Δ = p_single − (p_f + v_f (t_single − t_f))`` with ``S = P_single + J P_f Jᵀ``,
  ``J = [I, (t_single − t_f) I]``. When ``d² = Δᵀ S⁻¹ Δ`` is within the chi-square (3 dof) quantile
  ``jump_probability`` (0.999: 16.3, ≈ 4 σ; the autopilot's innovation gate is 5 σ, EKF2_EVP_GATE) the step is
  noise the autopilot fuses as any pose: ``reset_counter`` stays. Beyond it the position jumps and the switch
  carries ``reset_counter`` + 1, so the autopilot resets to the new position instead of rejecting it. (An
  overconfident ``P_f`` understates ``S``: the test then errs toward a reset, the safe side.)
* A filter reset (``pose.reset``) while its poses are held is carried to the first filter pose passed on when no
  single-shot fix went out meanwhile; after one, the step test decides.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy import special

from mifly.core.fix import PoseFix

__all__ = ["FallbackConfig", "FallbackRule", "Choice", "Switch", "FILTER", "SINGLE", "switch_step"]

FILTER, SINGLE = "filter", "single"


@dataclass(frozen=True)
class FallbackConfig:
    """The fallback's settings (recorded with the live filter's, ``LiveFilterSettings.fallback``).

    Attributes:
        enabled: fall back to single-shot fixes while the monitor says overconfident (False: the filter's poses are
            sent whatever it says, the status saying not to trust them — what recordings made before the fallback
            did).
        resume_updates: the filter's poses resume after this many consecutive valid filter poses found trusted
            (one per radar frame: 40 ≈ 0.5 s of two radars at 40 Hz).
        jump_probability: a switch whose position step exceeds this chi-square (3 dof) quantile of the two
            sources' combined covariance carries ``reset_counter`` + 1.
    """

    enabled: bool = True
    resume_updates: int = 40
    jump_probability: float = 0.999

    def __post_init__(self):
        if not isinstance(self.enabled, bool):
            raise ValueError(f"enabled must be True or False, got {self.enabled!r}")
        r = self.resume_updates
        if isinstance(r, bool) or not isinstance(r, int) or not 1 <= r <= 100_000:
            raise ValueError(f"resume_updates must be an integer in 1–100000, got {r!r}")
        p = self.jump_probability
        if isinstance(p, bool) or not isinstance(p, (int, float)) or not 0.0 < p < 1.0:
            raise ValueError(f"jump_probability must be a number in (0, 1), got {p!r}")

    @property
    def jump_bound(self) -> float:
        """The chi-square (3 dof) quantile of ``jump_probability`` (``d²``)."""
        return 2.0 * float(special.gammaincinv(1.5, self.jump_probability))


@dataclass(frozen=True)
class Switch:
    """A switch of the source, reported on the first pose of the new source passed on.

    Attributes:
        t_s: that pose's instant (host clock); to: the new source (:data:`FILTER` or :data:`SINGLE`).
        since_s: the instant of the pose that decided the switch (the first overconfident one, or the
            ``resume_updates``-th trusted one).
        step_m: ``|Δ|``, the position step between the two sources' estimates (NaN when not compared).
        mahalanobis: ``√d²`` (NaN when not compared); reset: ``reset_counter`` + 1; reason: why, in words.
    """

    t_s: float
    to: str
    since_s: float
    step_m: float
    mahalanobis: float
    reset: bool
    reason: str

    def to_json(self) -> dict:
        f = (lambda v: None if not math.isfinite(v) else float(v))
        return {"t_s": float(self.t_s), "to": self.to, "since_s": float(self.since_s), "step_m": f(self.step_m),
                "mahalanobis": f(self.mahalanobis), "reset": bool(self.reset), "reason": self.reason}


@dataclass(frozen=True)
class Choice:
    """The rule's answer for one pose: ``out`` pass it on to the send gate (else ``reason`` says why not), its
    ``source``, and the :class:`Switch` when it is the first of its source after one."""

    out: bool
    source: str
    reason: str = ""
    switch: Switch | None = None


def switch_step(filter_pose, fix: PoseFix) -> tuple[float, float]:
    """``(|Δ| m, d²)``: the single-shot ``fix`` against the filter pose carried to its instant (module docstring).
    ``filter_pose``: ``t_s``, ``position_m`` (3,), ``velocity_m_s`` (3,), ``covariance`` (6, 6) of position and
    velocity."""
    dt = float(fix.t_s) - float(filter_pose.t_s)
    p = np.asarray(filter_pose.position_m, dtype=float) + dt * np.asarray(filter_pose.velocity_m_s, dtype=float)
    d = np.asarray(fix.position_m, dtype=float) - p
    J = np.hstack([np.eye(3), dt * np.eye(3)])
    S = np.asarray(fix.covariance_m2, dtype=float) + J @ np.asarray(filter_pose.covariance, dtype=float) @ J.T
    try:
        d2 = float(d @ np.linalg.solve(S, d))
    except np.linalg.LinAlgError:
        d2 = math.inf
    if not math.isfinite(d2) or d2 < 0:
        d2 = math.inf
    return float(np.linalg.norm(d)), d2


@dataclass
class FallbackStats:
    """What the rule passed on and when it switched (pose instants, host clock)."""

    out: dict = field(default_factory=lambda: {FILTER: 0, SINGLE: 0})
    held: int = 0
    single_nofix: int = 0
    entered: int = 0  # switches into the fallback
    resumed: int = 0  # switches back to the filter
    switches: list = field(default_factory=list)  # Switch, in order
    fallback_s: float = 0.0  # completed fallback periods


class FallbackRule:
    """The choice of source (module docstring). ``config``: :class:`FallbackConfig`."""

    def __init__(self, config: FallbackConfig | None = None):
        self.config = FallbackConfig() if config is None else config
        if not isinstance(self.config, FallbackConfig):
            raise ValueError(f"config must be a FallbackConfig, got {type(self.config).__name__}")
        self._bound = self.config.jump_bound
        self.state = FILTER
        self._trusted_run = 0
        self._last_filter = None  # newest valid filter pose (held or not)
        self._last_out_t = -math.inf
        self._last_out_source: str | None = None
        self._last_single: PoseFix | None = None
        self._latest = None  # the latest pair's fix not passed on (pair_fix, catch_up)
        self._pending: tuple | None = None  # (to, since_s, reason) until the first pose of the new source goes
        self._filter_reset = False  # a filter reset among the held poses
        self._since = math.nan  # when the current fallback began
        self._newest_t = -math.inf
        self.stats = FallbackStats()

    # -- inputs --------------------------------------------------------------------------------------------------
    def filter_pose(self, pose) -> Choice:
        """A live filter pose (``LivePose``: ``t_s``, ``valid``, ``reason``, ``reset``, ``consistency``,
        ``position_m``, ``velocity_m_s``, ``covariance``)."""
        t = float(pose.t_s)
        self._newest_t = max(self._newest_t, t)
        if not pose.valid:
            self._trusted_run = 0
            return Choice(False, FILTER, str(pose.reason))
        if not self.config.enabled:
            return self._out_filter(pose, None)
        self._last_filter = pose
        overconfident = pose.consistency == "overconfident"
        if self.state == FILTER:
            if overconfident:
                self.state, self._trusted_run, self._since = SINGLE, 0, t
                self.stats.entered += 1
                self._pending = (SINGLE, t, "the filter's covariance is overconfident (consistency monitor)")
                self._filter_reset = bool(pose.reset)
                return self._hold(pose)
            if t <= self._last_out_t:  # older than a single-shot fix sent after the switch back
                self._filter_reset = self._filter_reset or bool(pose.reset)
                return self._hold(pose, "not newer than the last pose passed on (a single-shot fix)")
            return self._out_filter(pose, self._pending if self._pending and self._pending[0] == FILTER else None)
        # in the fallback
        self._filter_reset = self._filter_reset or bool(pose.reset)
        self._trusted_run = 0 if overconfident else self._trusted_run + 1
        if self._trusted_run < self.config.resume_updates:
            return self._hold(pose)
        self.state = FILTER
        self.stats.resumed += 1
        self.stats.fallback_s += t - self._since
        self._since = math.nan
        self._pending = (FILTER, t, f"the filter's covariance trusted again ({self.config.resume_updates} "
                                    "consecutive poses not overconfident)")
        if t <= self._last_out_t:
            return self._hold(pose, "not newer than the last pose passed on (a single-shot fix)")
        return self._out_filter(pose, self._pending)

    def wants_fix(self, t_s: float) -> bool:
        """Whether a single-shot fix at ``t_s`` (host clock) would be passed on now: in the fallback and newer than
        the last pose passed on."""
        return self.config.enabled and self.state == SINGLE and float(t_s) > self._last_out_t

    def pair_fix(self, fix) -> Choice | None:
        """The single-shot fix (``PoseFix`` or ``NoFix``) of an H/V pair — the loop fixes every pair, so that the
        localizer's own record of recent fixes (its translation compensation) is the single-shot method's. In the
        fallback and newer than the last pose passed on: judged now (its :class:`Choice`). Otherwise kept as the
        latest fix (None), for :meth:`catch_up`."""
        if self.wants_fix(fix.t_s):
            self._latest = None
            return self._single(fix)
        self._latest = fix
        return None

    def catch_up(self):
        """After the filter poses of one drain or horizon expiry: ``(fix, Choice)`` for the latest fix kept by
        :meth:`pair_fix` if the fallback, just entered, wants it (newer than the last pose passed on), else None —
        so the first single-shot fix goes out without waiting for the next pair."""
        f = self._latest
        if f is None or not self.wants_fix(f.t_s):
            return None
        self._latest = None
        return f, self._single(f)

    # -- reading -------------------------------------------------------------------------------------------------
    def fallback_seconds(self) -> float:
        """Time spent in the fallback so far (pose instants), the current period included."""
        now = self.stats.fallback_s
        if self.state == SINGLE and math.isfinite(self._since):
            now += max(0.0, self._newest_t - self._since)
        return now

    def summary(self, last: int = 10) -> dict:
        """Counts for a status or summary: ``state``, ``out`` per source, ``held``, ``single_nofix``, ``seconds``
        in fallback, ``switches`` (changes of state: ``entered`` + ``resumed``), ``switch_resets``,
        ``recent_switches`` (the last ``last`` reported on a pose)."""
        s = self.stats
        return {"enabled": self.config.enabled, "state": self.state, "out": dict(s.out), "held": s.held,
                "single_nofix": s.single_nofix, "seconds": round(self.fallback_seconds(), 4),
                "switches": s.entered + s.resumed, "entered": s.entered, "resumed": s.resumed,
                "switch_resets": sum(1 for w in s.switches if w.reset),
                "recent_switches": [w.to_json() for w in s.switches[-last:]]}

    # -- internals -----------------------------------------------------------------------------------------------
    def _single(self, fix) -> Choice:
        t = float(fix.t_s)
        self._newest_t = max(self._newest_t, t)
        if not isinstance(fix, PoseFix):
            self.stats.single_nofix += 1
            return Choice(False, SINGLE, str(getattr(fix, "reason", "no fix")))
        if t <= self._last_out_t:  # not reached through wants_fix; kept for safety
            self.stats.held += 1
            return Choice(False, SINGLE, "not newer than the last pose passed on")
        switch = None
        if self._pending is not None and self._pending[0] == SINGLE:
            ref = self._last_filter
            step, d2 = switch_step(ref, fix) if ref is not None else (math.nan, math.nan)
            switch = self._switch(t, self._pending, step, d2, False)
        self._last_single = fix
        self._last_out_t, self._last_out_source = t, SINGLE
        self.stats.out[SINGLE] += 1
        return Choice(True, SINGLE, "", switch)

    def _hold(self, pose, why: str | None = None) -> Choice:
        self.stats.held += 1
        return Choice(False, FILTER, why or "fallback: the filter's covariance is not trusted (consistency monitor "
                                            "overconfident): single-shot fixes are sent instead")

    def _out_filter(self, pose, pending) -> Choice:
        switch = None
        if pending is not None:
            if self._last_out_source == SINGLE and self._last_single is not None:
                step, d2 = switch_step(pose, self._last_single)
                switch = self._switch(float(pose.t_s), pending, step, d2, False)
            else:  # no single-shot fix went out: the filter goes on from its own last pose
                switch = self._switch(float(pose.t_s), pending, math.nan, math.nan, self._filter_reset)
        self._filter_reset = False
        self._last_out_t, self._last_out_source = float(pose.t_s), FILTER
        self.stats.out[FILTER] += 1
        return Choice(True, FILTER, "", switch)

    def _switch(self, t: float, pending: tuple, step: float, d2: float, forced_reset: bool) -> Switch:
        to, since, why = pending
        jump = math.isfinite(d2) and d2 > self._bound or (not math.isfinite(d2) and not math.isnan(d2))
        reset = bool(forced_reset or jump)
        maha = math.sqrt(d2) if math.isfinite(d2) else (math.inf if not math.isnan(d2) else math.nan)
        if math.isnan(step):
            words = f"{why}; " + ("the filter reset meanwhile: reset_counter + 1" if reset else "no step to compare")
        else:
            words = (f"{why}; step {step * 100:.1f} cm = {maha:.1f} σ of the two sources' combined covariance "
                     + (f"(above {math.sqrt(self._bound):.1f} σ): reset_counter + 1" if reset
                        else f"(within {math.sqrt(self._bound):.1f} σ): no reset"))
        w = Switch(t_s=t, to=to, since_s=since, step_m=step, mahalanobis=maha, reset=reset, reason=words)
        self.stats.switches.append(w)
        self._pending = None
        return w
