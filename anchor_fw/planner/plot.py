"""The plan as a picture: :func:`plan_figure` (a matplotlib Figure, no pyplot state; kHz on the x axis, one row per
channel plus the DC/clutter zone) and :func:`plot_plan`, which writes it as a PNG. matplotlib is imported only here,
when a figure is made.
"""
from __future__ import annotations

from anchor_fw.planner.frequency_plan import Plan
from anchor_fw.planner.report import _spans


def plot_plan(plan_: Plan, path) -> None:
    """Write the spectrum allocation as a PNG (matplotlib, Agg backend): one row per channel plus clutter."""
    plan_figure(plan_).savefig(path, format="png")


def plan_figure(plan_: Plan):
    """The spectrum allocation as a matplotlib Figure (no pyplot state): one row per channel plus clutter, legend."""
    from matplotlib.figure import Figure
    from matplotlib.patches import Patch

    p = plan_.params
    fs = p.fs_hz
    comps = plan_.components()
    chans = plan_.channels()
    fig = Figure(figsize=(11, 1.2 + 0.6 * (len(chans) + 1)), dpi=100)
    ax = fig.add_subplot(1, 1, 1)
    colors = {"used": "tab:green", "first": "tab:olive", "harm": "tab:orange", "dc": "tab:gray"}
    cl = sorted([0.0, plan_.iq_sign * p.beat_hz_per_m * plan_.clutter_range_m])
    ax.broken_barh([(cl[0] / 1e3, max((cl[1] - cl[0]) / 1e3, 0.05))], (-0.4, 0.8), color="tab:red", alpha=0.5)
    for row, (lab, _) in enumerate(chans, start=1):
        for c in comps:
            if c.channel != lab:
                continue
            kind = "used" if c.used else "first" if abs(c.n) == 1 else "dc" if c.n == 0 else "harm"
            for a, b in _spans(c.low_hz, c.high_hz, fs):
                ax.broken_barh([(a / 1e3, (b - a) / 1e3)], (row - 0.4, 0.8), color=colors[kind],
                               alpha=0.9 if c.used else 0.55)
                if c.n not in (0,) and b - a > 0.3 * (c.high_hz - c.low_hz if c.low_hz <= c.high_hz else b - a):
                    ax.text(0.5 * (a + b) / 1e3, row, f"{c.n:+d}", ha="center", va="center", fontsize=7)
    for x in (-fs / 2e3, fs / 2e3):
        ax.axvline(x, color="k", lw=0.8)
    ax.axvline(0, color="k", lw=0.5, ls=":")
    ax.set_yticks(range(len(chans) + 1))
    ax.set_yticklabels(["DC/clutter"] + [f"{lab} {f / 1e3:.2f} kHz" for lab, f in chans])
    ax.set_xlim(-fs / 2e3 * 1.02, fs / 2e3 * 1.02)
    ax.set_xlabel("complex IF frequency (kHz)")
    ax.set_title(f"anchor frequency plan: {p.samples_per_chirp} samples, fs {fs / 1e3:.1f} kHz, "
                 f"{plan_.min_range_m:g}–{plan_.max_range_m:g} m, guard {plan_.guard_bins:g} bin, "
                 f"min clearance {plan_.margin_bins:.2f} bins", fontsize=9)
    ax.grid(axis="x", alpha=0.3)
    legend = [Patch(color="tab:green", alpha=0.9, label="used sideband (must stay clean)"),
              Patch(color="tab:olive", alpha=0.55, label="first-order sideband, not used"),
              Patch(color="tab:orange", alpha=0.55, label="harmonic (label: order n), aliased mod fs"),
              Patch(color="tab:gray", alpha=0.55, label="unmodulated copy (n = 0)"),
              Patch(color="tab:red", alpha=0.5, label=f"DC and static clutter to {plan_.clutter_range_m:g} m")]
    ax.legend(handles=legend, loc="upper center", bbox_to_anchor=(0.5, -0.28), ncol=3, fontsize=7, frameon=False)
    fig.set_size_inches(11, 2.2 + 0.6 * (len(chans) + 1))
    fig.tight_layout()
    return fig
