"""``mifly site``: the site file (several anchors in one site frame, hw_docs/site.md) — ``show``, ``check`` and
``solve`` (the survey by flying).

:func:`load_site` reads and validates a site file (YAML, ``version: 1``) for every command that takes one; every
problem is a :class:`mifly.core.site.SiteError` (exit 2) naming the file, the anchor and the field.

``solve`` exit codes: 0 done; 2 bad input (an option, a recording flown without a site, recordings of different
sites, an output refused); 4 the survey is refused (no pair saw two anchors, or only one anchor was ever seen);
9 a recording cannot be read.
"""
from __future__ import annotations

import json

import click
import numpy as np

from mifly.cli.errors import CliError
from mifly.cli.params import FiniteFloat
from mifly.cli.site_file import load_site  # re-exported: `mifly run --site` and the tests use it

__all__ = ["site", "load_site", "survey_pairs"]

EXIT_BAD_INPUT = 2
EXIT_REFUSED = 4
EXIT_RECORDING = 9


def _chirp_options(f):
    for opt in reversed([
        click.option("--max-range-m", type=click.FloatRange(0.5, 100.0), default=5.0, show_default=True,
                     help="Farthest drone–anchor range the frequencies must stay clean for (the planner's model)."),
        click.option("--samples", type=click.Choice(["32", "64", "128", "256"]), default=None,
                     help="Samples per chirp of the radars [64, the power-on value]."),
        click.option("--bandwidth-hz", type=click.FloatRange(1e6, 1e9), default=None,
                     help="Swept bandwidth, Hz [200e6]."),
        click.option("--ramp-time-s", type=click.FloatRange(1e-5, 1e-2), default=None, help="Ramp time, s [300e-6]."),
    ]):
        f = opt(f)
    return f


@click.group()
def site():
    """Site files: several frequency-coded anchors placed in one site frame."""


def _anchor_json(a, nearest):
    return {"id": a.id, "f_h_hz": a.f_h_hz, "f_v_hz": a.f_v_hz, "position_m": [float(v) for v in a.position_m],
            "yaw_deg": a.yaw_deg, "sigma": {"position_m": [float(v) for v in a.sigma_position_m],
                                            "yaw_deg": a.sigma_yaw_deg},
            "source": a.source, "nearest": nearest}


def _nearest(s):
    """Per anchor ``{"id", "distance_m"}`` of its nearest neighbour (None for a single anchor)."""
    if len(s.anchors) < 2:
        return [None]
    d = s.separations_m()
    out = []
    for i in range(len(s.anchors)):
        d[i, i] = float("inf")
        j = int(d[i].argmin())
        out.append({"id": s.anchors[j].id, "distance_m": round(float(d[i, j]), 4)})
    return out


@site.command("show")
@click.argument("file", type=click.Path(dir_okay=False))
@click.option("--json", "as_json", is_flag=True, help="Print the site as one JSON object.")
def show_cmd(file, as_json):
    """Print a site file: the anchors, their frequencies, poses with σ and nearest neighbours (validated, without
    the frequency-collision check: `mifly site check` does that)."""
    s = load_site(file, check_frequencies=False)
    near = _nearest(s) if len(s.anchors) > 1 else [None]
    if as_json:
        click.echo(json.dumps({"site_frame": s.site_frame, "heading_deg": s.heading_deg,
                               "anchors": [_anchor_json(a, n) for a, n in zip(s.anchors, near)]}))
        return
    click.echo(f"site frame: {s.site_frame or '(not described)'}; heading of +y: "
               + ("not given" if s.heading_deg is None else f"{s.heading_deg:.2f}°"))
    for a, n in zip(s.anchors, near):
        p, sp = a.position_m, a.sigma_position_m * 100
        click.echo(f"{a.id}: H {a.f_h_hz:.0f} Hz, V {a.f_v_hz:.0f} Hz; at ({p[0]:+.3f}, {p[1]:+.3f}, {p[2]:+.3f}) m "
                   f"± ({sp[0]:.1f}, {sp[1]:.1f}, {sp[2]:.1f}) cm, yaw {a.yaw_deg:+.2f}° ± {a.sigma_yaw_deg:.2f}° "
                   f"({a.source})" + (f"; nearest {n['id']} at {n['distance_m']:.2f} m" if n else ""))


@site.command("check")
@click.argument("file", type=click.Path(dir_okay=False))
@_chirp_options
@click.option("--json", "as_json", is_flag=True, help="Print the result as one JSON object.")
def check_cmd(file, max_range_m, samples, bandwidth_hz, ramp_time_s, as_json):
    """Check a site file: fields, ids, poses, and every anchor's frequencies against every other's and the radars'
    chirp (the frequency planner's model, as `mifly anchor plan` uses it). Exit 0 when usable; exit 2 with one line
    naming the anchor and field."""
    radar = None
    if samples is not None or bandwidth_hz is not None or ramp_time_s is not None:
        from mifly.cli.anchor_plan import radar_from_options

        radar = radar_from_options(samples=None if samples is None else int(samples), bandwidth_hz=bandwidth_hz,
                                   ramp_time_s=ramp_time_s)
    s = load_site(file, max_range_m=max_range_m, radar=radar)
    if as_json:
        click.echo(json.dumps({"ok": True, "anchors": len(s.anchors), "max_range_m": max_range_m,
                               "samples_per_chirp": None if radar is None else radar.samples_per_chirp,
                               "ids": [a.id for a in s.anchors]}))
        return
    chirp = "the power-on chirp" if radar is None else f"{radar.samples_per_chirp} samples per chirp"
    click.echo(f"{file}: {len(s.anchors)} anchor(s) ({', '.join(a.id for a in s.anchors)}): ids unique, poses "
               f"valid, frequencies distinct and clear of each other's sidebands and harmonics up to "
               f"{max_range_m:g} m with {chirp}")


class _Capture:
    """A :class:`~mifly.core.site_localizer.SiteLocalizer` that keeps every pair's single-anchor fixes (what the
    survey solves from) as :func:`mifly.field.replay.localize_recording` localizes a recording through it."""

    def __init__(self, localizer):
        self.localizer = localizer
        self.pairs: list = []

    @property
    def config(self):
        return self.localizer.config

    @property
    def calibration(self):
        return self.localizer.calibration

    def fix(self, frame_h, frame_v, imu):
        from mifly.core.fix import PoseFix

        out = self.localizer.fix(frame_h, frame_v, imu)
        self.pairs.append({k: (np.asarray(f.position_m, dtype=float), np.asarray(f.covariance_m2, dtype=float),
                               np.asarray(f.R_df_a, dtype=float))
                           for k, f in self.localizer.last_singles.items() if isinstance(f, PoseFix)})
        return out


def _open_site_recording(path: str):
    """``(reader, site, chirp configs, calibration, localizer config)`` of a recording flown with ``--site``
    (CliError: exit 9 unreadable, exit 2 not flown with a site)."""
    from mifly.core.calibration_record import Calibration
    from mifly.core.localizer_config import LocalizerConfig
    from mifly.core.site import SiteError, site_from_document
    from mifly.flight_recording import FlightRecordingReader, RecordingError

    try:
        reader = FlightRecordingReader(path)
        md = reader.metadata()
        chirp = reader.chirp_configs()
    except RecordingError as exc:
        raise CliError(f"{path}: cannot read recording: {exc}", EXIT_RECORDING) from None
    if not isinstance(md.get("site"), dict):
        raise CliError(f"{path}: not flown with a site (no site recorded: record the survey flights with `mifly run "
                       "--site site.yaml --record …`)", EXIT_BAD_INPUT)
    if set(chirp) != {"H", "V"}:
        raise CliError(f"{path}: a flight recording needs an H and a V radar, found {sorted(chirp)}", EXIT_RECORDING)
    try:
        site = site_from_document(md["site"], f"{path}: the site recorded with the flight")
    except SiteError as exc:
        raise CliError(str(exc), EXIT_RECORDING) from None
    calibration = None
    if md.get("calibration") is not None:
        try:
            calibration = Calibration.from_dict(md["calibration"])
        except (KeyError, TypeError, ValueError):
            raise CliError(f"{path}: the calibration recorded with the flight is malformed", EXIT_RECORDING) from None
    lcfg = LocalizerConfig()
    if isinstance(md.get("localizer"), dict):
        lcfg = LocalizerConfig(**{k: v for k, v in md["localizer"].items() if k in LocalizerConfig.__dataclass_fields__})
    return reader, site, chirp, calibration, lcfg


def survey_pairs(path: str, opened=None):
    """``(site, pairs)`` of one flight recording made with ``--site``: the site it was flown with and, per frame
    pair, ``{anchor id: (fix (3,), covariance (3, 3), attitude R_df^s (3, 3))}`` of every anchor detected (m, m²;
    the position relative to the anchor in site axes, and the attitude it was turned by), localized as ``mifly localize`` does (the recorded calibration and settings).
    Raises CliError: exit 9 when the recording cannot be read, exit 2 when it was not flown with a site.
    ``opened``: what :func:`_open_site_recording` returned for it, if already read."""
    from mifly.core.site_localizer import SiteLocalizer
    from mifly.field.replay import localize_recording
    from mifly.flight_recording import RecordingError

    from mifly.core.site_settings import SiteSettings

    reader, site, chirp, calibration, lcfg = _open_site_recording(path) if opened is None else opened
    try:  # the site localizer's settings the flight recorded (its single-anchor fixes do not depend on them)
        settings = SiteSettings.from_json(reader.metadata().get("site_localizer"),
                                          f"{path}: the site localizer's recorded settings")
    except (TypeError, ValueError) as exc:
        raise CliError(str(exc).splitlines()[0], EXIT_RECORDING) from None
    cap = _Capture(SiteLocalizer.with_settings(chirp, site, calibration, lcfg, settings))
    try:
        localize_recording(reader, cap)
    except RecordingError as exc:
        raise CliError(f"{path}: cannot read recording: {exc}", EXIT_RECORDING) from None
    return site, cap.pairs


def _same_anchors(a, b) -> bool:
    return [(x.id, x.f_h_hz, x.f_v_hz) for x in a.anchors] == [(x.id, x.f_h_hz, x.f_v_hz) for x in b.anchors]


def solved_site(prior, result, reference_id: str, recordings, attitude_sigma_deg):
    """The site file's :class:`~mifly.core.site.Site` after a survey: every solved anchor at its solved position
    with σ the square roots of its covariance's diagonal and ``source: solved``; the reference anchor and any
    unobservable one as they were in ``prior``; yaw (not observable) kept; the solve in ``provenance``."""
    from mifly.core.site import Site, SiteAnchor

    anchors = []
    for a in prior.anchors:
        if a.id == reference_id or a.id not in result.positions_m:
            anchors.append(a)
            continue
        s = np.sqrt(np.clip(np.diag(result.covariance_m2[a.id]), 0.0, None))
        anchors.append(SiteAnchor(id=a.id, f_h_hz=a.f_h_hz, f_v_hz=a.f_v_hz,
                                  position_m=np.round(np.asarray(result.positions_m[a.id], dtype=float), 5),
                                  yaw_deg=a.yaw_deg, sigma_position_m=np.round(s, 5), sigma_yaw_deg=a.sigma_yaw_deg,
                                  source="solved"))
    prov = dict(prior.provenance or {})
    prov["survey"] = {"method": "mifly site solve", "recordings": [str(r) for r in recordings],
                      "reference": reference_id, "pairs_used": result.pairs_used,
                      "pairs_rejected": result.pairs_rejected,
                      "chi2_per_dof": round(result.residual_chi2 / result.dof, 3) if result.dof else None,
                      "attitude_sigma_deg": [float(v) for v in attitude_sigma_deg],
                      "correlation_time": round(float(result.correlation_time), 3),
                      "aligned_to": result.aligned_to,
                      "unobservable": sorted(result.unobservable)}
    if result.attitude_estimated:
        off, sd = _offset_deg(result)
        prov["survey"]["attitude_offset_deg"] = {"roll": round(off[0], 4), "pitch": round(off[1], 4),
                                                 "heading": round(off[2], 4)}
        prov["survey"]["attitude_offset_sigma_deg"] = {"roll": round(sd[0], 4), "pitch": round(sd[1], 4),
                                                       "heading": round(sd[2], 4)}
    return Site(anchors=tuple(anchors), site_frame=prior.site_frame, heading_deg=prior.heading_deg, provenance=prov)


def _offset_deg(result):
    """The attitude's constant error the solve found (roll, pitch about the body axes; heading about the vertical)
    and its σ, degrees."""
    off = [float(np.degrees(v)) for v in result.attitude_offset_rad]
    sd = [float(np.degrees(np.sqrt(max(result.attitude_offset_covariance_rad2[i, i], 0.0)))) for i in range(3)]
    return off, sd


def _solve_json(prior, result, reference_id, site_out, out_path, n_pairs):
    anchors = []
    for a in site_out.anchors:
        entry = {"id": a.id, "position_m": [float(v) for v in a.position_m]}
        if a.id == reference_id:
            entry.update(role="reference")
        elif a.id in result.unobservable:
            entry.update(role="unobservable", why=result.unobservable[a.id])
        else:
            c = result.covariance_m2[a.id]
            o = result.observability[a.id]
            entry.update(role="solved", sigma_m=[float(np.sqrt(max(c[i, i], 0.0))) for i in range(3)],
                         moved_m=[float(v) for v in a.position_m - prior.anchor(a.id).position_m],
                         covariance_m2=[[float(x) for x in r] for r in c],
                         separation_m=float(np.linalg.norm(result.positions_m[a.id]
                                                           - result.positions_m[reference_id])),
                         sigma_random_m=[float(np.sqrt(max(result.covariance_random_m2[a.id][i, i], 0.0)))
                                         for i in range(3)],
                         sigma_attitude_m=[float(np.sqrt(max(result.covariance_attitude_m2[a.id][i, i], 0.0)))
                                           for i in range(3)],
                         observability={"weakest_sigma_m": o["sigma_m"][0], "weakest_axis": o["axes"][0],
                                        "strongest_sigma_m": o["sigma_m"][-1],
                                        "ratio": (o["sigma_m"][0] / o["sigma_m"][-1]) if o["sigma_m"][-1] > 0
                                        else None,
                                        "principal_sigma_m": o["sigma_m"], "principal_axes": o["axes"]})
        entry["seen_with"] = {k: v for k, v in result.seen_with[a.id].items() if v}
        anchors.append(entry)
    covis = sorted({tuple(sorted((k, j))): v for k, d in result.seen_with.items() for j, v in d.items() if v}.items())
    return {"reference": reference_id, "pairs": n_pairs, "pairs_used": result.pairs_used,
            "pairs_rejected": result.pairs_rejected, "covisible_pairs": {f"{a}+{b}": v for (a, b), v in covis},
            "chi2": result.residual_chi2, "dof": result.dof, "scale": result.scale,
            "condition": result.condition, "unobservable": result.unobservable, "anchors": anchors,
            "correlation_time": result.correlation_time, "aligned_to": result.aligned_to,
            "attitude_offset": None if not result.attitude_estimated else
            dict(zip(("deg", "sigma_deg"), _offset_deg(result))), "file": out_path}


@site.command("solve")
@click.argument("recordings", nargs=-1, required=True, type=click.Path(dir_okay=False))
@click.option("-o", "out_path", required=True, type=click.Path(dir_okay=False),
              help="The solved site file to write (validated as `mifly site check` does).")
@click.option("--overwrite", is_flag=True, help="Replace the output file if it exists.")
@click.option("--reference", "reference_id", default=None, metavar="ID",
              help="The anchor whose position is kept (it defines the site origin) [the site's first anchor].")
@click.option("--attitude-sigma-deg", type=(FiniteFloat(0.0, 20.0, unit="°"), FiniteFloat(0.0, 20.0, unit="°")),
              default=(0.5, 0.5), show_default=True, metavar="TILT YAW",
              help="1-σ of the autopilot's attitude error that stays constant over the flights (its level "
                   "calibration; its heading's offset from the site frame): it turns the solved layout about the "
                   "reference anchor and enters every σ.")
@click.option("--align", "align_id", default=None, metavar="ID",
              help="Define the site's horizontal axes by the anchors: the bearing from the reference to anchor ID "
                   "is kept as the site file has it, and the autopilot's heading offset from that frame is solved "
                   "(reported, with σ) instead of entering every σ [the autopilot's heading defines the axes].")
@click.option("--json", "as_json", is_flag=True, help="Print the report as one JSON object.")
def solve_cmd(recordings, out_path, overwrite, reference_id, attitude_sigma_deg, align_id, as_json):
    """Survey the anchors by flying: every anchor's position relative to a reference anchor, from flights recorded
    with `mifly run --site` in which several anchors were seen together; writes the site file with the solved
    positions and their σ (hw_docs/site.md §3)."""
    import math

    import yaml

    from mifly.cli.outputs import check_output, refuse_inputs, write_output
    from mifly.core.site import site_document, site_from_document
    from mifly.core.site_survey import solve_anchor_positions

    target = check_output(out_path, "-o", overwrite=overwrite)
    refuse_inputs(target, recordings, "one of the recordings")
    opened = [_open_site_recording(path) for path in recordings]  # every input checked before the long work
    prior = opened[0][1]
    for path, o in zip(recordings[1:], opened[1:]):
        if not _same_anchors(prior, o[1]):
            raise CliError(f"{path}: flown with another site than {recordings[0]} (anchor ids or frequencies "
                           "differ): solve each site's recordings on their own", EXIT_BAD_INPUT)
    ids = [a.id for a in prior.anchors]
    if reference_id is None:
        reference_id = ids[0]
    elif reference_id not in ids:
        raise CliError(f"--reference: {reference_id!r} is not an anchor of the site ({', '.join(ids)})",
                       EXIT_BAD_INPUT)
    if align_id is not None and (align_id not in ids or align_id == reference_id):
        raise CliError(f"--align: {align_id!r} must be an anchor of the site other than the reference {reference_id} "
                       f"({', '.join(ids)})", EXIT_BAD_INPUT)
    if len(ids) < 2:
        raise CliError(f"{recordings[0]}: the site has one anchor ({ids[0]}): there is nothing to survey",
                       EXIT_BAD_INPUT)
    pairs = []
    for path, o in zip(recordings, opened):
        pairs.extend(survey_pairs(path, o)[1])
    ever = sorted({k for p in pairs for k in p}, key=ids.index)
    if len(ever) < 2:
        what = "no anchor" if not ever else f"only anchor {ever[0]}"
        raise CliError(f"survey refused: {what} was ever detected in {len(pairs)} pairs; a survey needs flights in "
                       "which at least two anchors are seen together", EXIT_REFUSED)
    if not any(len(p) >= 2 for p in pairs):
        raise CliError(f"survey refused: anchors {', '.join(ever)} were detected, but never two in one pair "
                       f"({len(pairs)} pairs): fly where neighbouring anchors' cones overlap", EXIT_REFUSED)
    result = solve_anchor_positions(pairs, reference_id, prior.anchor(reference_id).position_m, ids,
                                    attitude_sigma_rad=tuple(math.radians(v) for v in attitude_sigma_deg),
                                    align_id=align_id,
                                    align_position_m=None if align_id is None else prior.anchor(align_id).position_m)
    if len(result.positions_m) < 2:
        raise CliError(f"survey refused: no anchor was seen together with the reference {reference_id} or an anchor "
                       f"linked to it (give --reference another anchor)", EXIT_REFUSED)
    out = solved_site(prior, result, reference_id, recordings, attitude_sigma_deg)
    doc = site_document(out)
    site_from_document(doc, out_path)  # what `mifly site check` reads back (the frequencies are the prior's)
    write_output(target, yaml.safe_dump(doc, sort_keys=False))
    for k, why in result.unobservable.items():
        click.echo(f"mifly: warning: anchor {k} not solved ({why}): kept as it was", err=True)
    if as_json:
        click.echo(json.dumps(_solve_json(prior, result, reference_id, out, out_path, len(pairs))))
        return
    click.echo(f"{len(pairs)} pairs from {len(recordings)} recording(s); {result.pairs_used} with two or more "
               f"anchors used" + (f", {result.pairs_rejected} dropped as outliers" if result.pairs_rejected else "")
               + f"; χ²/dof {result.residual_chi2 / max(result.dof, 1):.2f}; fixes correlated over "
               f"{result.correlation_time:.1f} pairs; reference {reference_id}"
               + (f"; axes aligned to {result.aligned_to}" if result.aligned_to else ""))
    if result.attitude_estimated:
        off, sd = _offset_deg(result)
        click.echo(f"attitude's constant error: roll {off[0]:+.2f}° ± {sd[0]:.2f}°, pitch {off[1]:+.2f}° ± "
                   f"{sd[1]:.2f}°, heading {off[2]:+.2f}° ± {sd[2]:.2f}°")
    for a in out.anchors:
        p = a.position_m
        if a.id == reference_id:
            click.echo(f"{a.id}: reference at ({p[0]:+.3f}, {p[1]:+.3f}, {p[2]:+.3f}) m")
        elif a.id in result.unobservable:
            click.echo(f"{a.id}: not solved ({result.unobservable[a.id]})")
        else:
            sp = a.sigma_position_m * 100
            o = result.observability[a.id]
            ax = o["axes"][0]
            click.echo(f"{a.id}: ({p[0]:+.3f}, {p[1]:+.3f}, {p[2]:+.3f}) m ± ({sp[0]:.1f}, {sp[1]:.1f}, {sp[2]:.1f}) cm"
                       f" [flight alone: weakest {o['sigma_m'][0] * 100:.1f} cm along ({ax[0]:+.2f}, {ax[1]:+.2f}, "
                       f"{ax[2]:+.2f}), strongest {o['sigma_m'][-1] * 100:.1f} cm]; seen with "
                       + ", ".join(f"{j} ×{n}" for j, n in result.seen_with[a.id].items() if n))
    click.echo(f"wrote {out_path}")
