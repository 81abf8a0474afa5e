"""Figure of a sample-rate study (``sample_rate.json`` or :meth:`SampleRateResult.to_dict`):
max_i max|e_i| (Eq. (17)) over the draws — q50, q99 and max — against the sample period Ts, with
the continuous loop's level, the criterion's bound and the largest all-pass period."""

from __future__ import annotations

import os
from collections.abc import Mapping

import matplotlib.pyplot as plt
import numpy as np


def sample_rate_figure(report: Mapping, path: str | None = None, *, title: str | None = None):
    """Plot ``report`` (a ``sample_rate.json`` dict); save to ``path`` if given; return the figure."""
    tried = sorted(report["tried"], key=lambda r: r["sample_period"])
    ts = np.array([r["sample_period"] for r in tried])
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    cont = np.max(np.asarray(report["continuous_max_abs_error"], float), axis=1)
    finite_top = []
    for key, style in (("q50", dict(marker="o", color="C0")), ("q99", dict(marker="s", color="C1")),
                       ("max", dict(marker="^", color="C3"))):
        y = np.array([r["max_abs_error"][key] for r in tried], float)
        finite_top.extend(y[np.isfinite(y)].tolist())
        ax.plot(ts[np.isfinite(y)], y[np.isfinite(y)], lw=1, ms=4, label=f"sampled, {key} over draws", **style)
        bad = ~np.isfinite(y)
        if key == "max" and bad.any():
            ax.plot(ts[bad], np.full(bad.sum(), 1.0), "x", color="k", transform=ax.get_xaxis_transform(),
                    label="some draw diverged", clip_on=False)
    ax.axhline(float(np.median(cont)), color="0.3", ls="--", lw=1, label="continuous, q50")
    ax.axhline(float(np.max(cont)), color="0.3", ls=":", lw=1, label="continuous, max")
    factor = report["criterion"]["factor"]
    ax.axhline(factor * float(np.max(cont)), color="C2", ls="-.", lw=1, label=f"{factor:g} x continuous max")
    if report.get("max_sample_period"):
        ax.axvline(report["max_sample_period"], color="C2", lw=1.2,
                   label=f"max all-pass Ts = {report['max_sample_period']:.3g} s")
    ax.set_xscale("log")
    ax.set_yscale("log")
    if finite_top:
        ax.set_ylim(min(finite_top + [float(np.min(cont))]) / 2, max(finite_top) * 3)
    ax.set_xlabel("sample period Ts (s)")
    ax.set_ylabel("max_i max_t |e_i| (coordinate units)")
    ax.set_title(title or f"{report.get('system', '')} / {report.get('controller', '')}: sampled-data limit",
                 fontsize=9)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    if path is not None:
        os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
        fig.savefig(path, dpi=130)
    return fig


__all__ = ["sample_rate_figure"]
