"""The compiled estimator (``LocalizerConfig(kernels="numba")``, mifly.core.dsp.numba_kernels) against the numpy
reference: the same fixes within 0.1 mm and 0.01° and the same NoFix decisions on seeded simulated flights, one
pair at a time and in batches; each kernel against its numpy counterpart on random input; the selection, the
fall-back without numba and the warm-up."""
import logging

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from mifly.core import dsp
from mifly.core.dsp import numba_kernels as nk
from mifly.core.dsp.sideband import _sideband_pair
from mifly.core.dsp.spectra import _power_spectrum
from mifly.core.localizer import Localizer, LocalizerConfig, NoFix, PoseFix
from mifly.sim import Scenario, simulate_flight, trajectory_3d

needs_numba = pytest.mark.skipif(not nk.AVAILABLE, reason=nk.STATUS)

POS_TOL_M = 1e-4
ANGLE_TOL_DEG = 0.01


def _flight(seed, seconds=1.2):
    sc = Scenario(seed=seed)
    flight = simulate_flight(sc, trajectory_3d(seed=seed, duration_s=seconds))
    cfgs = sc.radar_configs or {"H": sc.radar, "V": sc.radar}
    f_mod = {"H": sc.anchor.f_h_hz, "V": sc.anchor.f_v_hz}
    locs = {k: Localizer(cfgs, f_mod, sc.true_calibration, LocalizerConfig(iq_sign=sc.iq_sign, kernels=k))
            for k in ("numpy", "numba")}
    return flight, locs


def _assert_same_fixes(a: list, b: list):
    assert len(a) == len(b)
    n_fix = 0
    for i, (x, y) in enumerate(zip(a, b)):
        assert isinstance(x, PoseFix) == isinstance(y, PoseFix), (i, x, y)
        if isinstance(x, NoFix):
            assert (x.radar, x.reason) == (y.radar, y.reason), (i, x, y)
            continue
        n_fix += 1
        assert np.abs(x.position_m - y.position_m).max() <= POS_TOL_M, i
        assert np.degrees(np.abs(x.rpy_rad - y.rpy_rad).max()) <= ANGLE_TOL_DEG, i
        assert np.abs(x.anchor_in_body_m - y.anchor_in_body_m).max() <= POS_TOL_M, i
        for r in ("H", "V"):
            ox, oy = x.observations[r], y.observations[r]
            assert abs(np.degrees(ox.angle_rad - oy.angle_rad)) <= ANGLE_TOL_DEG, (i, r)
            assert abs(ox.range_m - oy.range_m) <= POS_TOL_M, (i, r)
    return n_fix


@needs_numba
@pytest.mark.parametrize("seed", [3, 11])
def test_compiled_fixes_equal_the_numpy_ones_one_pair_at_a_time_and_in_batches(seed):
    flight, locs = _flight(seed)
    assert locs["numba"].kernels == "numba" and locs["numpy"].kernels == "numpy"
    fh, fv = flight.frames["H"], flight.frames["V"]
    tv = np.array([f.timestamp_s for f in fv])
    pairs = [(h, fv[int(np.argmin(np.abs(tv - h.timestamp_s)))]) for h in fh]
    single = {k: [loc.fix(h, v, flight.imu) for h, v in pairs] for k, loc in locs.items()}
    assert _assert_same_fixes(single["numpy"], single["numba"]) >= 0.8 * len(pairs)
    batch = {k: loc.run(fh, fv, flight.imu) for k, loc in locs.items()}
    assert _assert_same_fixes(batch["numpy"], batch["numba"]) >= 0.8 * len(fh)


@needs_numba
def test_compiled_path_gives_a_frame_the_same_numbers_alone_or_in_a_batch():
    flight, locs = _flight(5, seconds=0.6)
    frames = flight.frames["H"][:10]
    whole = locs["numba"].observe_batch("H", frames)
    alone = [locs["numba"].observe("H", f) for f in frames]
    for a, b in zip(whole, alone):
        assert type(a) is type(b)
        if not isinstance(a, NoFix):
            assert a.range_m == b.range_m and a.sin_angle == b.sin_angle


def _random_cube(seed, B, M, N, km, n_clutter):
    """Two sidebands at kb ∓ km (kb in 1–8 bins) with random per-chirp phases, up to ``n_clutter`` clutter tones
    (10–45 dB) and unit noise: (B, 2M, N). The clutter keeps 3 bins from DC, from the sidebands' ranges and from
    each other: a well-conditioned fit (next to DC without a trend model, or with tones closer than the Hann main
    lobe, the numpy path itself jumps between interferer sets when its input moves by 1e-7, and so does this
    one)."""
    rng = np.random.default_rng(seed)
    nc = dsp.centred_index(N)
    kb = rng.uniform(1.0, 8.0, B)
    psi = rng.uniform(0, 2 * np.pi, (B, 1, M, 1))
    x = np.zeros((B, 2, M, N), complex)
    a = np.sqrt(10 ** (rng.uniform(5, 25) / 10) / N)
    for sign in (-1.0, 1.0):
        x += a * np.exp(1j * (2 * np.pi * (kb + sign * km)[:, None, None, None] * nc / N + sign * psi
                              + np.array([0.0, -0.7])[None, :, None, None]))
    taken = [(-3.0, 3.0), (1.0 - km - 3.0, 8.0 - km + 3.0), (1.0 + km - 3.0, 8.0 + km + 3.0)]
    for _ in range(n_clutter):
        kc = rng.uniform(-N / 2 + 3, N / 2 - 3)
        if any(lo <= kc <= hi for lo, hi in taken):
            continue
        taken.append((kc - 3.0, kc + 3.0))
        db = rng.uniform(10, 45)
        x += np.sqrt(10 ** (db / 10) / N) * np.exp(1j * (2 * np.pi * kc * nc / N
                                                         + rng.uniform(0, 2 * np.pi, (B, 2, 1, 1))))
    x += (rng.standard_normal(x.shape) + 1j * rng.standard_normal(x.shape)) / np.sqrt(2)
    return dsp.prepare_cube(x).reshape(B, 2 * M, N)


def _steering(N, km, lo, hi):
    grid = lo + 0.25 * np.arange(int(np.ceil((hi - lo) / 0.25)) + 1)
    kap = np.stack([grid - km, grid + km])
    return np.exp(-2j * np.pi / N * dsp.centred_index(N)[:, None, None] * kap[None]).astype(np.complex64)


@needs_numba
@settings(max_examples=40, deadline=None, derandomize=True)
@given(seed=st.integers(0, 10_000), M=st.sampled_from([1, 4, 16]), N=st.sampled_from([32, 64, 128]),
       n_clutter=st.integers(0, 8), max_interferers=st.sampled_from([0, 5, 12]), trend_order=st.sampled_from([-1, 2]))
def test_compiled_estimator_equals_the_numpy_reference(seed, M, N, n_clutter, max_interferers, trend_order):
    km = N / 5.0
    x = _random_cube(seed, 3, M, N, km, n_clutter)
    lo, hi = 0.5, 9.0
    kw = dict(dsp.SEARCH_DEFAULTS, n_rx=2, tol_bins=0.4, pad=2, max_interferers=max_interferers,
              interferer_min_db=3.0, trend_order=trend_order, scan_steering=_steering(N, km, lo, hi))
    args = (x, np.full(3, km), lo, hi)
    with dsp.single_thread_blas():
        ref = _sideband_pair(*args, **kw)
        got = nk.sideband_pair(*args, **kw)
    # the discrete decisions identical, the numbers to single-precision rounding (both run their products in
    # complex64); the localizer's 0.1 mm is ~1e-3 bins
    np.testing.assert_array_equal(got.n_interferers, ref.n_interferers)
    np.testing.assert_allclose(got.kappa, ref.kappa, rtol=0, atol=2e-5)
    np.testing.assert_allclose(got.kappa_rx, ref.kappa_rx, rtol=0, atol=5e-5)
    scale = np.abs(ref.amplitude).max()
    np.testing.assert_allclose(got.amplitude, ref.amplitude, rtol=0, atol=1e-3 * scale)
    for name in ("eta", "noise_bin", "own_peak_power", "detection_statistic", "detection_noise_bin",
                 "detection_sides"):
        np.testing.assert_allclose(getattr(got, name), getattr(ref, name), rtol=1e-3, err_msg=name)
    np.testing.assert_allclose(got.own_power_bins, ref.own_power_bins, rtol=1e-3,
                               atol=1e-4 * np.abs(ref.own_power_bins).max())
    np.testing.assert_allclose(got.mirror_ratio_db, ref.mirror_ratio_db, rtol=0, atol=1e-3)


@needs_numba
@settings(max_examples=40, deadline=None, derandomize=True)
@given(seed=st.integers(0, 10_000), Q=st.integers(1, 40), n=st.integers(1, 64), log_L=st.integers(0, 8))
def test_compiled_power_spectrum_equals_the_numpy_one(seed, Q, n, log_L):
    L = 2 ** log_L
    n = min(n, L)
    rng = np.random.default_rng(seed)
    x = (rng.standard_normal((Q, n)) + 1j * rng.standard_normal((Q, n))).astype(np.complex64)
    want = _power_spectrum(x, 1) if n == L else _power_spectrum(np.pad(x, ((0, 0), (0, L - n))), 1)
    got = nk.power_spectrum(x, L)
    np.testing.assert_allclose(got, want, rtol=2e-5, atol=2e-5 * want.max())


def test_power_spectrum_refuses_a_length_that_is_not_a_power_of_two():
    with pytest.raises(ValueError, match="L"):
        nk.power_spectrum(np.ones((2, 3), complex), 6)


def test_kernels_setting_is_checked_and_numpy_can_be_forced(monkeypatch):
    with pytest.raises(ValueError, match="kernels"):
        LocalizerConfig(kernels="fortran")
    sc = Scenario(seed=2)
    cfgs = sc.radar_configs or {"H": sc.radar, "V": sc.radar}
    f_mod = {"H": sc.anchor.f_h_hz, "V": sc.anchor.f_v_hz}
    monkeypatch.setenv("MIFLY_KERNELS", "numpy")
    loc = Localizer(cfgs, f_mod, sc.true_calibration, LocalizerConfig(iq_sign=sc.iq_sign))
    assert loc.kernels == "numpy" and "MIFLY_KERNELS" in loc.kernels_status
    assert loc.warm_up() == 0.0
    monkeypatch.setenv("MIFLY_KERNELS", "avx512")
    with pytest.raises(ValueError, match="MIFLY_KERNELS"):
        Localizer(cfgs, f_mod, sc.true_calibration, LocalizerConfig(iq_sign=sc.iq_sign))


def test_without_numba_the_numpy_path_runs_and_says_so(monkeypatch, caplog):
    monkeypatch.setattr(nk, "AVAILABLE", False)
    monkeypatch.setattr(nk, "STATUS", "numba not importable (test); the numpy path runs")
    monkeypatch.delenv("MIFLY_KERNELS", raising=False)
    sc = Scenario(seed=2)
    cfgs = sc.radar_configs or {"H": sc.radar, "V": sc.radar}
    f_mod = {"H": sc.anchor.f_h_hz, "V": sc.anchor.f_v_hz}
    with caplog.at_level(logging.INFO, logger="mifly.core.localizer"):
        auto = Localizer(cfgs, f_mod, sc.true_calibration, LocalizerConfig(iq_sign=sc.iq_sign))
        asked = Localizer(cfgs, f_mod, sc.true_calibration, LocalizerConfig(iq_sign=sc.iq_sign, kernels="numba"))
    for loc in (auto, asked):
        assert loc.kernels == "numpy" and "not importable" in loc.kernels_status
        assert loc.warm_up() == 0.0
    assert any(r.levelno == logging.WARNING and "not importable" in r.getMessage() for r in caplog.records)
    assert nk.resolve("numba", 64, 2)[0] == "numpy"


@needs_numba
def test_a_chirp_the_kernel_does_not_support_takes_the_numpy_path():
    assert not nk.supports(48, 2) and nk.supports(64, 2)
    kind, status = nk.resolve("numba", 48, 2)
    assert kind == "numpy" and "powers of two" in status


@needs_numba
def test_warm_up_compiles_before_the_first_frame():
    flight, locs = _flight(4, seconds=0.5)
    assert locs["numba"].warm_up() >= 0.0
    assert nk.warm_up() < 5.0  # compiled (or loaded from the cache) by now: a second call only runs it
