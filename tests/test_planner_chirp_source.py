"""One source of truth for the chirp a frequency plan is made for (radar_hal.config): the planner's default is the
power-on chirp exactly as a fresh (emulated) board reports it, radar options that reconfigure the board give the
sample rate the board then sets, and ``--from-radar`` plans with the board's reported values."""
import json

import pytest

from anchor_fw.planner import plan
from mifly.cli.anchor_plan import radar_from_options
from mifly.cli.main import main
from radar_hal.config import (ALLOWED_SAMPLES, POWER_ON_ADC_RATE_HZ, POWER_ON_CHIRP, ChirpConfig, as_configured,
                              frame_format_adc_rate_hz)
from radar_hal.driver import Position2Go
from radar_hal.emulator import Position2GoEmulator
from radar_hal.pty_server import PtyServer

PLAN_RADAR_KEYS = ("samples_per_chirp", "chirps_per_frame", "f_lower_hz", "f_upper_hz", "ramp_time_s",
                   "sample_rate_hz", "chirp_period_s", "bin_hz")


def run(argv, capsys):
    with pytest.raises(SystemExit) as info:
        main(argv)
    out, err = capsys.readouterr()
    return info.value.code, out, err


def test_the_firmware_rates():
    assert POWER_ON_ADC_RATE_HZ == 213_675  # 10^8 // ((300 * 100) // 64)
    assert [frame_format_adc_rate_hz(n, 300.0) for n in ALLOWED_SAMPLES] == [106_666, 213_333, 426_666, 853_333]
    assert as_configured(ChirpConfig()).sample_rate_hz == 213_333
    assert as_configured(POWER_ON_CHIRP) is POWER_ON_CHIRP  # a stated rate stays


def test_emulator_powers_up_with_the_power_on_chirp_and_reframes_as_the_board_does():
    emu = Position2GoEmulator()
    assert emu.chirp_config() == POWER_ON_CHIRP
    emu.s.trigger_us = 0
    from radar_hal.protocol import FrameFormat, encode_payload_message
    emu.process(encode_payload_message(1, FrameFormat(128, 16, 3).encode()))
    assert emu.chirp_config() == as_configured(ChirpConfig(samples_per_chirp=128))


def test_default_plan_is_made_for_what_a_fresh_board_reports(capsys):
    code, out, err = run(["anchor", "plan", "--json"], capsys)
    assert code == 0, err
    default = json.loads(out)
    with PtyServer(Position2GoEmulator(seed=1)) as srv:
        code, out, err = run(["anchor", "plan", "--from-radar", srv.device_path, "--json"], capsys)
        assert code == 0, err
        with Position2Go(srv.device_path) as dev:
            reported = dev.chirp_config()
    board = json.loads(out)
    assert reported.fs_hz == POWER_ON_CHIRP.fs_hz == default["radar"]["sample_rate_hz"]
    for key in PLAN_RADAR_KEYS:
        assert board["radar"][key] == pytest.approx(default["radar"][key], rel=1e-12), key
    assert board["anchors"] == default["anchors"]


@pytest.mark.parametrize("options,change", [({"samples": 128}, {"samples_per_chirp": 128}),
                                            ({"chirps": 8}, {"chirps_per_frame": 8})])
def test_radar_options_give_the_rate_the_configured_board_reports(options, change):
    """A board configured for those options (set-frame-format) reports the rate the options plan with."""
    with PtyServer(Position2GoEmulator(seed=2)) as srv:
        with Position2Go(srv.device_path) as dev:
            dev.configure(ChirpConfig(**change))
            reported = dev.chirp_config()
    planned = radar_from_options(**options)
    assert planned.fs_hz == reported.fs_hz  # whole Hz, as the board reports it
    assert plan(1, 3.0, radar=planned).to_json()["radar"]["sample_rate_hz"] == reported.sample_rate_hz
