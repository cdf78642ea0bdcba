"""Anchor firmware and host tool timings (CPython): PWM planning, command handling, pty round trips.

Run: .venv/bin/python benchmarks/bench_anchor.py
Prints measured numbers; ratios are against the simplest operation of each group in the same process.
"""
from __future__ import annotations

import tempfile
import time
from pathlib import Path

from anchor_fw.client import AnchorClient, AnchorSettings, ChannelSettings
from anchor_fw.emulator import AnchorEmulator, load_firmware
from anchor_fw.fake_machine import FakeFlash, FakeMachine, FakeTime
from anchor_fw.firmware.pwm_plan import choose_sysclk, solve_pwm


def per_call(fn, n):
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - t0) / n


def main() -> None:
    solve = per_call(lambda: solve_pwm(66_000.0, 0.5, 118_800_000), 2000)
    solve_low = per_call(lambda: solve_pwm(123.4, 0.5, 125_000_000), 200)
    choose_exact = per_call(lambda: choose_sysclk([40e3, 66e3]), 50)
    choose_inexact = per_call(lambda: choose_sysclk([40_001.0, 66_667.0]), 20)
    print(f"solve_pwm 66 kHz (div 1):          {solve * 1e6:8.1f} µs")
    print(f"solve_pwm 123.4 Hz (divider scan): {solve_low * 1e6:8.1f} µs  ({solve_low / solve:.0f}× the div-1 case)")
    print(f"choose_sysclk 40/66 kHz (exact):   {choose_exact * 1e3:8.2f} ms  ({choose_exact / solve:.0f}× solve_pwm)")
    print(f"choose_sysclk inexact pair:        {choose_inexact * 1e3:8.2f} ms  (full scan of "
          f"{len(__import__('anchor_fw.firmware.pwm_plan', fromlist=['x']).sysclk_candidates())} clocks)")

    with tempfile.TemporaryDirectory() as d:
        m, t = FakeMachine(), FakeTime()
        fw = load_firmware(m, t, FakeFlash(Path(d) / "flash"))
        app = fw["anchor_app"].AnchorApp(fw["port"].Port(m, t), fw["config_store"].ConfigStore())
        app.boot(lambda s: None)
        get = per_call(lambda: app.handle_line(b"req=1 GET"), 2000)
        set_ = per_call(lambda: app.handle_line(b"req=2 SET h_f_hz=40000 v_f_hz=66000 h_enabled=1"), 200)
        status = per_call(lambda: app.handle_line(b"req=3 STATUS"), 2000)
        save = per_call(lambda: app.handle_line(b"req=4 SAVE"), 100)
        print(f"firmware GET (in process):         {get * 1e6:8.1f} µs")
        print(f"firmware SET + apply (auto clock): {set_ * 1e6:8.1f} µs  ({set_ / get:.0f}× GET)")
        print(f"firmware STATUS:                   {status * 1e6:8.1f} µs  ({status / get:.1f}× GET)")
        print(f"firmware SAVE (atomic, fake flash):{save * 1e6:8.1f} µs  ({save / get:.0f}× GET)")

        with AnchorEmulator(Path(d) / "emu") as emu:
            emu.wait_booted()
            with AnchorClient(emu.device) as c:
                rt = per_call(c.identify, 200)
                want = AnchorSettings(1, 0, {"H": ChannelSettings(40e3), "V": ChannelSettings(66e3)})
                t0 = time.perf_counter()
                c.set(want.to_fields())
                c.save()
                c.enable_outputs()
                ok = c.verify(want).confirmed
                provision = time.perf_counter() - t0
                t0 = time.perf_counter()
                c.reboot()
                reboot = time.perf_counter() - t0
        print(f"pty round trip (ID):               {rt * 1e3:8.2f} ms")
        print(f"provision set+save+enable+verify:  {provision * 1e3:8.2f} ms  ({provision / rt:.0f}× a round trip,"
              f" confirmed={ok})")
        print(f"reboot + reconnect:                {reboot * 1e3:8.2f} ms")


if __name__ == "__main__":
    main()
