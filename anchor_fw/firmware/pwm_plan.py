# RP2040 PWM arithmetic in integers: runs unchanged under MicroPython (whose floats
# are single precision on the RP2040) and CPython.
#
# One PWM slice counts 0..top and wraps, so one output period is (top + 1) * div
# system-clock cycles, where div = div_int + div_frac / 16 (8.4 fixed point,
# 1 <= div < 256) and top is 16 bit.  A channel output is high while the counter is
# below its compare level, so duty = level / (top + 1).
#
# The divider is kept an integer by default: a fractional divider only hits the
# mean frequency by mixing two clock periods, which puts jitter spurs on the tone.
#
# Frequencies are handled internally in millihertz (int) and duty in parts per
# million (int), so exactness is decided by integer arithmetic, never by a float
# tolerance.
#
# The system clock comes from PLL_SYS: f = 12 MHz * fbdiv / (postdiv1 * postdiv2)
# with 16 <= fbdiv <= 320, 1 <= postdiv2 <= postdiv1 <= 7 and the VCO
# (12 MHz * fbdiv) within 750..1600 MHz; MicroPython's machine.freq() accepts
# those values when they are whole kHz.

XOSC_HZ = 12000000
VCO_MIN_HZ = 750000000
VCO_MAX_HZ = 1600000000
DEFAULT_SYSCLK_HZ = 125000000
SYSCLK_MIN_HZ = 48000000
SYSCLK_MAX_HZ = 133000000
TOP_MAX = 65535
DIV_INT_MAX = 255
PPM = 1000000


def hz_to_mhz(f_hz):
    """Frequency [Hz] (int or float) -> whole millihertz (int), rounded."""
    if isinstance(f_hz, int):
        return f_hz * 1000
    if not (f_hz == f_hz) or f_hz in (float("inf"), float("-inf")):
        raise ValueError("f_hz must be finite")
    return int(f_hz * 1000 + (0.5 if f_hz >= 0 else -0.5))


def _best(f_mhz, sysclk_hz, allow_fractional):
    # Returns (div16, n) with n = top + 1 minimising |achieved - f|; ties go to the
    # smallest divider, which leaves the largest top and so the finest duty steps.
    num = 16000 * sysclk_hz          # achieved_mhz = num / (div16 * n)
    best = None                      # (err_num, err_den, div16, n): err = err_num / err_den
    d16 = 16
    last = 16 * DIV_INT_MAX + (15 if allow_fractional else 0)
    step = 1 if allow_fractional else 16
    while d16 <= last:
        n0 = (2 * num + d16 * f_mhz) // (2 * d16 * f_mhz)
        for n in (n0 - 1, n0, n0 + 1):
            if n < 2 or n > TOP_MAX + 1:
                continue
            # |num/(d16 n) - f| = |num - f d16 n| / (d16 n)
            e_num = abs(num - f_mhz * d16 * n)
            e_den = d16 * n
            if best is None or e_num * best[1] < best[0] * e_den:
                best = (e_num, e_den, d16, n)
        if best is not None and best[0] == 0:
            break
        if not allow_fractional and num <= f_mhz * 16 * (TOP_MAX + 1):
            # div = 1 reaches every whole period 2..65536 cycles, and an integer
            # divider only ever gives whole periods: nothing larger can be closer.
            break
        d16 += step
    if best is None:
        raise ValueError("f_hz outside the PWM range at this sysclk_hz")
    return best[2], best[3]


def plan_mhz(f_mhz, duty_ppm, sysclk_hz, allow_fractional=False):
    """Integer core of solve_pwm: f in millihertz, duty in ppm (0..1000000)."""
    if not isinstance(f_mhz, int) or f_mhz <= 0:
        raise ValueError("f_hz must be positive")
    if not isinstance(sysclk_hz, int) or sysclk_hz <= 0:
        raise ValueError("sysclk_hz must be a positive integer")
    if not isinstance(duty_ppm, int) or duty_ppm < 0 or duty_ppm > PPM:
        raise ValueError("duty must be within 0..1")
    if 2 * f_mhz > 1000 * sysclk_hz:
        raise ValueError("f_hz above sysclk_hz / 2")
    if f_mhz * (16 * DIV_INT_MAX + 15) * (TOP_MAX + 1) < 16000 * sysclk_hz:
        raise ValueError("f_hz below the slowest PWM period at this sysclk_hz")
    d16, n = _best(f_mhz, sysclk_hz, allow_fractional)
    if allow_fractional and f_mhz * d16 * n != 16000 * sysclk_hz:
        # Prefer the integer divider when it is as close as the fractional one.
        i16, i_n = _best(f_mhz, sysclk_hz, False)
        num = 16000 * sysclk_hz
        if abs(num - f_mhz * i16 * i_n) * d16 * n <= abs(num - f_mhz * d16 * n) * i16 * i_n:
            d16, n = i16, i_n
    level = (2 * duty_ppm * n + PPM) // (2 * PPM)
    if level > n:
        level = n
    cycles16 = d16 * n
    return {
        "div_int": d16 // 16,
        "div_frac": d16 % 16,
        "top": n - 1,
        "level": level,
        "achieved_mhz": (2 * 16000 * sysclk_hz + cycles16) // (2 * cycles16),
        "achieved_hz": 16.0 * sysclk_hz / cycles16,
        "exact": f_mhz * cycles16 == 16000 * sysclk_hz,
        "achieved_duty_ppm": (2 * PPM * level + n) // (2 * n),
        "achieved_duty": level / n,
        "period_cycles": cycles16 / 16.0,
    }


def solve_pwm(f_hz, duty, sysclk_hz, allow_fractional=False):
    """Register values for a square wave of f_hz with high fraction duty.

    f_hz: requested frequency [Hz] (taken to 1 mHz); duty: 0..1; sysclk_hz: system
    clock [Hz].  Returns dict(div_int, div_frac, top, level, achieved_hz, exact,
    achieved_mhz, achieved_duty, achieved_duty_ppm, period_cycles).  exact is True
    when the achieved frequency equals the (mHz-rounded) request exactly.
    Raises ValueError naming the parameter for out-of-range input.
    """
    if not (duty == duty) or duty < 0 or duty > 1:
        raise ValueError("duty must be within 0..1")
    if isinstance(sysclk_hz, float) and sysclk_hz == int(sysclk_hz):
        sysclk_hz = int(sysclk_hz)
    return plan_mhz(hz_to_mhz(f_hz), int(duty * PPM + 0.5), sysclk_hz, allow_fractional)


def achieved_hz(f_hz, sysclk_hz):
    """Frequency [Hz] the PWM really produces when f_hz is requested at sysclk_hz."""
    return solve_pwm(f_hz, 0.5, sysclk_hz)["achieved_hz"]


_CANDIDATES = {}


def sysclk_candidates(min_hz=SYSCLK_MIN_HZ, max_hz=SYSCLK_MAX_HZ):
    """Sorted system clocks [Hz] PLL_SYS can produce (whole kHz) within min_hz..max_hz."""
    key = (min_hz, max_hz)
    if key not in _CANDIDATES:
        # in kHz, so that every intermediate stays a MicroPython small int
        xosc_khz = XOSC_HZ // 1000
        out = {}
        for fbdiv in range(16, 321):
            vco_khz = xosc_khz * fbdiv
            if vco_khz * 1000 < VCO_MIN_HZ or vco_khz * 1000 > VCO_MAX_HZ:
                continue
            for pd1 in range(1, 8):
                for pd2 in range(1, pd1 + 1):
                    if vco_khz % (pd1 * pd2) == 0:
                        f = vco_khz // (pd1 * pd2) * 1000
                        if min_hz <= f <= max_hz:
                            out[f] = True
        _CANDIDATES[key] = sorted(out)
    return list(_CANDIDATES[key])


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


def choose_sysclk_mhz(freqs_mhz, min_hz=SYSCLK_MIN_HZ, max_hz=SYSCLK_MAX_HZ):
    """choose_sysclk on millihertz integers (the firmware's form)."""
    freqs = [f for f in freqs_mhz]
    if not freqs:
        return DEFAULT_SYSCLK_HZ
    key = ("by_distance", min_hz, max_hz)
    if key not in _CANDIDATES:
        by_distance = sysclk_candidates(min_hz, max_hz)
        by_distance.sort(key=lambda s: (abs(s - DEFAULT_SYSCLK_HZ), s))
        _CANDIDATES[key] = by_distance
    cands = _CANDIDATES[key]
    if not cands:
        raise ValueError("no reachable sysclk within min_hz..max_hz")
    for s in cands:
        # cheap test first: with div = 1 a frequency is exact iff it divides the clock into <= 65536 cycles
        if all((1000 * s) % f == 0 and (1000 * s) // f <= TOP_MAX + 1 for f in freqs):
            return s
    best = None   # (worst error [mHz] as (num, den), sysclk)
    for s in cands:
        worst = (0, 1)
        ok = True
        for f in freqs:
            try:
                p = plan_mhz(f, PPM // 2, s)
            except ValueError:
                ok = False
                break
            cycles16 = (p["div_int"] * 16 + p["div_frac"]) * (p["top"] + 1)
            err = (abs(16000 * s - f * cycles16), cycles16)
            if err[0] * worst[1] > worst[0] * err[1]:
                worst = err
        if not ok:
            continue
        if worst[0] == 0:
            return s
        if best is None or worst[0] * best[0][1] < best[0][0] * worst[1]:
            best = (worst, s)
    if best is None:
        raise ValueError("freqs_hz cannot be produced at any reachable sysclk")
    return best[1]


def choose_sysclk(freqs_hz, min_hz=SYSCLK_MIN_HZ, max_hz=SYSCLK_MAX_HZ):
    """A system clock [Hz] the RP2040 can run at that makes every frequency exact.

    Keeps the 125 MHz default when it already works; otherwise the exact clock
    nearest 125 MHz (ties: the lower).  When no clock makes all of them exact, the
    one with the smallest worst-case error in Hz.
    """
    return choose_sysclk_mhz([hz_to_mhz(f) for f in freqs_hz], min_hz, max_hz)
