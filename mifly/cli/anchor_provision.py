"""``mifly anchor set``, ``apply``, ``verify`` and ``dump``: write an anchor's settings, confirm them, save them as YAML.

``set`` and ``apply`` (a YAML file from ``dump``, or one anchor of a ``mifly anchor plan --json`` file) build the
settings from the anchor's current ones, round them as the anchor stores them (with a note), let the frequency
planner judge what the firmware will really output (exit 6 unless ``--force``), write, save and read back until
confirmed (exit 40 if not). ``dump -o`` writes through :mod:`mifly.cli.outputs`, the one output rule.
"""
from __future__ import annotations

import json
import math
import sys
from dataclasses import replace
from importlib.metadata import PackageNotFoundError, version

import click

from anchor_fw.client import (CHANNELS, AnchorClient, AnchorSettings, firmware_plan, settings_with, stored_duty,
                              stored_f_hz, validate_channel)
from mifly.cli.anchor_session import (EXIT_BAD_INPUT, EXIT_NOT_CONFIRMED, EXIT_PLANNER, _Options, _connect,
                                      _describe_channels, _echo_json, _json_flag, _reply_timeout, _wait_option,
                                      typed_fields)
from mifly.cli.errors import CliError
from mifly.cli.outputs import check_output, write_output
from mifly.cli.params import BoundedInt, FiniteFloat


def _tool_name() -> str:
    try:
        return f"mifly {version('mifly')}"
    except PackageNotFoundError:
        return "mifly"


def _stored(want: AnchorSettings, given: dict[str, tuple[str, float]]) -> tuple[AnchorSettings, list[str]]:
    """``want`` with every value as the anchor will store it, and one note per value that the protocol rounds.

    ``given`` maps "<ch>.f_hz"/"<ch>.duty" to (the option the user typed, its value).
    """
    notes = []
    chans = {}
    for ch, c in want.channels.items():
        f, d = stored_f_hz(c.f_hz), stored_duty(c.duty)
        for key, old, new, unit, decimals, step in (("f_hz", c.f_hz, f, " Hz", 3, "frequencies to 1 mHz"),
                                                   ("duty", c.duty, d, "", 6, "duty to 1 ppm")):
            if old != new and f"{ch}.{key}" in given:
                option, value = given[f"{ch}.{key}"]
                shown = f"{new:.{decimals}f}".rstrip("0").rstrip(".")
                notes.append(f"{option} {value!r}{unit} is stored as {shown}{unit} (the anchor keeps {step})")
        chans[ch] = replace(c, f_hz=f, duty=d)
    return replace(want, channels=chans), list(dict.fromkeys(notes))


def _planner_check(want: AnchorSettings, radar, max_range_m: float, force: bool) -> list[str]:
    """Problems the frequency planner finds for what the anchor will really output; CliError unless ``force``.

    The planner judges the achieved frequencies and duty of the firmware's own PWM plan (a duty request of
    0.5000001 is a 0.5 square wave; a 0.5 request on an odd PWM period is (n+1)/2n), not the typed values.
    """
    from anchor_fw.planner import check_frequencies

    try:
        fw = firmware_plan(want)
    except ValueError as exc:
        raise CliError(f"the anchor cannot make these settings: {exc}", EXIT_BAD_INPUT) from None
    h, v = fw["H"], fw["V"]
    duty = max((h["achieved_duty"], v["achieved_duty"]), key=lambda d: abs(d - 0.5))
    problems = check_frequencies(h["achieved_hz"], v["achieved_hz"], radar, max_range_m=max_range_m, duty=duty)
    if problems and not force:
        more = f" (and {len(problems) - 1} more problems)" if len(problems) > 1 else ""
        raise CliError(f"the frequency planner rejects H {h['achieved_hz']:g} Hz / V {v['achieved_hz']:g} Hz "
                       f"(duty {duty:g}): {problems[0]}{more}; choose others (`mifly anchor plan` finds a clean "
                       "pair) or pass --force", EXIT_PLANNER)
    return problems


def _write_and_verify(c: AnchorClient, want: AnchorSettings, *, save: bool, wait_s: float):
    c.set(want.to_fields(), apply=True)
    if save:
        c.save()
    c.enable_outputs()   # outputs start off after a boot without a saved configuration
    return c.verify(want, timeout_s=wait_s, require_saved=save)


def _written_json(c: AnchorClient, want: AnchorSettings, result, saved: bool, warnings, notes) -> dict:
    from anchor_fw.settings_yaml import settings_to_data, status_channels

    st = typed_fields(result.status)
    return {"port": c.port, "confirmed": result.confirmed, "saved": saved, "settings": settings_to_data(want),
            "outputs": st.get("outputs"), "sysclk_hz": st.get("sysclk_hz"), "channels": status_channels(result.status),
            "mismatches": list(result.mismatches), "warnings": list(warnings), "notes": list(notes)}


def _finish_write(c: AnchorClient, want: AnchorSettings, result, *, saved: bool, wait_s: float, warnings, notes,
                  as_json: bool) -> None:
    for n in notes:
        click.echo(f"note: {n}", err=True)
    for w in warnings:
        click.echo(f"warning (--force): {w}", err=True)
    if as_json:
        _echo_json(_written_json(c, want, result, saved, warnings, notes))
    if not result.confirmed:
        raise CliError(f"{c.port}: the anchor did not confirm the settings within {wait_s:g} s: "
                       + "; ".join(result.mismatches), EXIT_NOT_CONFIRMED)
    if as_json:
        return
    status = result.status
    click.echo(f"{c.port}: confirmed, {'saved to flash' if saved else 'active but NOT saved'}; outputs "
               f"{status.get('outputs')}, sysclk {status.get('sysclk_hz')} Hz")
    for line in _describe_channels(status, want):
        click.echo(line)


def _write_options(f):
    for opt in reversed([
        click.option("--max-range", "max_range_m", type=FiniteFloat(0, 1000, lo_open=True, unit="m"), default=5.0, show_default=True,
                     help="Farthest drone-anchor range the planner must keep clean, m."),
        click.option("--samples", type=BoundedInt(1, 4096), default=None, help="Radar samples per chirp [64]."),
        click.option("--bandwidth-hz", type=FiniteFloat(0, lo_open=True, unit="Hz"), default=None, help="Radar swept bandwidth, Hz [200e6]."),
        click.option("--ramp-time-s", type=FiniteFloat(0, lo_open=True, unit="s"), default=None, help="Radar ramp time, s [300e-6]."),
        click.option("--force", is_flag=True, help="Write even if the frequency planner rejects the pair."),
        click.option("--no-save", is_flag=True, help="Apply now but do not save to flash."),
        _wait_option(5.0, "Seconds to wait for the anchor to confirm.", "--verify-timeout"),
        _reply_timeout,
        _json_flag,
    ]):
        f = opt(f)
    return f


def _radar(samples, bandwidth_hz, ramp_time_s):
    if samples is None and bandwidth_hz is None and ramp_time_s is None:
        return None
    from mifly.cli.anchor_plan import radar_from_options
    return radar_from_options(samples=samples, bandwidth_hz=bandwidth_hz, ramp_time_s=ramp_time_s)


def _write(opts, port, build, *, radar, max_range_m, force, no_save, wait_s, as_json, given=None):
    """Connect, build the wanted settings from the current ones, check, write, save, verify and report."""
    with _connect(opts, port) as c:
        want = build(c.get_settings())
        want.validate()
        want, notes = _stored(want, given or {})
        warnings = _planner_check(want, radar, max_range_m, force)
        result = _write_and_verify(c, want, save=not no_save, wait_s=wait_s)
        _finish_write(c, want, result, saved=not no_save, wait_s=wait_s, warnings=warnings, notes=notes,
                      as_json=as_json)


@click.command("set")
@click.argument("port")
@click.option("--h", "f_h_hz", type=float, default=None, help="H channel frequency, Hz.")
@click.option("--v", "f_v_hz", type=float, default=None, help="V channel frequency, Hz.")
@click.option("--duty", type=float, default=None, help="Duty of both channels (fraction re-emitting).")
@click.option("--h-duty", type=float, default=None, help="Duty of H only.")
@click.option("--v-duty", type=float, default=None, help="Duty of V only.")
@click.option("--enable", "enable", type=click.Choice(["h", "v", "both", "none"]), default=None,
              help="Which channels modulate [unchanged; a channel given a frequency is enabled].")
@click.option("--anchor-id", type=BoundedInt(0, 255), default=None, help="Anchor id 0..255.")
@click.option("--sysclk-hz", default=None, help="RP2040 clock: 'auto' or Hz the PLL can make.")
@_write_options
@click.pass_obj
def set_cmd(opts: _Options, port, f_h_hz, f_v_hz, duty, h_duty, v_duty, enable, anchor_id, sysclk_hz, max_range_m,
            samples, bandwidth_hz, ramp_time_s, force, no_save, wait_s, as_json):
    """Set H/V frequencies (and duty, enable, id), save, and verify by reading back."""
    if all(x is None for x in (f_h_hz, f_v_hz, duty, h_duty, v_duty, enable, anchor_id, sysclk_hz)):
        raise click.UsageError("nothing to set: give --h and/or --v (or --duty, --enable, --anchor-id)")
    if duty is not None and (h_duty is not None or v_duty is not None):
        raise click.UsageError("--duty sets both channels; do not combine it with --h-duty/--v-duty")
    changes: dict[str, dict] = {"H": {}, "V": {}}
    given: dict[str, tuple[str, float]] = {}
    for ch, f, d, d_opt in (("H", f_h_hz, h_duty if h_duty is not None else duty,
                             "--h-duty" if h_duty is not None else "--duty"),
                            ("V", f_v_hz, v_duty if v_duty is not None else duty,
                             "--v-duty" if v_duty is not None else "--duty")):
        if f is not None:
            changes[ch]["f_hz"] = f
            changes[ch]["enabled"] = True
            given[f"{ch}.f_hz"] = (f"--{ch.lower()}", f)
        if d is not None:
            changes[ch]["duty"] = d
            given[f"{ch}.duty"] = (d_opt, d)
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
    _write(opts, port, lambda current: settings_with(current, anchor_id=anchor_id, sysclk_hz=clock, channels=changes),
           radar=radar, max_range_m=max_range_m, force=force, no_save=no_save, wait_s=wait_s, as_json=as_json,
           given=given)


def _load_plan(path: str, anchor_id: int | None):
    """(anchor id, f_h_hz, f_v_hz, radar ChirpConfig or None) of one anchor of a `mifly anchor plan --json` file."""
    try:
        with open(path) as fh:
            text = fh.read()
    except OSError as exc:
        raise CliError(f"cannot read --plan {path}: {exc.strerror or exc}", EXIT_BAD_INPUT) from None
    try:
        doc = json.loads(text)
    except ValueError as exc:
        raise CliError(f"--plan {path} is not JSON ({exc}); give the output of `mifly anchor plan --json`",
                       EXIT_BAD_INPUT) from None
    if isinstance(doc, dict) and "error" in doc and "anchors" not in doc:
        raise CliError(f"--plan {path} holds the planner's refusal, not a plan: {doc['error']}", EXIT_BAD_INPUT)
    anchors = doc.get("anchors") if isinstance(doc, dict) else None
    if not isinstance(anchors, list) or not anchors:
        raise CliError(f"--plan {path} has no anchors (expected {{\"anchors\": [{{\"id\", \"f_h_hz\", \"f_v_hz\"}}]}})",
                       EXIT_BAD_INPUT)
    entries = {}
    for i, a in enumerate(anchors):
        if not isinstance(a, dict):
            raise CliError(f"--plan {path}: anchors[{i}] is not an object", EXIT_BAD_INPUT)
        aid = a.get("id", i)
        if isinstance(aid, bool) or not isinstance(aid, int):
            raise CliError(f"--plan {path}: anchors[{i}].id must be an integer, got {aid!r}", EXIT_BAD_INPUT)
        for key in ("f_h_hz", "f_v_hz"):
            x = a.get(key)
            if isinstance(x, bool) or not isinstance(x, (int, float)) or not math.isfinite(x):
                raise CliError(f"--plan {path}: anchors[{i}].{key} must be a number of Hz, got {x!r}",
                               EXIT_BAD_INPUT)
        entries[aid] = (float(a["f_h_hz"]), float(a["f_v_hz"]))
    ids = ", ".join(str(k) for k in sorted(entries))
    if anchor_id is None:
        if len(entries) > 1:
            raise CliError(f"the plan has {len(entries)} anchors ({ids}): choose one with --anchor-id",
                           EXIT_BAD_INPUT)
        anchor_id = next(iter(entries))
    if anchor_id not in entries:
        raise CliError(f"anchor {anchor_id} is not in the plan (its anchors: {ids})", EXIT_BAD_INPUT)
    radar = None
    r = doc.get("radar")
    if isinstance(r, dict):
        from mifly.cli.anchor_plan import radar_from_options
        try:
            radar = radar_from_options(samples=r.get("samples_per_chirp"), chirps=r.get("chirps_per_frame"),
                                       f_lower_hz=r.get("f_lower_hz"), f_upper_hz=r.get("f_upper_hz"),
                                       ramp_time_s=r.get("ramp_time_s"), sample_rate_hz=r.get("sample_rate_hz"),
                                       chirp_overhead_s=(r["chirp_period_s"] - r["ramp_time_s"])
                                       if "chirp_period_s" in r and "ramp_time_s" in r else None)
        except (ValueError, TypeError) as exc:
            raise CliError(f"--plan {path}: its radar is not valid ({exc})", EXIT_BAD_INPUT) from None
    return anchor_id, entries[anchor_id][0], entries[anchor_id][1], radar


@click.command("apply")
@click.argument("port")
@click.argument("file", type=click.Path(dir_okay=False, allow_dash=True), required=False)
@click.option("--plan", "plan_path", type=click.Path(dir_okay=False), default=None,
              help="Write one anchor of a `mifly anchor plan --json` file (its H/V frequencies and its id).")
@click.option("--anchor-id", type=int, default=None, help="Which anchor of --plan (needed when it has several).")
@_write_options
@click.pass_obj
def apply_cmd(opts: _Options, port, file, plan_path, anchor_id, max_range_m, samples, bandwidth_hz, ramp_time_s,
              force, no_save, wait_s, as_json):
    """Write a YAML FILE (from `dump`; '-' reads stdin) or one anchor of a --plan, save, and verify.

    With --plan the planner re-checks the pair against the plan's radar (radar options override it).
    """
    if (file is None) == (plan_path is None):
        raise click.UsageError("give either FILE (YAML from `dump`) or --plan PLAN.json, one of them")
    if anchor_id is not None and plan_path is None:
        raise click.UsageError("--anchor-id selects an anchor of --plan; a YAML FILE carries its own anchor_id")
    radar = _radar(samples, bandwidth_hz, ramp_time_s)
    if plan_path is not None:
        aid, f_h, f_v, plan_radar = _load_plan(plan_path, anchor_id)
        radar = radar if radar is not None else plan_radar

        def build(current):
            return settings_with(current, anchor_id=aid, channels={"H": {"f_hz": f_h, "enabled": True},
                                                                  "V": {"f_hz": f_v, "enabled": True}})
    else:
        partial = _load_settings_file(file)

        def build(current):
            return settings_with(current, anchor_id=partial.anchor_id, sysclk_hz=partial.sysclk_hz,
                                 channels={ch: {"f_hz": s.f_hz, "duty": s.duty, "enabled": s.enabled}
                                           for ch, s in partial.channels.items()})
    _write(opts, port, build, radar=radar, max_range_m=max_range_m, force=force, no_save=no_save, wait_s=wait_s,
           as_json=as_json)


def _load_settings_file(path: str):
    """The settings of a YAML FILE (from ``dump``); a ``mifly anchor plan --json`` file given as FILE is recognised
    and ``--plan`` suggested; every error names the file (exit 2)."""
    from anchor_fw.settings_yaml import loads

    text = _read_text(path)
    shown = "stdin" if path == "-" else path
    try:
        return loads(text)
    except ValueError as exc:
        try:
            doc = json.loads(text)
        except ValueError:
            doc = None
        if isinstance(doc, dict) and ("anchors" in doc or "error" in doc):
            raise CliError(f"{shown} is a `mifly anchor plan --json` file, not anchor settings: give it as --plan "
                           f"{shown}", EXIT_BAD_INPUT) from None
        raise CliError(f"{shown}: {exc}", EXIT_BAD_INPUT) from None


def _read_text(path: str) -> str:
    if path == "-":
        return sys.stdin.read()
    try:
        with open(path) as fh:
            return fh.read()
    except OSError as exc:
        raise CliError(f"cannot read {path}: {exc.strerror or exc}", EXIT_BAD_INPUT) from None


@click.command("dump")
@click.argument("port")
@click.option("-o", "--output", default="-", show_default=True, help="YAML file to write ('-' is stdout).")
@click.option("--overwrite", is_flag=True, help="Replace --output if it exists.")
@_reply_timeout
@click.pass_obj
def dump(opts: _Options, port, output, overwrite):
    """Write the anchor's settings and status (with provenance) as YAML."""
    from anchor_fw.settings_yaml import dump_document, dumps

    out = check_output(output, "--output", overwrite=overwrite, stdout_ok=True)
    with _connect(opts, port) as c:
        ident = c.identify()
        settings = c.get_settings()
        status = c.status()
    text = dumps(dump_document(settings, status, ident, port=c.port, tool=_tool_name()))
    if out.kind == "stdout":
        click.echo(text, nl=False)
    else:
        write_output(out, text)


@click.command("verify")
@click.argument("port")
@click.argument("file", type=click.Path(dir_okay=False, allow_dash=True), required=False)
@click.option("--h", "f_h_hz", type=float, default=None, help="Expected H frequency, Hz.")
@click.option("--v", "f_v_hz", type=float, default=None, help="Expected V frequency, Hz.")
@click.option("--duty", type=float, default=None, help="Expected duty of both channels.")
@_wait_option(10.0, "Seconds to keep reading back before giving up (exit 40).")
@click.option("--allow-unsaved", is_flag=True, help="Do not require the settings to be saved in flash.")
@_reply_timeout
@_json_flag
@click.pass_obj
def verify(opts: _Options, port, file, f_h_hz, f_v_hz, duty, wait_s, allow_unsaved, as_json):
    """Read back until the anchor confirms the expected settings (FILE or --h/--v, else its own saved ones).

    Confirmed means: settings equal, active and saved, and every enabled channel's PWM really outputs the
    frequency the firmware's plan gives. Exit 40 if not confirmed within --wait-s.
    """
    from anchor_fw.settings_yaml import status_channels

    if file is not None and any(x is not None for x in (f_h_hz, f_v_hz, duty)):
        raise click.UsageError("give either FILE or --h/--v/--duty, not both")
    partial = _load_settings_file(file) if file is not None else None
    for ch, f in (("H", f_h_hz), ("V", f_v_hz)):   # local validation before touching the wire
        validate_channel(ch, f, duty)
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
        result = c.verify(want, timeout_s=wait_s, require_saved=not allow_unsaved)
    if as_json:
        _echo_json({"port": c.port, "confirmed": result.confirmed, "attempts": result.attempts,
                    "mismatches": list(result.mismatches), "channels": status_channels(result.status)})
    if not result.confirmed:
        raise CliError(f"{c.port}: not confirmed after {result.attempts} read-backs in {wait_s:g} s: "
                       + "; ".join(result.mismatches), EXIT_NOT_CONFIRMED)
    if as_json:
        return
    click.echo(f"{c.port}: confirmed ({result.attempts} read-back{'s' if result.attempts != 1 else ''})")
    for line in _describe_channels(result.status, want):
        click.echo(line)
