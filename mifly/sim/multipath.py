"""Specular multipath of the anchor's echo off a flat floor or wall, by the image method.

A plane mirrors the anchor (at the origin of frame a) to its image ``a'``. Besides the direct path the radar then
receives three echoes of the modulated anchor signal (all switched by the same m(t)):

* out direct, back via the plane: ``TX → a``, ``a → plane → RX`` = ``|a' − RX|``;
* out via the plane, back direct: ``TX → plane → a`` = ``|TX − a'|``, ``a → RX``;
* both ways via the plane: ``TX → a' → RX`` (two reflections).

Each reflection scales the amplitude by ``10^(−loss_db/20)``; the antenna patterns are evaluated along each leg's
direction (towards the image for a reflected leg). The polarization coupling of the direct path is kept for the
reflected ones (a floor or wall close to grazing changes it little for the co-polarized set; not modelled).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mifly.core.validate import as_finite_array, check_range

__all__ = ["MultipathPlane", "mirror_point"]


@dataclass(frozen=True, eq=False)
class MultipathPlane:
    """A flat reflector in the anchor frame.

    Attributes:
        point_m: (3,) any point on the plane, anchor frame, m (e.g. the floor 1.2 m below the anchor:
            ``(0, 0, −1.2)``).
        normal: (3,) the plane's normal (any length, either side).
        reflection_loss_db: loss per reflection, dB (≥ 0; concrete at 24 GHz near grazing: a few dB).
    """

    point_m: tuple = (0.0, 0.0, -1.2)
    normal: tuple = (0.0, 0.0, 1.0)
    reflection_loss_db: float = 6.0

    def __post_init__(self):
        p = as_finite_array(self.point_m, "point_m", shape=(3,))
        n = as_finite_array(self.normal, "normal", shape=(3,))
        if np.linalg.norm(n) < 1e-9:
            raise ValueError("normal must be a non-zero vector")
        object.__setattr__(self, "point_m", tuple(float(x) for x in p))
        object.__setattr__(self, "normal", tuple(float(x) for x in n / np.linalg.norm(n)))
        check_range(self.reflection_loss_db, "reflection_loss_db", 0.0, 200.0)

    @property
    def amplitude(self) -> float:
        """Amplitude factor of one reflection."""
        return float(10.0 ** (-self.reflection_loss_db / 20.0))

    def mirror(self, points_m) -> np.ndarray:
        """Mirror images of ``points_m`` (..., 3) in the plane."""
        return mirror_point(points_m, self.point_m, self.normal)


def mirror_point(points_m, plane_point_m, unit_normal) -> np.ndarray:
    """``x − 2 ((x − p)·n) n`` for points (..., 3), plane point p (3,), unit normal n (3,)."""
    x = np.asarray(points_m, dtype=float)
    n = np.asarray(unit_normal, dtype=float)
    d = np.sum((x - np.asarray(plane_point_m, dtype=float)) * n, axis=-1, keepdims=True)
    return x - 2.0 * d * n
