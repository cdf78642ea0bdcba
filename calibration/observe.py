"""Frames → uncalibrated observations for the solve, through the localizer's own DSP (identity calibration)."""
from __future__ import annotations

import numpy as np

from calibration.data import AttitudeSeries, BenchStep, RadarSeries, frd_ned_to_body_enu
from calibration.model import Calibration
from mifly.fix import NoFix
from mifly.frames import RADAR_NAMES, quat_to_matrix
from mifly.localizer import Localizer, LocalizerConfig

__all__ = ["radar_series", "attitude_series", "bench_step"]


def _localizer(radar_configs: dict, f_mod_hz: dict, iq_sign: int = 1) -> Localizer:
    return Localizer(radar_configs, f_mod_hz, Calibration.identity(), LocalizerConfig(iq_sign=iq_sign))


def radar_series(localizer: Localizer, radar: str, frames: list, config) -> RadarSeries:
    """Observations of ``radar`` in ``frames`` (list of RadarFrame; ``config`` the radar's ChirpConfig, as given
    to ``localizer``) with the phase offset and range bias left in.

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


def attitude_series(t_fc_s, t_host_s, q_frd_ned) -> AttitudeSeries:
    """ATTITUDE_QUATERNION samples (FC time, host arrival time, (w, x, y, z) body FRD → NED) → AttitudeSeries."""
    t_fc = np.asarray(t_fc_s, dtype=float)
    order = np.argsort(t_fc, kind="stable")
    t_fc = t_fc[order]
    keep = np.concatenate([[True], np.diff(t_fc) > 0])
    idx = order[keep]
    R = frd_ned_to_body_enu(quat_to_matrix(np.asarray(q_frd_ned, dtype=float)[idx]))
    return AttitudeSeries(t_fc_s=t_fc[keep], t_host_s=np.asarray(t_host_s, dtype=float)[idx], R_body_enu=R)


def bench_step(rec, iq_sign: int = 1) -> BenchStep:
    """A :class:`calibration.bench.BenchRecording` (or anything with its attributes) → :class:`BenchStep`."""
    loc = _localizer(rec.radar_configs, rec.f_mod_hz, iq_sign)
    radars = {n: radar_series(loc, n, list(rec.frames[n]), rec.radar_configs[n]) for n in RADAR_NAMES}
    att = attitude_series(rec.attitude_t_fc_s, rec.attitude_t_host_s, rec.attitude_q_frd_ned)
    return BenchStep(name=rec.name, radars=radars, attitude=att, tape_distance_m=rec.tape_distance_m,
                     on_axis=bool(rec.on_axis))
