"""Error statistics against ground truth, in the layout of the paper's Table I.

Position errors are absolute per-axis errors in the anchor frame and the 3D norm, in metres; rotation errors are
absolute wrapped Euler-angle differences in degrees (hw_docs/frames.md §4).
"""
from __future__ import annotations

import numpy as np

from mifly.core.frames import angle_error, matrix_to_euler
from mifly.core.validate import as_finite_array

AXES = ("x", "y", "z", "roll", "pitch", "yaw", "3d")
POSITION_AXES = ("x", "y", "z", "3d")
PERCENTILES = (10, 50, 90)

#: The MiFly paper's Table I (10th / 50th / 90th percentile); positions in m, rotations in degrees.
PAPER_TABLE_I = {
    "x": (0.008, 0.047, 0.111),
    "y": (0.002, 0.011, 0.032),
    "z": (0.006, 0.031, 0.098),
    "roll": (0.3, 0.9, 1.6),
    "pitch": (0.6, 1.0, 1.7),
    "yaw": (0.4, 1.2, 3.1),
    "3d": (0.030, 0.070, 0.145),
}


def pose_errors(position_m, R_df_a, true_position_m, true_R_df_a) -> dict[str, np.ndarray]:
    """Per-fix absolute errors.

    Args:
        position_m, true_position_m: (N, 3) estimated and true drone positions in the anchor frame, m.
        R_df_a, true_R_df_a: (N, 3, 3) estimated and true attitudes.
    Returns:
        dict axis → (N,) errors: "x", "y", "z", "3d" in m; "roll", "pitch", "yaw" in degrees.
    """
    p = as_finite_array(position_m, "position_m", shape=(None, 3))
    n = p.shape[0]
    pt = as_finite_array(true_position_m, "true_position_m", shape=(n, 3))
    R = as_finite_array(R_df_a, "R_df_a", shape=(n, 3, 3))
    Rt = as_finite_array(true_R_df_a, "true_R_df_a", shape=(n, 3, 3))
    d = np.abs(p - pt)
    est = matrix_to_euler(R)
    tru = matrix_to_euler(Rt)
    out = {"x": d[:, 0], "y": d[:, 1], "z": d[:, 2], "3d": np.linalg.norm(p - pt, axis=1)}
    for name, a, b in zip(("roll", "pitch", "yaw"), est, tru):
        out[name] = np.degrees(angle_error(a, b))
    return out


def percentile_table(errors: dict[str, np.ndarray]) -> dict[str, dict[str, float]]:
    """``{axis: {"p10": v, "p50": v, "p90": v}}`` over the fixes (same units as ``errors``)."""
    table = {}
    for axis in AXES:
        e = np.asarray(errors[axis], dtype=float)
        if e.size == 0:
            raise ValueError(f"errors[{axis!r}] is empty: no fixes to summarise")
        p = np.percentile(e, PERCENTILES)
        table[axis] = {f"p{q}": float(v) for q, v in zip(PERCENTILES, p)}
    return table


def paper_table() -> dict[str, dict[str, float]]:
    """The paper's Table I in :func:`percentile_table`'s layout."""
    return {axis: {f"p{q}": v for q, v in zip(PERCENTILES, vals)} for axis, vals in PAPER_TABLE_I.items()}


def anchor_off_boresight_rad(position_m, R_df_a) -> np.ndarray:
    """Angle between the radars' nominal boresight (body ``y``) and the direction from the drone to the anchor.

    Args:
        position_m: (N, 3) drone positions in the anchor frame (the anchor is at the origin), m.
        R_df_a: (N, 3, 3) attitudes, body → anchor.
    Returns:
        (N,) angles in [0, π], rad.
    """
    p = as_finite_array(position_m, "position_m", shape=(None, 3))
    R = as_finite_array(R_df_a, "R_df_a", shape=(p.shape[0], 3, 3))
    rng = np.linalg.norm(p, axis=1)
    if np.any(rng <= 0):
        raise ValueError("position_m must not be at the anchor (range 0)")
    u_body = np.einsum("nji,nj->ni", R, -p) / rng[:, None]
    return np.arccos(np.clip(u_body[:, 1], -1.0, 1.0))
