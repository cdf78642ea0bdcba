"""Frame time base: the acquisition mid-point of each radar frame on the host's monotonic clock, from its arrival.

Pure and deterministic (no clock, no I/O, no randomness): the driver feeds every frame it delivers, and replaying a
recording feeds the same recorded inputs in the same order, so both compute bit-identical stamps. Definitions of
every time involved, and a worked timeline: hw_docs/frames.md §8.

Model. Frame k of an automatic-trigger run is acquired on the board's own timer, so its acquisition mid-point is
``m_k = m_0 + k·P`` with P the trigger interval as the board's crystal makes it (tens of ppm from nominal). The
host sees the frame finish arriving at

    arrival_k = m_k + acquisition_s / 2 + readout_s + transfer_s(frame_bytes) + d_k,     d_k ≥ 0

(``transfer_s`` = link latency + bytes / link rate; ``d_k`` = host scheduling, stalls, frames queued behind one
another). Each frame therefore gives an upper bound ``y_k = arrival_k − offset`` of its mid-point. The estimator
keeps the recent ``(k, y_k)`` (k = the board's frame counter, unwrapped) and fits the line that lies below all of
them and closest to them on average — a linear program whose solution is the edge of their lower convex hull
above the mean k (the clock-skew estimator of Moon, Skelly and Towsley, IEEE INFOCOM 1999). Frames delayed by the
host lie above the line and do not move it, so host jitter and stalls are removed; dropped frames are gaps in k;
the counter's 16-bit wrap is unwrapped; the fitted slope follows the board's crystal. A new trigger run (the board
resets its counter when the trigger starts; a reconnect powers it up again) is a new ``epoch``; without that
information a frame that arrives earlier than the fit allows (by more than ``reset_tolerance_s``) also starts
afresh.
"""
from __future__ import annotations

import bisect
import math
from collections import deque
from dataclasses import dataclass

__all__ = ["LinkModel", "FrameTiming", "FrameTimebase", "COUNTER_MODULUS", "FRAME_MESSAGE_OVERHEAD",
           "CHIRP_OVERHEAD_S"]

COUNTER_MODULUS = 1 << 16  # the board keeps its frame counter as a uint16
FRAME_MESSAGE_OVERHEAD = 6  # payload-message header (4) and tail (2) around a frame payload, bytes
CHIRP_OVERHEAD_S = 200e-6  # PLL ramp-down + steady state after each ramp (the board does not report it), s


def _finite(value, name: str, lo: float = 0.0) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value < lo:
        raise ValueError(f"{name} must be a finite number >= {lo}, got {value!r}")
    return float(value)


@dataclass(frozen=True)
class LinkModel:
    """The board's fixed delays between the end of a frame's last chirp and the host having the whole message.

    Attributes:
        readout_s: end of the last chirp → the frame message starts to go out (firmware packing/processing), s.
        latency_s: fixed part of the transfer (USB scheduling, host driver), s.
        bytes_per_s: link throughput for the frame message, bytes/s; None = instantaneous (a pseudo-terminal).
    Defaults model a link without transfer time; hw_docs/position2go.md §Timing says what is known of the real
    board's USB (full speed) and what is not.
    """

    readout_s: float = 0.0
    latency_s: float = 0.0
    bytes_per_s: float | None = None

    def __post_init__(self):
        _finite(self.readout_s, "readout_s")
        _finite(self.latency_s, "latency_s")
        if self.bytes_per_s is not None:
            if _finite(self.bytes_per_s, "bytes_per_s") <= 0:
                raise ValueError(f"bytes_per_s must be positive or None, got {self.bytes_per_s!r}")

    def transfer_s(self, message_bytes: int) -> float:
        """Shortest time from the message's first byte leaving the board to its last byte at the host, s."""
        rate = self.bytes_per_s
        return self.latency_s + (0.0 if rate is None else message_bytes / rate)

    def delay_s(self, message_bytes: int) -> float:
        """End of the last chirp → message complete at the host, at best (readout + transfer), s."""
        return self.readout_s + self.transfer_s(message_bytes)


@dataclass(frozen=True)
class FrameTiming:
    """What a frame's stamp depends on besides its frame number, arrival time and size (recorded with the frame).

    Attributes:
        epoch: trigger run the frame belongs to (changes whenever the automatic trigger is started, which resets
            the board's counter); None = no automatic trigger (manual get-frame: not paced, no fit).
        frame_interval_s: nominal trigger interval of the run, s (None = unknown: the fit finds it).
        acquisition_s: chirps × chirp period, first chirp start → last chirp end, s.
        link: the board's readout and transfer delays.
    """

    epoch: int | None = 0
    frame_interval_s: float | None = None
    acquisition_s: float = 0.0
    link: LinkModel = LinkModel()

    def __post_init__(self):
        if self.epoch is not None and (isinstance(self.epoch, bool) or not isinstance(self.epoch, int)):
            raise ValueError(f"epoch must be an integer or None, got {self.epoch!r}")
        if self.frame_interval_s is not None and _finite(self.frame_interval_s, "frame_interval_s") <= 0:
            raise ValueError(f"frame_interval_s must be positive or None, got {self.frame_interval_s!r}")
        _finite(self.acquisition_s, "acquisition_s")
        if not isinstance(self.link, LinkModel):
            raise ValueError("link must be a LinkModel")

    def offset_s(self, message_bytes: int) -> float:
        """Acquisition mid-point → message complete at the host, at best, s."""
        return self.acquisition_s / 2.0 + self.link.delay_s(message_bytes)

    def to_dict(self) -> dict:
        return {"epoch": self.epoch, "frame_interval_s": self.frame_interval_s, "acquisition_s": self.acquisition_s,
                "readout_s": self.link.readout_s, "link_latency_s": self.link.latency_s,
                "link_bytes_per_s": self.link.bytes_per_s}

    @classmethod
    def from_dict(cls, d: dict) -> "FrameTiming":
        """Inverse of ``to_dict``; ValueError naming the field for a malformed one."""
        if not isinstance(d, dict):
            raise ValueError(f"timing must be a dict, got {type(d).__name__}")
        try:
            link = LinkModel(readout_s=d.get("readout_s", 0.0), latency_s=d.get("link_latency_s", 0.0),
                             bytes_per_s=d.get("link_bytes_per_s"))
            return cls(epoch=d.get("epoch", 0), frame_interval_s=d.get("frame_interval_s"),
                       acquisition_s=d.get("acquisition_s", 0.0), link=link)
        except TypeError as exc:
            raise ValueError(f"timing: {exc}") from None


def _cross(o, a, b) -> float:
    return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])


def _lower_hull(points) -> list:
    hull: list = []
    for p in points:
        while len(hull) >= 2 and _cross(hull[-2], hull[-1], p) <= 0.0:
            hull.pop()
        hull.append(p)
    return hull


class FrameTimebase:
    """Running estimate of one radar's acquisition mid-points (one instance per radar stream).

    ``stamp(frame_number, arrival_s, message_bytes, timing)`` → the frame's estimated acquisition mid-point, host
    monotonic s. Causal: a frame's stamp depends only on the frames fed before it and itself.

    Args:
        window_s: how far back the fit looks, s of frames (the board's crystal and the host clock's rate are taken
            as constant over it).
        max_points: cap on the frames kept, whatever the interval.
        slope_tolerance: largest relative difference accepted between the fitted and the nominal frame interval
            (3e-4 = 300 ppm: several times a crystal's error plus the host clock's slewing); the fit is clamped to it.
        min_span_s: until the kept frames span this long, the nominal interval is the slope (a slope from a short
            span of jittery arrivals is worse than the nominal one); without a nominal interval the fit is used.
        reset_tolerance_s: a frame arriving this much earlier than the fit allows is taken as a discontinuity (a
            trigger restart nobody reported, a corrupted frame number) and the fit starts again from it, s.
        modulus: the board counter's modulus (2^16).
    """

    def __init__(self, *, window_s: float = 10.0, max_points: int = 1024, slope_tolerance: float = 3e-4,
                 min_span_s: float = 1.0, reset_tolerance_s: float = 3e-3, modulus: int = COUNTER_MODULUS):
        if _finite(window_s, "window_s") <= 0:
            raise ValueError(f"window_s must be positive, got {window_s!r}")
        if isinstance(max_points, bool) or not isinstance(max_points, int) or max_points < 2:
            raise ValueError(f"max_points must be an integer >= 2, got {max_points!r}")
        if isinstance(modulus, bool) or not isinstance(modulus, int) or modulus < 2:
            raise ValueError(f"modulus must be an integer >= 2, got {modulus!r}")
        self.window_s = float(window_s)
        self.max_points = max_points
        self.slope_tolerance = _finite(slope_tolerance, "slope_tolerance")
        self.min_span_s = _finite(min_span_s, "min_span_s")
        self.reset_tolerance_s = _finite(reset_tolerance_s, "reset_tolerance_s")
        self.modulus = modulus
        self.resets = 0  # discontinuities detected from the data (not counting epoch changes)
        self.reset()

    def reset(self) -> None:
        """Forget the run (the next frame starts a new fit)."""
        self._run: tuple | None = None  # (epoch, frame_interval_s) of the current run
        self._pts: deque = deque()  # (k, y) within the window, k increasing
        self._hull: list = []  # lower convex hull of _pts
        self._sum_k = 0.0
        self._last: tuple | None = None  # (frame_number, k, y)
        self._line: tuple | None = None  # (a, b): mid-point estimate a + b·k
        self._nominal: float | None = None

    @property
    def period_s(self) -> float | None:
        """Fitted frame interval on the host clock, s (None before two frames of a run)."""
        return None if self._line is None else self._line[1]

    @property
    def frame_index(self) -> int | None:
        """Unwrapped frame counter of the last frame fed (0 = the run's first frame), or None."""
        return None if self._last is None else self._last[1]

    def stamp(self, frame_number: int, arrival_s: float, message_bytes: int, timing: FrameTiming) -> float:
        """Estimated acquisition mid-point of this frame, host monotonic s (never after ``arrival_s``).

        Args:
            frame_number: the frame header's counter (any integer; taken modulo ``modulus``).
            arrival_s: host monotonic time the frame message finished arriving, s.
            message_bytes: the frame message's length on the wire (payload + 6), bytes.
            timing: the run, chirps and link (``FrameTiming``).
        """
        if isinstance(frame_number, bool) or not isinstance(frame_number, int):
            raise ValueError(f"frame_number must be an integer, got {frame_number!r}")
        if isinstance(arrival_s, bool) or not isinstance(arrival_s, (int, float)) or not math.isfinite(arrival_s):
            raise ValueError(f"arrival_s must be a finite number, got {arrival_s!r}")
        if isinstance(message_bytes, bool) or not isinstance(message_bytes, int) or message_bytes < 0:
            raise ValueError(f"message_bytes must be a non-negative integer, got {message_bytes!r}")
        if not isinstance(timing, FrameTiming):
            raise ValueError("timing must be a FrameTiming")
        y = float(arrival_s) - timing.offset_s(message_bytes)
        if timing.epoch is None:  # manual acquisition: started by the request, nothing to fit
            self.reset()
            return y
        fn = frame_number % self.modulus
        run = (timing.epoch, timing.frame_interval_s)
        if self._run != run or self._last is None:
            self.reset()
            self._run, self._nominal = run, timing.frame_interval_s
            return self._add(fn, 0, y)
        last_fn, last_k, last_y = self._last
        delta = (fn - last_fn) % self.modulus
        if delta == 0:  # the same frame again: same stamp, nothing learnt
            return self._at(last_k)
        period = self._line[1] if self._line is not None else self._nominal
        if period is not None and period > 0:
            expected = (y - last_y) / period  # arrivals are never early: a long silence may hide whole wraps
            delta += self.modulus * max(0, round((expected - delta) / self.modulus))
        k = last_k + delta
        if self._line is not None or self._nominal is not None:
            if y - self._at(k) < -self.reset_tolerance_s:
                self.resets += 1
                self.reset()
                self._run, self._nominal = run, timing.frame_interval_s
                return self._add(fn, 0, y)
        return self._add(fn, k, y)

    # --- the fit ------------------------------------------------------------------------------------------------
    def _window_frames(self) -> int:
        period = self._nominal if self._nominal is not None else (self._line[1] if self._line else None)
        if period is None or period <= 0:
            return self.max_points
        return max(16, min(self.max_points, int(math.ceil(self.window_s / period))))

    def _at(self, k: int) -> float:
        if self._line is None:  # one frame and no nominal interval: its own upper bound
            return self._pts[-1][1]
        a, b = self._line
        return a + b * k

    def _add(self, fn: int, k: int, y: float) -> float:
        p = (k, y)
        self._pts.append(p)
        self._sum_k += k
        hull = self._hull
        while len(hull) >= 2 and _cross(hull[-2], hull[-1], p) <= 0.0:
            hull.pop()
        hull.append(p)
        window = self._window_frames()
        if self._pts[-1][0] - self._pts[0][0] > window + window // 4:  # trim in batches: one rebuild per W/4
            while self._pts[-1][0] - self._pts[0][0] > window:
                self._sum_k -= self._pts.popleft()[0]
            self._hull = hull = _lower_hull(self._pts)
        self._last = (fn, k, y)
        self._fit()
        return min(self._at(k), y)

    def _fit(self) -> None:
        """The line below every kept point maximizing its height at the points' mean k (the LP optimum)."""
        hull, nominal = self._hull, self._nominal
        if len(hull) == 1:
            self._line = None if nominal is None else (hull[0][1] - nominal * hull[0][0], nominal)
            return
        if nominal is not None and (self._pts[-1][0] - self._pts[0][0]) * nominal < self.min_span_s:
            self._line = (min(y - nominal * k for k, y in hull), nominal)
            return
        k_mean = self._sum_k / len(self._pts)
        ks = [p[0] for p in hull]
        i = min(max(bisect.bisect_right(ks, k_mean), 1), len(hull) - 1)
        (k0, y0), (k1, y1) = hull[i - 1], hull[i]
        b = (y1 - y0) / (k1 - k0)
        if nominal is not None:
            lo, hi = nominal * (1.0 - self.slope_tolerance), nominal * (1.0 + self.slope_tolerance)
            if not lo <= b <= hi:
                b = min(max(b, lo), hi)
                self._line = (min(y - b * k for k, y in hull), b)
                return
        self._line = (y0 - b * k0, b)
