"""``mifly recording info|check FILE``: what a recording (a flight recording, version 2, or a radar capture, version 1)
holds — channels, message counts, time span, what the live run made — and what it lost: damaged regions (bytes, the
recording time around them, why) and whether it was closed or cut.

``info`` describes the file and exits 0 whatever its state; ``check`` prints the same, decodes every frame with the
protocol codec, and exits 9 when the file is damaged in the middle, was not closed (cut short), or holds a frame the
codec refuses, with one line saying what was lost and where. Both exit 9 for
a file that is not a recording at all (hw_docs/cli.md §2).
"""
from __future__ import annotations

import json

import click

from mifly.cli.errors import CliError

#: exit status for a recording that cannot be read, or (``check``) one that is damaged or cut.
EXIT_RECORDING = 9


@click.group("recording")
def recording():
    """Inspect recordings (flight recordings of `mifly run`/`rehearse`, captures of `mifly radar capture`)."""


def _report(path):
    from mifly.flight_recording import RecordingError
    from mifly.flight_recording.inspect import inspect_recording

    try:
        return inspect_recording(path)
    except RecordingError as exc:
        raise CliError(f"cannot read recording: {exc}", EXIT_RECORDING) from None


def _print(rep) -> None:
    kind = {1: "radar recording (version 1)", 2: "flight recording (version 2)"}.get(rep.version,
                                                                                   f"version {rep.version!r}")
    if rep.corrupt:
        state = "damaged" + ("" if rep.complete else " and not closed")
    else:
        state = "closed, intact" if rep.complete else "not closed (cut short)"
    click.echo(f"{rep.path}: {kind}, {rep.size} bytes, {state}")
    span = rep.span_s()
    if span is not None and rep.times_ok:
        click.echo(f"  time span {span[0]:.3f}–{span[1]:.3f} s ({span[1] - span[0]:.3f} s)")
    elif span is not None:
        click.echo("  time span: the messages' log times do not follow the recording's start (a simulated clock)")
    for topic, c in rep.channels.items():
        when = "" if c.first_s is None else f"  {c.first_s:.3f}–{c.last_s:.3f} s"
        lost = f", {c.lost} lost" if c.lost else ""
        click.echo(f"  {topic:22s} {c.messages:7d} message(s){lost}{when}")
    if rep.unknown_lost:
        click.echo(f"  {rep.unknown_lost} message(s) on channels whose definition was lost")
    if rep.live is not None:
        click.echo(f"  live run: {rep.live['fix']} fixes, {rep.live['nofix']} NoFix "
                   f"({rep.live['skipped']} pairs skipped as late)")
    for d in rep.damaged:
        click.echo(f"  damaged: {rep.where(d)}")
    if not rep.complete:
        click.echo(f"  {rep.cut_text()}")


def _options(f):
    f = click.option("--json", "as_json", is_flag=True,
                     help='One JSON object on stdout: {"file", "bytes", "version", "complete", "cut_at", "corrupt", '
                          '"damaged", "lost", "frames", "span_s", "channels", "live", "end"}.')(f)
    return click.argument("file", type=click.Path(dir_okay=False))(f)


@recording.command("info")
@_options
def info_cmd(file, as_json):
    """Channels, message counts, time span, what the live run made, damage: exit 0 whatever the file's state."""
    rep = _report(file)
    if as_json:
        click.echo(json.dumps(rep.to_json()))
    else:
        _print(rep)


def _undecodable(path) -> tuple[int, str | None]:
    """How many recorded frames the protocol codec refuses, and the first one's description."""
    from mifly.flight_recording import FlightRecordingReader, RecordingError

    bad, first = 0, None
    try:
        for f in FlightRecordingReader(path).recorded_frames():
            try:
                f.frame  # noqa: B018 - decoding is the check
            except Exception as exc:  # noqa: BLE001 - any codec refusal is a bad frame
                bad += 1
                if first is None:
                    text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
                    first = f"{f.radar} frame {f.index} (frame number {f.frame_number}): {text}"
    except RecordingError as exc:
        raise CliError(f"cannot read recording: {exc}", EXIT_RECORDING) from None
    return bad, first


@recording.command("check")
@_options
def check_cmd(file, as_json):
    """As `info`, also decoding every frame; exit 9 (one line on stderr: what was lost, where) if the file is
    damaged, not closed, or holds a frame the codec refuses."""
    rep = _report(file)
    bad, first = _undecodable(file)
    if as_json:
        click.echo(json.dumps({**rep.to_json(), "undecodable_frames": bad}))
    else:
        _print(rep)
        click.echo("  every frame decodes" if not bad else f"  {bad} frame(s) do not decode")
    if rep.corrupt:
        raise CliError(f"{file}: {rep.damage_text()}", EXIT_RECORDING)
    if not rep.complete:
        raise CliError(f"{file}: {rep.cut_text()}", EXIT_RECORDING)
    if bad:
        raise CliError(f"{file}: {bad} frame(s) do not decode; the first: {first}", EXIT_RECORDING)
