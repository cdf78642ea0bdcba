"""The two radars' mountings and lever arms from a calibration, stacked in :data:`~mifly.core.frames.RADAR_NAMES`
order and checked usable for a 6DoF fix (the localizer and the filter both start from them).

Shapes: ``R_mount (2, 3, 3)`` body from radar, ``lever_arms (2, 3)`` m (body frame), ``baselines (2, 3)`` each
radar's RX baseline axis in the body frame (:func:`mifly.core.geometry.mounting_axes`).
"""
from __future__ import annotations

import numpy as np

from mifly.core import geometry
from mifly.core.calibration_record import Calibration
from mifly.core.frames import RADAR_NAMES

__all__ = ["radar_mountings"]


def radar_mountings(calibration: Calibration):
    """``(R_mount, lever_arms, baselines)`` of ``calibration`` (module docstring); ValueError when the H and V
    radars' RX baselines are (nearly) parallel — the two angles would not fix the anchor's direction."""
    cal = calibration.radars
    R_mount = np.stack([cal[n].R_body_from_radar for n in RADAR_NAMES])
    arms = np.stack([cal[n].lever_arm_m for n in RADAR_NAMES])
    b, _ = geometry.mounting_axes(R_mount)
    if np.linalg.norm(np.cross(b[0], b[1])) < 0.1:
        raise ValueError("calibration: the H and V radars' RX baselines must not be (nearly) parallel")
    return R_mount, arms, b
