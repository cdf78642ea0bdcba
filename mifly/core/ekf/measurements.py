"""The filter's measurement models: predicted measurement and its Jacobian ``(…, STATE_DIM)`` with respect to the
error state — one radar's range, direction cosine and range rate (:func:`radar_measurement`) and the attitude
source's yaw (:func:`yaw_measurement`); hw_docs/fusion.md §4 (each is checked by finite differences in the tests).
"""
from __future__ import annotations

import math

import numpy as np

from mifly.core.ekf.state import STATE_DIM, _BG, _P, _TH, _V, _skew

__all__ = ["radar_measurement", "yaw_measurement"]


def radar_measurement(position_m: np.ndarray, velocity_m_s: np.ndarray, R_df_a: np.ndarray, omega_rad_s: np.ndarray,
                      baseline: np.ndarray, lever_arm_m: np.ndarray):
    """One radar's predicted measurement and its Jacobian with respect to the error state.

    Model (frames.md §5.1, as in :func:`mifly.core.geometry.solve_anchor_position`): ``d = −Rᵀ p − l`` (radar → anchor,
    body frame), ``r = |d|``, ``s = b·d/r``, range rate ``ṙ = u·ḋ`` with ``ḋ = −Rᵀ v + ω × Rᵀ p``.

    Args:
        position_m, velocity_m_s: (3,) drone in the anchor frame; R_df_a: (3, 3); omega_rad_s: (3,) bias-corrected
            body rate; baseline: (3,) the radar's RX baseline axis in the body frame; lever_arm_m: (3,).
    Returns:
        ``h (3,) = (r, s, ṙ)`` and ``H (3, 18)`` = ∂h/∂δx for ``R_true = R Exp(δθ)`` and ``b_g`` entering ω as
        ``ω = ω_m − b_g``.
    """
    Rt = R_df_a.T
    m = Rt @ position_m
    n = Rt @ velocity_m_s
    d = -m - lever_arm_m
    r = float(np.linalg.norm(d))
    u = d / r
    s = float(baseline @ u)
    d_dot = -n + np.cross(omega_rad_s, m)
    r_dot = float(u @ d_dot)
    Mx, Nx, Wx = _skew(m), _skew(n), _skew(omega_rad_s)
    dd = np.zeros((3, STATE_DIM))  # ∂d/∂δx
    dd[:, _P] = -Rt
    dd[:, _TH] = -Mx
    ddot = np.zeros((3, STATE_DIM))  # ∂ḋ/∂δx
    ddot[:, _P] = Wx @ Rt
    ddot[:, _V] = -Rt
    ddot[:, _TH] = -Nx + Wx @ Mx
    ddot[:, _BG] = Mx
    du = (np.eye(3) - np.outer(u, u)) / r @ dd  # ∂u/∂δx
    H = np.empty((3, STATE_DIM))
    H[0] = u @ dd
    H[1] = (baseline - s * u) / r @ dd
    H[2] = d_dot @ du + u @ ddot
    return np.array([r, s, r_dot]), H


def yaw_measurement(R_df_a: np.ndarray):
    """Yaw of ``R_df_a`` (frames.md §4: ``atan2(−R₀₁, R₁₁)``) and its Jacobian (STATE_DIM,) for ``R Exp(δθ)``.

    Valid away from pitch = ±90°. ``∂(R e_j)/∂δθ = −R [e_j]×``.
    """
    A, B = -R_df_a[0, 1], R_df_a[1, 1]
    dA = (R_df_a @ _skew(np.array([0.0, 1.0, 0.0])))[0]
    dB = -(R_df_a @ _skew(np.array([0.0, 1.0, 0.0])))[1]
    H = np.zeros(STATE_DIM)
    H[_TH] = (B * dA - A * dB) / (A * A + B * B)
    return math.atan2(A, B), H
