"""The joint bench-calibration solve: every step's radar observations + FC attitude + tape readings → calibration.

The model it fits (the residuals, their Jacobian, the parameter vector): :mod:`calibration.measurement_model`.
``imu_time_offset`` comes first, from the upper envelope of ``t_mapped − t_arrival`` of the attitude samples
(:func:`imu_clock_offset`); the least squares then fit everything else. Both mounting branches (nominal, or turned
180° about the boresight: RX order reversed) of both radars are solved and the best fit kept, so the flip is found
whatever the start.

Uncertainty: ``C = s² (JᵀJ)⁻¹`` from the weighted Jacobian at the solution, ``s²`` the residual variance per
degree of freedom. A rotation's σ is the RMS 1-σ angle of its baseline direction (degrees). A σ beyond
:data:`SIGMA_LIMITS` refuses the calibration (:class:`CalibrationRefused`, with the advice of
:func:`calibration.advice.motion_to_add`); :func:`check_calibration` asks whether an existing calibration still fits
new recordings.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from calibration.advice import motion_summary, motion_to_add
from calibration.data import BenchStep
from calibration.measurement_model import JointProblem, SolveOptions, canonical_mounting
from mifly.core.calibration_record import Calibration, RadarCalibration
from mifly.core.dsp import single_thread_blas
from mifly.core.frames import DEFAULT_MOUNTING, RADAR_NAMES, matrix_to_euler, rot_y, wrap_angle

__all__ = ["CalibrationResult", "CalibrationRefused", "solve", "imu_clock_offset", "check_calibration",
           "SIGMA_LIMITS"]


class CalibrationRefused(ValueError):
    """The recordings do not determine a parameter; the message names it and the motion to add."""


#: Largest σ at which a parameter counts as determined (the refusal threshold), in the parameter's unit
#: (rotations and heading in degrees).
SIGMA_LIMITS = {"rx_phase_offset_rad": 0.05, "range_bias_m": 0.03, "R_body_from_radar": 1.0, "latency_s": 0.005,
                "heading_deg": 1.0}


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


def _initial(problem: JointProblem, steps: list) -> np.ndarray:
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


def _recentered(prob: "JointProblem", x: np.ndarray, steps, lever_arm_m, off, opts):
    """The same solution in the canonical mounting parametrization (small w about the nearer branch)."""
    rp, _, _ = prob.unpack(x)
    R0, x = {}, x.copy()
    for i, n in enumerate(RADAR_NAMES):
        R0[n], w = canonical_mounting(n, rp[n][2][:, 0])
        x[5 * i + 2:5 * i + 4] = w[1:]
    new = JointProblem(steps, lever_arm_m, R0, off, opts)
    return new, x


def _fit(problem: JointProblem, x: np.ndarray):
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
    require_observations(steps, CalibrationRefused)
    off, off_sigma = imu_clock_offset(steps, opts)
    best = None
    for flip_h in (False, True):
        for flip_v in (False, True):
            R0 = {}
            for n, flip in (("H", flip_h), ("V", flip_v)):
                R0[n] = DEFAULT_MOUNTING[n][0] @ (rot_y(np.pi) if flip else np.eye(3))
            prob = JointProblem(steps, lever_arm_m, R0, off, opts)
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


def _result(prob: JointProblem, x, r, off: float, off_sigma: float, steps: list,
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
            parts.append(f"{name} is not determined by these recordings ({shown}): {motion_to_add(name, motion)}")
        raise CalibrationRefused("; ".join(parts))


def _residual_stats(prob: JointProblem, x, s2: float, steps: list):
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


#: Observations of the anchor each radar needs in each station for a solve or a check.
MIN_OBSERVATIONS = 10


def require_observations(steps: list, error=ValueError) -> None:
    """``error`` naming the first station where a radar saw the anchor in fewer than :data:`MIN_OBSERVATIONS`
    frames (an anchor off or out of view, or a recording cut short)."""
    for s in steps:
        for n in RADAR_NAMES:
            k = len(s.radars[n])
            if k < MIN_OBSERVATIONS:
                hint = ("check the anchor is on and in view" if s.radars[n].rejected
                        else "the recording may be cut short (`mifly recording check` says)")
                raise error(f"{s.name}: radar {n} saw the anchor in only {k} frames ({s.radars[n].rejected} "
                            f"rejected; at least {MIN_OBSERVATIONS} are needed): {hint}")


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
    require_observations(steps)
    with single_thread_blas(rescan=True):
        off = cal.imu_time_offset_s
        R0 = {n: cal.radars[n].R_body_from_radar for n in RADAR_NAMES}
        arms = lever_arm_m or {n: cal.radars[n].lever_arm_m for n in RADAR_NAMES}
        prob = JointProblem(steps, arms, R0, off, opts)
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
