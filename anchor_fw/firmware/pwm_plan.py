# RP2040 PWM arithmetic: pure integer maths, runs under MicroPython and CPython.
#
# One PWM slice counts 0..top and wraps, so one output period is (top + 1) * div
# system-clock cycles, where div = div_int + div_frac / 16 (8.4 fixed point,
# 1 <= div < 256) and top is 16 bit.  A channel output is high while the counter is
# below its compare level, so duty = level / (top + 1).
#
# The divider is kept an integer by default: a fractional divider only hits the
# mean frequency by mixing two clock periods, which puts jitter spurs on the tone.
#
# The system clock comes from PLL_SYS: f = 12 MHz * fbdiv / (postdiv1 * postdiv2)
# with 16 <= fbdiv <= 320, 1 <= postdiv2 <= postdiv1 <= 7 and the VCO
# (12 MHz * fbdiv) in 750..1600 MHz; MicroPython's machine.freq() accepts
# exactly those values (whole kHz).

XOSC_HZ = 12000000
VCO_MIN_HZ = 750000000
VCO_MAX_HZ = 1600000000
DEFAULT_SYSCLK_HZ = 125000000
SYSCLK_MIN_HZ = 48000000
SYSCLK_MAX_HZ = 133000000
TOP_MAX = 65535
DIV_INT_MAX = 255


def _check_f(f_hz, sysclk_hz):
    if not (f_hz == f_hz) or f_hz <= 0 or f_hz == float("inf"):
        raise ValueError("f_hz must be a positive finite number")
    if sysclk_hz <= 0:
        raise ValueError("sysclk_hz must be positive")
    if f_hz > sysclk_hz / 2:
        raise ValueError("f_hz above sysclk_hz / 2")
    if f_hz < sysclk_hz / ((TOP_MAX + 1) * (DIV_INT_MAX + 15 / 16)):
        raise ValueError("f_hz below the slowest PWM period")


def _is_exact(f_hz, sysclk_hz, div16, n):
    # achieved = 16 * sysclk / (div16 * n); exact when that equals f_hz.
    if f_hz == int(f_hz):
        return 16 * int(sysclk_hz) == int(f_hz) * div16 * n
    return abs(16.0 * sysclk_hz / (div16 * n) - f_hz) <= 1e-9 * f_hz


def _best_period(f_hz, sysclk_hz, allow_fractional):
    # Returns (div16, n) with n = top + 1 minimising |achieved - f|; ties go to the
    # smallest divider, which leaves the largest top and so the finest duty steps.
    target = 16.0 * sysclk_hz / f_hz   # = div16 * n
    if target <= 16 * (TOP_MAX + 1) and not allow_fractional:
        # With div = 1 every whole period 2..65536 cycles is reachable, and any
        # integer divider only reaches whole periods too: rounding is optimal.
        n = int(target / 16 + 0.5)
        return 16, max(2, min(TOP_MAX + 1, n))
    best = None
    step = 1 if allow_fractional else 16
    d16 = 16
    last = 16 * DIV_INT_MAX + (15 if allow_fractional else 0)
    while d16 <= last:
        n = int(target / d16 + 0.5)
        for cand in (n - 1, n, n + 1):
            if 2 <= cand <= TOP_MAX + 1:
                err = abs(16.0 * sysclk_hz / (d16 * cand) - f_hz)
                if best is None or err < best[0] - 1e-12 * f_hz:
                    best = (err, d16, cand)
        if best is not None and _is_exact(f_hz, sysclk_hz, best[1], best[2]):
            break
        d16 += step
    return best[1], best[2]


def solve_pwm(f_hz, duty, sysclk_hz, allow_fractional=False):
    """Register values for a square wave of f_hz with high fraction duty.

    f_hz: requested frequency [Hz]; duty: 0..1; sysclk_hz: system clock [Hz].
    Returns dict(div_int, div_frac, top, level, achieved_hz, exact,
    achieved_duty, period_cycles).  exact is True when achieved_hz equals f_hz
    exactly (rational arithmetic, not a float tolerance, for integer f_hz).
    """
    _check_f(f_hz, sysclk_hz)
    if not (duty == duty) or duty < 0 or duty > 1:
        raise ValueError("duty must be within 0..1")
    div16, n = _best_period(f_hz, sysclk_hz, allow_fractional)
    if allow_fractional and not _is_exact(f_hz, sysclk_hz, div16, n):
        # Prefer the integer divider when it is as close as the fractional one.
        i16, i_n = _best_period(f_hz, sysclk_hz, False)
        if abs(16.0 * sysclk_hz / (i16 * i_n) - f_hz) <= abs(16.0 * sysclk_hz / (div16 * n) - f_hz):
            div16, n = i16, i_n
    level = int(duty * n + 0.5)
    if level > n:
        level = n
    return {
        "div_int": div16 // 16,
        "div_frac": div16 % 16,
        "top": n - 1,
        "level": level,
        "achieved_hz": 16.0 * sysclk_hz / (div16 * n),
        "exact": _is_exact(f_hz, sysclk_hz, div16, n),
        "achieved_duty": level / n,
        "period_cycles": div16 * n / 16.0,
    }


def achieved_hz(f_hz, sysclk_hz):
    """Frequency [Hz] the PWM really produces when f_hz is requested at sysclk_hz."""
    return solve_pwm(f_hz, 0.5, sysclk_hz)["achieved_hz"]


def sysclk_candidates(min_hz=SYSCLK_MIN_HZ, max_hz=SYSCLK_MAX_HZ):
    """Sorted system clocks [Hz] PLL_SYS can produce (whole kHz) within min_hz..max_hz."""
    out = {}
    for fbdiv in range(16, 321):
        vco = XOSC_HZ * fbdiv
        if vco < VCO_MIN_HZ or vco > VCO_MAX_HZ:
            continue
        for pd1 in range(1, 8):
            for pd2 in range(1, pd1 + 1):
                if vco % (pd1 * pd2):
                    continue
                f = vco // (pd1 * pd2)
                if f % 1000 == 0 and min_hz <= f <= max_hz:
                    out[f] = True
    return sorted(out)


def pll_settings(sysclk_hz):
    """(fbdiv, postdiv1, postdiv2) for sysclk_hz, highest VCO first, or None if unreachable."""
    for fbdiv in range(320, 15, -1):
        vco = XOSC_HZ * fbdiv
        if vco < VCO_MIN_HZ or vco > VCO_MAX_HZ:
            continue
        for pd1 in range(7, 0, -1):
            for pd2 in range(1, pd1 + 1):
                if vco == sysclk_hz * pd1 * pd2:
                    return (fbdiv, pd1, pd2)
    return None


def choose_sysclk(freqs_hz, min_hz=SYSCLK_MIN_HZ, max_hz=SYSCLK_MAX_HZ):
    """A system clock [Hz] the RP2040 can run at that makes every frequency exact.

    Keeps the 125 MHz default when it already works; otherwise the exact clock
    nearest 125 MHz (ties: the lower).  When no clock makes all exact, the one
    with the smallest worst-case error in Hz.
    """
    freqs = [f for f in freqs_hz]
    if not freqs:
        return DEFAULT_SYSCLK_HZ
    cands = sysclk_candidates(min_hz, max_hz)
    if not cands:
        raise ValueError("no reachable sysclk within min_hz..max_hz")
    cands.sort(key=lambda s: (abs(s - DEFAULT_SYSCLK_HZ), s))
    best = None
    for s in cands:
        worst = 0.0
        ok = True
        for f in freqs:
            try:
                plan = solve_pwm(f, 0.5, s)
            except ValueError:
                ok = False
                break
            err = abs(plan["achieved_hz"] - f)
            if not plan["exact"] and err == 0:
                err = 1e-12
            if err > worst:
                worst = err
        if not ok:
            continue
        if worst == 0:
            return s
        if best is None or worst < best[0]:
            best = (worst, s)
    if best is None:
        raise ValueError("freqs_hz cannot be produced at any reachable sysclk")
    return best[1]
