"""The flight controller's attitude for the localizer (functional core of ``mifly run``; clocks injected).

:class:`AttitudeHistory` holds the attitude referred to the anchor frame on the host clock (host monotonic s) as a
rolling, thread-safe buffer of ``(t_s, roll/pitch/yaw rad (3,), seq)``; :meth:`AttitudeHistory.window` gives the
:class:`AttitudeWindow` (an ``ImuLog`` and its seq range) for one fix, or the NoFix saying why there is none (a
gap, nothing yet, nothing at all). :func:`attitude_sample` turns ``R_df^a`` into the stored (3,) sample.

The live loop never waits for the flight controller: a fix instant later than the newest sample is reached by
propagating that sample with the body rates the autopilot sent with it (:func:`propagate_attitude`), up to a
stated horizon; the attitude error this adds enters the pose covariance (:func:`propagation_sigma_rad`,
:func:`inflate_position_covariance`). hw_docs/field.md §"Attitude" has the model and the rates it needs.
"""
from __future__ import annotations

import math
import threading
from dataclasses import dataclass

import numpy as np

from mifly.core.fix import NoFix
from mifly.core.frames import euler_to_matrix, matrix_to_euler
from mifly.core.imu import ImuLog

__all__ = ["attitude_sample", "AttitudeWindow", "AttitudeHistory", "propagate_attitude", "propagation_sigma_rad",
           "inflate_position_covariance", "PROPAGATION_STEP_S"]

#: Spacing of the propagated samples, s: the localizer interpolates between samples, so a constant-rate turn is
#: followed to well below a microradian at the rates a drone flies.
PROPAGATION_STEP_S = 0.005


def propagate_attitude(t_s: np.ndarray, rpy_rad: np.ndarray, rate_rad_s, until_s: float,
                       step_s: float = PROPAGATION_STEP_S) -> tuple[np.ndarray, np.ndarray]:
    """Extend attitude samples past the newest one at the body rate measured with it.

    ``R(t_N + τ) = R_N · exp([ω]× τ)``: ``ω`` is the body angular rate (rad/s, body frame df, hw_docs/frames.md §2)
    held constant over the propagation. Samples are appended at equal steps of at most ``step_s`` from ``t_N`` to
    exactly ``until_s``.

    Args:
        t_s: (N,) strictly increasing sample times, s. rpy_rad: (N, 3) roll, pitch, yaw of ``R_df^a``, rad.
        rate_rad_s: (3,) body rate at the newest sample, rad/s. until_s: the last time to reach (> ``t_s[-1]``).
    Returns: (t (N+K,), rpy (N+K, 3)).
    """
    t_s = np.asarray(t_s, dtype=float)
    rpy_rad = np.asarray(rpy_rad, dtype=float).reshape(-1, 3)
    w = np.asarray(rate_rad_s, dtype=float).reshape(3)
    t_last = float(t_s[-1])
    span = float(until_s) - t_last
    if not (span > 0.0) or not np.all(np.isfinite(w)):
        raise ValueError(f"until_s must be after the newest sample and rate_rad_s finite, got span {span!r}, {w!r}")
    n = max(1, int(math.ceil(span / step_s - 1e-9)))
    tau = span * np.arange(1, n + 1, dtype=float) / n
    R_last = euler_to_matrix(*rpy_rad[-1])
    theta = w[None, :] * tau[:, None]  # (K, 3) rotation vectors, body frame
    ang = np.linalg.norm(theta, axis=1)
    small = ang < 1e-12
    k = theta / np.where(small, 1.0, ang)[:, None]
    K = np.zeros((n, 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = k[:, 2], -k[:, 1], k[:, 0]
    s_, c_ = np.sin(ang)[:, None, None], (1.0 - np.cos(ang))[:, None, None]
    dR = np.eye(3)[None] + s_ * K + c_ * (K @ K)  # Rodrigues
    R = R_last[None] @ dR
    r, p, y = matrix_to_euler(R)
    ext = np.stack([np.asarray(r, float), np.asarray(p, float), np.asarray(y, float)], axis=-1).reshape(n, 3)
    return np.concatenate([t_s, t_last + tau]), np.concatenate([rpy_rad, ext])


def propagation_sigma_rad(propagated_s: float, rate_sigma_rad_s: float, accel_rad_s2: float) -> float:
    """1-σ attitude error (rad, per axis) after propagating ``propagated_s`` seconds at a constant rate: the rate's
    own error ``σ_ω τ`` plus an unmodelled angular acceleration ``½ α τ²``."""
    tau = max(0.0, float(propagated_s))
    return float(rate_sigma_rad_s) * tau + 0.5 * float(accel_rad_s2) * tau * tau


def inflate_position_covariance(cov_m2: np.ndarray, position_m: np.ndarray, sigma_rad: float) -> np.ndarray:
    """``cov + σ² (|p|² I − p pᵀ)``: a small attitude error ``δθ`` (isotropic, σ per axis) moves the pose by
    ``δθ × p`` (the anchor direction is measured in the body frame). ``cov_m2`` (3, 3), ``position_m`` (3,)."""
    p = np.asarray(position_m, dtype=float).reshape(3)
    add = float(sigma_rad) ** 2 * (float(p @ p) * np.eye(3) - np.outer(p, p))
    return np.asarray(cov_m2, dtype=float).reshape(3, 3) + add


def attitude_sample(R_df_a: np.ndarray) -> np.ndarray:
    """Roll, pitch, yaw (3,) of ``R_df^a`` as the ImuLog holds them (hw_docs/frames.md §4): the scalar form of
    :func:`mifly.core.frames.matrix_to_euler` (one matrix per attitude message), equal to it to rounding."""
    R = np.asarray(R_df_a, dtype=float)
    if R.shape != (3, 3) or not np.isfinite(R).all():
        r, p, y = matrix_to_euler(R)  # its errors, naming the parameter
        return np.array([float(r), float(p), float(y)])
    (m00, _m01, _m02), (m10, m11, _m12), (m20, m21, m22) = R.tolist()
    pitch = math.asin(min(max(m21, -1.0), 1.0))
    if math.cos(pitch) < 1e-9:
        return np.array([0.0, pitch, math.atan2(m10, m00)])
    return np.array([math.atan2(-m20, m22), pitch, math.atan2(-_m01, m11)])


@dataclass(frozen=True, eq=False)
class AttitudeWindow:
    """The attitude given to the localizer for one fix: ``imu`` and the seq range ``first``…``last`` it holds;
    ``propagated_s`` > 0 when the fix instant lay that far past the newest sample ``last`` and ``imu`` was
    propagated from it to ``until_s`` (:func:`propagate_attitude`)."""

    imu: ImuLog
    first: int
    last: int
    propagated_s: float = 0.0
    until_s: float | None = None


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
        horizon_s: a fix instant up to this far past the newest sample is reached by propagating it with its body
            rate (0: never; then such a fix instant is a NoFix, "none yet").
        margin_s: a propagated window reaches this far past the fix instant (the localizer's rate window).
    """

    def __init__(self, *, keep_s: float = 2.0, max_gap_s: float = 0.1, history_s: float = 0.15,
                 future_s: float | None = None, horizon_s: float = 0.0, margin_s: float = 0.02):
        self.keep_s, self.max_gap_s, self.history_s = float(keep_s), float(max_gap_s), float(history_s)
        self.future_s = self.history_s if future_s is None else float(future_s)
        self.horizon_s, self.margin_s = float(horizon_s), float(margin_s)
        # The samples live in growable arrays, the held ones at [_lo, _hi): a window is then a slice (no copy of
        # the history per fix), and forgetting old samples only moves _lo.
        self._lo = self._hi = 0
        self._tb = np.empty(256)
        self._rpyb = np.empty((256, 3))
        self._seqb = np.empty(256, dtype=np.int64)
        self._rateb = np.full((256, 3), np.nan)  # NaN: no body rate came with the sample
        self._cond = threading.Condition()
        self.refused = 0

    def _make_room(self) -> None:
        """Room for one more sample at ``_hi`` (``self._cond`` held): the held samples move to the front, into
        arrays twice as large when they fill more than half."""
        n = self._hi - self._lo
        cap = self._tb.shape[0]
        if 2 * n > cap:
            cap *= 2
        for name in ("_tb", "_rpyb", "_seqb", "_rateb"):
            old = getattr(self, name)
            new = np.empty((cap,) + old.shape[1:], dtype=old.dtype)
            new[:n] = old[self._lo:self._hi]
            setattr(self, name, new)
        self._lo, self._hi = 0, n

    def add(self, t_s: float, rpy_rad, seq: int, rate_rad_s=None) -> bool:
        """Add one sample (``rate_rad_s``: (3,) body rate, rad/s, body frame df, or None when not known)."""
        t_s = float(t_s)
        rpy = np.asarray(rpy_rad, dtype=float).reshape(3)
        rate = None if rate_rad_s is None else np.asarray(rate_rad_s, dtype=float).reshape(3)
        with self._cond:
            if not math.isfinite(t_s) or (self._hi > self._lo and t_s <= self._tb[self._hi - 1]):
                self.refused += 1
                return False
            if self._hi == self._tb.shape[0]:
                self._make_room()
            i = self._hi
            self._tb[i] = t_s
            self._rpyb[i] = rpy
            self._seqb[i] = int(seq)
            self._rateb[i] = np.nan if rate is None else rate
            self._hi = i + 1
            lo = self._lo
            while self._tb[lo] < t_s - self.keep_s:
                lo += 1
            self._lo = lo
            self._cond.notify_all()
        return True

    def clear(self) -> None:
        with self._cond:
            self._lo = self._hi = 0

    @property
    def latest_s(self) -> float | None:
        with self._cond:
            return float(self._tb[self._hi - 1]) if self._hi > self._lo else None

    def __len__(self) -> int:
        with self._cond:
            return self._hi - self._lo

    def window(self, t_query_s: float) -> AttitudeWindow | NoFix:
        """The samples of the gap-free run bracketing ``t_query_s`` from ``t_query_s − history_s`` to
        ``t_query_s + future_s`` (with the samples just outside, so both ends are bracketed), or a NoFix saying why
        not (no attitude, not yet, a gap, too old)."""
        with self._cond:
            base = self._lo
            t = self._tb[base:self._hi]
            if t.size == 0:
                return NoFix(t_query_s, "attitude: no attitude from the flight controller", None)
            j = int(np.searchsorted(t, t_query_s, side="left"))  # first sample ≥ t_query
            if j >= t.size:
                return self._propagated(t, t_query_s)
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
            rpy = self._rpyb[base + start:base + end + 1].copy()
            seq0, seq1 = int(self._seqb[base + start]), int(self._seqb[base + end])
        t_win = t[start:end + 1].copy()
        # the held times are finite and strictly increasing (add refuses others) and the window has two or more:
        # only the attitudes are left to check (a non-finite one gets ImuLog's own error, as before)
        imu = ImuLog._trusted(t_win, rpy) if np.isfinite(rpy).all() else ImuLog(t_win, rpy)
        return AttitudeWindow(imu, seq0, seq1)

    def _propagated(self, t: np.ndarray, t_query_s: float) -> AttitudeWindow | NoFix:
        """The window for a fix instant past the newest sample (``self._cond`` held): the gap-free run ending at
        the newest sample, propagated with its body rate to ``t_query_s + margin_s``."""
        ahead = t_query_s - float(t[-1])
        rate = self._rateb[self._hi - 1].copy()
        if self.horizon_s <= 0.0:
            return NoFix(t_query_s, f"attitude: none yet after the fix time (newest {ahead:.3f} s before it)", None)
        if ahead > self.horizon_s:
            return NoFix(t_query_s, f"attitude: newest sample {ahead:.3f} s before the fix time, beyond the "
                                    f"{self.horizon_s:.3f} s propagation horizon", None)
        if not np.isfinite(rate).all():
            return NoFix(t_query_s, f"attitude: newest sample {ahead:.3f} s before the fix time and no body rate "
                                    "to propagate it", None)
        end = t.size - 1
        start = end
        while start > 0 and t[start] > t_query_s - self.history_s and t[start] - t[start - 1] <= self.max_gap_s:
            start -= 1
        base = self._lo
        rpy = self._rpyb[base + start:base + end + 1]
        until = t_query_s + self.margin_s
        tt, rr = propagate_attitude(t[start:end + 1], rpy, rate, until)
        return AttitudeWindow(ImuLog(tt, rr), int(self._seqb[base + start]), int(self._seqb[base + end]),
                              propagated_s=ahead, until_s=until)
