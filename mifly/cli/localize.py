"""``mifly localize RECORDING``: offline localization of a flight recording (the live run's fixes, bit for bit).

Exit codes: 0 ok · 2 bad arguments / calibration file / unusable output · 9 unreadable recording, or one damaged in
the middle (every intact pair is still localized and written first; the error line says what was lost and where).
A recording that was cut short (not closed) is localized up to the cut with a warning, exit 0, as ``mifly radar
replay`` treats a cut version-1 recording. When the fix count differs from what the recording says the live run made,
a warning says by how many and why (pairs the live run skipped as late, pairs it never localized).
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
        listed = (reader.info or {}).get("radars") or []
        lost = "" if set(listed) == set(chirp) else (f" (the recording lists {sorted(listed)}: a configuration is "
                                                     "damaged; `mifly recording info` shows where)")
        raise CliError(f"{path}: a flight recording needs an H and a V radar, found {sorted(chirp)}{lost}",
                       EXIT_RECORDING)
    if md.get("f_mod_hz") is None and not isinstance(md.get("site"), dict):
        if reader.version == 1:
            raise CliError(f"{path}: no anchor modulation frequencies recorded (a version-1 radar recording, not a "
                           "flight recording)", EXIT_RECORDING)
        raise CliError(f"{path}: the flight's settings (the anchor modulation frequencies) cannot be read: damaged "
                       "or missing near the start of the file (`mifly recording info` shows where)", EXIT_RECORDING)
    if calibration is None and md.get("calibration") is not None:
        try:
            calibration = Calibration.from_dict(md["calibration"])
        except (KeyError, TypeError, ValueError) as exc:
            what = f"no {exc.args[0]!r}" if isinstance(exc, KeyError) else str(exc).splitlines()[0]
            raise CliError(f"{path}: the calibration recorded with the flight is malformed ({what}): give "
                           "--calibration FILE", EXIT_RECORDING) from None
    lcfg = LocalizerConfig()
    if isinstance(md.get("localizer"), dict):
        known = {k: v for k, v in md["localizer"].items() if k in LocalizerConfig.__dataclass_fields__}
        lcfg = LocalizerConfig(**known)
    if isinstance(md.get("site"), dict):  # a flight over several anchors: the site it was flown with
        from mifly.core.site import SiteError, site_from_document
        from mifly.core.site_localizer import SiteLocalizer

        try:
            site = site_from_document(md["site"], f"{path}: the site recorded with the flight")
        except SiteError as exc:
            raise CliError(str(exc), EXIT_RECORDING) from None
        localizer = SiteLocalizer(chirp, site, calibration, lcfg)
    else:
        localizer = Localizer(chirp, {k: float(v) for k, v in md["f_mod_hz"].items()}, calibration, lcfg)
    try:
        return localize_recording(reader, localizer), reader
    except RecordingError as exc:
        raise CliError(f"cannot read recording: {exc}", EXIT_RECORDING) from None


def compare_with_live(records: list[dict], live_records: list[dict]) -> dict | None:
    """How the offline ``records`` differ from the live run's recorded fix/NoFix records, or None if the live run
    recorded none. ``{"fixes", "nofix", "pairs", "skipped_fixed", "unrecorded_fixed", "lost_fixes", "differs"}``:
    the live counts; pairs the live run skipped as late (or lost from a full backlog) that fix here; pairs with no live
    record that fix here; pairs that fixed live but not here."""
    if not live_records:
        return None

    def key(r):  # the frames' recorded stamps: unlike their indexes, they do not shift after a lost frame
        fr = r.get("frames") or {}
        h, v = fr.get("H"), fr.get("V")
        return (h["frame_number"], h["timestamp_s"], v["frame_number"], v["timestamp_s"]) if h and v else None

    live = {key(r): r for r in live_records if key(r) is not None}
    skipped = unrecorded = 0
    offline_fixed = set()
    for r in records:
        k = key(r)
        if k is None or r["status"] != "fix":
            continue
        offline_fixed.add(k)
        lr = live.get(k)
        if lr is None:
            unrecorded += 1
        elif lr.get("status") != "fix" and str(lr.get("reason") or "").startswith("skipped"):
            skipped += 1
    live_fixes = sum(1 for r in live_records if r.get("status") == "fix")
    lost = sum(1 for k, r in live.items() if r.get("status") == "fix" and k not in offline_fixed)
    return {"fixes": live_fixes, "nofix": len(live_records) - live_fixes, "pairs": len(live),
            "skipped_fixed": skipped, "unrecorded_fixed": unrecorded, "lost_fixes": lost,
            "differs": live_fixes != len(offline_fixed)}


def _live_warning(fixes: int, live: dict, calibration_given: bool) -> str:
    parts = []
    if live["skipped_fixed"]:
        parts.append(f"{live['skipped_fixed']} pair(s) the live run skipped as late fix here")
    if live["unrecorded_fixed"]:
        parts.append(f"{live['unrecorded_fixed']} pair(s) with no live record fix here")
    if live["lost_fixes"]:
        parts.append(f"{live['lost_fixes']} pair(s) that fixed live do not fix here")
    why = "; ".join(parts) if parts else "the same pairs, other outcomes"
    cal = " (--calibration replaces the calibration the live run used)" if calibration_given else ""
    return (f"{fixes} fixes here but the live run made {live['fixes']} (of {live['pairs']} pairs it recorded): "
            f"{why}{cal}")


@click.command("localize")
@click.argument("recording", type=click.Path(dir_okay=False))
@click.option("-o", "--output", type=click.Path(dir_okay=False), default=None,
              help="Write the poses CSV here (t_s,x_m,y_m,z_m,qw,qx,qy,qz,status,...).")
@click.option("--overwrite", is_flag=True, help="Replace the -o file if it exists.")
@click.option("--calibration", "calibration_file", type=click.Path(dir_okay=False), default=None,
              help="Calibration file (default: the one recorded with the flight).")
@click.option("--json", "as_json", is_flag=True,
              help='Print {"pairs", "fixes", "nofix": {reason: count}, "poses": CSV path or null} on stdout, plus '
                   '"live" when the live run made a different number of fixes and "recording" when the file is '
                   "damaged or cut.")
def localize(recording, output, overwrite, calibration_file, as_json):
    """Localize a flight recording offline (same pairing and attitude as live: the same fixes, bit for bit).

    A recording damaged in the middle is localized from every intact chunk, then reported on stderr (what was
    lost, where) with exit 9; one cut short is localized up to the cut, with a warning.
    """
    import os

    from mifly.cli.outputs import check_output, output_path, refuse_inputs
    from mifly.cli.run import load_calibration_file
    from mifly.field.records import reason_key
    from mifly.flight_recording import RecordingError
    from mifly.flight_recording.inspect import inspect_recording
    from mifly.offline.poses_csv import write_poses_csv

    target = check_output(output, "-o", overwrite=overwrite) if output else None   # before the work
    if target is not None:
        refuse_inputs(target, [recording, calibration_file], "the recording or calibration this command reads")
    calibration = load_calibration_file(calibration_file) if calibration_file else None
    records, reader = localize_file(recording, calibration)
    try:
        report = inspect_recording(recording)
        live = compare_with_live(records, reader.fixes())
    except RecordingError as exc:
        raise CliError(f"cannot read recording: {exc}", EXIT_RECORDING) from None
    pairs = sum(1 for r in records if (r["frames"].get("H") and r["frames"].get("V")))
    fixes = sum(1 for r in records if r["status"] == "fix")
    nofix = collections.Counter(r["reason_key"] or reason_key(r["reason"]) for r in records if r["status"] == "nofix")
    if target is not None:
        with output_path(target) as path:
            write_poses_csv(path, records)
    out = {"pairs": pairs, "fixes": fixes, "nofix": dict(sorted(nofix.items())),
           "poses": os.path.abspath(output) if output else None}
    if live is not None and live["differs"]:
        out["live"] = live
    if report.corrupt or not report.complete:
        out["recording"] = {"complete": report.complete, "cut_at": report.cut_at,
                            "damaged": report.to_json()["damaged"], "lost": report.lost}
    if as_json:
        click.echo(json.dumps(out))
    else:
        click.echo(f"{fixes} fixes from {pairs} pairs ({len(records)} poses" + (f" → {output})" if output else ")"))
        for k, v in nofix.most_common():
            click.echo(f"  no fix ×{v}: {k}")
    if report.corrupt:  # a failure is one line: the live comparison and the cut are in the JSON then
        raise CliError(f"{recording}: {report.damage_text()}", EXIT_RECORDING)
    if not report.complete:
        click.echo(f"mifly: warning: {recording}: {report.cut_text()}", err=True)
    if "live" in out:
        click.echo(f"mifly: warning: {_live_warning(fixes, live, calibration_file is not None)}", err=True)
