"""ADC path, determinism, run-time config/anchor changes, and input validation of the simulator."""
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from mifly.sim import (AnchorModulation, FrameSynthesizer, ImuModel, Scenario, adc_quantize, trajectory_1d,
                       trajectory_static)
from radar_hal.config import SPEED_OF_LIGHT_M_S as C, ChirpConfig
from radar_hal.frame import RadarFrame

CFG = ChirpConfig()


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(-3000, 3000), min_size=8, max_size=8), st.floats(-20, 20), st.floats(-20, 20))
def test_adc_rounds_offsets_and_clips(values, dc_i, dc_q):
    v = np.asarray(values).reshape(1, 1, 4, 2)
    x = (v[..., 0] + 1j * v[..., 1])  # (R=1, C=1, N=4)
    codes = adc_quantize(x, [[dc_i, dc_q]])
    assert codes.dtype == np.uint16 and codes.shape == (1, 1, 2, 4)
    want_i = np.clip(np.rint(2048 + dc_i + x.real), 0, 4095)
    want_q = np.clip(np.rint(2048 + dc_q + x.imag), 0, 4095)
    assert np.array_equal(codes[0, 0, 0], want_i[0, 0]) and np.array_equal(codes[0, 0, 1], want_q[0, 0])


def test_iq_imbalance_only_touches_q():
    x = np.full((1, 1, 3), 100.0 + 0.0j)
    codes = adc_quantize(x, 0.0, gain_imbalance=0.1, phase_imbalance_rad=np.deg2rad(10.0))
    assert np.all(codes[0, 0, 0] == 2148)
    assert np.all(codes[0, 0, 1] == np.rint(2048 + 1.1 * 100 * np.sin(np.deg2rad(10.0))))


def test_strong_echo_clips_at_full_scale():
    sc = Scenario(snr_db_at_1m=80.0, noise_free=True)
    codes = FrameSynthesizer(sc, trajectory_static((0, -0.5, 0)), "H")(CFG, 0, 0.0)
    assert codes.min() == 0 and codes.max() == 4095


def test_default_frame_uses_a_small_part_of_the_adc_range():
    codes = FrameSynthesizer(Scenario(), trajectory_static((0, -2.0, 0)), "H")(CFG, 0, 0.0)
    assert 1800 < codes.min() and codes.max() < 2300
    assert 2048 - 40 < np.median(codes[:, :, 0]) < 2048 + 40


def test_frames_are_deterministic_for_seed_and_frame_number():
    tr = trajectory_1d(1, duration_s=2.0)
    a = FrameSynthesizer(Scenario(seed=7), tr, "V")
    b = FrameSynthesizer(Scenario(seed=7), tr, "V")
    first = [a(CFG, k, 0.1 + 0.02 * k) for k in (3, 5)]
    second = [b(CFG, k, 0.1 + 0.02 * k) for k in (5, 3)][::-1]  # order of calls does not matter
    assert all(np.array_equal(x, y) for x, y in zip(first, second))
    other = FrameSynthesizer(Scenario(seed=8), tr, "V")(CFG, 3, 0.16)
    assert not np.array_equal(other, first[0])
    assert not np.array_equal(a(CFG, 4, 0.16), first[0])  # a different frame number → different noise


def test_radars_get_independent_noise():
    sc = Scenario(seed=3, clutter=(), leakage_db=-50.0)
    tr = trajectory_static((0, -2.0, 0))
    h = FrameSynthesizer(sc, tr, "H").complex_if(CFG, 0, 0.0)
    v = FrameSynthesizer(sc, tr, "V").complex_if(CFG, 0, 0.0)
    nf = sc.with_(noise_free=True)
    wh = h - FrameSynthesizer(nf, tr, "H").complex_if(CFG, 0, 0.0)
    wv = v - FrameSynthesizer(nf, tr, "V").complex_if(CFG, 0, 0.0)
    assert abs(np.vdot(wh.ravel(), wv.ravel())) / np.linalg.norm(wh) / np.linalg.norm(wv) < 0.1


@pytest.mark.parametrize("cfg", [ChirpConfig(samples_per_chirp=128, chirps_per_frame=4),
                                 ChirpConfig(samples_per_chirp=32, chirps_per_frame=1, num_rx=1),
                                 ChirpConfig(f_lower_hz=24.05e9, f_upper_hz=24.15e9, ramp_time_s=150e-6)])
def test_synthesizer_honours_the_current_chirp_config(cfg):
    sc = Scenario(noise_free=True, snr_db_at_1m=60.0, anchor=AnchorModulation(enabled_v=False, max_harmonic=1))
    r = 2.5
    codes = FrameSynthesizer(sc, trajectory_static((0, -r, 0)), "H")(cfg, 9, 1.0)
    assert codes.shape == (cfg.chirps_per_frame, cfg.num_rx, 2, cfg.samples_per_chirp)
    x = RadarFrame(9, 0.0, codes).iq()[0, 0] - 2048 * (1 + 1j)
    pad = 32 * cfg.samples_per_chirp
    f = np.fft.fftfreq(pad, 1 / cfg.fs_hz)
    spec = np.abs(np.fft.fft(x, pad))
    fb = 2 * cfg.slope_hz_per_s * r / C
    near = np.abs(f - (fb + 40e3)) < 1.5 * cfg.bin_hz
    assert abs(f[near][np.argmax(spec[near])] - (fb + 40e3)) < 0.1 * cfg.bin_hz


def test_set_anchor_moves_the_sidebands():
    sc = Scenario(noise_free=True, snr_db_at_1m=60.0, anchor=AnchorModulation(enabled_v=False, max_harmonic=1))
    synth = FrameSynthesizer(sc, trajectory_static((0, -2.0, 0)), "H")
    fb = 2 * CFG.slope_hz_per_s * 2.0 / C

    def peak_near(f0):
        x = RadarFrame(0, 0.0, synth(CFG, 0, 0.0)).iq()[0, 0] - 2048 * (1 + 1j)
        f = np.fft.fftfreq(2048, 1 / CFG.fs_hz)
        spec = np.abs(np.fft.fft(x, 2048))
        near = np.abs(f - f0) < 0.5 * CFG.bin_hz
        return spec[near].max()

    assert peak_near(fb + 50e3) < 0.2 * peak_near(fb + 40e3)
    synth.set_anchor(AnchorModulation(f_h_hz=50e3, enabled_v=False, max_harmonic=1))
    assert peak_near(fb + 40e3) < 0.2 * peak_near(fb + 50e3)


@pytest.mark.parametrize("make,param", [
    (lambda: Scenario(snr_db_at_1m=float("nan")), "snr_db_at_1m"),
    (lambda: Scenario(occlusion_db=-1.0), "occlusion_db"),
    (lambda: Scenario(iq_sign=0), "iq_sign"),
    (lambda: Scenario(frame_period_s={"H": 0.002, "V": 0.02}), "frame_period_s"),
    (lambda: Scenario(frame_period_s={"H": 0.02}), "frame_period_s"),
    (lambda: Scenario(clock_drift_ppm={"H": 0.0, "V": float("inf")}), "clock_drift_ppm"),
    (lambda: Scenario(dc_offset_codes={"H": [1, 2], "V": [[0, 0], [0, 0]]}), "dc_offset_codes"),
    (lambda: Scenario(seed=-1), "seed"),
    (lambda: AnchorModulation(duty_h=1.0), "duty_h"),
    (lambda: AnchorModulation(f_v_hz=0.0), "f_v_hz"),
    (lambda: AnchorModulation(max_harmonic=0), "max_harmonic"),
    (lambda: ImuModel(rate_hz=0.0), "rate_hz"),
    (lambda: FrameSynthesizer(Scenario(), trajectory_static((0, -2, 0)), "X"), "radar"),
    (lambda: FrameSynthesizer(Scenario(), trajectory_static((0, -2, 0)), "H")(CFG, -1, 0.0), "frame_number"),
    (lambda: FrameSynthesizer(Scenario(), trajectory_static((0, -2, 0)), "H")(CFG, 0, float("nan")), "t_s"),
    (lambda: trajectory_static((0, -2)), "center_m"),
    (lambda: trajectory_static((0, -2, 0)).pose([0.0, float("nan")]), "t_s"),
    (lambda: trajectory_1d(seed=-3), "seed"),
    (lambda: trajectory_1d(duration_s=0.0), "duration_s"),
])
def test_bad_input_raises_value_error_naming_the_parameter(make, param):
    with pytest.raises(ValueError, match=param):
        make()
