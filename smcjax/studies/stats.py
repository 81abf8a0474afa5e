"""Summary statistics of a Monte-Carlo sweep (NumPy only: usable on a loaded ``results.npz``).

For a sample x₁..x_N of one scalar metric over the valid (finite, non-diverged) draws:

* mean and standard deviation (population, ``ddof = 0``);
* quantiles q₅₀, q₉₀, q₉₅, q₉₉ (NumPy's default linear interpolation) and the maximum;
* CVaR₉₅ (expected shortfall, the mean of the worst 5 % tail): the mean of the x_j ≥ q₉₅.

Tolerances are judged on all N draws: a diverged or non-finite draw is never "within tolerance".
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from smcjax.errors import ConfigError

QUANTILES: tuple[int, ...] = (50, 90, 95, 99)
CVAR_LEVEL = 0.95


def cvar(x, level: float = CVAR_LEVEL) -> float:
    """Conditional value at risk: mean of the sample at or above its ``level`` quantile."""
    x = np.asarray(x, dtype=float).ravel()
    if x.size == 0:
        return float("nan")
    if not 0.0 < level < 1.0:
        raise ConfigError(f"cvar: level must lie in (0, 1), got {level}")
    var = np.quantile(x, level)
    return float(np.mean(x[x >= var]))


def describe(x) -> dict[str, float]:
    """mean, std, q50/q90/q95/q99, max and CVaR₉₅ of a 1-D sample (NaN when it is empty)."""
    x = np.asarray(x, dtype=float).ravel()
    out: dict[str, float] = {"n": int(x.size)}
    if x.size == 0:
        nan = float("nan")
        out.update(mean=nan, std=nan, **{f"q{q}": nan for q in QUANTILES}, max=nan, cvar95=nan)
        return out
    out["mean"] = float(np.mean(x))
    out["std"] = float(np.std(x))
    for q, v in zip(QUANTILES, np.quantile(x, [q / 100 for q in QUANTILES]), strict=True):
        out[f"q{q}"] = float(v)
    out["max"] = float(np.max(x))
    out["cvar95"] = cvar(x)
    return out


def _columns(values: np.ndarray) -> np.ndarray:
    """(N,) or (N, k) -> (N, k)."""
    v = np.asarray(values, dtype=float)
    return v[:, None] if v.ndim == 1 else v.reshape(v.shape[0], -1)


def describe_metric(values, valid, labels=None) -> dict:
    """Statistics per component and of the max over components, over the ``valid`` draws.

    ``values`` is (N,) or (N, k); returns ``{"components": labels, "per_component": {stat: [..]},
    "max_over_components": {stat: ..}}`` (the latter only when k > 1).
    """
    cols = _columns(values)[np.asarray(valid, dtype=bool)]
    k = cols.shape[1]
    labels = list(labels) if labels is not None else [str(i) for i in range(k)]
    per = [describe(cols[:, j]) for j in range(k)]
    out = {"components": labels,
           "per_component": {s: [d[s] for d in per] for s in per[0]}}
    if k > 1:
        out["max_over_components"] = describe(np.max(cols, axis=1) if cols.size else cols[:, 0])
    return out


def fraction_within(values, valid, tol: float) -> float:
    """Fraction of all draws with max_i |value_i| ≤ tol; invalid draws count as outside."""
    if not tol > 0:
        raise ConfigError(f"tolerance must be > 0, got {tol}")
    cols = np.abs(_columns(values))
    ok = np.asarray(valid, dtype=bool) & np.all(np.isfinite(cols), axis=1)
    ok &= np.max(cols, axis=1) <= tol
    return float(np.mean(ok)) if ok.size else float("nan")


def summarize(arrays: Mapping[str, np.ndarray], metric_names, *, valid, labels=None,
              tolerances: Mapping[str, float] | None = None) -> dict:
    """``{"metrics": {name: describe_metric}, "within_tolerance": {name: {tol, fraction}}}``.

    ``labels`` maps a metric name to its component labels (e.g. the coordinates x, y, z).
    """
    labels = labels or {}
    tolerances = dict(tolerances or {})
    unknown = sorted(set(tolerances) - set(metric_names))
    if unknown:
        raise ConfigError(
            f"--tol: unknown metric(s) {', '.join(unknown)}; choose from: {', '.join(metric_names)}"
        )
    metrics = {m: describe_metric(arrays[m], valid, labels.get(m)) for m in metric_names}
    within = {m: {"tol": float(t), "fraction": fraction_within(arrays[m], valid, t)}
              for m, t in tolerances.items()}
    return {"metrics": metrics, "within_tolerance": within}


__all__ = ["CVAR_LEVEL", "QUANTILES", "cvar", "describe", "describe_metric", "fraction_within",
           "summarize"]
