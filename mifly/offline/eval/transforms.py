"""Rigid transforms between the evaluation's frames: :class:`RigidTransform` (``x^to = R x^from + t``), the
least-squares fit of one to corresponding points (:func:`umeyama`), and a given pose read from YAML / JSON
(:func:`read_pose_file`, :func:`read_body_offset_file`; hw_docs/evaluation.md §4.4). Rotations (3, 3), positions
(3,) in metres.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from mifly.core.frames import quat_to_matrix
from mifly.core.validate import as_finite_array

__all__ = ["RigidTransform", "umeyama", "read_pose_file", "read_body_offset_file"]


@dataclass(frozen=True, eq=False)
class RigidTransform:
    """``x^to = R x^from + t_m``: a frame's pose in another (columns of R = its axes, t_m = its origin)."""

    R: np.ndarray
    t_m: np.ndarray

    def __post_init__(self):
        R = as_finite_array(self.R, "R", shape=(3, 3))
        if abs(np.linalg.det(R) - 1.0) > 1e-6 or not np.allclose(R.T @ R, np.eye(3), atol=1e-6):
            raise ValueError("R must be a rotation matrix (orthonormal, det +1)")
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "t_m", as_finite_array(self.t_m, "t_m", shape=(3,)))

    def apply(self, p) -> np.ndarray:
        return np.asarray(p, dtype=float) @ self.R.T + self.t_m

    def inverse(self) -> "RigidTransform":
        return RigidTransform(self.R.T, -self.R.T @ self.t_m)

    @staticmethod
    def identity() -> "RigidTransform":
        return RigidTransform(np.eye(3), np.zeros(3))


def umeyama(src, dst) -> tuple[np.ndarray, np.ndarray, float]:
    """Least-squares rigid transform (no scale) with ``dst ≈ R src + t`` (Umeyama 1991, Horn 1987).

    Args:
        src, dst: (N, 3) corresponding points, N ≥ 3.
    Returns:
        ``(R (3, 3), t (3,), rms)`` with rms the root-mean-square 3D residual.
    """
    a = as_finite_array(src, "src", shape=(None, 3))
    b = as_finite_array(dst, "dst", shape=(a.shape[0], 3))
    if a.shape[0] < 3:
        raise ValueError(f"umeyama needs at least 3 point pairs, got {a.shape[0]}")
    ma, mb = a.mean(axis=0), b.mean(axis=0)
    H = (b - mb).T @ (a - ma)
    U, _s, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt)) or 1.0])
    R = U @ D @ Vt
    t = mb - R @ ma
    rms = float(np.sqrt(np.mean(np.sum((a @ R.T + t - b) ** 2, axis=1))))
    return R, t, rms


def _load_mapping(path, what: str) -> dict:
    import yaml

    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
        data = json.loads(text) if p.suffix.lower() == ".json" else yaml.safe_load(text)
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"{what} file {path}: {exc}") from None
    except (json.JSONDecodeError, yaml.YAMLError) as exc:
        raise ValueError(f"{what} file {path}: not valid YAML/JSON ({str(exc).splitlines()[0]})") from None
    if not isinstance(data, dict):
        raise ValueError(f"{what} file {path}: expected a mapping with position_m and quaternion_wxyz or R")
    return data


def _pose_from_mapping(data: dict, path, what: str) -> tuple[np.ndarray | None, np.ndarray | None]:
    """``(R or None, t or None)`` from a pose mapping; raises ValueError naming the file and key."""
    pos_keys = [k for k in ("position_m", "t_m", "lever_arm_m") if k in data]
    try:
        if len(pos_keys) > 1:
            raise ValueError(f"give only one of {', '.join(pos_keys)}")
        t = as_finite_array(data[pos_keys[0]], pos_keys[0], shape=(3,)) if pos_keys else None
        if "quaternion_wxyz" in data and "R" in data:
            raise ValueError("give quaternion_wxyz or R, not both")
        R = None
        if "quaternion_wxyz" in data:
            q = as_finite_array(data["quaternion_wxyz"], "quaternion_wxyz", shape=(4,))
            if abs(np.linalg.norm(q) - 1.0) > 1e-3:
                raise ValueError(f"quaternion_wxyz has norm {np.linalg.norm(q):.6f}, not 1")
            R = quat_to_matrix(q / np.linalg.norm(q))
        elif "R" in data:
            R = RigidTransform(as_finite_array(data["R"], "R", shape=(3, 3)), np.zeros(3)).R
        if R is None and t is None:
            raise ValueError("no position_m, quaternion_wxyz or R")
        return R, t
    except ValueError as exc:
        raise ValueError(f"{what} file {path}: {exc}") from None


def read_pose_file(path, what: str = "pose") -> RigidTransform:
    """Read a frame's pose from YAML or JSON (hw_docs/evaluation.md §4.4)::

        position_m: [x, y, z]              # origin, metres (alias: t_m / lever_arm_m)
        quaternion_wxyz: [w, x, y, z]      # rotation, Hamilton scalar first — or:  R: [[…], […], […]]

    Both keys are required. ``what`` names the file's role in error messages.
    """
    R, t = _pose_from_mapping(_load_mapping(path, what), path, what)
    if R is None or t is None:
        raise ValueError(f"{what} file {path}: needs both position_m and quaternion_wxyz (or R)")
    return RigidTransform(R, t)


def read_body_offset_file(path, what: str = "--body-offset") -> tuple[np.ndarray | None, np.ndarray | None]:
    """The drone body frame's pose in the rigid-body frame, each part optional: ``(R_df^rb or None, lever arm
    l^rb or None)`` — a part the file leaves out is estimated (rotation) or taken from elsewhere (lever arm)."""
    return _pose_from_mapping(_load_mapping(path, what), path, what)
