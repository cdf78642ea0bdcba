"""DSP estimators against the Cramér–Rao bound, clutter, cross-pol tones, and the paper's SNR (own tone generator)."""
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from mifly.core import dsp
from mifly.core.dsp import kernels
from mifly.core.dsp.sideband import _circ_dist, _near_tones
from mifly.core.dsp.tones import _tone_exp

N = 64
NC = dsp.centred_index(N)


def sideband_blocks(rng, trials, eta_db, chirps, kappa_mod=12.0, dphi=0.6, clutter=(), cross=None):
    """Two first-order sidebands at kb ∓ km with a random per-chirp modulation phase, 2 RX, unit noise.

    Returns x (B, 2·M, N), true kb (B,), dphi. ``clutter``: [(kappa, eta_db)], static, random phase per RX.
    ``cross``: (kappa_mod_other, rel_db) — the other channel's sidebands.
    """
    eta = 10 ** (eta_db / 10)
    kb = rng.uniform(0.5, 6.5, trials) + rng.uniform(0, 1, trials) * 0.37  # fractional bins
    psi = rng.uniform(0, 2 * np.pi, (trials, 1, chirps, 1))
    rx_phase = np.array([0.0, -dphi])[None, :, None, None]
    a = np.sqrt(eta / N)
    x = np.zeros((trials, 2, chirps, N), complex)
    for km, rel in [(kappa_mod, 0.0)] + ([cross] if cross else []):
        for sign in (-1.0, 1.0):
            k = (kb + sign * km)[:, None, None, None]
            x += a * 10 ** (rel / 20) * np.exp(1j * (2 * np.pi * k * NC / N + sign * psi + rx_phase))
    for kc, db in clutter:
        ph = rng.uniform(0, 2 * np.pi, (trials, 2, 1, 1))
        x += np.sqrt(10 ** (db / 10) / N) * np.exp(1j * (2 * np.pi * kc * NC / N + ph))
    x += (rng.standard_normal(x.shape) + 1j * rng.standard_normal(x.shape)) / np.sqrt(2)
    return dsp.prepare_cube(x).reshape(trials, 2 * chirps, N), kb


def estimate(x, **kw):
    return dsp.find_sideband_pair(x, 12.0, 0.2, 8.0, n_rx=2, tol_bins=0.3, **kw)


@pytest.mark.parametrize("eta_db", [15.0, 20.0, 30.0])
def test_range_and_angle_rmse_within_1_25_crb(eta_db):
    rng = np.random.default_rng(int(eta_db))
    chirps, trials = 2, 300
    x, kb = sideband_blocks(rng, trials, eta_db, chirps)
    sp = estimate(x)
    eta = 10 ** (eta_db / 10)
    # range ∝ mean of the two sidebands; each has the frequency CRB at η·(2 RX)·M
    crb_kb = dsp.frequency_crb_bins2(eta * 2 * chirps, N) / 2
    rmse_kb = np.sqrt(np.mean((sp.kappa.mean(axis=1) - kb) ** 2))
    assert rmse_kb <= 1.25 * np.sqrt(crb_kb)
    # phase difference: var ≥ 1/η per (sideband, chirp) pair
    dphi = dsp.phase_difference(sp.amplitude[:, :, 0, :], sp.amplitude[:, :, 1, :], axis=(1, 2))
    rmse_dphi = np.sqrt(np.mean((dphi - 0.6) ** 2))
    assert rmse_dphi <= 1.25 * np.sqrt(1.0 / (eta * 2 * chirps))
    # and the estimator is not trivially "too good" (the bound is a bound)
    assert rmse_kb >= 0.8 * np.sqrt(crb_kb)


def test_combining_chirps_gains_sqrt_m_over_one_chirp():
    rng = np.random.default_rng(7)
    err = {}
    for chirps in (1, 16):
        x, kb = sideband_blocks(rng, 200, 15.0, chirps)
        err[chirps] = np.sqrt(np.mean((estimate(x).kappa.mean(axis=1) - kb) ** 2))
    assert 3.0 <= err[1] / err[16] <= 5.5  # √16 = 4


def test_clutter_and_leakage_do_not_bias_the_sidebands():
    rng = np.random.default_rng(11)
    # TX leakage 60 dB, three room reflectors 35–45 dB above the noise (per chirp and RX)
    clutter = [(0.04, 60.0), (1.37, 45.0), (3.71, 40.0), (5.23, 35.0)]
    x, kb = sideband_blocks(rng, 150, 20.0, 8, clutter=clutter)
    crb = np.sqrt(dsp.frequency_crb_bins2(100 * 16, N) / 2)
    robust = np.sqrt(np.mean((estimate(x).kappa.mean(axis=1) - kb) ** 2))
    naive = np.sqrt(np.mean((estimate(x, max_interferers=0, trend_order=-1).kappa.mean(axis=1) - kb) ** 2))
    assert robust <= 1.5 * crb
    assert naive >= 5 * robust  # the subtraction is what makes the difference


def test_a_frame_gives_the_same_numbers_alone_or_in_any_batch():
    # the CLEAN rounds stop per frame: the live path (one pair at a time) and `run` (batches) agree
    rng = np.random.default_rng(16)
    x, _ = sideband_blocks(rng, 12, 15.0, 8, clutter=[(0.04, 60.0), (1.37, 45.0), (3.71, 40.0), (5.23, 35.0)])
    whole = estimate(x)
    for size in (1, 2, 4, 5):  # 4: once a (4, ...) intermediate broadcast against a batch of four
        parts = [estimate(x[i:i + size]) for i in range(0, len(x), size)]
        for name in ("kappa", "kappa_rx", "amplitude", "eta", "detection_statistic", "n_interferers"):
            got = np.concatenate([getattr(p, name) for p in parts])
            np.testing.assert_allclose(got, getattr(whole, name), rtol=1e-12, atol=1e-12, err_msg=name)


def test_each_rx_alone_reaches_its_own_bound_and_agrees_with_its_ml():
    # kappa_rx (the RX ranges' consistency check): each sideband refined on one RX's blocks alone
    M = 16
    crb_rx = np.sqrt(dsp.frequency_crb_bins2(10 ** 1.5 * M, N))  # one RX, one sideband, η = 15 dB per block
    rng = np.random.default_rng(21)
    x, kb = sideband_blocks(rng, 200, 15.0, M, clutter=[(0.04, 60.0), (1.37, 45.0), (3.71, 40.0)])
    sp = estimate(x)
    err = sp.kappa_rx.mean(axis=1) - kb[:, None]  # (B, R): the two sidebands' mean on each RX
    assert np.sqrt(np.mean(err ** 2)) <= 1.25 * crb_rx / np.sqrt(2)
    # without clutter, against each RX's own periodogram maximum (Newton to convergence)
    x, kb = sideband_blocks(rng, 200, 15.0, M)
    sp = estimate(x, max_interferers=0, trend_order=-1)
    ml = np.stack([np.stack([dsp.newton_refine(x[:, g * M:(g + 1) * M], sp.kappa[:, s], steps=6)
                             for g in range(2)], axis=-1) for s in range(2)], axis=1)  # (B, 2, R)
    got, want = sp.kappa_rx - sp.kappa[..., None], ml - sp.kappa[..., None]
    assert np.corrcoef(got.ravel(), want.ravel())[0, 1] > 0.9
    assert np.sqrt(np.mean((got - want) ** 2)) < 0.3 * crb_rx


def test_cross_pol_sidebands_at_the_other_frequency_are_not_picked():
    rng = np.random.default_rng(12)
    km_other = 19.8  # 66 kHz next to 40 kHz at the default bin width
    for rel_db in (-20.0, 0.0, 6.0):  # even a cross-pol tone stronger than the anchor
        x, kb = sideband_blocks(rng, 60, 20.0, 4, cross=(km_other, rel_db))
        sp = estimate(x)
        assert np.all(np.abs(sp.kappa[:, 0] - (kb - 12.0)) < 0.1)  # σ ≈ 0.014 bins; a wrong pick is ≥ 7 bins off
        assert np.all(np.abs(sp.kappa[:, 1] - (kb + 12.0)) < 0.1)


def test_modulation_frequency_offset_is_measured_and_range_unaffected():
    rng = np.random.default_rng(13)
    x, kb = sideband_blocks(rng, 50, 30.0, 4, kappa_mod=12.09)  # anchor clock 0.75 % fast
    sp = estimate(x)
    sigma = np.sqrt(dsp.frequency_crb_bins2(1000 * 8, N) / 2)  # of the half-difference, as of the mean
    assert np.all(np.abs(0.5 * (sp.kappa[:, 1] - sp.kappa[:, 0]) - 12.09) < 5 * sigma)
    assert np.sqrt(np.mean((sp.kappa.mean(axis=1) - kb) ** 2)) < 1.25 * sigma


def test_post_fft_snr_estimate_is_unbiased_in_db():
    rng = np.random.default_rng(14)
    for eta_db in (12.0, 25.0):
        x, _ = sideband_blocks(rng, 80, eta_db, 4)
        assert abs(10 * np.log10(np.median(estimate(x).eta)) - eta_db) < 0.5


def test_doppler_from_the_sideband_product():
    rng = np.random.default_rng(15)
    M, T = 16, 500e-6
    f_d = 161.0  # 1 m/s at 24.1 GHz
    carrier = 2 * np.pi * f_d * T * np.arange(M)
    psi = rng.uniform(0, 2 * np.pi, M)  # modulation phase, different every chirp
    lower = np.exp(1j * (carrier - psi))[None, :] * np.ones((2, 1))
    upper = np.exp(1j * (carrier + psi))[None, :] * np.ones((2, 1))
    assert dsp.doppler_hz_from_sidebands(lower, upper, T) == pytest.approx(f_d, rel=1e-9)
    assert np.isnan(dsp.doppler_hz_from_sidebands(lower[:, :1], upper[:, :1], T))


def test_paper_snr_matches_hand_computation():
    power = np.ones(64)
    power[10] = 50.0
    power[11] = 30.0  # inside the gap
    # band [5, 15] → bins 5…15; gap 1.5 around 10.2 removes 9, 10, 11; denominator 8 bins of 1
    snr = dsp.paper_snr_db(power, 100.0, 5.0, 15.0, 10.2, 1.5)
    assert snr == pytest.approx(10 * np.log10(100.0 / 8.0))


@settings(max_examples=40, deadline=None)
@given(st.floats(-25.0, 25.0))
def test_newton_reaches_the_exact_frequency_of_a_clean_tone(kappa):
    x = np.exp(2j * np.pi * kappa * NC / N)[None, :]
    start = kappa + 0.2
    assert dsp.newton_refine(x, start, steps=5) == pytest.approx(kappa, abs=1e-9)


@settings(max_examples=40, deadline=None)
@given(st.floats(-0.49, 0.49), st.floats(0.5, 3.0))
def test_gaussian_interpolation_is_exact_on_a_gaussian(offset, width):
    g = lambda i: np.exp(-((i - offset) ** 2) / (2 * width ** 2))
    assert dsp.gaussian_peak_offset(g(-1), g(0), g(1)) == pytest.approx(offset, abs=1e-9)


def test_baseline_peak_pick_on_the_grid():
    rng = np.random.default_rng(16)
    x, kb = sideband_blocks(rng, 100, 30.0, 1)
    cube = x.reshape(100, 2, 1, N)
    bp = dsp.baseline_peak(cube, 0.2 - 12.0, 8.0 - 12.0, pad=16)
    assert np.all(np.abs(bp.kappa_rx[:, 0] - (kb - 12.0)) <= 1 / 32 + 0.05)
    assert np.allclose(bp.kappa_rx * 16, np.rint(bp.kappa_rx * 16))  # grid values, no interpolation
    assert np.all(np.abs(bp.delta_phi_rad - 0.6) < 0.2)


def test_bad_inputs_name_the_parameter():
    x = np.zeros((1, 4, N), complex)
    with pytest.raises(ValueError, match="x must be a non-empty 3-D"):
        dsp.find_sideband_pair(x[0], 12.0, 0.2, 8.0, n_rx=2, tol_bins=0.3)
    bad = x.copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="x contains NaN"):
        dsp.find_sideband_pair(bad, 12.0, 0.2, 8.0, n_rx=2, tol_bins=0.3)
    with pytest.raises(ValueError, match="n_rx"):
        dsp.find_sideband_pair(x, 12.0, 0.2, 8.0, n_rx=3, tol_bins=0.3)
    with pytest.raises(ValueError, match="kappa_mod"):
        dsp.find_sideband_pair(x, -1.0, 0.2, 8.0, n_rx=2, tol_bins=0.3)
    with pytest.raises(ValueError, match="kappa_beat_hi"):
        dsp.find_sideband_pair(x, 12.0, 8.0, 0.2, n_rx=2, tol_bins=0.3)
    with pytest.raises(ValueError, match="x must hold 2 RX"):
        dsp.baseline_peak(np.zeros((1, 1, 1, N), complex), -12.0, -4.0)
    with pytest.raises(ValueError, match="gap_bins"):
        dsp.paper_snr_db(np.ones(N), 1.0, 0.0, 5.0, 2.0, -1.0)


def test_heap_headroom_nests_and_restores():
    calls = []
    saved = kernels._heap["mallopt"]
    kernels._heap["mallopt"] = lambda param, value: calls.append((param, value)) or 1
    try:
        with dsp.heap_headroom():
            with dsp.heap_headroom():  # nested: set once, restored once, by the outermost block
                assert kernels._heap["depth"] == 2
            assert len(calls) == 1
        assert kernels._heap["depth"] == 0
        assert calls == [(kernels._M_TOP_PAD, dsp.HEAP_HEADROOM_BYTES), (kernels._M_TOP_PAD, kernels._GLIBC_TOP_PAD_DEFAULT)]
    finally:
        kernels._heap["mallopt"] = saved
    with dsp.heap_headroom():  # the real one (or none off glibc) does not fail
        assert kernels._heap["depth"] == 1


def test_single_thread_blas_restores_the_thread_count():
    ctl = kernels._openblas_thread_control()
    if not ctl:  # no OpenBLAS in this process: the guard must be a no-op
        with dsp.single_thread_blas():
            pass
        return
    get, put = ctl
    before = get()
    put(2)
    try:
        with dsp.single_thread_blas():
            assert get() == 1
        assert get() == 2
    finally:
        put(before)


@pytest.mark.parametrize("tones", [3, 14])  # the direct factors, and the running products from 4 tones on
@pytest.mark.parametrize("n_samples", [64, 128, 40, 30, 7])
def test_split_tone_exponential_matches_the_direct_form(n_samples, tones):
    k = np.random.default_rng(n_samples).uniform(-n_samples / 2, n_samples / 2, size=(5, tones))
    nc = dsp.centred_index(n_samples)
    for sign in (-1.0, 1.0):
        direct = np.exp(sign * 2j * np.pi / n_samples * nc[None, :, None] * k[:, None, :])
        assert np.abs(_tone_exp(k, n_samples, sign) - direct).max() < 1e-12


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.floats(-40.0, 40.0), st.booleans()), min_size=1, max_size=8), st.sampled_from([1, 2, 4]))
def test_grid_points_near_modelled_tones_match_the_all_pairs_comparison(tones, pad):
    k = np.array([[t for t, _ in tones]])
    v = np.array([[ok for _, ok in tones]])
    grid_k = np.arange(N * pad) / pad
    expected = np.any((_circ_dist(grid_k[None, :, None], k[:, None, :], N) <= 0.75) & v[:, None, :], axis=-1)
    np.testing.assert_array_equal(_near_tones(k, v, pad, N, 0.75), expected)


@pytest.mark.parametrize("max_interferers", [1, 2, 5, 7])
def test_no_more_interferers_than_asked_for(max_interferers):
    rng = np.random.default_rng(17)
    x, _ = sideband_blocks(rng, 8, 20.0, 4, clutter=[(0.04, 50.0), (2.3, 40.0), (4.1, 35.0), (5.6, 30.0), (7.4, 28.0)])
    sp = estimate(x, max_interferers=max_interferers)
    assert np.all(sp.n_interferers <= max_interferers)
    assert np.all(sp.n_interferers >= min(max_interferers, 3))  # the strongest ones are modelled
