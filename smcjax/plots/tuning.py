"""Figures of gain tuning (``smcjax tune``): the loss curve and before/after error bands."""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence

import matplotlib.pyplot as plt
import numpy as np


def plot_loss_curve(report: Mapping):
    """Training loss (and its objective/effort parts) per optimisation step; returns the Figure."""
    curve = report["loss_curve"]
    steps = [h["step"] for h in curve]
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(10, 3.6), constrained_layout=True)
    ax1.semilogy(steps, [h["loss"] for h in curve], "o-", ms=3, label="loss (objective + penalty)")
    ax1.semilogy(steps, [h["objective"] for h in curve], "--", label="objective")
    rej = [h["step"] for h in curve if not h["accepted"]]
    if rej:
        ax1.plot(rej, [curve[s]["loss"] for s in rej], "rx", label="rejected step")
    ax1.set_xlabel("optimisation step")
    ax1.set_ylabel("training loss (1 = initial gains)")
    ax1.grid(True, which="both", alpha=0.3)
    ax1.legend(fontsize=8)
    ax2.plot(steps, [h["effort_ratio"] for h in curve], "o-", ms=3, color="C2")
    ax2.axhline(1.0, color="k", lw=0.8, ls=":")
    ax2.set_xlabel("optimisation step")
    ax2.set_ylabel("ΔE / ΔE(initial), Eq. (58)")
    ax2.grid(True, alpha=0.3)
    tr = report.get("training", {})
    fig.suptitle(f"{report['system']} / {report['controller']}: {tr.get('draws')} training draws, "
                 f"t1={tr.get('t1')} s, dt={tr.get('dt')} s", fontsize=10)
    return fig


def plot_error_bands(ts, e_before, e_after, coordinates: Sequence[str], unit: str, *,
                     title: str | None = None, labels=("paper gains", "tuned gains")):
    """Min–max band and median of e_i(t) = q_c − q over draws, before vs after; returns the Figure.

    ``e_before``, ``e_after``: arrays (draws, times, n).
    """
    ts = np.asarray(ts)
    n = len(coordinates)
    fig, axes = plt.subplots(n, 1, figsize=(8, 2.2 * n), sharex=True, constrained_layout=True)
    axes = np.atleast_1d(axes)
    for i, ax in enumerate(axes):
        for e, lab, c in ((e_before, labels[0], "C0"), (e_after, labels[1], "C3")):
            e = np.asarray(e)[:, :, i]
            ax.fill_between(ts, np.nanmin(e, 0), np.nanmax(e, 0), color=c, alpha=0.25, lw=0)
            ax.plot(ts, np.nanmedian(e, 0), color=c, lw=1, label=f"{lab} (median, min–max band)")
        ax.set_ylabel(f"e_{coordinates[i]} ({unit})")
        ax.grid(True, alpha=0.3)
        ax.ticklabel_format(axis="y", style="sci", scilimits=(-2, 2))
    axes[0].legend(fontsize=8, loc="upper right")
    axes[-1].set_xlabel("t (s)")
    if title:
        fig.suptitle(title, fontsize=10)
    return fig


def save_tuning_figures(report: Mapping, ts, e_initial, e_tuned, out: str) -> list[str]:
    """``loss_curve.png`` and ``error_bands.png`` of a tuning report into ``out``; returns the paths."""
    held = report["heldout"]
    title = (f"{report['system']} / {report['controller']}: held-out draws "
             f"(N={held['draws']}, seed {held['seed']})")
    figs = {"loss_curve.png": plot_loss_curve(report)}
    if e_initial is not None and e_tuned is not None:  # a sampled-data evaluation saves no e(t)
        figs["error_bands.png"] = plot_error_bands(ts, e_initial, e_tuned, report["coordinates"],
                                                   report.get("unit", ""), title=title)
    paths = []
    for name, fig in figs.items():
        path = os.path.join(out, name)
        fig.savefig(path, dpi=120)
        plt.close(fig)
        paths.append(path)
    return paths
