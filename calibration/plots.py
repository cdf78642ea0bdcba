"""PNG plots of a calibration fit: measured against fitted, and residuals, per station and radar."""
from __future__ import annotations

import os

import numpy as np

from mifly.core.frames import RADAR_NAMES, wrap_angle

__all__ = ["plot_fit"]


def plot_fit(fit: list, out_dir: str) -> list:
    """Write ``<station>-fit.png`` (range and phase difference, measured and fitted, against time) and
    ``residuals.png`` (histograms of all residuals) into ``out_dir``; returns the paths written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    os.makedirs(out_dir, exist_ok=True)
    paths = []
    all_r = {n: [] for n in RADAR_NAMES}
    all_p = {n: [] for n in RADAR_NAMES}
    for fk in fit:
        fig, axes = plt.subplots(4, 1, figsize=(10, 11), sharex=True)
        for i, n in enumerate(RADAR_NAMES):
            d = fk[n]
            t = d["t_s"] - d["t_s"][0] if len(d["t_s"]) else d["t_s"]
            kept = d["kept"]
            ax = axes[2 * i]
            ax.plot(t, d["range_m"], ".", ms=3, label="measured")
            ax.plot(t, d["range_fit_m"], "-", lw=1, label="fitted")
            ax.plot(t[~kept], d["range_m"][~kept], "rx", label="dropped (outlier)")
            ax.set_ylabel(f"{n} range (m)")
            ax.legend(loc="upper right", fontsize=8)
            ax = axes[2 * i + 1]
            ax.plot(t, d["dphi_rad"], ".", ms=3, label="measured")
            ax.plot(t, d["dphi_fit_rad"], "-", lw=1, label="fitted")
            ax.set_ylabel(f"{n} Δφ (rad)")
            ax.legend(loc="upper right", fontsize=8)
            all_r[n].append((d["range_m"] - d["range_fit_m"])[kept])
            all_p[n].append(wrap_angle(d["dphi_rad"] - d["dphi_fit_rad"])[kept])
        axes[-1].set_xlabel("time since the station's first frame (s)")
        fig.suptitle(f"{fk['name']}: measured vs fitted")
        fig.tight_layout()
        path = os.path.join(out_dir, f"{os.path.splitext(os.path.basename(fk['name']))[0]}-fit.png")
        fig.savefig(path, dpi=90)
        plt.close(fig)
        paths.append(path)
    fig, axes = plt.subplots(2, 2, figsize=(10, 7))
    for i, n in enumerate(RADAR_NAMES):
        r = np.concatenate(all_r[n]) * 1000
        p = np.concatenate(all_p[n])
        axes[0, i].hist(r, bins=60)
        axes[0, i].set_title(f"{n} range residual (mm): rms {np.sqrt(np.mean(r ** 2)):.2f}")
        axes[1, i].hist(p, bins=60)
        axes[1, i].set_title(f"{n} phase residual (rad): rms {np.sqrt(np.mean(p ** 2)):.4f}")
    fig.tight_layout()
    path = os.path.join(out_dir, "residuals.png")
    fig.savefig(path, dpi=90)
    plt.close(fig)
    paths.append(path)
    return paths
