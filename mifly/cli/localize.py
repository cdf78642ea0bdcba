"""``mifly localize RECORDING``: offline localization of a flight recording (the live run's fixes, bit for bit).

Exit codes: 0 ok · 2 bad arguments / calibration file · 9 unreadable recording.
"""
from __future__ import annotations

import collections
import json

import click

from mifly.cli.errors import CliError

EXIT_RECORDING = 9


def localize_file(path: str, calibration=None):
    """``(records, reader)``: every fix / NoFix record of the recording at ``path``, localized with the settings it
    was recorded with (``calibration`` overrides the recorded one)."""
    from mifly.core.calibration_record import Calibration
    from mifly.flight_recording import FlightRecordingReader, RecordingError
    from mifly.core.localizer import Localizer, LocalizerConfig
    from mifly.field.replay import localize_recording

    try:
        reader = FlightRecordingReader(path)
        md = reader.metadata()
        chirp = reader.chirp_configs()
    except RecordingError as exc:
        raise CliError(f"cannot read recording: {exc}", EXIT_RECORDING) from None
    if set(chirp) != {"H", "V"}:
        raise CliError(f"{path}: a flight recording needs an H and a V radar, found {sorted(chirp)}", EXIT_RECORDING)
    if md.get("f_mod_hz") is None:
        raise CliError(f"{path}: no anchor modulation frequencies recorded (a version-1 radar recording, not a "
                       "flight recording)", EXIT_RECORDING)
    if calibration is None and md.get("calibration") is not None:
        calibration = Calibration.from_dict(md["calibration"])
    lcfg = LocalizerConfig()
    if isinstance(md.get("localizer"), dict):
        known = {k: v for k, v in md["localizer"].items() if k in LocalizerConfig.__dataclass_fields__}
        lcfg = LocalizerConfig(**known)
    localizer = Localizer(chirp, {k: float(v) for k, v in md["f_mod_hz"].items()}, calibration, lcfg)
    try:
        return localize_recording(reader, localizer), reader
    except RecordingError as exc:
        raise CliError(f"cannot read recording: {exc}", EXIT_RECORDING) from None


@click.command("localize")
@click.argument("recording", type=click.Path(dir_okay=False))
@click.option("-o", "--output", type=click.Path(dir_okay=False), default=None,
              help="Write the poses CSV here (t_s,x_m,y_m,z_m,qw,qx,qy,qz,status,...).")
@click.option("--calibration", "calibration_file", type=click.Path(dir_okay=False), default=None,
              help="Calibration file (default: the one recorded with the flight).")
@click.option("--json", "as_json", is_flag=True,
              help='Print {"pairs", "fixes", "nofix": {reason: count}, "poses": CSV path or null} on stdout.')
def localize(recording, output, calibration_file, as_json):
    """Localize a flight recording offline (same pairing and attitude as live: the same fixes, bit for bit)."""
    from mifly.cli.run import load_calibration_file
    from mifly.field.records import reason_key
    from mifly.offline.poses_csv import write_poses_csv

    calibration = load_calibration_file(calibration_file) if calibration_file else None
    records, _ = localize_file(recording, calibration)
    pairs = sum(1 for r in records if (r["frames"].get("H") and r["frames"].get("V")))
    fixes = sum(1 for r in records if r["status"] == "fix")
    nofix = collections.Counter(r["reason_key"] or reason_key(r["reason"]) for r in records if r["status"] == "nofix")
    if output:
        try:
            write_poses_csv(output, records)
        except OSError as exc:
            raise CliError(f"cannot write {output}: {exc.strerror or exc}", 1) from None
    import os

    out = {"pairs": pairs, "fixes": fixes, "nofix": dict(sorted(nofix.items())),
           "poses": os.path.abspath(output) if output else None}
    if as_json:
        click.echo(json.dumps(out))
    else:
        click.echo(f"{fixes} fixes from {pairs} pairs ({len(records)} poses" + (f" → {output})" if output else ")"))
        for k, v in nofix.most_common():
            click.echo(f"  no fix ×{v}: {k}")
