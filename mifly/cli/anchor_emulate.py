"""``mifly anchor emulate``: the anchor firmware itself served on a pseudo-terminal, and what its switches do.

``--modulation-file`` keeps a JSON file of the emulated switches' state up to date (written atomically); the radar
simulator reads it through :func:`anchor_modulation`.
"""
from __future__ import annotations

import os
import signal
import sys
import tempfile
import threading

import click

from anchor_fw.client import CHANNELS
from mifly.cli.anchor_session import EXIT_BAD_INPUT
from mifly.cli.errors import CliError
from mifly.cli.outputs import check_output, write_output
from mifly.cli.params import FiniteFloat


def anchor_modulation(modulation: dict):
    """The radar simulator's AnchorModulation from :meth:`AnchorEmulator.modulation` output.

    A channel that does not modulate is ``enabled_*=False`` (its frequency is then irrelevant and left at the
    simulator's default).
    """
    from mifly.sim import AnchorModulation

    defaults = AnchorModulation()
    kw = {"clock_error_ppm": float(modulation.get("clock_error_ppm", 0.0))}
    for ch in CHANNELS:
        m = modulation[ch]
        n = ch.lower()
        on = bool(m["enabled"])
        kw[f"enabled_{n}"] = on
        kw[f"f_{n}_hz"] = float(m["f_hz"]) if on else getattr(defaults, f"f_{n}_hz")
        kw[f"duty_{n}"] = float(m["duty"]) if on else getattr(defaults, f"duty_{n}")
    return AnchorModulation(**kw)


def _check_writable_dir(path: str, option: str) -> None:
    """CliError (exit 2) unless path is, or can be made, a directory this process can create files in."""
    try:
        os.makedirs(path, exist_ok=True)
        fd, probe = tempfile.mkstemp(prefix=".mifly-probe-", dir=path)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise CliError(f"{option} {path} is not a usable directory: {exc.strerror or exc}", EXIT_BAD_INPUT) from None


@click.command("emulate")
@click.option("--flash-dir", type=click.Path(file_okay=False), default=None,
              help="Directory of the emulated flash (kept between runs) [a temporary one].")
@click.option("--modulation-file", type=click.Path(dir_okay=False), default=None,
              help="Keep this JSON file updated with what the emulated switches do (for a radar simulator).")
@click.option("--overwrite", is_flag=True, help="Replace --modulation-file if it exists.")
@click.option("--clock-error-ppm", type=FiniteFloat(-1000, 1000, unit="ppm"), default=0.0, show_default=True,
              help="Crystal error of the emulated board, reported with the modulation.")
def emulate(flash_dir, modulation_file, overwrite, clock_error_ppm):
    """Serve the anchor firmware on a pseudo-terminal; prints its path first, runs until SIGINT/SIGTERM.

    Unusable --flash-dir or --modulation-file paths are refused (exit 2) before anything is served.
    """
    from anchor_fw.emulator import AnchorEmulator

    if flash_dir is not None:
        _check_writable_dir(flash_dir, "--flash-dir")
    target = None
    if modulation_file:
        target = check_output(modulation_file, "--modulation-file", overwrite=overwrite)
    tmp = tempfile.TemporaryDirectory(prefix="mifly-anchor-flash-") if flash_dir is None else None
    published = {"text": None, "error": None}
    emu = None

    def publish():
        if modulation_file and emu is not None and published["error"] is None:
            text = emu.modulation_json()
            if text != published["text"]:
                try:
                    write_output(target, text)
                except CliError as exc:      # reported by the main loop; the firmware thread keeps serving
                    published["error"] = str(exc)
                    return
                published["text"] = text

    emu = AnchorEmulator(flash_dir or tmp.name, clock_error_ppm=clock_error_ppm, on_output=publish)
    if modulation_file:
        try:   # written now (switches still idle), through a sibling temporary file: both must be creatable
            write_output(target, emu.modulation_json())
            target = target.written()
        except CliError:
            if tmp is not None:
                tmp.cleanup()
            raise
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        device = emu.start()
        click.echo(device)
        sys.stdout.flush()
        click.echo(f"anchor emulator on {device}, flash in {flash_dir or tmp.name}; Ctrl-C to stop", err=True)
        while not stop.wait(0.5):
            if emu.crash is not None:
                raise CliError("the emulated firmware crashed (traceback above)", 1)
            if published["error"] is not None:
                raise CliError(f"{published['error']} (while serving)", 1)
    finally:
        emu.stop()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        if tmp is not None:
            tmp.cleanup()
