"""Plots of an evaluation (matplotlib, Agg) and the self-contained HTML report (PNGs embedded as base64).

Figures (hw_docs/evaluation.md §7): CDFs of the 3D and per-axis errors; error against time, against range and
against the anchor's angle off the radars' boresight; a top view of the MiFly and motion-capture trajectories.
"""
from __future__ import annotations

import base64
import html
import io

import numpy as np

from mifly.offline.eval.session import Evaluation
from mifly.offline.error_stats import AXES, POSITION_AXES, paper_table

__all__ = ["figures_png", "render_html", "write_html"]


def _plt():
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    return plt


def _png(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100, bbox_inches="tight")
    _plt().close(fig)
    return buf.getvalue()


def _cdf(ax, values, label, scale=1.0):
    v = np.sort(np.asarray(values, dtype=float)) * scale
    ax.plot(v, np.arange(1, v.size + 1) / v.size, label=label)


def _binned_median(x, y, bins: int = 12):
    if x.size < 2 or np.ptp(x) <= 0:
        return np.zeros(0), np.zeros(0)
    edges = np.linspace(x.min(), x.max(), bins + 1)
    idx = np.clip(np.digitize(x, edges) - 1, 0, bins - 1)
    centers, med = [], []
    for b in range(bins):
        sel = idx == b
        if sel.sum() >= 5:
            centers.append(0.5 * (edges[b] + edges[b + 1]))
            med.append(np.median(y[sel]))
    return np.array(centers), np.array(med)


def figures_png(ev: Evaluation) -> dict:
    """``{key: (title, caption, png bytes)}`` for every figure of the report."""
    plt = _plt()
    out = {}
    err = ev.errors

    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4))
    for axis in POSITION_AXES:
        _cdf(a1, err[axis], "3D" if axis == "3d" else axis, 100.0)
    a1.set_xlabel("position error (cm)")
    a1.set_ylabel("fraction of fixes")
    a1.grid(True, alpha=0.3)
    a1.legend()
    for axis in ("roll", "pitch", "yaw"):
        _cdf(a2, err[axis], axis)
    a2.set_xlabel("rotation error (deg)")
    a2.grid(True, alpha=0.3)
    a2.legend()
    out["cdf"] = ("Error CDFs", "Fraction of fixes with an error at most x: 3D and per anchor axis (left), roll, "
                  "pitch and yaw (right). Table I's p10 / p50 / p90 are where each curve crosses 0.1 / 0.5 / 0.9.",
                  _png(fig))

    fig, ax = plt.subplots(figsize=(11, 3.5))
    for f in ev.flights:
        t0 = f.t_s[0] if f.t_s.size else 0.0
        ax.plot(f.t_s - t0, f.errors["3d"] * 100, ".", ms=2, label=f.name)
        if f.nofix_t_s.size:
            ax.plot(f.nofix_t_s - t0, np.zeros(f.nofix_t_s.size), "|", color="red", ms=6)
    ax.set_xlabel("time since the flight's first fix (s)")
    ax.set_ylabel("3D error (cm)")
    ax.grid(True, alpha=0.3)
    if len(ev.flights) > 1:
        ax.legend(markerscale=5, fontsize=8)
    out["time"] = ("Error against time", "3D error of each fix over the flight; red ticks on the axis are no-fix "
                   "rows. Steps or drifts point at a clock or alignment problem; bursts at occlusion or clutter.",
                   _png(fig))

    for key, attr, xlabel, title, caption in (
            ("range", "range_m", "true range to the anchor (m)", "Error against range",
             "3D error against the true drone–anchor distance, with the median per range bin (line)."),
            ("angle", "off_boresight_deg", "anchor angle off the radars' boresight (deg)",
             "Error against angle off boresight",
             "3D error against the true angle between the body's forward (radar boresight) axis and the direction "
             "to the anchor, with the median per bin (line).")):
        fig, ax = plt.subplots(figsize=(6.5, 4))
        xs = np.concatenate([getattr(f, attr) for f in ev.flights])
        ys = err["3d"] * 100
        ax.plot(xs, ys, ".", ms=2, alpha=0.5)
        cx, my = _binned_median(xs, ys)
        ax.plot(cx, my, "-o", color="black", ms=3, label="median")
        ax.set_xlabel(xlabel)
        ax.set_ylabel("3D error (cm)")
        ax.grid(True, alpha=0.3)
        ax.legend()
        out[key] = (title, caption, _png(fig))

    fig, ax = plt.subplots(figsize=(6.5, 6))
    for f in ev.flights:
        line, = ax.plot(f.truth_path_m[:, 0], f.truth_path_m[:, 1], "-", lw=1, label=f"{f.name}: motion capture")
        ax.plot(f.position_m[:, 0], f.position_m[:, 1], ".", ms=3, color=line.get_color(), alpha=0.4,
                label=f"{f.name}: MiFly")
    ax.plot([0], [0], "k^", ms=9, label="anchor")
    ax.set_xlabel("x_a (m)")
    ax.set_ylabel("y_a (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    out["top"] = ("Top view", "Both trajectories seen from above in the anchor frame (the anchor at the origin, "
                  "facing −y): the motion-capture truth as a line, MiFly's fixes as dots.", _png(fig))
    return out


def _fmt(axis, v):
    return f"{v * 100:.1f}" if axis in POSITION_AXES else f"{v:.2f}"


def _table_html(rows: list) -> str:
    """rows: [(label, percentile table)] → Table I layout, one column group per row label."""
    head = "".join(f"<th>{html.escape(label)}</th>" for label, _ in rows)
    body = []
    for axis in AXES:
        name = "3D" if axis == "3d" else axis.upper() if len(axis) == 1 else axis.capitalize()
        unit = "cm" if axis in POSITION_AXES else "deg"
        cells = "".join("<td>" + " / ".join(_fmt(axis, t[axis][q]) for q in ("p10", "p50", "p90")) + "</td>"
                        for _, t in rows)
        body.append(f"<tr><th>{name} ({unit})</th>{cells}</tr>")
    return (f"<table><tr><th>axis: p10 / p50 / p90</th>{head}</tr>" + "".join(body) + "</table>")


def render_html(ev: Evaluation, title: str = "MiFly evaluation against motion capture") -> str:
    """One self-contained HTML page: tables, alignment, figures (PNG, base64 data URIs)."""
    rows = [("all flights", ev.table)] + ([(f.name, f.table) for f in ev.flights] if len(ev.flights) > 1 else [])
    rows.append(("paper, Table I", paper_table()))
    parts = [f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>{html.escape(title)}</title><style>"
             "body{font-family:sans-serif;max-width:1100px;margin:2em auto;color:#222}"
             "table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #ccc;padding:4px 8px;"
             "text-align:right}th{background:#f4f4f4}img{max-width:100%}figcaption{color:#555;margin-bottom:2em}"
             f"</style></head><body><h1>{html.escape(title)}</h1>"]
    parts.append(f"<p>{len(ev.flights)} flight(s), {ev.pairs} pose rows (frame pairs), availability "
                 f"{ev.availability * 100:.1f} % (rows with a fix), "
                 f"{sum(f.evaluated for f in ev.flights)} fixes compared with motion capture.</p>")
    parts.append("<h2>Localization and rotation error</h2>" + _table_html(rows))
    parts.append("<h2>Alignment</h2><table><tr><th>flight</th><th>time offset τ (s)</th><th>anchor in mocap: "
                 "t (m)</th><th>rotation σ (deg)</th><th>translation σ (mm)</th><th>fit RMS (mm)</th>"
                 "<th>body ↔ rigid body (deg, rms)</th><th>lever arm (mm)</th><th>mocap samples missing</th></tr>")
    for f in ev.flights:
        a = f.alignment
        given = " (given)" if a.given.get("anchor") else ""
        tgiven = " (given)" if a.given.get("time") else f" ± {a.time_offset_sigma_s * 1e3:.2f} ms"
        parts.append(
            f"<tr><td>{html.escape(f.name)}</td><td>{a.time_offset_s:.4f}{tgiven}</td>"
            f"<td>{', '.join(f'{v:.4f}' for v in a.anchor_in_mocap.t_m)}{given}</td>"
            f"<td>{np.max(a.anchor_sigma_deg):.3f}</td><td>{np.max(a.anchor_sigma_m) * 1e3:.2f}</td>"
            f"<td>{a.rms_m * 1e3:.1f}</td><td>{a.rms_deg:.2f}</td>"
            f"<td>{', '.join(f'{v * 1e3:.1f}' for v in a.body_in_rigid.t_m)}</td><td>{f.mocap_missing}</td></tr>")
    parts.append("</table>")
    warnings = [w for f in ev.flights for w in f.warnings]
    if warnings:
        parts.append("<h2>Warnings</h2><ul>" + "".join(f"<li>{html.escape(w)}</li>" for w in warnings) + "</ul>")
    parts.append("<h2>Figures</h2>")
    for _key, (ftitle, caption, png) in figures_png(ev).items():
        data = base64.b64encode(png).decode("ascii")
        parts.append(f"<figure><h3>{html.escape(ftitle)}</h3><img alt='{html.escape(ftitle)}' "
                     f"src='data:image/png;base64,{data}'><figcaption>{html.escape(caption)}</figcaption></figure>")
    parts.append("<p>Errors: absolute per anchor axis and 3D norm (cm), absolute wrapped Euler-angle differences "
                 "(deg), conventions of hw_docs/frames.md; alignment method: hw_docs/evaluation.md.</p>"
                 "</body></html>")
    return "".join(parts)


def write_html(ev: Evaluation, path) -> None:
    """Write :func:`render_html` to ``path``."""
    with open(path, "w", encoding="utf-8") as fh:
        fh.write(render_html(ev))
