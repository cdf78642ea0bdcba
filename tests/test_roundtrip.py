"""Acceptance: pose → noise-free simulated frames (full 12-bit path) → our localizer → pose, within 1 mm / 0.05°.

The simulator applies a realistic calibration (RX phase offsets, range biases, mounting misalignment, lever arms,
anchor clock error); the localizer is given that same calibration, as the demo does.
"""
import numpy as np
from hypothesis import given, settings, strategies as st

from mifly.core.frames import angle_error, matrix_to_euler
from mifly.core.imu import ImuLog
from mifly.core.localizer import Localizer, LocalizerConfig, PoseFix
from mifly.sim import AnchorModulation, FrameSynthesizer, Scenario, realistic_calibration, trajectory_static
from radar_hal.frame import RadarFrame

DEG = np.pi / 180


@settings(max_examples=25, deadline=None)
@given(x=st.floats(-0.8, 0.8), y=st.floats(-3.0, -1.5), z=st.floats(-0.6, 0.6),
       roll=st.floats(-5, 5), pitch=st.floats(-5, 5), yaw=st.floats(-20, 20), cal_seed=st.integers(0, 1000))
def test_pose_round_trips_through_noise_free_frames(x, y, z, roll, pitch, yaw, cal_seed):
    p_true = np.array([x, y, z])
    rpy = np.array([roll, pitch, yaw]) * DEG
    cal = realistic_calibration(cal_seed)
    anchor = AnchorModulation(clock_error_ppm=30.0)
    sc = Scenario(noise_free=True, snr_db_at_1m=66.0, true_calibration=cal, anchor=anchor)
    tr = trajectory_static(p_true, rpy, duration_s=1.0)
    frames = {}
    for name in ("H", "V"):
        cfg = sc.config_for(name)
        frames[name] = RadarFrame(0, 0.1 + cfg.frame_duration_s / 2, FrameSynthesizer(sc, tr, name)(cfg, 0, 0.1))
    imu = ImuLog(np.array([0.0, 1.0]), np.tile(rpy, (2, 1)))
    loc = Localizer({"H": sc.radar, "V": sc.radar}, {"H": anchor.f_h_hz, "V": anchor.f_v_hz}, cal, LocalizerConfig())
    fix = loc.fix(frames["H"], frames["V"], imu)
    assert isinstance(fix, PoseFix), fix.reason
    assert np.linalg.norm(fix.position_m - p_true) < 1e-3
    for got, want in zip(matrix_to_euler(fix.R_df_a), rpy):
        assert angle_error(got, want) < 0.05 * DEG
