"""PNG plots of a calibration fit: measured against fitted, and residuals, per station and radar; and the IMU's
Allan deviations with the lines fitted to them (``mifly calibrate imu --plot``)."""
from __future__ import annotations

import os

import numpy as np

from mifly.core.frames import RADAR_NAMES, wrap_angle

__all__ = ["plot_fit", "plot_allan"]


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


def plot_allan(result, path: str, title: str = "") -> str:
    """A PNG at ``path`` of ``result``'s Allan deviations (:class:`calibration.imu_noise.ImuNoiseResult`): per sensor
    each axis's curve with its ±1σ band, the fitted −½ and +½ lines of each axis (dashed where only a bound is
    known) and the points read off them (N at τ = 1 s, K at τ = 3 s). Returns ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from calibration.imu_noise import AXES, BIAS_WALK_TAU_S, MIN_FIT_CLUSTERS, SENSORS, UNITS, WHITE_NOISE_TAU_S

    fig, panels = plt.subplots(1, 2, figsize=(12, 5))
    colours = ("tab:red", "tab:green", "tab:blue")
    for ax, sensor in zip(panels, SENSORS):
        c = result.curves[sensor]
        for i, (name, col) in enumerate(zip(AXES, colours)):
            a = result.axes[sensor][name]
            s = c.adev[:, i]
            ax.loglog(c.tau_s, s, "-", color=col, lw=1.2, label=f"{name}")
            ax.fill_between(c.tau_s, s * (1 - c.rel_sigma), s * (1 + c.rel_sigma), color=col, alpha=0.15, lw=0)
            t = np.logspace(np.log10(c.tau_s[0]), np.log10(c.tau_s[-1]), 50)
            ax.loglog(t, a.noise_density / np.sqrt(t), ":" if not a.noise_density_resolved else "--", color=col,
                      lw=0.8)
            ax.loglog(t, a.bias_walk * np.sqrt(t / 3.0), ":" if not a.bias_walk_resolved else "--", color=col,
                      lw=0.8)
            ax.loglog([WHITE_NOISE_TAU_S], [a.noise_density], "o", color=col, ms=5)
            ax.loglog([BIAS_WALK_TAU_S], [a.bias_walk], "s", color=col, ms=5)
        reliable = c.tau_s[c.clusters >= MIN_FIT_CLUSTERS]
        if reliable.size:
            ax.axvline(reliable[-1], color="0.4", lw=0.8, ls="-.", label=f"T/{MIN_FIT_CLUSTERS}: fitted up to here")
        u = UNITS[sensor]
        ax.set_xlabel("τ (s)")
        ax.set_ylabel(f"Allan deviation ({u['sample']})")
        ax.set_title(f"{sensor}: −½ line (N at 1 s, ●), +½ line (K at 3 s, ■); dotted: bound only", fontsize=9)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110, format="png")
    plt.close(fig)
    return path
