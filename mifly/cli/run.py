"""``mifly run``: the live pipeline on the companion computer — two radars and a flight controller.

Exit codes: 0 ok · 2 bad arguments / unusable calibration or anchor file · 3 no such port / no board · 4 port busy or
no permission · 5 not a Position2Go · 6 unexpected firmware answer · 7 board lost for good · 10 MAVLink connection
cannot be opened · 11 cannot write the recording · 12 fell behind (pairs lost to lateness; printed after the
summary).
"""
from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import sys
import threading
import time

import click

from mifly.cli.errors import CliError
from mifly.cli.params import FiniteFloat
from mifly.field.session import BoardAccess, SessionError, run_field

EXIT_MAVLINK = 10
EXIT_RECORD = 11
EXIT_BEHIND = 12


# --- settings helpers (shared with localize and rehearse) ---------------------------------------------------------
def load_calibration_file(path: str):
    """A Calibration from a calibration file (the versioned YAML/JSON of ``calibration.file``)."""
    from calibration.file import load_calibration

    return load_calibration(path)


def anchor_f_mod(h_hz: float | None, v_hz: float | None, anchor_file: str | None) -> tuple[dict, dict | None, str]:
    """``({"H": Hz, "V": Hz}, anchor settings as data or None, source)`` from the options."""
    if anchor_file is not None:
        if h_hz is not None or v_hz is not None:
            raise click.UsageError("give either --anchor FILE or --anchor-h-hz/--anchor-v-hz, not both")
        from anchor_fw import settings_yaml

        try:
            with open(anchor_file, encoding="utf-8") as fh:
                text = fh.read()
        except OSError as exc:
            raise CliError(f"cannot read anchor file {anchor_file}: {exc.strerror or exc}", 2) from None
        try:
            settings = settings_yaml.loads(text)
        except ValueError as exc:
            raise CliError(f"{anchor_file}: {exc}", 2) from None
        missing = [ch for ch in ("H", "V") if ch not in settings.channels or not settings.channels[ch].enabled]
        if missing:
            raise CliError(f"{anchor_file}: channel(s) {', '.join(missing)} missing or disabled: the localizer needs "
                           "both the H and V modulation", 2)
        return ({ch: float(settings.channels[ch].f_hz) for ch in ("H", "V")},
                settings_yaml.settings_to_data(settings), f"--anchor {anchor_file}")
    if h_hz is None or v_hz is None:
        raise click.UsageError("the anchor's modulation: give --anchor-h-hz and --anchor-v-hz, or --anchor FILE "
                               "(the YAML of `mifly anchor dump`)")
    return {"H": float(h_hz), "V": float(v_hz)}, None, "--anchor-h-hz/--anchor-v-hz"


def anchor_options(command):
    """The anchor's modulation options of a command that localizes — ``--anchor-h-hz``, ``--anchor-v-hz`` and
    ``--anchor FILE`` (parameters ``anchor_h_hz``, ``anchor_v_hz``, ``anchor_file``; read by :func:`anchor_f_mod`)."""
    options = (
        click.option("--anchor-h-hz", type=FiniteFloat(0, lo_open=True), default=None,
                     help="The anchor's H modulation frequency."),
        click.option("--anchor-v-hz", type=FiniteFloat(0, lo_open=True), default=None,
                     help="The anchor's V modulation frequency."),
        click.option("--anchor", "anchor_file", type=click.Path(dir_okay=False), default=None,
                     help="The anchor's settings: the YAML of `mifly anchor dump` (instead of "
                          "--anchor-h-hz/--anchor-v-hz)."),
    )
    for option in reversed(options):  # as stacked decorators: the first option is listed first
        command = option(command)
    return command


def resolve_heading(heading_deg: float | None, calibration) -> tuple[float, str]:
    """The anchor heading and where it came from (the option wins over the calibration file)."""
    if heading_deg is not None:
        return float(heading_deg), "--anchor-heading-deg"
    if calibration is not None and calibration.heading_deg is not None:
        return float(calibration.heading_deg), "calibration heading_deg"
    raise click.UsageError("the anchor heading is unknown: give --anchor-heading-deg DEG (compass heading of the "
                           "anchor frame's +y axis) or a --calibration file with heading_deg")


def command_line() -> list[str]:
    """The invoking command as argv words, rebuilt from the current click context's parameters (what was given,
    not defaults) — ``sys.argv`` is not the command when the CLI runs in-process."""
    ctx = click.get_current_context(silent=True)
    if ctx is None:
        return ["mifly"] + [str(a) for a in sys.argv[1:]]
    words = ctx.command_path.split()
    words[0] = "mifly"
    for p in ctx.command.params:
        v = ctx.params.get(p.name)
        source = ctx.get_parameter_source(p.name)
        if source is not None and source.name == "DEFAULT":
            continue
        flag = max(p.opts, key=len)
        if getattr(p, "is_flag", False) or getattr(p, "count", False):
            if v:
                words += [flag] * (int(v) if getattr(p, "count", False) else 1)
        elif v is not None:
            words += [flag, f"{v:g}" if isinstance(v, float) else str(v)]
    return words


# --- status display -------------------------------------------------------------------------------------------------
def _fmt(v, spec=".1f", none="-"):
    return none if v is None or (isinstance(v, float) and not math.isfinite(v)) else format(v, spec)


def status_lines(s: dict) -> list[str]:
    """The status as plain text lines (log lines off a terminal, the panel's rows on one)."""
    lines = [f"anchor heading {s['heading_deg']:g}° (from {s['heading_source']})"] if "heading_deg" in s else []
    for n, r in s["radars"].items():
        lines.append(f"radar {n}: {r['rate_hz']:.0f} frames/s, {r['frames']} frames, {r['dropped']} dropped, "
                     f"{r['reconnects']} reconnects, SNR {_fmt(r['snr_db'])} dB, {r.get('lag_ms', 0):.0f} ms behind its "
                     "schedule" + ("  SILENT" if r["silent"] else ""))
    p = s.get("last_pose")
    pose = ("-" if p is None else "x {:+.3f} y {:+.3f} z {:+.3f} m  roll {:+.1f} pitch {:+.1f} yaw {:+.1f}°".format(
        *p["position_m"], *p["rpy_deg"]))
    lines.append(f"fixes {s['fixes']}/{s['pairs']} pairs, sent {s['sent']}, resets {s['resets']} "
                 f"(reset_counter {s['reset_counter']}); last pose: {pose}")
    lat = s["latency_ms"]
    lines.append(f"MAVLink {'up' if s['link']['up'] else 'DOWN'} ({s['link']['reason']}); latency p50 "
                 f"{_fmt(lat['p50'], '.2f')} ms, p99 {_fmt(lat['p99'], '.2f')} ms")
    if "stages_ms" in s:
        st = s["stages_ms"]
        lines.append(f"attitude {s.get('attitude_hz', 0):.0f} Hz ({s.get('attitude_propagated', 0)} fixes propagated); "
                     "stages p99 ms: " + ", ".join(f"{k} {_fmt(st[k]['p99'], '.2f')}" for k in
                                                  ("pairing", "wait", "attitude", "fix", "send"))
                     + (f"; BEHIND: {s['behind']} pairs dropped" if s.get("behind") else ""))
    if s["nofix"]:
        lines.append("no fix: " + "; ".join(f"{k} ×{v}" for k, v in s["nofix"].items()))
    return lines


@contextlib.contextmanager
def live_session(stop: threading.Event, title: str = "mifly run"):
    """A live command's session: SIGINT and SIGTERM set ``stop`` (when run in the main thread; the previous
    handlers come back afterwards) and a :class:`StatusDisplay` titled ``title``, closed at the end, is yielded."""
    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda *a: stop.set())
    display = StatusDisplay(title=title)
    try:
        yield display
    finally:
        display.close()
        for sig, h in previous.items():
            signal.signal(sig, h)


class StatusDisplay:
    """A rich live panel on a terminal; one plain log line group per second otherwise. Writes to ``stream``."""

    def __init__(self, stream=None, *, title: str = "mifly run", clock=time.monotonic):
        self.stream = stream or sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.clock, self.title = clock, title
        self._last = -math.inf
        self._live = None
        if self.tty:
            from rich.console import Console
            from rich.live import Live

            self._live = Live(console=Console(file=self.stream), refresh_per_second=4, transient=False)
            self._live.start()

    def _panel(self, s: dict):
        from rich.panel import Panel
        from rich.table import Table

        t = Table.grid(padding=(0, 2))
        t.add_column(style="bold")
        t.add_column()
        for n, r in s["radars"].items():
            state = "[red]silent[/red]" if r["silent"] else f"{r['rate_hz']:.0f} frames/s"
            t.add_row(f"radar {n}", f"{state}  {r['frames']} frames  {r['dropped']} dropped  {r['reconnects']} "
                                    f"reconnects  SNR {_fmt(r['snr_db'])} dB  {r.get('lag_ms', 0):.0f} ms late")
        t.add_row("fixes", f"{s['fixes']} of {s['pairs']} pairs  sent {s['sent']}  resets {s['resets']} "
                           f"(reset_counter {s['reset_counter']})")
        p = s.get("last_pose")
        t.add_row("last pose", "-" if p is None else "x {:+.3f}  y {:+.3f}  z {:+.3f} m   roll {:+.1f}  pitch "
                                                     "{:+.1f}  yaw {:+.1f}°".format(*p["position_m"], *p["rpy_deg"]))
        link = "[green]up[/green]" if s["link"]["up"] else f"[red]down[/red] ({s['link']['reason']})"
        t.add_row("MAVLink", link)
        t.add_row("latency", f"p50 {_fmt(s['latency_ms']['p50'], '.2f')} ms  p99 {_fmt(s['latency_ms']['p99'], '.2f')}"
                             " ms")
        t.add_row("no fix", "; ".join(f"{k} ×{v}" for k, v in s["nofix"].items()) or "-")
        if "heading_deg" in s:
            t.add_row("heading", f"{s['heading_deg']:g}° (from {s['heading_source']})")
        return Panel(t, title=self.title)

    def update(self, s: dict) -> None:
        if self._live is not None:
            self._live.update(self._panel(s))
            return
        now = self.clock()
        if now - self._last < 1.0:
            return
        self._last = now
        for line in status_lines(s):
            self.stream.write(f"mifly: {line}\n")
        self.stream.flush()

    def close(self) -> None:
        if self._live is not None:
            self._live.stop()
            self._live = None


# --- the run --------------------------------------------------------------------------------------------------------
#: exit code of each kind of :class:`mifly.field.session.SessionError`.
SESSION_EXIT_CODES = {"settings": 2, "recording": EXIT_RECORD, "mavlink": EXIT_MAVLINK}


def cli_board_access():
    """The CLI's :class:`mifly.field.session.BoardAccess`: a board's failure ends as one line with its exit code."""
    from mifly.cli.radar_session import device_errors, jsonable, read_device_config

    return BoardAccess(errors=device_errors, describe=read_device_config, to_json=jsonable)


@contextlib.contextmanager
def session_errors():
    """A field session that cannot start (:class:`mifly.field.session.SessionError`) → one line, its exit code."""
    try:
        yield
    except SessionError as exc:
        raise CliError(str(exc), SESSION_EXIT_CODES[exc.kind]) from None


def _port(ctx, param, value):
    from mifly.cli.radar_session import _validate_port

    return _validate_port(value)


@click.command("run")
@click.option("--radar-h", "radar_h", required=True, callback=_port, metavar="PORT",
              help="The H radar: device path, pyserial URL, `auto` or `sn:SERIAL`.")
@click.option("--radar-v", "radar_v", required=True, callback=_port, metavar="PORT", help="The V radar (as --radar-h).")
@click.option("--mavlink", "mavlink_url", required=True, metavar="URL",
              help="pymavlink connection string: /dev/ttyACM0,921600 | udpin:0.0.0.0:14540 | udpout:HOST:PORT | "
                   "tcp:HOST:PORT.")
@anchor_options
@click.option("--calibration", "calibration_file", type=click.Path(dir_okay=False), default=None,
              help="Calibration file (default: identity calibration).")
@click.option("--anchor-heading-deg", type=FiniteFloat(-360, 360), default=None,
              help="Compass heading (clockwise from north) of the anchor frame's +y axis; overrides the "
                   "calibration's heading_deg.")
@click.option("--record", type=click.Path(dir_okay=False), default=None,
              help="Write a flight recording (.mcap, hw_docs/recording-format.md).")
@click.option("--seconds", type=FiniteFloat(0, lo_open=True), default=None, help="Stop after N s (default: Ctrl-C).")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON summary on stdout at the end.")
@click.option("--message", type=click.Choice(["odometry", "vision-position-estimate"]), default="odometry",
              show_default=True, help="What to send to the flight controller.")
@click.option("--frame-interval-ms", type=FiniteFloat(0, 60000, lo_open=True), default=None,
              help="Both radars' automatic-trigger interval (default: each board's minimum).")
@click.option("--overwrite", is_flag=True, help="Replace the --record file if it exists.")
@click.option("-v", "--verbose", count=True, help="Log pipeline, driver and link events on stderr.")
def run(radar_h, radar_v, mavlink_url, anchor_h_hz, anchor_v_hz, anchor_file, calibration_file, anchor_heading_deg,
        record, seconds, as_json, message, frame_interval_ms, overwrite, verbose):
    """Localize live from two radars and send ODOMETRY to the flight controller; record the flight.

    The status panel (stderr) shows each radar's frame rate, drops and SNR, the fix rate and NoFix reasons, the
    last pose, the MAVLink link and the latency (later frame of a pair arrived → its ODOMETRY bytes written).
    """
    f_mod, anchor_settings, anchor_source = anchor_f_mod(anchor_h_hz, anchor_v_hz, anchor_file)
    calibration = load_calibration_file(calibration_file) if calibration_file else None
    heading, heading_source = resolve_heading(anchor_heading_deg, calibration)
    if record is not None:
        if os.path.isdir(record):
            raise click.BadParameter(f"{record} is a directory", param_hint="--record")
        if os.path.exists(record) and not overwrite:
            raise CliError(f"{record} exists: choose another file or pass --overwrite", 2)
    configure_logging(verbose)
    stop = threading.Event()
    interval = None if frame_interval_ms is None else {"H": frame_interval_ms / 1e3, "V": frame_interval_ms / 1e3}
    with live_session(stop) as display, session_errors():
        summary = run_field(ports={"H": radar_h, "V": radar_v}, mavlink_url=mavlink_url, f_mod_hz=f_mod,
                            calibration=calibration, heading_deg=heading, heading_source=heading_source,
                            record=record, seconds=seconds, board_access=cli_board_access(), message=message,
                            anchor_settings=anchor_settings, anchor_source=anchor_source,
                            calibration_source=calibration_file, frame_interval_s=interval, command=command_line(),
                            stop=stop, on_status=display.update)
    out = summary.to_json()
    if as_json:
        click.echo(json.dumps(out))
    else:
        lat = out["latency_ms"]
        click.echo(f"{out['fixes']} fixes from {out['pairs']} pairs in {out['seconds']:.1f} s, {out['sent']} sent, "
                   f"{out['resets']} resets, stale sent {out['stale_sent']}; latency p50 {_fmt(lat['p50'], '.2f')} ms, "
                   f"p99 {_fmt(lat['p99'], '.2f')} ms" + (f" → {out['record']}" if out["record"] else ""))
    fell_behind(out)


def late_pairs(out: dict) -> int:
    """Pairs a run lost to lateness: dropped from a full backlog, skipped as too old when their turn came, or
    delivered late against their board's schedule (the summary's ``behind`` and its ``nofix`` counts)."""
    late = sum(int(v) for k, v in (out.get("nofix") or {}).items() if k.startswith(("skipped", "stale")))
    return late if late else int(out.get("behind") or 0)


def fell_behind(out: dict) -> None:
    """A run that fell behind says so: one line on stderr and exit code 12 (after its summary was printed)."""
    n = late_pairs(out)
    if n:
        raise CliError(f"fell behind: {n} of {out['pairs']} pairs lost to lateness (see the summary's nofix counts)",
                       EXIT_BEHIND)


def configure_logging(verbose: int) -> None:
    """Pipeline / driver / link events on stderr only when asked (-v)."""
    from mifly.cli.radar_session import configure_logging as radar_logging

    radar_logging(verbose)
    radar_logging(verbose, "mifly")
