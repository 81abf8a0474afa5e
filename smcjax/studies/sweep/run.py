"""Monte-Carlo robustness sweeps: many uncertain actual systems, one controller, chunked and sharded.

``run_sweep(example, controller, gains, draws=N, spread={...})`` draws N actual parameter sets
around the nominal ones (:mod:`smcjax.studies.uncertainty`), simulates each closed loop (nominal
Eq. (13) + actual Eq. (16) with u of Eqs. (30)/(34)/(42)/(57) ...) with
:func:`smcjax.batch.simulate_batch`, and records per draw the metrics of ``smcjax run``, the
diverged / non-finite flags, the solver status and step count, and the paper's assumptions
(Eqs. (21), (27), (29), (41); :mod:`smcjax.studies.sweep.summary`).

One job per module:

* :mod:`~smcjax.studies.sweep.config`: validation, the
  :class:`~smcjax.closedloop.settings.SolverSettings`, the chunk layout (N draws in ⌈N/K⌉ equal
  chunks, each padded only to a multiple of LANES × devices) and the configuration hash;
* :mod:`~smcjax.studies.sweep.store`: ``out/sweep.json``, the chunk files (atomic, each carrying
  the configuration hash, its index and a checksum) and what ``resume=True`` may reuse;
* :mod:`~smcjax.studies.sweep.evaluate`: the compiled, ``shard_map``-ped chunk over this process's
  ``jax.local_devices()`` (kept in a program cache) and the chunk loop with its progress bar;
* :mod:`~smcjax.studies.sweep.summary`: assumption flags, metadata and ``summary.json``;
* :mod:`~smcjax.studies.sweep.distributed`: chunks as tasks on a Dask cluster (``client=``).

Results: ``out/results.npz`` (NumPy arrays + the metadata as JSON), ``out/metadata.json`` and
``out/summary.json`` (:mod:`smcjax.studies.stats`).

Beyond one machine: ``shard=(K, N)`` computes only the chunks c ≡ K (mod N) into a shared
``out`` (one SLURM array task each; no results from a shard) and :func:`merge_sweep` assembles the
results once every chunk is there; or ``client=`` a ``distributed.Client`` runs every chunk as a
Dask task (:mod:`~smcjax.studies.sweep.distributed`).  One SPMD program over several ``jax.distributed``
processes is not supported (every chunk would be a collective that the slowest host gates and one
lost process stops): :func:`run_sweep` refuses it unless each process is a shard.
"""

from __future__ import annotations

import os
import platform
import sys
from collections.abc import Mapping

import jax
import numpy as np

from smcjax.closedloop.settings import SolverSettings
from smcjax.errors import ConfigError
from smcjax.studies.sweep.config import FORMAT as FORMAT
from smcjax.studies.sweep.config import LANES as LANES
from smcjax.studies.sweep.config import ChunkLayout as ChunkLayout
from smcjax.studies.sweep.config import SweepSetup, check_shard, check_tolerances, make_setup, setup_from_config
from smcjax.studies.sweep.distributed import DEFAULT_RETRIES, compute_trajectories_dask, evaluate_chunks_dask
from smcjax.studies.sweep.evaluate import CHUNK_KEYS as CHUNK_KEYS
from smcjax.studies.sweep.evaluate import CPU_SHARD_WARN as CPU_SHARD_WARN
from smcjax.studies.sweep.evaluate import ChunkEvaluator as ChunkEvaluator
from smcjax.studies.sweep.evaluate import ChunkRun, chunk_keys, compute_trajectories, evaluate_chunks, trajectory_draws
from smcjax.studies.sweep.evaluate import shard_chunks as shard_chunks
from smcjax.studies.sweep.evaluate import use_cpu_devices as use_cpu_devices
from smcjax.studies.sweep.store import CONFIG_FILE, IncompleteSweepError, SweepStore, chunk_ranges, read_config
from smcjax.studies.sweep.store import SweepResult as SweepResult
from smcjax.studies.sweep.store import load_results as load_results
from smcjax.studies.sweep.summary import DIAGONAL_TOL as DIAGONAL_TOL
from smcjax.studies.sweep.summary import EXTRA_INFO as EXTRA_INFO
from smcjax.studies.sweep.summary import assumption_flags as assumption_flags
from smcjax.studies.sweep.summary import package_versions as package_versions
from smcjax.studies.sweep.summary import print_summary as print_summary
from smcjax.studies.sweep.summary import summarize_sweep as summarize_sweep
from smcjax.studies.sweep.summary import sweep_metadata


def run_sweep(
    example,
    controller: str | None = None,
    gains: Mapping[str, float] | None = None,
    *,
    draws: int | None = None,
    spread: Mapping[str, float] | None = None,
    dist: str = "uniform",
    seed: int = 0,
    fixed: Mapping[str, float] | None = None,
    params: Mapping[str, np.ndarray] | None = None,
    chunk: int = 1000,
    t1: float | None = None,
    dt: float | None = None,
    rtol: float | None = None,
    atol: float | None = None,
    solver=None,
    max_steps: int | None = None,
    method: str | None = None,
    trajectories: int = 0,
    traj_points: int = 201,
    tolerances: Mapping[str, float] | None = None,
    out: str | None = None,
    resume: bool = False,
    max_chunks: int | None = None,
    progress: bool = True,
    settings: SolverSettings | None = None,
    shard: tuple[int, int] | str | None = None,
    client=None,
    retries: int = DEFAULT_RETRIES,
    implementation=None,
    backend: str | None = None,
) -> SweepResult:
    """Simulate ``draws`` uncertain actual systems of a paper ``example`` with one controller.

    * ``controller``/``gains``: a CLI controller name and gain overrides (default: the example's
      controller and the paper's gains, as ``smcjax run``).
    * ``spread``: parameter -> fraction (default :data:`~smcjax.studies.uncertainty.DEFAULT_SPREADS`),
      ``dist`` ``"uniform"`` or ``"normal"``; draws are centred on the nominal parameters, moved
      by ``fixed`` (which also pins parameters without a spread).  Or give explicit ``params``.
    * ``chunk``: at most that many draws per compiled chunk (:class:`ChunkLayout`).
    * ``t1``, ``dt``, ``rtol``, ``atol``, ``solver``, ``max_steps``: as ``smcjax run``
      (:meth:`SolverSettings.resolve`); or one ``settings``.
    * ``trajectories``: save e(t), u(t) at ``traj_points`` times for the first that many draws.
    * ``out``: folder for chunks and results; ``resume`` reuses its finished, verified chunks;
      ``max_chunks`` stops after computing that many new chunks (``complete=False``).
    * ``shard=(K, N)`` (or ``"K/N"``): compute only the chunks c ≡ K (mod N) into the shared
      ``out`` on this process's devices, reusing this shard's verified chunks; the first shard
      creates ``sweep.json``, the others must match it.  No results: :func:`merge_sweep` assembles
      them.  Shard 0 also computes the saved trajectories.  Returns ``complete=False``.
    * ``implementation``: a digital :class:`~smcjax.closedloop.implementation.Implementation`
      (sample period, delay, noise, actuator limits): every draw runs the sampled-data loop, noise
      keyed by the draw's index (chunking never changes it); ``saturation_fraction_any`` per draw.
    * ``client``: a ``distributed.Client``; every chunk is a Dask task, tried ``retries`` more
      times after an error (:mod:`~smcjax.studies.sweep.distributed`).
    * ``backend``: the fixed-step or adaptive kernel's loop, ``"xla"`` or ``"c"`` (generated C);
      default: C where it applies (:func:`~smcjax.batch.select_engine` with ``forward_only``: the
      fixed step and the adaptive explicit pairs), else XLA.
    """
    setup = make_setup(example, controller, gains, draws=draws, spread=spread, dist=dist, seed=seed,
                       fixed=fixed, params=params, chunk=chunk, settings=settings, method=method,
                       trajectories=trajectories, traj_points=traj_points, t1=t1, dt=dt, rtol=rtol,
                       atol=atol, solver=solver, max_steps=max_steps, implementation=implementation,
                       backend=backend)
    tolerances = check_tolerances(tolerances)
    shard = _check_engine(shard, client, out)
    store = SweepStore.open(out, setup.config, setup.config_sha256, resume=resume, join=shard is not None)
    if progress:
        e = setup.engine.to_dict()
        print(f"sweep {setup.example.name}/{setup.controller_name}: engine {e['engine']} {e['method']} "
              f"({setup.engine_reason})", file=sys.stderr, flush=True)
    if client is not None:
        run = evaluate_chunks_dask(setup, store, client, max_chunks=max_chunks, progress=progress, retries=retries)
    else:
        run = evaluate_chunks(setup, store, max_chunks=max_chunks, progress=progress, shard=shard)
    if shard is not None:
        return _finish_shard(setup, store, run, shard)
    arrays = _with_flags(setup, run.arrays())
    metadata = sweep_metadata(setup, arrays, complete=run.complete, timing=run.timing,
                              resume=store.resume_info())
    if not run.complete:
        return SweepResult(arrays, metadata, None, None, out, complete=False)
    traj = None
    if setup.trajectories:
        traj = (compute_trajectories(setup, store) if client is None
                else compute_trajectories_dask(setup, store, client, retries=retries))
    summary = summarize_sweep(arrays, metadata, tolerances)
    store.save_results(arrays, metadata, summary)
    return SweepResult(arrays, metadata, summary, traj, out, complete=True)


def _check_engine(shard, client, out) -> tuple[int, int] | None:
    """The shard as ``(K, N)``; refuse combinations that cannot work, before any computation."""
    shard = check_shard(shard)
    if shard is not None and client is not None:
        raise ConfigError("give either --shard K/N or a Dask cluster (--scheduler / --dask-workers), not both")
    if shard is not None and out is None:
        raise ConfigError("--shard needs --out: the shards meet in one folder")
    if shard is None and client is None and jax.process_count() > 1:
        raise ConfigError(
            f"this is one of {jax.process_count()} jax.distributed processes: a sweep does not run as one SPMD "
            f"program over several processes (each chunk would wait for the slowest host; one lost process "
            f"stops all). Run each process as a shard, shard=(jax.process_index(), jax.process_count()) / "
            f"--shard K/N, then merge_sweep / smcjax merge; or use a Dask cluster")
    return shard


def _with_flags(setup: SweepSetup, arrays: dict) -> dict:
    if arrays:
        arrays.update(assumption_flags(arrays, setup.controller_name, setup.gains))
    return arrays


def _finish_shard(setup: SweepSetup, store: SweepStore, run: ChunkRun, shard: tuple[int, int]) -> SweepResult:
    """Shard 0 adds the trajectories; every shard records what it did in ``shards/``."""
    mine = shard_chunks(setup.layout.n_chunks, shard)
    traj = None
    if run.complete and shard[0] == 0 and setup.trajectories:
        traj = compute_trajectories(setup, store)
    arrays = _with_flags(setup, run.arrays())
    metadata = sweep_metadata(setup, arrays, complete=False, timing=run.timing, resume=store.resume_info())
    info = {"index": shard[0], "count": shard[1], "chunks": mine,
            "chunks_present": [c for c in mine if run.chunks[c] is not None], "complete": run.complete,
            "trajectories": traj is not None}
    metadata["shard"] = info
    store.save_shard_record(shard, {"config_sha256": setup.config_sha256, "shard": info,
                                    "host": platform.node(), "pid": os.getpid(), "timing": run.timing,
                                    "resume": store.resume_info()})
    return SweepResult(arrays, metadata, None, traj, store.out, complete=False)


def _merged_timing(records: list[dict]) -> dict:
    """The shards' timings together: compile_s of the slowest shard, run times and counts summed."""
    ts = [r["timing"] for r in records]
    run_s = sum(t["run_s"] for t in ts)
    draws = sum(t["draws_computed"] for t in ts)
    return {
        "compile_s": max((t["compile_s"] for t in ts), default=0.0), "run_s": run_s,
        "chunks_computed": sum(t["chunks_computed"] for t in ts), "draws_computed": draws,
        "draws_per_s": draws / run_s if draws and run_s > 0 else None,
        "chunk_run_s": [x for t in ts for x in t["chunk_run_s"]],
        "devices": sorted({f"{r['host']}:{r['pid']}/{d}" for r in records for d in r["timing"]["devices"]}),
        "padded_chunk": ts[0]["padded_chunk"] if ts else None,
        "lanes_computed": sum(t["lanes_computed"] for t in ts), "executor": "shards",
        "shards": [{"shard": f"{r['shard']['index']}/{r['shard']['count']}", "host": r["host"],
                    "compile_s": r["timing"]["compile_s"], "run_s": r["timing"]["run_s"],
                    "chunks_computed": r["timing"]["chunks_computed"],
                    "program_cache": r["timing"].get("program_cache")} for r in records],
    }


def _incomplete(out: str, problems: list[tuple[int, str]], n_chunks: int, records: list[dict]) -> IncompleteSweepError:
    missing = [c for c, why in problems if why == "missing"]
    lines = [f"merge: {out} is not complete: {len(problems)} of {n_chunks} chunk(s) missing or invalid"]
    if missing:
        lines.append(f"  missing: chunk(s) {chunk_ranges(missing)}")
    lines += [f"  invalid: chunk {c}: {why}" for c, why in problems if c >= 0 and why != "missing"]
    lines += [f"  trajectories.npz: {why}" for c, why in problems if c < 0]
    for n in sorted({r["shard"]["count"] for r in records}):
        todo = sorted({c % n for c, _ in problems if c >= 0} | ({0} if any(c < 0 for c, _ in problems) else set()))
        lines.append(f"  with --shard K/{n}: run (again) shard(s) K = {', '.join(map(str, todo))}; "
                     f"each reuses the chunks it has")
    return IncompleteSweepError("\n".join(lines), problems)


def merge_sweep(out: str, tolerances: Mapping[str, float] | None = None,
                params: Mapping[str, np.ndarray] | None = None) -> SweepResult:
    """Assemble ``results.npz``, ``metadata.json``, ``summary.json`` of a sweep computed by shards.

    Every chunk file (and ``trajectories.npz`` when the sweep saves trajectories) is verified
    against ``sweep.json`` as a resume does (configuration hash, chunk index, checksum, draws);
    nothing is computed.  A missing or invalid file raises :class:`IncompleteSweepError` (a
    :class:`~smcjax.errors.ConfigError`) listing them.  ``params``: a sweep of explicit params
    needs them again.
    """
    cfg_path = os.path.join(out, CONFIG_FILE)
    if not os.path.exists(cfg_path):
        raise ConfigError(f"merge: {out} holds no {CONFIG_FILE} (not a sweep folder, or no shard has started)")
    setup = setup_from_config(read_config(cfg_path, "merge"), params)
    tolerances = check_tolerances(tolerances)
    store = SweepStore(out, setup.config_sha256, resume=False)
    layout = setup.layout
    chunks, problems = store.verify_chunks(layout.n_chunks, layout.indices, chunk_keys(setup))
    traj = None
    if setup.trajectories:
        traj, why = store.verify_trajectories(*trajectory_draws(setup))
        if why is not None:
            problems.append((-1, f"{why} (shard 0 writes it after its chunks)"))
    records = store.shard_records()
    if problems:
        raise _incomplete(out, problems, layout.n_chunks, records)
    arrays = _with_flags(setup, ChunkRun(chunks, True, {}).arrays())
    timing = _merged_timing(records)
    resume = {"resumed": False, "merged_shards": [s["shard"] for s in timing["shards"]],
              "chunks_reused": sum(r["resume"]["chunks_reused"] for r in records),
              "recomputed": [x for r in records for x in r["resume"]["recomputed"]]}
    metadata = sweep_metadata(setup, arrays, complete=True, timing=timing, resume=resume)
    summary = summarize_sweep(arrays, metadata, tolerances)
    store.save_results(arrays, metadata, summary)
    return SweepResult(arrays, metadata, summary, traj, out, complete=True)


__all__ = ["LANES", "ChunkEvaluator", "ChunkLayout", "IncompleteSweepError", "SweepResult", "assumption_flags",
           "load_results", "merge_sweep", "print_summary", "run_sweep", "shard_chunks", "summarize_sweep",
           "use_cpu_devices"]
