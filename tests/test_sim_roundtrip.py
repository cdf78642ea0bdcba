"""Pose → noise-free frames → pose, with an estimator written from hw_docs/frames.md alone (not the localizer)."""
import numpy as np
from hypothesis import given, settings, strategies as st

from mifly.core.calibration_record import Calibration, RadarCalibration
from mifly.core.frames import RADAR_NAMES, euler_to_matrix
from mifly.sim import AnchorModulation, FrameSynthesizer, Scenario, realistic_calibration, trajectory_static
from radar_hal.config import SPEED_OF_LIGHT_M_S as C
from radar_hal.frame import RadarFrame


def _fit(x, f_b, f_mods, fs):
    freqs = np.concatenate([[f_b], f_b + np.outer([-1, 1], f_mods).ravel()])
    freqs = (freqs + fs / 2) % fs - fs / 2
    n = np.arange(x.shape[-1])
    E = np.exp(2j * np.pi * np.outer(n, freqs) / fs)
    flat = x.reshape(-1, x.shape[-1]).T
    amp, *_ = np.linalg.lstsq(E, flat, rcond=None)
    return np.sum(np.abs(flat - E @ amp) ** 2), amp


def measure(codes, cfg, f_mods, own_index):
    """(range_m, s = sin φ along the baseline) from one noise-free frame, frames.md §5.1, §5.2, §6."""
    x = RadarFrame(0, 0.0, codes).iq() - 2048 * (1 + 1j)
    grid = np.arange(0.0, 6.0, 0.01) * cfg.beat_hz_per_m
    best = min(grid, key=lambda f: _fit(x[:, :2], f, f_mods, cfg.fs_hz)[0])
    for step in (cfg.beat_hz_per_m * 0.01, cfg.beat_hz_per_m * 0.0005):
        fine = best + np.arange(-20, 21) * step
        best = min(fine, key=lambda f: _fit(x[:, :2], f, f_mods, cfg.fs_hz)[0])
    _, amp = _fit(x, best, f_mods, cfg.fs_hz)
    upper = amp[1 + len(f_mods) + own_index].reshape(2, -1)  # (rx, chirps) at f_b + f_own
    dphi = np.angle(np.sum(upper[0] * np.conj(upper[1])))
    return C * best / (2 * cfg.slope_hz_per_s), dphi


@settings(max_examples=8, deadline=None)
@given(st.floats(-0.8, 0.8), st.floats(-3.2, -1.5), st.floats(-0.6, 0.6),
       st.floats(-4, 4), st.floats(-4, 4), st.floats(-15, 15), st.integers(0, 50))
def test_pose_survives_noise_free_synthesis(x, y, z, roll_deg, pitch_deg, yaw_deg, cal_seed):
    base = realistic_calibration(cal_seed)
    cal = Calibration(radars={n: RadarCalibration(**{**base.radars[n].to_dict(), "lever_arm_m": np.zeros(3)})
                              for n in RADAR_NAMES}, imu_time_offset_s=0.0)
    anchor = AnchorModulation(max_harmonic=1, clock_error_ppm=30.0)
    sc = Scenario(noise_free=True, snr_db_at_1m=60.0, true_calibration=cal, anchor=anchor)
    rpy = np.deg2rad([roll_deg, pitch_deg, yaw_deg])
    p_true = np.array([x, y, z])
    tr = trajectory_static(p_true, rpy)
    f_mods = np.array([anchor.actual_hz("H"), anchor.actual_hz("V")])
    ranges, s, baselines = [], [], []
    for i, name in enumerate(RADAR_NAMES):
        cfg = sc.config_for(name)
        rc = cal.radars[name]
        r_meas, dphi = measure(FrameSynthesizer(sc, tr, name)(cfg, 0, 0.0), cfg, f_mods, i)
        ranges.append(r_meas - rc.range_bias_m)
        s.append(cfg.wavelength_m * np.angle(np.exp(1j * (dphi - rc.rx_phase_offset_rad)))
                 / (2 * np.pi * cfg.rx_spacing_m))
        baselines.append(rc.R_body_from_radar[:, 0])
    # Direction u with b_H·u = s_H, b_V·u = s_V, |u| = 1, in front (frames.md §5.1).
    b1, b2 = baselines
    n = np.cross(b1, b2)
    A = np.array([b1, b2, n])
    u0 = np.linalg.solve(A, [s[0], s[1], 0.0])
    t = np.sqrt(max(0.0, 1 - u0 @ u0)) / np.linalg.norm(n)
    u = u0 + t * n if (u0 + t * n)[1] > 0 else u0 - t * n
    p_anch_df = np.mean(ranges) * u
    R = euler_to_matrix(*rpy)
    p_est = -R @ p_anch_df
    assert np.linalg.norm(p_est - p_true) < 0.01
    assert abs(ranges[0] - np.linalg.norm(p_true)) < 0.003
