"""Test-wide settings: property-based tests draw the same examples on every run (all randomness seeded); the
anchor emulator fixture the `mifly anchor` tests share."""
import pytest
from hypothesis import settings

from anchor_fw.emulator import AnchorEmulator

settings.register_profile("mifly", derandomize=True, print_blob=True)
settings.load_profile("mifly")


@pytest.fixture
def emu(tmp_path):
    """A booted anchor emulator (its flash in ``tmp_path``) on a pseudo-terminal, stopped afterwards."""
    e = AnchorEmulator(tmp_path / "flash")
    e.start()
    assert e.wait_booted(1, timeout_s=10)
    yield e
    e.stop()


@pytest.fixture(scope="session", autouse=True)
def compiled_estimator_ready():
    """Compile the localizer's estimator kernels (numba) once, before any test, over a short simulated flight whose
    fixes go through every kernel: each specialization is then in this process and in numba's on-disk cache, so no
    live test's first pair pays a compile or a cache load (a fresh checkout has no cache yet). Nothing without
    numba."""
    from mifly.core.dsp import numba_kernels as nk

    if not nk.AVAILABLE:
        yield
        return
    from mifly.core.localizer import Localizer, LocalizerConfig
    from mifly.sim import Scenario, simulate_flight, trajectory_3d

    sc = Scenario(seed=1)
    flight = simulate_flight(sc, trajectory_3d(seed=1, duration_s=0.6))
    cfgs = sc.radar_configs or {"H": sc.radar, "V": sc.radar}
    loc = Localizer(cfgs, {"H": sc.anchor.f_h_hz, "V": sc.anchor.f_v_hz}, sc.true_calibration,
                    LocalizerConfig(iq_sign=sc.iq_sign, kernels="numba"))
    loc.warm_up()
    for fh, fv in zip(flight.frames["H"][:6], flight.frames["V"][:6]):
        loc.fix(fh, fv, flight.imu)
    yield
