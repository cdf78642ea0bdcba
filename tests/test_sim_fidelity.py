"""Receiver and channel effects of the simulator: IF filters, phase noise, the other radar's chirps, multipath.

Each is checked against a computation that does not use the simulator's own code path: the filter against the
analog frequency of every square-wave harmonic, the stationary-phase burst against a brute-force simulation of the
analog filter on a 1 ns grid, crossing instants against hand-solved sweeps, image paths against their geometric
beat frequencies.
"""
import math

import numpy as np
import pytest
from scipy import signal

from mifly.sim import AnchorModulation, FrameSynthesizer, Scatterer, Scenario, simulate_flight, synthesize_if
from mifly.sim.link import pattern_power_gain
from mifly.sim.ifchain import IfChain, residual_phase_noise_std_rad
from mifly.sim.interference import RadarInterference, burst_samples, crossing_bursts
from mifly.sim.multipath import MultipathPlane, mirror_point
from mifly.sim.scenario import REALISTIC_IF_CHAIN, realistic_fidelity
from mifly.sim.synth import sample_times_s
from mifly.sim.trajectory import trajectory_3d, trajectory_static
from radar_hal.config import SPEED_OF_LIGHT_M_S as C, ChirpConfig

CFG = ChirpConfig()
BIN_HZ = CFG.fs_hz / CFG.samples_per_chirp
#: The range whose beat is exactly 2 FFT bins (≈ 1.5 m).
R_2BINS_M = 2 * BIN_HZ * C / (2 * CFG.slope_hz_per_s)


def _h_only_scenario(**kw) -> Scenario:
    # H channel only, 40 kHz = 12 bins; the drone 1.5 m away puts the beat on bin 2, so every harmonic of the
    # square wave lands on its own exact bin (rectangular window, no leakage between them).
    return Scenario(anchor=AnchorModulation(enabled_v=False), noise_free=True, seed=3, **kw)


def _spectrum(scenario: Scenario, position=(0.0, -R_2BINS_M, 0.0)) -> np.ndarray:
    synth = FrameSynthesizer(scenario, trajectory_static(position, duration_s=0.1), "H")
    x = synth.complex_if(CFG, 0, 0.01)  # (R, C, N)
    return np.fft.fft(x[0, 0]) / CFG.samples_per_chirp


def test_if_filter_scales_every_harmonic_by_the_response_at_its_analog_frequency():
    chain = IfChain(highpass_hz=5e3, highpass_order=2, lowpass_hz=80e3, lowpass_order=4)
    plain, filt = _spectrum(_h_only_scenario()), _spectrum(_h_only_scenario(if_chain=chain))
    f_b = 2.0 * R_2BINS_M * CFG.slope_hz_per_s / C
    assert f_b / BIN_HZ == pytest.approx(2.0, abs=1e-9)
    checked = 0
    for n in range(-7, 8, 2):  # odd harmonics (50 % duty), aliased onto the 64 bins
        f_analog = f_b + n * 40e3
        k = int(round(f_analog / BIN_HZ)) % CFG.samples_per_chirp
        expected = chain.response(f_analog)
        assert filt[k] / plain[k] == pytest.approx(expected, rel=1e-3, abs=1e-4)
        checked += 1
    # The third harmonic above Nyquist comes in attenuated: the filter acted before the ADC folded it.
    k3 = int(round((f_b - 120e3) / BIN_HZ)) % 64
    assert abs(filt[k3] / plain[k3]) < 0.5
    assert checked == 8


def test_if_chain_validation_names_the_parameter():
    with pytest.raises(ValueError, match="lowpass_order"):
        IfChain(lowpass_hz=9e4, lowpass_order=0)
    with pytest.raises(ValueError, match="lowpass_hz"):
        IfChain(highpass_hz=5e4, lowpass_hz=1e4)
    with pytest.raises(ValueError, match="lowpass_hz"):
        IfChain().lowpass_impulse_response([0.0])
    with pytest.raises(ValueError, match="interference needs if_chain.lowpass_hz"):
        Scenario(interference=RadarInterference())


def test_phase_noise_residual_has_the_diffusion_variance():
    rng = np.random.default_rng(0)
    t_fast, _ = sample_times_s(CFG, 0.0)
    tx = np.zeros((CFG.chirps_per_frame, CFG.samples_per_chirp, 3))
    rx = np.zeros((1,) + tx.shape)
    s = Scatterer(np.array([0.0, 3.0, 0.0]), 10.0)
    clean = synthesize_if(CFG, t_fast, tx, rx, [s])
    noisy = synthesize_if(CFG, t_fast, tx, rx, [s], phase_noise_linewidth_hz=2e6, rng=rng)
    dphi = np.angle(noisy / clean).ravel()
    expected = residual_phase_noise_std_rad(2e6, 2 * 3.0 / C)
    assert np.std(dphi) == pytest.approx(expected, rel=0.08)
    with pytest.raises(ValueError, match="rng"):
        synthesize_if(CFG, t_fast, tx, rx, [s], phase_noise_linewidth_hz=1.0)


@pytest.mark.parametrize("alpha", [CFG.slope_hz_per_s, 2.67e12, -2.67e12])
def test_crossing_burst_matches_a_brute_force_analog_filter(alpha):
    chain = REALISTIC_IF_CHAIN
    dt, tc = 1e-9, 20e-6
    t = np.arange(0.0, 110e-6, dt)
    x = np.exp(1j * np.pi * alpha * (t - tc) ** 2)
    b, a = signal.butter(chain.lowpass_order, 2 * math.pi * chain.lowpass_hz, "lowpass", analog=True)
    sys = signal.lti(b, a)
    y = signal.lsim(sys, x.real, t)[1] + 1j * signal.lsim(sys, x.imag, t)[1]
    ts = np.arange(25e-6, 100e-6, 1.0 / CFG.fs_hz)
    ref = y[np.rint(ts / dt).astype(int)]
    approx = burst_samples(chain, ts, tc, alpha)
    assert np.linalg.norm(ref - approx) / np.linalg.norm(ref) < 0.05


def test_crossing_instants_are_where_the_sweeps_meet():
    model = RadarInterference(carrier_offset_hz=0.0, ramp_down_fraction=0.5)
    one = ChirpConfig(chirps_per_frame=1)
    # Aggressor chirp starts 250 µs before the victim's: its ramp-down runs 50…150 µs into the victim's up-ramp.
    crossings, tones = crossing_bursts(one, np.array([0.0]), one, np.array([-250e-6]), 0.0, model, 3e5)
    k, B, t_down = one.slope_hz_per_s, one.bandwidth_hz, 100e-6
    # k t = B − (B / t_down) (t − 50 µs)  →  t = (B + B · 50 µs / t_down) / (k + B / t_down)
    t_expected = (B + B * 50e-6 / t_down) / (k + B / t_down)
    assert tones == []
    assert len(crossings) == 1
    c, t_c, alpha = crossings[0]
    assert c == 0 and t_c == pytest.approx(t_expected, abs=1e-12) and alpha == pytest.approx(k + B / t_down)
    # Parallel ramps 0.1 µs apart: a steady tone at k · 0.1 µs for the overlap.
    _, tones = crossing_bursts(one, np.array([0.0]), one, np.array([0.1e-6]), 0.0, model, 3e5)
    assert len(tones) == 1 and tones[0][3] == pytest.approx(k * 0.1e-6)
    # An aggressor frame far away in time contributes nothing.
    assert crossing_bursts(one, np.array([0.0]), one, np.array([0.05]), 0.0, model, 3e5) == ([], [])


def _interference_pair(**kw):
    base = Scenario(seed=5, if_chain=REALISTIC_IF_CHAIN, **kw)
    traj = trajectory_static((0.2, -2.0, 0.1), duration_s=0.1)
    on = FrameSynthesizer(base.with_(interference=RadarInterference()), traj, "H")
    off = FrameSynthesizer(base, traj, "H")
    return on, off


def test_other_radar_only_where_its_frames_overlap():
    on, off = _interference_pair()
    t0 = 0.02
    on.set_other_radar(np.array([t0 + 0.5]))  # the other radar's frame long after this one
    assert np.array_equal(on.complex_if(CFG, 0, t0), off.complex_if(CFG, 0, t0))
    on.set_other_radar(np.array([t0 + 0.3e-3]))  # overlapping: bursts appear
    diff = on.complex_if(CFG, 0, t0) - off.complex_if(CFG, 0, t0)
    per_sample = np.abs(diff[0]).ravel()
    assert per_sample.max() > 0.0
    # Bursts, not a tone: most samples untouched, the energy in a few.
    assert np.mean(per_sample > 1e-3 * per_sample.max()) < 0.5


def test_direct_coupling_burst_energy_follows_the_link_amplitude():
    on, off = _interference_pair()
    model = RadarInterference(via_anchor=False, direct_coupling_db=40.0)
    on = FrameSynthesizer(on.scenario.with_(interference=model), on.trajectory, "H")
    t0 = 0.02
    on.set_other_radar(np.array([t0 + 0.3e-3]))
    diff = on.complex_if(CFG, 0, t0) - off.complex_if(CFG, 0, t0)
    t_abs = sample_times_s(CFG, t0)[1]
    crossings, _ = crossing_bursts(CFG, t_abs[:, 0], CFG, np.array([t0 + 0.3e-3]), 0.0, model, 3 * 90e3)
    assert crossings
    a = on.scenario.noise_rms_codes * math.sqrt(10 ** 4.0 / 64)
    for c, t_c, alpha in crossings[:3]:
        unit = burst_samples(REALISTIC_IF_CHAIN, t_abs[c], t_c, alpha)
        # Each crossing has its own random carrier phase; compare magnitudes where this burst dominates.
        k = int(np.argmax(np.abs(unit)))
        assert abs(diff[0, c, k]) == pytest.approx(a * abs(unit[k]), rel=0.35)


def test_mirror_image_and_plane_validation():
    p = mirror_point([0.0, -2.0, 0.5], [0.0, 0.0, -1.0], [0.0, 0.0, 1.0])
    assert np.allclose(p, [0.0, -2.0, -2.5])
    with pytest.raises(ValueError, match="normal"):
        MultipathPlane(normal=(0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="reflection_loss_db"):
        MultipathPlane(reflection_loss_db=-1.0)


def test_floor_reflection_adds_the_image_paths_at_their_geometric_beats():
    h = 1.5
    plane = MultipathPlane(point_m=(0.0, 0.0, -h), normal=(0.0, 0.0, 1.0), reflection_loss_db=3.0)
    direct = _h_only_scenario()
    floor = _h_only_scenario(multipath=(plane,))
    pos = (0.0, -1.5, 0.0)
    synth_d = FrameSynthesizer(direct, trajectory_static(pos, duration_s=0.1), "H")
    synth_f = FrameSynthesizer(floor, trajectory_static(pos, duration_s=0.1), "H")
    extra = (synth_f.complex_if(CFG, 0, 0.01) - synth_d.complex_if(CFG, 0, 0.01))[0, 0]
    r = 1.5
    r_img = math.hypot(1.5, 2 * h)
    t = np.arange(CFG.samples_per_chirp) / CFG.fs_hz
    # Least-squares fit of every harmonic (the DC term included) on the two image delays — nothing else.
    cols = []
    for path in (r + r_img, 2 * r_img):
        f_b = CFG.slope_hz_per_s * path / C
        cols += [np.exp(2j * np.pi * (f_b + n * synth_d.anchor.actual_hz("H")) * t) for n in range(-7, 8)]
    A = np.stack(cols, axis=1)
    coef, *_ = np.linalg.lstsq(A, extra, rcond=None)
    resid = np.linalg.norm(A @ coef - extra) / np.linalg.norm(extra)
    assert resid < 0.02
    # Two one-bounce paths vs one two-bounce path: each bounce −3 dB, each leg 1/length and both antennas'
    # patterns along it (the image leg arrives 63° below boresight at the radar and at the anchor).
    one_bounce, two_bounce = abs(coef[6]), abs(coef[15 + 6])
    g = 10 ** (-3 / 20)
    cos_img = 1.5 / r_img
    leg = 1.0 / r
    leg_img = math.sqrt(pattern_power_gain(cos_img, floor.radar_beamwidth_deg)
                        * pattern_power_gain(cos_img, floor.anchor_beamwidth_deg)) / r_img
    assert one_bounce / two_bounce == pytest.approx((2 * g * leg * leg_img) / (g * g * leg_img ** 2), rel=0.05)
    # A lossless-enough plane with 200 dB loss changes nothing measurable.
    faint = _h_only_scenario(multipath=(MultipathPlane(point_m=(0, 0, -h), reflection_loss_db=200.0),))
    synth_x = FrameSynthesizer(faint, trajectory_static(pos, duration_s=0.1), "H")
    assert np.allclose(synth_x.complex_if(CFG, 0, 0.01), synth_d.complex_if(CFG, 0, 0.01), atol=1e-6)


def test_realistic_flight_is_deterministic_and_stays_in_adc_range():
    sc = realistic_fidelity(Scenario(seed=2))
    tr = trajectory_3d(2, duration_s=0.5)
    a, b = simulate_flight(sc, tr), simulate_flight(sc, tr)
    for name in ("H", "V"):
        assert all(np.array_equal(x.codes, y.codes) for x, y in zip(a.frames[name], b.frames[name]))
        codes = np.stack([f.codes for f in a.frames[name]])
        assert codes.min() > 0 and codes.max() < 4095
