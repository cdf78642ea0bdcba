"""``mifly rehearse``: a simulated flight through ``mifly run``'s own code path (radar emulators on ptys, an
emulated flight controller on loopback UDP); the flight controller scores what it received against the truth.

Exit codes: 0 ok · 2 bad arguments (or an unusable ``--mavlink-key`` file) · 1 the rehearsal itself failed (an
emulator did not start, ...) · 12 the pipeline fell behind (pairs lost to lateness; printed after the summary) ·
130 interrupted (SIGINT or SIGTERM: the flight stops, the recording is closed and readable, the summary so far is
printed, then ``mifly: interrupted``).
"""
from __future__ import annotations

import json
import threading

import click

from mifly.cli.errors import CliError
from mifly.cli.mavlink import link_security, link_security_options, trust_lines
from mifly.cli.params import SEED, FiniteFloat
from mifly.cli.demo import SITE_SCENARIOS
from mifly.cli.run import command_line, filter_param_option, imu_line, live_view_option, site_localizer_options

EXIT_INTERRUPTED = 130


@click.command("rehearse")
@click.option("--seconds", type=FiniteFloat(1, 3600), default=20.0, show_default=True, help="Flight length.")
@click.option("--seed", type=SEED, default=0, show_default=True, help="Simulation seed.")
@click.option("--unplug-at", type=FiniteFloat(0), default=None,
              help="Pull the H radar's cable at this flight time (s) for --outage-s.")
@click.option("--attitude-gap-at", type=FiniteFloat(0), default=None,
              help="The flight controller stops sending its attitude at this flight time (s) for --outage-s.")
@click.option("--link-drop-at", type=FiniteFloat(0), default=None,
              help="The MAVLink link goes silent both ways at this flight time (s) for --outage-s.")
@click.option("--outage-s", type=FiniteFloat(0.05, 60), default=1.0, show_default=True,
              help="Length of each fault.")
@click.option("--frame-interval-ms", type=FiniteFloat(11, 1000), default=None,
              help="The H radar's frame interval (the V radar's is 4 % longer, so the two drift in phase) "
                   "[default: 25; 100 with --site].")
@click.option("--attitude-hz", type=FiniteFloat(1, 500), default=100.0, show_default=True,
              help="Attitude rate the link asks for and the most the emulated flight controller grants.")
@click.option("--imu-hz", "imu_hz", type=FiniteFloat(0, 1000), default=0.0, show_default=True,
              help="Ask the flight controller for HIGHRES_IMU at this rate (0 = not requested); the emulated one "
                   "streams the flight's specific force and body rates with the simulator's IMU noise, at most "
                   "250 Hz. The --record recording keeps them: `mifly localize --method ekf` runs on it.")
@click.option("--method", type=click.Choice(["single", "ekf"]), default="single", show_default=True,
              help="single: a single-shot fix per H/V pair; ekf: the IMU-radar filter, a pose per radar frame from "
                   "the flight controller's HIGHRES_IMU (asked at 200 Hz unless --imu-hz says otherwise), with "
                   "velocity and covariance (hw_docs/fusion.md §10); the summary adds \"ekf\" (hw_docs/cli.md).")
@click.option("--site", "site_name", type=click.Choice(SITE_SCENARIOS), default=None,
              help="Fly through a simulated site of several anchors instead (hw_docs/site.md §6): poses in the "
                   "site frame over every anchor, as `mifly run --site`; the boards at 256 samples per chirp; the "
                   "summary adds \"site\": {\"fixes_by_anchors\", \"settings\", \"confirm_within_derived\"} "
                   "(the --site-* options: the site localizer's settings). Not with --method ekf or --unplug-at.")
@click.option("--autopilot", type=click.Choice(["px4", "ardupilot"]), default="px4", show_default=True,
              help="What the emulated flight controller's heartbeat says it is (the pose message follows it).")
@click.option("--fc-process/--fc-in-process", "fc_process", default=True, show_default=True,
              help="Run the emulated flight controller in its own process, as a real one is its own hardware "
                   "(--fc-in-process: as threads of this one, sharing the pipeline's interpreter: slower).")
@click.option("--split-cpus/--shared-cpus", "split_cpus", default=True, show_default=True,
              help="Keep the pipeline on one CPU and put the emulated boards and flight controller on the others "
                   "(where this process may run on two or more), as real boards and a real autopilot are hardware "
                   "of their own; --shared-cpus: every process anywhere (hw_docs/field.md §7). The summary's "
                   "\"cpus\" says which were used.")
@click.option("--rt-priority", "rt_priority", type=click.IntRange(0, 99), default=20, show_default=True,
              help="Run the pipeline thread at this real-time (SCHED_FIFO) priority while streaming, its input threads one below, so no other process on the computer delays a fix (0 = normal priority). Needs root, CAP_SYS_NICE or an rtprio limit; refused, the loop runs at the normal priority and says so (hw_docs/field.md §7).")
@click.option("--record", type=click.Path(dir_okay=False), default=None, help="Write the flight recording here.")
@click.option("--overwrite", is_flag=True, help="Replace the --record file if it exists.")
@click.option("--json", "as_json", is_flag=True,
              help='Print {"seconds", "pairs", "fixes", "sent", "stale_sent", "resets", "errors": {"3d": {"p10", '
                   '"p50", "p90"}}, "latency_ms": {"p50", "p99"}, "record", "stages_ms": {stage: {"p50", "p99"}}, '
                   '"attitude": {"rate_hz", "samples", "propagated_fixes"}, "behind", "nofix", "mavlink", "velocity": '
                   '{"sent"}, "output": {"message", "autopilot", "autopilot_name", "min_interval_s", "why", '
                   '"rate_limited"}, "priority": {"asked", "granted"}, "cpus": {"pipeline", "emulators"} or null} (errors in m); with --imu-hz also "imu": '
                   '{"requested_hz", "received", '
                   '"interval_result", "fc_sent"} (HIGHRES_IMU messages received, the MAV_RESULT of the interval '
                   'request or null, messages the emulated flight controller sent).')
@filter_param_option
@site_localizer_options
@link_security_options(target=False)
@live_view_option
@click.option("-v", "--verbose", count=True, help="Log pipeline, driver and link events on stderr.")
def rehearse(seconds, seed, unplug_at, attitude_gap_at, link_drop_at, outage_s, frame_interval_ms, attitude_hz,
             imu_hz, method, site_name, autopilot, fc_process, split_cpus, rt_priority, record, overwrite, as_json,
             filter_params, mavlink_key, foxglove, verbose, **site_options):
    """Field deployment without hardware: both radar emulators and a flight controller, one simulated flight.

    With --mavlink-key the emulated flight controller holds the same key: both ends sign every message and accept
    only signed ones.
    """
    from mifly.field import rehearsal
    from mifly.cli.run import (cli_board_access, configure_logging, fell_behind, live_session, live_view,
                               cli_notice, pipeline_config_for, session_errors, site_settings_for, site_settings_json)

    if filter_params and method != "ekf":
        raise click.UsageError("--filter-param sets the IMU-radar filter: use it with --method ekf")
    if site_name is not None and method == "ekf":
        raise click.UsageError("--site and --method ekf: the filter knows one anchor (use --method single)")
    if site_name is not None and unplug_at is not None:
        raise click.UsageError("--site and --unplug-at: a board that powers up again is back at its power-on chirp "
                               "(64 samples), which the site's frequencies are not planned for")
    site_settings = site_settings_for(site_options, site_name is not None, "--site NAME")
    if frame_interval_ms is None:
        frame_interval_ms = 100.0 if site_name is not None else 25.0
    signing_key, _ = link_security(mavlink_key)
    if record is not None:  # the one output rule (hw_docs/cli.md §3), before the boards start
        from mifly.cli.outputs import check_output

        check_output(record, "--record", overwrite=overwrite, stream=True)
    if method == "ekf" and not imu_hz:
        from mifly.field.live_filter import IMU_RATE_FOR_EKF_HZ

        imu_hz = IMU_RATE_FOR_EKF_HZ
        cli_notice(f"--method ekf: asking for HIGHRES_IMU at {imu_hz:g} Hz (--imu-hz not given)")
    configure_logging(verbose)
    stop = threading.Event()
    with live_view(foxglove) as view, live_session(stop, title="mifly rehearse") as display, session_errors():
        try:
            result = rehearsal.rehearse(seconds, seed=seed, unplug_at=unplug_at, attitude_gap_at=attitude_gap_at,
                                        link_drop_at=link_drop_at, outage_s=outage_s, record=record,
                                        frame_interval_s=frame_interval_ms / 1e3, on_status=display.update,
                                        attitude_rate_hz=attitude_hz, imu_rate_hz=imu_hz, signing_key=signing_key,
                                        fc_autopilot=autopilot,
                                        fc_process=fc_process, observers=[view] if view else (),
                                        stop=stop, board_access=cli_board_access(),
                                        pipeline_config=pipeline_config_for(rt_priority),
                                        on_notice=cli_notice, method=method, site=site_name,
                                        site_settings=site_settings, split_cpus=split_cpus,
                                        filter_overrides=filter_params, command=command_line())
        except RuntimeError as exc:
            raise CliError(f"rehearsal failed: {exc}", 1) from None
    out = result.to_json()
    site_obj = None
    if site_name is not None:  # the settings beside the anchor sets the summary counted (none: no fix)
        site_obj = rehearsal.site_flight_for(site_name, seed, seconds)[4]
        out["site"] = {**out.get("site", {"fixes_by_anchors": {}}), **site_settings_json(site_settings, site_obj)}
    if view is not None:
        out["live_view"] = view.stats()
    if as_json:
        click.echo(json.dumps(out))
    else:
        _print_summary(out, result)
        if site_obj is not None:
            from mifly.cli.run import site_settings_line

            click.echo(site_settings_line(site_settings, site_obj))
    if display.interrupted_by is not None:  # the flight was cut short: hw_docs/cli.md §1
        click.echo("mifly: interrupted", err=True)
        raise click.exceptions.Exit(EXIT_INTERRUPTED)
    fell_behind(out)


def _print_summary(out: dict, result) -> None:
    e = out["errors"]["3d"]
    lat = out["latency_ms"]
    fmt = lambda v, k=100: "-" if v is None else f"{v * k:.1f}"  # noqa: E731
    click.echo(f"{out['sent']} poses sent of {out['fixes']} fixes ({out['pairs']} pairs) in {out['seconds']:.1f} s; "
               f"stale sent {out['stale_sent']}, resets {out['resets']}; 3D error at the flight controller p10 "
               f"{fmt(e['p10'])} / p50 {fmt(e['p50'])} / p90 {fmt(e['p90'])} cm; latency p50 "
               f"{fmt(lat['p50'], 1)} ms, p99 {fmt(lat['p99'], 1)} ms" + (f" → {out['record']}" if out["record"] else ""))
    for line in trust_lines(result.mavlink):
        click.echo(line)
    from mifly.cli.run import priority_line

    line = priority_line(out.get("priority"))
    if line:
        click.echo(line)
    if out.get("imu"):
        click.echo(imu_line(out["imu"]))
    if out.get("ekf"):
        from mifly.cli.run import ekf_line

        click.echo(ekf_line(out["ekf"]))
    for kind, o in result.outages.items():
        resume = "never" if o["resume_s"] is None else f"{o['resume_s']:.2f} s after"
        click.echo(f"  {kind}: {o['during']} poses during the outage, resumed {resume}, reset_counter "
                   f"{o['reset_before']} → {o['reset_after']}")
