"""The live pipeline of ``mifly run``: two radar streams → pairing → one fix at a time → ODOMETRY, recorded.

Functional core (pure, injected clocks, unit-tested without devices):

* :class:`PairingCore` — pairs the two radars' frames in arrival order; each frame is used at most once.
* :class:`AttitudeHistory` — the flight controller's attitude referred to the anchor frame, on the host clock,
  as a rolling buffer; :meth:`AttitudeHistory.window` gives the ``ImuLog`` for one fix, or the reason there is none
  (a gap, nothing yet, nothing at all).
* :class:`SendGate` — whether a fix may be sent and with which ``reset_counter``: never twice, never one older
  than the last sent, never one older than ``max_fix_age_s`` (a stale pose), never while the link is down;
  ``reset_counter`` + 1 at every discontinuity (first fix, re-acquisition after a gap, radar reconnect, attitude
  gap, link loss, calibration change).
* :class:`DeliveryLag` — how late a radar's frames arrive against the board's own schedule (frame counter ×
  trigger interval): a frame delivered late is stale however fresh its arrival.
* :func:`reason_key` — a NoFix reason without its numbers, for counting.
* :func:`fix_record` — the recorded form of a fix / NoFix (also the poses CSV's source).
* :func:`localize_recording` — offline localization of a flight recording through the same pairing and the same
  attitude windows, so a recording reproduces the live fixes bit for bit.

Device shell: :class:`LivePipeline` (driver threads queue frames; one thread pairs, localizes, sends, records).

Times: host monotonic seconds throughout (hw_docs/frames.md §8). Latency = the later frame of a pair arrived →
its ODOMETRY bytes written.
"""
from __future__ import annotations

import collections
import itertools
import logging
import math
import queue
import re
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from mifly.core.fix import NoFix, PoseFix
from mifly.core.frames import RADAR_NAMES, matrix_to_euler
from mifly.core.imu import ImuLog

__all__ = ["PipelineConfig", "PairingCore", "Pair", "Unpaired", "AttitudeHistory", "AttitudeWindow", "SendGate",
           "Decision", "reason_key", "fix_record", "localize_recording", "LivePipeline", "RunSummary",
           "percentile_ms", "attitude_sample"]

log = logging.getLogger("mifly.field.pipeline")


@dataclass(frozen=True)
class PipelineConfig:
    """Live pipeline settings (s).

    Attributes:
        max_pair_dt_s: two frames further apart than this are not paired.
        attitude_wait_s: after a pair is complete, how long to wait for an attitude sample past the fix time.
        attitude_max_gap_s: attitude samples further apart than this are a gap (no fix across it).
        attitude_history_s: attitude kept before the fix time for the localizer's rate window.
        reacquire_gap_s: a fix after this long without a sent fix is a re-acquisition (reset_counter + 1).
        max_fix_age_s: a fix whose later frame arrived, or whose fix instant lies, longer ago than this is stale:
            never sent (and a pair already this old when its turn comes is not localized).
        radar_silence_s: a radar without a frame for this long is reported silent (event, discontinuity).
    """

    max_pair_dt_s: float = 0.05
    attitude_wait_s: float = 0.02
    attitude_max_gap_s: float = 0.1
    attitude_history_s: float = 0.15
    reacquire_gap_s: float = 0.25
    max_fix_age_s: float = 0.2
    radar_silence_s: float = 0.25

    def __post_init__(self):
        for name in self.__dataclass_fields__:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ValueError(f"{name} must be a positive number, got {v!r}")


_NUM = re.compile(r"[0-9(\[]")


def reason_key(reason) -> str:
    """A NoFix (or its reason text) → a short key without numbers: the text up to its first digit, ``(`` or
    ``[``, e.g. ``"H: anchor sideband SNR 1.2 dB below threshold 3.0 dB"`` → ``"H: anchor sideband SNR"``. A NoFix
    with a ``code`` attribute (newer localizers) gives ``"<radar>: <code>"``."""
    if isinstance(reason, NoFix):
        code = getattr(reason, "code", None)
        if code:
            return f"{reason.radar}: {code}" if reason.radar else str(code)
        reason = reason.reason
    text = str(reason)
    m = _NUM.search(text)
    key = (text[:m.start()] if m else text).strip().rstrip(":,;=").strip()
    return key or text.strip()


# --- pairing ------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Pair:
    """Two frames to localize together. ``h``/``v``: whatever was pushed (e.g. StreamedFrame); ``t_ready_s``:
    arrival of the later one; ``seq``: 0, 1, 2… in pairing order."""

    seq: int
    h: Any
    v: Any
    t_h_s: float
    t_v_s: float
    index_h: int
    index_v: int
    t_ready_s: float


@dataclass(frozen=True)
class Unpaired:
    """A frame that found no partner: ``radar`` is the one whose frame is missing; ``reason`` the NoFix text."""

    item: Any
    radar_missing: str
    t_s: float
    index: int
    reason: str


class PairingCore:
    """Pairs the H and V streams online: each frame with the other radar's frame closest in time (mutual nearest
    neighbours by stamp), each frame at most once, decided as soon as later frames cannot change the choice.

    ``push(radar, item, t_s, arrival_s, session)`` with each radar's frames in arrival order (the two streams may
    interleave arbitrarily, e.g. bunched after a host stall) returns what became decided: :class:`Pair` objects and
    :class:`Unpaired` frames (no partner within ``max_pair_dt_s``, or the partner went to a closer frame). A pair
    whose next same-radar frame could still be closer waits for it, unless that frame — predicted from the radar's
    last frame interval — would be farther. A new ``session`` (driver reconnect) drops that radar's pending frames.
    A frame waits for the other radar while its own radar's newest frame is at most ``hold_s`` later (one stream
    may stall while the other flows, as when a host stall bunches one board's frames). Deterministic in its inputs:
    replaying a recording in file order pairs exactly as live.
    """

    def __init__(self, max_pair_dt_s: float = 0.05, hold_s: float = 0.35):
        if not (isinstance(max_pair_dt_s, (int, float)) and math.isfinite(max_pair_dt_s) and max_pair_dt_s > 0):
            raise ValueError(f"max_pair_dt_s must be a positive number, got {max_pair_dt_s!r}")
        self.max_pair_dt_s = float(max_pair_dt_s)
        self.hold_s = max(float(hold_s), self.max_pair_dt_s)
        self._pending: dict[str, collections.deque] = {n: collections.deque() for n in RADAR_NAMES}
        self._session: dict[str, int | None] = {n: None for n in RADAR_NAMES}
        self._last_t: dict[str, float | None] = {n: None for n in RADAR_NAMES}
        self._period: dict[str, float | None] = {n: None for n in RADAR_NAMES}
        self._index = {n: 0 for n in RADAR_NAMES}
        self.pairs = 0

    def push(self, radar: str, item, t_s: float, arrival_s: float, session: int = 0) -> list:
        if radar not in RADAR_NAMES:
            raise ValueError(f"radar must be one of {RADAR_NAMES}, got {radar!r}")
        if not (isinstance(t_s, (int, float, np.floating)) and math.isfinite(t_s)):
            raise ValueError(f"t_s must be a finite number, got {t_s!r}")
        other = "V" if radar == "H" else "H"
        t_s = float(t_s)
        out = []
        index = self._index[radar]
        self._index[radar] += 1
        if self._session[radar] is not None and session != self._session[radar]:
            while self._pending[radar]:
                old = self._pending[radar].popleft()
                out.append(Unpaired(old[0], other, old[1], old[3], f"{radar}: radar reconnected before a {other} "
                                                                     "frame was paired with this one"))
            self._last_t[radar] = self._period[radar] = None
        self._session[radar] = session
        last = self._last_t[radar]
        if last is not None and not t_s > last:
            out.append(Unpaired(item, other, t_s, index, f"{radar}: frame stamp not after the previous one"))
            return out
        if last is not None and t_s - last < 1.0:
            self._period[radar] = t_s - last
        self._last_t[radar] = t_s
        self._pending[radar].append((item, t_s, float(arrival_s), index))
        self._decide(out)
        return out

    def _decide(self, out: list) -> None:
        dt_max = self.max_pair_dt_s
        P = self._pending
        while P["H"] or P["V"]:
            heads = [n for n in RADAR_NAMES if P[n]]
            a = min(heads, key=lambda n: P[n][0][1])
            b = "V" if a == "H" else "H"
            A = P[a][0]
            if not P[b]:
                if self._last_t[a] - A[1] > self.hold_s:  # the other radar is silent (or stalled too long)
                    P[a].popleft()
                    out.append(Unpaired(A[0], b, A[1], A[3], f"{b}: no {b} frame within {dt_max:g} s of the "
                                                             f"{a} frame"))
                    continue
                return
            B = P[b][0]
            gap = B[1] - A[1]
            if gap > dt_max:
                P[a].popleft()
                out.append(Unpaired(A[0], b, A[1], A[3], f"{b}: no {b} frame within {dt_max:g} s of the {a} frame"))
                continue
            if len(P[a]) > 1:
                closer = abs(P[a][1][1] - B[1]) < gap
            elif self._period[a] is not None and A[1] + self._period[a] - B[1] >= gap:
                closer = False  # the next frame of radar a will come too late to be closer
            else:
                return  # the next frame of radar a may still be closer to B: wait for it
            if closer:
                P[a].popleft()
                out.append(Unpaired(A[0], b, A[1], A[3], f"{b}: the nearest {b} frame paired with a closer "
                                                         f"{a} frame"))
                continue
            P[a].popleft()
            P[b].popleft()
            h, v = (A, B) if a == "H" else (B, A)
            out.append(Pair(self.pairs, h[0], v[0], h[1], v[1], h[3], v[3], max(h[2], v[2])))
            self.pairs += 1


# --- attitude -----------------------------------------------------------------------------------------------------
def attitude_sample(R_df_a: np.ndarray) -> np.ndarray:
    """Roll, pitch, yaw (3,) of ``R_df^a`` as the ImuLog holds them (hw_docs/frames.md §4)."""
    r, p, y = matrix_to_euler(np.asarray(R_df_a, dtype=float))
    return np.array([float(r), float(p), float(y)])


@dataclass(frozen=True, eq=False)
class AttitudeWindow:
    """The attitude given to the localizer for one fix: ``imu`` and the seq range ``first``…``last`` it holds."""

    imu: ImuLog
    first: int
    last: int


class AttitudeHistory:
    """Rolling attitude samples ``(t_s host clock, rpy_rad (3,), seq)``; thread-safe (the MAVLink thread adds,
    the pipeline thread reads). Samples with a time not after the newest are refused (returns False).

    Args:
        keep_s: samples older than the newest by more than this are forgotten.
        max_gap_s: consecutive samples further apart are a gap.
        history_s: how far before the fix time a window reaches, and (unless ``future_s``) how far after it.
        future_s: how far after the fix time a window reaches (None: ``history_s``). The localizer reads the
            attitude within its rate window and the pair's frame times of the fix time; a window that ran on to
            the newest sample would cost time in proportion to the history held (a whole flight, offline).
    """

    def __init__(self, *, keep_s: float = 2.0, max_gap_s: float = 0.1, history_s: float = 0.15,
                 future_s: float | None = None):
        self.keep_s, self.max_gap_s, self.history_s = float(keep_s), float(max_gap_s), float(history_s)
        self.future_s = self.history_s if future_s is None else float(future_s)
        self._t_array: np.ndarray | None = None  # the times as an array, until the next add (offline: built once)
        self._t: collections.deque = collections.deque()
        self._rpy: collections.deque = collections.deque()
        self._seq: collections.deque = collections.deque()
        self._cond = threading.Condition()
        self.refused = 0

    def add(self, t_s: float, rpy_rad, seq: int) -> bool:
        t_s = float(t_s)
        with self._cond:
            if not math.isfinite(t_s) or (self._t and t_s <= self._t[-1]):
                self.refused += 1
                return False
            self._t.append(t_s)
            self._t_array = None
            self._rpy.append(np.asarray(rpy_rad, dtype=float).copy())
            self._seq.append(int(seq))
            while self._t and self._t[0] < t_s - self.keep_s:
                self._t.popleft(), self._rpy.popleft(), self._seq.popleft()
            self._cond.notify_all()
        return True

    def clear(self) -> None:
        with self._cond:
            self._t.clear(), self._rpy.clear(), self._seq.clear()
            self._t_array = None

    @property
    def latest_s(self) -> float | None:
        with self._cond:
            return self._t[-1] if self._t else None

    def wait_past(self, t_s: float, deadline_s: float, clock: Callable[[], float]) -> bool:
        """Block until a sample later than ``t_s`` is held or ``clock()`` reaches ``deadline_s``."""
        with self._cond:
            while not (self._t and self._t[-1] >= t_s):
                left = deadline_s - clock()
                if left <= 0:
                    return False
                self._cond.wait(min(left, 0.05))
            return True

    def window(self, t_query_s: float) -> AttitudeWindow | NoFix:
        """The samples of the gap-free run bracketing ``t_query_s`` from ``t_query_s − history_s`` to
        ``t_query_s + future_s`` (with the samples just outside, so both ends are bracketed), or a NoFix saying why
        not (no attitude, not yet, a gap, too old)."""
        with self._cond:
            if self._t_array is None:
                self._t_array = np.fromiter(self._t, float, len(self._t))
            t = self._t_array
            if t.size == 0:
                return NoFix(t_query_s, "attitude: no attitude from the flight controller", None)
            j = int(np.searchsorted(t, t_query_s, side="left"))  # first sample ≥ t_query
            if j >= t.size:
                return NoFix(t_query_s, f"attitude: none yet after the fix time (newest {t_query_s - t[-1]:.3f} s "
                                        f"before it)", None)
            if j == 0 and t[0] > t_query_s:
                return NoFix(t_query_s, "attitude: none before the fix time (attitude gap)", None)
            lo = j - 1 if t[j] > t_query_s else j
            if t[j] - t[lo] > self.max_gap_s:
                return NoFix(t_query_s, f"attitude gap: {t[j] - t[lo]:.3f} s without a sample at the fix time",
                             None)
            start = lo
            while start > 0 and t[start] > t_query_s - self.history_s and t[start] - t[start - 1] <= self.max_gap_s:
                start -= 1
            end = j
            while end + 1 < t.size and t[end] < t_query_s + self.future_s and t[end + 1] - t[end] <= self.max_gap_s:
                end += 1
            if end == start:  # one sample exactly at the query: widen to a neighbour (ImuLog needs two)
                if end + 1 < t.size and t[end + 1] - t[end] <= self.max_gap_s:
                    end += 1
                elif start > 0 and t[start] - t[start - 1] <= self.max_gap_s:
                    start -= 1
                else:
                    return NoFix(t_query_s, "attitude gap: an isolated sample at the fix time", None)
            rpy = np.stack(list(itertools.islice(self._rpy, start, end + 1)))  # (deque indexing is O(n) each)
            seq0, seq1 = self._seq[start], self._seq[end]
        return AttitudeWindow(ImuLog(t[start:end + 1].copy(), rpy), seq0, seq1)


# --- send decision ------------------------------------------------------------------------------------------------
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


# --- records ------------------------------------------------------------------------------------------------------
def _frame_ref(index, frame_number, timestamp_s, arrival_s) -> dict:
    return {"index": int(index), "frame_number": int(frame_number), "timestamp_s": float(timestamp_s),
            "arrival_s": None if arrival_s is None else float(arrival_s)}


def fix_record(outcome: PoseFix | NoFix, *, frames: dict | None = None, imu: AttitudeWindow | None = None,
               t_done_s: float | None = None, sent: bool = False, t_sent_s: float | None = None,
               reset_counter: int | None = None, not_sent_reason: str | None = None) -> dict:
    """The recorded form (FIX_SCHEMA of mifly.flight_recording) of one localizer outcome."""
    rec: dict = {"t_s": float(outcome.t_s), "frames": frames or {"H": None, "V": None},
                 "imu": None if imu is None else {"first": imu.first, "last": imu.last},
                 "t_done_s": t_done_s, "sent": bool(sent), "t_sent_s": t_sent_s, "reset_counter": reset_counter}
    if isinstance(outcome, PoseFix):
        rec.update(status="fix", reason=None, reason_key=None, radar=None,
                   position_m=[float(v) for v in outcome.position_m],
                   quat_wxyz=[float(v) for v in outcome.quat_wxyz],
                   covariance_m2=[float(v) for v in np.asarray(outcome.covariance_m2).reshape(-1)],
                   snr_db={k: float(v) for k, v in outcome.snr_db.items()})
        if not_sent_reason:
            rec["not_sent_reason"] = not_sent_reason
    else:
        rec.update(status="nofix", reason=outcome.reason, reason_key=reason_key(outcome), radar=outcome.radar,
                   position_m=None, quat_wxyz=None, covariance_m2=None, snr_db=None)
    return rec


def percentile_ms(values_s, q: float) -> float | None:
    """The q-th percentile of latencies in s, as ms rounded to 0.001 ms; None when there are none."""
    if len(values_s) == 0:
        return None
    return round(float(np.percentile(np.asarray(values_s, dtype=float), q)) * 1e3, 3)


# --- offline --------------------------------------------------------------------------------------------------------
def localize_recording(reader, localizer, *, max_pair_dt_s: float | None = None) -> list[dict]:
    """Fix records for every pair of a flight recording, paired exactly as live (:class:`PairingCore` over the
    recorded frames in file order) and localized with the attitude window the live run used for that pair (its
    recorded seq range), or, for a pair the live run did not localize, the window :class:`AttitudeHistory` gives
    over all recorded samples. Records are in pairing order; unpaired frames give NoFix records too.

    Args:
        reader: a ``FlightRecordingReader``.
        localizer: a ``mifly.core.localizer.Localizer`` with the same calibration and settings as live.
    """
    dt = localizer.config.max_pair_dt_s if max_pair_dt_s is None else max_pair_dt_s
    pairing = PairingCore(dt)
    live = {}
    for rec in reader.fixes():
        fr = rec.get("frames") or {}
        if fr.get("H") and fr.get("V") and rec.get("imu"):
            live[(fr["H"]["index"], fr["V"]["index"])] = rec["imu"]
    samples = reader.imu_samples()
    seq_pos = {s["seq"]: i for i, s in enumerate(samples)}
    hist = AttitudeHistory(keep_s=math.inf)
    for s in samples:
        hist.add(s["t_s"], s["rpy_rad"], s["seq"])
    offset = localizer.calibration.imu_time_offset_s
    out = []
    for f in reader.recorded_frames():
        if f.radar not in RADAR_NAMES:
            continue
        for ev in pairing.push(f.radar, f, f.timestamp_s, f.arrival_s, f.session):
            if isinstance(ev, Unpaired):
                nf = NoFix(ev.t_s, ev.reason, ev.radar_missing)
                frames = {"H": None, "V": None}
                frames["V" if ev.radar_missing == "H" else "H"] = _frame_ref(ev.index, ev.item.frame_number,
                                                                             ev.item.timestamp_s, ev.item.arrival_s)
                out.append(fix_record(nf, frames=frames))
                continue
            h, v = ev.h, ev.v
            frames = {"H": _frame_ref(ev.index_h, h.frame_number, h.timestamp_s, h.arrival_s),
                      "V": _frame_ref(ev.index_v, v.frame_number, v.timestamp_s, v.arrival_s)}
            rng = live.get((ev.index_h, ev.index_v))
            win = None
            if rng is not None and rng["first"] in seq_pos and rng["last"] in seq_pos:
                chunk = samples[seq_pos[rng["first"]]:seq_pos[rng["last"]] + 1]
                win = AttitudeWindow(ImuLog(np.array([s["t_s"] for s in chunk], dtype=float),
                                            np.array([s["rpy_rad"] for s in chunk], dtype=float)),
                                     rng["first"], rng["last"])
            else:
                w = hist.window(0.5 * (ev.t_h_s + ev.t_v_s) + offset)
                if isinstance(w, NoFix):
                    out.append(fix_record(w, frames=frames))
                    continue
                win = w
            try:
                outcome = localizer.fix(h.frame, v.frame, win.imu)
            except ValueError as exc:
                outcome = NoFix(0.5 * (ev.t_h_s + ev.t_v_s), f"localizer refused the pair: {exc}", None)
            out.append(fix_record(outcome, frames=frames, imu=win))
    return out


# --- the device shell -----------------------------------------------------------------------------------------------
def call_with_timeout(calls, timeout_s: float, logger: logging.Logger, what: str) -> None:
    """Run each of ``calls`` in its own daemon thread and wait at most ``timeout_s`` for all of them: a driver
    still waiting for a pulled cable to come back must not hold up the end of a run."""
    threads = [threading.Thread(target=c, daemon=True, name=f"mifly-{what.replace(' ', '-')}") for c in calls]
    for t in threads:
        t.start()
    deadline = time.monotonic() + timeout_s
    for t in threads:
        t.join(max(0.0, deadline - time.monotonic()))
        if t.is_alive():
            logger.warning("could not %s within %.1f s (a board still being reconnected?); leaving it", what,
                           timeout_s)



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

    def to_json(self) -> dict:
        return {"seconds": round(self.seconds, 3), "pairs": self.pairs, "fixes": self.fixes, "sent": self.sent,
                "nofix": dict(sorted(self.nofix.items())), "resets": self.resets, "stale_sent": self.stale_sent,
                "latency_ms": {"p50": percentile_ms(self.latency_s, 50), "p99": percentile_ms(self.latency_s, 99)},
                "record": self.record}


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
        message: "odometry" or "vision-position-estimate".
    """

    def __init__(self, radars: dict, localizer, *, link=None, heading_deg: float = 0.0,
                 heading_source: str = "default", config: PipelineConfig | None = None, recorder=None,
                 frame_interval_s: dict | None = None, message: str = "odometry",
                 clock: Callable[[], float] = time.monotonic, logger: logging.Logger | None = None):
        if set(radars) != set(RADAR_NAMES):
            raise ValueError(f"radars must be a dict with keys {RADAR_NAMES}")
        if message not in ("odometry", "vision-position-estimate"):
            raise ValueError(f"message must be 'odometry' or 'vision-position-estimate', got {message!r}")
        self.radars, self.localizer, self.link = radars, localizer, link
        self.config = config or PipelineConfig(max_pair_dt_s=localizer.config.max_pair_dt_s)
        self.heading_deg, self.heading_source = float(heading_deg), heading_source
        self.recorder, self.message, self.clock = recorder, message, clock
        self.frame_interval_s = frame_interval_s or {}
        self.log = logger or log
        c = self.config
        self.pairing = PairingCore(c.max_pair_dt_s)
        self.attitude = AttitudeHistory(max_gap_s=c.attitude_max_gap_s, history_s=c.attitude_history_s)
        self.gate = SendGate(reacquire_gap_s=c.reacquire_gap_s, max_fix_age_s=c.max_fix_age_s)
        self.stale = StaleCheck(2 * c.max_fix_age_s)
        self.radar_status = {n: RadarStatus() for n in RADAR_NAMES}
        # the board's schedule is known only when the trigger interval is (else no lag check)
        self._lag = {n: DeliveryLag(self.frame_interval_s[n]) if self.frame_interval_s.get(n) else None
                     for n in RADAR_NAMES}
        self._frame_lag: dict[tuple, float] = {}
        self.nofix: collections.Counter = collections.Counter()
        self.fixes = self.sent = self.pairs = 0
        self.latency_s: list[float] = []
        self.localizer_s: list[float] = []
        self.reset_counters: list[int] = []
        self.events: list[dict] = []
        self.last_pose: dict | None = None
        self.link_up: bool | None = None
        self.attitude_samples = 0
        self.recording_error: OSError | None = None
        self._att_seq = 0
        self._att_lock = threading.Lock()
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._stop = threading.Event()
        self.log.info("anchor heading %.2f° (source: %s)", self.heading_deg, heading_source)

    # --- MAVLink side (called in the link's thread) ---
    def on_mavlink(self, event) -> None:
        """The link's ``on_message``: record every message; feed ATTITUDE_QUATERNION to the attitude history."""
        direction = getattr(event, "direction", "rx")
        t = float(getattr(event, "t_host_s"))
        fields = getattr(event, "fields", None)
        name = getattr(event, "msg_type", None)
        if self.recorder is not None:
            decoded = None if fields is None else {"mavpackettype": name, **fields}
            self._rec("write_mavlink", direction, t, bytes(getattr(event, "data", b"")), decoded)
        if direction == "rx" and name == "ATTITUDE_QUATERNION" and fields is not None:
            self._on_attitude(t, fields)

    def _fc_to_host(self, t_fc_s: float) -> float | None:
        ts = getattr(self.link, "timesync", None)
        if ts is None or not getattr(ts, "synced", False):
            return None
        return float(ts.fc_to_host_s(t_fc_s))

    def _on_attitude(self, arrival_s: float, fields: dict) -> None:
        from mifly.field.mavlink.fc_frames import attitude_from_fc

        q = [fields["q1"], fields["q2"], fields["q3"], fields["q4"]]
        t_fc = float(fields["time_boot_ms"]) / 1000.0
        t_host = self._fc_to_host(t_fc)
        if t_host is None:
            return
        try:
            R = attitude_from_fc(np.asarray(q, dtype=float), self.heading_deg)
        except ValueError:
            return  # not a unit quaternion: a broken message never becomes an attitude
        rpy = attitude_sample(R)
        with self._att_lock:
            if self.attitude.latest_s is not None and t_host <= self.attitude.latest_s:
                return
            seq = self._att_seq
            if self.recorder is not None:
                got = self._rec("write_attitude", {"t_s": t_host, "t_fc_s": t_fc, "arrival_s": arrival_s,
                                                               "q_frd_ned_wxyz": [float(v) for v in q],
                                                               "rpy_rad": [float(v) for v in rpy]})
                if got is not None:
                    seq = got
            self._att_seq = seq + 1
            self.attitude.add(t_host, rpy, seq)
            self.attitude_samples += 1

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

    def _record_outcome(self, rec: dict) -> None:
        if self.recorder is not None:
            self._rec("write_fix", rec)

    def _nofix(self, outcome: NoFix, **kw) -> None:
        self.nofix[reason_key(outcome)] += 1
        self._record_outcome(fix_record(outcome, **kw))

    def _handle_frame(self, name: str, sf) -> list:
        st = self.radar_status[name]
        frame = sf.frame
        arrival = float(sf.arrival_s)
        session = int(getattr(sf, "session", 0))
        if st.frames and session != st.session and self._lag[name] is not None:
            self._lag[name].reset()
            st.reconnects += 1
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
        return self.pairing.push(name, sf, float(frame.timestamp_s), arrival, session)

    def _check_silence(self, now: float) -> None:
        for name, st in self.radar_status.items():
            if st.silent or st.last_arrival_s is None:
                continue
            if now - st.last_arrival_s > self.config.radar_silence_s:
                st.silent = True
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
        return {"H": _frame_ref(pair.index_h, h.frame.frame_number, pair.t_h_s, h.arrival_s),
                "V": _frame_ref(pair.index_v, v.frame.frame_number, pair.t_v_s, v.arrival_s)}

    def _process_pair(self, pair: Pair) -> None:
        self.pairs += 1
        refs = self._refs(pair)
        t_imu = 0.5 * (pair.t_h_s + pair.t_v_s) + self.localizer.calibration.imu_time_offset_s
        self.attitude.wait_past(t_imu, pair.t_ready_s + self.config.attitude_wait_s, self.clock)
        win = self.attitude.window(t_imu)
        if isinstance(win, NoFix):
            if "gap" in win.reason or "none" in win.reason:
                self.gate.discontinuity("attitude gap")
            self._nofix(win, frames=refs)
            return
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
            outcome = self.localizer.fix(pair.h.frame, pair.v.frame, win.imu)
        except ValueError as exc:
            outcome = NoFix(0.5 * (pair.t_h_s + pair.t_v_s), f"localizer refused the pair: {exc}", None)
        t_done = self.clock()
        self.localizer_s.append(t_done - t0)
        if isinstance(outcome, NoFix):
            self._nofix(outcome, frames=refs, imu=win, t_done_s=t_done)
            return
        self.fixes += 1
        for n in RADAR_NAMES:
            self.radar_status[n].snr_db = outcome.snr_db.get(n)
        link_up = self._check_link()
        d = self.gate.decide(pair.seq, outcome.t_s, pair.t_ready_s, self.clock(), link_up)
        sent, t_sent = False, None
        if d.send:
            res = self._send(outcome, d.reset_counter)
            if res is not None and getattr(res, "sent", False):
                sent = True
                t_sent = float(res.t_write_s)
                self.gate.commit(d, pair.seq, outcome.t_s)
                self.stale.written(pair.seq, outcome.t_s, pair.t_ready_s, t_sent)
                self.sent += 1
                self.latency_s.append(t_sent - pair.t_ready_s)
                self.reset_counters.append(d.reset_counter)
                if d.reset:
                    self._event("reset", f"reset_counter {d.reset_counter}: {d.reason}")
            else:
                d = Decision(False, str(getattr(res, "reason", "send failed")), d.reset_counter)
        self.last_pose = {"t_s": outcome.t_s, "position_m": [float(v) for v in outcome.position_m],
                          "rpy_deg": [math.degrees(float(v)) for v in outcome.rpy_rad], "sent": sent}
        self._record_outcome(fix_record(outcome, frames=refs, imu=win, t_done_s=t_done, sent=sent, t_sent_s=t_sent,
                                        reset_counter=d.reset_counter if sent else None,
                                        not_sent_reason=None if sent else d.reason))

    def _send(self, fix: PoseFix, reset_counter: int):
        link = self.link
        if self.message == "odometry":
            return link.send_odometry(fix.t_s, fix.position_m, fix.R_df_a, fix.covariance_m2,
                                      reset_counter=reset_counter)
        return link.send_vision_position_estimate(fix.t_s, fix.position_m, fix.R_df_a, fix.covariance_m2,
                                                  reset_counter=reset_counter)

    def warm_up(self, radar_configs: dict) -> None:
        """One localization of noise frames before streaming, so that the first real pair does not pay for lazy
        imports and first-call set-up (seconds on a loaded machine, which would make every early pose stale)."""
        from radar_hal.frame import RadarFrame

        rng = np.random.default_rng(0)
        frames = []
        for n in RADAR_NAMES:
            cfg = radar_configs[n]
            codes = rng.integers(2000, 2100, (cfg.chirps_per_frame, 2, 2, cfg.samples_per_chirp), dtype=np.uint16)
            frames.append(RadarFrame(frame_number=0, timestamp_s=1.0, codes=codes))
        imu = ImuLog(np.array([0.9, 1.1]), np.zeros((2, 3)))
        try:
            self.localizer.fix(frames[0], frames[1], imu)
        except ValueError:
            pass

    # --- run ---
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
        return {"radars": radars, "pairs": self.pairs, "fixes": self.fixes, "sent": self.sent,
                "nofix": dict(self.nofix.most_common(5)), "last_pose": self.last_pose,
                "link": {"up": bool(getattr(state, "up", False)), "reason": str(getattr(state, "reason", ""))},
                "latency_ms": {"p50": percentile_ms(recent, 50), "p99": percentile_ms(recent, 99)},
                "resets": self.gate.resets, "reset_counter": self.gate.reset_counter,
                "heading_deg": self.heading_deg, "heading_source": self.heading_source}

    def run(self, seconds: float | None = None, *, stop: threading.Event | None = None,
            on_status: Callable[[dict], None] | None = None, status_period_s: float = 0.25) -> RunSummary:
        """Stream until ``seconds`` have passed (None = until ``stop``), then stop the radars; returns the summary.
        A radar whose stream fails for good (its driver gave up reconnecting) raises its error."""
        if self.link is None:
            raise ValueError("link must be set before run()")
        stop = stop or self._stop
        t0 = self.clock()
        started = []
        error = None
        try:
            for name, drv in self.radars.items():
                drv.start(lambda sf, name=name: self._on_frame(name, sf),
                          frame_interval_s=self.frame_interval_s.get(name))
                started.append(drv)
            last_status = -math.inf
            while True:
                now = self.clock()
                if (seconds is not None and now - t0 >= seconds) or stop.is_set() or self._stop.is_set():
                    break
                failed = next((d for d in started if d.stream_error is not None), None)
                if failed is not None:
                    error = failed.stream_error
                    break
                try:
                    first = self._q.get(timeout=0.05)
                except queue.Empty:
                    first = None
                items = [] if first is None else [first]
                while True:
                    try:
                        items.append(self._q.get_nowait())
                    except queue.Empty:
                        break
                pairs = []
                for name, sf in items:
                    for ev in self._handle_frame(name, sf):
                        if isinstance(ev, Pair):
                            pairs.append(ev)
                        else:
                            other = "V" if ev.radar_missing == "H" else "H"
                            refs = {"H": None, "V": None}
                            refs[other] = _frame_ref(ev.index, ev.item.frame.frame_number, ev.t_s, ev.item.arrival_s)
                            self._nofix(NoFix(ev.t_s, ev.reason, ev.radar_missing), frames=refs)
                for p in pairs[:-1]:  # fell behind: only the newest pair can still make a fresh pose
                    self.pairs += 1
                    self._nofix(NoFix(0.5 * (p.t_h_s + p.t_v_s), "skipped: a newer pair was waiting", None),
                                frames=self._refs(p))
                if pairs:
                    self._process_pair(pairs[-1])
                now = self.clock()
                self._check_silence(now)
                self._check_link()
                if on_status is not None and now - last_status >= status_period_s:
                    last_status = now
                    on_status(self.status())
        finally:
            call_with_timeout([d.stop for d in started], 3.0, self.log, "stop a radar stream")
        if error is not None:
            raise error
        return RunSummary(seconds=self.clock() - t0, pairs=self.pairs, fixes=self.fixes, sent=self.sent,
                          nofix=dict(self.nofix), resets=self.gate.resets, stale_sent=self.stale.stale_sent,
                          latency_s=list(self.latency_s), record=getattr(self.recorder, "path", None),
                          reset_counters=list(self.reset_counters), events=list(self.events),
                          localizer_s=list(self.localizer_s))
