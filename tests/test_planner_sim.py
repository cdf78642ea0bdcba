"""Property: any plan the planner outputs works when all its anchors are simulated together.

The IF model here is written from first principles, independently of the planner's Fourier bookkeeping: each
anchor channel multiplies its echo by a sampled {0,1} square wave (so every harmonic, of any order, aliases as
the ADC makes it), both radars see every channel (the cross-polarized one weaker), static clutter and DC
leakage sit on the positive half (iq_sign = +1), and complex noise is added. Each radar measures the channel of
its own polarization; the cross-polarized copies (0.2…1 of the co-polarized level) are interference. For every
anchor, radar and used sideband, the strongest peak in the sideband's search window (its planned band, no
extra margin) must be that anchor's own tone within half a bin of the expected frequency, and nothing else
(other anchors, any harmonic, clutter, noise) may reach 3/4 of its level anywhere in the window. The spectrum
is an unwindowed, zero-padded FFT: the 1-bin guard assumes the rectangular window's main lobe.
"""
import numpy as np
from hypothesis import HealthCheck, assume, given, settings, strategies as st

from anchor_fw.planner import PlanError, plan
from radar_hal.config import SPEED_OF_LIGHT_M_S, ChirpConfig

ZERO_PAD = 8


def square_wave(t_s, f_hz, duty, phase_cycles):
    """The ideal {0, 1} switch state, sampled: every harmonic aliases as the ADC makes it."""
    return (np.mod(f_hz * t_s + phase_cycles, 1.0) < duty).astype(float)


def tone_model_sources(cfg, chans, clutter, rng):
    """Per-source complex IF of one chirp, (N,) each: sampled square waves times the echo tone.

    chans: (f_mod_hz, duty, range_m, amplitude); clutter: (range_m, amplitude). Phases are random.
    """
    t = np.arange(cfg.samples_per_chirp) / cfg.fs_hz
    k = cfg.slope_hz_per_s
    out = []
    for f_mod, duty, r, amp in chans:
        fb = 2 * k * r / SPEED_OF_LIGHT_M_S
        out.append(amp * square_wave(t, f_mod, duty, rng.uniform()) * np.exp(2j * np.pi * (fb * t + rng.uniform())))
    for r, amp in clutter:
        fb = 2 * k * r / SPEED_OF_LIGHT_M_S
        out.append(amp * np.exp(2j * np.pi * (fb * t + rng.uniform())))
    return out


def spectrum(cfg, x):
    """|FFT| zero-padded, amplitude-normalised (a tone of amplitude a peaks at ≈a), and its frequencies."""
    nfft = ZERO_PAD * len(x)
    s = np.abs(np.fft.fft(x, nfft)) / len(x)
    f = np.fft.fftfreq(nfft, 1.0 / cfg.fs_hz)
    return f, s


def wrap(f, fs):
    return (f + fs / 2) % fs - fs / 2


def window_mask(freqs, lo, width, fs):
    return wrap(freqs - lo, fs) % fs <= width


def run_scene(p, rng, sources=tone_model_sources, cross_pol=None):
    """Simulate all of plan ``p``'s anchors together for both radars and check every co-polarized used sideband.

    ``sources(cfg, chans, clutter, rng)`` returns one complex IF array per channel then per clutter point;
    ``cross_pol(rng)`` draws (co, cross) amplitude factors per anchor (default: co 1, cross 0.2…1).
    """
    cfg = p.radar
    fs = cfg.fs_hz
    beta = cfg.beat_hz_per_m
    bin_hz = cfg.bin_hz
    s = p.iq_sign
    ranges = rng.uniform(p.min_range_m, p.max_range_m, size=len(p.anchors))
    pol_amp = [(1.0, rng.uniform(0.2, 1.0)) if cross_pol is None else cross_pol(rng) for _ in p.anchors]
    clutter = [(0.0, 0.3)] + [(rng.uniform(0.0, p.clutter_range_m), rng.uniform(0.05, 0.3)) for _ in range(3)]
    used = (1, -1) if p.sidebands == "both" else (-1,)
    for radar_pol in "HV":
        chans, meta = [], []
        for a, r, (co, cross) in zip(p.anchors, ranges, pol_amp):
            for pol, f in (("H", a.f_h_hz), ("V", a.f_v_hz)):
                chans.append((f, p.duty, r, co if pol == radar_pol else cross))
                meta.append((a.id, pol))
        src = sources(cfg, chans, clutter, rng)
        noise = 0.01 * (rng.standard_normal(src[0].shape) + 1j * rng.standard_normal(src[0].shape)) / np.sqrt(2)
        full = np.sum(src, axis=0) + noise
        freqs, s_full = spectrum(cfg, full)
        for i, ((aid, pol), (f, _, r, amp)) in enumerate(zip(meta, chans)):
            if pol != radar_pol:       # a radar measures its own polarization; the cross-polarized copy interferes
                continue
            _, s_rest = spectrum(cfg, full - src[i])
            for n in used:
                ends = (s * (n * f + beta * p.min_range_m), s * (n * f + beta * p.max_range_m))
                win = window_mask(freqs, min(ends), abs(ends[1] - ends[0]), fs)
                k = np.flatnonzero(win)[np.argmax(s_full[win])]
                expected = wrap(s * (n * f + beta * r), fs)
                err_bins = abs(wrap(freqs[k] - expected, fs)) / bin_hz
                assert err_bins <= 0.5, (aid, pol, radar_pol, n, freqs[k], expected)
                own_peak = s_full[k]
                assert own_peak > 0.5 * amp / np.pi, (aid, pol, radar_pol, n, own_peak)
                # nothing but this channel is as strong anywhere in its window
                assert s_rest[win].max() < 0.75 * own_peak, (aid, pol, radar_pol, n, s_rest[win].max(), own_peak)


@settings(max_examples=40, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.filter_too_much])
@given(n_anchors=st.integers(1, 3),
       max_range_m=st.floats(1.0, 10.0),
       samples=st.sampled_from([64, 128, 256]),
       grid_hz=st.sampled_from([None, 1000.0, 2000.0, 5000.0]),
       sidebands=st.sampled_from(["both", "clean"]),
       seed=st.integers(0, 2**31 - 1))
def test_every_plan_works_with_all_anchors_together(n_anchors, max_range_m, samples, grid_hz, sidebands, seed):
    cfg = ChirpConfig(samples_per_chirp=samples)
    try:
        p = plan(n_anchors, max_range_m, radar=cfg, grid_hz=grid_hz, sidebands=sidebands, suggest=False,
                 guard_bins=1.0)
    except PlanError:
        assume(False)
    run_scene(p, np.random.default_rng(seed))


def test_a_bad_plan_is_caught_by_the_scene_check():
    # the check can fail: a second anchor 4 kHz above the first puts its co-polarized sidebands in the first
    # anchor's windows (at any ranges the two are within 4.7 bins of each other)
    from dataclasses import replace
    p = plan(1, 5.0)
    a0 = p.anchors[0]
    a1 = replace(a0, id=1, f_h_hz=a0.f_h_hz + 4e3, f_v_hz=a0.f_v_hz + 4e3)
    bad = replace(p, anchors=(a0, a1))
    failures = 0
    for seed in range(8):
        try:
            run_scene(bad, np.random.default_rng(seed))
        except AssertionError:
            failures += 1
    assert failures >= 6


# --- the same property with the project's simulator (mifly.sim) -------------------------------------------------

SIM_HARMONICS = 15     # the simulated square wave keeps harmonics far beyond the planner's max_harmonic


def sim_sources(iq_sign):
    """Per-source IF from mifly.sim's geometric synthesis: RX1, one chirp, each anchor in its own direction."""
    from mifly.sim import Scatterer, modulation_waveform, sample_times_s, synthesize_if

    def sources(cfg, chans, clutter, rng):
        one = cfg.with_(chirps_per_frame=1)
        t_fast, t_abs = sample_times_s(one, float(rng.uniform(0.0, 1e-3)))
        n = one.samples_per_chirp
        tx = np.zeros((1, n, 3))
        rx = np.zeros((2, 1, n, 3))
        rx[0, ..., 0], rx[1, ..., 0] = -one.rx_spacing_m / 2, one.rx_spacing_m / 2

        def at_range(r):
            az, el = rng.uniform(-0.35, 0.35, size=2)
            return max(r, 1e-3) * np.array([np.sin(az) * np.cos(el), np.cos(az) * np.cos(el), np.sin(el)])

        out = []
        for f_mod, duty, r, amp in chans:
            m = modulation_waveform(t_abs - r / SPEED_OF_LIGHT_M_S, f_mod, duty, rng.uniform() / f_mod,
                                    SIM_HARMONICS)
            gain = amp * np.exp(2j * np.pi * rng.uniform()) * m
            out.append(synthesize_if(one, t_fast, tx, rx, [Scatterer(at_range(r), gain)], iq_sign=iq_sign)[0, 0])
        for r, amp in clutter:
            gain = amp * np.exp(2j * np.pi * rng.uniform())
            out.append(synthesize_if(one, t_fast, tx, rx, [Scatterer(at_range(r), gain)], iq_sign=iq_sign)[0, 0])
        return out

    return sources


def roll_coupling(rng):
    """(co, cross) two-way amplitudes for a radar rolled by up to ±40° about the line of sight, 20 dB isolation."""
    from mifly.sim.link import polarization_coupling

    psi = rng.uniform(-np.radians(40), np.radians(40))
    los = np.array([0.0, 1.0, 0.0])
    e_radar = np.array([np.cos(psi), 0.0, np.sin(psi)])
    co = float(polarization_coupling(los, e_radar, np.array([1.0, 0.0, 0.0]), 20.0))
    cross = float(polarization_coupling(los, e_radar, np.array([0.0, 0.0, 1.0]), 20.0))
    return co, cross


@settings(max_examples=20, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.filter_too_much])
@given(n_anchors=st.integers(1, 3),
       max_range_m=st.floats(1.0, 10.0),
       samples=st.sampled_from([64, 128, 256]),
       grid_hz=st.sampled_from([None, 1000.0, 2000.0]),
       iq_sign=st.sampled_from([1, -1]),
       seed=st.integers(0, 2**31 - 1))
def test_every_plan_works_in_the_mifly_simulator(n_anchors, max_range_m, samples, grid_hz, iq_sign, seed):
    cfg = ChirpConfig(samples_per_chirp=samples)
    try:
        p = plan(n_anchors, max_range_m, radar=cfg, grid_hz=grid_hz, iq_sign=iq_sign, suggest=False)
    except PlanError:
        assume(False)
    run_scene(p, np.random.default_rng(seed), sources=sim_sources(iq_sign), cross_pol=roll_coupling)


def test_simulator_scene_check_can_fail():
    # a plan made for iq_sign = +1 meets a radar that delivers the conjugate: every tone leaves its window
    p = plan(1, 5.0)
    failures = 0
    for seed in range(4):
        try:
            run_scene(p, np.random.default_rng(seed), sources=sim_sources(-1), cross_pol=roll_coupling)
        except AssertionError:
            failures += 1
    assert failures == 4
