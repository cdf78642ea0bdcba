"""``mifly eval``: MiFly's poses against a motion-capture export — the paper's Table I, plots, HTML report.

``mifly eval POSES... --mocap MOCAP... [options]`` pairs the files in order (one flight each). ``mifly eval POSES...
--mocap MOCAP --compare`` evaluates several pose sets of one flight (single-shot, filter, smoother; two versions)
against the one take with one alignment, side by side. ``mifly eval simulate -o DIR`` writes a simulated flight's
poses and Motive export to try it without a lab. ``--json`` prints ``{"units", "pairs", "availability",
"time_offset_s", "alignment": {"R", "t_m", "rms_m", …}, "errors", …}`` (hw_docs/evaluation.md §6; with
``--compare`` §6.1). Exit codes: 0 done, 2 bad input or a flight that cannot be aligned (one line on stderr).
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import click
import numpy as np

from mifly.cli.errors import CliError
from mifly.cli.params import OFFSET_S, SEED, BoundedInt, FiniteFloat
from mifly.cli.outputs import check_output, check_output_dir, output_path, refuse_inputs, write_output

EXIT_BAD_INPUT = 2


class _EvalCommand(click.Command):
    """``mifly eval`` itself, plus ``mifly eval simulate …`` dispatched to :data:`simulate`.

    A group cannot take POSES... positionals and subcommands at once; the one word "simulate" in first place
    selects the simulator, anything else is a poses file.
    """

    def make_context(self, info_name, args, parent=None, **extra):
        if args and args[0] == "simulate":
            return simulate.make_context(f"{info_name} simulate", list(args[1:]), parent=parent, **extra)
        return super().make_context(info_name, args, parent=parent, **extra)


def _label(axis: str) -> str:
    name = "3D" if axis == "3d" else axis.upper() if len(axis) == 1 else axis.capitalize()
    return f"{name} ({'cm' if axis in ('x', 'y', 'z', '3d') else 'deg'})"


def _print_text(ev) -> None:
    from rich.console import Console
    from rich.table import Table

    from mifly.offline.error_stats import AXES, POSITION_AXES, paper_table

    console = Console(file=sys.stdout, width=None if sys.stdout.isatty() else 160)  # a pipe gets whole rows
    cols = [("all flights", ev.table)] + ([(f.name, f.table) for f in ev.flights] if len(ev.flights) > 1 else [])
    cols.append(("paper, Table I", paper_table()))
    table = Table(title="Localization & rotation error against motion capture (p10 / p50 / p90)")
    table.add_column("Axis", style="bold", no_wrap=True)
    for name, _ in cols:
        table.add_column(name, justify="right", no_wrap=True)
    for axis in AXES:
        fmt = (lambda v: f"{v * 100:.1f}") if axis in POSITION_AXES else (lambda v: f"{v:.2f}")
        table.add_row(_label(axis), *[" / ".join(fmt(t[axis][q]) for q in ("p10", "p50", "p90")) for _, t in cols],
                      end_section=(axis == "yaw"))
    console.print(table)
    console.print(f"{ev.pairs} pose rows, availability {ev.availability * 100:.1f} % (rows with a fix), "
                  f"{sum(f.evaluated for f in ev.flights)} fixes compared with motion capture.")
    for f in ev.flights:
        a = f.alignment
        tau = f"{a.time_offset_s:.4f} s" + (" (given)" if a.given["time"] else
                                            f" ± {a.time_offset_sigma_s * 1e3:.2f} ms")
        anchor = ("given" if a.given["anchor"] else
                  f"σ ≤ {np.max(a.anchor_sigma_deg):.3f}° / {np.max(a.anchor_sigma_m) * 1e3:.2f} mm")
        console.print(f"{f.name}: time offset {tau}; {'site frame' if f.frame == 'site' else 'anchor'} at "
                      f"({', '.join(f'{v:.4f}' for v in a.anchor_in_mocap.t_m)}) m in the mocap frame ({anchor}); "
                      f"fit RMS {a.rms_m * 1e3:.1f} mm, {a.rms_deg:.2f}°; lever arm "
                      f"({', '.join(f'{v * 1e3:.1f}' for v in a.body_in_rigid.t_m)}) mm"
                      f"{' (given)' if a.given['lever_arm'] else ''}; {f.mocap_missing} mocap samples missing.")
        if f.frame == "site":
            console.print(f"{f.name}: 3D error p50 / p90 by the anchors fused: " + "; ".join(
                f"{k} {v['p50_m'] * 100:.1f} / {v['p90_m'] * 100:.1f} cm ({v['fixes']})"
                for k, v in f.by_anchors().items()) + ".")


def _print_compare(evs: list) -> None:
    """The ``--compare`` table: one column per pose set, then each set's availability and the shared alignment."""
    from rich.console import Console
    from rich.table import Table

    from mifly.offline.error_stats import AXES, POSITION_AXES

    console = Console(file=sys.stdout, width=None if sys.stdout.isatty() else 160)
    table = Table(title="Pose sets of one flight against motion capture, one alignment (p10 / p50 / p90)")
    table.add_column("Axis", style="bold", no_wrap=True)
    for ev in evs:
        table.add_column(ev.flights[0].name, justify="right", no_wrap=True)
    for axis in AXES:
        fmt = (lambda v: f"{v * 100:.1f}") if axis in POSITION_AXES else (lambda v: f"{v:.2f}")
        table.add_row(_label(axis), *[" / ".join(fmt(ev.table[axis][q]) for q in ("p10", "p50", "p90"))
                                      for ev in evs], end_section=(axis == "yaw"))
    console.print(table)
    ref = evs[0].flights[0]
    for ev in evs:
        f = ev.flights[0]
        console.print(f"{f.name}: {f.pairs} pose rows, availability {ev.availability * 100:.1f} %, {f.evaluated} "
                      f"poses compared; 3D p50 {ev.table['3d']['p50'] / evs[0].table['3d']['p50']:.2f}× "
                      f"{ref.name}'s.")
    a = ref.alignment
    console.print(f"alignment from {ref.name}, used for every set: time offset {a.time_offset_s:.4f} s, anchor at "
                  f"({', '.join(f'{v:.4f}' for v in a.anchor_in_mocap.t_m)}) m in the mocap frame, fit RMS "
                  f"{a.rms_m * 1e3:.1f} mm, {a.rms_deg:.2f}°.")


def _compare_json(evs: list, paths) -> dict:
    """The ``--compare`` JSON: the reference's alignment once, then each set's figures (hw_docs/evaluation.md §6.1)."""
    ref = evs[0].flights[0].alignment
    return {"units": {"position": "m", "rotation": "deg"}, "reference": str(paths[0]),
            "time_offset_s": ref.time_offset_s, "time_offset_sigma_s": ref.time_offset_sigma_s,
            "alignment": ref.to_json(),
            "compared": [{"poses": str(p), "name": ev.flights[0].name, "pairs": ev.pairs,
                          "availability": ev.availability, "evaluated": ev.flights[0].evaluated,
                          "errors": ev.table, "warnings": list(ev.flights[0].warnings)}
                         for p, ev in zip(paths, evs)]}


@click.command("eval", cls=_EvalCommand,
               epilog="Try it without a lab: 'mifly eval simulate -o DIR' (see 'mifly eval simulate --help').")
@click.argument("poses", nargs=-1, required=True, type=click.Path(exists=True, dir_okay=False))
@click.option("--mocap", "mocaps", multiple=True, required=True, type=click.Path(exists=True, dir_okay=False),
              help="Motive CSV export or TUM trajectory; one per POSES file, in the same order.")
@click.option("--rigid-body", help="Rigid body (Motive name) of the drone, when the export has several.")
@click.option("--mocap-up", type=click.Choice(["y", "z"]), default=None,
              help="Up axis of the mocap frame (default: y for Motive, z for TUM); a sanity check only.")
@click.option("--time-offset", "time_offsets", type=OFFSET_S, multiple=True,
              help="t_poses = t_mocap + S, seconds (once for all flights or once per flight); default: estimated.")
@click.option("--max-time-offset", type=FiniteFloat(0, 3600, lo_open=True, unit="s"), default=60.0, show_default=True,
              help="Search range of the estimated offset: the two recordings started within this many seconds.")
@click.option("--anchor-pose", type=click.Path(exists=True, dir_okay=False),
              help="YAML/JSON: the anchor's pose in the mocap frame (position_m, quaternion_wxyz or R); "
                   "default: estimated.")
@click.option("--body-offset", type=click.Path(exists=True, dir_okay=False),
              help="YAML/JSON: the drone body frame's pose in the rigid-body frame (position_m = lever arm, "
                   "quaternion_wxyz or R; either may be left out); default: rotation estimated, lever arm from "
                   "--lever-arm.")
@click.option("--lever-arm", type=FiniteFloat(-2, 2, unit="m"), nargs=3, default=None, metavar="X Y Z",
              help="The drone's reference point in rigid-body coordinates, m (default 0 0 0: pivot at the IMU; |each| <= 2 m).")
@click.option("--estimate-lever-arm", is_flag=True, help="Estimate the lever arm (needs attitude changes).")
@click.option("--report", "report_path", type=click.Path(dir_okay=False),
              help="Write one self-contained HTML report (tables and plots) here.")
@click.option("--overwrite", is_flag=True, help="Replace an existing --report file.")
@click.option("--compare", is_flag=True,
              help="POSES are pose sets of one flight (e.g. localize's single-shot, --method ekf and --smooth "
                   "outputs), all against the one --mocap: aligned once, from the first, and shown side by side.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object to stdout and nothing else there.")
def eval_cmd(poses, mocaps, rigid_body, mocap_up, time_offsets, max_time_offset, anchor_pose, body_offset,
             lever_arm, estimate_lever_arm, report_path, overwrite, compare, as_json):
    """Evaluate MiFly POSES (poses CSV of 'mifly localize' / 'mifly run', or flight recordings) against motion
    capture: Table I percentiles, availability, time offset and alignment with their σ."""
    from mifly.offline.eval.transforms import read_body_offset_file, read_pose_file
    from mifly.offline.eval.mocap import read_mocap
    from mifly.offline.eval.poses import load_poses
    from mifly.offline.eval.session import evaluate_flight, Evaluation

    if compare:
        if len(poses) < 2 or len(mocaps) != 1:
            raise click.UsageError(f"--compare takes two or more POSES of one flight and one --mocap, got "
                                   f"{len(poses)} POSES and {len(mocaps)} --mocap")
        if len(time_offsets) > 1:
            raise click.UsageError("--compare: give --time-offset at most once (one flight)")
        if report_path:
            raise click.UsageError("--compare writes no --report: run 'mifly eval' on one POSES file for its report")
        mocaps = mocaps * len(poses)
    elif len(poses) != len(mocaps):
        raise click.UsageError(f"{len(poses)} POSES file(s) but {len(mocaps)} --mocap file(s): give one --mocap "
                               "per POSES file, in the same order")
    if time_offsets and len(time_offsets) not in (1, len(poses)):
        raise click.UsageError(f"--time-offset given {len(time_offsets)} times: give it once or once per flight")
    if lever_arm is not None and estimate_lever_arm:
        raise click.UsageError("--lever-arm and --estimate-lever-arm exclude each other")
    report = check_output(report_path, "--report", overwrite=overwrite) if report_path else None
    if report is not None:
        refuse_inputs(report, [*poses, *mocaps, anchor_pose, body_offset], "one of the input files")
    anchor = read_pose_file(anchor_pose, "--anchor-pose") if anchor_pose else None
    body_rotation, file_lever = read_body_offset_file(body_offset) if body_offset else (None, None)
    if file_lever is not None:
        if lever_arm is not None or estimate_lever_arm:
            raise click.UsageError("--body-offset already gives the lever arm: drop --lever-arm/--estimate-lever-arm")
        lever_arm = file_lever
    stems = [Path(pf).stem for pf in poses]
    names = stems if len(set(stems)) == len(stems) else [str(pf) for pf in poses]  # --compare's columns, told apart
    flights = []
    for k, (pf, mf) in enumerate(zip(poses, mocaps)):
        track = load_poses(pf)
        if Path(pf).suffix.lower() == ".mcap":    # a flight recording: say what of it could not be read
            from mifly.flight_recording.inspect import inspect_recording

            rep = inspect_recording(pf)
            for problem in (rep.damage_text(), rep.cut_text()):
                if problem:
                    click.echo(f"mifly: warning: {pf}: {problem}; its intact fixes are evaluated", err=True)
        mocap = read_mocap(mf, rigid_body, up_axis=mocap_up)
        tau = (time_offsets[0] if len(time_offsets) == 1 else time_offsets[k]) if time_offsets else None
        shared = {}
        if compare and flights:  # the reference's alignment, for every other set of the flight
            a = flights[0].alignment
            shared = {"time_offset_s": a.time_offset_s, "anchor_in_mocap": a.anchor_in_mocap,
                      "body_in_rigid": a.body_in_rigid}
        try:
            flights.append(evaluate_flight(track, mocap, **({"time_offset_s": tau, "anchor_in_mocap": anchor,
                                                              "body_rotation": body_rotation,
                                                              "lever_arm_m": lever_arm,
                                                              "estimate_lever_arm": estimate_lever_arm}
                                                             if not shared else shared),
                                           max_offset_s=max_time_offset, name=names[k]))
        except ValueError as exc:
            raise CliError(f"{pf} with {mf}: {exc}", EXIT_BAD_INPUT) from None
    if compare:
        evs = [Evaluation([f]) for f in flights]
        for f in flights:
            for w in f.warnings:
                click.echo(f"mifly: warning: {f.name}: {w}", err=True)
        if as_json:
            click.echo(json.dumps(_compare_json(evs, poses)))
        else:
            _print_compare(evs)
        return
    ev = Evaluation(flights)
    for f in flights:
        for w in f.warnings:
            click.echo(f"mifly: warning: {f.name}: {w}", err=True)
    if report is not None:
        from mifly.offline.eval.report import render_html

        write_output(report, render_html(ev))     # atomic: no half file on failure
    if as_json:
        click.echo(json.dumps(ev.to_json()))
    else:
        _print_text(ev)
        if report_path:
            click.echo(f"report: {report_path}")


@click.command("simulate")
@click.option("-o", "--output", "out_dir", required=True, type=click.Path(file_okay=False),
              help="Directory to write into (created).")
@click.option("--seed", type=SEED, default=0, show_default=True, help="Seed of every random choice.")
@click.option("--seconds", type=FiniteFloat(5, 600, unit="s"), default=30.0, show_default=True,
              help="Length of each flight.")
@click.option("--flights", type=BoundedInt(1, 20), default=1, show_default=True,
              help="Number of flights (same room, anchor).")
@click.option("--rate", type=click.Choice(["120", "240"]), default="240", show_default=True,
              help="Motion-capture frame rate, Hz.")
@click.option("--units", type=click.Choice(["Meters", "Millimeters"]), default="Meters", show_default=True,
              help="Length Units of the Motive export.")
@click.option("--tum", is_flag=True, help="Also write each mocap trajectory as a TUM file.")
@click.option("--poses", "poses_from", type=click.Choice(["noise", "localizer"]), default="noise", show_default=True,
              help="noise: truth + known Gaussian noise (fast); localizer: both radars and the IMU simulated and the "
                   "MiFly localizer run on them (one to two seconds of computing per second of flight).")
@click.option("--overwrite", is_flag=True, help="Replace files of an earlier run in DIR.")
@click.option("--json", "as_json", is_flag=True, help="Print the written files and the truth as one JSON object.")
def simulate(out_dir, seed, seconds, flights, rate, units, tum, poses_from, overwrite, as_json):
    """Write simulated flights for 'mifly eval': poses CSV (truth + noise) and a Motive CSV export of the truth."""
    from mifly.offline.eval.mocap import format_motive_csv, format_tum
    from mifly.offline.eval.poses import write_poses
    from mifly.core.frames import matrix_to_quat
    from mifly.offline.eval.mocap_sim import default_setup, simulate_session

    out = Path(check_output_dir(out_dir, "-o"))          # before the simulation: one clean line, exit 2
    names = [f"flight{k + 1}_{kind}" for k in range(flights) for kind in
             ("poses.csv", "mocap.csv") + (("mocap.tum",) if tum else ())]
    targets = {name: check_output(out / name, "-o", overwrite=overwrite)
               for name in names + ["anchor_pose.yaml", "body_offset.yaml", "truth.json"]}
    room = default_setup(seed, rate_hz=float(rate))
    written, truth = [], {"anchor_in_mocap": {"position_m": room.anchor_in_mocap.t_m.tolist(),
                                              "quaternion_wxyz": matrix_to_quat(room.anchor_in_mocap.R).tolist()},
                          "body_in_rigid": {"position_m": room.body_in_rigid.t_m.tolist(),
                                            "quaternion_wxyz": matrix_to_quat(room.body_in_rigid.R).tolist()},
                          "flights": []}
    for k in range(flights):
        s = simulate_session(seed * 100 + k, seconds, mocap_kw={"anchor_in_mocap": room.anchor_in_mocap,
                                                                "body_in_rigid": room.body_in_rigid,
                                                                "rate_hz": room.rate_hz},
                             localizer=poses_from == "localizer")
        setup = s.setup
        pf, mf = out / f"flight{k + 1}_poses.csv", out / f"flight{k + 1}_mocap.csv"
        with output_path(targets[pf.name]) as tmp:
            write_poses(tmp, s.poses)
        write_output(targets[mf.name], format_motive_csv(s.take, units))
        written += [str(pf), str(mf)]
        if tum:
            p, q = s.take.bodies[s.rigid_body]
            tf = out / f"flight{k + 1}_mocap.tum"
            write_output(targets[tf.name], format_tum(s.take.t_s, p, q))
            written.append(str(tf))
        noise = ({"noise_m": [0.01, 0.004, 0.008], "noise_deg": [0.5, 0.5, 1.0]} if poses_from == "noise" else
                 {"poses_from": "MiFly localizer on the simulated radars and IMU"})
        truth["flights"].append({"poses": str(pf), "mocap": str(mf), "time_offset_s": setup.clock_offset_s, **noise})
    import yaml

    write_output(targets["anchor_pose.yaml"], "# the anchor's pose in the mocap frame (simulated truth)\n"
                 + yaml.safe_dump(truth["anchor_in_mocap"]))
    write_output(targets["body_offset.yaml"], "# the drone body frame's pose in the rigid body's frame (simulated "
                 "truth)\n" + yaml.safe_dump(truth["body_in_rigid"]))
    write_output(targets["truth.json"], json.dumps(truth, indent=1))
    written += [str(out / "anchor_pose.yaml"), str(out / "body_offset.yaml"), str(out / "truth.json")]
    lever = " ".join(f"{v:.4f}" for v in room.body_in_rigid.t_m)
    poses_args = " ".join(str(out / f"flight{k + 1}_poses.csv") for k in range(flights))
    mocap_args = " ".join(f"--mocap {out / f'flight{k + 1}_mocap.csv'}" for k in range(flights))
    command = (f"mifly eval {poses_args} {mocap_args} --rigid-body drone --lever-arm {lever} "
               f"--report {out / 'report.html'}")
    if as_json:
        click.echo(json.dumps({"files": written, "truth": truth, "command": command}))
    else:
        for w in written:
            click.echo(f"wrote {w}")
        click.echo(f"next: {command}")


