"""What a live run reports: each radar's status (:class:`RadarStatus`), the summary ``mifly run`` prints
(:class:`RunSummary`) and the stages each sent pose is timed in (:data:`STAGES`, :func:`stages_ms`).

Filled by :class:`mifly.field.pipeline.LivePipeline` (these names are re-exported there).
"""
from __future__ import annotations

import collections
from dataclasses import dataclass, field

from mifly.field.records import percentile_ms

__all__ = ["RadarStatus", "RunSummary", "STAGES", "stages_ms"]


@dataclass
class RadarStatus:
    frames: int = 0
    dropped: int = 0
    reconnects: int = 0
    session: int = 0
    last_arrival_s: float | None = None
    snr_db: float | None = None
    silent: bool = False
    lag_s: float = 0.0
    recent: collections.deque = field(default_factory=lambda: collections.deque(maxlen=200))

    def rate_hz(self, now_s: float) -> float:
        n = sum(1 for t in self.recent if t > now_s - 1.0)
        return float(n)


@dataclass
class RunSummary:
    """What ``mifly run`` prints with ``--json`` (plus details for the panel and tests)."""

    seconds: float
    pairs: int
    fixes: int
    sent: int
    nofix: dict
    resets: int
    stale_sent: int
    latency_s: list
    record: str | None
    reset_counters: list = field(default_factory=list)
    events: list = field(default_factory=list)
    localizer_s: list = field(default_factory=list)
    stages_s: dict = field(default_factory=dict)
    attitude_samples: int = 0
    attitude_propagated: int = 0
    behind: int = 0
    velocity_sent: int = 0
    output: dict | None = None
    rate_limited: int = 0
    anchor_use: dict = field(default_factory=dict)
    rt_priority: dict = field(default_factory=lambda: {"asked": 0, "granted": 0})
    observed_ahead: int = 0
    ekf: dict | None = None  # --method ekf: the live filter's health (mifly.field.live_filter)
    gc: dict = field(default_factory=dict)  # the garbage collector while streaming (mifly.field.quiet_heap)

    @property
    def attitude_hz(self) -> float:
        """Attitude samples received per second over the run."""
        return self.attitude_samples / self.seconds if self.seconds > 0 else 0.0

    def to_json(self) -> dict:
        return {"seconds": round(self.seconds, 3), "pairs": self.pairs, "fixes": self.fixes, "sent": self.sent,
                "nofix": dict(sorted(self.nofix.items())), "resets": self.resets, "stale_sent": self.stale_sent,
                "latency_ms": {"p50": percentile_ms(self.latency_s, 50), "p99": percentile_ms(self.latency_s, 99)},
                "record": self.record, "stages_ms": stages_ms(self.stages_s),
                "attitude": {"rate_hz": round(self.attitude_hz, 1), "samples": self.attitude_samples,
                             "propagated_fixes": self.attitude_propagated},
                "behind": self.behind, "velocity": {"sent": self.velocity_sent},
                "output": dict(self.output or {}, rate_limited=self.rate_limited),
                "priority": dict(self.rt_priority),
                **({"site": {"fixes_by_anchors": dict(sorted(self.anchor_use.items()))}} if self.anchor_use else {}),
                **({"ekf": self.ekf} if self.ekf is not None else {}),
                **({"gc": dict(self.gc)} if self.gc else {})}


#: The stages of one sent pose, in order, as ``stages_ms`` names them (each the time from the previous instant):
#: ``pairing`` later frame's arrival → pair decided; ``wait`` → its processing started; ``attitude`` → attitude
#: window ready; ``fix`` → localizer returned; ``send`` → ODOMETRY bytes written. ``total``: arrival → bytes written
#: (= ``latency_ms``); ``from_ready``: pair decided → bytes written; ``from_acquisition``: the later frame's
#: acquisition mid-point → bytes written.
STAGES = ("pairing", "wait", "attitude", "fix", "send", "total", "from_ready", "from_acquisition")


def stages_ms(stages_s: dict) -> dict:
    """``{stage: {"p50": ms, "p99": ms}}`` for every stage in :data:`STAGES` (None where no pose was sent)."""
    return {k: {"p50": percentile_ms(stages_s.get(k, []), 50), "p99": percentile_ms(stages_s.get(k, []), 99)}
            for k in STAGES}
