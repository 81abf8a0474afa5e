"""Tune, then judge on held-out draws: the workflow behind ``smcjax tune`` and ``studies/tuning.py``.

:func:`tune_and_evaluate` runs :func:`smcjax.studies.tune.tune` on training draws (seed ``seed``), then
simulates the *initial* (paper) gains and the tuned gains on held-out draws (seed
``heldout_seed``, by default on the paper's full horizon and integrator) and writes into ``out``:

* ``tuning.json``: settings, initial and tuned gains, the ``smcjax run``/``smcjax sweep`` command
  lines that reuse them, the loss curve, seconds per optimisation step, peak memory, and
  before/after metrics on the held-out draws (per draw and reduced);
* with ``figures``: ``loss_curve.png``, ``error_bands.png`` (min–max band of e_i(t) over
  held-out draws).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Mapping

import jax.numpy as jnp
import numpy as np

from smcjax._io import write_json
from smcjax.errors import ConfigError
from smcjax.studies.tune import (
    LOSS_TERMS,
    LossSpec,
    combine_loss,
    evaluate,
    gains_command,
    reduce_draws,
    sample_draws,
    tune,
)
from smcjax.systems import get_example


def heldout_settings(example, t1=None, dt=None, rtol=None, atol=None) -> dict:
    """The simulate kwargs for held-out evaluation: the paper's set-up unless overridden."""
    t1 = example.t1 if t1 is None else t1
    if rtol is not None or (dt is None and example.dt is None):
        return dict(t1=t1, dt=dt, rtol=rtol or example.rtol, atol=atol or example.atol)
    return dict(t1=t1, dt=example.dt if dt is None else dt)


def _summary(terms: Mapping[str, np.ndarray], spec: LossSpec, scales) -> dict:
    out = {}
    for k, v in terms.items():
        v = np.asarray(v)
        out[k] = {"per_draw": v.tolist(), "mean": float(np.mean(v)), "max": float(np.max(v)),
                  "cvar": float(reduce_draws(jnp.asarray(v), "cvar", spec.alpha))}
    value, aux = combine_loss({k: jnp.asarray(v) for k, v in terms.items()}, scales, spec)
    out["loss"] = float(value)
    out["objective"] = float(aux["objective"])
    out["effort_ratio"] = float(aux["effort_ratio"])
    return out


def tune_and_evaluate(system: str, controller_name: str | None = None, *, out: str,
                      draws: int = 8, heldout_draws: int = 16, seed: int = 0,
                      heldout_seed: int | None = None, heldout_sim: Mapping | None = None,
                      band_points: int = 401, log=print, figures: Callable | None = None,
                      **tune_kwargs) -> dict:
    """Tune on ``draws`` draws, evaluate initial vs tuned gains on held-out draws, write ``out``.

    The held-out loss is normalised by the initial gains' *held-out* means (the horizon may
    differ from training), so the initial gains score objective 1 and effort ratio 1 there; the
    raw terms are reported too.  ``figures(report, ts, e_initial, e_tuned, out) -> [paths]``
    draws the figures (the command line passes :func:`smcjax.plots.tuning.save_tuning_figures`).
    """

    ex = get_example(system)
    name = controller_name or ex.default_controller
    heldout_seed = seed + 1000 if heldout_seed is None else heldout_seed
    if heldout_seed == seed:
        raise ConfigError("tune: the held-out seed must differ from the training seed")
    os.makedirs(out, exist_ok=True)

    def progress(step, rec):
        log(f"step {step:3d}  loss {rec['loss']:.6g}  objective {rec['objective']:.6g}  "
            f"effort/ref {rec['effort_ratio']:.4f}  "
            + "  ".join(f"{k}={v:.5g}" for k, v in rec["gains"].items() if np.ndim(v) == 0)
            + ("" if rec["accepted"] else "  (rejected: non-finite, lr halved)"))

    t0 = time.perf_counter()
    res = tune(system, name, draws=draws, seed=seed, callback=progress, **tune_kwargs)
    tune_wall = time.perf_counter() - t0
    spec = LossSpec(**res.settings["loss"])

    sim = heldout_settings(ex, **(heldout_sim or {}))
    hd = sample_draws(ex.name, heldout_draws, heldout_seed)
    ts = np.linspace(ex.problem().t0, sim["t1"], band_points)
    paper = {k: float(v) for k, v in ex.gains.get(name, {}).items()}
    evals, scales = {}, None
    for label, gains in (("initial", paper), ("tuned", res.gains)):
        t0 = time.perf_counter()
        terms, r = evaluate(ex.name, name, gains, hd, save_ts=ts, **sim)
        wall = time.perf_counter() - t0
        diverged = np.asarray(r.diverged)
        if scales is None:
            scales = {k: float(np.mean(v)) for k, v in terms.items()}
        evals[label] = {
            "gains": gains, "wall_s": wall, "diverged_draws": int(diverged.sum()),
            "metrics": _summary(terms, spec, scales),
            "per_coordinate_mean": {
                f: np.mean(np.asarray(getattr(r.metrics, f)), axis=0).tolist()
                for f in LOSS_TERMS.values()},
            "e": np.asarray(r.trajectory.e),
        }
        log(f"held-out {label:8s}: loss {evals[label]['metrics']['loss']:.6g}  "
            f"ise mean {evals[label]['metrics']['ise']['mean']:.4g}  "
            f"effort mean {evals[label]['metrics']['effort']['mean']:.4g}  "
            f"max_error max {evals[label]['metrics']['max_error']['max']:.4g}  "
            f"({wall:.1f} s, {int(diverged.sum())} diverged)")

    run_cmd = gains_command(ex.name, name, res.gains)
    sweep_cmd = None if run_cmd is None else (
        run_cmd.replace("smcjax run", "smcjax sweep", 1) + f" --draws 1000 --seed {heldout_seed}")
    report = {
        "system": ex.name, "controller": name, "tuned": list(res.tuned),
        "initial_gains": paper, "gains": res.gains,
        "run_command": run_cmd, "sweep_command": sweep_cmd,
        "training": {**res.settings, "scales": res.scales, "wall_s": tune_wall,
                     "seconds_per_step": res.seconds_per_step,
                     "compile_seconds": res.compile_seconds, "peak_rss_mb": res.peak_rss_mb,
                     "xla_temp_mb": res.xla_temp_mb},
        "loss_curve": [{k: h[k] for k in ("step", "loss", "objective", "effort_ratio", "penalty",
                                          "accepted", "diverged_draws", "gains")}
                       for h in res.history],
        "heldout": {"draws": heldout_draws, "seed": heldout_seed, "sim": sim, "scales": scales,
                    "params": {k: np.asarray(v).tolist() for k, v in hd.items()},
                    **{k: {kk: vv for kk, vv in v.items() if kk != "e"} for k, v in evals.items()}},
        "coordinates": list(ex.coordinates), "unit": ex.unit,
    }
    write_json(os.path.join(out, "tuning.json"), report)
    files = [os.path.join(out, "tuning.json")]
    if figures is not None:
        files += list(figures(report, ts, evals["initial"]["e"], evals["tuned"]["e"], out))
    report["files"] = files
    return report
