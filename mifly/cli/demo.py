"""``mifly demo``: simulated flights, baseline vs MiFly (single-shot, and fused with the IMU) vs the paper's Table I."""
from __future__ import annotations

import json
import sys

import click

from mifly.cli.params import SEED

from mifly.offline.error_stats import AXES, POSITION_AXES, paper_table

#: the site scenarios (mifly.sim.site_scenarios.SITE_SCENARIOS; named here so the command line loads without it)
SITE_SCENARIOS = ("corridor", "l_hall", "docking_pads")


def _fmt(axis: str, value: float) -> str:
    return f"{value * 100:.1f}" if axis in POSITION_AXES else f"{value:.1f}"


def _label(axis: str) -> str:
    name = "3D" if axis == "3d" else axis.upper() if len(axis) == 1 else axis.capitalize()
    return f"{name} ({'cm' if axis in POSITION_AXES else 'deg'})"


#: The demo's columns: method key → heading.
_COLUMNS = (("baseline", "baseline (paper's method)"), ("mifly", "MiFly (ours)"), ("ekf", "MiFly + IMU filter"),
            ("smoother", "MiFly + IMU smoothed"))
_NAMES = {"baseline": "baseline", "mifly": "MiFly", "ekf": "filter", "smoother": "smoother"}


def _print_table(result) -> None:
    from rich.console import Console
    from rich.table import Table

    console = Console(file=sys.stdout, width=None if sys.stdout.isatty() else 160)  # a pipe gets whole rows
    paper = paper_table()
    table = Table(title="Localization & rotation error (10th / 50th / 90th percentile)")
    table.add_column("Axis", style="bold", no_wrap=True)
    for _, heading in _COLUMNS:
        table.add_column(heading, justify="right", no_wrap=True)
    table.add_column("paper, Table I", justify="right", no_wrap=True)
    for axis in AXES:
        row = [_label(axis)]
        for t in [result.tables[k] for k, _ in _COLUMNS] + [paper]:
            row.append(" / ".join(_fmt(axis, t[axis][k]) for k in ("p10", "p50", "p90")))
        table.add_row(*row, end_section=(axis == "yaw"))
    console.print(table)
    p50 = {k: result.tables[k]["3d"]["p50"] for k, _ in _COLUMNS}
    console.print(f"{result.fixes} frame pairs evaluated (where every method has a pose) out of {result.pairs}; "
                  "poses: " + ", ".join(f"{_NAMES[k]} {result.accepted[k]}" for k, _ in _COLUMNS) + ".")
    console.print(f"MiFly median 3D error is {p50['mifly'] / p50['baseline']:.2f}× the baseline's on the same data; "
                  f"with the IMU, the filter's {p50['ekf'] / p50['mifly']:.2f}× and the smoother's "
                  f"{p50['smoother'] / p50['mifly']:.2f}× MiFly's single-shot median.")
    avail = result.availability
    console.print("Availability (frame pairs with a pose): "
                  + ", ".join(f"{_NAMES[k]} {100 * avail[k]:.1f} %" for k, _ in _COLUMNS) + ".")
    for k, name in (("mifly", "MiFly"), ("baseline", "baseline")):
        top = sorted(result.no_fix_reasons[k].items(), key=lambda kv: -kv[1])[:3]
        if top:
            console.print(f"{name} no-fix reasons: " + "; ".join(f"{why} ×{n}" for why, n in top) + ".")
    own = result.own_3d
    console.print("Over each method's own poses, 3D median / p90: "
                  + "; ".join(f"{_NAMES[k]} {own[k]['p50'] * 100:.1f} / {own[k]['p90'] * 100:.1f} cm "
                              f"({result.accepted[k]})" for k, _ in _COLUMNS) + ".")
    console.print("Calibration: every localizer was given the simulator's true calibration "
                  "(calibration estimation is not part of the demo yet). The filter: its default configuration, "
                  "whose IMU noise is the simulated IMU's (hw_docs/fusion.md). Scenarios: hw_docs/simulator.md.")


def _print_site(result) -> None:
    from rich.console import Console
    from rich.table import Table

    console = Console(file=sys.stdout, width=None if sys.stdout.isatty() else 160)
    console.print(f"{result.description}.")
    table = Table(title="Availability and 3D error per metre flown")
    for name, just in (("flown (m)", "right"), ("x, y (m)", "right"), ("pairs", "right"), ("poses", "right"),
                       ("p50 / p90 (cm)", "right"), ("fused from", "left"), ("detected", "left")):
        table.add_column(name, justify=just, no_wrap=True)
    for b in result.bins:
        err = "—" if b["p50_m"] is None else f"{b['p50_m'] * 100:.1f} / {b['p90_m'] * 100:.1f}"
        table.add_row(f"{b['from_m']:.0f}–{b['to_m']:.0f}", f"{b['x_m']:+.1f}, {b['y_m']:+.1f}", str(b["pairs"]),
                      f"{b['availability'] * 100:.0f} %", err,
                      ", ".join(f"{k} ×{n}" for k, n in sorted(b["anchors"].items())) or "—",
                      ", ".join(f"{k} ×{n}" for k, n in b["detected"].items() if n) or "—")
    console.print(table)
    overall = "no poses" if result.p50_m is None else \
        f"3D error p50 {result.p50_m * 100:.1f} cm, p90 {result.p90_m * 100:.1f} cm"
    console.print(f"{result.pairs} pairs, poses for {result.availability * 100:.1f} %; {overall}; poses by anchor "
                  "set: " + ", ".join(f"{k} {n}" for k, n in sorted(result.by_anchors.items())) + ".")
    console.print("Simulated (each anchor with its own clutter and multipath; the localizer given the true "
                  "calibration). Scenarios: hw_docs/site.md §6.")


def _run_site(name: str, seed: int, as_json: bool) -> None:
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from mifly.offline.site_demo import run_site_demo

    with Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                  TimeElapsedColumn(), transient=True, console=_stderr_console()) as bar:
        task = bar.add_task("starting", total=None)

        def progress(stage, done, total):
            bar.update(task, description=stage, completed=done, total=total)

        result = run_site_demo(name, seed=seed, progress=progress)
    if as_json:
        click.echo(json.dumps(result.to_json()))
    else:
        _print_site(result)


@click.command("demo")
@click.option("--seed", type=SEED, default=0, show_default=True, help="Seed of every random choice.")
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object to stdout and nothing else there.")
@click.option("--site", "site_name", type=click.Choice(SITE_SCENARIOS), default=None,
              help="Instead: a flight through a site of several anchors (corridor: 20 m past four anchors), its "
                   "availability and error per metre flown and which anchors contributed.")
def demo(seed: int, as_json: bool, site_name: str | None):
    """Simulate flights like the paper's (1D/2D/3D, LOS and NLOS) and compare baseline, MiFly, MiFly fused with
    the IMU (filter and smoother) and the paper."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from mifly.offline.demo import run_demo

    if site_name is not None:
        _run_site(site_name, seed, as_json)
        return

    with Progress(TextColumn("{task.description}"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                  TimeElapsedColumn(), transient=True, console=_stderr_console()) as bar:
        task = bar.add_task("starting", total=None)

        def progress(stage, done, total):
            bar.update(task, description=stage, completed=done, total=total)

        result = run_demo(seed=seed, progress=progress)
    if as_json:
        click.echo(json.dumps(result.to_json()))
    else:
        _print_table(result)


def _stderr_console():
    from rich.console import Console

    return Console(file=sys.stderr)
