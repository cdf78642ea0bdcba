"""RP2040 PWM arithmetic of the anchor firmware (anchor_fw/firmware/pwm_plan.py)."""
from fractions import Fraction

import pytest
from hypothesis import given, settings, strategies as st

from anchor_fw.fake_machine import FakeMachine, pll_can_make
from anchor_fw.firmware.pwm_plan import (DEFAULT_SYSCLK_HZ, achieved_hz, choose_sysclk, pll_settings, solve_pwm,
                                         sysclk_candidates)

ACCEPTANCE_HZ = [40e3, 50e3, 60e3, 80e3, 100e3]


def _register_frequency(p, sysclk_hz):
    return Fraction(16 * sysclk_hz, (16 * p["div_int"] + p["div_frac"]) * (p["top"] + 1))


def test_acceptance_frequencies_are_exact_at_the_chosen_clock():
    sysclk = choose_sysclk(ACCEPTANCE_HZ)
    assert pll_can_make(sysclk) and 48e6 <= sysclk <= 133e6
    for f in ACCEPTANCE_HZ:
        p = solve_pwm(f, 0.5, sysclk)
        assert p["exact"] and p["div_frac"] == 0
        assert _register_frequency(p, sysclk) == Fraction(int(f))
        assert p["achieved_hz"] == f


def test_120_mhz_makes_all_acceptance_frequencies_exact_with_integer_divider():
    for f in ACCEPTANCE_HZ:
        p = solve_pwm(f, 0.5, 120_000_000)
        assert p["exact"] and p["div_int"] == 1 and p["div_frac"] == 0
        assert p["top"] + 1 == 120_000_000 // int(f)
        assert p["level"] * 2 == p["top"] + 1


def test_reference_errors_at_125_mhz():
    # anchor-hardware.md §4.1: 60 kHz → 60 009.6 Hz and 80 kHz is off by 25.6 Hz at the 125 MHz default clock.
    assert achieved_hz(60e3, 125e6) == pytest.approx(60009.6, abs=0.05)
    assert abs(achieved_hz(80e3, 125e6) - 80e3) == pytest.approx(25.6, abs=0.05)
    assert not solve_pwm(60e3, 0.5, 125_000_000)["exact"]


def test_default_clock_is_kept_when_it_already_works():
    assert choose_sysclk([40e3, 50e3, 100e3]) == DEFAULT_SYSCLK_HZ
    assert choose_sysclk([]) == DEFAULT_SYSCLK_HZ


def test_inexact_set_minimises_worst_error():
    freqs = [40_001.0, 66_667.0]
    best = choose_sysclk(freqs)
    worst = max(abs(achieved_hz(f, best) - f) for f in freqs)
    for s in sysclk_candidates()[::7]:
        assert worst <= max(abs(achieved_hz(f, s) - f) for f in freqs) + 1e-9


def test_low_frequency_needs_and_gets_an_integer_divider():
    p = solve_pwm(1000.0, 0.5, 120_000_000)
    assert p["exact"] and p["div_int"] > 1 and p["div_frac"] == 0 and p["top"] <= 65535


def test_fractional_divider_only_on_request():
    plain = solve_pwm(66_000.0, 0.5, 125_000_000)
    frac = solve_pwm(66_000.0, 0.5, 125_000_000, allow_fractional=True)
    assert plain["div_frac"] == 0
    assert abs(frac["achieved_hz"] - 66e3) < abs(plain["achieved_hz"] - 66e3)


@pytest.mark.parametrize("args, name", [((0, 0.5, 125e6), "f_hz"), ((-5.0, 0.5, 125e6), "f_hz"),
                                        ((float("nan"), 0.5, 125e6), "f_hz"), ((1e8, 0.5, 125e6), "f_hz"),
                                        ((0.5, 0.5, 125e6), "f_hz"), ((50e3, 1.5, 125e6), "duty"),
                                        ((50e3, float("nan"), 125e6), "duty"), ((50e3, 0.5, -1), "sysclk_hz")])
def test_bad_input_names_the_parameter(args, name):
    with pytest.raises(ValueError, match=name):
        solve_pwm(*args)


def test_pll_settings_reproduce_the_clock():
    for s in (120_000_000, 125_000_000, 132_000_000, 48_000_000):
        fbdiv, pd1, pd2 = pll_settings(s)
        assert 12_000_000 * fbdiv == s * pd1 * pd2 and 750e6 <= 12e6 * fbdiv <= 1600e6
    assert pll_settings(124_999_000) is None
    assert all(pll_can_make(s) for s in sysclk_candidates())


@settings(max_examples=300, deadline=None)
@given(f=st.integers(min_value=100, max_value=1_000_000), duty=st.floats(0.05, 0.95),
       sysclk=st.sampled_from([48_000_000, 120_000_000, 125_000_000, 132_000_000]))
def test_plan_is_the_nearest_integer_divider_period(f, duty, sysclk):
    p = solve_pwm(float(f), duty, sysclk)
    n = p["top"] + 1
    assert 2 <= n <= 65536 and 1 <= p["div_int"] <= 255 and p["div_frac"] == 0
    got = _register_frequency(p, sysclk)
    assert p["exact"] == (got == f)
    assert abs(float(got) - p["achieved_hz"]) < 1e-6 * f
    # brute force: no integer divider and top of the slice come closer to the request
    best = min(abs(Fraction(sysclk, d * m) - f) for d in range(1, 256)
               for m in {max(2, min(65536, round(sysclk / (f * d)) + k)) for k in (-1, 0, 1)})
    assert abs(got - f) == best
    assert abs(p["level"] / n - duty) <= 0.5 / n + 1e-6


def test_plan_programmed_into_fake_pwm_gives_the_planned_waveform():
    m = FakeMachine(sysclk_hz=120_000_000)
    p = solve_pwm(60e3, 0.25, m.sysclk_hz)
    s = m.slices[1]
    s.div, s.top, s.cc = (p["div_int"] << 4) | p["div_frac"], p["top"], (p["level"] << 16) | p["level"]
    s.csr = 0x01 | 0x08
    m.gpio_funcsel[2] = m.gpio_funcsel[3] = 4
    wave = m.channel_wave(2, 3)
    assert wave["modulating"] and wave["complementary"]
    assert wave["f_hz"] == 60e3 and wave["duty"] == pytest.approx(0.25)
    assert wave["b"].duty == pytest.approx(0.75)
