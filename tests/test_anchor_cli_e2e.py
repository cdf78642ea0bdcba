"""End to end: provision the emulated anchor with `mifly anchor set`, then the localizer finds it at the new
frequencies in frames the radar simulator synthesizes from what the emulated switches really do."""
import numpy as np
import pytest

from anchor_fw.client import AnchorClient
from anchor_fw.emulator import AnchorEmulator
from mifly.cli.anchor_emulate import anchor_modulation
from mifly.cli.main import main
from mifly.core.fix import NoFix
from mifly.core.localizer import Localizer
from mifly.sim import AnchorModulation, FrameSynthesizer, Scenario, trajectory_static
from radar_hal.frame import RadarFrame

DRONE_M = (0.3, -2.0, 0.2)     # in front of the anchor (frames.md §2), facing it


def _frames(scenario, modulation):
    traj = trajectory_static(DRONE_M)
    frames = {}
    for radar in ("H", "V"):
        synth = FrameSynthesizer(scenario, traj, radar)
        synth.set_anchor(modulation)
        frames[radar] = RadarFrame(0, 0.1, synth(scenario.radar, 0, 0.1))
    return frames


def test_provisioned_frequencies_are_what_the_localizer_finds(tmp_path, capsys):
    with AnchorEmulator(tmp_path / "flash", clock_error_ppm=2.0) as emu:
        assert emu.wait_booted(1, timeout_s=10)
        assert not anchor_modulation(emu.modulation()).enabled_h      # first boot: safe default, outputs off
        with pytest.raises(SystemExit) as exc:
            main(["anchor", "set", emu.device, "--h", "40000", "--v", "66000"])
        assert exc.value.code == 0, capsys.readouterr().err
        with AnchorClient(emu.device) as c:
            c.reboot()
            status = c.status()
        modulation = anchor_modulation(emu.modulation())
    assert isinstance(modulation, AnchorModulation)
    assert (modulation.f_h_hz, modulation.f_v_hz) == (40e3, 66e3)
    assert modulation.enabled_h and modulation.enabled_v and modulation.clock_error_ppm == 2.0
    reported = {"H": float(status["h_achieved_hz"]), "V": float(status["v_achieved_hz"])}
    assert reported == {"H": 40e3, "V": 66e3}

    # the world starts with some other anchor modulation; the emulator's replaces it
    scenario = Scenario(anchor=AnchorModulation(f_h_hz=50e3, f_v_hz=80e3), seed=3)
    frames = _frames(scenario, modulation)
    truth_m = float(np.linalg.norm(DRONE_M))
    found = Localizer({"H": scenario.radar, "V": scenario.radar}, f_mod_hz=reported,
                      calibration=scenario.true_calibration)
    for radar in ("H", "V"):
        obs = found.observe(radar, frames[radar])
        assert not isinstance(obs, NoFix), obs
        assert obs.f_mod_measured_hz == pytest.approx(reported[radar], abs=30.0)
        assert obs.range_m == pytest.approx(truth_m, abs=0.1)

    # control: a localizer still expecting the old frequencies does not find this anchor
    stale = Localizer({"H": scenario.radar, "V": scenario.radar}, f_mod_hz={"H": 50e3, "V": 80e3},
                      calibration=scenario.true_calibration)
    for radar in ("H", "V"):
        assert isinstance(stale.observe(radar, frames[radar]), NoFix)
