"""``mifly site``: the site file (several anchors in one site frame, hw_docs/site.md) — ``show`` and ``check``.

:func:`load_site` reads and validates a site file (YAML, ``version: 1``) for every command that takes one; every
problem is a :class:`mifly.core.site.SiteError` (exit 2) naming the file, the anchor and the field.
"""
from __future__ import annotations

import json

import click

__all__ = ["site", "load_site"]


def load_site(path: str, *, check_frequencies: bool = True, max_range_m: float = 5.0, radar=None):
    """The :class:`mifly.core.site.Site` in the file at ``path``, validated (with its frequencies checked against
    the radars' chirp ``radar`` — a ``ChirpConfig``, None: the Position2Go's power-on chirp — up to ``max_range_m``
    unless ``check_frequencies`` is False)."""
    import yaml

    from calibration.file import NumberLoader
    from mifly.core.site import SiteError, check_site_frequencies, site_from_document

    try:
        with open(path, "r", encoding="utf-8") as f:
            text = f.read()
    except OSError as exc:
        raise SiteError(f"{path}: cannot read site file: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise SiteError(f"{path}: not a site file (not UTF-8 text)") from None
    try:
        doc = yaml.load(text, Loader=NumberLoader)  # noqa: S506 - a SafeLoader subclass: 5.0e4 is a number
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        at = f" at line {mark.line + 1}" if mark is not None else ""
        raise SiteError(f"{path}: not valid YAML{at}") from None
    if doc is None:
        raise SiteError(f"{path}: the file is empty (a site file starts with 'version: 1' and lists 'anchors')")
    site = site_from_document(doc, path)
    if check_frequencies:
        check_site_frequencies(site, radar, max_range_m=max_range_m, where=path)
    return site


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
