"""Figures of a Monte-Carlo sweep (work on a :class:`~smcjax.studies.sweep.SweepResult` or a loaded one).

* :func:`error_bands` — quantile bands of e_i(t) = q_c,i − q_i (Eq. (17)) over the draws whose
  trajectories were saved;
* :func:`metric_histograms` — histograms of max_t |e_i| and ΔE_i = ∫|u_i| dt (Eq. (58));
* :func:`metric_vs_parameters` — a metric against each drawn parameter, with Spearman's rank
  correlation (which uncertainty hurts most).

Every function returns the matplotlib Figure.
"""

from __future__ import annotations

import os

import matplotlib.pyplot as plt
import numpy as np

from smcjax.errors import ConfigError

BANDS = ((1, 99), (5, 95), (25, 75))


def _meta(result):
    return result.metadata["config"]


def error_bands(result, *, bands=BANDS, component: str = "e"):
    """Median and quantile bands of e_i(t) (or u_i(t) with ``component="u"``) over saved draws."""
    traj = result.trajectories
    if traj is None or component not in traj:
        raise ConfigError("error_bands needs saved trajectories (run the sweep with trajectories=N)")
    cfg = _meta(result)
    ts = np.asarray(traj["ts"])
    ok = ~np.asarray(traj["diverged"], dtype=bool)
    x = np.asarray(traj[component])[ok]  # (draws, times, n)
    coords = cfg["coordinates"]
    fig, axes = plt.subplots(len(coords), 1, figsize=(7, 2.2 * len(coords)), sharex=True,
                             squeeze=False)
    unit = cfg["coordinate_unit"] + ("" if component == "e" else "/s²")
    for i, ax in enumerate(axes[:, 0]):
        if x.shape[0]:
            for j, (lo, hi) in enumerate(bands):
                qlo, qhi = np.percentile(x[:, :, i], [lo, hi], axis=0)
                ax.fill_between(ts, qlo, qhi, alpha=0.2 + 0.15 * j, color="C0", lw=0,
                                label=f"{lo}–{hi} %")
            ax.plot(ts, np.median(x[:, :, i], axis=0), color="C0", lw=1.2, label="median")
        ax.set_ylabel(f"{component}_{coords[i]} ({unit})")
        ax.grid(alpha=0.3)
    axes[0, 0].legend(loc="upper right", fontsize=7, ncol=4)
    axes[0, 0].set_title(f"{cfg['system']} / {cfg['controller']}: {component}(t) over "
                         f"{x.shape[0]} draws (of {len(ok)} saved)")
    axes[-1, 0].set_xlabel("t (s)")
    fig.tight_layout()
    return fig


def _valid(result):
    return ~np.asarray(result.arrays["diverged"], dtype=bool)


def metric_histograms(result, metrics=("max_abs_error", "control_cost"), *, bins: int = 40):
    """Histograms of per-coordinate metrics over the valid draws (log-spaced bins when positive)."""
    cfg = _meta(result)
    coords = cfg["coordinates"]
    ok = _valid(result)
    fig, axes = plt.subplots(len(metrics), len(coords), figsize=(3.2 * len(coords), 2.6 * len(metrics)),
                             squeeze=False)
    for r, m in enumerate(metrics):
        vals = np.asarray(result.arrays[m])[ok]
        for c, name in enumerate(coords):
            ax = axes[r, c]
            v = vals[:, c] if vals.ndim == 2 else vals
            v = v[np.isfinite(v)]
            if v.size and np.all(v > 0) and v.max() > 10 * v.min():
                edges = np.geomspace(v.min(), v.max(), bins + 1)
                ax.set_xscale("log")
            else:
                edges = bins
            ax.hist(v, bins=edges, color=f"C{r}", alpha=0.8)
            ax.set_xlabel(f"{m} [{name}]", fontsize=8)
            ax.grid(alpha=0.3)
        axes[r, 0].set_ylabel("draws")
    fig.suptitle(f"{cfg['system']} / {cfg['controller']}: {int(ok.sum())} valid draws", fontsize=10)
    fig.tight_layout()
    return fig


def spearman(x, y) -> float:
    """Spearman's rank correlation (ties broken by order; NumPy only)."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    if x.size < 2 or np.ptp(x) == 0 or np.ptp(y) == 0:
        return float("nan")
    rx, ry = np.argsort(np.argsort(x)), np.argsort(np.argsort(y))
    return float(np.corrcoef(rx, ry)[0, 1])


def metric_vs_parameters(result, metric: str = "max_abs_error"):
    """Scatter of max_i metric_i against each drawn parameter; diverged draws marked on top."""
    cfg = _meta(result)
    unc = cfg["uncertainty"]
    names = [k for k in unc["names"] if unc["spread"].get(k, 0) > 0] or list(unc["names"])
    vals = np.asarray(result.arrays[metric], float)
    y = np.max(np.abs(vals), axis=1) if vals.ndim == 2 else np.abs(vals)
    ok = _valid(result) & np.isfinite(y)
    fig, axes = plt.subplots(1, len(names), figsize=(3.4 * len(names), 3.0), squeeze=False,
                             sharey=True)
    for ax, k in zip(axes[0], names, strict=True):
        x = np.asarray(result.arrays[f"param_{k}"])
        ax.scatter(x[ok], y[ok], s=4, alpha=0.5)
        if (~ok).any():
            top = np.max(y[ok]) if ok.any() else 1.0
            ax.scatter(x[~ok], np.full((~ok).sum(), top), marker="x", color="red", s=16,
                       label="diverged")
            ax.legend(fontsize=7)
        ax.set_xlabel(k)
        ax.set_title(f"Spearman ρ = {spearman(x[ok], y[ok]):.2f}", fontsize=9)
        ax.grid(alpha=0.3)
    if np.all(y[ok] > 0) and ok.any() and y[ok].max() > 10 * y[ok].min():
        axes[0, 0].set_yscale("log")
    axes[0, 0].set_ylabel(f"max_i {metric}_i")
    fig.suptitle(f"{cfg['system']} / {cfg['controller']}: {metric} vs parameters", fontsize=10)
    fig.tight_layout()
    return fig


def save_sweep_figures(result, folder: str, *, dpi: int = 120) -> list[str]:
    """Write every sweep figure as PNG into ``folder``; returns the paths."""
    os.makedirs(folder, exist_ok=True)
    figs = {"metric_histograms": metric_histograms(result),
            "max_abs_error_vs_parameters": metric_vs_parameters(result, "max_abs_error"),
            "control_cost_vs_parameters": metric_vs_parameters(result, "control_cost")}
    if result.trajectories is not None:
        figs["error_bands"] = error_bands(result)
    paths = []
    for name, fig in figs.items():
        path = os.path.join(folder, f"{name}.png")
        fig.savefig(path, dpi=dpi)
        plt.close(fig)
        paths.append(path)
    return paths


__all__ = ["error_bands", "metric_histograms", "metric_vs_parameters", "save_sweep_figures",
           "spearman"]
