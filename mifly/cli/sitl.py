"""``mifly sitl``: a closed loop on one machine — PX4 SITL (SIH) flies on MiFly's poses alone (hw_docs/sitl.md).

Exit codes: 0 the flight flew and landed · 2 bad arguments (no PX4 build at ``--px4``, a start point outside the
anchor's view, an output refused) · 1 the loop itself failed (an emulator did not start, …) · 10 PX4's links could
not be opened (a port in use: another PX4 or ground station) · 12 the loop fell behind (printed after the
report) · 16 PX4 did not fly: it never fused the poses, refused offboard or arming, or did not reach the start
point (the line says which step) · 130 interrupted.
"""
from __future__ import annotations

import json
import threading

import click

from mifly.cli.errors import CliError
from mifly.cli.params import SEED, FiniteFloat
from mifly.cli.run import live_view_option

EXIT_DID_NOT_FLY = 16
EXIT_INTERRUPTED = 130


def _triple(ctx, param, value):
    if value is None:
        return None
    try:
        parts = [float(p) for p in str(value).split(",")]
        if len(parts) != 3 or not all(abs(p) < 1e3 for p in parts):
            raise ValueError
    except ValueError:
        raise click.BadParameter(f"must be X,Y,Z (three numbers, m, anchor frame), got {value!r}") from None
    return tuple(parts)


def _params(ctx, param, values):
    """``NAME=VALUE`` options → ``((NAME, int or float), ...)``; a value with a point or exponent is a float."""
    from mifly.field.sitl.loop import autopilot_overrides

    out: list = []
    for text in values:
        name, sep, raw = str(text).partition("=")
        try:
            value = float(raw) if any(c in raw for c in ".eEn") else int(raw, 10)
        except ValueError:
            value = None
        if not sep or value is None:
            raise click.BadParameter(f"{text!r}: must be NAME=VALUE with VALUE a number")
        try:
            out = list(autopilot_overrides(out + [(name.strip(), value)]))
        except ValueError as exc:
            raise click.BadParameter(f"{text!r}: {str(exc).removeprefix('autopilot_params: ')}") from None
    return tuple(out)


@click.command("sitl")
@click.option("--px4", "px4_build", type=click.Path(file_okay=False), default=None, metavar="BUILD_DIR",
              help="PX4 build directory (build/px4_sitl_sih) to start PX4 SITL from; without it, attach to a PX4 SITL "
                   "already running on this machine.")
@click.option("--ardupilot", "ardupilot_build", type=click.Path(file_okay=False), default=None, metavar="BUILD_DIR",
              help="ArduCopter SITL build directory (build/sitl) to start instead of PX4 (hw_docs/sitl-ardupilot.md).")
@click.option("--autopilot", type=click.Choice(["px4", "ardupilot"]), default=None,
              help="The autopilot to attach to when neither --px4 nor --ardupilot starts one (default px4).")
@click.option("--seconds", type=FiniteFloat(5, 3600), default=60.0, show_default=True,
              help="Length of the pattern (the hold, for hover).")
@click.option("--pattern", type=click.Choice(["hover", "square", "figure8"]), default="hover", show_default=True)
@click.option("--anchor-heading-deg", type=FiniteFloat(-360, 360), default=30.0, show_default=True,
              help="The anchor's heading as PX4's compass gives it (the localizer is told this).")
@click.option("--start", default="0,-2,0", show_default=True, callback=_triple, metavar="X,Y,Z",
              help="Start point in the anchor frame (m): x right along its face, y towards it, z up.")
@click.option("--anchor-height-m", type=FiniteFloat(0.2, 10), default=1.0, show_default=True,
              help="Height of the anchor above the ground the vehicle starts from.")
@click.option("--unplug-at", type=FiniteFloat(0), default=None,
              help="Pull the H radar's cable this long (s) after the pattern began, for 2 s.")
@click.option("--frame-interval-ms", type=FiniteFloat(11, 1000), default=30.0, show_default=True,
              help="The H radar's frame interval (V's is 4 % longer); 30 ms is what this 2-core machine sustains "
                   "with PX4 alongside.")
@click.option("--instance", type=click.IntRange(0, 9), default=0, show_default=True,
              help="PX4 SITL instance (px4 -i N): its UDP ports are PX4's defaults + N (hw_docs/sitl.md §2).")
@click.option("--seed", type=SEED, default=0, show_default=True, help="Simulation seed (radars, anchor).")
@click.option("--calibration", "calibration_file", type=click.Path(dir_okay=False, exists=True), default=None,
              help="The calibration mifly run is given (default: the simulated drone's true one, as rehearse does).")
@click.option("--record", type=click.Path(dir_okay=False), default=None, help="Write the flight recording here.")
@click.option("--plot", type=click.Path(dir_okay=False), default=None,
              help="Write a figure of setpoint, truth and poses (PNG).")
@click.option("--overwrite", is_flag=True, help="Replace --record / --plot files that exist.")
@click.option("--autopilot-param", "autopilot_params", multiple=True, callback=_params, metavar="NAME=VALUE",
              help="Set an autopilot parameter over mifly sitl's own (hw_docs/sitl.md §2), e.g. MPC_XY_P=1.2; "
                   "repeatable; read back after start-up (a name the build does not hold stops the flight). Only "
                   "with --px4 or --ardupilot.")
@click.option("--json", "as_json", is_flag=True, help="Print the report as one JSON object (hw_docs/sitl.md §5).")
@live_view_option
@click.option("-v", "--verbose", count=True, help="Log pipeline, driver and link events on stderr.")
def sitl(px4_build, ardupilot_build, autopilot, seconds, pattern, anchor_heading_deg, start, anchor_height_m, unplug_at, frame_interval_ms,
         instance, seed, calibration_file, record, plot, overwrite, autopilot_params, as_json, foxglove, verbose):
    """Closed loop: PX4 SITL flies a pattern in front of the anchor on MiFly's poses alone (GPS off)."""
    import os
    import tempfile

    if px4_build is not None and ardupilot_build is not None:
        raise CliError("give --px4 or --ardupilot, not both", 2)
    if autopilot is not None and (px4_build or ardupilot_build) and \
            autopilot != ("ardupilot" if ardupilot_build else "px4"):
        raise CliError(f"--autopilot {autopilot} contradicts the build given", 2)
    if autopilot_params and px4_build is None and ardupilot_build is None:
        raise CliError("--autopilot-param needs --px4 or --ardupilot: an autopilot already running keeps its own", 2)
    autopilot = "ardupilot" if ardupilot_build else (autopilot or "px4")
    build = ardupilot_build or px4_build

    from mifly.cli.outputs import check_output
    from mifly.cli.run import configure_logging, live_session, live_view
    from mifly.field.sitl.loop import SitlSettings, sitl as fly, sitl_calibration
    from mifly.field.sitl.px4 import Px4Error

    tmp_cal = None
    if calibration_file is None:  # the simulated drone's true calibration, as rehearse gives its localizer
        from calibration.file import save_calibration

        fd, tmp_cal = tempfile.mkstemp(prefix="mifly-sitl-", suffix=".yaml")
        os.close(fd)
        save_calibration(tmp_cal, sitl_calibration(seed, anchor_heading_deg))
        calibration_file = tmp_cal
    run_view = None
    if foxglove is not None:  # the loop's view on PORT (truth, setpoints); mifly run's own on PORT + 1
        run_view = f"{foxglove[0]}:{foxglove[1] + 1 if foxglove[1] else 0}"
    try:
        settings = SitlSettings(px4_build=build, autopilot=autopilot, seconds=seconds, pattern=pattern,
                                anchor_heading_deg=anchor_heading_deg, start_m=start, anchor_height_m=anchor_height_m,
                                unplug_at_s=unplug_at, frame_interval_s=frame_interval_ms / 1e3, record=record,
                                seed=seed, plot=plot, instance=instance, calibration_file=calibration_file,
                                run_foxglove=run_view, autopilot_params=autopilot_params)
    except ValueError as exc:
        raise CliError(str(exc), 2) from None
    if px4_build is not None:
        from mifly.field.sitl.px4 import Px4Process

        try:
            Px4Process(px4_build, {}).discard()  # the build is checked; its unused working directory goes
        except Px4Error as exc:
            raise CliError(str(exc), 2) from None
    if ardupilot_build is not None:
        from mifly.field.sitl.ardupilot import ArduPilotError, ArduPilotProcess

        try:
            ArduPilotProcess(ardupilot_build, {}).discard()
        except ArduPilotError as exc:
            raise CliError(f"--ardupilot: {exc}", 2) from None
    for path, opt in ((record, "--record"), (plot, "--plot")):
        if path is not None:
            check_output(path, opt, overwrite=overwrite, stream=opt == "--record")
    configure_logging(verbose)
    stop = threading.Event()
    try:
        with live_view(foxglove) as view, live_session(stop, title="mifly sitl") as display:
            result = _fly(fly, settings, stop, view, display)
    finally:
        if tmp_cal is not None:
            os.unlink(tmp_cal)
    out = result.report
    if view is not None:
        out["live_view"] = view.stats()
    if as_json:
        click.echo(json.dumps(out))
    else:
        _print(out)
    if display.interrupted_by is not None:
        click.echo("mifly: interrupted", err=True)
        raise click.exceptions.Exit(EXIT_INTERRUPTED)
    if result.error:
        raise CliError(result.error, EXIT_DID_NOT_FLY)
    if result.behind:
        from mifly.cli.run import EXIT_BEHIND

        raise CliError("fell behind: the pipeline lost pairs to lateness or the emulators synthesized more than 5 % "
                       "of frames past the truth (see the report's run and boards)", EXIT_BEHIND)


def _fly(fly, settings, stop, view, display):
    """Run the loop; its failures as one line with their exit codes."""
    from mifly.field.sitl.links import AutopilotError

    try:
        return fly(settings, stop=stop, observers=[view] if view else (),
                   log=lambda line: click.echo(f"mifly sitl: {line}", err=True))
    except AutopilotError as exc:
        if display.interrupted_by is not None:
            click.echo("mifly: interrupted", err=True)
            raise click.exceptions.Exit(EXIT_INTERRUPTED) from None
        raise CliError(str(exc), EXIT_DID_NOT_FLY) from None
    except OSError as exc:
        if getattr(exc, "errno", None) == 98:  # EADDRINUSE
            raise CliError(f"a PX4 link port is in use ({exc}): another PX4 or ground station is running", 10) \
                from None
        raise
    except RuntimeError as exc:
        raise CliError(f"sitl failed: {exc}", 1) from None


def _print(out: dict) -> None:
    cm = lambda v: "-" if v is None else f"{v * 100:.1f}"  # noqa: E731
    h, p = out["hold_error_m"]["3d"], out["pose_error_m"]["3d"]
    ev = out.get("ev") or {}
    click.echo(f"{out['pattern']} for {out['seconds']:g} s at anchor heading {out['anchor_heading_deg']:g}°: "
               f"hold error p50 {cm(h['p50'])} / p90 {cm(h['p90'])} / max {cm(h['max'])} cm; our pose error p50 "
               f"{cm(p['p50'])} / p90 {cm(p['p90'])} cm; EV fused {ev.get('first_fusion_s')} s after the first pose, "
               f"{'-' if ev.get('share') is None else round(ev['share'] * 100, 1)} % of the flight")
    if "legs" in out:
        click.echo(f"legs {out['legs']['legs']}, wrong-way {out['legs']['wrong_way']}")
    if "unplug" in out:
        u = out["unplug"]
        click.echo(f"outage: drift {cm(u['drift_m'])} cm, back within 10 cm after {u['recovery_s']} s, stale poses "
                   f"{u['stale_poses']}, reset_counter {u['reset_counter']['before']} → {u['reset_counter']['after']}")
    fov = out.get("field_of_view") or {}
    if fov.get("left"):
        click.echo(f"the vehicle left the anchor's field of view (radar {fov['radar_max_deg']}°, anchor "
                   f"{fov['anchor_max_deg']}°)")
