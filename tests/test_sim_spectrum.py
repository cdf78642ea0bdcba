"""Spectral physics of the simulator: sideband placement, harmonics, SNR, RX phase, polarization, Doppler."""
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from mifly.core.frames import euler_to_matrix
from mifly.core.calibration_record import Calibration, RadarCalibration
from mifly.sim import (AnchorModulation, FrameSynthesizer, Scenario, trajectory_linear, trajectory_static)
from radar_hal.config import SPEED_OF_LIGHT_M_S as C
from radar_hal.frame import RadarFrame

CFG = Scenario().radar
FS = CFG.fs_hz
N = CFG.samples_per_chirp


def wrap_hz(f):
    return (np.asarray(f) + FS / 2) % FS - FS / 2


def tone_fit(x, freqs_hz):
    """Least-squares complex amplitudes of tones at known frequencies: x (..., N) → (..., K), residual σ²."""
    n = np.arange(x.shape[-1])
    E = np.exp(2j * np.pi * np.outer(n, wrap_hz(freqs_hz)) / FS)
    flat = x.reshape(-1, x.shape[-1]).T
    amp, *_ = np.linalg.lstsq(E, flat, rcond=None)
    res = flat - E @ amp
    sigma2 = np.sum(np.abs(res) ** 2, axis=0) / (x.shape[-1] - len(freqs_hz))
    return amp.T.reshape(x.shape[:-1] + (len(freqs_hz),)), sigma2.reshape(x.shape[:-1])


def iq(codes):
    return RadarFrame(0, 0.0, codes).iq() - 2048.0 * (1 + 1j)  # (rx, chirps, samples)


def beat_hz(r_m):
    return 2 * CFG.slope_hz_per_s * r_m / C


def quiet(**kw):
    """Noise-free, clutter-free world with a strong anchor (quantization negligible); only what a test asks for."""
    base = dict(noise_free=True, snr_db_at_1m=60.0)
    base.update(kw)
    return Scenario(**base)


def synth(scenario, position, rpy=(0, 0, 0), radar="H", frame=0, t=0.05):
    return iq(FrameSynthesizer(scenario, trajectory_static(position, rpy), radar)(CFG, frame, t))


@pytest.mark.parametrize("radar,f_own", [("H", 40e3), ("V", 66e3)])
def test_sidebands_sit_at_beat_plus_minus_own_modulation(radar, f_own):
    r = 2.0
    x = synth(quiet(), (0, -r, 0), radar=radar)[0, 3]
    pad = 16 * N
    spec = np.abs(np.fft.fft(x, pad))
    f = np.fft.fftfreq(pad, 1 / FS)
    fb = beat_hz(r)
    peaks = [i for i in range(pad) if spec[i] > spec[i - 1] and spec[i] > spec[(i + 1) % pad]
             and abs(wrap_hz(f[i] - fb)) > 2 * FS / N]
    top2 = sorted(sorted(peaks, key=lambda i: -spec[i])[:2], key=lambda i: f[i])
    assert f[top2[0]] == pytest.approx(fb - f_own, abs=0.1 * FS / N)
    assert f[top2[1]] == pytest.approx(fb + f_own, abs=0.1 * FS / N)


@pytest.mark.parametrize("duty", [0.5, 0.3])
def test_harmonics_and_dc_residue_follow_the_fourier_series(duty):
    M = 7
    sc = quiet(anchor=AnchorModulation(duty_h=duty, enabled_v=False, max_harmonic=M))
    r = 2.0
    x = synth(sc, (0, -r, 0))
    n = np.arange(-M, M + 1)
    amp, _ = tone_fit(x, beat_hz(r) + n * 40e3)
    mag = np.abs(amp).mean(axis=(0, 1))
    expected = np.where(n == 0, duty, np.abs(np.sin(np.pi * n * duty)) / (np.pi * np.maximum(np.abs(n), 1)))
    ratio = mag / mag[n == 1]
    want = expected / expected[n == 1]
    assert np.allclose(ratio, want, atol=0.01)
    if duty == 0.5:
        assert np.all(ratio[(n % 2 == 0) & (n != 0)] < 0.01)
    else:
        assert ratio[n == 2][0] == pytest.approx(np.sin(0.6 * np.pi) / (2 * np.sin(0.3 * np.pi)), rel=0.02)


def test_anchor_clock_error_shifts_sidebands_but_not_their_mean():
    ppm = 1000.0
    sc = quiet(anchor=AnchorModulation(enabled_v=False, clock_error_ppm=ppm, max_harmonic=1))
    r = 2.3
    x = synth(sc, (0, -r, 0))
    f_true = 40e3 * (1 + ppm * 1e-6)
    _, s_true = tone_fit(x, beat_hz(r) + np.array([-1, 0, 1]) * f_true)
    _, s_nominal = tone_fit(x, beat_hz(r) + np.array([-1, 0, 1]) * 40e3)
    assert s_true.mean() < 0.3 and s_nominal.mean() > 5 * s_true.mean()


def test_post_fft_snr_of_copol_sideband_at_1m_matches_definition():
    sc = Scenario(snr_db_at_1m=30.0, noise_rms_codes=3.0, clutter=(), leakage_db=-50.0,
                  dc_offset_codes={"H": np.zeros((2, 2)), "V": np.zeros((2, 2))}, iq_gain_imbalance=0.0,
                  iq_phase_imbalance_rad=0.0, anchor=AnchorModulation(enabled_v=False, max_harmonic=3), seed=4)
    synth_h = FrameSynthesizer(sc, trajectory_static((0, -1.0, 0)), "H")
    x = np.stack([iq(synth_h(CFG, k, 0.05 + 0.02 * k)) for k in range(6)])
    n = np.arange(-3, 4)
    amp, sigma2 = tone_fit(x, beat_hz(1.0) + n * 40e3)
    s2 = sigma2.mean()
    for side in (-1, 1):
        a2 = np.mean(np.abs(amp[..., n == side]) ** 2) - s2 / N
        eta_db = 10 * np.log10(N * a2 / s2)
        assert eta_db == pytest.approx(30.0, abs=0.7)


def test_link_budget_falls_40_log_r_and_with_occlusion():
    sc = quiet(anchor=AnchorModulation(enabled_v=False, max_harmonic=1))
    freqs = lambda r: beat_hz(r) + np.array([-1, 0, 1]) * 40e3  # noqa: E731
    a1 = np.abs(tone_fit(synth(sc, (0, -1.0, 0)), freqs(1.0))[0][..., 2]).mean()
    a2 = np.abs(tone_fit(synth(sc, (0, -2.0, 0)), freqs(2.0))[0][..., 2]).mean()
    a_occ = np.abs(tone_fit(synth(sc.with_(occlusion_db=3.0), (0, -2.0, 0)), freqs(2.0))[0][..., 2]).mean()
    assert 20 * np.log10(a1 / a2) == pytest.approx(40 * np.log10(2.0), abs=0.1)
    assert 20 * np.log10(a2 / a_occ) == pytest.approx(6.0, abs=0.1)


@settings(max_examples=20, deadline=None)
@given(st.floats(-40, 40), st.floats(-3.0, 3.0), st.sampled_from(["H", "V"]))
def test_rx_phase_difference_is_geometric_plus_offset(angle_deg, delta, radar):
    r = 2.0
    a = np.deg2rad(angle_deg)
    # Identity attitude: H's baseline is body x (azimuth), V's is body z (elevation).
    pos = (-r * np.sin(a), -r * np.cos(a), 0.0) if radar == "H" else (0.0, -r * np.cos(a), -r * np.sin(a))
    cal = Calibration(radars={"H": RadarCalibration.nominal("H"), "V": RadarCalibration.nominal("V")})
    cal.radars[radar] = RadarCalibration(**{**cal.radars[radar].to_dict(), "rx_phase_offset_rad": delta})
    sc = quiet(true_calibration=cal, anchor=AnchorModulation(max_harmonic=1, enabled_v=radar == "V",
                                                             enabled_h=radar == "H"))
    f_mod = 40e3 if radar == "H" else 66e3
    amp, _ = tone_fit(synth(sc, pos, radar=radar), beat_hz(r) + np.array([-1, 0, 1]) * f_mod)
    dphi = np.angle(np.mean(amp[0, :, 2] * np.conj(amp[1, :, 2])))
    want = 2 * np.pi * CFG.rx_spacing_m * np.sin(a) / CFG.wavelength_m + delta
    assert abs(np.angle(np.exp(1j * (dphi - want)))) < 0.01


def test_anchor_towards_plus_x_r_gives_positive_phase_difference():
    sc = quiet(anchor=AnchorModulation(max_harmonic=1, enabled_v=False))
    amp, _ = tone_fit(synth(sc, (-0.8, -2.0, 0)), beat_hz(np.hypot(0.8, 2.0)) + np.array([-1, 0, 1]) * 40e3)
    assert np.angle(np.mean(amp[0, :, 0] * np.conj(amp[1, :, 0]))) > 0.5


@pytest.mark.parametrize("iso_db", [20.0, 25.0])
def test_polarization_roll_90_swaps_channels_and_isolation_sets_cross_pol(iso_db):
    sc = quiet(cross_pol_isolation_db=iso_db, anchor=AnchorModulation(max_harmonic=1))
    r = 2.0
    freqs = beat_hz(r) + np.array([-40e3, 40e3, -66e3, 66e3, 0.0])

    def ratio_db(roll):
        amp, _ = tone_fit(synth(sc, (0, -r, 0), rpy=(roll, 0, 0), radar="H"), freqs)
        m = np.abs(amp).mean(axis=(0, 1))
        return 20 * np.log10(m[2:4].mean() / m[0:2].mean())  # V channel relative to H channel

    assert ratio_db(0.0) == pytest.approx(-iso_db, abs=0.1)
    assert ratio_db(np.pi / 2) == pytest.approx(+iso_db, abs=0.1)
    assert ratio_db(np.pi / 4) == pytest.approx(0.0, abs=0.1)


def _fit_beat(x, f_mod, lo, hi):
    """Common offset of the {f_b, f_b ± f_mod} tones minimizing the residual (grid + refinement), Hz."""
    best = None
    for f in np.linspace(lo, hi, 121):
        s = tone_fit(x, f + np.array([-1, 0, 1]) * f_mod)[1].mean()
        best = (s, f) if best is None or s < best[0] else best
    step = (hi - lo) / 120
    grid = np.linspace(best[1] - step, best[1] + step, 81)
    return grid[np.argmin([tone_fit(x, f + np.array([-1, 0, 1]) * f_mod)[1].mean() for f in grid])]


def test_radial_velocity_shifts_sideband_by_doppler():
    v = 2.0
    sc = quiet(anchor=AnchorModulation(max_harmonic=1, enabled_v=False))
    r0, t0 = 2.0, 0.05
    moving = FrameSynthesizer(sc, trajectory_linear((0, -r0, 0), (0, -v, 0)), "H")
    x_move = iq(moving(CFG, 0, t0))[:, :1]
    # Range at the chirp's middle sample, for the static reference.
    r_mid = r0 + v * (t0 + (N // 2) / FS)
    x_static = synth(sc, (0, -r_mid, 0), t=t0)[:, :1]
    fb = beat_hz(r_mid)
    f_move = _fit_beat(x_move, 40e3, fb - 1500, fb + 1500)
    f_static = _fit_beat(x_static, 40e3, fb - 1500, fb + 1500)
    assert f_move - f_static == pytest.approx(2 * v * CFG.f_lower_hz / C, rel=0.03)


def test_modulation_and_doppler_phase_continue_across_chirps():
    # 41 kHz over a 500 µs chirp period is 20.5 cycles: the sideband phase must step by π + Doppler per chirp.
    v = 0.5
    sc = quiet(anchor=AnchorModulation(f_h_hz=41e3, max_harmonic=1, enabled_v=False))
    x = iq(FrameSynthesizer(sc, trajectory_linear((0, -2.0, 0), (0, -v, 0)), "H")(CFG, 0, 0.0))
    amp, _ = tone_fit(x[0], beat_hz(2.0) + np.array([-1, 0, 1]) * 41e3)
    step = np.angle(amp[1:, 2] * np.conj(amp[:-1, 2]))
    f_d = 2 * v * CFG.f_lower_hz / C
    want = np.angle(np.exp(2j * np.pi * (41e3 + f_d) * CFG.chirp_period_s))
    assert np.allclose(np.angle(np.exp(1j * (step - want))), 0, atol=0.02)


def test_iq_sign_minus_one_conjugates_the_spectrum():
    sc = quiet()
    plus = synth(sc, (0.3, -2.0, 0.1))
    minus = synth(sc.with_(iq_sign=-1), (0.3, -2.0, 0.1))
    assert np.max(np.abs(minus - np.conj(plus))) <= 1.5


def test_misalignment_lever_arm_and_range_bias_are_applied():
    R_mis = euler_to_matrix(0.0, 0.0, np.deg2rad(4.0))  # radar turned 4° left about body z
    cal = Calibration(radars={"H": RadarCalibration(rx_phase_offset_rad=0.0, range_bias_m=0.15,
                                                    R_body_from_radar=R_mis, lever_arm_m=(0.0, 0.1, 0.0)),
                              "V": RadarCalibration.nominal("V")})
    sc = quiet(true_calibration=cal, anchor=AnchorModulation(max_harmonic=1, enabled_v=False))
    x = synth(sc, (0, -2.0, 0))
    r_meas_expected = 2.0 - 0.1 + 0.15
    fb = _fit_beat(x, 40e3, beat_hz(r_meas_expected) - 1500, beat_hz(r_meas_expected) + 1500)
    assert C * fb / (2 * CFG.slope_hz_per_s) == pytest.approx(r_meas_expected, abs=0.004)
    amp, _ = tone_fit(x, fb + np.array([-1, 0, 1]) * 40e3)
    s = np.angle(np.mean(amp[0, :, 2] * np.conj(amp[1, :, 2]))) * CFG.wavelength_m / (2 * np.pi * CFG.rx_spacing_m)
    # Anchor straight ahead in the body; the radar is turned 4° left, so the anchor sits 4° towards its +x_r.
    assert s == pytest.approx(np.sin(np.deg2rad(4.0)), abs=0.003)


@pytest.mark.parametrize("duty", [0.5, 0.2, 0.7])
def test_fourier_series_converges_to_the_switch_state(duty):
    from mifly.sim.anchor import modulation_waveform, square_wave

    t = np.linspace(0, 3e-4, 4001)
    f, t0 = 40e3, 3.1e-6
    m = modulation_waveform(t, f, duty, t0, 99)
    ideal = square_wave(t, f, duty, t0)
    frac = np.mod((t - t0) * f, 1.0)
    away = (np.minimum(np.abs(frac - duty), np.minimum(frac, 1 - frac)) > 0.03)
    assert np.max(np.abs(m.imag)) < 1e-9
    assert np.max(np.abs(m.real[away] - ideal[away])) < 0.06
    assert ideal.mean() == pytest.approx(duty, abs=0.01)
