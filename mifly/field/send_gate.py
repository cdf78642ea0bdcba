"""The "never a stale pose" rules of ``mifly run`` (functional core; pure, the caller supplies every time, s).

* :class:`SendGate` — whether a fix may be sent and with which ``reset_counter``: never twice, never one older
  than the last sent, never one older than ``max_fix_age_s`` (a stale pose), never while the link is down;
  ``reset_counter`` + 1 at every discontinuity (first fix, re-acquisition after a gap, radar reconnect, attitude
  gap, link loss, calibration change). Its answer is a :class:`Decision`.
* :class:`StaleCheck` — an independent count of stale messages actually written (must stay 0).
* :class:`DeliveryLag` — how late a radar's frames arrive against the board's own schedule (frame counter ×
  trigger interval): a frame delivered late is stale however fresh its arrival.
"""
from __future__ import annotations

import collections
from dataclasses import dataclass

__all__ = ["Decision", "SendGate", "StaleCheck", "DeliveryLag"]


@dataclass(frozen=True)
class Decision:
    """Whether to send a fix, why not, and the ``reset_counter`` it would carry (``reset``: a new discontinuity)."""

    send: bool
    reason: str
    reset_counter: int
    reset: bool = False


class SendGate:
    """The "never a stale pose" rules (see module docstring). Pure; the caller supplies times.

    ``decide(pair_seq, t_fix_s, t_ready_s, now_s, link_up)`` → :class:`Decision`; after the bytes are written,
    ``commit(decision, pair_seq, t_fix_s, now_s)``. ``discontinuity(why)`` makes the next sent fix a reset.
    ``reset_counter`` starts at 0; the first fix sent carries 1.
    """

    def __init__(self, *, reacquire_gap_s: float = 0.25, max_fix_age_s: float = 0.2):
        self.reacquire_gap_s, self.max_fix_age_s = float(reacquire_gap_s), float(max_fix_age_s)
        self.reset_counter = 0
        self.resets = 0
        self._need_reset = True
        self.reset_reasons: list[str] = []
        self._pending_reason = "first fix"
        self.last_pair_seq: int | None = None
        self.last_t_fix_s: float | None = None
        self.stale_refused = 0

    def discontinuity(self, why: str) -> None:
        if not self._need_reset:
            self._pending_reason = why
        self._need_reset = True

    def decide(self, pair_seq: int, t_fix_s: float, t_ready_s: float, now_s: float, link_up: bool) -> Decision:
        if not link_up:
            self.discontinuity("link lost")
            return Decision(False, "link down", self.reset_counter)
        if self.last_pair_seq is not None and pair_seq <= self.last_pair_seq:
            self.stale_refused += 1
            return Decision(False, "already sent", self.reset_counter)
        if self.last_t_fix_s is not None and not t_fix_s > self.last_t_fix_s:
            self.stale_refused += 1
            return Decision(False, "not newer than the last pose sent", self.reset_counter)
        age = now_s - min(t_ready_s, t_fix_s)
        if age > self.max_fix_age_s:
            self.stale_refused += 1
            return Decision(False, f"stale: {age * 1e3:.0f} ms old", self.reset_counter)
        reset = self._need_reset or (self.last_t_fix_s is not None
                                     and t_fix_s - self.last_t_fix_s > self.reacquire_gap_s)
        if reset and not self._need_reset:
            self._pending_reason = f"re-acquired after {t_fix_s - self.last_t_fix_s:.2f} s without a pose"
        return Decision(True, self._pending_reason if reset else "", self.reset_counter + 1 if reset
                        else self.reset_counter, reset)

    def commit(self, decision: Decision, pair_seq: int, t_fix_s: float) -> None:
        if decision.reset:
            self.reset_counter = decision.reset_counter
            self.resets += 1
            self.reset_reasons.append(decision.reason)
            self._need_reset = False
        self.last_pair_seq = pair_seq
        self.last_t_fix_s = t_fix_s


class StaleCheck:
    """An independent check of what was actually written: a message is stale if its fix is not newer than the
    previous written one, its pair was written before, or it was written more than ``max_age_s`` after its
    frames arrived. ``stale_sent`` counts them (must stay 0)."""

    def __init__(self, max_age_s: float):
        self.max_age_s = max_age_s
        self.stale_sent = 0
        self._last_t: float | None = None
        self._pairs: set = set()

    def written(self, pair_seq: int, t_fix_s: float, t_ready_s: float, t_write_s: float) -> bool:
        stale = ((self._last_t is not None and t_fix_s <= self._last_t) or pair_seq in self._pairs
                 or t_write_s - t_ready_s > self.max_age_s)
        self._pairs.add(pair_seq)
        self._last_t = t_fix_s if self._last_t is None else max(self._last_t, t_fix_s)
        self.stale_sent += int(stale)
        return stale


class DeliveryLag:
    """How late a radar's frames arrive against the board's own schedule: frame k of a stream triggered every
    ``interval_s`` cannot arrive before ``a0 + k·interval_s``; the lag of a frame is its arrival minus that, with
    ``a0`` the earliest offset seen over the last ``window_s`` (so the board's crystal drift does not accumulate).
    A host stall, or a board that fell behind, shows as lag; a frame lagging more than a fix may be old is stale
    however fresh its arrival. Frame numbers are uint16 and wrap; ``reset()`` at a reconnect (numbers restart)."""

    def __init__(self, interval_s: float, window_s: float = 30.0):
        self.interval_s = float(interval_s)
        self.window_s = float(window_s)
        self.reset()

    def reset(self) -> None:
        self._last_fn: int | None = None
        self._k = 0
        self._mins: collections.deque = collections.deque()  # (arrival, offset), offsets increasing

    def update(self, frame_number: int, arrival_s: float) -> float:
        """The lag of this frame, s (≥ 0)."""
        fn = int(frame_number) & 0xFFFF
        if self._last_fn is not None:
            self._k += (fn - self._last_fn) & 0xFFFF
        self._last_fn = fn
        off = arrival_s - self._k * self.interval_s
        while self._mins and self._mins[-1][1] >= off:
            self._mins.pop()
        self._mins.append((arrival_s, off))
        while self._mins[0][0] < arrival_s - self.window_s:
            self._mins.popleft()
        return max(0.0, off - self._mins[0][1])
