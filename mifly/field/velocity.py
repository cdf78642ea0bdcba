"""The drone velocity sent in ODOMETRY, from the recent fixes of one continuous run of poses (functional core; pure).

Single-shot fixes are independent measurements of the position; their finite difference at 11 ms is useless
(1–2 cm per fix gives 1.5–3 m/s per difference), but a straight line fitted to the fixes of the last
``window_s`` gives the velocity with an error that a consumer can weigh:

* the fit: ``p_i = p̄ + v·(t_i − t̄)`` by ordinary least squares over the fixes ``i`` in ``[t_n − window_s, t_n]``
  (``t_n`` the newest), ``v = Σ c_i p_i`` with ``c_i = (t_i − t̄) / Σ (t_j − t̄)²``; since the fixes' errors are
  independent with covariances ``Σ_i``, ``Cov v = Σ c_i² Σ_i`` exactly;
* the model error: the line's slope is the velocity at the window's mean instant ``t̄``, not at ``t_n``; an
  acceleration ``a`` the line does not model makes that ``a·(t_n − t̄)`` wrong, so ``(accel_m_s2·(t_n − t̄))²`` is
  added to each axis' variance (``accel_m_s2``: the acceleration the vehicle is flown with, stated by the user).

:class:`VelocityTrack` holds the fixes of one run of poses: every discontinuity (``reset_counter`` + 1: a first
fix, a re-acquisition, a radar reconnect, an attitude gap, a link loss) starts it again, since a line across a jump
would be wrong. Fewer than ``min_fixes`` fixes spanning less than half the window give no velocity (``None``: NaN
in ODOMETRY, "unknown"). A velocity longer than ``max_speed_m_s`` (an outlier fix in the window) gives none.
"""
from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

__all__ = ["VelocityConfig", "VelocityTrack", "fit_velocity"]


@dataclass(frozen=True)
class VelocityConfig:
    """Settings of the ODOMETRY velocity.

    Attributes:
        window_s: fixes of the last ``window_s`` (s) are fitted.
        min_fixes: fewest fixes for a velocity.
        accel_m_s2: acceleration the line does not model, m/s² (its error at the newest fix enters the covariance).
        max_speed_m_s: a fitted speed above this is an outlier: no velocity.
    """

    window_s: float = 0.2
    min_fixes: int = 5
    accel_m_s2: float = 1.0
    max_speed_m_s: float = 10.0

    def __post_init__(self):
        for name in ("window_s", "accel_m_s2", "max_speed_m_s"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v <= 0:
                raise ValueError(f"{name} must be a positive number, got {v!r}")
        if isinstance(self.min_fixes, bool) or not isinstance(self.min_fixes, int) or self.min_fixes < 3:
            raise ValueError(f"min_fixes must be an integer ≥ 3, got {self.min_fixes!r}")


def fit_velocity(t_s: np.ndarray, position_m: np.ndarray, covariance_m2: np.ndarray,
                 accel_m_s2: float) -> tuple[np.ndarray, np.ndarray]:
    """The velocity at the newest instant of a straight-line fit (module docstring) and its covariance.

    Args:
        t_s: (n,) fix instants, s, n ≥ 2, not all equal; the newest is ``max(t_s)``.
        position_m: (n, 3) positions, m (any frame; the velocity is in the same frame).
        covariance_m2: (n, 3, 3) their covariances, m².
        accel_m_s2: the unmodelled acceleration, m/s².

    Returns:
        ``(velocity_m_s (3,), covariance_m2_s2 (3, 3))``.
    """
    t = np.asarray(t_s, dtype=float)
    p = np.asarray(position_m, dtype=float)
    c = np.asarray(covariance_m2, dtype=float)
    n = t.shape[0] if t.ndim == 1 else -1
    if t.ndim != 1 or n < 2:
        raise ValueError(f"t_s must have shape (n,) with n ≥ 2, got {t.shape}")
    if p.shape != (n, 3):
        raise ValueError(f"position_m must have shape ({n}, 3), got {p.shape}")
    if c.shape != (n, 3, 3):
        raise ValueError(f"covariance_m2 must have shape ({n}, 3, 3), got {c.shape}")
    for name, a in (("t_s", t), ("position_m", p), ("covariance_m2", c)):
        if not np.isfinite(a).all():
            raise ValueError(f"{name} must be finite")
    if not (math.isfinite(accel_m_s2) and accel_m_s2 >= 0):
        raise ValueError(f"accel_m_s2 must be a finite number ≥ 0, got {accel_m_s2!r}")
    t_mean = t.mean()
    tc = t - t_mean
    stt = float(tc @ tc)
    if not stt > 0.0:
        raise ValueError("t_s must not be all equal")
    w = tc / stt
    v = w @ p
    cov = ((w * w) @ c.reshape(n, 9)).reshape(3, 3)  # Σ c_i² Σ_i
    lag = float(t.max() - t_mean)
    cov.flat[::4] += (accel_m_s2 * lag) ** 2
    return v, 0.5 * (cov + cov.T)


class VelocityTrack:
    """The fixes of one run of poses and the velocity at the newest (module docstring).

    ``update(t_s, position_m, covariance_m2, restart)`` adds a fix (``restart``: it begins a new run of poses) and
    returns ``(velocity_m_s (3,), covariance_m2_s2 (3, 3))`` at it, or ``None`` when there is too little to fit.
    """

    def __init__(self, config: VelocityConfig | None = None):
        self.config = VelocityConfig() if config is None else config
        if not isinstance(self.config, VelocityConfig):
            raise ValueError(f"config must be a VelocityConfig, got {type(self.config).__name__}")
        self._fixes: deque = deque()
        self.estimates = 0
        self.outliers = 0

    def reset(self) -> None:
        self._fixes.clear()

    def update(self, t_s: float, position_m, covariance_m2, restart: bool = False):
        c = self.config
        if restart or (self._fixes and not t_s > self._fixes[-1][0]):
            self._fixes.clear()
        self._fixes.append((float(t_s), np.array(position_m, dtype=float).reshape(3),
                            np.array(covariance_m2, dtype=float).reshape(3, 3)))
        while self._fixes[0][0] < t_s - c.window_s:
            self._fixes.popleft()
        if len(self._fixes) < c.min_fixes or t_s - self._fixes[0][0] < 0.5 * c.window_s:
            return None
        ts, ps, cs = zip(*self._fixes)
        v, cov = fit_velocity(np.array(ts), np.array(ps), np.array(cs), c.accel_m_s2)
        if math.sqrt(float(v @ v)) > c.max_speed_m_s:
            self.outliers += 1
            return None
        self.estimates += 1
        return v, cov
