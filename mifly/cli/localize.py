"""``mifly localize RECORDING``: offline localization of a flight recording (the live run's fixes, bit for bit).

``--method ekf`` runs the IMU–radar filter over the recording instead (its gyro and accelerometer from the recorded
HIGHRES_IMU messages: ``mifly run --imu-hz N`` / ``mifly rehearse --imu-hz N`` record them), ``--smooth`` the
fixed-interval RTS smoother over it (hw_docs/fusion.md §8). Where the filter's consistency monitor finds its
covariance overconfident, the recording's single-shot fixes are written in place of its rows (``method`` single).

Exit codes: 0 ok · 2 bad arguments / calibration file / IMU noise file / unusable output · 9 unreadable recording,
or one damaged in the middle (every intact pair is still localized and written first; the error line says what was lost and where).
A recording that was cut short (not closed) is localized up to the cut with a warning, exit 0, as ``mifly radar
replay`` treats a cut version-1 recording. When the fix count differs from what the recording says the live run made,
a warning says by how many and why (pairs the live run skipped as late, pairs it never localized). 15: ``--method
ekf`` on a recording without the IMU samples it needs (the line names what is missing).
"""
from __future__ import annotations

import collections
import json

import click

from mifly.cli.errors import CliError
from mifly.cli.run import filter_param_option, site_localizer_options

EXIT_RECORDING = 9
EXIT_NO_IMU = 15


def localize_file(path: str, calibration=None, site_overrides: dict | None = None):
    """``(records, reader)``: every fix / NoFix record of the recording at ``path``, localized with the settings it
    was recorded with (``calibration`` overrides the recorded one, ``site_overrides`` the recorded site localizer's
    settings: :func:`open_recording`)."""
    records, reader, _localizer, _site = _localize_opened(path, calibration, site_overrides)
    return records, reader


def _localize_opened(path: str, calibration=None, site_overrides: dict | None = None):
    """:func:`localize_file` and what it opened: ``(records, reader, localizer, site_or_None)``."""
    from mifly.flight_recording import RecordingError
    from mifly.field.replay import localize_recording

    reader, _chirp, _calibration, localizer, site = open_recording(path, calibration, site_overrides)
    try:
        return localize_recording(reader, localizer), reader, localizer, site
    except RecordingError as exc:
        raise CliError(f"cannot read recording: {exc}", EXIT_RECORDING) from None


def open_recording(path: str, calibration=None, site_overrides: dict | None = None):
    """``(reader, chirp_configs, calibration, localizer, site_or_None)`` of the recording at ``path``, with the
    settings it was recorded with (``calibration`` overrides the recorded one); CliError (exit 9) when unusable.

    A site recording's localizer has the site localizer's settings the flight recorded (settings ``site_localizer``;
    a recording made before they were recorded flew with the defaults), each field of ``site_overrides``
    ({SiteSettings field: value}, None values ignored) replacing the recorded one. ``site_overrides`` with a value on
    a recording without a site: CliError exit 2."""
    from mifly.core.calibration_record import Calibration
    from mifly.flight_recording import FlightRecordingReader, RecordingError
    from mifly.core.localizer import Localizer, LocalizerConfig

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
    site = None
    if isinstance(md.get("site"), dict):  # a flight over several anchors: the site it was flown with
        from mifly.core.site import SiteError, site_from_document
        from mifly.core.site_localizer import SiteLocalizer

        try:
            site = site_from_document(md["site"], f"{path}: the site recorded with the flight")
        except SiteError as exc:
            raise CliError(str(exc), EXIT_RECORDING) from None
        localizer = SiteLocalizer.with_settings(chirp, site, calibration, lcfg,
                                                recorded_site_settings(md, path, site_overrides))
    else:
        given = sorted(k for k, v in (site_overrides or {}).items() if v is not None)
        if given:
            from mifly.cli.run import SITE_OPTION_NAMES

            raise CliError(f"{SITE_OPTION_NAMES[given[0]]}: {path} was flown with one anchor, not a site: the site "
                           "localizer's settings do not apply", 2)
        localizer = Localizer(chirp, {k: float(v) for k, v in md["f_mod_hz"].items()}, calibration, lcfg)
    return reader, chirp, calibration, localizer, site


def recorded_site_settings(md: dict, path: str, overrides: dict | None = None):
    """The :class:`~mifly.core.site_settings.SiteSettings` a site recording flew with (its settings
    ``site_localizer``; the defaults when it has none: it was made before they were recorded, with the defaults),
    the fields of ``overrides`` that are not None replacing the recorded ones. CliError exit 9 when the recorded
    ones are malformed."""
    from mifly.core.site_settings import SiteSettings

    try:
        settings = SiteSettings.from_json(md.get("site_localizer"), f"{path}: the site localizer's recorded settings")
    except (TypeError, ValueError) as exc:
        raise CliError(str(exc).splitlines()[0], EXIT_RECORDING) from None
    from mifly.cli.run import site_settings_with

    return site_settings_with(settings, overrides or {})


def site_summary(reader, site, localizer, records: list, overrides: dict) -> dict | None:
    """What ``--json`` says of a site recording's localization (None for one anchor: ``site`` None), from what
    :func:`open_recording` opened (the site and the site localizer, built with the settings used):
    ``fixes_by_anchors`` (fixes per anchor set, as the live summary counts them), ``settings`` and
    ``confirm_within_derived`` (:func:`mifly.cli.run.site_settings_json`), ``settings_from`` ("recording": the
    settings the flight recorded; "defaults": a recording made before they were recorded, which flew with the
    defaults) and ``overridden`` (the options given); ``line``: the same in words."""
    from mifly.cli.run import SITE_OPTION_NAMES, site_settings_json, site_settings_line

    if site is None:
        return None
    md = reader.metadata()
    settings = localizer.settings
    sets = collections.Counter("+".join(r["anchors"]) for r in records if r["status"] == "fix" and r.get("anchors"))
    return {"fixes_by_anchors": dict(sorted(sets.items())), **site_settings_json(settings, site),
            "settings_from": "recording" if md.get("site_localizer") is not None else "defaults",
            "overridden": [SITE_OPTION_NAMES[k] for k in overrides], "line": site_settings_line(settings, site)}


def load_imu_noise(path: str | None):
    """``(FilterConfig, source)``: the filter's settings with the IMU noise of the YAML file at ``path`` (an
    ``imu:`` block, hw_docs/fusion.md §3.1), or ``(FilterConfig(), None)`` when None; CliError exit 2."""
    import yaml

    from calibration.file import NumberLoader
    from mifly.core.ekf import FilterConfig, imu_noise_config

    if path is None:
        return FilterConfig(), None
    try:
        with open(path, encoding="utf-8") as fh:
            doc = yaml.load(fh, Loader=NumberLoader)  # noqa: S506 - a SafeLoader subclass
    except OSError as exc:
        raise CliError(f"--imu-noise {path}: cannot read: {exc.strerror or exc}", 2) from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        raise CliError(f"--imu-noise {path}: not valid YAML" + (f" at line {mark.line + 1}" if mark else ""),
                       2) from None
    try:
        return imu_noise_config(doc, where=f"--imu-noise {path}"), path
    except ValueError as exc:
        raise CliError(str(exc), 2) from None


def imu_noise_setting(config, noise_file: str | None, calibration, calibration_file: str | None,
                      recording: str) -> tuple:
    """``(FilterConfig, {"source", "file", <the four numbers>})``: ``--imu-noise`` when given (``config`` is its
    FilterConfig), else the IMU noise of the calibration in use — ``--calibration FILE``'s, or the one recorded with
    the flight (``mifly calibrate imu``, hw_docs/fusion.md §3.2) — else the defaults (the simulator's IMU)."""
    from dataclasses import replace

    from mifly.core.ekf import IMU_NOISE_FIELDS, FilterConfig

    if noise_file is not None:
        source, where = "imu-noise-file", noise_file
    elif calibration is not None and calibration.imu_noise is not None:
        source = "calibration-file" if calibration_file is not None else "recording"
        where = calibration_file if calibration_file is not None else recording
        try:
            config = replace(FilterConfig(), **calibration.imu_noise)
        except ValueError as exc:
            what = "--calibration " + calibration_file if calibration_file else f"{recording}: the recorded calibration"
            raise CliError(f"{what}: imu_noise: {str(exc).splitlines()[0]}",
                           2 if calibration_file else EXIT_RECORDING) from None
    else:
        source, where, config = "default", None, FilterConfig()
    return config, {"source": source, "file": where, **{k: getattr(config, k) for k in IMU_NOISE_FIELDS}}


def ekf_localize(path: str, calibration, config, smooth: bool, rate_hz: float, *, imu_noise_file: str | None = None,
                 calibration_file: str | None = None, filter_overrides: dict | None = None) -> tuple[list[dict], dict]:
    """``(rows, summary)``: method "ekf" (and, with ``smooth``, the RTS smoother) over the recording at ``path`` —
    poses CSV rows at ``rate_hz`` (:func:`mifly.offline.smoothing.track_rows`) and counts for the summary, whose
    ``imu_noise`` says which IMU noise the filter used (:func:`imu_noise_setting`; ``config`` is the one of
    ``imu_noise_file`` when that is given). ``filter_overrides`` (``--filter-param``): FilterConfig fields set last,
    over all of that and over a live recording's settings; the summary then says them (``filter_overrides``)."""
    from mifly.core.ekf import IMU_NOISE_FIELDS
    from mifly.core.fix import RadarObservation
    from mifly.flight_recording import RecordingError
    from mifly.offline.smoothing import (NoInertialData, consistency_summary, ekf_tracks, inertial_from_recording,
                                         track_rows)

    reader, chirp, calibration, localizer, site = open_recording(path, calibration)
    if not smooth:
        try:
            live_steps = bool(reader.ekf_steps())
        except RecordingError as exc:
            raise CliError(f"cannot read recording: {exc}", EXIT_RECORDING) from None
        if live_steps:  # made live with --method ekf: its steps replayed, the same poses bit for bit
            rows, summary = live_filter_localize(path, reader, chirp, localizer, config, imu_noise_file,
                                                 filter_overrides)
            return rows, _said_overrides(summary, filter_overrides)
    config, imu_noise = imu_noise_setting(config, imu_noise_file, calibration, calibration_file, path)
    config, noise_set = _overridden(config, filter_overrides)
    if noise_set:
        imu_noise.update({"source": "filter-param", "file": None, **{k: getattr(config, k) for k in IMU_NOISE_FIELDS}})
    if site is not None:
        raise CliError(f"{path}: --method ekf: a site recording (several anchors) is not supported, the filter "
                       "knows one anchor; use --method single", 2)
    try:
        try:
            inertial = inertial_from_recording(reader)
        except NoInertialData as exc:
            raise CliError(f"{path}: --method ekf needs the IMU: {exc}; record with the flight controller "
                           "streaming HIGHRES_IMU, or use --method single", EXIT_NO_IMU) from None
        attitude_samples = reader.imu_samples()
        if len(attitude_samples) < 2:
            raise CliError(f"{path}: --method ekf needs the IMU: no attitude samples (/imu/attitude), the heading "
                           "reference", EXIT_NO_IMU)
        attitude = reader.imu_log()
        observations = []
        for name in ("H", "V"):
            frames = list(reader.frames(name))
            if frames:
                observations += localizer.observe_batch(name, frames)
    except RecordingError as exc:
        raise CliError(f"cannot read recording: {exc}", EXIT_RECORDING) from None
    except ValueError as exc:
        raise CliError(f"{path}: the localizer refused a frame: {str(exc).splitlines()[0]}", EXIT_RECORDING) from None
    track, smoothed = ekf_tracks(observations, inertial, attitude, calibration, config, chirp, smooth)
    offset = 0.0 if calibration is None else calibration.imu_time_offset_s
    out = smoothed if smoothed is not None else track
    # where the consistency monitor finds the covariance overconfident, the recording's single-shot fixes instead
    # (localized only then)
    rows = track_rows(out, offset, rate_hz, "ekf-smoothed" if smooth else "ekf",
                      fallback=lambda: localize_file(path, calibration)[0])
    radar = [u for u in track.updates if u.source != "attitude"]
    n_obs = sum(1 for o in observations if isinstance(o, RadarObservation))
    summary = {"imu_samples": len(inertial), "observations": n_obs,
               "accepted": sum(1 for u in radar if u.accepted),
               "initializations": sum(1 for u in track.updates if u.initialized),
               "rows": len(rows), "valid": sum(1 for r in rows if r["status"] == "fix"), "imu_noise": imu_noise}
    summary["consistency"] = {**consistency_summary(track),
                              "fallback_rows": sum(1 for r in rows if r.get("method") == "single")}
    return rows, _said_overrides(summary, filter_overrides)


def _overridden(config, overrides: dict | None):
    """:func:`mifly.core.ekf.with_overrides` (``--filter-param``, already checked by the option), CliError exit 2
    for a value it refuses."""
    from mifly.core.ekf import with_overrides

    try:
        return with_overrides(config, overrides)
    except (TypeError, ValueError) as exc:
        raise CliError(f"--filter-param: {str(exc).splitlines()[0]}", 2) from None


def _said_overrides(summary: dict, overrides: dict | None) -> dict:
    if overrides:
        summary["filter_overrides"] = {k: list(v) if isinstance(v, tuple) else v for k, v in overrides.items()}
    return summary


def live_filter_localize(path: str, reader, chirp: dict, localizer, config, imu_noise_file: str | None,
                         filter_overrides: dict | None = None):
    """``(rows, summary)`` of a recording made live with ``--method ekf``: the live filter's recorded steps replayed
    (:func:`mifly.offline.smoothing.replay_live_filter`) with its recorded settings — a pose per radar frame, the live
    poses bit for bit unless ``--imu-noise`` (``config``) or ``--calibration`` changes the filter. The summary has
    the keys of :func:`ekf_localize`'s plus ``live_filter``: ``{"replayed": true, "steps", "poses", "recorded",
    "identical", "differing", "health"}``."""
    from dataclasses import replace

    from mifly.core.ekf import IMU_NOISE_FIELDS
    from mifly.core.ekf.live import LiveFilterSettings
    from mifly.flight_recording import RecordingError
    from mifly.field.live_filter import fallback_fixer
    from mifly.field.pipeline import PipelineConfig
    from mifly.field.velocity import VelocityConfig, VelocityTrack
    from mifly.offline.smoothing import compare_live_outputs, live_output_rows, replay_live_filter

    try:
        settings = LiveFilterSettings.from_json(reader.metadata().get("ekf") or {})
    except ValueError as exc:
        raise CliError(f"{path}: the recorded live filter settings: {exc}", EXIT_RECORDING) from None
    source, where = "recording", path
    if imu_noise_file is not None:
        settings = replace(settings, filter=replace(settings.filter, **{k: getattr(config, k)
                                                                         for k in IMU_NOISE_FIELDS}))
        source, where = "imu-noise-file", imu_noise_file
    if filter_overrides:  # a what-if replay: no longer the live poses bit for bit (the comparison says so)
        fcfg, noise_set = _overridden(settings.filter, filter_overrides)
        settings = replace(settings, filter=fcfg)
        if noise_set:
            source, where = "filter-param", None
    try:
        outputs, live, rule = replay_live_filter(reader, localizer, chirp, settings,
                                                 fix=fallback_fixer(reader, localizer))
        recorded = reader.ekf_poses()
        recorded_fixes = [r for r in reader.fixes() if r.get("fallback")]
        steps = len(reader.ekf_steps())
    except RecordingError as exc:
        raise CliError(f"cannot read recording: {exc}", EXIT_RECORDING) from None
    except ValueError as exc:
        raise CliError(f"{path}: the live filter's steps: {str(exc).splitlines()[0]}", EXIT_RECORDING) from None
    # the velocity sent with the fallback's fixes: a line over the fixes of each fallback, as live
    pc = PipelineConfig()
    track = VelocityTrack(VelocityConfig(window_s=pc.velocity_window_s, accel_m_s2=pc.velocity_accel_m_s2))
    velocities = {}
    for k, o in enumerate(outputs):
        if o.source == "single" and o.choice.out:
            velocities[k] = track.update(o.pose.t_s, o.pose.position_m, o.pose.covariance_m2,
                                         restart=o.choice.switch is not None)
    rows = live_output_rows(outputs, velocities)
    health = live.health()
    poses = [o.pose for o in outputs if o.source == "filter"]
    valid = [p for p in poses if p.valid]
    states = ("consistent", "overconfident", "underconfident", "unknown")
    counts = {k: sum(1 for p in valid if p.consistency == k) for k in states}
    worst = max((p for p in valid if p.consistency == "overconfident"), key=lambda p: p.nis_window, default=None)
    fb = rule.summary()
    summary = {"imu_samples": health["imu_samples"], "observations": health["observations"],
               "accepted": health["accepted"], "initializations": health["initializations"], "rows": len(rows),
               "valid": len(valid),
               "imu_noise": {"source": source, "file": where,
                             **{k: getattr(settings.filter, k) for k in IMU_NOISE_FIELDS}},
               "consistency": {"rows": counts, "untrusted": counts["overconfident"],
                               "worst": "" if worst is None else f"overconfident: mean NIS {worst.nis_window:.2f} per "
                                                                 "degree of freedom",
                               "fallback_rows": sum(1 for r in rows if r.get("output") == "single")},
               "live_filter": {"replayed": True, "steps": steps,
                               **compare_live_outputs(outputs, recorded, recorded_fixes, velocities),
                               "health": {**health, "fallback": fb}}}
    return rows, summary


def compare_with_live(records: list[dict], live_records: list[dict]) -> dict | None:
    """How the offline ``records`` differ from the live run's recorded fix/NoFix records, or None if the live run
    recorded none. ``{"fixes", "nofix", "pairs", "skipped_fixed", "unrecorded_fixed", "lost_fixes", "differs"}``:
    the live counts; pairs the live run skipped as late (or lost from a full backlog) or refused as stale (their frames
    delivered late) that fix here; pairs with no live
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
        elif lr.get("status") != "fix" and str(lr.get("reason") or "").startswith(("skipped", "stale")):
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
                   '"live" when the live run made a different number of fixes, "recording" when the file is '
                   'damaged or cut and, on a site recording, "site": {"fixes_by_anchors", "settings", '
                   '"confirm_within_derived", "settings_from": recording | defaults, "overridden"}. --method ekf: '
                   '{"method", "smoothed", "imu_samples", "observations", "accepted", '
                   '"initializations", "rows", "valid", "imu_noise": {"source": imu-noise-file | calibration-file | '
                   'recording | default, "file", gyro_noise_density, accel_noise_density, gyro_bias_walk, '
                   'accel_bias_walk}, "consistency": {"rows": {consistent | overconfident | underconfident | unknown: '
                   'valid filter outputs, one per IMU sample}, "untrusted": outputs found overconfident, "worst": the '
                   'worst verdict in words, "fallback_rows": single-shot fixes written in their place}, "poses"}; '
                   'the CSV adds the monitor\'s "consistency" and "nis_window" columns.')
@click.option("--method", type=click.Choice(["single", "ekf"]), default=None,
              help="single: the single-shot fixes of every H/V pair, as live (default); ekf: the IMU-radar filter "
                   "over every frame and the recorded HIGHRES_IMU (hw_docs/fusion.md).")
@click.option("--smooth", is_flag=True,
              help="With --method ekf (implied): the fixed-interval RTS smoother over the filter, every pose from "
                   "the whole flight, with its covariance.")
@click.option("--imu-noise", "imu_noise_file", type=click.Path(dir_okay=False), default=None,
              help="YAML with the IMU's noise (imu: gyro_noise_density, accel_noise_density, gyro_bias_walk, "
                   "accel_bias_walk; hw_docs/fusion.md §3.1) for --method ekf; it wins over the calibration's "
                   "imu_noise (`mifly calibrate imu`), and without either the simulator's IMU is assumed.")
@click.option("--rate", "rate_hz", type=click.FloatRange(0.1, 1000.0), default=50.0, show_default=True,
              help="--method ekf: poses written per second (Hz; at most the IMU rate). On a recording made live "
                   "with --method ekf (without --smooth) the live filter's recorded steps are replayed instead: a "
                   "pose per radar frame, the live poses bit for bit, and the JSON adds \"live_filter\".")
@filter_param_option
@site_localizer_options(recorded=True)
def localize(recording, output, overwrite, calibration_file, as_json, method, smooth, imu_noise_file, rate_hz,
             filter_params, **site_options):
    """Localize a flight recording offline (same pairing and attitude as live: the same fixes, bit for bit).

    A recording damaged in the middle is localized from every intact chunk, then reported on stderr (what was
    lost, where) with exit 9; one cut short is localized up to the cut, with a warning. --method ekf / --smooth:
    the IMU-radar filter (and smoother) instead, poses at --rate with velocity and covariance.
    """
    import os

    from mifly.cli.outputs import check_output, output_path, refuse_inputs
    from mifly.cli.run import SITE_OPTION_NAMES, load_calibration_file, site_settings_given
    from mifly.field.records import reason_key
    from mifly.flight_recording import RecordingError
    from mifly.flight_recording.inspect import inspect_recording
    from mifly.offline.poses_csv import write_poses_csv

    target = check_output(output, "-o", overwrite=overwrite) if output else None   # before the work
    if target is not None:
        refuse_inputs(target, [recording, calibration_file, imu_noise_file],
                      "the recording, calibration or IMU noise file this command reads")
    if smooth and method == "single":
        raise click.UsageError("--smooth smooths the filter: use it with --method ekf (or alone)")
    if imu_noise_file is not None and method == "single":
        raise click.UsageError("--imu-noise sets the filter's IMU: use it with --method ekf")
    if filter_params and method == "single":
        raise click.UsageError("--filter-param sets the IMU-radar filter: use it with --method ekf")
    method = method or ("ekf" if smooth or imu_noise_file or filter_params else "single")
    overrides = site_settings_given(site_options)
    calibration = load_calibration_file(calibration_file) if calibration_file else None
    if method == "ekf":
        if overrides:  # the filter knows one anchor: a site's settings have nothing to set
            raise click.UsageError(f"{SITE_OPTION_NAMES[next(iter(overrides))]} sets the site localizer: use it "
                                   "with --method single")
        config, _ = load_imu_noise(imu_noise_file)
        rows, summary = ekf_localize(recording, calibration, config, smooth, rate_hz, imu_noise_file=imu_noise_file,
                                     calibration_file=calibration_file, filter_overrides=filter_params)
        if target is not None:
            with output_path(target) as path:
                write_poses_csv(path, rows)
        out = {"method": "ekf", "smoothed": smooth, **summary,
               "poses": os.path.abspath(output) if output else None}
        noise = summary["imu_noise"]
        if as_json:
            click.echo(json.dumps(out))
        else:
            said = {"imu-noise-file": f"--imu-noise {noise['file']}", "calibration-file":
                    f"the calibration {noise['file']}", "recording": "the calibration recorded with the flight",
                    "default": "the simulator's defaults", "filter-param": "--filter-param"}[noise["source"]]
            click.echo(f"{'smoothed ' if smooth else ''}ekf: {summary['valid']} valid poses of {summary['rows']} at "
                       f"{rate_hz:g} Hz from {summary['imu_samples']} IMU samples and {summary['observations']} "
                       f"radar observations ({summary['accepted']} accepted); IMU noise from {said}"
                       + (f" → {output}" if output else ""))
            c = summary["consistency"]
            if c["untrusted"]:
                click.echo(f"  consistency: {c['untrusted']} filter outputs overconfident ({c['worst']}); "
                           f"{c['fallback_rows']} single-shot fixes written in their place")
        if noise["source"] == "default":
            click.echo("mifly: warning: no IMU noise in the calibration and no --imu-noise: the filter assumes the "
                       "simulator's IMU; run `mifly calibrate imu` on a still recording (hw_docs/fusion.md §3.2)",
                       err=True)
        return
    records, reader, localizer, site = _localize_opened(recording, calibration, overrides)
    site_out = site_summary(reader, site, localizer, records, overrides)
    try:
        report = inspect_recording(recording)
        # (the single-shot fixes a --method ekf run sent in its fallback are not the single-shot method's run)
        live = compare_with_live(records, [r for r in reader.fixes() if not r.get("fallback")])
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
    if site_out is not None:
        out["site"] = {k: v for k, v in site_out.items() if k != "line"}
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
        if site_out is not None:
            click.echo(f"  {site_out['line']} ({site_out['settings_from']}"
                       + (f"; {', '.join(site_out['overridden'])} given" if site_out["overridden"] else "") + ")")
    if report.corrupt:  # a failure is one line: the live comparison and the cut are in the JSON then
        raise CliError(f"{recording}: {report.damage_text()}", EXIT_RECORDING)
    if not report.complete:
        click.echo(f"mifly: warning: {recording}: {report.cut_text()}", err=True)
    if "live" in out:
        click.echo(f"mifly: warning: {_live_warning(fixes, live, calibration_file is not None)}", err=True)
