"""``mifly run``: the live pipeline on the companion computer — two radars and a flight controller.

Exit codes: 0 ok · 2 bad arguments / unusable calibration, anchor or key file / one port for both radars · 3 no such
port / no board · 4 port busy or no permission · 5 not a Position2Go · 6 unexpected firmware answer · 7 board lost
for good · 10 MAVLink connection cannot be opened · 11 cannot write the recording · 12 fell behind (pairs lost to
lateness; printed after the summary) · 13 no pose reached the flight controller (none heard, or fixes made but none
sent; printed after the summary).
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
from mifly.cli.mavlink import link_security, link_security_options, trust_lines
from mifly.cli.params import FRAME_INTERVAL_MS, BoundedInt, FiniteFloat
from mifly.field.session import BoardAccess, SessionError, run_field

EXIT_MAVLINK = 10
EXIT_RECORD = 11
EXIT_BEHIND = 12
EXIT_NOTHING_SENT = 13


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
        check_anchor_settings(settings, anchor_file)
        return ({ch: float(settings.channels[ch].f_hz) for ch in ("H", "V")},
                settings_yaml.settings_to_data(settings), f"--anchor {anchor_file}")
    if h_hz is None or v_hz is None:
        raise click.UsageError("the anchor's modulation: give --anchor-h-hz and --anchor-v-hz, or --anchor FILE "
                               "(the YAML of `mifly anchor dump`)")
    return {"H": float(h_hz), "V": float(v_hz)}, None, "--anchor-h-hz/--anchor-v-hz"


def check_anchor_settings(settings, source: str) -> None:
    """The validation ``mifly anchor apply`` applies to a settings file (the firmware's limits, then the frequency
    planner on what the firmware's PWM will really output, with apply's default range), as one exit-2 line naming
    ``source``: an anchor file ``apply`` would refuse is refused here too."""
    from mifly.cli.anchor_provision import _planner_check

    try:
        settings.validate()
        problems = _planner_check(settings, None, 5.0, force=True)  # force: return the problems, not apply's hint
    except ValueError as exc:
        raise CliError(f"{source}: {exc}", 2) from None
    except CliError as exc:
        raise CliError(f"{source}: {exc}", 2) from None
    if problems:
        h, v = settings.channels["H"].f_hz, settings.channels["V"].f_hz
        more = f" (and {len(problems) - 1} more problems)" if len(problems) > 1 else ""
        raise CliError(f"{source}: the frequency planner rejects H {h:g} Hz / V {v:g} Hz, as `mifly anchor apply` "
                       f"does: {problems[0]}{more}", 2)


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


#: SiteSettings field → the option of ``run``, ``rehearse`` and ``localize`` that sets it (hw_docs/site.md §5).
SITE_OPTION_NAMES = {"consistency_p": "--site-consistency-p", "fuse_min_margin": "--site-fuse-margin",
                     "confirm_within_s": "--site-confirm-within-s", "bias_allowance_m": "--site-bias-allowance-m",
                     "evidence_memory_s": "--site-evidence-memory-s", "track_speed_m_s": "--site-max-speed-m-s",
                     "memory_s": "--site-memory-s", "scatter_window_s": "--site-scatter-window-s",
                     "evidence_min_pairs": "--site-evidence-min-pairs"}
_SITE_OPTION_HELP = {
    "consistency_p": "confidence of the test that the anchors' fixes of one pair agree (and of the track test): "
                     "higher rejects fewer fixes",
    "fuse_min_margin": "a fix detected below this many times its threshold (the edge of its anchor's cone) is not "
                       "fused while another anchor is detected at or above it (an anchor already fused stays above "
                       "3/4 of it)",
    "confirm_within_s": "an anchor not yet confirmed may take over alone from a pose at most this old, s; the "
                        "default is derived from the site: the closest two anchors' distance over "
                        "--site-max-speed-m-s, at most the track's memory (--site-memory-s); a given one is at "
                        "most that memory too",
    "bias_allowance_m": "the mean offset two anchors seen together may show without a fault (multipath, the cones' "
                        "edges), on top of their survey σ, m: a survey error below about 4.6× it is never flagged",
    "evidence_memory_s": "two anchors' accumulated disagreement is forgotten over this long, s",
    "track_speed_m_s": "the fastest the drone flies, m/s: a pose farther from the last one than this times its age "
                       "is refused as a jump",
    "memory_s": "how long the track (the last fused pose) is held, s: after it, a pose is taken without the "
                "track's test",
    "scatter_window_s": "each anchor's fixes over this long show the scatter its stated covariance leaves out, "
                        "which the fusion then adds (0: not used), s",
    "evidence_min_pairs": "pairs two anchors must be seen together before they are judged consistent with each "
                          "other or not",
}


def site_localizer_options(command=None, *, recorded: bool = False):
    """The site localizer's options (:data:`SITE_OPTION_NAMES`; parameters ``site_<field>``, read by
    :func:`site_settings_given`) — ``run`` and ``rehearse`` (default: the localizer's), ``localize`` with
    ``recorded`` (default: what the recording says the flight used)."""
    from mifly.core.site_settings import CONSISTENCY_P, LIMITS, SiteSettings

    d = SiteSettings()

    def decorate(cmd):
        for name in reversed(list(SITE_OPTION_NAMES)):
            if recorded:
                default = "the recording's"
            elif name == "confirm_within_s":
                default = "derived from the site"
            else:
                default = f"{getattr(d, name):g}"
            where = "On a site recording" if recorded else "With --site"
            help_text = f"{where}: {_SITE_OPTION_HELP[name]} [default: {default}]."
            if name == "consistency_p":
                kind = click.Choice([f"{p:g}" for p in CONSISTENCY_P])
            elif name == "evidence_min_pairs":
                kind = BoundedInt(*LIMITS[name][:2])
            else:
                lo, hi, lo_open, hi_open = LIMITS[name]
                kind = FiniteFloat(lo, hi, lo_open=lo_open, hi_open=hi_open)
            cmd = click.option(SITE_OPTION_NAMES[name], f"site_{name}", type=kind, default=None,
                               help=help_text)(cmd)
        return cmd
    return decorate if command is None else decorate(command)


def site_settings_given(options: dict) -> dict:
    """``{SiteSettings field: value}`` of the site localizer's options given (the ``site_<field>`` parameters of
    :func:`site_localizer_options`; those not given are left out)."""
    out = {}
    for name in SITE_OPTION_NAMES:
        v = options.get(f"site_{name}")
        if v is not None:
            out[name] = int(v) if name == "evidence_min_pairs" else float(v)
    return out


def site_settings_with(settings, given: dict):
    """``settings`` with the options ``given`` (:func:`site_settings_given`) set; the one check of the fields
    against each other (a take-over window above the track's memory) as a usage error naming the option."""
    given = {k: v for k, v in given.items() if v is not None}
    confirm = given.get("confirm_within_s", settings.confirm_within_s)
    memory = given.get("memory_s", settings.memory_s)
    if confirm is not None and confirm > memory:  # (SiteSettings.validate's own check, said with the options)
        raise click.UsageError(f"Invalid value for '{SITE_OPTION_NAMES['confirm_within_s']}': {confirm:g} s is above "
                               f"the track's memory ({memory:g} s, {SITE_OPTION_NAMES['memory_s']}): a take-over "
                               "needs the track")
    return settings.with_(**given)


def site_settings_for(options: dict, site_given: bool, site_option: str = "--site"):
    """The :class:`~mifly.core.site_settings.SiteSettings` of ``run``/``rehearse``: the defaults with the options
    given; None without a site. A site option without a site is a usage error naming it."""
    from mifly.core.site_settings import SiteSettings

    given = site_settings_given(options)
    if not site_given:
        if given:
            first = next(iter(given))
            raise click.UsageError(f"{SITE_OPTION_NAMES[first]} sets the site localizer: it needs {site_option}")
        return None
    return site_settings_with(SiteSettings(), given)


def site_settings_json(settings, site) -> dict:
    """The site localizer's settings for a ``--json`` summary: every field, ``confirm_within_s`` the window used
    (``confirm_within_derived``: true when derived from the site)."""
    out = settings.to_json()
    out["confirm_within_s"] = round(settings.confirm_within_for(site), 6)
    return {"settings": out, "confirm_within_derived": settings.confirm_within_s is None}


def site_settings_line(settings, site) -> str:
    """The site localizer's settings in one line of a text summary."""
    window = settings.confirm_within_for(site)
    return (f"site localizer: consistency p {settings.consistency_p:g}, fuse margin {settings.fuse_min_margin:g}×, "
            f"take-over within {window:.2f} s" + (" (from the site)" if settings.confirm_within_s is None else "")
            + f", bias allowance {settings.bias_allowance_m * 100:g} cm, evidence memory "
            f"{settings.evidence_memory_s:g} s after {settings.evidence_min_pairs} pairs, max speed "
            f"{settings.track_speed_m_s:g} m/s, track memory {settings.memory_s:g} s, scatter window "
            f"{settings.scatter_window_s:g} s")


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
    if s.get("ekf"):
        lines.append("ekf: " + ekf_status(s["ekf"]))
    if s["nofix"]:
        lines.append("no fix: " + "; ".join(f"{k} ×{v}" for k, v in s["nofix"].items()))
    lines += trust_lines(s.get("mavlink_trust") or {})
    return lines


def _timesync(window_s: float):
    """The flight controller's clock mapping over ``window_s`` (``--timesync-window-s``)."""
    from mifly.core.timesync import TimeSync

    return TimeSync(window_s=float(window_s))


def ekf_status(e: dict, rich: bool = False) -> str:
    """The live filter's health in one status row (``--method ekf``): poses valid, IMU samples, the innovation test
    ratios, rejected updates, (re-)initializations, resets, the consistency monitor's verdict."""
    tr, c = e.get("test_ratio") or {}, e.get("consistency") or {}
    warn = "" if c.get("trusted", True) else ("  [red]COVARIANCE NOT TRUSTED[/red]" if rich else
                                              "  COVARIANCE NOT TRUSTED")
    return (f"{e.get('valid', 0)}/{e.get('poses', 0)} poses valid, {e.get('imu_samples', 0)} IMU samples; test ratio "
            f"p50 {_fmt(tr.get('p50'), '.2f')} p99 {_fmt(tr.get('p99'), '.2f')}, {e.get('rejected', 0)} rejected, "
            f"{e.get('initializations', 0)} initializations, {e.get('filter_resets', 0)} resets; consistency "
            f"{c.get('state', 'unknown')}" + warn + _fallback_phrase(e))


def _fallback_phrase(e: dict) -> str:
    """"; sending …" from the ekf health's ``fallback`` (single-shot fixes while the filter is not trusted)."""
    from mifly.field.live_filter import fallback_status

    text = fallback_status(e)
    return f"; {text}" if text else ""


@contextlib.contextmanager
def live_session(stop: threading.Event, title: str = "mifly run"):
    """A live command's session: SIGINT and SIGTERM set ``stop`` (when run in the main thread; the previous
    handlers come back afterwards) and a :class:`StatusDisplay` titled ``title``, closed at the end, is yielded; its
    ``interrupted_by`` is the signal that stopped the session (None if none did)."""
    previous = {}
    display = StatusDisplay(title=title)

    def on_signal(signum, frame):
        display.interrupted_by = signum
        stop.set()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, on_signal)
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
        self.interrupted_by = None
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
        if s.get("ekf"):
            t.add_row("ekf", ekf_status(s["ekf"], rich=True))
        if "heading_deg" in s:
            t.add_row("heading", f"{s['heading_deg']:g}° (from {s['heading_source']})")
        for line in trust_lines(s.get("mavlink_trust") or {}):
            t.add_row("MAVLink trust", line.removeprefix("MAVLink trust: "))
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


# --- the live view (--foxglove) --------------------------------------------------------------------------------------
class LiveViewAddress(click.ParamType):
    """``--foxglove``: ``PORT`` (on 127.0.0.1) or ``HOST:PORT``, PORT an integer 0…65535 (0 = any free port) →
    ``(host, port)``."""

    name = "[HOST:]PORT"

    def convert(self, value, param, ctx):
        if isinstance(value, tuple):
            return value
        host, _, port = str(value).strip().rpartition(":")
        host = host.strip("[]") or "127.0.0.1"
        if not port.isdigit() or int(port) > 65535:
            self.fail(f"must be PORT (an integer >= 0 and <= 65535; 0 = any free port) or HOST:PORT, got {value!r}",
                      param, ctx)
        return host, int(port)


def parse_filter_params(values) -> dict:
    """``--filter-param NAME=VALUE`` options → ``{FilterConfig field: value}`` (a later one replaces an earlier):
    VALUE as the field's type — a number, ``true``/``false``, a word, or comma-separated numbers for a per-axis field —
    checked by :class:`~mifly.core.ekf.FilterConfig` itself. click.BadParameter naming the option otherwise."""
    import dataclasses

    from mifly.core.ekf import FilterConfig, with_overrides

    base = FilterConfig()
    names = {f.name for f in dataclasses.fields(FilterConfig)}
    out: dict = {}
    for text in values:
        name, sep, raw = str(text).partition("=")
        name, raw = name.strip(), raw.strip()
        if not sep or name not in names:
            raise click.BadParameter(f"{text!r}: NAME must be one of the filter's settings ({', '.join(sorted(names))})"
                                     if sep else f"{text!r}: must be NAME=VALUE", param_hint="'--filter-param'")
        default = getattr(base, name)
        try:
            if isinstance(default, bool):
                if raw.lower() not in ("true", "false"):
                    raise ValueError
                value = raw.lower() == "true"
            elif isinstance(default, tuple):
                value = tuple(float(v) for v in raw.split(","))
            elif isinstance(default, int):
                value = int(raw, 10)
            elif isinstance(default, str):
                value = raw
            else:
                value = float(raw)
        except ValueError:
            kind = ("true or false" if isinstance(default, bool) else "comma-separated numbers"
                    if isinstance(default, tuple) else "a number")
            raise click.BadParameter(f"{text!r}: {name} takes {kind}", param_hint="'--filter-param'") from None
        out[name] = value
    try:
        with_overrides(base, out)
    except (TypeError, ValueError) as exc:
        raise click.BadParameter(str(exc).splitlines()[0], param_hint="'--filter-param'") from None
    return out


def filter_param_option(command):
    """The ``--filter-param NAME=VALUE`` option of ``run``/``rehearse``/``localize`` (parameter ``filter_params``,
    a dict: :func:`parse_filter_params`)."""
    return click.option("--filter-param", "filter_params", multiple=True, metavar="NAME=VALUE",
                        callback=lambda ctx, param, v: parse_filter_params(v),
                        help="With --method ekf: set one of the filter's settings (a FilterConfig field, "
                             "hw_docs/fusion.md §3), e.g. measurement_variance_scale=2 or "
                             "attitude_sigma_rad=0.005,0.005,0.01; repeatable. Over the IMU noise of the calibration; "
                             "the recording keeps the settings flown.")(command)


def live_view_option(command):
    """The ``--foxglove [HOST:]PORT`` option of a live command (parameter ``foxglove``; :func:`live_view`)."""
    return click.option("--foxglove", type=LiveViewAddress(), default=None, metavar="[HOST:]PORT",
                        help="Stream the pose, transforms, spectra, detections and status to the Foxglove app on "
                             "this WebSocket port (0 = any free one; HOST 0.0.0.0 for other machines; "
                             "hw_docs/live-view.md).")(command)


@contextlib.contextmanager
def live_view(address):
    """The ``--foxglove`` view (:class:`mifly.field.live_view.FoxgloveView`) for ``(host, port)``, closed at the end,
    or None without the option. A port that cannot be listened on (in use, not permitted) is one line, exit 2,
    before anything else starts; the address is announced on stderr."""
    if address is None:
        yield None
        return
    from mifly.field.live_view import FoxgloveView, LiveViewError

    try:
        view = FoxgloveView(address[1], address[0])
    except LiveViewError as exc:
        raise CliError(f"--foxglove: {exc}; pick another port, or 0 for any free one", 2) from None
    click.echo(f"mifly: live view on {view.url} (Foxglove app: Open connection → Foxglove WebSocket)", err=True)
    try:
        yield view
    finally:
        view.close()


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


def _same_port(a: str, b: str) -> bool:
    """Whether two radar PORT options name one board: the same text (``sn:`` serial numbers case-blind, as they are
    matched), or two paths to one device node."""
    if a.lower().startswith("sn:") and b.lower().startswith("sn:"):
        return a[3:].lower() == b[3:].lower()
    if a == b and a != "auto":
        return True
    try:
        return os.path.exists(a) and os.path.exists(b) and os.path.samefile(a, b)
    except OSError:
        return False


def refuse_one_port_twice(radar_h: str, radar_v: str) -> None:
    """One port for both radars is refused at once (as ``radar capture`` does), before any port is opened."""
    if _same_port(radar_h, radar_v):
        raise click.BadParameter(f"port {radar_v} given for two radars (--radar-h is the same board)",
                                 param_hint="--radar-v")


def ev_delay_ms(out: dict, mavlink_url: str) -> dict | None:
    """What EKF2_EV_DELAY should be (hw_docs/flight-controller.md §5), from the run's measured latency, as
    ``{"before_px4_timesync_converged", "after", "acquisition_to_written_p50", "wire"}`` (ms), or None when no pose
    was sent. While PX4's own TIMESYNC filter has not converged it stamps each pose at its arrival, so the delay must
    cover the later frame's acquisition → bytes written (``stages_ms.from_acquisition`` p50; the fix instant lies up
    to half the pair's spacing earlier still) plus the ODOMETRY's time on the wire (245 bytes at the serial baud
    rate, 10 bits a byte); once it has converged the stamp is the fix instant and the delay is 0."""
    p50 = ((out.get("stages_ms") or {}).get("from_acquisition") or {}).get("p50")
    if p50 is None:
        return None
    wire_ms = 0.0
    _dev, sep, baud = mavlink_url.rpartition(",")
    if sep and baud.strip().isdigit() and int(baud) > 0:
        wire_ms = 245 * 10 / int(baud) * 1e3
    elif not mavlink_url.startswith(("udp", "tcp")):
        wire_ms = 245 * 10 / 921600 * 1e3
    return {"before_px4_timesync_converged": round(p50 + wire_ms, 1), "after": 0.0,
            "acquisition_to_written_p50": round(p50, 2), "wire": round(wire_ms, 2)}


def ev_delay_line(d: dict | None) -> str | None:
    """The summary's EKF2_EV_DELAY line for :func:`ev_delay_ms`'s figures."""
    if d is None:
        return None
    return (f"EKF2_EV_DELAY: {d['before_px4_timesync_converged']:.0f} ms until PX4's TIMESYNC filter has converged "
            f"(it stamps poses at arrival until then: acquisition → written p50 {d['acquisition_to_written_p50']:.1f}"
            f" ms + {d['wire']:.1f} ms on the wire), 0 ms after (the stamps are the fix instants); "
            "hw_docs/flight-controller.md §5")


def nothing_sent(out: dict, trust: dict, mavlink_url: str) -> None:
    """A run in which no pose reached the flight controller says so: one line and exit 13 (after the summary)."""
    if out.get("sent"):
        return
    refused = trust.get("refused_text")
    why = f" ({trust.get('refused_total', 0)} messages refused: {refused})" if refused else ""
    if trust.get("fc") is None:
        raise CliError(f"no flight controller was heard on {mavlink_url}: nothing was sent{why}; check --mavlink, "
                       "the wiring" + (" and that the autopilot has the same --mavlink-key" if trust.get("signing")
                                       else ""), EXIT_NOTHING_SENT)
    if out.get("fixes"):
        raise CliError(f"{out['fixes']} fixes but none sent to the flight controller {trust['fc'][0]}/"
                       f"{trust['fc'][1]} (its link never came up with a clock mapping: see the summary's nofix and "
                       f"the status){why}", EXIT_NOTHING_SENT)


@click.command("run")
@click.option("--radar-h", "radar_h", required=True, callback=_port, metavar="PORT",
              help="The H radar: device path, pyserial URL, `auto` or `sn:SERIAL`.")
@click.option("--radar-v", "radar_v", required=True, callback=_port, metavar="PORT", help="The V radar (as --radar-h).")
@click.option("--mavlink", "mavlink_url", required=True, metavar="URL",
              help="pymavlink connection string: /dev/ttyACM0,921600 | udpin:0.0.0.0:14540 | udpout:HOST:PORT | "
                   "tcp:HOST:PORT.")
@anchor_options
@click.option("--site", "site_file", type=click.Path(dir_okay=False), default=None,
              help="Several anchors (hw_docs/site.md) instead of one: poses in the site frame, every anchor of the "
                   "site searched in every pair.")
@click.option("--calibration", "calibration_file", type=click.Path(dir_okay=False), default=None,
              help="Calibration file (default: identity calibration).")
@click.option("--anchor-heading-deg", type=FiniteFloat(-360, 360), default=None,
              help="Compass heading (clockwise from north) of the anchor frame's +y axis (with --site: of the "
                   "site frame's); overrides the calibration's (or the site's) heading_deg.")
@click.option("--record", type=click.Path(dir_okay=False), default=None,
              help="Write a flight recording (.mcap, hw_docs/recording-format.md).")
@click.option("--seconds", type=FiniteFloat(0, lo_open=True), default=None, help="Stop after N s (default: Ctrl-C).")
@click.option("--json", "as_json", is_flag=True,
              help='Print one JSON summary on stdout at the end (hw_docs/cli.md); with --imu-hz also "imu": '
                   '{"requested_hz", "received", "interval_result"}.')
@click.option("--message", type=click.Choice(["auto", "odometry", "vision-position-estimate"]), default="auto",
              show_default=True, help="What to send to the flight controller: auto = by its heartbeat (PX4: "
              "ODOMETRY; ArduPilot: VISION_POSITION_ESTIMATE in NED, finite covariance, at most 50 Hz).")
@click.option("--frame-interval-ms", type=FRAME_INTERVAL_MS, default=None,
              help="Both radars' automatic-trigger interval (default: each board's minimum).")
@click.option("--overwrite", is_flag=True, help="Replace the --record file if it exists.")
@click.option("--timesync-window-s", "timesync_window_s", type=FiniteFloat(1, 300), default=30.0, show_default=True,
              help="How far back the flight controller's clock mapping looks (TIMESYNC exchanges, 5 a second). A "
                   "real autopilot's crystal runs at a steady rate, which the default fits; a simulated one (PX4 SITL) "
                   "speeds up and slows down with the computer's load, and a short window follows it "
                   "(hw_docs/flight-controller.md).")
@click.option("--imu-hz", "imu_hz", type=FiniteFloat(0, 1000), default=0.0, show_default=True,
              help="Ask the flight controller for HIGHRES_IMU at this rate with MAV_CMD_SET_MESSAGE_INTERVAL (0 = "
                   "not requested; asked again whenever the link comes back). The --record recording keeps every "
                   "message, so `mifly localize --method ekf` and `mifly calibrate imu` can use it "
                   "(hw_docs/flight-controller.md §4.1).")
@click.option("--method", type=click.Choice(["single", "ekf"]), default="single", show_default=True,
              help="single: a single-shot fix per H/V pair; ekf: the IMU-radar filter, a pose per radar frame from "
                   "the flight controller's HIGHRES_IMU (asked at 200 Hz unless --imu-hz says otherwise), with "
                   "velocity and covariance (hw_docs/fusion.md §10); the summary adds \"ekf\" (hw_docs/cli.md).")
@click.option("--rt-priority", "rt_priority", type=click.IntRange(0, 99), default=20, show_default=True,
              help="Run the pipeline thread at this real-time (SCHED_FIFO) priority while streaming, its input threads one below, so no other process on the computer delays a fix (0 = normal priority). Needs root, CAP_SYS_NICE or an rtprio limit; refused, the loop runs at the normal priority and says so (hw_docs/field.md §7).")
@click.option("--set-origin", "origin", default=None, metavar="LAT,LON,ALT",
              help="Send SET_GPS_GLOBAL_ORIGIN (degrees, degrees, metres above sea level) once the autopilot is "
                   "known, until it reports the origin back: without GNSS, ArduPilot's yaw is magnetic until an origin "
                   "is set (hw_docs/flight-controller.md §3).")
@filter_param_option
@site_localizer_options
@link_security_options
@live_view_option
@click.option("-v", "--verbose", count=True, help="Log pipeline, driver and link events on stderr.")
def run(radar_h, radar_v, mavlink_url, anchor_h_hz, anchor_v_hz, anchor_file, site_file, calibration_file,
        anchor_heading_deg, record, seconds, as_json, message, frame_interval_ms, overwrite, timesync_window_s, imu_hz,
        method, rt_priority, origin, filter_params, mavlink_key, target_system, target_component, foxglove, verbose,
        **site_options):
    """Localize live from two radars and send ODOMETRY to the flight controller; record the flight.

    The status panel (stderr) shows each radar's frame rate, drops and SNR, the fix rate and NoFix reasons, the
    last pose, the MAVLink link and the latency (later frame of a pair arrived → its ODOMETRY bytes written).
    """
    refuse_one_port_twice(radar_h, radar_v)
    if filter_params and method != "ekf":
        raise click.UsageError("--filter-param sets the IMU-radar filter: use it with --method ekf")
    if method == "ekf" and site_file is not None:
        raise click.UsageError("--method ekf knows one anchor: not with --site (use --method single)")
    origin = parse_origin(origin)
    site_settings = site_settings_for(site_options, site_file is not None)
    site = None
    if site_file is not None:
        if anchor_file is not None or anchor_h_hz is not None or anchor_v_hz is not None:
            raise click.UsageError("give either --site FILE or the anchor (--anchor FILE or --anchor-h-hz/"
                                   "--anchor-v-hz), not both")
        from mifly.cli.site import load_site

        site = load_site(site_file, check_frequencies=False)  # against the boards' own chirp once they are open
        f_mod, anchor_settings, anchor_source = None, None, f"--site {site_file}"
    else:
        f_mod, anchor_settings, anchor_source = anchor_f_mod(anchor_h_hz, anchor_v_hz, anchor_file)
    signing_key, target = link_security(mavlink_key, target_system, target_component)
    calibration = load_calibration_file(calibration_file) if calibration_file else None
    if site is not None and anchor_heading_deg is None and site.heading_deg is not None:
        heading, heading_source = float(site.heading_deg), f"site {site_file} heading_deg"
    elif site is not None and anchor_heading_deg is None:
        raise click.UsageError(f"the site frame's heading is unknown: give --anchor-heading-deg DEG (compass heading "
                               f"of the site frame's +y axis) or heading_deg in {site_file}")
    else:
        heading, heading_source = resolve_heading(anchor_heading_deg, calibration)
    if record is not None:  # the one output rule (hw_docs/cli.md §3), before any board is touched
        from mifly.cli.outputs import check_output

        check_output(record, "--record", overwrite=overwrite, stream=True)
    if method == "ekf" and not imu_hz:
        from mifly.field.live_filter import IMU_RATE_FOR_EKF_HZ

        imu_hz = IMU_RATE_FOR_EKF_HZ
        cli_notice(f"--method ekf: asking for HIGHRES_IMU at {imu_hz:g} Hz (--imu-hz not given)")
    configure_logging(verbose)
    stop = threading.Event()
    interval = None if frame_interval_ms is None else {"H": frame_interval_ms / 1e3, "V": frame_interval_ms / 1e3}
    trust: dict = {}
    with live_view(foxglove) as view, live_session(stop) as display, session_errors():
        summary = run_field(ports={"H": radar_h, "V": radar_v}, mavlink_url=mavlink_url, f_mod_hz=f_mod,
                            calibration=calibration, heading_deg=heading, heading_source=heading_source,
                            record=record, seconds=seconds, board_access=cli_board_access(), message=message,
                            anchor_settings=anchor_settings, anchor_source=anchor_source,
                            calibration_source=calibration_file, frame_interval_s=interval, command=command_line(),
                            stop=stop, on_status=display.update, signing_key=signing_key, target=target,
                            link_report=trust, origin=origin, site=site, observers=[view] if view else (),
                            imu_rate_hz=imu_hz, pipeline_config=pipeline_config_for(rt_priority),
                            on_notice=cli_notice, **({"method": method} if method != "single" else {}),
                            **({"filter_overrides": filter_params} if filter_params else {}),
                            **({"site_settings": site_settings} if site is not None else {}),
                            **({} if timesync_window_s == 30.0 else {"link_kwargs": {
                                "link_timeout_s": 0.5, "timesync": _timesync(timesync_window_s)}}))
    from mifly.field.session import trust_json

    out = summary.to_json()
    out["mavlink"] = trust_json(trust)
    if origin is not None:
        out["origin"] = trust.get("origin")
    if imu_hz:
        out["imu"] = trust.get("imu")
    if site is not None:  # the settings beside the anchor sets the summary counted (none: no fix)
        out["site"] = {**out.get("site", {"fixes_by_anchors": {}}), **site_settings_json(site_settings, site)}
    out["ekf2_ev_delay_ms"] = ev_delay_ms(out, mavlink_url)
    suggestion = ev_delay_line(out["ekf2_ev_delay_ms"])
    if view is not None:
        out["live_view"] = view.stats()
    if as_json:
        click.echo(json.dumps(out))
    else:
        lat = out["latency_ms"]
        click.echo(f"{out['fixes']} fixes from {out['pairs']} pairs in {out['seconds']:.1f} s, {out['sent']} sent, "
                   f"{out['resets']} resets, stale sent {out['stale_sent']}; latency p50 {_fmt(lat['p50'], '.2f')} ms, "
                   f"p99 {_fmt(lat['p99'], '.2f')} ms" + (f" → {out['record']}" if out["record"] else ""))
        for line in trust_lines(trust):
            click.echo(line)
        if site is not None:
            click.echo(site_settings_line(site_settings, site))
        if suggestion is not None:
            click.echo(suggestion)
        line = priority_line(out.get("priority"))
        if line:
            click.echo(line)
        if out.get("imu"):
            click.echo(imu_line(out["imu"]))
        if out.get("ekf"):
            click.echo(ekf_line(out["ekf"]))
        if origin is not None:
            o = trust.get("origin") or {}
            click.echo("global origin " + ("set and confirmed by the autopilot" if o.get("confirmed") else
                                           f"NOT confirmed by the autopilot after {o.get('tries', 0)} tries")
                       + f": {origin[0]:.7f}°, {origin[1]:.7f}°, {origin[2]:.1f} m")
    nothing_sent(out, trust, mavlink_url)
    fell_behind(out)


def cli_notice(message: str) -> None:
    """A note a person must see without -v (e.g. a minute-long first compile): one stderr line."""
    click.echo(f"mifly: note: {message}", err=True)


def pipeline_config_for(rt_priority: int):
    """The live pipeline's settings for ``--rt-priority`` (the rest at their defaults)."""
    from mifly.core.localizer import LocalizerConfig
    from mifly.field.pipeline import PipelineConfig

    return PipelineConfig(max_pair_dt_s=LocalizerConfig().max_pair_dt_s, rt_priority=int(rt_priority))


def priority_line(priority: dict) -> str | None:
    """The summary's line on the real-time priority, or None when none was asked."""
    if not priority or not priority.get("asked"):
        return None
    if priority.get("granted"):
        return f"pipeline at real-time priority {priority['granted']}"
    return (f"real-time priority {priority['asked']} refused by the OS: the pipeline ran at the normal priority "
            "(give --rt-priority 0 not to ask)")


def imu_line(imu: dict) -> str:
    """The summary's line on the HIGHRES_IMU stream (``--imu-hz``)."""
    from pymavlink.dialects.v20 import common as mavlink2

    res = imu.get("interval_result")
    said = "never answered" if res is None else ("accepted" if res == mavlink2.MAV_RESULT_ACCEPTED else
                                                 f"refused (MAV_RESULT {res})")
    return (f"HIGHRES_IMU: asked for {imu['requested_hz']:g} Hz, the flight controller {said}; "
            f"{imu['received']} received" + ("" if imu["received"] or res != mavlink2.MAV_RESULT_ACCEPTED else
                                              " — `localize --method ekf` will have no IMU"))


def ekf_line(ekf: dict) -> str:
    """The summary's line on the live IMU–radar filter (``--method ekf``)."""
    tr = ekf.get("test_ratio") or {}
    c = ekf.get("consistency") or {}
    fmt = lambda v: "-" if v is None else f"{v:.2f}"  # noqa: E731
    return (f"ekf: {ekf.get('valid', 0)} valid poses of {ekf.get('poses', 0)} ({ekf.get('frames', 0)} frames, "
            f"{ekf.get('imu_samples', 0)} IMU samples); updates {ekf.get('accepted', 0)} accepted, "
            f"{ekf.get('rejected', 0)} rejected, innovation test ratio p50 {fmt(tr.get('p50'))} / p99 "
            f"{fmt(tr.get('p99'))}; initializations {ekf.get('initializations', 0)}, resets "
            f"{ekf.get('filter_resets', 0)}; consistency {c.get('state', 'unknown')}" + _fallback_phrase(ekf))


def parse_origin(text: str | None):
    """``--set-origin LAT,LON,ALT`` → ``(lat °, lon °, alt m)`` or None; usage error naming the option."""
    if text is None:
        return None
    from mifly.field.mavlink.link import check_origin

    parts = [p.strip() for p in str(text).split(",")]
    try:
        if len(parts) != 3:
            raise ValueError(f"must be LAT,LON,ALT (three numbers), got {text!r}")
        return check_origin(tuple(float(p) for p in parts))
    except ValueError as exc:
        msg = str(exc) if "origin" in str(exc) or "must be" in str(exc) else f"must be three numbers, got {text!r}"
        raise click.BadParameter(msg, param_hint="--set-origin") from None


def late_pairs(out: dict) -> int:
    """Pairs a run lost to lateness (:func:`mifly.field.records.late_pairs`)."""
    from mifly.field.records import late_pairs as count

    return count(out)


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
