"""Fixed-interval Rauch–Tung–Striebel smoothing of a filter run (hw_docs/fusion.md §8): every estimate of a recording
from all of its measurements, past and future, with its covariance — for offline trajectories.

The forward pass (:meth:`ImuRadarFilter.run` with ``keep_smoother_data=True``) keeps one **node** per propagation
step (an IMU interval, or its part up to a radar observation's instant): the predicted nominal state ``x̌_k`` and
covariance ``P̌_k``, the error-state transition ``F_k`` from node ``k−1``'s updated state to ``x̌_k``, and the
updated state ``x̂_k``, ``P̂_k`` (equal to the predicted ones when no measurement was applied there). A
(re-)initialization starts a new **segment**: the chain is not smoothed across it. The backward pass, from each
segment's last node (``x^s = x̂``, ``P^s = P̂``)::

    C_k    = P̂_k F_{k+1}ᵀ P̌_{k+1}⁻¹
    δ_k    = C_k (x^s_{k+1} ⊖ x̌_{k+1})           x^s_k = x̂_k ⊕ δ_k
    P^s_k  = P̂_k + C_k (P^s_{k+1} − P̌_{k+1}) C_kᵀ

with the error state's ``⊖``/``⊕`` (positions, velocities and biases subtract; attitudes ``Log(Řᵀ R^s)`` on the
body side, ``R Exp(δθ)``, as in the filter). On a linear-Gaussian model with the plain ``−``/``+`` this is the
textbook RTS smoother, whose means and covariances equal the batch least-squares posterior (a test checks it).

Nominal states are packed as ``(24,)`` rows: ``p (0:3), v (3:6), R row-major (6:15), b_g (15:18), b_a (18:21),
β (21:24)``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from mifly.core.ekf.state import STATE_DIM, FilterTrack, _BA, _BG, _BT, _P, _TH, _V
from mifly.core.frames import matrix_to_quat
from mifly.core.validate import as_finite_array

__all__ = ["SmootherNodes", "rts_smooth", "smooth_track", "pack_nominal", "error_state_difference",
           "error_state_retract", "NOMINAL_DIM"]

#: Packed nominal state length.
NOMINAL_DIM = 24


def pack_nominal(p, v, R, bg, ba, beta) -> np.ndarray:
    """(24,) packed nominal state (module docstring) from its parts."""
    return np.concatenate([p, v, np.asarray(R).reshape(9), bg, ba, beta])


def _unpack_R(x: np.ndarray) -> np.ndarray:
    return x[..., 6:15].reshape(x.shape[:-1] + (3, 3))


def error_state_difference(x_a: np.ndarray, x_b: np.ndarray) -> np.ndarray:
    """``x_a ⊖ x_b`` (18,) for packed nominal states (24,): the error state that moves ``x_b`` onto ``x_a``."""
    d = np.empty(STATE_DIM)
    d[_P] = x_a[0:3] - x_b[0:3]
    d[_V] = x_a[3:6] - x_b[3:6]
    d[_TH] = Rotation.from_matrix(_unpack_R(x_b).T @ _unpack_R(x_a)).as_rotvec()
    d[_BG] = x_a[15:18] - x_b[15:18]
    d[_BA] = x_a[18:21] - x_b[18:21]
    d[_BT] = x_a[21:24] - x_b[21:24]
    return d


def error_state_retract(x: np.ndarray, d: np.ndarray) -> np.ndarray:
    """``x ⊕ d``: packed nominal state (24,) moved by the error state ``d`` (18,) (``R Exp(δθ)``)."""
    out = x.copy()
    out[0:6] = x[0:6] + d[0:6]
    out[6:15] = (_unpack_R(x) @ Rotation.from_rotvec(d[_TH]).as_matrix()).reshape(9)
    out[15:24] = x[15:24] + d[9:18]
    return out


@dataclass(frozen=True, eq=False)
class SmootherNodes:
    """What the forward pass keeps for the smoother, one row per node (K nodes; module docstring).

    Attributes:
        t_s: (K,) node times, IMU clock, s.
        x_prior, x_post: (K, 24) predicted and updated packed nominal states.
        P_prior, P_post: (K, 18, 18) their error-state covariances.
        F: (K, 18, 18) transition from node k−1's updated error state to node k's predicted one (identity at a
            segment start, where it is not used).
        segment_start: (K,) True where a (re-)initialization starts a new segment.
    """

    t_s: np.ndarray
    x_prior: np.ndarray
    P_prior: np.ndarray
    F: np.ndarray
    x_post: np.ndarray
    P_post: np.ndarray
    segment_start: np.ndarray

    def __len__(self) -> int:
        return int(self.t_s.shape[0])


def rts_smooth(x_post, P_post, x_prior, P_prior, F, segment_start=None, *, difference=None, retract=None):
    """Fixed-interval RTS backward pass (module docstring).

    Args:
        x_post, x_prior: (K, n) updated and predicted states (any packing ``difference``/``retract`` understand).
        P_post, P_prior: (K, m, m) their covariances (m = n for the plain vector case).
        F: (K, m, m) transition k−1 → k (row 0 and segment starts unused).
        segment_start: (K,) bool or None (one segment).
        difference: ``(a, b) -> (m,)`` = a ⊖ b (default ``a − b``); retract: ``(x, d) -> x ⊕ d`` (default ``x + d``).
    Returns:
        ``(x_s (K, n), P_s (K, m, m))``.
    """
    x_post = np.asarray(x_post, dtype=float)
    x_prior = np.asarray(x_prior, dtype=float)
    P_post = as_finite_array(P_post, "P_post", shape=(None, None, None))
    P_prior = as_finite_array(P_prior, "P_prior", shape=P_post.shape)
    F = as_finite_array(F, "F", shape=P_post.shape)
    K = P_post.shape[0]
    if x_post.shape[0] != K or x_prior.shape != x_post.shape:
        raise ValueError(f"x_post and x_prior must have {K} rows like P_post, got {x_post.shape} and {x_prior.shape}")
    seg = np.zeros(K, dtype=bool) if segment_start is None else np.asarray(segment_start, dtype=bool)
    if seg.shape != (K,):
        raise ValueError(f"segment_start must have shape ({K},), got {seg.shape}")
    diff = difference or (lambda a, b: a - b)
    ret = retract or (lambda x, d: x + d)
    x_s = x_post.copy()
    P_s = P_post.copy()
    for k in range(K - 2, -1, -1):
        if seg[k + 1]:
            continue  # the last node of its segment: smoothed = updated
        C = np.linalg.solve(P_prior[k + 1], F[k + 1] @ P_post[k]).T  # P̂_k Fᵀ P̌⁻¹ (P̌ symmetric)
        x_s[k] = ret(x_post[k], C @ diff(x_s[k + 1], x_prior[k + 1]))
        P = P_post[k] + C @ (P_s[k + 1] - P_prior[k + 1]) @ C.T
        P_s[k] = 0.5 * (P + P.T)
    return x_s, P_s


def smooth_track(track: FilterTrack) -> FilterTrack:
    """The smoothed counterpart of a filter run kept with ``keep_smoother_data=True``: the same rows (IMU samples),
    each the smoothed estimate at its node, with the smoothed covariance; ``valid`` and ``updates`` as the
    filter's, and so are the consistency monitor's states (the forward pass's innovations: hw_docs/fusion.md §9).
    Raises ValueError for a track without its nodes."""
    if not isinstance(track, FilterTrack):
        raise ValueError(f"track must be a FilterTrack, got {type(track).__name__}")
    nodes = track.nodes
    if nodes is None or track.node_index is None:
        raise ValueError("track: no smoother data (run the filter with keep_smoother_data=True)")
    x_s, P_s = rts_smooth(nodes.x_post, nodes.P_post, nodes.x_prior, nodes.P_prior, nodes.F, nodes.segment_start,
                          difference=error_state_difference, retract=error_state_retract)
    n = len(track.t_s)
    idx = track.node_index
    have = idx >= 0
    x = np.full((n, NOMINAL_DIM), np.nan)
    P = np.full((n, STATE_DIM, STATE_DIM), np.nan)
    x[have] = x_s[idx[have]]
    P[have] = P_s[idx[have]]
    R = x[:, 6:15].reshape(n, 3, 3)
    quat = np.full((n, 4), np.nan)
    if have.any():
        quat[have] = matrix_to_quat(R[have])
    return FilterTrack(t_s=track.t_s.copy(), position_m=x[:, 0:3], velocity_m_s=x[:, 3:6], R_df_a=R, quat_wxyz=quat,
                       gyro_bias_rad_s=x[:, 15:18], accel_bias_m_s2=x[:, 18:21], attitude_source_bias_rad=x[:, 21:24],
                       covariance=P, valid=track.valid.copy(), updates=list(track.updates),
                       consistency=None if track.consistency is None else track.consistency.copy(),
                       nis_window=None if track.nis_window is None else track.nis_window.copy(),
                       verdicts=None if track.verdicts is None else list(track.verdicts),
                       verdict_index=None if track.verdict_index is None else track.verdict_index.copy())
