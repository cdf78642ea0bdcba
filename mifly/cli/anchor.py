"""``mifly anchor``: find, read, provision and verify MiFly anchors, and serve the firmware emulator.

PORT is a device path or pyserial URL, ``auto`` (the single anchor found by USB VID/PID; refuses to guess between
several) or ``serial:<number>`` (the anchor with that USB serial number). Exit codes: 0 done, 2 bad input,
3 no or ambiguous port / port unusable, 4 the anchor refused (ERR), 5 no or malformed reply, 6 the frequency planner
rejects the frequencies (``--force`` overrides), 40 the anchor did not confirm the settings in time (verify).
"""
from __future__ import annotations

import json
import os
import signal
import sys
import tempfile
import threading
from contextlib import contextmanager
from importlib.metadata import PackageNotFoundError, version

import click

from anchor_fw.client import (CHANNELS, AnchorClient, AnchorError, AnchorProtocolError, AnchorReplyError,
                              AnchorSettings, AnchorTimeout, settings_with, validate_channel)
from anchor_fw.discovery import ANCHOR_PID, ANCHOR_VID, DiscoveryError, list_anchors, resolve_port
from mifly.cli.errors import CliError

EXIT_BAD_INPUT = 2
EXIT_PORT = 3
EXIT_REFUSED = 4
EXIT_NO_REPLY = 5
EXIT_PLANNER = 6
EXIT_NOT_CONFIRMED = 40


def _tool_name() -> str:
    try:
        return f"mifly {version('mifly')}"
    except PackageNotFoundError:
        return "mifly"


def _usb_id(text: str) -> int:
    try:
        value = int(text, 16)
    except ValueError:
        raise click.BadParameter(f"not a hexadecimal USB id: {text!r}") from None
    if not 0 <= value <= 0xFFFF:
        raise click.BadParameter(f"USB id out of range: {text!r}")
    return value


class _Options:
    def __init__(self, timeout_s, retries, vid, pid):
        self.timeout_s, self.retries, self.vid, self.pid = timeout_s, retries, vid, pid


class _OneLineErrors(click.Group):
    """Turns a subcommand's usage errors into one-line CliErrors (exit 2) instead of click's usage block."""

    def invoke(self, ctx):
        try:
            return super().invoke(ctx)
        except click.UsageError as exc:
            sub = f" {ctx.invoked_subcommand}" if ctx.invoked_subcommand else ""
            raise CliError(f"{exc.format_message()} (see `mifly anchor{sub} --help`)", EXIT_BAD_INPUT) from None
        except click.ClickException as exc:
            raise CliError(exc.format_message(), exc.exit_code) from None


@click.group("anchor", cls=_OneLineErrors)
@click.option("--timeout", "timeout_s", type=float, default=1.0, show_default=True,
              help="Seconds to wait for each reply.")
@click.option("--retries", type=int, default=2, show_default=True, help="Resends after a timeout.")
@click.option("--vid", default=f"{ANCHOR_VID:04x}", show_default=True, help="USB vendor id of anchors (hex).")
@click.option("--pid", default=f"{ANCHOR_PID:04x}", show_default=True, help="USB product id of anchors (hex).")
@click.pass_context
def anchor(ctx, timeout_s, retries, vid, pid):
    """Provision MiFly anchors (H/V modulation frequency, duty, enable) over USB serial."""
    if not timeout_s > 0:
        raise click.BadParameter("must be > 0", param_hint="--timeout")
    if retries < 0:
        raise click.BadParameter("must be >= 0", param_hint="--retries")
    ctx.obj = _Options(timeout_s, retries, _usb_id(vid), _usb_id(pid))


@contextmanager
def _connect(opts: _Options, port: str):
    """An open AnchorClient on PORT; device errors become one-line CliErrors with their exit codes."""
    try:
        device = resolve_port(port, vid=opts.vid, pid=opts.pid)
    except DiscoveryError as exc:
        raise CliError(str(exc), EXIT_PORT) from None
    client = AnchorClient(device, timeout_s=opts.timeout_s, retries=opts.retries)
    try:
        try:
            client.open()
        except AnchorError as exc:
            raise CliError(f"{exc}; check the port (`mifly anchor list`) and that no other program holds it",
                           EXIT_PORT) from None
        yield client
    except AnchorReplyError as exc:
        raise CliError(f"{device}: {exc}", EXIT_REFUSED) from None
    except AnchorTimeout as exc:
        raise CliError(f"{device}: {exc}; is the anchor firmware running (see hw_docs/anchor.md, first boot)?",
                       EXIT_NO_REPLY) from None
    except AnchorProtocolError as exc:
        raise CliError(f"{device}: {exc}", EXIT_NO_REPLY) from None
    except AnchorError as exc:
        raise CliError(f"{device}: {exc}", EXIT_PORT) from None
    finally:
        client.close()


def _echo_json(data) -> None:
    click.echo(json.dumps(data, indent=2, sort_keys=True))


# --- list / info / get ----------------------------------------------------------------------------------------

@anchor.command("list")
@click.option("--json", "as_json", is_flag=True, help="Print JSON.")
@click.pass_obj
def list_cmd(opts: _Options, as_json):
    """List connected anchors (USB VID/PID match, with serial numbers)."""
    found = list_anchors(vid=opts.vid, pid=opts.pid)
    if as_json:
        _echo_json([a.to_dict() for a in found])
        return
    if not found:
        click.echo(f"no anchors with VID:PID {opts.vid:04x}:{opts.pid:04x}", err=True)
        return
    for a in found:
        click.echo(f"{a.device}\tserial={a.serial_number or '?'}\t{a.description or ''}")


def _number(text) -> float:
    """A reply field as a number; NaN when the anchor sent something else (device text never raises here)."""
    try:
        return float(text)
    except (TypeError, ValueError):
        return float("nan")


def _describe_channels(status: dict) -> list[str]:
    lines = []
    for ch in CHANNELS:
        n = ch.lower()
        if status.get(f"{n}_running") == "1":
            exact = "exact" if status.get(f"{n}_exact") == "1" else "NOT exact"
            lines.append(f"  {ch}: {status.get(f'{n}_achieved_hz')} Hz ({exact}), duty "
                         f"{status.get(f'{n}_achieved_duty')}")
        else:
            lines.append(f"  {ch}: off")
    return lines


@anchor.command("info")
@click.argument("port")
@click.option("--json", "as_json", is_flag=True, help="Print JSON {id, status}.")
@click.pass_obj
def info(opts: _Options, port, as_json):
    """Identify the anchor on PORT and show what it outputs now."""
    with _connect(opts, port) as c:
        ident = c.identify()
        status = c.status()
    if as_json:
        _echo_json({"id": ident, "status": status})
        return
    click.echo(f"anchor {ident.get('anchor_id')} uid={ident.get('uid')} firmware {ident.get('fw')} "
               f"protocol {ident.get('proto')} on {c.port}")
    click.echo(f"config source {status.get('source')}, outputs {status.get('outputs')}, sysclk "
               f"{status.get('sysclk_hz')} Hz, uptime {_number(status.get('uptime_ms')) / 1000:.1f} s, "
               f"{'saved' if status.get('saved') == '1' else 'NOT saved'}, "
               f"{'active' if status.get('active') == '1' else 'NOT active'}")
    for line in _describe_channels(status):
        click.echo(line)


def _settings_text(s: AnchorSettings) -> list[str]:
    lines = [f"anchor_id {s.anchor_id}", f"sysclk_hz {'auto' if s.sysclk_hz == 0 else s.sysclk_hz}"]
    for ch in CHANNELS:
        c = s.channels[ch]
        lines.append(f"{ch}: {c.f_hz:g} Hz, duty {c.duty:g}, {'enabled' if c.enabled else 'disabled'}")
    return lines


@anchor.command("get")
@click.argument("port")
@click.option("--json", "as_json", is_flag=True, help="Print JSON.")
@click.pass_obj
def get(opts: _Options, port, as_json):
    """Show the anchor's settings (and whether they are active and saved)."""
    with _connect(opts, port) as c:
        fields = c.get()
    s = AnchorSettings.from_fields(fields)
    if as_json:
        from anchor_fw.settings_yaml import settings_to_data
        _echo_json({"settings": settings_to_data(s), "active": fields.get("active") == "1",
                    "saved": fields.get("saved") == "1"})
        return
    for line in _settings_text(s):
        click.echo(line)
    click.echo(f"{'active' if fields.get('active') == '1' else 'NOT active'}, "
               f"{'saved' if fields.get('saved') == '1' else 'NOT saved'}")


# --- writing ---------------------------------------------------------------------------------------------------

def _planner_check(want: AnchorSettings, radar, max_range_m: float, force: bool) -> list[str]:
    """Problems the frequency planner finds for want's H/V pair; CliError unless ``force``."""
    from anchor_fw.planner import check_frequencies

    h, v = want.channels["H"], want.channels["V"]
    duty = h.duty if abs(h.duty - v.duty) < 1e-12 else max((h.duty, v.duty), key=lambda d: abs(d - 0.5))
    problems = check_frequencies(h.f_hz, v.f_hz, radar, max_range_m=max_range_m, duty=duty)
    if problems and not force:
        more = f" (and {len(problems) - 1} more problems)" if len(problems) > 1 else ""
        raise CliError(f"the frequency planner rejects H {h.f_hz:g} Hz / V {v.f_hz:g} Hz: {problems[0]}{more};"
                       " choose others (`mifly anchor plan` finds a clean pair) or pass --force", EXIT_PLANNER)
    return problems


def _write_and_verify(c: AnchorClient, want: AnchorSettings, *, save: bool, verify_timeout_s: float) -> dict:
    reply = c.set(want.to_fields(), apply=True)
    if save:
        c.save()
    c.enable_outputs()   # outputs start off after a boot without a saved configuration
    result = c.verify(want, timeout_s=verify_timeout_s, require_saved=save)
    if not result.confirmed:
        raise CliError(f"{c.port}: the anchor did not confirm the settings within {verify_timeout_s:g} s: "
                       + "; ".join(result.mismatches), EXIT_NOT_CONFIRMED)
    return {"set": reply, "status": result.status}


def _report_written(c: AnchorClient, status: dict, saved: bool, warnings: list[str]) -> None:
    for w in warnings:
        click.echo(f"warning (--force): {w}", err=True)
    click.echo(f"{c.port}: confirmed, {'saved to flash' if saved else 'active but NOT saved'}; outputs "
               f"{status.get('outputs')}, sysclk {status.get('sysclk_hz')} Hz")
    for line in _describe_channels(status):
        click.echo(line)


def _write_options(f):
    for opt in reversed([
        click.option("--max-range", "max_range_m", type=float, default=5.0, show_default=True,
                     help="Farthest drone-anchor range the planner must keep clean, m."),
        click.option("--samples", type=int, default=None, help="Radar samples per chirp [64]."),
        click.option("--bandwidth-hz", type=float, default=None, help="Radar swept bandwidth, Hz [200e6]."),
        click.option("--ramp-time-s", type=float, default=None, help="Radar ramp time, s [300e-6]."),
        click.option("--force", is_flag=True, help="Write even if the frequency planner rejects the pair."),
        click.option("--no-save", is_flag=True, help="Apply now but do not save to flash."),
        click.option("--verify-timeout", "verify_timeout_s", type=float, default=5.0, show_default=True,
                     help="Seconds to wait for the anchor to confirm."),
    ]):
        f = opt(f)
    return f


def _radar(samples, bandwidth_hz, ramp_time_s):
    if samples is None and bandwidth_hz is None and ramp_time_s is None:
        return None
    from mifly.cli.anchor_plan import radar_from_options
    return radar_from_options(samples=samples, bandwidth_hz=bandwidth_hz, ramp_time_s=ramp_time_s)


@anchor.command("set")
@click.argument("port")
@click.option("--h", "f_h_hz", type=float, default=None, help="H channel frequency, Hz.")
@click.option("--v", "f_v_hz", type=float, default=None, help="V channel frequency, Hz.")
@click.option("--duty", type=float, default=None, help="Duty of both channels (fraction re-emitting).")
@click.option("--h-duty", type=float, default=None, help="Duty of H only.")
@click.option("--v-duty", type=float, default=None, help="Duty of V only.")
@click.option("--enable", "enable", type=click.Choice(["h", "v", "both", "none"]), default=None,
              help="Which channels modulate [unchanged; a channel given a frequency is enabled].")
@click.option("--anchor-id", type=int, default=None, help="Anchor id 0..255.")
@click.option("--sysclk-hz", default=None, help="RP2040 clock: 'auto' or Hz the PLL can make.")
@_write_options
@click.pass_obj
def set_cmd(opts: _Options, port, f_h_hz, f_v_hz, duty, h_duty, v_duty, enable, anchor_id, sysclk_hz, max_range_m,
            samples, bandwidth_hz, ramp_time_s, force, no_save, verify_timeout_s):
    """Set H/V frequencies (and duty, enable, id), save, and verify by reading back."""
    if all(x is None for x in (f_h_hz, f_v_hz, duty, h_duty, v_duty, enable, anchor_id, sysclk_hz)):
        raise click.UsageError("nothing to set: give --h and/or --v (or --duty, --enable, --anchor-id)")
    if duty is not None and (h_duty is not None or v_duty is not None):
        raise click.UsageError("--duty sets both channels; do not combine it with --h-duty/--v-duty")
    changes: dict[str, dict] = {"H": {}, "V": {}}
    for ch, f, d in (("H", f_h_hz, h_duty if h_duty is not None else duty),
                     ("V", f_v_hz, v_duty if v_duty is not None else duty)):
        if f is not None:
            changes[ch]["f_hz"] = f
            changes[ch]["enabled"] = True
        if d is not None:
            changes[ch]["duty"] = d
    if enable is not None:
        changes["H"]["enabled"] = enable in ("h", "both")
        changes["V"]["enabled"] = enable in ("v", "both")
    clock = None
    if sysclk_hz is not None:
        if sysclk_hz == "auto":
            clock = 0
        else:
            try:
                clock = int(sysclk_hz)
            except ValueError:
                raise ValueError(f"--sysclk-hz must be 'auto' or an integer Hz, got {sysclk_hz!r}") from None
    radar = _radar(samples, bandwidth_hz, ramp_time_s)
    for ch in CHANNELS:   # local validation before touching the wire
        validate_channel(ch, changes[ch].get("f_hz"), changes[ch].get("duty"))
    with _connect(opts, port) as c:
        current = c.get_settings()
        want = settings_with(current, anchor_id=anchor_id, sysclk_hz=clock, channels=changes)
        want.validate()
        warnings = _planner_check(want, radar, max_range_m, force)
        result = _write_and_verify(c, want, save=not no_save, verify_timeout_s=verify_timeout_s)
        _report_written(c, result["status"], not no_save, warnings)


@anchor.command("apply")
@click.argument("port")
@click.argument("file", type=click.File("r"))
@_write_options
@click.pass_obj
def apply_cmd(opts: _Options, port, file, max_range_m, samples, bandwidth_hz, ramp_time_s, force, no_save,
              verify_timeout_s):
    """Write the settings of a YAML FILE (from `dump`; '-' reads stdin), save, and verify."""
    from anchor_fw.settings_yaml import loads

    partial = loads(file.read())
    radar = _radar(samples, bandwidth_hz, ramp_time_s)
    with _connect(opts, port) as c:
        current = c.get_settings()
        want = settings_with(current, anchor_id=partial.anchor_id, sysclk_hz=partial.sysclk_hz,
                             channels={ch: {"f_hz": s.f_hz, "duty": s.duty, "enabled": s.enabled}
                                       for ch, s in partial.channels.items()})
        warnings = _planner_check(want, radar, max_range_m, force)
        result = _write_and_verify(c, want, save=not no_save, verify_timeout_s=verify_timeout_s)
        _report_written(c, result["status"], not no_save, warnings)


@anchor.command("dump")
@click.argument("port")
@click.option("-o", "--output", type=click.File("w"), default="-", show_default=True,
              help="YAML file to write ('-' is stdout).")
@click.pass_obj
def dump(opts: _Options, port, output):
    """Write the anchor's settings and status (with provenance) as YAML."""
    from anchor_fw.settings_yaml import dump_document, dumps

    with _connect(opts, port) as c:
        ident = c.identify()
        settings = c.get_settings()
        status = c.status()
    output.write(dumps(dump_document(settings, status, ident, port=c.port, tool=_tool_name())))


@anchor.command("verify")
@click.argument("port")
@click.argument("file", type=click.File("r"), required=False)
@click.option("--h", "f_h_hz", type=float, default=None, help="Expected H frequency, Hz.")
@click.option("--v", "f_v_hz", type=float, default=None, help="Expected V frequency, Hz.")
@click.option("--duty", type=float, default=None, help="Expected duty of both channels.")
@click.option("--timeout-s", "verify_timeout_s", type=float, default=10.0, show_default=True,
              help="Seconds to keep reading back before giving up (exit 40).")
@click.option("--allow-unsaved", is_flag=True, help="Do not require the settings to be saved in flash.")
@click.pass_obj
def verify(opts: _Options, port, file, f_h_hz, f_v_hz, duty, verify_timeout_s, allow_unsaved):
    """Read back until the anchor confirms the expected settings (FILE or --h/--v, else its own saved ones).

    Confirmed means: settings equal, active and saved, and every enabled channel's PWM really outputs the
    frequency the firmware's plan gives. Exit 40 if not confirmed within --timeout-s.
    """
    from anchor_fw.settings_yaml import loads

    if file is not None and any(x is not None for x in (f_h_hz, f_v_hz, duty)):
        raise click.UsageError("give either FILE or --h/--v/--duty, not both")
    partial = loads(file.read()) if file is not None else None
    with _connect(opts, port) as c:
        current = c.get_settings()
        if partial is not None:
            want = settings_with(current, anchor_id=partial.anchor_id, sysclk_hz=partial.sysclk_hz,
                                 channels={ch: {"f_hz": s.f_hz, "duty": s.duty, "enabled": s.enabled}
                                           for ch, s in partial.channels.items()})
        else:
            changes = {"H": {}, "V": {}}
            for ch, f in (("H", f_h_hz), ("V", f_v_hz)):
                if f is not None:
                    changes[ch].update(f_hz=f, enabled=True)
                if duty is not None:
                    changes[ch]["duty"] = duty
            want = settings_with(current, channels=changes)
        want.validate()
        result = c.verify(want, timeout_s=verify_timeout_s, require_saved=not allow_unsaved)
    if not result.confirmed:
        raise CliError(f"{c.port}: not confirmed after {result.attempts} read-backs in {verify_timeout_s:g} s: "
                       + "; ".join(result.mismatches), EXIT_NOT_CONFIRMED)
    click.echo(f"{c.port}: confirmed ({result.attempts} read-back{'s' if result.attempts != 1 else ''})")
    for line in _describe_channels(result.status):
        click.echo(line)


@anchor.command("outputs")
@click.argument("port")
@click.argument("state", type=click.Choice(["on", "off"]))
@click.pass_obj
def outputs(opts: _Options, port, state):
    """Switch the modulation outputs on or off now (not saved; at boot they follow the saved configuration)."""
    with _connect(opts, port) as c:
        reply = c.enable_outputs() if state == "on" else c.disable_outputs()
    click.echo(f"outputs {reply.get('outputs')}, modulating {reply.get('modulating')}")


@anchor.command("reboot")
@click.argument("port")
@click.option("--reconnect-timeout", "reconnect_timeout_s", type=float, default=10.0, show_default=True,
              help="Seconds to wait for the anchor to come back.")
@click.pass_obj
def reboot(opts: _Options, port, reconnect_timeout_s):
    """Reboot the anchor and wait until it answers again."""
    with _connect(opts, port) as c:
        ident = c.reboot(wait=True, reconnect_timeout_s=reconnect_timeout_s)
        status = c.status()
    click.echo(f"anchor {ident.get('anchor_id')} back, config source {status.get('source')}, outputs "
               f"{status.get('outputs')}")


# --- emulator ----------------------------------------------------------------------------------------------------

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


def _write_atomic(path: str, text: str) -> None:
    tmp = f"{path}.tmp"
    with open(tmp, "w") as fh:
        fh.write(text)
    os.replace(tmp, path)


@anchor.command("emulate")
@click.option("--flash-dir", type=click.Path(file_okay=False), default=None,
              help="Directory of the emulated flash (kept between runs) [a temporary one].")
@click.option("--modulation-file", type=click.Path(dir_okay=False), default=None,
              help="Keep this JSON file updated with what the emulated switches do (for a radar simulator).")
@click.option("--clock-error-ppm", type=float, default=0.0, show_default=True,
              help="Crystal error of the emulated board, reported with the modulation.")
def emulate(flash_dir, modulation_file, clock_error_ppm):
    """Serve the anchor firmware on a pseudo-terminal; prints its path first, runs until SIGINT/SIGTERM."""
    from anchor_fw.emulator import AnchorEmulator

    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGINT, signal.SIGTERM)}
    tmp = tempfile.TemporaryDirectory(prefix="mifly-anchor-flash-") if flash_dir is None else None
    published = {"text": None}
    emu = None

    def publish():
        if modulation_file and emu is not None:
            text = emu.modulation_json()
            if text != published["text"]:
                _write_atomic(modulation_file, text)
                published["text"] = text

    emu = AnchorEmulator(flash_dir or tmp.name, clock_error_ppm=clock_error_ppm, on_output=publish)
    try:
        device = emu.start()
        click.echo(device)
        sys.stdout.flush()
        click.echo(f"anchor emulator on {device}, flash in {flash_dir or tmp.name}; Ctrl-C to stop", err=True)
        while not stop.wait(0.5):
            if emu.crash is not None:
                raise CliError("the emulated firmware crashed (traceback above)", 1)
    finally:
        emu.stop()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        if tmp is not None:
            tmp.cleanup()


from mifly.cli.anchor_plan import plan  # noqa: E402  (the planner's command joins this group)

anchor.add_command(plan)
