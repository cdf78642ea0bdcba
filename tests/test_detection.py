"""The anchor detection test (mifly.core.detection): analytic false-alarm and detection probabilities checked by Monte
Carlo through the estimator's own interferer removal (noise, TX leakage, clutter, the other channel's tones)."""
import numpy as np
import pytest

from mifly.core import detection, dsp
from mifly.core.localizer import Localizer, LocalizerConfig
from radar_hal.config import ChirpConfig

F_MOD = {"H": 40e3, "V": 66e3}


def _localizer(chirps):
    cfg = ChirpConfig(chirps_per_frame=chirps)
    return Localizer({"H": cfg, "V": cfg}, F_MOD, None, LocalizerConfig()), cfg


def _cubes(rng, B, cfg, st, eta_db=None, other=True, kb_v=None):
    """``(B, Q, N)`` H-radar blocks (RX-major), own generator: complex noise of unit power per sample, a strong
    leakage trend near DC, three clutter tones, the V channel's sideband pair and third harmonics (cross-pol),
    and — if ``eta_db`` is given — the H sideband pair at that post-FFT SNR per block, random beat in the window
    and random phase per block."""
    N, M = cfg.samples_per_chirp, cfg.chirps_per_frame
    Q = 2 * M
    n = np.arange(N)
    x = (rng.standard_normal((B, Q, N)) + 1j * rng.standard_normal((B, Q, N))) / np.sqrt(2.0)

    def tone(kappa, eta_lin, random_phase=True):
        amp = np.sqrt(eta_lin / N)
        ph = rng.uniform(0, 2 * np.pi, (B, Q, 1)) if random_phase else rng.uniform(0, 2 * np.pi, (B, 1, 1))
        return amp * np.exp(1j * (2 * np.pi * np.asarray(kappa)[:, None, None] * n / N + ph))

    # the other channel is the same anchor: its beat is at the anchor's range, 1.5–4.8 m here (``kb_v`` to
    # override). Its first-order tone and its wrapped third harmonic are 24.4 bins apart, centred 7.6 bins from
    # its beat: below ≈ 1.3 m and above ≈ 5 m that pair sits at this channel's spacing inside the scanned window
    # (a confuser of the 40/66 kHz plan at 64 samples, not of the detector; hw_docs/localizer.md §5.1); near 1.5 m
    # and 4.8 m it sits just outside the window, where the detector must not take it.
    kb_v = rng.uniform(1.5, 4.8, B) / cfg.range_resolution_m if kb_v is None else np.full(B, float(kb_v))
    x += tone(rng.uniform(0.02, 0.08, B), 10 ** 4.5, random_phase=False)  # TX leakage, 45 dB
    for k0, db in ((1.9, 35.0), (4.4, 30.0), (7.1, 25.0)):  # static clutter (positive beats: 1.4–5.3 m)
        x += tone(np.full(B, k0) + rng.uniform(-0.2, 0.2, B), 10 ** (db / 10), random_phase=False)
    if other:
        km_v = F_MOD["V"] / cfg.bin_hz
        for sign in (-1, 1):
            x += tone(kb_v + sign * km_v, 10 ** 1.5)  # the other polarization's pair, 15 dB
            x += tone(kb_v + 3 * sign * km_v, 10 ** 0.5)  # its third harmonics (wrap modulo N)
    if eta_db is not None:
        kb = rng.uniform(st.kappa_beat_lo + 0.5, st.kappa_beat_hi - 0.5, B)
        for sign in (-1, 1):
            x += tone(kb + sign * st.kappa_mod, 10 ** (eta_db / 10))
    return x


def _detected(loc, cfg, x, u):
    """The localizer's decision: the statistic reaches u and the two sidebands' parts are balanced."""
    st, c = loc._setup["H"], loc.config
    sp = dsp.find_sideband_pair(dsp.prepare_cube(x), st.kappa_mod, st.kappa_beat_lo, st.kappa_beat_hi, n_rx=2,
                                tol_bins=st.tol_bins, pad=c.detection_zero_pad, max_interferers=c.max_interferers,
                                interferer_min_db=c.interferer_min_db, trend_order=c.trend_order,
                                scan_steering=st.scan_steering)
    sides = sp.detection_sides
    imbalance_db = 10 * np.log10(sides.max(axis=1) / sides.min(axis=1))
    inside = ~detection.pair_outside_scan(sp.kappa, st.kappa_beat_lo, st.kappa_beat_hi)
    return (sp.detection_statistic >= u) & (imbalance_db <= c.max_sideband_imbalance_db) & inside


def _threshold(loc, cfg, pfa):
    st, c = loc._setup["H"], loc.config
    Q, N = 2 * cfg.chirps_per_frame, cfg.samples_per_chirp
    dof = 2 * Q * (N - (c.trend_order + 1) - 2 - c.max_interferers)
    return detection.detection_threshold(pfa, Q, N, st.scan_width_bins, float(dof))


def test_threshold_inverts_the_false_alarm_probability_and_grows_with_the_search():
    for pfa in (1e-2, 1e-4, 1e-6):
        u = detection.detection_threshold(pfa, 32, 64, 9.0, 3000.0)
        assert detection.false_alarm_probability(u, 32, 64, 9.0, 3000.0) == pytest.approx(pfa, rel=1e-4)
    assert detection.detection_threshold(1e-4, 32, 64, 18.0) > detection.detection_threshold(1e-4, 32, 64, 9.0)
    assert detection.detection_threshold(1e-4, 32, 64, 9.0, 500.0) > detection.detection_threshold(1e-4, 32, 64, 9.0)
    with pytest.raises(ValueError, match="pfa"):
        detection.detection_threshold(0.0, 32, 64, 9.0)


def test_false_alarm_probability_of_the_scan_monte_carlo():
    """The analysis itself (chi-square scan maximum, Rice formula) at 1e-2 and 1e-3 on white noise of known
    power: 20 000 frames of 2 chirps × 2 RX, the localizer's own scan grid. (The estimated-noise path is checked
    through the estimator below.)"""
    loc, cfg = _localizer(2)
    st = loc._setup["H"]
    N, Q, B = cfg.samples_per_chirp, 4, 20000
    rng = np.random.default_rng(40)
    t = np.empty(B)
    for k in range(0, B, 5000):
        x = (rng.standard_normal((5000, Q, N)) + 1j * rng.standard_normal((5000, Q, N))) / np.sqrt(2.0)
        t[k:k + 5000], _, _ = detection.scan_statistic(x, st.scan_steering, np.full(5000, float(N)))
    for pfa in (1e-2, 1e-3):
        u = detection.detection_threshold(pfa, Q, N, st.scan_width_bins)
        measured = np.mean(t >= u)
        assert pfa / 2 <= measured <= 2 * pfa, (pfa, measured)


@pytest.mark.parametrize("chirps, trials", [(16, 600)])
def test_false_alarm_probability_monte_carlo_through_the_estimator(chirps, trials):
    """Anchor-free frames (its own channel off; noise, leakage, clutter and the other polarization's tones on),
    through the estimator's interferer removal: measured Pfa within 2× of a stated 1e-2."""
    pfa = 1e-2
    loc, cfg = _localizer(chirps)
    rng = np.random.default_rng([41, chirps])
    u = _threshold(loc, cfg, pfa)
    hits = 0
    for k in range(0, trials, 300):
        hits += int(np.sum(_detected(loc, cfg, _cubes(rng, min(300, trials - k), cfg, loc._setup["H"]), u)))
    measured = hits / trials
    assert pfa / 2 <= measured <= 2 * pfa, (hits, trials)


@pytest.mark.parametrize("range_v_m", [1.5, 4.85])
def test_the_other_channels_tone_pair_just_outside_the_window_is_not_detected(range_v_m):
    """This channel off; the other channel's first-order tone and wrapped third harmonic form a pair at about this
    channel's spacing centred ≈ 1.5 bins beyond the scanned window's edge. Its sidelobes reach the scan, and the
    estimator's sideband search settles on it; the decision must not count it (stated Pfa 1e-2)."""
    loc, cfg = _localizer(16)
    st = loc._setup["H"]
    x = _cubes(np.random.default_rng([48, int(range_v_m * 100)]), 200, cfg, st, kb_v=range_v_m / cfg.range_resolution_m)
    detected = _detected(loc, cfg, x, _threshold(loc, cfg, 1e-2))
    assert np.mean(detected) <= 2e-2, int(np.sum(detected))


def test_detection_probability_monte_carlo():
    """With the anchor present (16 chirps × 2 RX × 2 sidebands): measured Pd against the analysis."""
    loc, cfg = _localizer(16)
    st = loc._setup["H"]
    u = _threshold(loc, cfg, 1e-4)
    Q = 2 * cfg.chirps_per_frame
    rng = np.random.default_rng(42)
    for eta_db in (-5.5, -4.0, -2.5):
        predicted = float(detection.detection_probability(10 ** (eta_db / 10), u, Q))
        measured = float(np.mean(_detected(loc, cfg, _cubes(rng, 300, cfg, st, eta_db=eta_db), u)))
        # the analysis is for the statistic at the true beat; the scan's maximum can only be larger
        assert predicted - 0.06 <= measured <= predicted + 0.10, (eta_db, predicted, measured)
    # at the availability goal (≥ 3 dB per chirp, RX and sideband) detection is certain
    assert detection.detection_probability(10 ** 0.3, u, Q) > 1 - 1e-6
