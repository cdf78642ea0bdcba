"""The flight controller's clock against the host's, from MAVLink TIMESYNC exchanges. Pure (no I/O, no clock).

One exchange: the host sends ``TIMESYNC(tc1=0, ts1=host ns)`` at ``t_host_sent_s``; the FC answers with its own
time ``tc1`` (ns since its boot, the clock of ``time_boot_ms`` / ``time_usec``) and ``ts1`` mirrored; the answer
arrives at ``t_host_received_s``. With symmetric transport the FC read its clock at the midpoint, so one sample is

    offset = t_fc − (t_host_sent + t_host_received) / 2,        rtt = t_host_received − t_host_sent

The model is ``t_fc = t_host + offset0 + drift · (t_host − t_ref)`` (crystals differ by tens of ppm). Samples are
kept over a sliding window; the fit uses the lower half of the window's round-trip times (queueing only adds
delay and asymmetry), a least-squares line once the window spans ``drift_min_span_s``, and drops residuals
beyond 3.5 robust standard deviations. ``jitter_s`` is the robust spread of the kept residuals. A run of samples
far from the model (the FC rebooted, its clock jumped) restarts the estimate.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from mifly.core.validate import check_range

__all__ = ["TimeSync", "NotSynced", "TimeSyncSample"]


class NotSynced(RuntimeError):
    """The clock mapping is not known yet (too few TIMESYNC answers)."""


@dataclass(frozen=True)
class TimeSyncSample:
    """One exchange: host midpoint ``t_host_s``, ``offset_s`` = FC − host, round trip ``rtt_s``."""

    t_host_s: float
    offset_s: float
    rtt_s: float


class TimeSync:
    """Robust, drift-aware FC ↔ host clock mapping.

    Args:
        window_s: samples older than this (host time, behind the newest) are forgotten, s.
        max_samples: at most this many samples are kept.
        max_rtt_s: exchanges with a longer round trip are refused, s.
        min_samples: accepted samples needed before :attr:`synced`.
        drift_min_span_s: the drift is fitted only once the kept samples span this long (else 0), s.
        jump_threshold_s: a sample this far from the model counts toward a restart, s.
        jump_count: consecutive far samples that restart the estimate.
    """

    def __init__(self, *, window_s: float = 30.0, max_samples: int = 300, max_rtt_s: float = 0.05,
                 min_samples: int = 3, drift_min_span_s: float = 2.0, jump_threshold_s: float = 0.5,
                 jump_count: int = 5):
        self.window_s = float(check_range(window_s, "window_s", 0.0, None, lo_open=True))
        if not isinstance(max_samples, int) or max_samples < 3:
            raise ValueError(f"max_samples must be an integer >= 3, got {max_samples!r}")
        self.max_rtt_s = float(check_range(max_rtt_s, "max_rtt_s", 0.0, None, lo_open=True))
        if not isinstance(min_samples, int) or not 1 <= min_samples <= max_samples:
            raise ValueError(f"min_samples must be an integer in [1, max_samples], got {min_samples!r}")
        self.drift_min_span_s = float(check_range(drift_min_span_s, "drift_min_span_s", 0.0))
        self.jump_threshold_s = float(check_range(jump_threshold_s, "jump_threshold_s", 0.0, None, lo_open=True))
        if not isinstance(jump_count, int) or jump_count < 1:
            raise ValueError(f"jump_count must be a positive integer, got {jump_count!r}")
        self.jump_count = jump_count
        self._samples: deque[TimeSyncSample] = deque(maxlen=max_samples)
        self._far: list[TimeSyncSample] = []
        self.min_samples = min_samples
        self.restarts = 0
        self.refused = 0
        self._fit = None  # (t_ref, offset0, drift, jitter, n_used)

    # ------------------------------------------------------------------ input
    def add_exchange(self, t_host_sent_s: float, t_fc_s: float, t_host_received_s: float) -> bool:
        """Add one TIMESYNC exchange (all in seconds). Returns False if it was refused (round trip out of range,
        or far from the current model while a restart is not yet confirmed)."""
        ts = float(check_range(t_host_sent_s, "t_host_sent_s"))
        tr = float(check_range(t_host_received_s, "t_host_received_s"))
        tf = float(check_range(t_fc_s, "t_fc_s"))
        rtt = tr - ts
        if rtt < 0 or rtt > self.max_rtt_s:
            self.refused += 1
            return False
        sample = TimeSyncSample(t_host_s=0.5 * (ts + tr), offset_s=tf - 0.5 * (ts + tr), rtt_s=rtt)
        if self._fit is not None:
            predicted = self._offset_at(sample.t_host_s)
            if abs(sample.offset_s - predicted) > max(self.jump_threshold_s, rtt):
                self._far.append(sample)
                if len(self._far) >= self.jump_count:
                    far = self._far
                    self.reset()
                    self.restarts += 1
                    self._samples.extend(far)
                    self._refit()
                else:
                    self.refused += 1
                return len(self._far) == 0
            self._far.clear()
        self._samples.append(sample)
        newest = sample.t_host_s
        while self._samples and self._samples[0].t_host_s < newest - self.window_s:
            self._samples.popleft()
        self._refit()
        return True

    def reset(self) -> None:
        """Forget every sample (e.g. the link to a different flight controller)."""
        self._samples.clear()
        self._far = []
        self._fit = None

    # ------------------------------------------------------------------ model
    def _refit(self) -> None:
        if len(self._samples) < self.min_samples:
            self._fit = None
            return
        t = np.array([s.t_host_s for s in self._samples])
        off = np.array([s.offset_s for s in self._samples])
        rtt = np.array([s.rtt_s for s in self._samples])
        keep = rtt <= np.median(rtt) if len(rtt) >= 4 else np.ones(len(rtt), bool)
        t_ref = float(t[-1])
        fit_drift = (t[keep].max() - t[keep].min()) >= self.drift_min_span_s and keep.sum() >= 5
        for _ in range(3):
            tk, ok_ = t[keep] - t_ref, off[keep]
            if fit_drift:
                drift, o0 = np.polyfit(tk, ok_, 1)
            else:
                drift, o0 = 0.0, float(np.median(ok_))
            resid = off - (o0 + drift * (t - t_ref))
            sigma = 1.4826 * float(np.median(np.abs(resid[keep]))) + 1e-7
            new_keep = keep & (np.abs(resid) <= 3.5 * sigma)
            if new_keep.sum() < max(2, self.min_samples) or np.array_equal(new_keep, keep):
                break
            keep = new_keep
        jitter = 1.4826 * float(np.median(np.abs(resid[keep])))
        self._fit = (t_ref, float(o0), float(drift), jitter, int(keep.sum()), float(np.min(rtt)))

    def _offset_at(self, t_host_s: float) -> float:
        t_ref, o0, drift = self._fit[:3]
        return o0 + drift * (t_host_s - t_ref)

    def _need(self):
        if self._fit is None:
            raise NotSynced(f"no clock mapping yet ({len(self._samples)} of {self.min_samples} TIMESYNC answers)")
        return self._fit

    # ------------------------------------------------------------------ queries
    @property
    def synced(self) -> bool:
        return self._fit is not None

    @property
    def num_samples(self) -> int:
        return len(self._samples)

    @property
    def offset_s(self) -> float:
        """FC − host at the newest sample, s (NaN when not synced)."""
        return self._fit[1] if self._fit else math.nan

    @property
    def drift_ppm(self) -> float:
        """FC clock rate − host clock rate, ppm (0 until the window spans ``drift_min_span_s``; NaN unsynced)."""
        return self._fit[2] * 1e6 if self._fit else math.nan

    @property
    def jitter_s(self) -> float:
        """Robust standard deviation of the kept samples about the model, s (NaN when not synced)."""
        return self._fit[3] if self._fit else math.nan

    @property
    def min_rtt_s(self) -> float:
        return self._fit[5] if self._fit else math.nan

    def host_to_fc_s(self, t_host_s: float) -> float:
        """Host monotonic time → FC time (s since FC boot). Raises NotSynced."""
        self._need()
        t = float(t_host_s)
        return t + self._offset_at(t)

    def fc_to_host_s(self, t_fc_s: float) -> float:
        """FC time (s since FC boot) → host monotonic time. Raises NotSynced."""
        t_ref, o0, drift = self._need()[:3]
        return (float(t_fc_s) - o0 + drift * t_ref) / (1.0 + drift)

    def host_to_fc_usec(self, t_host_s: float) -> int:
        """Host time → FC time in integer µs (ODOMETRY ``time_usec``). Raises NotSynced, or ValueError if < 0."""
        us = round(self.host_to_fc_s(t_host_s) * 1e6)
        if us < 0:
            raise ValueError(f"t_host_s={t_host_s} maps before the flight controller booted")
        return int(us)

    def fc_usec_to_host_s(self, t_fc_usec: int) -> float:
        return self.fc_to_host_s(float(t_fc_usec) * 1e-6)

    def summary(self) -> dict:
        """JSON-ready state: ``synced``, ``offset_s``, ``jitter_s``, ``drift_ppm``, ``min_rtt_s``, ``samples``,
        ``used``, ``refused``, ``restarts``."""
        f = self._fit
        return {"synced": f is not None, "offset_s": self.offset_s, "jitter_s": self.jitter_s,
                "drift_ppm": self.drift_ppm, "min_rtt_s": self.min_rtt_s, "samples": len(self._samples),
                "used": f[4] if f else 0, "refused": self.refused, "restarts": self.restarts}
