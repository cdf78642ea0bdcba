"""``mifly anchor plan``: choose the anchors' H/V modulation frequencies for a radar configuration.

Prints the plan and a text chart of the complex IF band (``--plot`` adds a PNG); ``--json`` prints only
``{"anchors": [{"id", "f_h_hz", "f_v_hz"}], "radar": {...}, "guard_bins": g}`` or ``{"error": "..."}``.
Exit codes (those of ``mifly anchor``, hw_docs/cli.md): 0 plan found, 2 bad input (a grid too fine to search
included), 3 the --from-radar port is missing or unusable, 5 the radar there gave no or a malformed reply,
6 no plan exists (the message says what would work). A long search reports its progress on stderr.
"""
from __future__ import annotations

import json
import math

import click

from anchor_fw import planner
from anchor_fw.planner import SIDEBAND_MODES, PlanError, plan as make_plan, plot_plan, spectrum_chart
from mifly.cli.errors import CliError
from mifly.cli.outputs import check_output, output_path
from radar_hal.config import ALLOWED_SAMPLES, POWER_ON_CHIRP, ChirpConfig, as_configured

EXIT_BAD_INPUT = 2
EXIT_PORT = 3
EXIT_NO_REPLY = 5
EXIT_NO_PLAN = 6
#: `mifly radar` exit code → the anchor group's (3: the port, 5: what came, or did not come, back from it).
_RADAR_CODES = {3: EXIT_PORT, 4: EXIT_PORT}

_RADAR_OPTIONS = ("samples", "chirps", "bandwidth_hz", "f_lower_hz", "f_upper_hz", "ramp_time_s", "sample_rate_hz",
                  "chirp_overhead_s")


def radar_from_options(samples=None, chirps=None, bandwidth_hz=None, f_lower_hz=None, f_upper_hz=None,
                       ramp_time_s=None, sample_rate_hz=None, chirp_overhead_s=None) -> ChirpConfig:
    """A ChirpConfig from the CLI's radar options; unset ones keep the Position2Go's power-on values as a fresh
    board reports them (``radar_hal.config.POWER_ON_CHIRP``: 213 675 Hz sampling).

    Samples, chirps or a ramp time need a set-frame-format (or set-ADC) on the board, which recomputes its ADC rate:
    without ``sample_rate_hz`` the rate is then the one the board sets (``frame_format_adc_rate_hz``: 213 333 Hz for
    64 samples over 300 µs). A bandwidth alone is centred on the default band centre; with one edge it extends from
    that edge. Raises ValueError naming the option.
    """
    base = POWER_ON_CHIRP
    lower, upper = f_lower_hz, f_upper_hz
    if bandwidth_hz is not None:
        if not bandwidth_hz > 0:
            raise ValueError(f"--bandwidth-hz must be > 0, got {bandwidth_hz:g}")
        if lower is not None and upper is not None:
            if abs((upper - lower) - bandwidth_hz) > 1.0:
                raise ValueError(f"--bandwidth-hz {bandwidth_hz:g} disagrees with --f-upper-hz − --f-lower-hz = "
                                 f"{upper - lower:g}")
        elif lower is not None:
            upper = lower + bandwidth_hz
        elif upper is not None:
            lower = upper - bandwidth_hz
        else:
            lower, upper = base.center_hz - bandwidth_hz / 2, base.center_hz + bandwidth_hz / 2
    changes = {"f_lower_hz": lower, "f_upper_hz": upper, "samples_per_chirp": samples, "chirps_per_frame": chirps,
               "ramp_time_s": ramp_time_s, "sample_rate_hz": sample_rate_hz, "chirp_overhead_s": chirp_overhead_s}
    reframed = sample_rate_hz is None and any(v is not None for v in (samples, chirps, ramp_time_s))
    if reframed:
        changes["sample_rate_hz"] = None  # left to the board: as_configured gives what it sets
    try:
        cfg = base.with_(**{k: v for k, v in changes.items() if v is not None or k == "sample_rate_hz" and reframed})
        return as_configured(cfg)
    except ValueError as exc:
        raise ValueError(f"invalid radar options: {exc}") from None


def radar_from_device(port: str) -> ChirpConfig:
    """Read the chirp configuration from a Position2Go (real or emulated) at ``port``."""
    from mifly.cli.radar_session import device_errors
    from radar_hal.driver import Position2Go

    try:
        with device_errors(port):
            with Position2Go(port) as dev:
                cfg = dev.chirp_config()
    except CliError as exc:    # the radar commands' diagnosis, with this group's codes
        raise CliError(f"cannot read the chirp configuration: {exc}; or give the radar options instead",
                       _RADAR_CODES.get(exc.exit_code, EXIT_NO_REPLY)) from None
    except Exception as exc:  # any other device/link failure becomes one line for the user
        raise CliError(f"cannot read the chirp configuration from {port}: {CliError.describe(exc)}; "
                       f"check the port or give the radar options instead", EXIT_NO_REPLY) from None
    if not isinstance(cfg, ChirpConfig):
        raise CliError(f"the radar at {port} returned no chirp configuration", EXIT_NO_REPLY)
    return cfg


def _plan_text(p) -> str:
    lines = [f"frequency plan: {len(p.anchors)} anchor(s), {p.min_range_m:g}–{p.max_range_m:g} m, "
             f"clutter to {p.clutter_range_m:g} m, sidebands used: {p.sidebands}, smallest clearance "
             f"{p.margin_bins:.2f} bins (guard {p.guard_bins:g})"]
    for a in p.anchors:
        status = "exact" if a.exact else (f"nominal {a.f_h_nominal_hz / 1e3:.3f} / {a.f_v_nominal_hz / 1e3:.3f} kHz, "
                                          f"not exact")
        lines.append(f"anchor {a.id}: f_H = {a.f_h_hz / 1e3:.3f} kHz, f_V = {a.f_v_hz / 1e3:.3f} kHz "
                     f"(RP2040 sysclk {a.sysclk_hz / 1e6:.3f} MHz, {status})")
    lines.append("")
    lines.append(spectrum_chart(p))
    return "\n".join(lines)


@click.command("plan")
@click.option("--anchors", "n_anchors", type=int, default=1, show_default=True, help="Anchors to plan.")
@click.option("--max-range", "max_range_m", type=float, default=5.0, show_default=True,
              help="Farthest anchor range, m.")
@click.option("--min-range", "min_range_m", type=float, default=0.3, show_default=True,
              help="Nearest anchor range, m.")
@click.option("--clutter-range", "clutter_range_m", type=float, default=None,
              help="Static clutter extends to this range, m [default: the max range].")
@click.option("--guard-bins", type=float, default=1.0, show_default=True,
              help="Minimum gap between a used sideband and anything else, FFT bins.")
@click.option("--max-harmonic", type=int, default=5, show_default=True, help="Highest harmonic order considered.")
@click.option("--grid-hz", type=float, default=None,
              help="Plan on multiples of this step, Hz [default: chirp-rate / bin-width multiples].")
@click.option("--duty", type=float, default=0.5, show_default=True, help="Square-wave duty (0.5: odd harmonics).")
@click.option("--sidebands", type=click.Choice(SIDEBAND_MODES), default="both", show_default=True,
              help="Keep both first-order sidebands clean, or only the clean-half one.")
@click.option("--if-lowpass-hz", type=float, default=None,
              help="IF anti-alias corner, Hz: harmonics wholly above it are ignored [default: all alias].")
@click.option("--antialias", is_flag=True, help="Same as --if-lowpass-hz fs/2 (an ideal anti-alias filter).")
@click.option("--iq-sign", type=click.Choice(["1", "-1", "+1"]), default="1", show_default=True,
              help="I/Q sign convention (hw_docs/frames.md §6); -1 puts the clutter on the negative half.")
@click.option("--samples", type=click.Choice([str(n) for n in ALLOWED_SAMPLES]), default=None,
              help="Samples per chirp [64].")
@click.option("--chirps", type=int, default=None, help="Chirps per frame [16].")
@click.option("--bandwidth-hz", type=float, default=None, help="Swept bandwidth, Hz [200e6].")
@click.option("--f-lower-hz", type=float, default=None, help="Chirp start frequency, Hz.")
@click.option("--f-upper-hz", type=float, default=None, help="Chirp stop frequency, Hz.")
@click.option("--ramp-time-s", type=float, default=None, help="Ramp time, s [300e-6].")
@click.option("--sample-rate-hz", type=float, default=None,
              help="ADC sample rate, Hz [213675 at power-on; with --samples/--chirps/--ramp-time-s what the board "
                   "sets then: samples / ramp time, whole Hz].")
@click.option("--chirp-overhead-s", type=float, default=None, help="Ramp-down + settle time per chirp, s [200e-6].")
@click.option("--from-radar", "port", default=None, metavar="PORT",
              help="Read the radar configuration from a Position2Go at PORT instead (its reported values).")
@click.option("--json", "as_json", is_flag=True, help="Print only JSON.")
@click.option("--plot", "plot_path", type=click.Path(dir_okay=False), default=None,
              help="Also write the spectrum allocation as a PNG.")
@click.option("--overwrite", is_flag=True, help="Replace the --plot file if it exists.")
@click.option("--site", "site_file", type=click.Path(dir_okay=False), default=None,
              help="Check a site file's frequencies against its geometry instead of planning: which anchors are seen "
                   "together over the flight volume, and whether their sidebands collide there (hw_docs/"
                   "anchor-planning.md §7).")
@click.option("--volume", default=None, metavar="X0,Y0,Z0,X1,Y1,Z1",
              help="With --site: the flight volume's lowest and highest corner, site frame, m [the anchors' box "
                   "widened by --max-range, ±0.5 m in height].")
@click.option("--step-m", type=float, default=0.25, show_default=True, help="With --site: grid step, m.")
@click.option("--drone-yaw-deg", "yaws", type=float, multiple=True,
              help="With --site: the drone's heading(s) in the site frame, degrees (repeatable) [every 10°].")
@click.option("--radar-fov-deg", type=float, default=45.0, show_default=True,
              help="With --site: an anchor is seen within this angle of the radars' boresight, degrees.")
@click.option("--anchor-fov-deg", type=float, default=45.0, show_default=True,
              help="With --site: the drone is seen by an anchor within this angle of its boresight, degrees.")
@click.pass_context
def plan(ctx, n_anchors, max_range_m, min_range_m, clutter_range_m, guard_bins, max_harmonic, grid_hz, duty,
         sidebands, if_lowpass_hz, antialias, iq_sign, samples, chirps, bandwidth_hz, f_lower_hz, f_upper_hz,
         ramp_time_s, sample_rate_hz, chirp_overhead_s, port, as_json, plot_path, overwrite, site_file, volume,
         step_m, yaws, radar_fov_deg, anchor_fov_deg):
    """Assign (f_H, f_V) per anchor so every used sideband stays clear of the rest, DC/clutter and Nyquist.

    `mifly anchor apply PORT --plan FILE [--anchor-id N]` writes one anchor of the --json output. With --site,
    check a site's frequencies against its geometry instead (exit 6 when sidebands of anchors seen together
    collide somewhere in the flight volume).
    """
    radar_opts = dict(samples=None if samples is None else int(samples), chirps=chirps, bandwidth_hz=bandwidth_hz,
                      f_lower_hz=f_lower_hz, f_upper_hz=f_upper_hz, ramp_time_s=ramp_time_s,
                      sample_rate_hz=sample_rate_hz, chirp_overhead_s=chirp_overhead_s)
    site_only = ("volume", "yaws")
    src = click.core.ParameterSource
    if site_file is None:
        given = [n for n in site_only + ("step_m", "radar_fov_deg", "anchor_fov_deg")
                 if ctx.get_parameter_source(n) not in (src.DEFAULT, None)]
        if given:
            raise CliError(f"--{given[0].replace('_', '-').replace('yaws', 'drone-yaw-deg')} needs --site",
                           EXIT_BAD_INPUT)
    else:
        try:
            for n, opt in (("n_anchors", "--anchors"), ("grid_hz", "--grid-hz"), ("plot_path", "--plot"),
                           ("if_lowpass_hz", "--if-lowpass-hz"), ("antialias", "--antialias")):
                if ctx.get_parameter_source(n) not in (src.DEFAULT, None):
                    raise CliError(f"{opt} does not apply to --site (the site file holds the anchors and their "
                                   "frequencies)", EXIT_BAD_INPUT)
            report, text = _site_check(site_file, volume, step_m, yaws, radar_fov_deg, anchor_fov_deg, max_range_m,
                                       min_range_m, clutter_range_m, guard_bins, max_harmonic, duty, sidebands,
                                       int(iq_sign), radar_opts, port)
        except (CliError, ValueError) as exc:
            message = CliError.describe(exc)
            if as_json:
                click.echo(json.dumps({"error": message}))
            raise CliError(message, exc.exit_code if isinstance(exc, CliError) else EXIT_BAD_INPUT) from None
        ok = not report.collisions
        if as_json:
            click.echo(json.dumps({"site": site_file, "ok": ok, **report.to_json()}))
        else:
            click.echo(text)
        if not ok:
            raise CliError(f"{site_file}: sidebands of anchors seen together collide at {report.collision_positions} "
                           f"of {report.positions} positions (listed above)", EXIT_NO_PLAN)
        return
    try:
        target = check_output(plot_path, "--plot", overwrite=overwrite) if plot_path else None  # before the work
        p = _run(n_anchors, max_range_m, min_range_m, clutter_range_m, guard_bins, max_harmonic, grid_hz, duty,
                 sidebands, if_lowpass_hz, antialias, int(iq_sign), radar_opts, port)
        if target is not None:
            with output_path(target) as path:  # atomically; a device node is never renamed over
                plot_plan(p, path)
    except (CliError, ValueError) as exc:
        message = _option_names(CliError.describe(exc)) if type(exc) is ValueError else CliError.describe(exc)
        if as_json:
            click.echo(json.dumps({"error": message}))
        code = exc.exit_code if isinstance(exc, CliError) else \
            EXIT_NO_PLAN if isinstance(exc, PlanError) else EXIT_BAD_INPUT
        raise CliError(message, code) from None
    if as_json:
        click.echo(json.dumps(p.to_json()))
    else:
        click.echo(_plan_text(p))
        if plot_path:
            click.echo(f"plot written to {plot_path}")


#: planner parameter → the CLI option that sets it (so input errors name what the user typed).
_OPTION_OF = {"n_anchors": "--anchors", "max_range_m": "--max-range", "min_range_m": "--min-range",
              "clutter_range_m": "--clutter-range", "guard_bins": "--guard-bins", "max_harmonic": "--max-harmonic",
              "grid_hz": "--grid-hz", "duty": "--duty", "if_lowpass_hz": "--if-lowpass-hz"}


def _option_names(message: str) -> str:
    for param, option in _OPTION_OF.items():
        message = message.replace(param, option)
    return message


def _run(n_anchors, max_range_m, min_range_m, clutter_range_m, guard_bins, max_harmonic, grid_hz, duty, sidebands,
         if_lowpass_hz, antialias, iq_sign, radar_opts, port):
    given = [name for name in _RADAR_OPTIONS if radar_opts[name] is not None]
    if port is not None and given:
        raise CliError("--from-radar cannot be combined with radar options (--"
                       + ", --".join(n.replace("_", "-") for n in given) + ")", EXIT_BAD_INPUT)
    if antialias and if_lowpass_hz is not None:
        raise CliError("give either --antialias or --if-lowpass-hz, not both", EXIT_BAD_INPUT)
    radar = radar_from_device(port) if port is not None else radar_from_options(**radar_opts)
    if antialias:
        if_lowpass_hz = radar.fs_hz / 2
    return make_plan(n_anchors, max_range_m, min_range_m=min_range_m, clutter_range_m=clutter_range_m, radar=radar,
                     guard_bins=guard_bins, max_harmonic=max_harmonic, grid_hz=grid_hz, duty=duty,
                     sidebands=sidebands, if_lowpass_hz=if_lowpass_hz, iq_sign=iq_sign,
                     progress=_progress, progress_after_s=planner.PROGRESS_AFTER_S)


def _progress(message: str) -> None:
    click.echo(f"planning: {message}", err=True)


def _parse_volume(text: str):
    try:
        v = [float(x) for x in text.split(",")]
    except ValueError:
        v = []
    if len(v) != 6 or not all(map(math.isfinite, v)) or any(v[i + 3] < v[i] for i in range(3)):
        raise CliError(f"--volume must be X0,Y0,Z0,X1,Y1,Z1 (the lowest then the highest corner, m), got {text!r}",
                       EXIT_BAD_INPUT)
    return [v[:3], v[3:]]


def _site_check(site_file, volume, step_m, yaws, radar_fov_deg, anchor_fov_deg, max_range_m, min_range_m,
                clutter_range_m, guard_bins, max_harmonic, duty, sidebands, iq_sign, radar_opts, port):
    """``(report, text)`` of ``mifly anchor plan --site`` (mifly.core.site_plan.check_site_plan)."""
    import numpy as np

    from mifly.cli.site_file import load_site
    from mifly.core.site_plan import VisibilityModel, check_site_plan

    given = [name for name in _RADAR_OPTIONS if radar_opts[name] is not None]
    if port is not None and given:
        raise CliError("--from-radar cannot be combined with radar options", EXIT_BAD_INPUT)
    radar = radar_from_device(port) if port is not None else radar_from_options(**radar_opts)
    site = load_site(site_file, check_frequencies=False)
    try:
        model = VisibilityModel(radar_half_fov_deg=radar_fov_deg, anchor_half_fov_deg=anchor_fov_deg,
                                min_range_m=min_range_m, max_range_m=max_range_m)
    except ValueError as exc:
        raise CliError(str(exc).replace("radar_half_fov_deg", "--radar-fov-deg").replace(
            "anchor_half_fov_deg", "--anchor-fov-deg").replace("min_range_m", "--min-range").replace(
            "max_range_m", "--max-range"), EXIT_BAD_INPUT) from None
    if volume is None:
        t = np.stack([a.position_m for a in site.anchors])
        vol = [[t[:, 0].min() - max_range_m, t[:, 1].min() - max_range_m, t[:, 2].min() - 0.5],
               [t[:, 0].max() + max_range_m, t[:, 1].max() + max_range_m, t[:, 2].max() + 0.5]]
    else:
        vol = _parse_volume(volume)
    try:
        r = check_site_plan(site, vol, step_m=step_m, headings_deg=list(yaws) or None, model=model, radar=radar,
                            guard_bins=guard_bins, max_harmonic=max_harmonic, duty=duty, sidebands=sidebands,
                            iq_sign=iq_sign, clutter_range_m=clutter_range_m)
    except ValueError as exc:
        raise CliError(str(exc).replace("step_m", "--step-m").replace("volume_m", "--volume").replace(
            "headings_deg", "--drone-yaw-deg").replace("guard_bins", "--guard-bins").replace(
            "max_harmonic", "--max-harmonic").replace("duty", "--duty"), EXIT_BAD_INPUT) from None
    v = r.volume_m
    heads = "every 10°" if not yaws else ", ".join(f"{y:g}°" for y in yaws)
    lines = [f"{site_file}: {len(site.anchors)} anchors ({', '.join(a.id for a in site.anchors)}); flight volume "
             f"x {v[0, 0]:g}…{v[1, 0]:g}, y {v[0, 1]:g}…{v[1, 1]:g}, z {v[0, 2]:g}…{v[1, 2]:g} m, {r.positions} "
             f"positions {r.step_m:g} m apart, headings {heads}",
             f"seen: within ±{radar_fov_deg:g}° of the radars' boresight, ±{anchor_fov_deg:g}° of an anchor's, "
             f"{min_range_m:g}–{max_range_m:g} m; {radar.samples_per_chirp} samples per chirp",
             f"coverage: {r.covered:.0%} of positions see an anchor, {r.multi:.0%} see two or more (best heading); "
             "each anchor: " + ", ".join(f"{k} {f:.0%}" for k, f in r.visible.items())]
    lines.append("seen together: " + (", ".join(f"{k} at {n} positions" for k, n in r.together.items())
                                      or "no two anchors anywhere"))
    if r.never_together:
        lines.append("never seen together: " + ", ".join(r.never_together) + " (their sidebands cannot meet)")
    if r.largest_set:
        lines.append("most anchors seen at once: " + "+".join(r.largest_set))
    if not r.collisions:
        lines.append(f"sideband collisions: none — every used sideband keeps its {guard_bins:g}-bin guard from the "
                     "anchors seen with it at every position")
    else:
        lines.append(f"sideband collisions at {r.collision_positions} of {r.positions} positions:")
        for k, c in sorted(r.collisions.items(), key=lambda kv: kv[1]["gap_bins"])[:10]:
            a = c["at_m"]
            lines.append(f"  {c['text']}: at {c['positions']} positions, worst {c['gap_bins']:.2f} bins apart at "
                         f"({a[0]:+.2f}, {a[1]:+.2f}, {a[2]:+.2f}) m")
        if len(r.collisions) > 10:
            lines.append(f"  … and {len(r.collisions) - 10} more")
    return r, "\n".join(lines)
