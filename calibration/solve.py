"""The joint bench-calibration solve: every step's radar observations + FC attitude + tape readings → calibration.

Measurement model (conventions: hw_docs/frames.md; procedure and meanings: hw_docs/calibration.md §5). For radar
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
mapping (frames.md §7), from the upper envelope of ``t_mapped − t_arrival``; ``latency_i`` is then what the motion
says about each radar's timing.

A two-element array measures only the direction cosine along its baseline, so a mounting is determined up to a
rotation about its own RX baseline: the solve estimates ``R_i = R_i0 · exp([0, w_y, w_z]×)`` (two degrees of
freedom, the baseline's direction over the whole sphere) and keeps the rotation about the baseline at its start
``R_i0`` — the nominal mounting or the nominal turned 180° about the boresight (RX order reversed). Both branches
of both radars are solved and the best fit kept, so the flip is found whatever the start.

Uncertainty: ``C = s² (JᵀJ)⁻¹`` from the weighted Jacobian at the solution, ``s²`` the residual variance per
degree of freedom. A rotation's σ is the RMS 1-σ angle of its baseline direction (degrees).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares
from scipy.signal import savgol_coeffs, savgol_filter
from scipy.spatial.transform import Rotation

from calibration.data import BenchStep
from mifly.core.calibration_record import Calibration, RadarCalibration
from mifly.core.dsp import single_thread_blas
from mifly.core.frames import DEFAULT_MOUNTING, RADAR_NAMES, matrix_to_euler, rot_y, rot_z, wrap_angle

__all__ = ["SolveOptions", "CalibrationResult", "CalibrationRefused", "solve", "motion_summary",
           "imu_clock_offset", "check_calibration", "SIGMA_LIMITS", "canonical_mounting"]


class CalibrationRefused(ValueError):
    """The recordings do not determine a parameter; the message names it and the motion to add."""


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
        check_observability: refuse when a parameter's σ exceeds :data:`SIGMA_LIMITS`.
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


#: Largest σ at which a parameter counts as determined (the refusal threshold), in the parameter's unit
#: (rotations and heading in degrees).
SIGMA_LIMITS = {"rx_phase_offset_rad": 0.05, "range_bias_m": 0.03, "R_body_from_radar": 1.0, "latency_s": 0.005,
                "heading_deg": 1.0}

_RADAR_PARAMS = ("rx_phase_offset_rad", "range_bias_m", "mount_y", "mount_z", "latency_s")


@dataclass(frozen=True, eq=False)
class CalibrationResult:
    """Outcome of :func:`solve`.

    Attributes:
        calibration: the estimated Calibration.
        parameters: {NAME: {"value": v, "sigma": s}} (rotations: value 3×3 list, sigma degrees).
        residuals: residual statistics (per radar, per step, priors, χ²).
        covariance: (n, n) covariance of the internal parameter vector; ``parameter_names`` labels it.
        parameter_names: internal parameter names.
        rx_order_reversed: {"H": bool, "V": bool} — whether each radar's baseline points against the nominal.
        fit: per step, per radar arrays for plots: t_s, range measured/fitted, Δφ measured/fitted, kept mask.
    """

    calibration: Calibration
    parameters: dict
    residuals: dict
    covariance: np.ndarray
    parameter_names: tuple
    rx_order_reversed: dict
    fit: list = field(default_factory=list)


def imu_clock_offset(steps: list, opts: SolveOptions, window_s: float = 1.0) -> tuple[float, float]:
    """``imu_time_offset_s`` (frames.md §7: the attitude's time after the TIMESYNC mapping minus the host time of
    the same instant) from the attitude samples, and its σ.

    A sample cannot arrive before the instant it holds plus the link's fixed delay, so within every ``window_s``
    the quickest arrival bounds the residual: ``max(t_mapped − t_arrival) + transport_min``. The live mapping
    wanders by a fraction of a millisecond as TIMESYNC answers come in, so the estimate is the median of the
    windows' bounds (what the mapping gives typically, not at its most favourable instant), and its σ adds that
    wander's spread over the independent recordings. FC times carried as whole milliseconds (MAVLink's
    ``time_boot_ms``) may have been rounded, truncated or be exact — a flight controller does not say — so no
    shift is applied and the quantum's uncertainty (``quantum / √12``) is added to the σ."""
    bounds, per_step = [], []
    for s in steps:
        t, d = s.attitude.t_s, s.attitude.t_s - s.attitude.t_host_s
        k = np.floor((t - t[0]) / window_s).astype(int)
        b = np.full(k.max() + 1, -np.inf)
        np.maximum.at(b, k, d)
        b = b[np.isfinite(b)]
        bounds.append(b)
        per_step.append(float(np.median(b)))
    allb = np.concatenate(bounds)
    est = float(np.median(allb))
    wander = 1.4826 * float(np.median(np.abs(allb - est))) / math.sqrt(len(steps))
    quantum = max(float(s.attitude.fc_time_quantum_s) for s in steps)
    sigma = math.sqrt(opts.transport_sigma_s ** 2 + quantum ** 2 / 12.0 + wander ** 2)
    return est + opts.transport_min_s, float(sigma)


def motion_summary(steps: list) -> dict:
    """What the recordings' motion contains: roll/pitch/yaw spans (deg), peak rate (deg/s), tape/axis stations."""
    spans, rates = [], []
    for s in steps:
        R = s.attitude.R_body_enu
        roll, pitch, yaw = matrix_to_euler(R)
        yaw = np.unwrap(yaw)
        spans.append([np.ptp(roll), np.ptp(pitch), np.ptp(yaw)])
        t = s.attitude.t_s
        if len(t) > 10:
            k = max(1, int(round(0.05 / max(np.median(np.diff(t)), 1e-6))))
            dR = np.einsum("nji,njk->nik", R[:-k], R[k:])
            ang = np.linalg.norm(Rotation.from_matrix(dR).as_rotvec(), axis=1) / (t[k:] - t[:-k])
            rates.append(np.percentile(ang, 99))
    spans = np.degrees(np.max(spans, axis=0)) if spans else np.zeros(3)
    return {"roll_span_deg": float(spans[0]), "pitch_span_deg": float(spans[1]), "yaw_span_deg": float(spans[2]),
            "peak_rate_deg_s": float(np.degrees(max(rates))) if rates else 0.0,
            "tape_stations": int(sum(s.tape_distance_m is not None for s in steps)),
            "axis_stations": int(sum(bool(s.on_axis) for s in steps))}


def _advice(name: str, motion: dict) -> str:
    """The motion to add for an undetermined parameter ``name``, from what the recordings lack."""
    radar, _, what = name.partition(".")
    tips = []
    no_tilt = motion["pitch_span_deg"] < 15.0
    no_roll = motion["roll_span_deg"] < 15.0
    no_pan = motion["yaw_span_deg"] < 20.0
    if name == "heading_deg":
        if motion["axis_stations"] == 0:
            tips.append("no station on the anchor's axis: place the drone on the anchor's normal axis (tape-check "
                        "equal distances to the anchor's edges) for one station")
        if no_tilt and no_roll:
            tips.append("no tilt: add a pitch sweep of ±15° and a roll sweep of ±15° (heading separates from the "
                        "H radar's yaw mounting only when the drone tilts)")
    elif what == "range_bias_m":
        if motion["tape_stations"] == 0:
            tips.append("no tape reading: measure the distance anchor → drone reference point with the tape at "
                        "one station at least (better three, at different distances)")
    elif what == "latency_s":
        if radar == "V" and no_tilt:
            tips.append("no tilt: add a pitch sweep of ±15° at 20–40°/s (the V radar's timing shows only when "
                        "its direction cosine changes)")
        if radar == "H" and no_pan:
            tips.append("no pan: add a pan sweep of ±30° at 20–40°/s")
        if motion["peak_rate_deg_s"] < 20.0:
            tips.append(f"sweeps too slow (peak {motion['peak_rate_deg_s']:.0f}°/s): sweep at 20–40°/s")
    elif what in ("rx_phase_offset_rad", "R_body_from_radar"):
        if radar == "V" and no_tilt:
            tips.append("no tilt: add a pitch sweep of ±15°")
        if radar == "H" and no_pan:
            tips.append("no pan: add a pan sweep of ±30°")
        if no_roll:
            tips.append("no roll: add a roll sweep of ±15°")
    if not tips:
        tips.append("add the full sweep station of hw_docs/calibration.md (pan ±30°, tilt ±20°, roll ±20°)")
    return "; ".join(tips)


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


class _Problem:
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


def _initial(problem: _Problem, steps: list) -> np.ndarray:
    x = np.zeros(len(problem.names))
    # Heading: the technician faces the drone at the anchor during the first hold: anchor-frame yaw ≈ 0.
    first = next((s for s in steps if s.on_axis), steps[0])
    t0 = first.attitude.t_s[0]
    hold = first.attitude.t_s < t0 + 2.0
    _, _, yaw = matrix_to_euler(first.attitude.R_body_enu[hold])
    yaw_enu = float(np.angle(np.mean(np.exp(1j * yaw))))
    x[10] = -yaw_enu
    for k, s in enumerate(steps):
        D = s.tape_distance_m if s.tape_distance_m is not None else float(np.median(
            np.concatenate([s.radars[n].range_m for n in RADAR_NAMES])))
        x[11 + 3 * k:14 + 3 * k] = (0.0, -D, 0.0)
    for i, n in enumerate(RADAR_NAMES):
        dr, dp = [], []
        for k, s in enumerate(steps):
            rng, dphi, _ = problem.predict(x, k, n)
            dr.append(s.radars[n].range_m - rng)
            dp.append(s.radars[n].dphi_rad - dphi)
        x[5 * i + 1] = float(np.median(np.concatenate(dr)))
        x[5 * i] = float(np.angle(np.mean(np.exp(1j * np.concatenate(dp)))))
    return x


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


def _recentered(prob: "_Problem", x: np.ndarray, steps, lever_arm_m, off, opts):
    """The same solution in the canonical mounting parametrization (small w about the nearer branch)."""
    rp, _, _ = prob.unpack(x)
    R0, x = {}, x.copy()
    for i, n in enumerate(RADAR_NAMES):
        R0[n], w = canonical_mounting(n, rp[n][2][:, 0])
        x[5 * i + 2:5 * i + 4] = w[1:]
    new = _Problem(steps, lever_arm_m, R0, off, opts)
    return new, x


def _fit(problem: _Problem, x: np.ndarray):
    """From a robust fit ``x``: outlier rejection, then plain least squares (for the covariance), twice."""
    for _ in range(2):
        for k, st in enumerate(problem.steps):
            for n in RADAR_NAMES:
                m = problem.masks[k][n]
                rng, dphi, s = problem.predict(x, k, n, m)
                sr, sp = problem.sigmas(k, n, s, m)
                er = (st.radars[n].range_m[m] - rng) / sr
                ep = wrap_angle(st.radars[n].dphi_rad[m] - dphi) / sp
                scale_r = max(1.4826 * float(np.median(np.abs(er))), 1.0)
                scale_p = max(1.4826 * float(np.median(np.abs(ep))), 1.0)
                bad = (np.abs(er) > problem.opts.outlier_sigma * scale_r) | \
                      (np.abs(ep) > problem.opts.outlier_sigma * scale_p)
                idx = np.flatnonzero(m)
                m[idx[bad]] = False
        x, r = problem.run(x, "linear")
    return x, r


def solve(steps: list, lever_arm_m: dict | None = None, opts: SolveOptions | None = None) -> CalibrationResult:
    """Joint calibration from bench steps (see module docstring). Raises :class:`CalibrationRefused` when the
    motion does not determine a parameter (naming it and the motion to add), ValueError on unusable input."""
    with single_thread_blas(rescan=True):  # small dense problems: threaded BLAS only adds contention
        return _solve(steps, lever_arm_m, opts)


def _solve(steps: list, lever_arm_m: dict | None, opts: SolveOptions | None) -> CalibrationResult:
    opts = SolveOptions() if opts is None else opts
    if not steps or not all(isinstance(s, BenchStep) for s in steps):
        raise ValueError("steps must be a non-empty list of BenchStep")
    lever_arm_m = lever_arm_m or {n: np.zeros(3) for n in RADAR_NAMES}
    for s in steps:
        for n in RADAR_NAMES:
            if len(s.radars[n]) < 10:
                raise CalibrationRefused(f"{s.name}: radar {n} saw the anchor in only {len(s.radars[n])} frames "
                                         f"({s.radars[n].rejected} rejected): check the anchor is on and in view")
    off, off_sigma = imu_clock_offset(steps, opts)
    best = None
    for flip_h in (False, True):
        for flip_v in (False, True):
            R0 = {}
            for n, flip in (("H", flip_h), ("V", flip_v)):
                R0[n] = DEFAULT_MOUNTING[n][0] @ (rot_y(np.pi) if flip else np.eye(3))
            prob = _Problem(steps, lever_arm_m, R0, off, opts)
            # Branch search on every 4th frame (the branches differ grossly; the full fit follows).
            for k in range(len(steps)):
                for n in RADAR_NAMES:
                    prob.masks[k][n][:] = False
                    prob.masks[k][n][::4] = True
            x1, r1 = prob.run(_initial(prob, steps), "soft_l1", max_nfev=40)
            if best is None or r1.cost < best[2]:
                best = (prob, x1, r1.cost)
    prob, x1, _ = best
    prob, x1 = _recentered(prob, x1, steps, lever_arm_m, off, opts)
    x1, _ = prob.run(x1, "soft_l1")
    x, r = _fit(prob, x1)
    return _result(prob, x, r, off, off_sigma, steps, opts)


def _result(prob: _Problem, x, r, off: float, off_sigma: float, steps: list,
            opts: SolveOptions) -> CalibrationResult:
    J = r.jac
    m, nparam = J.shape
    dof = max(m - nparam, 1)
    s2 = float(2.0 * r.cost / dof)
    # Pseudo-inverse with null-space detection (a direction the data do not constrain → σ = ∞).
    scale = np.linalg.norm(J, axis=0)
    scale[scale == 0] = 1.0
    U, sv, Vt = np.linalg.svd(J / scale, full_matrices=False)
    null = sv < 1e-9 * sv[0]
    inv = np.where(null, 0.0, 1.0 / np.where(null, 1.0, sv) ** 2)
    cov = (Vt.T * inv) @ Vt / np.outer(scale, scale) * s2
    unobservable = (Vt[null] ** 2).sum(axis=0) > 1e-6 if null.any() else np.zeros(nparam, dtype=bool)
    sig = np.sqrt(np.maximum(np.diag(cov), 0.0))
    sig[unobservable] = np.inf
    rp, psi, p = prob.unpack(x)
    params, radars, flipped = {}, {}, {}
    for i, n in enumerate(RADAR_NAMES):
        d, b, R, lat = rp[n]
        d = float(wrap_angle(d))
        iw = [prob.index(f"{n}.mount_y"), prob.index(f"{n}.mount_z")]
        rot_sigma = math.degrees(math.sqrt(cov[np.ix_(iw, iw)].trace())) if not unobservable[iw].any() else math.inf
        il = prob.index(f"{n}.latency_s")
        lat_sigma = math.sqrt(sig[il] ** 2 + off_sigma ** 2 + opts.latency_floor_s ** 2)
        params[f"{n}.rx_phase_offset_rad"] = {"value": d, "sigma": float(sig[prob.index(f'{n}.rx_phase_offset_rad')])}
        params[f"{n}.range_bias_m"] = {"value": float(b), "sigma": float(sig[prob.index(f'{n}.range_bias_m')])}
        params[f"{n}.R_body_from_radar"] = {"value": R.tolist(), "sigma": rot_sigma}
        params[f"{n}.latency_s"] = {"value": float(lat), "sigma": float(lat_sigma)}
        radars[n] = RadarCalibration(rx_phase_offset_rad=d, range_bias_m=float(b), R_body_from_radar=R,
                                     lever_arm_m=prob.arms[n], latency_s=float(np.clip(lat, -0.99, 0.99)))
        flipped[n] = bool(R[:, 0] @ DEFAULT_MOUNTING[n][0][:, 0] < 0)
    heading = float(math.degrees(psi) % 360.0)
    params["imu_time_offset_s"] = {"value": off, "sigma": off_sigma}
    params["heading_deg"] = {"value": heading, "sigma": float(math.degrees(sig[prob.index("heading_rad")]))}
    cal = Calibration(radars=radars, imu_time_offset_s=off, heading_deg=heading)
    residuals, fit = _residual_stats(prob, x, s2, steps)
    bH, bV = rp["H"][2][:, 0], rp["V"][2][:, 0]
    residuals["H_V_baseline_angle_deg"] = float(math.degrees(math.acos(np.clip(abs(bH @ bV), -1, 1))))
    residuals["motion"] = motion_summary(steps)
    result = CalibrationResult(calibration=cal, parameters=params, residuals=residuals, covariance=cov,
                               parameter_names=prob.names, rx_order_reversed=flipped, fit=fit)
    if opts.check_observability:
        _check(result, residuals["motion"])
    return result


def _check(result: CalibrationResult, motion: dict) -> None:
    bad = []
    for name, pv in result.parameters.items():
        kind = name.partition(".")[2] or name
        limit = SIGMA_LIMITS.get(kind)
        if limit is None:
            continue
        if not pv["sigma"] <= limit:
            bad.append((name, pv["sigma"], limit))
    if bad:
        parts = []
        for name, s, limit in bad:
            shown = "unconstrained" if not math.isfinite(s) else f"σ {s:.3g} > {limit:g}"
            parts.append(f"{name} is not determined by these recordings ({shown}): {_advice(name, motion)}")
        raise CalibrationRefused("; ".join(parts))


def _residual_stats(prob: _Problem, x, s2: float, steps: list):
    stats = {"chi2_per_dof": s2, "radars": {}, "steps": {}}
    fit = []
    agg = {n: {"r": [], "p": [], "used": 0, "dropped": 0, "rejected": 0} for n in RADAR_NAMES}
    rp, psi, p = prob.unpack(x)
    for k, st in enumerate(steps):
        fk = {"name": st.name}
        sk = {}
        for n in RADAR_NAMES:
            ser = st.radars[n]
            rng, dphi, s = prob.predict(x, k, n)
            rr = ser.range_m - rng
            pr = wrap_angle(ser.dphi_rad - dphi)
            m = prob.masks[k][n]
            agg[n]["r"].append(rr[m])
            agg[n]["p"].append(pr[m])
            agg[n]["used"] += int(m.sum())
            agg[n]["dropped"] += int((~m).sum())
            agg[n]["rejected"] += int(ser.rejected)
            fk[n] = {"t_s": ser.t_s, "range_m": ser.range_m, "range_fit_m": rng, "dphi_rad": ser.dphi_rad,
                     "dphi_fit_rad": wrap_angle(dphi), "kept": m.copy()}
            sk[n] = {"range_rms_m": float(np.sqrt(np.mean(rr[m] ** 2))),
                     "phase_rms_rad": float(np.sqrt(np.mean(pr[m] ** 2)))}
        pos = p[k]
        if st.tape_distance_m is not None:
            sk["tape_residual_m"] = float(st.tape_distance_m - np.linalg.norm(pos))
        sk["position_m"] = [float(v) for v in pos]
        stats["steps"][st.name] = sk
        fit.append(fk)
    for n in RADAR_NAMES:
        r = np.concatenate(agg[n]["r"])
        ph = np.concatenate(agg[n]["p"])
        k = steps[0].radars[n].sin_per_rad
        stats["radars"][n] = {
            "frames_used": agg[n]["used"], "frames_dropped_as_outliers": agg[n]["dropped"],
            "frames_without_anchor": agg[n]["rejected"],
            "range_rms_m": float(np.sqrt(np.mean(r ** 2))), "range_p95_abs_m": float(np.percentile(np.abs(r), 95)),
            "phase_rms_rad": float(np.sqrt(np.mean(ph ** 2))),
            "phase_p95_abs_rad": float(np.percentile(np.abs(ph), 95)),
            "direction_cosine_rms": float(k * np.sqrt(np.mean(ph ** 2)))}
    return stats, fit


_BLOCKS = {f"{n}.{p}": [5 * i + j for j in idx] for i, n in enumerate(RADAR_NAMES)
           for p, idx in (("rx_phase_offset_rad", [0]), ("range_bias_m", [1]), ("R_body_from_radar", [2, 3]),
                          ("latency_s", [4]))}
_BLOCKS["heading_deg"] = [10]


def check_calibration(cal: Calibration, steps: list, sigma: dict | None = None, lever_arm_m: dict | None = None,
                      opts: SolveOptions | None = None) -> dict:
    """Does a calibration still fit new recordings (``mifly calibrate check``)?

    The station positions are fitted with everything else held at ``cal``; then each parameter in turn is freed
    as well. A parameter *moved* when freeing it improves χ² by more than 25 (5σ) and its change exceeds 3× the
    combined σ of the file (``sigma``, the names of the solve) and of the new fit. Returns
    ``{"residuals": ..., "moved": [{"parameter", "change", "unit", "n_sigma", "delta_chi2"}], "fits": bool}``.
    """
    opts = SolveOptions(check_observability=False) if opts is None else opts
    sigma = sigma or {}
    with single_thread_blas(rescan=True):
        off = cal.imu_time_offset_s
        R0 = {n: cal.radars[n].R_body_from_radar for n in RADAR_NAMES}
        arms = lever_arm_m or {n: cal.radars[n].lever_arm_m for n in RADAR_NAMES}
        prob = _Problem(steps, arms, R0, off, opts)
        x = np.zeros(len(prob.names))
        for i, n in enumerate(RADAR_NAMES):
            r = cal.radars[n]
            x[5 * i:5 * i + 5] = (r.rx_phase_offset_rad, r.range_bias_m, 0.0, 0.0, r.latency_s)
        x[10] = math.radians(cal.heading_deg or 0.0)
        x[11:] = _initial(prob, steps)[11:]
        free = np.zeros(len(x), dtype=bool)
        free[11:] = True
        x, _ = prob.run(x, "soft_l1", free=free)
        x, r0 = prob.run(x, "linear", free=free)
        chi0 = 2.0 * r0.cost
        moved = []
        for name, idx in _BLOCKS.items():
            f = free.copy()
            f[idx] = True
            x1, r1 = prob.run(x, "linear", free=f, max_nfev=50)
            dchi = chi0 - 2.0 * r1.cost
            J = r1.jac
            s2 = 2.0 * r1.cost / max(r1.fun.size - int(f.sum()), 1)
            try:
                cov = np.linalg.inv(J.T @ J) * s2
            except np.linalg.LinAlgError:
                continue
            cols = [int(np.flatnonzero(f).tolist().index(j)) for j in idx]
            if name.endswith("R_body_from_radar"):
                change = math.degrees(float(np.linalg.norm(x1[idx])))
                s_new = math.degrees(math.sqrt(float(cov[np.ix_(cols, cols)].trace())))
                unit = "deg"
            elif name == "heading_deg":
                change = math.degrees(float(wrap_angle(x1[idx[0]] - x[idx[0]])))
                s_new = math.degrees(math.sqrt(float(cov[cols[0], cols[0]])))
                unit = "deg"
            else:
                d = x1[idx[0]] - x[idx[0]]
                change = float(wrap_angle(d)) if name.endswith("_rad") else float(d)
                s_new = math.sqrt(float(cov[cols[0], cols[0]]))
                unit = "rad" if name.endswith("_rad") else ("s" if name.endswith("_s") else "m")
            s_comb = math.sqrt(s_new ** 2 + float(sigma.get(name, 0.0)) ** 2)
            n_sigma = abs(change) / s_comb if s_comb > 0 else math.inf
            if dchi > 25.0 and n_sigma > 3.0:
                moved.append({"parameter": name, "change": change, "unit": unit, "n_sigma": n_sigma,
                              "delta_chi2": dchi})
        moved.sort(key=lambda m: -m["delta_chi2"])
        stats, fit = _residual_stats(prob, x, float(2.0 * r0.cost / max(r0.fun.size - int(free.sum()), 1)), steps)
    return {"residuals": stats, "fit": fit, "moved": moved, "fits": not moved}
