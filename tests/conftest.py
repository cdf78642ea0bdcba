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
