"""The localizer's pose step: a pose fix from each H/V pair of radar observations and the IMU attitude.

:class:`PairFixer` takes ``(obs_h, obs_v, t_h, t_v)`` (observation times, s) and gives a
:class:`~mifly.core.fix.PoseFix` (position in the anchor frame, m; attitude ``R_df^a`` from the IMU; covariance, m²)
or a :class:`~mifly.core.fix.NoFix` with the reason. Ours refers both radars' frames to the fix instant (rotation
from the IMU, :mod:`mifly.core.attitude_motion`; translation from the Doppler range rate and the drift of recent
fixes) before the exact geometry (:mod:`mifly.core.geometry`); the baseline uses the paper's Eq. 3–5.
"""
from __future__ import annotations

import math

import numpy as np

from mifly.core import geometry, rot3
from mifly.core.attitude_motion import (attitude_at, attitude_floats, mountings_at_fix_time, mountings_floats,
                                        rate_window)
from mifly.core.calibration_record import Calibration
from mifly.core.fix import NoFix, PoseFix
from mifly.core.frames import matrix_to_euler, matrix_to_quat
from mifly.core.imu import ImuLog
from mifly.core.localizer_config import LocalizerConfig

__all__ = ["PairFixer", "MIN_VELOCITY_FIXES"]

#: Fewest earlier fixes within ``velocity_window_s`` for a fitted velocity (else Doppler range rate only).
MIN_VELOCITY_FIXES = 4


class PairFixer:
    """Pose fixes from observation pairs (module docstring), with the record of recent fixes that gives the drone
    velocity one fix at a time.

    Args:
        config: the localizer's :class:`~mifly.core.localizer_config.LocalizerConfig`.
        calibration: its calibration (the IMU time offset is read from it at every call).
        R_mount: ``(2, 3, 3)`` the H and V radars' mountings (body from radar); lever_arms: ``(2, 3)``, m.
    """

    def __init__(self, config: LocalizerConfig, calibration: Calibration, R_mount: np.ndarray, lever_arms: np.ndarray):
        self.config = config
        self.calibration = calibration
        self._R_mount = R_mount
        self._arms = lever_arms
        self._history: list = []  # (t_fix, position) of recent one-at-a-time fixes (velocity for translation)
        # the mountings and lever arms as Python floats, for fix_one
        self._mount_rows = [tuple(m) for m in np.asarray(R_mount, dtype=float).reshape(2, 9).tolist()]
        self._arm_rows = [tuple(a) for a in np.asarray(lever_arms, dtype=float).reshape(2, 3).tolist()]

    def fix_one(self, oh, ov, t_h: float, t_v: float, imu: ImuLog):
        """``fix_pairs([(oh, ov, t_h, t_v)], imu, history=True)[0]`` — one pair, with this localizer's record of
        recent fixes — on Python floats (:mod:`mifly.core.rot3`, :func:`mifly.core.geometry.solve_one_floats`):
        the same steps and numbers to rounding, without numpy's per-call overhead on 3-vectors and 3 × 3
        matrices. The unusual cases (a NoFix observation, a pair too far apart, the baseline, an IMU log that does
        not cover the fix, a rate window turning by more than 90°) take :meth:`fix_pairs`."""
        c = self.config
        t_h, t_v = float(t_h), float(t_v)
        general = lambda: self.fix_pairs([(oh, ov, t_h, t_v)], imu, history=True)[0]  # noqa: E731
        if c.method != "mifly" or isinstance(oh, NoFix) or isinstance(ov, NoFix) or abs(t_h - t_v) > c.max_pair_dt_s:
            return general()
        t_fix = 0.5 * (t_h + t_v)
        t_imu = t_fix + self.calibration.imu_time_offset_s
        ts0, ts1 = float(imu.t_s[0]), float(imu.t_s[-1])
        if not ts0 <= t_imu <= ts1:
            return general()
        r, s = [oh.range_m, ov.range_m], [oh.sin_angle, ov.sin_angle]
        vr, vs = [oh.var_range_m2, ov.var_range_m2], [oh.var_sin, ov.var_sin]
        if not (all(math.isfinite(v) for v in s) and all(math.isfinite(v) and v > 0.0 for v in r + vr + vs)):
            raise ValueError("observations: range_m, var_range_m2, var_sin must be finite and positive, "
                             "sin_angle finite")
        dt = [t_h - t_fix, t_v - t_fix]
        mounts, arms = self._mount_rows, self._arm_rows
        if c.motion_compensation:
            h = c.rate_window_s
            t0, t1 = min(max(t_imu - h, ts0), ts1), min(max(t_imu + h, ts0), ts1)
            Rs = attitude_floats(imu, [t_imu, t0, t1])
            if Rs is None:
                return general()
            R = Rs[0]
            one = mountings_floats(t1 - t0, Rs[1], Rs[2], R, dt, mounts, arms)
            if one is None:
                return general()
            mounts, arms = one
        else:
            Rs = attitude_floats(imu, [t_imu])
            if Rs is None:
                return general()
            R = Rs[0]
        b = [(m[0], m[3], m[6]) for m in mounts]
        f = [(m[1], m[4], m[7]) for m in mounts]
        p, cov, excess, sig = geometry.solve_one_floats(r, s, vr, vs, b, f, arms, 3)
        if c.motion_compensation:
            # translation between the two frames (fix_pairs): the lever arms shifted by −ṗ·dt_i
            v_a = self._velocity_one(t_fix)  # drone velocity, anchor frame; None: Doppler only
            pdot = [-v for v in rot3.apply(rot3.transpose(R), v_a)] if v_a is not None else [0.0, 0.0, 0.0]
            moved = []
            for i, o in enumerate((oh, ov)):
                rate = o.radial_velocity_m_s if math.isfinite(o.radial_velocity_m_s) else 0.0
                d = [p[k] - arms[i][k] for k in range(3)]
                n = math.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
                u = [d[k] / n for k in range(3)]
                along = u[0] * pdot[0] + u[1] * pdot[1] + u[2] * pdot[2]
                moved.append(tuple(arms[i][k] - (pdot[k] + (rate - along) * u[k]) * dt[i] for k in range(3)))
            p, cov, excess, sig = geometry.solve_one_floats(r, s, vr, vs, b, f, moved, 2, p, (excess, sig))
        if excess > c.direction_excess_sigma * sig + 1e-9:
            return NoFix.of(t_fix, "pair", "anchor direction inconsistent",
                            f"s_H² + s_V² exceeds 1 by {excess:.3f} (noise σ {sig:.3f})")
        pos = [-v for v in rot3.apply(R, p)]
        Rm = np.array(R).reshape(3, 3)
        cov_b = np.array(cov)
        if c.attitude_sigma_rad > 0:
            px = np.array([[0.0, -p[2], p[1]], [p[2], 0.0, -p[0]], [-p[1], p[0], 0.0]])
            cov_b = cov_b + c.attitude_sigma_rad ** 2 * (px @ px.T)
        pos_a = np.array(pos)
        out = PoseFix(t_s=t_fix, position_m=pos_a, R_df_a=Rm, rpy_rad=np.array(rot3.to_euler(R)),
                      quat_wxyz=np.array(rot3.to_quat(R)), anchor_in_body_m=np.array(p),
                      covariance_m2=Rm @ cov_b @ Rm.T, snr_db={"H": oh.snr_db, "V": ov.snr_db},
                      observations={"H": oh, "V": ov}, method=c.method)
        self._remember(t_fix, pos_a)
        return out

    def _velocity_one(self, t_fix: float):
        """:meth:`_fix_velocity` for one fix from the remembered fixes on Python floats: a 3-tuple (anchor frame,
        m/s, clipped to ``max_speed_m_s``) or None (fewer than :data:`MIN_VELOCITY_FIXES`)."""
        w = self.config.velocity_window_s
        if w <= 0:
            return None
        hist = [h for h in self._history if t_fix - w <= h[0] < t_fix]
        if len(hist) < MIN_VELOCITY_FIXES:
            return None
        v = _slope_floats([h[0] for h in hist], [h[1].tolist() for h in hist])
        n = math.sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2])
        lim = self.config.max_speed_m_s
        return tuple(x * (lim / n) for x in v) if n > lim else tuple(v)

    def fix_pairs(self, pairs: list, imu: ImuLog, history: bool = False) -> list:
        """Pose fixes for ``[(obs_h, obs_v, t_h, t_v), ...]`` (observation times, sorted by H time for ``run``).

        ``history``: use and extend this localizer's record of recent fixes for the velocity (one-at-a-time
        ``fix``); otherwise (``run``) the velocity comes from the batch's own earlier fixes.
        """
        c = self.config
        out = [None] * len(pairs)
        good = []
        for k, (oh, ov, t_h, t_v) in enumerate(pairs):
            t_fix = 0.5 * (float(t_h) + float(t_v))
            failed = [o for o in (oh, ov) if isinstance(o, NoFix)]
            if abs(float(t_h) - float(t_v)) > c.max_pair_dt_s:
                failed.append(NoFix.of(t_fix, "V", "no V frame close in time",
                                       f"pair is {abs(float(t_h) - float(t_v)):.4f} s apart "
                                       f"(limit {c.max_pair_dt_s:g} s)"))
            if failed:
                out[k] = NoFix.combine(t_fix, failed)
            else:
                good.append(k)
        if not good:
            return out
        obs = [(pairs[k][0], pairs[k][1]) for k in good]
        t_frames = np.array([[float(pairs[k][2]), float(pairs[k][3])] for k in good])
        t_fix = 0.5 * t_frames.sum(axis=1)
        r = np.array([[o.range_m for o in p] for p in obs])
        s = np.array([[o.sin_angle for o in p] for p in obs])
        vr = np.array([[o.var_range_m2 for o in p] for p in obs])
        vs = np.array([[o.var_sin for o in p] for p in obs])
        off = self.calibration.imu_time_offset_s
        t_imu = t_fix + off
        covered = imu.covers(t_imu)
        n_good = len(good)
        R = np.tile(np.eye(3), (n_good, 1, 1))
        R01 = None
        if covered.any():
            if c.method == "mifly" and c.motion_compensation:
                # the fix-time attitudes and those of the rate window in one interpolation call
                t0, t1 = rate_window(imu, t_imu[covered], c.rate_window_s)
                n_cov = len(t0)
                R_all = attitude_at(imu, np.concatenate([t_imu[covered], t0, t1]))
                R[covered], R01 = R_all[:n_cov], R_all[n_cov:]
            else:
                R[covered] = attitude_at(imu, t_imu[covered])
        if c.method == "mifly":
            R_mount = np.repeat(self._R_mount[None], n_good, axis=0)
            arms = np.repeat(self._arms[None], n_good, axis=0)
            dt = t_frames - t_fix[:, None]  # (B, 2): each frame's time relative to the fix instant
            if c.motion_compensation and covered.any():
                R_mount[covered], arms[covered] = mountings_at_fix_time(
                    imu, t_imu[covered], R[covered], dt[covered], self._R_mount, self._arms, c.rate_window_s, R01)
            # checked once here (the observations' numbers), not again inside every geometry call
            pos = np.stack([r, vr, vs])
            if not (np.isfinite(s).all() and np.isfinite(pos).all() and (pos > 0.0).all()):
                raise ValueError("observations: range_m, var_range_m2, var_sin must be finite and positive, "
                                 "sin_angle finite")
            p_df, cov_df, excess, sig = geometry._solve_anchor_position(r, s, vr, vs, R_mount, arms)
            if c.motion_compensation:
                # translation between the two frames: each radar saw the anchor at p(t_i) = p(t_fix) + ṗ·dt_i,
                # i.e. from a lever arm shifted by −ṗ·dt_i. Along each line of sight ṗ is the Doppler range rate;
                # across it, the drift of the recent fixes (body frame), when there are enough of them.
                pos0, _ = geometry._pose_from_anchor(p_df, R)
                v_a = self._fix_velocity(t_fix, pos0, history)  # (B, 3) drone velocity, anchor frame; NaN: none
                pdot = -np.einsum("bji,bj->bi", R, np.nan_to_num(v_a))  # anchor drift in the body frame
                rate = np.array([[o.radial_velocity_m_s for o in p] for p in obs])
                rate = np.where(np.isfinite(rate), rate, 0.0)
                d = p_df[:, None, :] - arms  # (B, 2, 3)
                u = d / np.linalg.norm(d, axis=-1, keepdims=True)
                along = np.einsum("bik,bk->bi", u, pdot)
                pdot_i = pdot[:, None, :] + (rate - along)[..., None] * u
                arms = arms - pdot_i * dt[..., None]
                # the arms moved by millimetres: two Gauss–Newton steps from the first solution suffice
                p_df, cov_df, excess, sig = geometry._solve_anchor_position(
                    r, s, vr, vs, R_mount, arms, iterations=2, start_m=p_df, start_excess=(excess, sig))
            inconsistent = excess > c.direction_excess_sigma * sig + 1e-9
        else:
            p_df, cov_df = geometry.paper_position_in_body(r, s, vr, vs, self._R_mount, self._arms)
            excess = sig = np.zeros(n_good)
            inconsistent = np.zeros(n_good, dtype=bool)
        covered &= ~inconsistent
        pos, cov_a = geometry._pose_from_anchor(p_df, R, cov_df, c.attitude_sigma_rad)
        if n_good == 1:
            Rt = tuple(R[0].reshape(9).tolist())
            rpy, quat = np.array([rot3.to_euler(Rt)]), np.array([rot3.to_quat(Rt)])
        else:
            rpy = np.stack(matrix_to_euler(R), axis=-1)
            quat = matrix_to_quat(R)
        # per fix from Python scalars (tolist: the same values as indexing each element)
        for n, (k, t_n, bad_n, cov_n) in enumerate(zip(good, t_fix.tolist(), inconsistent.tolist(),
                                                        covered.tolist())):
            if bad_n:
                out[k] = NoFix.of(t_n, "pair", "anchor direction inconsistent",
                                  f"s_H² + s_V² exceeds 1 by {excess[n]:.3f} (noise σ {sig[n]:.3f})")
            elif not cov_n:
                out[k] = NoFix.of(t_n, "pair", "IMU log does not cover the fix time",
                                  f"IMU log [{imu.t_s[0]:.4f}, {imu.t_s[-1]:.4f}] s, fix time {t_imu[n]:.4f} s "
                                  "(fix time + imu_time_offset_s)")
            else:
                oh, ov = obs[n]
                out[k] = PoseFix(t_s=t_n, position_m=pos[n].copy(), R_df_a=R[n].copy(),
                                 rpy_rad=rpy[n].copy(), quat_wxyz=quat[n].copy(), anchor_in_body_m=p_df[n].copy(),
                                 covariance_m2=cov_a[n].copy(), snr_db={"H": oh.snr_db, "V": ov.snr_db},
                                 observations={"H": oh, "V": ov}, method=c.method)
        if history and c.method == "mifly":
            for n in range(n_good):
                if isinstance(out[good[n]], PoseFix):
                    self._remember(float(t_fix[n]), pos[n])
        return out

    def _remember(self, t: float, pos: np.ndarray) -> None:
        hist = self._history
        if hist and t <= hist[-1][0]:
            hist.clear()  # time went backwards (a new recording): forget
        hist.append((t, pos.copy()))
        while hist and hist[0][0] < t - self.config.velocity_window_s:
            hist.pop(0)

    def _fix_velocity(self, t_fix: np.ndarray, pos: np.ndarray, history: bool) -> np.ndarray:
        """Drone velocity (anchor frame) at each fix from a line fitted to the fixes of the preceding
        ``velocity_window_s`` (this call's earlier fixes for a batch; the remembered ones one at a time). NaN
        where fewer than :data:`MIN_VELOCITY_FIXES` are available."""
        w = self.config.velocity_window_s
        out = np.full((len(t_fix), 3), np.nan)
        if w <= 0:
            return out
        if history:
            hist = [h for h in self._history if t_fix[0] - w <= h[0] < t_fix[0]]
            if len(hist) >= MIN_VELOCITY_FIXES:
                tt = np.array([h[0] for h in hist])
                pp = np.array([h[1] for h in hist])
                out[0] = _slope(tt, pp)
            return self._clip_speed(out)
        order = np.argsort(t_fix, kind="stable")
        ts, ps = t_fix[order], pos[order]
        lo = np.searchsorted(ts, ts - w, side="left")
        for j in range(len(ts)):
            if j - lo[j] >= MIN_VELOCITY_FIXES:
                out[order[j]] = _slope(ts[lo[j]:j], ps[lo[j]:j])
        return self._clip_speed(out)

    def _clip_speed(self, v: np.ndarray) -> np.ndarray:
        """Velocities longer than ``max_speed_m_s`` (an outlier fix in the window) are scaled down to it."""
        n = np.linalg.norm(v, axis=1, keepdims=True)
        lim = self.config.max_speed_m_s
        return np.where(n > lim, v * (lim / np.where(n > lim, n, 1.0)), v)


def _slope_floats(t: list, p: list) -> list:
    """:func:`_slope` on Python floats: ``t`` (n) s, ``p`` (n × 3) → the slope (3)."""
    n = len(t)
    tm = sum(t) / n
    pm = [sum(q[k] for q in p) / n for k in range(3)]
    tc = [x - tm for x in t]
    den = max(sum(x * x for x in tc), 1e-12)
    return [sum(tc[i] * (p[i][k] - pm[k]) for i in range(n)) / den for k in range(3)]


_add = np.add.reduce


def _slope(t: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Least-squares slope of ``p (n, 3)`` against ``t (n,)`` (float64). The means as ``ndarray.mean`` computes
    them (``np.add.reduce`` divided by the count), without its per-call overhead: the same numbers bit for bit."""
    n = t.shape[0]
    tc = t - _add(t) / n
    return _add(tc[:, None] * (p - _add(p, axis=0) / n), axis=0) / max(float(tc @ tc), 1e-12)
