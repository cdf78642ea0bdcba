"""Frames → uncalibrated observations for the solve, through the localizer's own DSP (identity calibration)."""
from __future__ import annotations

import numpy as np

from calibration.data import AttitudeSeries, BenchStep, RadarSeries, frd_ned_to_body_enu
from mifly.core.calibration_record import Calibration
from mifly.core.fix import NoFix
from mifly.core.frames import RADAR_NAMES, quat_to_matrix
from mifly.core.localizer import Localizer, LocalizerConfig
from mifly.core.timesync import TimeSync

__all__ = ["radar_series", "attitude_series", "bench_step", "map_fc_times"]


def _localizer(radar_configs: dict, f_mod_hz: dict, iq_sign: int = 1) -> Localizer:
    return Localizer(radar_configs, f_mod_hz, Calibration.identity(), LocalizerConfig(iq_sign=iq_sign))


def radar_series(localizer: Localizer, radar: str, frames: list, config) -> RadarSeries:
    """Observations of ``radar`` in ``frames`` (list of RadarFrame; ``config`` the radar's ChirpConfig, as given
    to ``localizer``) with the phase offset and range bias left in, at the localizer's observation times (the
    frames' sampling centroids, frames.md §8).

    The localizer with an identity calibration reports ``s = sin_per_rad · wrap(Δφ)`` and the raw range; Δφ is
    recovered exactly as ``s / sin_per_rad`` (both within (−π, π]).
    """
    if localizer.calibration.radars[radar].rx_phase_offset_rad != 0.0 or \
            localizer.calibration.radars[radar].range_bias_m != 0.0:
        raise ValueError("radar_series needs a localizer with zero phase offset and range bias")
    obs = localizer.observe_batch(radar, frames)
    good = [o for o in obs if not isinstance(o, NoFix)]
    k = config.wavelength_m / (2.0 * np.pi * config.rx_spacing_m)
    if not good:
        return RadarSeries(np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0), np.zeros(0), k, len(obs))
    return RadarSeries(
        t_s=np.array([o.t_s for o in good]), range_m=np.array([o.range_m for o in good]),
        dphi_rad=np.array([o.sin_angle for o in good]) / k,
        var_range_m2=np.array([o.var_range_m2 for o in good]),
        var_dphi_rad2=np.array([o.var_sin for o in good]) / (k * k), sin_per_rad=k, rejected=len(obs) - len(good))


def map_fc_times(timesync, t_fc_s, t_arrival_s) -> tuple[np.ndarray, np.ndarray]:
    """FC attitude times → host clock, exactly as the live pipeline maps them (``mifly.field.pipeline``: each sample,
    when it arrives, through the :class:`~mifly.core.timesync.TimeSync` fed with the TIMESYNC answers received
    so far; samples before the first mapping, or not later than the previous one, are dropped).

    Args:
        timesync: (K, 3) exchanges: host send time, FC ``tc1`` (s), host receive time.
        t_fc_s: (N,) the samples' FC times (``time_boot_ms`` / 1000), s.
        t_arrival_s: (N,) their host arrival times, in arrival order, s.
    Returns:
        ``(t_mapped_s (M,), index (M,))``: the kept samples' host times and their indices into the inputs.
    """
    ex = np.asarray(timesync, dtype=float).reshape(-1, 3)
    t_fc = np.asarray(t_fc_s, dtype=float)
    t_arr = np.asarray(t_arrival_s, dtype=float)
    if t_fc.shape != t_arr.shape or t_fc.ndim != 1:
        raise ValueError("t_fc_s and t_arrival_s must be (N,) arrays of the same length")
    ts = TimeSync()
    order = np.argsort(ex[:, 2], kind="stable")
    j, out, idx = 0, [], []
    for i in np.argsort(t_arr, kind="stable"):
        while j < len(order) and ex[order[j], 2] <= t_arr[i]:
            sent, tc1, received = ex[order[j]]
            ts.add_exchange(sent, tc1, received)
            j += 1
        if not ts.synced:
            continue
        t = ts.fc_to_host_s(t_fc[i])
        if out and t <= out[-1]:
            continue
        out.append(t)
        idx.append(i)
    return np.asarray(out, dtype=float), np.asarray(idx, dtype=int)


def attitude_series(t_s, t_host_s, q_frd_ned, fc_time_quantum_s: float = 0.0) -> AttitudeSeries:
    """ATTITUDE_QUATERNION samples (TIMESYNC-mapped time, host arrival time, (w, x, y, z) body FRD → NED) →
    AttitudeSeries (sorted by time, repeated times dropped)."""
    t_fc = np.asarray(t_s, dtype=float)
    order = np.argsort(t_fc, kind="stable")
    t_fc = t_fc[order]
    keep = np.concatenate([[True], np.diff(t_fc) > 0])
    idx = order[keep]
    R = frd_ned_to_body_enu(quat_to_matrix(np.asarray(q_frd_ned, dtype=float)[idx]))
    return AttitudeSeries(t_s=t_fc[keep], t_host_s=np.asarray(t_host_s, dtype=float)[idx], R_body_enu=R,
                          fc_time_quantum_s=fc_time_quantum_s)


def bench_step(rec, iq_sign: int = 1) -> BenchStep:
    """A :class:`calibration.bench.BenchRecording` (or anything with its attributes) → :class:`BenchStep`."""
    loc = _localizer(rec.radar_configs, rec.f_mod_hz, iq_sign)
    radars = {n: radar_series(loc, n, list(rec.frames[n]), rec.radar_configs[n]) for n in RADAR_NAMES}
    sync = np.asarray(getattr(rec, "timesync", np.zeros((0, 3))), dtype=float).reshape(-1, 3)
    if len(sync) < 3:
        raise ValueError(f"{rec.name}: {len(sync)} TIMESYNC exchanges recorded: the flight controller's clock "
                         "cannot be mapped to the host's as the live pipeline does (record with the MAVLink link up)")
    t_map, idx = map_fc_times(sync, rec.attitude_t_fc_s, rec.attitude_t_host_s)
    if len(idx) < 2:
        raise ValueError(f"{rec.name}: fewer than 2 attitude samples after the TIMESYNC mapping was established")
    ms = np.asarray(rec.attitude_t_fc_s, dtype=float) * 1000.0
    quantum = 1e-3 if np.all(np.abs(ms - np.round(ms)) < 1e-6) else 0.0
    att = attitude_series(t_map, np.asarray(rec.attitude_t_host_s, dtype=float)[idx],
                          np.asarray(rec.attitude_q_frd_ned, dtype=float)[idx], quantum)
    return BenchStep(name=rec.name, radars=radars, attitude=att, tape_distance_m=rec.tape_distance_m,
                     on_axis=bool(rec.on_axis))
