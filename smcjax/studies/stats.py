"""Summary statistics of a Monte-Carlo sweep (NumPy only: usable on a loaded ``results.npz``).

For a sample x₁..x_N of one scalar metric over the valid (finite, non-diverged) draws:

* mean; standard deviation twice: ``std`` the population value (``ddof = 0``, kept for existing
  scripts) and ``std_ddof1`` the sample value √(Σ(x − x̄)²/(N − 1)) (NaN for N < 2);
* quantiles q₅₀, q₉₀, q₉₅, q₉₉ (NumPy's default linear interpolation) and the maximum;
* CVaR₉₅ (expected shortfall, the mean of the worst 5 % tail): the mean of the x_j ≥ q₉₅;
* 95 % percentile-bootstrap intervals on q₉₉ and CVaR₉₅ (``q99_ci95``, ``cvar95_ci95``):
  :data:`BOOTSTRAP_RESAMPLES` resamples of the N values with replacement drawn by NumPy's PCG64
  generator seeded with :data:`BOOTSTRAP_SEED` (deterministic: the same sample gives the same
  interval), the interval being the 2.5 % and 97.5 % quantiles of the resampled statistic.

A fraction k/N (draws within a tolerance, diverged draws, draws for which an assumption held)
gets the exact two-sided Clopper–Pearson interval (:func:`clopper_pearson`): with α = 1 − 0.95,

    lower = B⁻¹(α/2; k, N − k + 1)   (0 when k = 0),   upper = B⁻¹(1 − α/2; k + 1, N − k)   (1 when k = N)

with B⁻¹ the inverse of the regularised incomplete beta function I_x(a, b) (computed here from
its continued fraction with ``math.lgamma``, inverted by bisection; no SciPy).  "2,000 of 2,000
draws within 1 mm" thus means a within-fraction ≥ 0.025^(1/2000) = 0.99816 at 95 %.

Tolerances are judged on all N draws: a diverged or non-finite draw is never "within tolerance".
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np

from smcjax.errors import ConfigError

QUANTILES: tuple[int, ...] = (50, 90, 95, 99)
CVAR_LEVEL = 0.95
#: confidence level of every interval in ``summary.json``
CONFIDENCE = 0.95
#: bootstrap resamples B of the q99 / CVaR95 intervals, and the seed of their generator
BOOTSTRAP_RESAMPLES = 1000
BOOTSTRAP_SEED = 0
#: resampled values held in memory at once by the bootstrap (the block size is derived from N)
_BOOTSTRAP_BLOCK_VALUES = 2_000_000


def cvar(x, level: float = CVAR_LEVEL) -> float:
    """Conditional value at risk: mean of the sample at or above its ``level`` quantile."""
    x = np.asarray(x, dtype=float).ravel()
    if x.size == 0:
        return float("nan")
    if not 0.0 < level < 1.0:
        raise ConfigError(f"cvar: level must lie in (0, 1), got {level}")
    var = np.quantile(x, level)
    return float(np.mean(x[x >= var]))


# ----------------------------------------------------------------------------- exact binomial intervals


def _beta_continued_fraction(a: float, b: float, x: float) -> float:
    """The continued fraction of I_x(a, b) (modified Lentz; converges fast for x < (a+1)/(a+b+2))."""
    tiny, eps = 1e-300, 1e-16
    qab, qap, qam = a + b, a + 1.0, a - 1.0
    c, d = 1.0, 1.0 - qab * x / qap
    d = 1.0 / (d if abs(d) > tiny else tiny)
    h = d
    for m in range(1, 100_000):
        m2 = 2 * m
        for num in (m * (b - m) * x / ((qam + m2) * (a + m2)),
                    -(a + m) * (qab + m) * x / ((a + m2) * (qap + m2))):
            d = 1.0 + num * d
            d = 1.0 / (d if abs(d) > tiny else tiny)
            c = 1.0 + num / c
            c = c if abs(c) > tiny else tiny
            delta = d * c
            h *= delta
        if abs(delta - 1.0) < eps:
            return h
    raise ArithmeticError(f"incomplete beta: continued fraction did not converge (a={a}, b={b}, x={x})")


def regularized_incomplete_beta(a: float, b: float, x: float) -> float:
    """I_x(a, b) = B(x; a, b) / B(a, b) for a, b > 0, x ∈ [0, 1] (the Beta(a, b) CDF at x)."""
    if not (a > 0 and b > 0):
        raise ConfigError(f"incomplete beta: a and b must be > 0, got a={a}, b={b}")
    if x <= 0.0:
        return 0.0
    if x >= 1.0:
        return 1.0
    log_front = (math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b)
                 + a * math.log(x) + b * math.log1p(-x))
    if x < (a + 1.0) / (a + b + 2.0):
        return math.exp(log_front) * _beta_continued_fraction(a, b, x) / a
    return 1.0 - math.exp(log_front) * _beta_continued_fraction(b, a, 1.0 - x) / b


def beta_quantile(p: float, a: float, b: float) -> float:
    """x with I_x(a, b) = p, by bisection on [0, 1] (I_x is increasing in x) to float resolution."""
    if not 0.0 <= p <= 1.0:
        raise ConfigError(f"beta quantile: p must lie in [0, 1], got {p}")
    lo, hi = 0.0, 1.0
    for _ in range(2000):
        mid = 0.5 * (lo + hi)
        if mid <= lo or mid >= hi:
            break
        if regularized_incomplete_beta(a, b, mid) < p:
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def clopper_pearson(k: int, n: int, confidence: float = CONFIDENCE) -> tuple[float, float]:
    """Exact two-sided Clopper–Pearson interval of a binomial fraction k/n (see the module docstring).

    ``(nan, nan)`` for n = 0.  The closed forms (α/2)^(1/n) (k = n) and 1 − (α/2)^(1/n) (k = 0)
    are used at the ends.
    """
    for name, v in (("k", k), ("n", n)):
        if isinstance(v, bool) or int(v) != v or v < 0:
            raise ConfigError(f"clopper_pearson: {name} must be an integer >= 0, got {v!r}")
    k, n = int(k), int(n)
    if k > n:
        raise ConfigError(f"clopper_pearson: k must lie in [0, n] = [0, {n}], got {k}")
    if not 0.0 < confidence < 1.0:
        raise ConfigError(f"clopper_pearson: confidence must lie in (0, 1), got {confidence}")
    if n == 0:
        return float("nan"), float("nan")
    half = (1.0 - confidence) / 2.0
    if k == 0:
        lower = 0.0
    elif k == n:
        lower = half ** (1.0 / n)
    else:
        lower = beta_quantile(half, k, n - k + 1)
    if k == n:
        upper = 1.0
    elif k == 0:
        upper = 1.0 - half ** (1.0 / n)
    else:
        upper = beta_quantile(1.0 - half, k + 1, n - k)
    return lower, upper


def fraction_with_interval(ok, confidence: float = CONFIDENCE) -> dict:
    """``{"count": k, "draws": n, "fraction": k/n, "ci95": [lower, upper]}`` of a boolean array."""
    ok = np.asarray(ok, dtype=bool).ravel()
    k, n = int(ok.sum()), int(ok.size)
    lo, hi = clopper_pearson(k, n, confidence)
    return {"count": k, "draws": n, "fraction": k / n if n else float("nan"), "ci95": [lo, hi]}


# ----------------------------------------------------------------------------- bootstrap


def resample_blocks(n: int, resamples: int = BOOTSTRAP_RESAMPLES, seed: int = BOOTSTRAP_SEED):
    """The bootstrap's resampled indices, ``(block, n)`` integer arrays in [0, n), block after block.

    One ``numpy.random.default_rng(seed)`` stream; the block size depends on n only, so the
    resamples are a function of (n, resamples, seed).
    """
    if isinstance(resamples, bool) or int(resamples) != resamples or resamples < 1:
        raise ConfigError(f"bootstrap: resamples must be an integer >= 1, got {resamples!r}")
    rng = np.random.default_rng(seed)
    block = max(1, _BOOTSTRAP_BLOCK_VALUES // max(n, 1))
    done = 0
    while done < resamples:
        b = min(block, resamples - done)
        yield rng.integers(0, n, size=(b, n))
        done += b


def _value_at_rank(xs_desc, rc, desc_rank):
    """Every resample's value of descending rank ``desc_rank`` (0-based; ascending rank r of a
    resample of n values is descending rank n − 1 − r).

    ``xs_desc``: the m largest sample values, descending; ``rc`` (B, m): each resample's cumulative
    multiplicities of those values, from the top.
    """
    j = np.sum(rc <= desc_rank[:, None], axis=1)
    return xs_desc[np.minimum(j, xs_desc.size - 1)]


def _resample_quantile(xs_desc, rc, n: int, level: float):
    """np.quantile(resample, level) (linear interpolation) of every resample, from its top counts."""
    h = (n - 1) * level
    lo = math.floor(h)
    frac = h - lo
    b = rc.shape[0]
    a = _value_at_rank(xs_desc, rc, np.full(b, n - 1 - lo))
    if frac == 0.0 or lo + 1 >= n:
        return a
    above = _value_at_rank(xs_desc, rc, np.full(b, n - 2 - lo))
    return a + frac * (above - a)


def _tail_statistics(xs_desc, top_counts, n: int):
    """q99 and CVaR95 of every resample from the multiplicities ``top_counts`` (B, m) of the m
    largest values ``xs_desc`` (descending); ``None`` when m is too small for some resample."""
    rc = np.cumsum(top_counts, axis=1)
    need = n - math.floor((n - 1) * CVAR_LEVEL)  # the q95 interpolation reaches this far down
    if xs_desc.size < n and np.any(rc[:, -1] < need + 1):
        return None
    q99 = _resample_quantile(xs_desc, rc, n, 0.99)
    q95 = _resample_quantile(xs_desc, rc, n, CVAR_LEVEL)
    t = np.sum(xs_desc[None, :] >= q95[:, None], axis=1)  # the top t values are the tail x >= q95
    if xs_desc.size < n and np.any(t >= xs_desc.size):
        return None
    rs = np.cumsum(top_counts * xs_desc[None, :], axis=1)
    rows = np.arange(rc.shape[0])
    return q99, rs[rows, t - 1] / rc[rows, t - 1]


def _column_tail(x_sorted_desc, order_desc, counts, n):
    """:func:`_tail_statistics` of one column, on its top values first (exact; all n if needed)."""
    m = min(n, math.ceil(0.08 * n) + 64)
    while True:
        out = _tail_statistics(x_sorted_desc[:m], counts[:, order_desc[:m]], n)
        if out is not None:
            return out
        m = n


def bootstrap_tail_intervals(columns, *, resamples: int = BOOTSTRAP_RESAMPLES, seed: int = BOOTSTRAP_SEED,
                             confidence: float = CONFIDENCE) -> dict[str, np.ndarray]:
    """Percentile-bootstrap intervals of q₉₉ and CVaR₉₅ of each column of ``columns`` (N, k).

    The k columns share the resamples of the N rows (:func:`resample_blocks`).  Each resample's
    statistics are computed from its multiplicities in sorted order (no sort per resample): the
    same values as ``np.quantile(x[idx], 0.99)`` and :func:`cvar` of ``x[idx]``, read off the
    top ≈ 8 % of the sorted values (both statistics live in the top 5 %; all values are used when a
    resample needs them).  Returns
    ``{"q99": (k, 2), "cvar95": (k, 2)}`` (NaN rows when N = 0).
    """
    cols = np.asarray(columns, dtype=float)
    cols = cols[:, None] if cols.ndim == 1 else cols
    n, k = cols.shape
    if not 0.0 < confidence < 1.0:
        raise ConfigError(f"bootstrap: confidence must lie in (0, 1), got {confidence}")
    if n == 0:
        return {"q99": np.full((k, 2), np.nan), "cvar95": np.full((k, 2), np.nan)}
    order = np.argsort(-cols, axis=0, kind="stable")  # descending
    xs = [cols[order[:, j], j] for j in range(k)]
    stats = {"q99": [[] for _ in range(k)], "cvar95": [[] for _ in range(k)]}
    for idx in resample_blocks(n, resamples, seed):
        b = idx.shape[0]
        counts = np.bincount((idx + n * np.arange(b)[:, None]).ravel(), minlength=b * n).reshape(b, n)
        for j in range(k):
            q, c = _column_tail(xs[j], order[:, j], counts, n)
            stats["q99"][j].append(q)
            stats["cvar95"][j].append(c)
    half = (1.0 - confidence) / 2.0
    return {name: np.array([np.quantile(np.concatenate(v), [half, 1.0 - half]) for v in per])
            for name, per in stats.items()}


# ----------------------------------------------------------------------------- descriptions


def _describe_plain(x: np.ndarray) -> dict:
    out: dict = {"n": int(x.size)}
    nan = float("nan")
    if x.size == 0:
        out.update(mean=nan, std=nan, std_ddof1=nan, **{f"q{q}": nan for q in QUANTILES}, max=nan,
                   cvar95=nan)
        return out
    out["mean"] = float(np.mean(x))
    out["std"] = float(np.std(x))
    out["std_ddof1"] = float(np.std(x, ddof=1)) if x.size > 1 else nan
    for q, v in zip(QUANTILES, np.quantile(x, [q / 100 for q in QUANTILES]), strict=True):
        out[f"q{q}"] = float(v)
    out["max"] = float(np.max(x))
    out["cvar95"] = cvar(x)
    return out


def describe(x, *, bootstrap: bool = True) -> dict:
    """mean, std (ddof 0), std_ddof1, q50/q90/q95/q99, max and CVaR₉₅ of a 1-D sample (NaN when empty).

    ``bootstrap``: add ``q99_ci95`` and ``cvar95_ci95`` (:func:`bootstrap_tail_intervals`).
    """
    x = np.asarray(x, dtype=float).ravel()
    out = _describe_plain(x)
    if bootstrap:
        ci = bootstrap_tail_intervals(x)
        out["q99_ci95"] = ci["q99"][0].tolist()
        out["cvar95_ci95"] = ci["cvar95"][0].tolist()
    return out


def _columns(values: np.ndarray) -> np.ndarray:
    """(N,) or (N, k) -> (N, k)."""
    v = np.asarray(values, dtype=float)
    return v[:, None] if v.ndim == 1 else v.reshape(v.shape[0], -1)


def describe_metric(values, valid, labels=None) -> dict:
    """Statistics per component and of the max over components, over the ``valid`` draws.

    ``values`` is (N,) or (N, k); returns ``{"components": labels, "per_component": {stat: [..]},
    "max_over_components": {stat: ..}}`` (the latter only when k > 1).  The bootstrap intervals
    of all columns share one set of resamples of the draws.
    """
    cols = _columns(values)[np.asarray(valid, dtype=bool)]
    k = cols.shape[1]
    labels = list(labels) if labels is not None else [str(i) for i in range(k)]
    table = np.concatenate([cols, np.max(cols, axis=1, keepdims=True)], axis=1) if k > 1 else cols
    ci = bootstrap_tail_intervals(table)
    described = []
    for j in range(table.shape[1]):
        d = _describe_plain(table[:, j])
        d["q99_ci95"] = ci["q99"][j].tolist()
        d["cvar95_ci95"] = ci["cvar95"][j].tolist()
        described.append(d)
    per = described[:k]
    out = {"components": labels,
           "per_component": {s: [d[s] for d in per] for s in per[0]}}
    if k > 1:
        out["max_over_components"] = described[k]
    return out


def within_mask(values, valid, tol: float) -> np.ndarray:
    """Per draw: max_i |value_i| ≤ tol, valid and finite (invalid draws count as outside)."""
    if not tol > 0:
        raise ConfigError(f"tolerance must be > 0, got {tol}")
    cols = np.abs(_columns(values))
    ok = np.asarray(valid, dtype=bool) & np.all(np.isfinite(cols), axis=1)
    return ok & (np.max(cols, axis=1) <= tol)


def fraction_within(values, valid, tol: float) -> float:
    """Fraction of all draws with max_i |value_i| ≤ tol; invalid draws count as outside."""
    ok = within_mask(values, valid, tol)
    return float(np.mean(ok)) if ok.size else float("nan")


def summarize(arrays: Mapping[str, np.ndarray], metric_names, *, valid, labels=None,
              tolerances: Mapping[str, float] | None = None) -> dict:
    """``{"metrics": {name: describe_metric}, "within_tolerance": {name: {tol, fraction, count, draws, ci95}}}``.

    ``labels`` maps a metric name to its component labels (e.g. the coordinates x, y, z);
    ``ci95`` is the Clopper–Pearson interval of the fraction (:func:`clopper_pearson`).
    """
    labels = labels or {}
    tolerances = dict(tolerances or {})
    unknown = sorted(set(tolerances) - set(metric_names))
    if unknown:
        raise ConfigError(
            f"--tol: unknown metric(s) {', '.join(unknown)}; choose from: {', '.join(metric_names)}"
        )
    metrics = {m: describe_metric(arrays[m], valid, labels.get(m)) for m in metric_names}
    within = {m: {"tol": float(t), **fraction_with_interval(within_mask(arrays[m], valid, t))}
              for m, t in tolerances.items()}
    return {"metrics": metrics, "within_tolerance": within}


__all__ = ["BOOTSTRAP_RESAMPLES", "BOOTSTRAP_SEED", "CONFIDENCE", "CVAR_LEVEL", "QUANTILES", "beta_quantile",
           "bootstrap_tail_intervals", "clopper_pearson", "cvar", "describe", "describe_metric",
           "fraction_with_interval", "fraction_within", "regularized_incomplete_beta", "resample_blocks",
           "summarize", "within_mask"]
