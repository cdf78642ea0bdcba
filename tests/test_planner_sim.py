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
    return (np.mod(f_hz * t_s + phase_cycles, 1.0) < duty).astype(float)


def synthesize(cfg, channels, clutter, noise):
    """Complex IF of one chirp (N,) as seen by one radar.

    channels: (f_mod_hz, duty, range_m, amplitude, modulation phase in cycles, carrier phase in cycles);
    clutter: (range_m, amplitude, phase in cycles); noise: complex (N,) added as is.
    """
    n = cfg.samples_per_chirp
    t = np.arange(n) / cfg.fs_hz
    k = cfg.slope_hz_per_s
    x = np.array(noise, dtype=complex)
    for f_mod, duty, r, amp, mod_phase, phase in channels:
        fb = 2 * k * r / SPEED_OF_LIGHT_M_S
        x += amp * square_wave(t, f_mod, duty, mod_phase) * np.exp(2j * np.pi * (fb * t + phase))
    for r, amp, phase in clutter:
        fb = 2 * k * r / SPEED_OF_LIGHT_M_S
        x += amp * np.exp(2j * np.pi * (fb * t + phase))
    return x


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


def run_scene(p, rng):
    cfg = p.radar
    fs = cfg.fs_hz
    beta = cfg.beat_hz_per_m
    bin_hz = cfg.bin_hz
    ranges = rng.uniform(p.min_range_m, p.max_range_m, size=len(p.anchors))
    cross_pol = rng.uniform(0.2, 1.0, size=len(p.anchors))
    clutter = [(0.0, 0.3, rng.uniform())] + [(rng.uniform(0.0, p.clutter_range_m), rng.uniform(0.05, 0.3),
                                               rng.uniform()) for _ in range(3)]
    used = (1, -1) if p.sidebands == "both" else (-1,)
    n_samples = cfg.samples_per_chirp
    for radar_pol in "HV":
        chans = []     # (anchor, pol, (f_mod, duty, range, amplitude, modulation phase, carrier phase))
        for a, r, xp in zip(p.anchors, ranges, cross_pol):
            for pol, f in (("H", a.f_h_hz), ("V", a.f_v_hz)):
                chans.append((a.id, pol, (f, p.duty, r, 1.0 if pol == radar_pol else xp, rng.uniform(),
                                          rng.uniform())))
        noise = 0.01 * (rng.standard_normal(n_samples) + 1j * rng.standard_normal(n_samples)) / np.sqrt(2)
        freqs, s_full = spectrum(cfg, synthesize(cfg, [c[2] for c in chans], clutter, noise))
        for i, (aid, pol, (f, _, r, amp, _, _)) in enumerate(chans):
            if pol != radar_pol:       # a radar measures its own polarization; the cross-polarized copy interferes
                continue
            rest = [c[2] for j, c in enumerate(chans) if j != i]
            _, s_rest = spectrum(cfg, synthesize(cfg, rest, clutter, noise))
            for n in used:
                lo = n * f + beta * p.min_range_m
                width = beta * (p.max_range_m - p.min_range_m)
                win = window_mask(freqs, lo, width, fs)
                k = np.flatnonzero(win)[np.argmax(s_full[win])]
                expected = wrap(n * f + beta * r, fs)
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
