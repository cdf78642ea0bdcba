"""``mifly radar emulate``: emulated Position2Go boards on pseudo-terminals, with simulated or noise frames.

One board is served in this process; ``--count 2`` starts one process per board (the H and V radars of one simulated
flight, sharing its start time). The board's timing (readout, crystal drift, a USB-like link) and the firmware
generation's uncertain points are options (hw_docs/position2go.md).
"""
from __future__ import annotations

import dataclasses
import gc
import logging
import math
import os
import signal
import sys
import threading
import time

import click

from mifly.cli.errors import CliError
from mifly.cli.params import SEED, BoundedInt, FiniteFloat
from mifly.cli.radar_session import _err, _first_line, _main_thread


class _FlightClock:
    """Maps the emulators' monotonic clock onto simulated flight time (0 when the first board starts)."""

    def __init__(self, t0_s: float, readout_s: float = 0.0):
        self.t0_s, self.readout_s = t0_s, readout_s

    def source(self, synthesizer):
        # The emulator passes the time the frame became ready (its chirps ended readout_s before); the simulator
        # wants the acquisition start (hw_docs/frames.md §8).
        def frame(config, frame_number, t_ready_s):
            t_start = t_ready_s - self.readout_s - config.frame_duration_s - self.t0_s
            return synthesizer(config, frame_number, max(0.0, t_start))
        return frame


def _frame_source(index: int, seed: int, t0_s: float, readout_s: float = 0.0):
    """Board ``index``'s frame source: the simulator's H (0) or V (1) radar flying the first demo flight."""
    import mifly.sim as sim

    _name, scenario, trajectory = sim.demo_scenarios(seed)[0]
    return _FlightClock(t0_s, readout_s).source(sim.FrameSynthesizer(scenario, trajectory,
                                                                     radar=BOARD_NAMES[index]))


@dataclasses.dataclass(frozen=True)
class _BoardTiming:
    """The emulated boards' timing options (``emulate --readout-ms`` …), as emulator keyword arguments."""

    readout_ms: float = 0.0
    clock_drift_ppm: tuple = ()
    link_bytes_per_s: float | None = None
    link_latency_ms: float = 0.0
    link_jitter_ms: float = 0.0

    def emulator_kwargs(self, index: int) -> dict:
        drift = self.clock_drift_ppm
        return {"readout_s": self.readout_ms * 1e-3,
                "clock_drift_ppm": float(drift[min(index, len(drift) - 1)]) if drift else 0.0,
                "link_bytes_per_s": self.link_bytes_per_s, "link_latency_s": self.link_latency_ms * 1e-3,
                "link_jitter_s": self.link_jitter_ms * 1e-3}

    def argv(self) -> list:
        out = ["--readout-ms", repr(self.readout_ms), "--link-latency-ms", repr(self.link_latency_ms),
               "--link-jitter-ms", repr(self.link_jitter_ms)]
        for d in self.clock_drift_ppm:
            out += ["--clock-drift-ppm", repr(d)]
        if self.link_bytes_per_s is not None:
            out += ["--link-bytes-per-s", repr(self.link_bytes_per_s)]
        return out


BOARD_NAMES = ("H", "V")


@click.command("emulate")
@click.option("--count", type=BoundedInt(1, 2), default=1, show_default=True,
              help="Boards to emulate (2 = the H and V radars of one simulated flight, one process each).")
@click.option("--seed", type=SEED, default=0, show_default=True, help="Simulation seed.")
@click.option("--deaf-timeout-s", type=FiniteFloat(0, 60, lo_open=True, unit="s"), default=10.0, show_default=True,
              help="How long an emulated board ignores input after a framing error (10 s on the real board).")
@click.option("--frames", "frame_kind", type=click.Choice(["sim", "noise"]), default="sim", show_default=True,
              help="Frame content: the physics simulator, or the emulator's own noise frames (fast).")
@click.option("--firmware", default="1.1.0", show_default=True,
              help="Firmware version the board reports; below 1.1.0 it behaves as the older generation.")
@click.option("--endpoints", type=click.Choice(["6", "8"]), default=None,
              help="Endpoint layout (default: 8 for firmware ≥ 1.1.0, else 6).")
@click.option("--temperature-mode", type=click.Choice(["on_change", "every_frame"]), default=None,
              help="When the board sends a temperature message (default by generation).")
@click.option("--adc-notify/--no-adc-notify", default=None,
              help="ADC-configuration notification after set-frame-format (default by generation).")
@click.option("--fft-info/--no-fft-info", default=None, help="Whether the FFT-info query exists (default by generation).")
@click.option("--rx-mask-selection/--no-rx-mask-selection", default=None,
              help="Whether frames honour rx_mask (default by generation; older boards always send both RX).")
@click.option("--rx-mask-zero", type=click.Choice(["accept", "reject"]), default="accept", show_default=True,
              help="What set-frame-format does with rx_mask 0 (uncertain on the real board).")
@click.option("--rx-buffer-bytes", type=BoundedInt(1, 0xFFFF), default=512, show_default=True,
              help="Device receive buffer; longer host payloads get status 0x0006.")
@click.option("--algorithm-time-us", type=BoundedInt(0, 1_000_000), default=0, show_default=True,
              help="Added to the minimum frame interval (12000 when the FMCW-algorithm build flag is set).")
@click.option("--reset-hook", type=click.Choice(["empty", "reboot", "none"]), default="empty", show_default=True,
              help="Firmware-reset behaviour: two OK statuses (P2G), one OK then a reboot, or status 0xFFFF.")
@click.option("--boot-trigger-us", type=BoundedInt(0, 0xFFFFFFFF), default=150_000, show_default=True,
              help="Automatic-trigger interval at power-on (0 = not running).")
@click.option("--doppler-build", is_flag=True, help="Emulate a Doppler firmware build (one chirp per frame).")
@click.option("--board-index", type=BoundedInt(0, 1), default=None, hidden=True,
              help="Serve only this board of --count (used for the per-board processes).")
@click.option("--flight-t0-s", type=FiniteFloat(unit="s"), default=None, hidden=True,
              help="Monotonic clock time at which the simulated flight starts (shared by the board processes).")
@click.option("--readout-ms", type=FiniteFloat(0, 1000, unit="ms"), default=0.0, show_default=True,
              help="Time from a frame's last chirp to the frame going out (unknown for the real board).")
@click.option("--clock-drift-ppm", type=FiniteFloat(-10000, 10000, unit="ppm"), multiple=True,
              help="Crystal error of each board's frame timer (repeat per board; one value: every board).")
@click.option("--link-bytes-per-s", type=FiniteFloat(1, 1e10, unit="bytes/s"), default=None,
              help="USB-like link throughput: a message takes its length / this to come through [instantaneous].")
@click.option("--link-latency-ms", type=FiniteFloat(0, 1000, unit="ms"), default=0.0, show_default=True,
              help="Fixed delay of every message through the link.")
@click.option("--link-jitter-ms", type=FiniteFloat(0, 1000, unit="ms"), default=0.0, show_default=True,
              help="Extra delay of each message, uniform in [0, this).")
def emulate_cmd(count, seed, deaf_timeout_s, frame_kind, firmware, endpoints, temperature_mode, adc_notify,
                fft_info, rx_mask_selection, rx_mask_zero, rx_buffer_bytes, algorithm_time_us, reset_hook,
                boot_trigger_us, doppler_build, board_index, flight_t0_s, readout_ms, clock_drift_ppm,
                link_bytes_per_s, link_latency_ms, link_jitter_ms):
    """Emulated Position2Go boards on pseudo-terminals; prints each device path on its own line when ready.

    Serves until SIGINT or SIGTERM. With --count 2 each board is served by its own process (as real boards are
    separate devices), so neither waits for the other's frame synthesis or interpreter lock. The firmware
    generation and the points the fact sheet leaves uncertain are options, and the timing options model the board's
    readout, its crystal and a USB link (hw_docs/position2go.md).
    """
    device = dict(firmware=firmware, endpoints=None if endpoints is None else int(endpoints),
                  temperature_mode=temperature_mode, adc_notify_on_frame_format=adc_notify, fft_info=fft_info,
                  rx_mask_selection=rx_mask_selection, rx_mask_zero=rx_mask_zero, rx_buffer_bytes=rx_buffer_bytes,
                  algorithm_time_us=algorithm_time_us, reset_hook=None if reset_hook == "none" else reset_hook,
                  boot_trigger_us=boot_trigger_us, doppler_build=doppler_build)
    from radar_hal.emulator import Position2GoEmulator
    try:  # refuse a bad combination before anything is served
        Position2GoEmulator(**device)
    except ValueError as exc:
        raise CliError(f"emulate: {exc}", 2) from None
    if len(clock_drift_ppm) > count:
        raise click.BadParameter(f"give at most --count ({count}) values", param_hint="--clock-drift-ppm")
    timing = _BoardTiming(readout_ms, tuple(clock_drift_ppm), link_bytes_per_s, link_latency_ms, link_jitter_ms)
    if flight_t0_s is None:
        flight_t0_s = time.monotonic()
    if frame_kind == "sim" and seed < 0:
        raise click.BadParameter("must be >= 0 for the simulator", param_hint="--seed")
    if board_index is not None and board_index >= count:
        raise click.BadParameter(f"must be below --count ({count})", param_hint="--board-index")
    done = threading.Event()
    previous = {}
    if _main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda *a: done.set())
    try:
        if board_index is None and count > 1:
            parent = click.get_current_context().parent
            verbose = (parent.params.get("verbose") or 0) if parent is not None else 0
            _serve_in_processes(count, seed, deaf_timeout_s, frame_kind, flight_t0_s, done, verbose, timing,
                                click.get_current_context())
        else:
            indices = range(count) if board_index is None else [board_index]
            # a per-board process also ends when the process that started it is gone (killed without a signal)
            parent = os.getppid() if board_index is not None else None
            _serve_here(indices, seed, deaf_timeout_s, frame_kind, flight_t0_s, done, parent, timing, device)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _serve_here(indices, seed: int, deaf_timeout_s: float, frame_kind: str, flight_t0_s: float,
                done: threading.Event, parent_pid: int | None = None, timing: _BoardTiming = _BoardTiming(),
                device: dict | None = None) -> None:
    from radar_hal.emulator import Position2GoEmulator
    from radar_hal.pty_server import PtyServer

    servers = []
    try:
        for i in indices:
            kw = timing.emulator_kwargs(i)
            source = _frame_source(i, seed, flight_t0_s, kw["readout_s"]) if frame_kind == "sim" else None
            emulator = Position2GoEmulator(source, clock=time.monotonic, deaf_timeout_s=deaf_timeout_s,
                                           seed=seed * 2 + i, **kw, **(device or {}))
            server = PtyServer(emulator)
            server.start()
            servers.append((BOARD_NAMES[i], server))
            click.echo(server.device_path)
            sys.stdout.flush()
            _err(f"emulated Position2Go {BOARD_NAMES[i]} on {server.device_path}")
        gc.freeze()  # the set-up objects never become garbage: spare every full collection from walking them
        while not done.wait(0.5):
            if parent_pid is not None and os.getppid() != parent_pid:
                break
            failed = next(((n, s) for n, s in servers if s.error is not None), None)
            if failed is not None:
                raise CliError(f"emulated Position2Go {failed[0]} failed: {_first_line(failed[1].error)}", 1)
    finally:
        for name, server in servers:
            server.close()
            emu = server.emulator
            _err(f"emulated Position2Go {name}: {emu.frames_sent} frames sent, {emu.frames_overwritten} overwritten "
                 f"before the host fetched them (host up to {emu.host_late_max_s * 1e3:.1f} ms late)")
            for o in emu.overwrites:
                since = (f"{(o.request_s - o.previous_sent_s) * 1e3:.1f} ms after the frame before was sent"
                         if math.isfinite(o.previous_sent_s) else "before any frame was sent")
                logging.getLogger("radar_hal.emulator").info(
                    "%s: frames %d…%d overwritten unfetched; the host's request came at %.6f s (monotonic), "
                    "%s (emulator lag credited %.1f ms)", name, o.first, o.first + o.count - 1, o.request_s, since,
                    o.lag_s * 1e3)


def _device_args(ctx: click.Context) -> list[str]:
    """The device options of ``ctx`` (the emulate command) as command-line words, for a per-board process."""
    words = []
    for param in ctx.command.params:
        if param.name in ("count", "seed", "deaf_timeout_s", "frame_kind", "board_index", "flight_t0_s",
                          "readout_ms", "clock_drift_ppm", "link_bytes_per_s", "link_latency_ms", "link_jitter_ms") \
                or ctx.get_parameter_source(param.name) != click.core.ParameterSource.COMMANDLINE:
            continue
        value = ctx.params[param.name]
        if param.is_flag and param.secondary_opts:
            words.append(param.opts[0] if value else param.secondary_opts[0])
        elif param.is_flag:
            if value:
                words.append(param.opts[0])
        else:
            words += [param.opts[0], str(value)]
    return words


def _serve_in_processes(count: int, seed: int, deaf_timeout_s: float, frame_kind: str, flight_t0_s: float,
                        done: threading.Event, verbose: int, timing: _BoardTiming = _BoardTiming(),
                        ctx: click.Context | None = None) -> None:
    """One child process per board; their device paths are printed in board order as each becomes ready."""
    import subprocess

    base = [sys.executable, "-c", "from mifly.cli.main import main; main()", "radar"] + ["-v"] * verbose + [
        "emulate", "--count", str(count), "--seed", str(seed), "--deaf-timeout-s", repr(deaf_timeout_s),
        "--frames", frame_kind, "--flight-t0-s", repr(flight_t0_s)] + timing.argv() + (_device_args(ctx) if ctx else [])
    children = []
    try:
        for i in range(count):
            children.append(subprocess.Popen(base + ["--board-index", str(i)], stdout=subprocess.PIPE, text=True,
                                             stdin=subprocess.DEVNULL))
        for i, child in enumerate(children):
            line = child.stdout.readline()  # the child prints its path when ready, or exits with its error
            if not line:
                raise CliError(f"emulated Position2Go {BOARD_NAMES[i]} did not start (exit code {child.wait()})", 1)
            click.echo(line.strip())
            sys.stdout.flush()
        while not done.wait(0.5):
            for i, child in enumerate(children):
                if child.poll() is not None:
                    raise CliError(f"emulated Position2Go {BOARD_NAMES[i]} stopped (exit code {child.returncode})",
                                   1)
    finally:
        for child in children:
            if child.poll() is None:
                child.terminate()
        for child in children:
            try:
                child.wait(timeout=10)
            except subprocess.TimeoutExpired:
                child.kill()
                child.wait()
            child.stdout.close()
