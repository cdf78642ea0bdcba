"""Run the real anchor firmware (``anchor_fw/firmware/*.py``) under CPython against the fake hardware.

:func:`load_firmware` executes the firmware sources unchanged, each boot in a fresh namespace, with their imports of
``machine``, ``time``, ``os`` and ``sys`` and the builtin ``open`` bound to :mod:`anchor_fw.fake_machine` objects.
Importing anything MicroPython does not have fails, as on the board.

:class:`AnchorEmulator` serves that firmware on a pseudo-terminal, so the host tool reaches it exactly like a board
(a port string). ``machine.reset()`` reboots the firmware (fresh RAM and registers, same flash), and
:meth:`AnchorEmulator.modulation` reports what the HMC547 control lines really carry, for the radar simulator.
"""
from __future__ import annotations

import builtins
import json as _json
import os
import queue
import select
import sys
import termios
import threading
import traceback
import tty
import types
from pathlib import Path
from typing import Callable

from anchor_fw.fake_machine import FakeFlash, FakeMachine, FakeTime, MachineReset, PowerLoss

FIRMWARE_DIR = Path(__file__).resolve().parent / "firmware"
#: The files copied to the board, in dependency order.
FIRMWARE_MODULES = ("pwm_plan", "config_store", "commands", "port", "anchor_app", "main")
#: Modules of MicroPython's rp2 port the firmware may import besides its own.
MICROPYTHON_MODULES = frozenset({
    "machine", "time", "os", "sys", "json", "gc", "micropython", "binascii", "struct", "select", "rp2", "math",
    "io", "errno", "array", "collections", "random", "re", "hashlib", "uctypes", "asyncio", "network",
})
#: GPIO pairs (HMC547 A, B) of each channel, as wired in hw_docs/anchor.md (must match firmware/port.py).
CHANNEL_GPIOS = {"H": (2, 3), "V": (4, 5)}
AMP_EN_GPIO = 6


class FirmwareCrash(RuntimeError):
    """The firmware raised an exception that on the board would drop it into the REPL."""


class _Stdout:
    """``sys.stdout`` of the board: text in, CRLF line endings out (MicroPython's cooked output)."""

    def __init__(self, write_bytes: Callable[[bytes], None]):
        self._write = write_bytes

    def write(self, text: str) -> int:
        self._write(text.replace("\n", "\r\n").encode("ascii", "replace"))
        return len(text)

    def flush(self):
        return None


class _Stdin:
    def __init__(self, read: Callable[[int], bytes]):
        self.buffer = types.SimpleNamespace(read=read)

    def read(self, n=1):
        return self.buffer.read(n).decode("latin-1")


def _fake_sys(read: Callable[[int], bytes], write_bytes: Callable[[bytes], None]) -> types.ModuleType:
    mod = types.ModuleType("sys")
    mod.stdin = _Stdin(read)
    mod.stdout = _Stdout(write_bytes)
    mod.implementation = types.SimpleNamespace(name="micropython", version=(1, 24, 0))
    mod.platform = "rp2"
    mod.print_exception = lambda exc, file=None: None
    return mod


def load_firmware(machine: FakeMachine, time_mod: FakeTime, flash: FakeFlash, *,
                  read: Callable[[int], bytes] | None = None, write_bytes: Callable[[bytes], None] | None = None,
                  modules: tuple[str, ...] = FIRMWARE_MODULES[:-1]) -> dict[str, types.ModuleType]:
    """Execute the firmware sources in a fresh namespace bound to the given fakes; returns {name: module}.

    ``main`` is not in the default ``modules`` because executing it runs the command loop (see
    :meth:`AnchorEmulator`); pass it explicitly, with ``read``/``write_bytes`` for the board's USB serial.
    """
    loaded: dict[str, types.ModuleType] = {}
    fakes = {
        "machine": machine,
        "time": time_mod,
        "os": flash.os,
        "sys": _fake_sys(read or (lambda n: b""), write_bytes or (lambda b: None)),
        "json": _json,
    }
    custom_builtins = dict(vars(builtins))

    def fw_import(name, globals=None, locals=None, fromlist=(), level=0):
        if level:
            raise ImportError("relative imports do not exist on the board's flat filesystem")
        if name in loaded:
            return loaded[name]
        if name in fakes:
            return fakes[name]
        if name in FIRMWARE_MODULES:
            return load(name)
        raise ImportError(f"no module named '{name}' (not emulated for the MicroPython firmware)")

    def load(name):
        mod = types.ModuleType(name)
        mod.__file__ = str(FIRMWARE_DIR / f"{name}.py")
        mod.__dict__["__builtins__"] = custom_builtins
        loaded[name] = mod
        code = compile((FIRMWARE_DIR / f"{name}.py").read_text(), mod.__file__, "exec")
        exec(code, mod.__dict__)
        return mod

    custom_builtins["__import__"] = fw_import
    custom_builtins["open"] = flash.open
    for name in modules:
        if name not in loaded:
            load(name)
    return loaded


class _ByteQueue:
    """Blocking byte source for the firmware's ``sys.stdin.buffer.read``; returns b"" once closed."""

    def __init__(self):
        self._q: queue.Queue[bytes | None] = queue.Queue()
        self._pending = b""
        self._closed = False

    def put(self, data: bytes) -> None:
        self._q.put(data)

    def clear(self) -> None:
        """Drop every byte not yet read (what a reset does to the board's USB receive buffer)."""
        self._pending = b""
        while True:
            try:
                item = self._q.get_nowait()
            except queue.Empty:
                return
            if item is None:          # keep the end-of-stream marker
                self._q.put(None)
                return

    def close(self) -> None:
        self._closed = True
        self._q.put(None)

    def read(self, n: int = 1) -> bytes:
        while not self._pending:
            if self._closed and self._q.empty():
                return b""
            item = self._q.get()
            if item is None:
                if self._closed:
                    return b""
                continue
            self._pending = item
        out, self._pending = self._pending[:n], self._pending[n:]
        return out


class AnchorEmulator:
    """The anchor firmware served on a pseudo-terminal.

    Args:
        flash_dir: directory of the simulated flash (kept between boots and between runs).
        atomic_rename: see :class:`FakeFlash`.
        clock_error_ppm: crystal error of the emulated board, reported by :meth:`modulation`.
        uid: the board's unique id (8 bytes).
        on_output: called (no arguments) whenever the firmware writes to its serial port, *before* the bytes reach
            the pty; a reply is written after its command took effect, so a host that has the reply can rely on
            whatever ``on_output`` published (e.g. :meth:`modulation`).

    ``start()`` returns the pty path; ``stop()`` ends the firmware and closes the pty. Also a context manager.
    """

    def __init__(self, flash_dir, *, atomic_rename: bool = True, clock_error_ppm: float = 0.0,
                 uid: bytes = bytes.fromhex("e6614103e7452d2f"), on_output: Callable[[], None] | None = None):
        self._on_output = on_output
        self.flash = FakeFlash(flash_dir, atomic_rename=atomic_rename)
        self.clock_error_ppm = clock_error_ppm
        self.uid = uid
        self.boots = 0
        self.crash: str | None = None
        self.machine: FakeMachine | None = None
        self._listening_machine: FakeMachine | None = None
        self._reset_pending = False  # a reset happened and the restarted firmware has not written yet
        self._stdin = _ByteQueue()
        self._master: int | None = None
        self._slave: int | None = None
        self.device: str | None = None
        self._stop = threading.Event()
        self._booted = threading.Condition()
        self._threads: list[threading.Thread] = []
        self._write_lock = threading.Lock()
        self._input_lock = threading.Lock()

    # --- lifecycle ---------------------------------------------------------------------------------------
    def start(self) -> str:
        master, slave = os.openpty()
        tty.setraw(slave)
        self._master, self._slave = master, slave
        self.device = os.ttyname(slave)
        for target in (self._pump_input, self._run_firmware):
            t = threading.Thread(target=target, daemon=True, name=f"anchor-emulator-{target.__name__}")
            t.start()
            self._threads.append(t)
        return self.device

    def stop(self) -> None:
        self._stop.set()
        self._stdin.close()
        for t in self._threads:
            t.join(timeout=5)
        for fd in (self._master, self._slave):
            if fd is not None:
                try:
                    os.close(fd)
                except OSError:
                    pass
        self._master = self._slave = None

    def __enter__(self) -> "AnchorEmulator":
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def wait_booted(self, boots: int = 1, timeout_s: float = 5.0) -> bool:
        """Block until the firmware has booted ``boots`` times (counted from start)."""
        with self._booted:
            return self._booted.wait_for(lambda: self.boots >= boots or self.crash is not None, timeout_s)

    # --- threads -------------------------------------------------------------------------------------------
    def _write_out(self, data: bytes) -> None:
        if self._reset_pending:
            # the restarted firmware's first output: the USB connection was down from the reset until now (the
            # port re-enumerates as the firmware comes up), so bytes that reached the pty meanwhile — including
            # the tail of a write the kernel delivered after the reset's flush — never reached a real board
            self._reset_pending = False
            self._drop_input()
        if self._on_output is not None:
            self._on_output()
        with self._write_lock:
            if self._master is not None and not self._stop.is_set():
                try:
                    os.write(self._master, data)
                except OSError:
                    pass

    def _pump_input(self) -> None:
        while not self._stop.is_set():
            try:
                ready, _, _ = select.select([self._master], [], [], 0.1)
            except (OSError, ValueError, TypeError):
                return
            if not ready:
                continue
            with self._input_lock:
                try:
                    data = os.read(self._master, 4096)
                except OSError:
                    continue
                if data:
                    self._stdin.put(data)

    def _drop_input(self) -> None:
        # A reset loses what the host sent but the firmware had not read: the RP2040's USB buffers and the
        # CDC connection go away with it (the host's port re-enumerates).
        with self._input_lock:
            if self._master is not None:
                try:
                    termios.tcflush(self._master, termios.TCIFLUSH)
                except (OSError, termios.error):
                    pass
            self._stdin.clear()

    def _run_firmware(self) -> None:
        while not self._stop.is_set():
            self.machine = FakeMachine(uid=self.uid)
            self.flash.power_cycle()
            try:
                load_firmware(self.machine, FakeTime(), self.flash, read=self._read_boot_aware,
                              write_bytes=self._write_out, modules=FIRMWARE_MODULES)
                return   # stdin closed: the emulator is stopping
            except (MachineReset, PowerLoss):
                self._drop_input()
                self._reset_pending = True
                continue
            except Exception:
                self.crash = traceback.format_exc()
                sys.stderr.write("anchor emulator: firmware crashed\n" + self.crash)
                with self._booted:
                    self._booted.notify_all()
                return

    def _read_boot_aware(self, n: int) -> bytes:
        # The first read of a boot means the firmware finished booting and is listening.
        with self._booted:
            if self._listening_machine is not self.machine:
                self._listening_machine = self.machine
                self.boots += 1
                self._booted.notify_all()
        return self._stdin.read(n)

    # --- observation for the radar simulator -------------------------------------------------------------
    def modulation(self) -> dict:
        """What the anchor's switches do now, from the emulated registers.

        Returns {"H": {...}, "V": {...}, "clock_error_ppm": float} where each channel has ``f_hz`` (achieved square
        wave frequency from the registers at the nominal crystal frequency; the crystal error is the separate
        ``clock_error_ppm``; 0 when not modulating), ``duty`` (fraction of the period control
        A is high), ``enabled`` (the pair is modulating complementary and the amplifiers are powered) and
        ``complementary``.
        """
        m = self.machine
        out: dict = {"clock_error_ppm": self.clock_error_ppm}
        for ch, (a, b) in CHANNEL_GPIOS.items():
            if m is None:
                out[ch] = {"f_hz": 0.0, "duty": 0.0, "enabled": False, "complementary": False}
                continue
            wave = m.channel_wave(a, b)
            amp_on = m.pin_wave(AMP_EN_GPIO).level == 1
            enabled = bool(wave["modulating"] and amp_on)
            out[ch] = {"f_hz": wave["f_hz"] if enabled else 0.0, "duty": wave["duty"] if enabled else 0.0,
                       "enabled": enabled, "complementary": wave["complementary"]}
        return out

    def modulation_json(self) -> str:
        return _json.dumps(self.modulation(), sort_keys=True)
