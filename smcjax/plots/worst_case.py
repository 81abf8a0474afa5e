"""Figure of a worst-case search (works on the ``report`` of a
:class:`~smcjax.studies.worst_case_search.WorstCaseResult` or a loaded ``worst_case.json``).

:func:`worst_case_figure`: (a) the metric J along the projected ascent, one line per start, with
the worst of the initial sweep, of the corners and the overall worst; (b) the errors
e_i(t) = q_c,i − q_i (Eq. (17)) of the worst point, re-simulated with the reference solver.
"""

from __future__ import annotations

import os
from collections.abc import Mapping

import matplotlib.pyplot as plt
import numpy as np


def _ascent_panel(ax, report: Mapping) -> None:
    metric = report["metric"]["name"]
    for s in report["starts"]:
        steps = [p["step"] for p in s["path"]]
        values = [p["value"] if not p["diverged"] else np.nan for p in s["path"]]
        label = f"start {s['start']} ({s['origin']} {s['draw']})"
        ax.plot(steps, values, marker=".", ms=3, lw=1, label=label)
    sweep = (report.get("sweep") or {}).get("worst")
    if sweep:
        ax.axhline(sweep["value"], color="k", ls="--", lw=1, label=f"worst of {report['sweep']['draws']}-draw sweep")
    corners = report.get("corners") or {}
    if "worst_value" in corners:
        ax.axhline(corners["worst_value"], color="C3", ls=":", lw=1.2, label=f"worst of {corners['count']} corners")
    ax.axhline(report["worst"]["value"], color="0.4", lw=0.6)
    ax.set_xlabel("ascent step")
    ax.set_ylabel(metric)
    ax.set_title(f"{report['system']} / {report['controller']}: {metric} along the projected ascent", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=6, ncol=2, loc="lower right")


def _trajectory_panel(ax, report: Mapping) -> None:
    traj = report.get("worst_trajectory")
    w = report["worst"]
    params = ", ".join(f"{k}={v:.4g}" for k, v in w["params"].items())
    if not traj:
        ax.text(0.5, 0.5, "no reference re-simulation (verify=False)", ha="center", va="center",
                transform=ax.transAxes)
        ax.set_axis_off()
        return
    t, e = np.asarray(traj["t"]), np.asarray(traj["e"])
    for i, c in enumerate(traj["coordinates"]):
        ax.plot(t, e[:, i], lw=1, label=f"e_{c}")
    ref = report.get("reference") or {}
    ax.set_xlabel("t (s)")
    ax.set_ylabel(f"e ({traj['unit']})")
    ax.set_title(f"worst point {params} ({w['location']}); reference {ref.get('describe', '')}", fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)


def worst_case_figure(report: Mapping):
    """The two panels described in the module docstring; returns the Figure."""
    fig, axes = plt.subplots(2, 1, figsize=(7.5, 7))
    _ascent_panel(axes[0], report)
    _trajectory_panel(axes[1], report)
    fig.tight_layout()
    return fig


def save_worst_case_figure(report: Mapping, out: str, name: str = "worst_case.png") -> str:
    """Write :func:`worst_case_figure` to ``out/name``; returns the path."""
    os.makedirs(out, exist_ok=True)
    fig = worst_case_figure(report)
    path = os.path.join(out, name)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


__all__ = ["save_worst_case_figure", "worst_case_figure"]
