"""CPython stand-ins for what the anchor firmware touches on an RP2040: ``machine``, ``time`` and the flash filesystem.

* :class:`FakeMachine` models the RP2040 PWM slices at register level (CSR, DIV, CTR, CC, TOP), the GPIO function
  select, pins, the system clock (only values PLL_SYS can make are accepted, as on the chip) and ``reset()``.
  :meth:`FakeMachine.pin_wave` and :meth:`FakeMachine.channel_wave` derive the waveform a pin really carries from
  those registers, so tests check the output, not what the firmware believes it set.
* :class:`FakeTime` provides MicroPython's ``ticks_ms``/``ticks_diff``/``sleep_ms`` over an injectable clock;
  sleeping advances the clock instead of waiting.
* :class:`FakeFlash` stands for the board's littlefs: a host directory whose every write step (truncate, write,
  flush, close, rename, remove, sync) is counted, and power can be cut at any one of them. A write cut by the power
  loss leaves half of its bytes on flash (a torn write), and every later operation fails until :meth:`power_cycle`.

This is a model of the documented hardware behaviour, independent of the firmware sources it is used to test.
"""
from __future__ import annotations

import errno
import os
import time as _time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

PWM_BASE = 0x40050000
PWM_SLICE_STRIDE = 0x14
PWM_SLICES = 8
PWM_EN = PWM_BASE + 0xA0
IO_BANK0_BASE = 0x40014000
GPIO_COUNT = 30
GPIO_FUNC_PWM = 4
GPIO_FUNC_SIO = 5
GPIO_FUNC_NULL = 0x1F
XOSC_HZ = 12_000_000


class PowerLoss(BaseException):
    """Raised when the simulated power fails (BaseException: firmware ``except Exception`` must not swallow it)."""


class MachineReset(BaseException):
    """Raised by ``machine.reset()``; the emulator reboots the firmware when it sees it."""


def pll_can_make(sysclk_hz: int) -> bool:
    """True when PLL_SYS (12 MHz crystal, fbdiv 16..320, VCO 750..1600 MHz, postdivs 1..7) makes sysclk_hz exactly."""
    if sysclk_hz % 1000:
        return False
    for fbdiv in range(16, 321):
        vco = XOSC_HZ * fbdiv
        if not 750_000_000 <= vco <= 1_600_000_000:
            continue
        for pd1 in range(1, 8):
            for pd2 in range(1, pd1 + 1):
                if vco == sysclk_hz * pd1 * pd2:
                    return True
    return False


@dataclass
class PwmSlice:
    """Registers of one PWM slice (reset values as on the chip: DIV = 1.0, TOP = 0xFFFF, everything else 0)."""

    csr: int = 0
    div: int = 0x10
    ctr: int = 0
    cc: int = 0
    top: int = 0xFFFF

    @property
    def enabled(self) -> bool:
        return bool(self.csr & 0x01)

    @property
    def phase_correct(self) -> bool:
        return bool(self.csr & 0x02)

    @property
    def invert_a(self) -> bool:
        return bool(self.csr & 0x04)

    @property
    def invert_b(self) -> bool:
        return bool(self.csr & 0x08)

    @property
    def div_int(self) -> int:
        return (self.div >> 4) & 0xFF or 256

    @property
    def div_frac(self) -> int:
        return self.div & 0x0F

    @property
    def div16(self) -> int:
        return self.div_int * 16 + self.div_frac

    def level(self, channel: str) -> int:
        return self.cc & 0xFFFF if channel == "A" else (self.cc >> 16) & 0xFFFF


@dataclass(frozen=True)
class PinWave:
    """What one pin outputs: ``kind`` is "pwm" (square wave), "static" (constant level) or "hiz" (not driven).

    f_hz: square-wave frequency (0 unless pwm); duty: fraction of the period the pin is high (0 or 1 when static);
    level: the constant level when static, else None.
    """

    kind: str
    f_hz: float = 0.0
    duty: float = 0.0
    level: int | None = None


class _Mem32:
    """``machine.mem32``: 32-bit register access, decoding the PWM and IO_BANK0 ranges."""

    def __init__(self, machine: "FakeMachine"):
        self._m = machine

    def _decode(self, addr: int):
        if PWM_BASE <= addr < PWM_BASE + PWM_SLICE_STRIDE * PWM_SLICES and addr % 4 == 0:
            n, off = divmod(addr - PWM_BASE, PWM_SLICE_STRIDE)
            return ("pwm", n, {0x00: "csr", 0x04: "div", 0x08: "ctr", 0x0C: "cc", 0x10: "top"}[off])
        if addr == PWM_EN:
            return ("en", None, None)
        if IO_BANK0_BASE + 0x04 <= addr < IO_BANK0_BASE + 0x04 + 8 * GPIO_COUNT and (addr - IO_BANK0_BASE - 4) % 8 == 0:
            return ("gpio_ctrl", (addr - IO_BANK0_BASE - 4) // 8, None)
        raise ValueError(f"fake machine: unmapped register address 0x{addr:08x}")

    def __getitem__(self, addr: int) -> int:
        kind, n, reg = self._decode(addr)
        if kind == "pwm":
            return getattr(self._m.slices[n], reg)
        if kind == "en":
            return sum(1 << i for i, s in enumerate(self._m.slices) if s.enabled)
        return self._m.gpio_funcsel[n]

    def __setitem__(self, addr: int, value: int) -> None:
        value = int(value) & 0xFFFFFFFF
        kind, n, reg = self._decode(addr)
        self._m.register_writes += 1
        if kind == "pwm":
            mask = {"csr": 0xFF, "div": 0xFFF, "ctr": 0xFFFF, "cc": 0xFFFFFFFF, "top": 0xFFFF}[reg]
            setattr(self._m.slices[n], reg, value & mask)
        elif kind == "en":
            for i, s in enumerate(self._m.slices):
                s.csr = (s.csr & ~1) | ((value >> i) & 1)
        else:
            self._m.gpio_funcsel[n] = value & 0x1F


class FakeMachine:
    """The ``machine`` module of MicroPython's rp2 port, as far as the anchor firmware uses it.

    Args:
        sysclk_hz: system clock at power-on (125 MHz, as MicroPython boots).
        uid: the flash unique id ``machine.unique_id()`` returns (8 bytes).
    """

    def __init__(self, *, sysclk_hz: int = 125_000_000, uid: bytes = bytes.fromhex("e6614103e7452d2f")):
        self.sysclk_hz = int(sysclk_hz)
        self.uid = bytes(uid)
        self.slices = [PwmSlice() for _ in range(PWM_SLICES)]
        self.gpio_funcsel = [GPIO_FUNC_NULL] * GPIO_COUNT
        self.pin_out: dict[int, int] = {}
        self.register_writes = 0
        self.freq_changes = 0
        self.mem32 = _Mem32(self)
        machine = self

        class Pin:
            IN, OUT, OPEN_DRAIN = 0, 1, 2
            PULL_UP, PULL_DOWN = 1, 2

            def __init__(self, id, mode=-1, pull=-1, *, value=None):
                if not isinstance(id, int) or not 0 <= id < GPIO_COUNT:
                    raise ValueError("invalid pin")
                self.id = id
                if mode == Pin.OUT:
                    machine.gpio_funcsel[id] = GPIO_FUNC_SIO
                    machine.pin_out[id] = int(bool(value)) if value is not None else machine.pin_out.get(id, 0)
                elif mode == Pin.IN:
                    machine.gpio_funcsel[id] = GPIO_FUNC_SIO
                    machine.pin_out.pop(id, None)

            def value(self, v=None):
                if v is None:
                    return machine.pin_out.get(self.id, 0)
                machine.pin_out[self.id] = int(bool(v))
                return None

            def on(self):
                self.value(1)

            def off(self):
                self.value(0)

        class PWM:
            """MicroPython's ``machine.PWM`` on rp2 (DIV = 1 when top fits, else the smallest fractional divider)."""

            def __init__(self, pin, *, freq=None, duty_u16=None, invert=False):
                self.gpio = pin.id
                self.slice = machine.slices[(pin.id >> 1) & 7]
                self.channel = "A" if pin.id % 2 == 0 else "B"
                machine.gpio_funcsel[pin.id] = GPIO_FUNC_PWM
                self._duty_u16 = 0
                bit = 0x04 if self.channel == "A" else 0x08
                self.slice.csr = (self.slice.csr & ~bit) | (bit if invert else 0)
                if freq is not None:
                    self.freq(freq)
                if duty_u16 is not None:
                    self.duty_u16(duty_u16)
                self.slice.csr |= 0x01

            def freq(self, f=None):
                s = self.slice
                if f is None:
                    return round(machine.sysclk_hz * 16 / (s.div16 * (s.top + 1)))
                f = int(f)
                if (machine.sysclk_hz + f // 2) // f <= 65534:
                    div16, top = 16, (machine.sysclk_hz + f // 2) // f - 1
                else:
                    div16 = -(-machine.sysclk_hz * 16 // (f * 65535))
                    if div16 > 255 * 16 + 15:
                        raise ValueError("freq too small")
                    top = (machine.sysclk_hz * 16 + div16 * f // 2) // (div16 * f) - 1
                s.div = ((div16 // 16) % 256) << 4 | div16 % 16
                s.top = top
                self.duty_u16(self._duty_u16)
                return None

            def duty_u16(self, d=None):
                s = self.slice
                if d is None:
                    return self._duty_u16
                self._duty_u16 = int(d)
                level = (self._duty_u16 * (s.top + 1) + 32767) // 65535
                if self.channel == "A":
                    s.cc = (s.cc & 0xFFFF0000) | level
                else:
                    s.cc = (s.cc & 0x0000FFFF) | (level << 16)
                return None

            def deinit(self):
                self.slice.csr &= ~1

        self.Pin = Pin
        self.PWM = PWM

    # --- module functions --------------------------------------------------------------------------------
    def freq(self, hz=None):
        if hz is None:
            return self.sysclk_hz
        hz = int(hz)
        if not (10_000_000 <= hz <= 200_000_000) or not pll_can_make(hz):
            raise ValueError("cannot change frequency")
        self.sysclk_hz = hz
        self.freq_changes += 1
        return None

    def unique_id(self) -> bytes:
        return self.uid

    def reset(self):
        raise MachineReset()

    soft_reset = reset

    def idle(self):
        return None

    # --- observation (not part of MicroPython's API) --------------------------------------------------------
    def pin_wave(self, gpio: int) -> PinWave:
        """Waveform pin ``gpio`` carries, from the registers and function select."""
        func = self.gpio_funcsel[gpio]
        if func == GPIO_FUNC_SIO:
            if gpio in self.pin_out:
                return PinWave("static", level=self.pin_out[gpio], duty=float(self.pin_out[gpio]))
            return PinWave("hiz")
        if func != GPIO_FUNC_PWM:
            return PinWave("hiz")
        s = self.slices[(gpio >> 1) & 7]
        channel = "A" if gpio % 2 == 0 else "B"
        invert = s.invert_a if channel == "A" else s.invert_b
        n = s.top + 1
        level = s.level(channel)
        if not s.enabled or level == 0 or level >= n:
            high = (s.ctr < level) if not s.enabled else level >= n
            value = int(high) ^ int(invert)
            return PinWave("static", level=value, duty=float(value))
        cycles16 = s.div16 * n * (2 if s.phase_correct else 1)
        f_hz = 16.0 * self.sysclk_hz / cycles16
        duty = level / n
        return PinWave("pwm", f_hz=f_hz, duty=1.0 - duty if invert else duty)

    def channel_wave(self, gpio_a: int, gpio_b: int) -> dict:
        """An HMC547 control pair: {"f_hz", "duty" (of A), "modulating", "complementary", "a", "b"}.

        ``complementary`` is True when B is at every instant the inverse of A (same slice, same level, exactly one
        of the two inverted, or the two static at opposite levels).
        """
        a, b = self.pin_wave(gpio_a), self.pin_wave(gpio_b)
        same_slice = (gpio_a >> 1) == (gpio_b >> 1) and gpio_a % 2 == 0 and gpio_b == gpio_a + 1
        if a.kind == "pwm" and b.kind == "pwm":
            s = self.slices[(gpio_a >> 1) & 7]
            comp = same_slice and s.level("A") == s.level("B") and s.invert_a != s.invert_b
        elif a.kind == "static" and b.kind == "static":
            comp = a.level != b.level
        else:
            comp = False
        modulating = a.kind == "pwm" and comp
        return {"f_hz": a.f_hz if modulating else 0.0, "duty": a.duty if modulating else 0.0,
                "modulating": modulating, "complementary": comp, "a": a, "b": b}


class FakeTime:
    """MicroPython's ``time`` (ticks wrap at 2**30 ms) over ``monotonic_fn``; sleeping advances the clock."""

    TICKS_PERIOD = 1 << 30

    def __init__(self, monotonic_fn: Callable[[], float] = _time.monotonic, start_ms: int = 0):
        self._mono = monotonic_fn
        self._t0 = monotonic_fn()
        self._offset_s = start_ms / 1000.0

    def _now_s(self) -> float:
        return self._mono() - self._t0 + self._offset_s

    def ticks_ms(self) -> int:
        return int(self._now_s() * 1000) % self.TICKS_PERIOD

    def ticks_us(self) -> int:
        return int(self._now_s() * 1e6) % self.TICKS_PERIOD

    def ticks_add(self, ticks: int, delta: int) -> int:
        return (ticks + delta) % self.TICKS_PERIOD

    def ticks_diff(self, a: int, b: int) -> int:
        half = self.TICKS_PERIOD // 2
        return ((a - b + half) % self.TICKS_PERIOD) - half

    def sleep_ms(self, ms) -> None:
        self._offset_s += ms / 1000.0

    def sleep_us(self, us) -> None:
        self._offset_s += us / 1e6

    def sleep(self, s) -> None:
        self._offset_s += s

    def time(self) -> int:
        return int(self._now_s())


def _board_error(exc: OSError) -> OSError:
    """The error MicroPython's VFS raises for a failed host operation: its errno only, no host path in the text."""
    code = exc.errno if isinstance(exc.errno, int) else errno.EIO
    return OSError(code, errno.errorcode.get(code, "EIO"))


class _NoHostPaths:
    """Context manager turning host OSErrors (which name host paths) into board-like ``OSError(errno)``."""

    def __enter__(self):
        return self

    def __exit__(self, kind, exc, tb):
        if exc is not None and isinstance(exc, OSError) and (exc.filename is not None or exc.strerror):
            raise _board_error(exc) from None
        return False


_no_host_paths = _NoHostPaths()


@dataclass
class FlashStep:
    number: int
    op: str
    name: str


class _FlashOs:
    """The part of MicroPython's ``os`` the firmware may use, on a :class:`FakeFlash`."""

    def __init__(self, flash: "FakeFlash"):
        self._f = flash

    def stat(self, name):
        self._f._alive()
        with _no_host_paths:
            st = os.stat(self._f.path(name))
        return (0x8000, 0, 0, 0, 0, 0, st.st_size, 0, 0, 0)

    def listdir(self, name=""):
        self._f._alive()
        with _no_host_paths:
            return sorted(os.listdir(self._f.root))

    def remove(self, name):
        path = self._f.path(name)
        if not path.exists():
            raise OSError(errno.ENOENT, "ENOENT")
        self._f._step("remove", name)
        with _no_host_paths:
            path.unlink()

    def rename(self, old, new):
        src, dst = self._f.path(old), self._f.path(new)
        if not src.exists():
            raise OSError(errno.ENOENT, "ENOENT")
        if dst.exists() and not self._f.atomic_rename:
            raise OSError(errno.EEXIST, "EEXIST")
        self._f._step("rename", f"{old}->{new}")
        with _no_host_paths:
            os.replace(src, dst)

    def sync(self):
        self._f._step("sync", "")

    def uname(self):
        return ("rp2", "rp2", "1.24.0", "fake", "Raspberry Pi Pico with RP2040 (fake)")


class _FlashFile:
    def __init__(self, flash: "FakeFlash", name: str, mode: str):
        self._f = flash
        self._name = name
        self._binary = "b" in mode
        self._writing = "w" in mode or "a" in mode
        self._closed = False
        path = flash.path(name)
        if self._writing:
            if "a" not in mode:
                with _no_host_paths:
                    flash._step("truncate", name, lambda: path.write_bytes(b""))
                    path.write_bytes(b"")
            self._path = path
        else:
            flash._alive()
            if not path.exists():
                raise OSError(errno.ENOENT, "ENOENT")
            with _no_host_paths:
                self._data = path.read_bytes()
            self._pos = 0

    def read(self, n=-1):
        if self._writing:
            raise OSError(errno.EBADF, "not readable")
        self._f._alive()
        end = len(self._data) if n is None or n < 0 else self._pos + n
        chunk = self._data[self._pos:end]
        self._pos += len(chunk)
        return chunk if self._binary else chunk.decode()

    def write(self, data):
        if not self._writing:
            raise OSError(errno.EBADF, "not writable")
        raw = data if isinstance(data, (bytes, bytearray)) else str(data).encode()

        def torn():
            with open(self._path, "ab") as fh:
                fh.write(raw[: len(raw) // 2])

        self._f._step("write", self._name, torn)
        with _no_host_paths, open(self._path, "ab") as fh:
            fh.write(raw)
        return len(raw)

    def flush(self):
        if self._writing:
            self._f._step("flush", self._name)

    def close(self):
        if self._closed:
            return
        self._closed = True
        if self._writing:
            self._f._step("close", self._name)

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


class FakeFlash:
    """A host directory standing in for the board's flash filesystem, with injectable power loss.

    Args:
        root: directory holding the files (created if missing); it persists across simulated reboots.
        atomic_rename: True as on littlefs (rename replaces the target in one step); False models a filesystem
            whose rename refuses an existing target (the firmware must then remove and rename: two steps).
    """

    def __init__(self, root, *, atomic_rename: bool = True):
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        self.atomic_rename = atomic_rename
        self.steps = 0
        self.log: list[FlashStep] = []
        self.power_loss_at: int | None = None
        self.dead = False
        self.os = _FlashOs(self)

    def path(self, name: str) -> Path:
        name = str(name).lstrip("/")
        if not name or "/" in name or name in (".", ".."):
            raise OSError(errno.ENOENT, "ENOENT")   # littlefs here holds only top-level files
        return self.root / name

    def open(self, name, mode="r", *args, **kwargs):
        return _FlashFile(self, str(name), mode)

    def arm_power_loss(self, step: int) -> None:
        """Cut the power during write step number ``step`` (1-based, counted from now)."""
        self.power_loss_at = self.steps + int(step)

    def power_cycle(self) -> None:
        self.dead = False
        self.power_loss_at = None

    def _alive(self):
        if self.dead:
            raise PowerLoss("flash access after power loss")

    def _step(self, op: str, name: str, partial: Callable[[], None] | None = None) -> None:
        self._alive()
        self.steps += 1
        self.log.append(FlashStep(self.steps, op, name))
        if self.power_loss_at is not None and self.steps == self.power_loss_at:
            if partial is not None:
                partial()
            self.dead = True
            raise PowerLoss(f"power lost during step {self.steps} ({op} {name})")
