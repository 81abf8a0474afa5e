"""Tune, then judge on held-out draws: the workflow behind ``smcjax tune`` and ``studies/tuning.py``.

:func:`tune_and_evaluate` runs :func:`smcjax.studies.tune.tune` on training draws (seed ``seed``), then
simulates the *initial* (paper) gains and the tuned gains on held-out draws (seed
``heldout_seed``, by default on the paper's full horizon and integrator) and writes into ``out``:

* ``tuning.json``: settings, initial and tuned gains, the ``smcjax run``/``smcjax sweep`` command
  lines that reuse them, the loss curve, seconds per optimisation step, peak memory, the training
  engine (``training.engine``: the batch kernel or diffrax, the integrator, reverse or forward
  mode and why, :func:`smcjax.batch.dispatch.plan_gradients`), and before/after metrics on the
  held-out draws (per draw and reduced; simulated on the diffrax path, which saves e(t));
* with ``figures``: ``loss_curve.png``, ``error_bands.png`` (min–max band of e_i(t) over
  held-out draws).

With ``robust="worst-case"`` (min–max tuning), ``tuning.json`` also holds ``robust`` (the box, each
outer step's adversarial points and their max_t ‖e‖∞) and ``heldout.worst_case``: a *fresh*
:func:`~smcjax.studies.worst_case_search.worst_case` search (seed ``heldout_seed``, the held-out
set-up) for the initial and for the tuned gains.
"""

from __future__ import annotations

import concurrent.futures
import os
import time
from collections.abc import Callable, Mapping

import jax.numpy as jnp
import numpy as np

from smcjax._io import write_json
from smcjax.closedloop.settings import SolverSettings
from smcjax.errors import ConfigError
from smcjax.studies.tune.training import (
    LOSS_TERMS,
    ROBUST_METRIC,
    LossSpec,
    TuningResult,
    combine_loss,
    evaluate,
    gains_command,
    reduce_draws,
    sample_draws,
    tune,
)
from smcjax.studies.worst_case_search.search import worst_case
from smcjax.systems import resolve_system
from smcjax.systems.actuator_limits import CONTINUOUS, implementation_for


def heldout_settings(example, t1=None, dt=None, rtol=None, atol=None, solver=None,
                     max_steps=None) -> SolverSettings:
    """The held-out set-up: the paper example's (horizon, step or tolerances) unless overridden.

    :meth:`SolverSettings.resolve`: the example's stepping is used only when none of
    ``dt``/``rtol``/``atol`` is given; ``rtol`` without ``atol`` (or the reverse), zero or
    negative values are a :class:`~smcjax.errors.ConfigError` naming the option.
    """
    return SolverSettings.resolve(example, t1=t1, dt=dt, rtol=rtol, atol=atol, solver=solver,
                                  max_steps=max_steps)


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


def _progress(log) -> Callable[[int, dict], None]:
    """The per-step callback of :func:`tune`: one log line per optimisation step."""
    def progress(step, rec):
        log(f"step {step:3d}  loss {rec['loss']:.6g}  objective {rec['objective']:.6g}  "
            f"effort/ref {rec['effort_ratio']:.4f}  "
            + "  ".join(f"{k}={v:.5g}" for k, v in rec["gains"].items() if np.ndim(v) == 0)
            + ("" if rec["accepted"] else "  (rejected: non-finite, lr halved)"))
    return progress


def _heldout_run(ex, name: str, gains: Mapping, draws, sim: SolverSettings, ts: np.ndarray,
                 implementation=None) -> tuple[dict, object, float]:
    """One gain set on the held-out ``draws``: (per-draw terms, result, wall seconds incl. any compile)."""
    t0 = time.perf_counter()
    terms, r = evaluate(ex, name, gains, draws, save_ts=ts, implementation=implementation, **sim.simulate_kwargs())
    return terms, r, time.perf_counter() - t0


def _evaluate_heldout(ex, name: str, candidates: Mapping[str, Mapping], draws, sim: SolverSettings,
                      ts: np.ndarray, spec: LossSpec, log, implementation=None,
                      ran: Mapping[str, tuple] | None = None) -> tuple[dict, dict]:
    """Simulate each gain set of ``candidates`` on the held-out ``draws``: (evaluations, scales).

    The loss is normalised by the *first* candidate's held-out means (the initial gains score 1);
    when some of its draws diverged (e.g. the paper's gains at a sample rate they cannot take), by
    the first candidate without a diverged draw (``scales_from`` says which).  ``ran``: label ->
    (gains, :func:`_heldout_run` result) of candidates already simulated (the overlapped initial row).
    """
    evals, runs = {}, {}
    for label, gains in candidates.items():
        done = (ran or {}).get(label)
        runs[label] = (done[1] if done is not None and done[0] == gains  # else: simulated for other gains
                       else _heldout_run(ex, name, gains, draws, sim, ts, implementation))
    ok = [label for label, (terms, r, _) in runs.items() if not np.any(np.asarray(r.diverged))
          and all(np.all(np.isfinite(np.asarray(v))) for v in terms.values())]
    scales_from = ok[0] if ok else next(iter(runs))
    scales = {k: float(np.mean(v)) for k, v in runs[scales_from][0].items()}
    for label, (terms, r, wall) in runs.items():
        diverged = np.asarray(r.diverged)
        evals[label] = {
            "gains": candidates[label], "wall_s": wall, "diverged_draws": int(diverged.sum()),
            "metrics": _summary(terms, spec, scales), "scales_from": scales_from,
            "per_coordinate_mean": {
                f: np.mean(np.asarray(getattr(r.metrics, f)), axis=0).tolist()
                for f in LOSS_TERMS.values()},
            "e": None if r.trajectory is None else np.asarray(r.trajectory.e),
        }
        m = evals[label]["metrics"]
        log(f"held-out {label:8s}: loss {m['loss']:.6g}  ise mean {m['ise']['mean']:.4g}  "
            f"effort mean {m['effort']['mean']:.4g}  max_error max {m['max_error']['max']:.4g}  "
            f"({wall:.1f} s, {int(diverged.sum())} diverged)")
    return evals, scales


def _fresh_worst_case(ex, name: str, candidates: Mapping[str, Mapping], sim: SolverSettings, *, seed: int,
                      sweep_draws: int, starts: int, steps: int, log, implementation=None) -> dict:
    """A fresh worst-case search of max_t ‖e‖∞ (seed ``seed``, set-up ``sim``) for each gain set;
    ``implementation``: the digital implementation the gains were tuned for (the sampled loop)."""
    out = {}
    for label, gains in candidates.items():
        r = worst_case(ex, name, gains, metric=ROBUST_METRIC, seed=seed, starts=starts, steps=steps,
                       sweep_draws=sweep_draws, settings=sim,
                       implementation=CONTINUOUS if implementation is None else implementation)
        w, ref = r.report["worst"], r.report.get("reference")
        out[label] = {"value": w["value"], "params": w["params"], "location": w["location"],
                      "source": w["source"], "diverged": w["diverged"],
                      "reference_value": None if not ref else ref["value"],
                      "simulations": r.report["simulations"]["total"]}
        log(f"fresh worst case {label:8s}: max_t ||e||_inf {w['value']:.6g} at {w['params']} ({w['location']})")
    out["settings"] = {"metric": ROBUST_METRIC, "seed": seed, "sweep_draws": sweep_draws, "starts": starts,
                       "steps": steps, "sim": sim.to_dict(),
                       "implementation": None if implementation is None else implementation.to_dict()}
    return out


def implementation_flags(record: Mapping) -> str:
    """The ``smcjax run`` options of an :meth:`Implementation.to_dict` record (`` --sample-period ...``)."""
    def text(v):
        return ",".join(f"{x:g}" for x in v) if isinstance(v, list) else f"{v:g}"

    if record.get("force_limit_source") == "model":  # smcjax run applies the model's actuator limits itself
        record = {**record, "force_limit": None}

    out = f" --sample-period {record['sample_period']:g}"
    if record.get("delay"):
        out += f" --delay {text(record['delay'])}"
    for key, sigma in (record.get("noise") or {}).items():
        if sigma is not None:
            out += f" --noise {key}={text(sigma)}" if not isinstance(sigma, list) else "".join(
                f" --noise {key}[{i}]={x:g}" for i, x in enumerate(sigma) if x)
    if record.get("seed"):
        out += f" --noise-seed {record['seed']}"
    if record.get("velocity", "measured") != "measured":
        out += f" --velocity {record['velocity']}"
    for key in ("quantization", "force_limit", "rate_limit"):
        if record.get(key) is not None:
            out += f" --{key.replace('_', '-')} {text(record[key])}"
    if record.get("anti_windup", "none") != "none":
        out += f" --anti-windup {record['anti_windup']}"
    return out


def _plain(v):
    """A gain as a float, or a list of floats (a per-coordinate gain)."""
    arr = np.asarray(v, dtype=float)
    return float(arr) if arr.ndim == 0 else arr.tolist()


def _tuning_report(ex, name: str, res: TuningResult, tune_wall: float, paper: dict, heldout: dict) -> dict:
    """The ``tuning.json`` content (``heldout``: draws, seed, sim, scales, params, evaluations)."""
    # a user's system is named on the command line by the spec that reproduces it (study file, MJCF, module)
    run_cmd = gains_command(getattr(ex, "source", "") or ex.name, name, res.gains)
    impl = res.settings["engine"]["options"].get("implementation")
    if run_cmd is not None and impl is not None:  # the gains were tuned for this digital implementation
        run_cmd += implementation_flags(impl)
    elif run_cmd is not None and implementation_for(ex, None) is not None:  # tuned with --continuous
        run_cmd += " --continuous"
    sweep_cmd = None if run_cmd is None else (
        run_cmd.replace("smcjax run", "smcjax sweep", 1) + f" --draws 1000 --seed {heldout['seed']}")
    return {
        "system": ex.name, "controller": name, "tuned": list(res.tuned),
        "initial_gains": paper, "given_gains": res.settings.get("given_gains", paper),
        "moved_initial_gains": res.settings.get("moved_initial_gains", {}), "gains": res.gains,
        "run_command": run_cmd, "sweep_command": sweep_cmd,
        "training": {**res.settings, "scales": res.scales, "wall_s": tune_wall,
                     "seconds_per_step": res.seconds_per_step,
                     "compile_seconds": res.compile_seconds, "peak_rss_mb": res.peak_rss_mb,
                     "xla_temp_mb": res.xla_temp_mb},
        "loss_curve": [{k: h[k] for k in ("step", "loss", "objective", "effort_ratio", "penalty",
                                          "accepted", "diverged_draws", "gains")}
                       for h in res.history],
        "heldout": heldout,
        "coordinates": list(ex.coordinates), "unit": ex.unit,
        **({} if res.robust is None else {"robust": res.robust}),
    }


def tune_and_evaluate(system, controller_name: str | None = None, *, out: str,
                      draws: int = 8, heldout_draws: int = 16, seed: int = 0,
                      heldout_seed: int | None = None, heldout_sim: Mapping | None = None,
                      band_points: int = 401, log=print, figures: Callable | None = None,
                      overlap: bool = True, **tune_kwargs) -> dict:
    """Tune on ``draws`` draws, evaluate initial vs tuned gains on held-out draws, write ``out``.

    ``heldout_sim``: keyword arguments of :func:`heldout_settings` (``t1``, ``dt``, ``rtol``,
    ``atol``, ``solver``, ``max_steps``), checked before training starts.  The held-out loss is
    normalised by the initial gains' *held-out* means (the horizon may differ from training), so
    the initial gains score objective 1 and effort ratio 1 there; the raw terms are reported too.
    ``figures(report, ts, e_initial, e_tuned, out) -> [paths]`` draws the figures (the command
    line passes :func:`smcjax.plots.tuning.save_tuning_figures`).  ``robust="worst-case"`` (a
    :func:`tune` keyword) adds a fresh worst-case search on the held-out set-up (module docstring).
    ``overlap``: simulate the initial gains on the held-out draws in a second thread while training
    compiles and runs (the same numbers: the same programs; training's trace and lowering are Python on
    one core, so the held-out program's compile fills the other; measured on 2 cores, empty compile cache:
    ``smcjax tune tests/models/arm4.toml --draws 2 --steps 3 --t1 0.1`` 3 min 10 s → 2 min 47 s, peak RSS
    2.35 → 3.66 GB; ``smcjax tune triple-pendulum --steps 2 --draws 2 --heldout-draws 1 --heldout-t1 0.01``
    63.1 → 54.4 s; ``smcjax tune --no-overlap`` runs them one after the other).
    """
    ex = resolve_system(system) if isinstance(system, str) else system
    name = controller_name or ex.default_controller
    implementation = implementation_for(ex, tune_kwargs.get("implementation"))  # + the model's actuator limits
    tune_kwargs["implementation"] = CONTINUOUS if implementation is None else implementation
    heldout_seed = seed + 1000 if heldout_seed is None else heldout_seed
    if heldout_seed == seed:
        raise ConfigError("tune: the held-out seed must differ from the training seed")
    sim = heldout_settings(ex, **(heldout_sim or {}))
    hd = sample_draws(ex, heldout_draws, heldout_seed, tune_kwargs.get("spread"))
    os.makedirs(out, exist_ok=True)

    ts = np.linspace(ex.problem().t0, sim.t1, band_points)
    # the held-out "initial" row is the point training started from (the system's gains with the initial_gains
    # overrides, after GainParametrisation.theta's moves such as eta = 0 -> 1e-3), so steps=0 gives tuned == initial;
    # with overlap, it is simulated (its program compiled) in a second thread while training compiles and runs
    # (started once tune has checked its options, so a bad option is refused at once)
    ran, started = {}, {}
    pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="smcjax-heldout") if overlap else None

    def start_heldout(start_gains):
        started["gains"] = {k: _plain(v) for k, v in start_gains.items()}
        started["run"] = pool.submit(_heldout_run, ex, name, started["gains"], hd, sim, ts, implementation)

    try:
        t0 = time.perf_counter()
        res = tune(ex, name, draws=draws, seed=seed, callback=_progress(log), log=log,
                   before_compile=start_heldout if overlap else None, **tune_kwargs)
        tune_wall = time.perf_counter() - t0
        paper = {k: _plain(v) for k, v in res.initial_gains.items()}
        if started:
            ran["initial"] = (started["gains"], started["run"].result())
    finally:
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)

    spec = LossSpec(**res.settings["loss"])
    evals, scales = _evaluate_heldout(ex, name, {"initial": paper, "tuned": res.gains}, hd, sim, ts, spec, log,
                                      implementation, ran=ran)
    heldout = {"draws": heldout_draws, "seed": heldout_seed, "sim": sim.to_dict(), "scales": scales,
               "params": {k: np.asarray(v).tolist() for k, v in hd.items()},
               **{k: {kk: vv for kk, vv in v.items() if kk != "e"} for k, v in evals.items()}}
    if res.robust is not None:
        heldout["worst_case"] = _fresh_worst_case(
            ex, name, {"initial": paper, "tuned": res.gains}, sim, seed=heldout_seed, sweep_draws=heldout_draws,
            starts=res.robust["inner_starts"], steps=res.robust["inner_steps"], log=log,
            implementation=implementation)
    report = _tuning_report(ex, name, res, tune_wall, paper, heldout)
    write_json(os.path.join(out, "tuning.json"), report)
    files = [os.path.join(out, "tuning.json")]
    if figures is not None:
        files += list(figures(report, ts, evals["initial"]["e"], evals["tuned"]["e"], out))
    report["files"] = files
    return report


__all__ = ["heldout_settings", "tune_and_evaluate"]
