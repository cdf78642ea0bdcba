"""The measurement model of the joint bench-calibration solve: its noise options, the parameter vector, the weighted
residuals and their analytic Jacobian (:class:`JointProblem`), and the mounting parametrisation.

Conventions: hw_docs/frames.md; procedure and meanings: hw_docs/calibration.md §5. For radar
``i`` and a frame stamped ``t`` (host clock) in step ``s``:

    R_df^a   = Rz(ψ) · R_df^enu(t − Δ_i − latency_i + imu_time_offset)   (FC attitude, slerp on the FC clock)
    o        = p_s + R_df^a · arm_i                                   (radar origin, anchor frame)
    u        = R_df^aᵀ · (−o / |o|)                                   (anchor direction, body frame)
    range    = |o| + range_bias_i
    Δφ       = wrap( (b_i · u) / sin_per_rad + δ_i ),   b_i = R_i · x̂ (RX baseline in the body frame)

with ``Δ_i = t_mid − t_c`` the radar's sample offset (frames.md §8: a frame's measurements refer to the centroid of
its ADC samples, not to its acquisition mid-point; ``RadarSeries.t_s`` is ``t − Δ_i`` already, the localizer's
observation time), ``p_s`` the drone reference
point of step ``s`` (fixed: the tripod pivots about it), priors from the tape
(``|p_s|`` = reading ± 1 cm) and from placing the drone on the anchor's axis (``p_s,x = 0 ± 1 cm``). The attitude's
times are the FC's ``time_boot_ms`` mapped to the host clock through the recorded TIMESYNC exchanges, as the live
pipeline maps them (:func:`calibration.observe.map_fc_times`); ``imu_time_offset`` is what remains after that
mapping (frames.md §7); ``latency_i`` is then what the motion says about each radar's timing.

A two-element array measures only the direction cosine along its baseline, so a mounting is determined up to a
rotation about its own RX baseline: the model's mounting is ``R_i = R_i0 · exp([0, w_y, w_z]×)`` (two degrees of
freedom, the baseline's direction over the whole sphere) with the rotation about the baseline kept at its start
``R_i0`` — the nominal mounting or the nominal turned 180° about the boresight (RX order reversed;
:func:`canonical_mounting`).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares
from scipy.signal import savgol_coeffs, savgol_filter
from scipy.spatial.transform import Rotation

from mifly.core.frames import DEFAULT_MOUNTING, RADAR_NAMES, rot_y, rot_z, wrap_angle

__all__ = ["SolveOptions", "JointProblem", "canonical_mounting"]


@dataclass(frozen=True)
class SolveOptions:
    """Noise model and limits of the solve.

    Attributes:
        tape_sigma_m: 1-σ of a tape reading, m (±1 cm tolerance, uniform: 1 cm / √3).
        axis_sigma_m: 1-σ of placing the drone on the anchor's normal axis, m (±1 cm, uniform).
        attitude_sigma_rad: 1-σ white attitude noise of the flight controller per axis and sample, rad.
        attitude_smoothing_s: Savitzky–Golay window applied to the attitude stream before interpolation, s.
            The latency is the time shift of the interpolated stream that fits the radar's phase, so the stream's
            noise slope must stay well below the sweep rates: 0.15 s leaves 3 °/s RMS of 0.2° white noise at
            200 Hz (0.05 s left 10 °/s, which scattered the latencies 1.4× beyond their σ; hw_docs/calibration.md
            §6), and is short against the sweeps' 2–3 s half periods.
        latency_floor_s: added in quadrature to each latency's σ: the systematic error of a radar's timing that
            the covariance does not contain (hw_docs/calibration.md §6, measured: clutter leaking into the
            sideband phases shifts the instant a station's phase refers to by up to ±0.6 ms with the geometry;
            the V radar's latency comes out 0.35 ms late on average at the bench SNR).
        range_floor_m: added in quadrature to each frame's range σ (model floor), m.
        transport_min_s: assumed fixed part of the MAVLink transport delay, s (its uncertainty: transport_sigma_s).
        transport_sigma_s: 1-σ of that fixed part, s.
        outlier_sigma: after the robust pass, residuals beyond this many σ are dropped.
        check_observability: refuse when a parameter's σ exceeds :data:`calibration.solve.SIGMA_LIMITS`.
    """

    tape_sigma_m: float = 0.01 / math.sqrt(3.0)
    axis_sigma_m: float = 0.01 / math.sqrt(3.0)
    attitude_sigma_rad: float = math.radians(0.2)
    range_floor_m: float = 0.001
    transport_min_s: float = 0.5e-3
    transport_sigma_s: float = 1e-3 / math.sqrt(12.0)
    outlier_sigma: float = 5.0
    attitude_smoothing_s: float = 0.15
    latency_floor_s: float = 0.5e-3
    check_observability: bool = True


_RADAR_PARAMS = ("rx_phase_offset_rad", "range_bias_m", "mount_y", "mount_z", "latency_s")


class _Attitude:
    """Slerp of one step's FC attitude samples with its exact derivative (body angular velocity per interval)."""

    def __init__(self, t_fc_s: np.ndarray, R: np.ndarray, smoothing_s: float = 0.0):
        self.t = t_fc_s
        self.noise_gain = 1.0
        if smoothing_s > 0 and len(t_fc_s) > 7:
            R, self.noise_gain = _smoothed(t_fc_s, R, smoothing_s)
        self.R = R
        self.dt = np.diff(t_fc_s)
        self.rotvec = Rotation.from_matrix(np.einsum("nji,njk->nik", R[:-1], R[1:])).as_rotvec()

    def __call__(self, tq: np.ndarray):
        """``(A (K, 3, 3), ω_body (K, 3))`` at FC times ``tq`` (clamped to the samples)."""
        j = np.clip(np.searchsorted(self.t, tq, side="right") - 1, 0, len(self.t) - 2)
        f = np.clip((tq - self.t[j]) / self.dt[j], 0.0, 1.0)
        A = self.R[j] @ Rotation.from_rotvec(self.rotvec[j] * f[:, None]).as_matrix()
        return A, self.rotvec[j] / self.dt[j][:, None]


def _smoothed(t: np.ndarray, R: np.ndarray, window_s: float) -> tuple[np.ndarray, float]:
    """Savitzky–Golay (order 2) smoothing of an attitude stream over ``window_s``, on sign-aligned quaternions.

    Unsmoothed white attitude noise puts a kink at every sample into the slerp, and the cost as a function of a
    time offset then has local minima one sample period apart. Returns the smoothed (N, 3, 3) and the filter's
    white-noise gain (σ out / σ in)."""
    dt = float(np.median(np.diff(t)))
    n = int(round(window_s / dt)) | 1
    if n < 5 or n > len(t):
        return R, 1.0
    q = Rotation.from_matrix(R).as_quat()
    flip = np.cumprod(np.where(np.einsum("ni,ni->n", q[1:], q[:-1]) < 0, -1.0, 1.0))
    q[1:] *= flip[:, None]
    qs = savgol_filter(q, n, 2, axis=0, mode="interp")
    coeff = savgol_coeffs(n, 2)
    return Rotation.from_quat(qs / np.linalg.norm(qs, axis=1, keepdims=True)).as_matrix(), \
        float(np.sqrt(np.sum(coeff ** 2)))


class JointProblem:
    """Residuals and their analytic Jacobian for the joint solve, for one choice of mounting branches.

    Parameter vector: per radar (H then V) ``δ, bias, w_y, w_z, latency``; then ``ψ`` (heading, rad); then the
    reference point ``p_s`` (3) of every step. Residual σ are frozen per least-squares stage (:meth:`freeze`).
    """

    def __init__(self, steps: list, lever_arm_m: dict, R0: dict, off_s: float, opts: SolveOptions):
        self.steps, self.R0, self.off, self.opts = steps, R0, off_s, opts
        self.arms = {n: np.asarray(lever_arm_m[n], dtype=float) for n in RADAR_NAMES}
        self.names = tuple([f"{n}.{p}" for n in RADAR_NAMES for p in _RADAR_PARAMS] + ["heading_rad"]
                           + [f"{s.name}.p_{a}" for s in steps for a in "xyz"])
        self.att = [_Attitude(s.attitude.t_s, s.attitude.R_body_enu, opts.attitude_smoothing_s) for s in steps]
        self.att_sigma = opts.attitude_sigma_rad * max(a.noise_gain for a in self.att)
        self.masks = [{n: np.ones(len(s.radars[n]), dtype=bool) for n in RADAR_NAMES} for s in steps]
        self.sig = None
        self.free = np.ones(len(self.names), dtype=bool)
        self._cache = (None, None)

    def index(self, name: str) -> int:
        return self.names.index(name)

    def mounting(self, n: str, wy: float, wz: float) -> np.ndarray:
        return self.R0[n] @ Rotation.from_rotvec([0.0, wy, wz]).as_matrix()

    def unpack(self, x):
        rp = {}
        for i, n in enumerate(RADAR_NAMES):
            d, b, wy, wz, lat = x[5 * i:5 * i + 5]
            rp[n] = (d, b, self.mounting(n, wy, wz), lat)
        return rp, x[10], x[11:].reshape(-1, 3)

    def _geometry(self, x, k: int, n: str, mask=None):
        rp, psi, p = self.unpack(x)
        d, bias, R, lat = rp[n]
        ser = self.steps[k].radars[n]
        t = ser.t_s if mask is None else ser.t_s[mask]
        # the series' times are the frames' sampling centroids t_c (frames.md §8): there the measurements refer
        A, w = self.att[k](t - lat + self.off)
        Rz = rot_z(psi)
        Ra = Rz @ A
        q = np.einsum("kji,j->ki", Ra, p[k])  # Raᵀ p
        ob = q + self.arms[n]
        r = np.linalg.norm(ob, axis=1)
        oh = ob / r[:, None]
        u = -oh
        b = R[:, 0]
        s = u @ b
        return dict(Ra=Ra, q=q, r=r, oh=oh, u=u, s=s, w=w, b=b, d=d, bias=bias, psi=psi, p=p[k], lat=lat,
                    k1=ser.sin_per_rad)

    def predict(self, x, k: int, n: str, mask=None):
        """(range_m, Δφ_rad unwrapped, direction cosine) predicted for step k, radar n."""
        g = self._geometry(x, k, n, mask)
        return g["r"] + g["bias"], g["s"] / g["k1"] + g["d"], g["s"]

    def sigmas(self, k: int, n: str, s_pred, mask):
        ser = self.steps[k].radars[n]
        sr = np.sqrt(ser.var_range_m2[mask] + self.opts.range_floor_m ** 2)
        att = self.att_sigma ** 2 * np.clip(1.0 - s_pred ** 2, 0.0, 1.0) / ser.sin_per_rad ** 2
        return sr, np.sqrt(ser.var_dphi_rad2[mask] + att)

    def freeze(self, x) -> None:
        """Fix each residual's σ at the current estimate (keeps residuals and Jacobian consistent)."""
        self.sig = {}
        for k in range(len(self.steps)):
            for n in RADAR_NAMES:
                m = self.masks[k][n]
                _, _, s = self.predict(x, k, n, m)
                self.sig[k, n] = self.sigmas(k, n, s, m)

    def _evaluate(self, x):
        if self._cache[0] is not None and np.array_equal(self._cache[0], x):
            return self._cache[1]
        rows_f, rows_j = [], []
        npar = len(self.names)
        ez = np.array([0.0, 0.0, 1.0])
        for k, st in enumerate(self.steps):
            for i, n in enumerate(RADAR_NAMES):
                m = self.masks[k][n]
                ser = st.radars[n]
                g = self._geometry(x, k, n, m)
                sr, sp = self.sig[k, n]
                K = len(g["r"])
                # Range.
                fr = (ser.range_m[m] - g["r"] - g["bias"]) / sr
                # Phase (wrapped).
                fp = wrap_angle(ser.dphi_rad[m] - (g["s"] / g["k1"] + g["d"])) / sp
                Jr = np.zeros((K, npar))
                Jp = np.zeros((K, npar))
                oh, r = g["oh"], g["r"]
                gs = -(g["b"][None, :] - (oh @ g["b"])[:, None] * oh) / r[:, None]  # ∂s/∂o_b
                dq_lat = np.cross(g["w"], g["q"])
                dq_psi = -np.einsum("kji,j->ki", g["Ra"], np.cross(ez, g["p"]))
                base = 5 * i
                Jr[:, base + 1] = 1.0
                Jp[:, base + 0] = 1.0
                # Mounting: ∂b/∂w numerically (3 numbers), then ∂s/∂w = u · ∂b/∂w.
                _, _, wy, wz, _ = x[base:base + 5]
                h = 1e-7
                db = np.stack([(self.mounting(n, wy + h, wz)[:, 0] - self.mounting(n, wy - h, wz)[:, 0]) / (2 * h),
                               (self.mounting(n, wy, wz + h)[:, 0] - self.mounting(n, wy, wz - h)[:, 0]) / (2 * h)],
                              axis=1)
                Jp[:, base + 2:base + 4] = g["u"] @ db / g["k1"]
                Jr[:, base + 4] = np.einsum("ki,ki->k", oh, dq_lat)
                Jp[:, base + 4] = np.einsum("ki,ki->k", gs, dq_lat) / g["k1"]
                Jr[:, 10] = np.einsum("ki,ki->k", oh, dq_psi)
                Jp[:, 10] = np.einsum("ki,ki->k", gs, dq_psi) / g["k1"]
                ip = 11 + 3 * k
                Jr[:, ip:ip + 3] = np.einsum("kij,kj->ki", g["Ra"], oh)
                Jp[:, ip:ip + 3] = np.einsum("kij,kj->ki", g["Ra"], gs) / g["k1"]
                rows_f += [fr, fp]
                rows_j += [-Jr / sr[:, None], -Jp / sp[:, None]]
            p = x[11 + 3 * k:14 + 3 * k]
            if st.tape_distance_m is not None:
                J = np.zeros((1, npar))
                J[0, 11 + 3 * k:14 + 3 * k] = p / np.linalg.norm(p) / self.opts.tape_sigma_m
                rows_f.append(np.atleast_1d((np.linalg.norm(p) - st.tape_distance_m) / self.opts.tape_sigma_m))
                rows_j.append(J)
            if st.on_axis:
                J = np.zeros((1, npar))
                J[0, 11 + 3 * k] = 1.0 / self.opts.axis_sigma_m
                rows_f.append(np.atleast_1d(p[0] / self.opts.axis_sigma_m))
                rows_j.append(J)
        out = (np.concatenate(rows_f), np.concatenate(rows_j))
        self._cache = (x.copy(), out)
        return out

    def full(self, xf):
        x = self.x_fixed.copy()
        x[self.free] = xf
        return x

    def fun(self, xf):
        return self._evaluate(self.full(xf))[0]

    def jac(self, xf):
        return self._evaluate(self.full(xf))[1][:, self.free]

    def run(self, x0, loss: str, free=None, max_nfev: int = 100):
        """least_squares over the free parameters starting at ``x0``; returns (x, scipy result)."""
        self.free = np.ones(len(self.names), dtype=bool) if free is None else free
        self.x_fixed = np.asarray(x0, dtype=float).copy()
        self.freeze(self.x_fixed)
        kw = {"loss": loss, "f_scale": 3.0} if loss != "linear" else {"loss": "linear"}
        r = least_squares(self.fun, self.x_fixed[self.free], jac=self.jac, x_scale="jac", max_nfev=max_nfev,
                          method="trf", **kw)
        return self.full(r.x), r

    def residuals(self, x, parts: bool = False):
        """Weighted residuals at ``x`` (σ frozen if frozen, else evaluated at ``x``)."""
        if self.sig is None:
            self.freeze(x)
        return self._evaluate(np.asarray(x, dtype=float))[0]


def canonical_mounting(radar: str, baseline: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(R_start, w)`` for an RX baseline direction ``baseline`` (body frame): ``R_start`` is the nominal mounting
    or the nominal turned 180° about its boresight, whichever baseline is closer; ``w`` (3,) the smallest rotation
    vector (⊥ x̂) with ``R_start · exp(w) · x̂ = baseline``."""
    b = np.asarray(baseline, dtype=float) / np.linalg.norm(baseline)
    R_nom = DEFAULT_MOUNTING[radar][0]
    R_start = R_nom if b @ R_nom[:, 0] >= 0 else R_nom @ rot_y(np.pi)
    v = R_start.T @ b
    axis = np.cross([1.0, 0.0, 0.0], v)
    sn = np.linalg.norm(axis)
    angle = math.atan2(sn, v[0])
    w = np.zeros(3) if sn < 1e-15 else axis / sn * angle
    return R_start, w
