"""The largest sample period at which a controller still works over a set of draws (issue 21).

Criterion: draw i *passes* at the sample period Ts when its sampled-data run
(:mod:`smcjax.closedloop.sampled`, zero-order hold, the given delay/noise/limits) did not diverge
(:func:`~smcjax.closedloop.divergence.check_divergence`) and every coordinate's max|e_i| (Eq. (17),
over the integration sub-steps) is at most ``factor`` times the same draw's continuous max|e_i|
(the paper's loop, :func:`smcjax.batch.simulate_batch` with the given solver set-up).

Search (every evaluation runs all draws in one batch, :func:`~smcjax.batch.sampled.simulate_sampled_batch_from_params`):
from ``start`` the period is doubled until some draw fails (halved while all fail), then the
bracket [Ts_pass, Ts_fail] of "all draws pass" is bisected geometrically until
Ts_fail/Ts_pass ≤ 1 + ``rtol``.  ``max_sample_period`` is the last all-pass period.  Per draw,
``per_draw_lower[i]`` is the largest tried period at which draw i passed with every smaller tried
period also passing, ``per_draw_upper[i]`` the smallest tried period at which it failed (``inf``
if none): a bracket of that draw's own limit on the tried periods.  At each tried period the
fraction of passing draws gets an exact Clopper–Pearson 95 % interval
(:func:`smcjax.studies.stats.clopper_pearson`), and max_i max|e_i| is summarised (q50, q99, max
over draws; a diverged draw counts as ``inf``).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable

import numpy as np

from smcjax.batch import simulate_batch
from smcjax.batch.sampled import simulate_sampled_batch_from_params
from smcjax.closedloop.implementation import Implementation
from smcjax.control.controllers import Controller
from smcjax.errors import ConfigError
from smcjax.studies.stats import clopper_pearson

#: the criterion's default factor on the continuous max|e|
DEFAULT_FACTOR = 2.0
#: the default relative width of the final bracket
DEFAULT_RTOL = 0.02
#: the default first period tried (s)
DEFAULT_START = 1e-4


@dataclasses.dataclass
class SampleRateResult:
    """What :func:`find_max_sample_period` found (``to_dict`` is ``sample_rate.json``'s core)."""

    max_sample_period: float | None  # s; None when no tried period passed for every draw
    first_failing_period: float | None  # s; the smallest tried period at which some draw failed
    per_draw_lower: np.ndarray
    per_draw_upper: np.ndarray
    continuous_max_abs_error: np.ndarray  # (draws, n)
    tried: list[dict]
    criterion: dict
    evaluations: int
    wall_time_s: float

    def to_dict(self) -> dict:
        def plain(x):
            return [None if not math.isfinite(v) else float(v) for v in np.ravel(x)]

        return {
            "max_sample_period": self.max_sample_period,
            "first_failing_period": self.first_failing_period,
            "max_sample_rate_hz": None if not self.max_sample_period else 1.0 / self.max_sample_period,
            "criterion": self.criterion,
            "per_draw": {"lower": plain(self.per_draw_lower), "upper": plain(self.per_draw_upper),
                         "note": "per draw: the largest tried period passing (with every smaller tried one) and "
                                 "the smallest tried period failing (null: none failed)"},
            "continuous_max_abs_error": np.asarray(self.continuous_max_abs_error).tolist(),
            "tried": self.tried,
            "evaluations": self.evaluations,
            "wall_time_s": self.wall_time_s,
        }


def _quantiles(x: np.ndarray) -> dict:
    x = np.asarray(x, float)
    finite = np.where(np.isfinite(x), x, np.inf)
    return {"q50": float(np.quantile(finite, 0.5, method="higher")),
            "q99": float(np.quantile(finite, 0.99, method="higher")), "max": float(np.max(finite))}


def evaluate_period(build, params, controller: Controller, implementation: Implementation, continuous: np.ndarray,
                    *, factor: float, t1: float, dt: float, solver=None, chunk_size=None) -> dict:
    """One tried period: per-draw pass flags, max|e| and the Clopper–Pearson interval of the pass fraction."""
    t = time.perf_counter()
    r = simulate_sampled_batch_from_params(build, params, controller, implementation, t1=t1, dt=dt, solver=solver,
                                           chunk_size=chunk_size)
    err = np.asarray(r.metrics.max_abs_error, float)
    diverged = np.asarray(r.diverged, bool)
    ok = ~diverged & np.all(np.isfinite(err), axis=1) & np.all(err <= factor * continuous, axis=1)
    peak = np.where(diverged | ~np.all(np.isfinite(err), axis=1), np.inf, np.max(err, axis=1))
    k, n = int(ok.sum()), int(ok.size)
    lo, hi = clopper_pearson(k, n)
    return {"sample_period": implementation.sample_period, "passed": k, "draws": n, "fraction": k / n,
            "ci95": [lo, hi], "diverged": int(diverged.sum()),
            "max_abs_error": _quantiles(peak),
            "saturation_fraction_any_max": float(np.max(np.asarray(r.saturation_fraction_any))),
            "wall_time_s": time.perf_counter() - t, "_ok": ok}


def continuous_errors(build, params, controller: Controller, **simulate_kwargs) -> np.ndarray:
    """Per-draw continuous max|e_i| (draws, n); a diverged continuous draw is an error."""
    r = simulate_batch(build, params, controller, **simulate_kwargs)
    err = np.asarray(r.metrics.max_abs_error, float)
    bad = np.flatnonzero(np.asarray(r.diverged))
    if bad.size:
        raise ConfigError(f"sample-rate: the continuous loop diverges for draw(s) {bad[:10].tolist()}; the "
                          "criterion compares with the continuous max|e|, so it needs a working continuous loop")
    return err


def find_max_sample_period(
    build: Callable,
    params,
    controller: Controller,
    *,
    t1: float,
    dt: float = 1e-4,
    solver=None,
    continuous_kwargs: dict | None = None,
    implementation: Implementation | None = None,
    factor: float = DEFAULT_FACTOR,
    start: float = DEFAULT_START,
    rtol: float = DEFAULT_RTOL,
    max_evaluations: int = 30,
    max_period: float | None = None,
    chunk_size: int | None = None,
    progress: Callable[[dict], None] | None = None,
) -> SampleRateResult:
    """The largest all-pass sample period over the draws ``build(params[i])`` (see the module docstring).

    ``implementation``: the other digital settings (delay, noise, limits) kept at every tried period
    (default: none); ``continuous_kwargs``: :func:`smcjax.batch.simulate_batch` keywords of the
    continuous reference (default ``t1``, ``dt``, ``solver``); ``dt``: the sampled loop's largest
    sub-step; ``max_period``: stop doubling there (default ``t1``); ``progress``: called with
    each tried period's record.
    """
    for name, v, ok in (("factor", factor, factor >= 1), ("start", start, start > 0), ("rtol", rtol, rtol > 0),
                        ("max_evaluations", max_evaluations, max_evaluations >= 2)):
        if not (isinstance(v, (int, float)) and math.isfinite(v) and ok):
            raise ConfigError(f"sample-rate: {name} = {v!r} is out of range (factor >= 1; start, rtol > 0; "
                              "max_evaluations >= 2)")
    t_start = time.perf_counter()
    base = implementation if implementation is not None else Implementation(start)
    top = float(t1) if max_period is None else float(max_period)
    ckw = continuous_kwargs if continuous_kwargs is not None else dict(t1=t1, dt=dt, solver=solver)
    cont = continuous_errors(build, params, controller, **ckw)
    tried: list[dict] = []

    def run(ts: float) -> bool:
        rec = evaluate_period(build, params, controller, base.with_sample_period(ts), cont, factor=factor, t1=t1,
                              dt=dt, solver=solver, chunk_size=chunk_size)
        tried.append(rec)
        if progress is not None:
            progress({k: v for k, v in rec.items() if not k.startswith("_")})
        return rec["passed"] == rec["draws"]

    lo = hi = None
    ts = float(start)
    if run(ts):
        lo = ts
        while len(tried) < max_evaluations and ts * 2 <= top:
            ts *= 2
            if not run(ts):
                hi = ts
                break
            lo = ts
    else:
        hi = ts
        while len(tried) < max_evaluations and ts > 1e-7:
            ts /= 2
            if run(ts):
                lo = ts
                break
            hi = ts
    while lo is not None and hi is not None and hi / lo > 1 + rtol and len(tried) < max_evaluations:
        mid = math.sqrt(lo * hi)
        if run(mid):
            lo = mid
        else:
            hi = mid
    return _result(lo, hi, tried, cont, factor, rtol, t1, dt, t_start)


def _result(lo, hi, tried, cont, factor, rtol, t1, dt, t_start) -> SampleRateResult:
    order = sorted(tried, key=lambda r: r["sample_period"])
    n = cont.shape[0]
    lower, upper = np.zeros(n), np.full(n, np.inf)
    alive = np.ones(n, bool)
    for rec in order:
        ok = rec["_ok"]
        upper = np.where(~ok & np.isinf(upper), rec["sample_period"], upper)
        alive &= ok
        lower = np.where(alive, rec["sample_period"], lower)
    criterion = {"factor": factor, "rule": "not diverged and max|e_i| <= factor * continuous max|e_i| for every "
                                           "coordinate i, for every draw", "t1": t1, "sub_step": dt,
                 "bisection_rtol": rtol}
    records = [{k: v for k, v in r.items() if not k.startswith("_")} for r in order]
    return SampleRateResult(max_sample_period=lo, first_failing_period=hi, per_draw_lower=lower,
                            per_draw_upper=upper, continuous_max_abs_error=cont, tried=records,
                            criterion=criterion, evaluations=len(tried), wall_time_s=time.perf_counter() - t_start)


__all__ = ["DEFAULT_FACTOR", "DEFAULT_RTOL", "DEFAULT_START", "SampleRateResult", "continuous_errors",
           "evaluate_period", "find_max_sample_period"]
