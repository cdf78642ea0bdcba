# Thin hardware layer of the MiFly anchor: RP2040 PWM slices, pins, clock, ticks.
#
# Everything that touches the chip goes through Port, which is handed the
# `machine` and `time` modules; under CPython the emulator hands it fakes.
# PWM registers are written directly (machine.mem32) rather than through
# machine.PWM, so the divider, top and compare level are exactly the ones
# pwm_plan computed (machine.PWM applies its own rounding and may pick a
# fractional divider).

# Channel -> (GPIO for HMC547 control A, GPIO for control B).  A and B are the
# A and B outputs of one PWM slice (GPIO 2n, 2n+1 -> slice n), so they share the
# counter and B is the exact complement of A (B output inverted in hardware).
CHANNEL_PINS = {"h": (2, 3), "v": (4, 5)}
AMP_EN_PIN = 6      # enable of the HMC342 supply regulator, high = on
LED_PIN = 25        # Pico on-board LED (on = outputs modulating)

PWM_BASE = 0x40050000
PWM_SLICE_STRIDE = 0x14
PWM_CSR = 0x00
PWM_DIV = 0x04
PWM_CTR = 0x08
PWM_CC = 0x0C
PWM_TOP = 0x10
CSR_EN = 0x01
CSR_A_INV = 0x04
CSR_B_INV = 0x08
IO_BANK0_BASE = 0x40014000
GPIO_FUNC_PWM = 4


def slice_of(gpio):
    return (gpio >> 1) & 7


class Port:
    """Hardware access for the anchor. machine/time: the MicroPython modules (or fakes)."""

    def __init__(self, machine, time, channel_pins=None):
        self._m = machine
        self._t = time
        self.channel_pins = channel_pins or CHANNEL_PINS
        for ch in self.channel_pins:
            a, b = self.channel_pins[ch]
            if a % 2 or b != a + 1:
                raise ValueError("channel_pins: A must be an even GPIO and B the next one")
        self._amp = machine.Pin(AMP_EN_PIN, machine.Pin.OUT, value=0)
        self._led = machine.Pin(LED_PIN, machine.Pin.OUT, value=0)
        self._routed = False

    # --- clock -------------------------------------------------------------
    def sysclk_hz(self):
        return self._m.freq()

    def set_sysclk_hz(self, hz):
        if self._m.freq() != hz:
            self._m.freq(hz)

    # --- PWM ---------------------------------------------------------------
    def _reg(self, ch, offset):
        return PWM_BASE + PWM_SLICE_STRIDE * slice_of(self.channel_pins[ch][0]) + offset

    def _route_pins(self):
        for ch in self.channel_pins:
            for gpio in self.channel_pins[ch]:
                self._m.mem32[IO_BANK0_BASE + 0x04 + 8 * gpio] = GPIO_FUNC_PWM
        self._routed = True

    def pwm_write(self, ch, div_int, div_frac, top, level):
        """Program channel ch: A high while counter < level, B = not A."""
        if not self._routed:
            self._route_pins()
        mem = self._m.mem32
        mem[self._reg(ch, PWM_CSR)] = 0
        mem[self._reg(ch, PWM_DIV)] = ((div_int & 0xFF) << 4) | (div_frac & 0x0F)
        mem[self._reg(ch, PWM_TOP)] = top & 0xFFFF
        mem[self._reg(ch, PWM_CC)] = ((level & 0xFFFF) << 16) | (level & 0xFFFF)
        mem[self._reg(ch, PWM_CTR)] = 0
        mem[self._reg(ch, PWM_CSR)] = CSR_EN | CSR_B_INV

    def pwm_park(self, ch):
        """Hold channel ch static: A low, B high (switch parked, no modulation)."""
        self.pwm_write(ch, 1, 0, 0xFFFF, 0)

    def pwm_read(self, ch):
        """(csr, div_int, div_frac, top, level_a, level_b) read back from the slice."""
        mem = self._m.mem32
        div = mem[self._reg(ch, PWM_DIV)]
        cc = mem[self._reg(ch, PWM_CC)]
        return (mem[self._reg(ch, PWM_CSR)], (div >> 4) & 0xFF, div & 0x0F,
                mem[self._reg(ch, PWM_TOP)] & 0xFFFF, cc & 0xFFFF, (cc >> 16) & 0xFFFF)

    # --- other pins --------------------------------------------------------
    def amp_enable(self, on):
        self._amp.value(1 if on else 0)

    def led(self, on):
        self._led.value(1 if on else 0)

    # --- time, identity, reset --------------------------------------------
    def ticks_ms(self):
        return self._t.ticks_ms()

    def ticks_diff(self, a, b):
        return self._t.ticks_diff(a, b)

    def unique_id_hex(self):
        return "".join(["%02x" % b for b in self._m.unique_id()])

    def sleep_ms(self, ms):
        self._t.sleep_ms(ms)

    def reset(self):
        self._m.reset()
