"""IMU attitude log: roll/pitch/yaw samples on the IMU's own clock, and interpolation to arbitrary times."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mifly.core.frames import euler_to_matrix, matrix_to_euler
from mifly.core.validate import as_finite_array


@dataclass(frozen=True, eq=False)
class ImuLog:
    """Attitude samples of the drone (hw_docs/frames.md §4).

    Attributes:
        t_s: (N,) strictly increasing sample times on the IMU clock, s.
        rpy_rad: (N, 3) roll, pitch, yaw of ``R_df^a`` at those times, rad.
    """

    t_s: np.ndarray
    rpy_rad: np.ndarray

    def __post_init__(self):
        t = as_finite_array(self.t_s, "t_s", shape=(None,))
        rpy = as_finite_array(self.rpy_rad, "rpy_rad", shape=(t.shape[0], 3))
        if t.shape[0] < 2:
            raise ValueError(f"t_s must hold at least 2 samples, got {t.shape[0]}")
        if np.any(np.diff(t) <= 0):
            raise ValueError("t_s must be strictly increasing")
        object.__setattr__(self, "t_s", t)
        object.__setattr__(self, "rpy_rad", rpy)

    @classmethod
    def _trusted(cls, t_s: np.ndarray, rpy_rad: np.ndarray) -> "ImuLog":
        """An ImuLog of arrays already known to pass ``__post_init__``'s checks (float64, ``(N,)`` finite strictly
        increasing with N ≥ 2, ``(N, 3)`` finite) — the live loop's attitude window, built from a buffer that holds
        only such samples — without checking them again."""
        log = object.__new__(cls)
        object.__setattr__(log, "t_s", t_s)
        object.__setattr__(log, "rpy_rad", rpy_rad)
        return log

    def covers(self, t_s) -> np.ndarray:
        """Boolean mask: which query times lie within the logged interval."""
        t = np.asarray(t_s, dtype=float)
        return (t >= self.t_s[0]) & (t <= self.t_s[-1])

    def rotation_at(self, t_s) -> np.ndarray:
        """``R_df^a`` at IMU-clock times ``t_s`` (shape ``t.shape + (3, 3)``), by spherical interpolation.

        Raises ValueError if any time lies outside the log (no extrapolation: a stale attitude is not a new one).
        """
        from scipy.spatial.transform import Rotation, Slerp

        t = as_finite_array(t_s, "t_s")
        if not np.all(self.covers(t)):
            raise ValueError(f"t_s outside the IMU log [{self.t_s[0]:.6f}, {self.t_s[-1]:.6f}] s")
        mats = euler_to_matrix(self.rpy_rad[:, 0], self.rpy_rad[:, 1], self.rpy_rad[:, 2])
        slerp = Slerp(self.t_s, Rotation.from_matrix(mats))
        return slerp(t.reshape(-1)).as_matrix().reshape(t.shape + (3, 3))

    def rpy_at(self, t_s) -> np.ndarray:
        """Roll, pitch, yaw at ``t_s``, shape ``t.shape + (3,)``, rad."""
        r, p, y = matrix_to_euler(self.rotation_at(t_s))
        return np.stack([r, p, y], axis=-1)
