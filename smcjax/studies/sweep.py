"""Monte-Carlo robustness sweeps: many uncertain actual systems, one controller, chunked and sharded.

``run_sweep(example, controller, gains, draws=N, spread={...})`` draws N actual parameter sets
around the nominal ones (:mod:`smcjax.studies.uncertainty`), simulates each closed loop (nominal
Eq. (13) + actual Eq. (16) with u of Eqs. (30)/(34)/(42)/(57) ...) with
:func:`smcjax.batch.simulate_batch`, and records per draw the metrics of ``smcjax run``, the
diverged / non-finite flags, the solver status and step count, and the paper's assumptions
(Eqs. (21), (27), (29), (41); :mod:`smcjax.studies.sweep_summary`).

One job per module:

* :mod:`~smcjax.studies.sweep_config`: validation, the
  :class:`~smcjax.closedloop.settings.SolverSettings`, the chunk layout (N draws in ⌈N/K⌉ equal
  chunks, each padded only to a multiple of LANES × devices) and the configuration hash;
* :mod:`~smcjax.studies.sweep_store`: ``out/sweep.json``, the chunk files (atomic, each carrying
  the configuration hash, its index and a checksum) and what ``resume=True`` may reuse;
* :mod:`~smcjax.studies.sweep_eval`: the compiled, ``shard_map``-ped chunk over all
  ``jax.devices()`` and the chunk loop with its progress bar;
* :mod:`~smcjax.studies.sweep_summary`: assumption flags, metadata and ``summary.json``.

Results: ``out/results.npz`` (NumPy arrays + the metadata as JSON), ``out/metadata.json`` and
``out/summary.json`` (:mod:`smcjax.studies.stats`).
"""

from __future__ import annotations

from collections.abc import Mapping

import jax
import numpy as np

from smcjax.closedloop.settings import SolverSettings
from smcjax.studies.sweep_config import FORMAT as FORMAT
from smcjax.studies.sweep_config import LANES as LANES
from smcjax.studies.sweep_config import ChunkLayout as ChunkLayout
from smcjax.studies.sweep_config import check_tolerances, make_setup
from smcjax.studies.sweep_eval import CHUNK_KEYS as CHUNK_KEYS
from smcjax.studies.sweep_eval import CPU_SHARD_WARN as CPU_SHARD_WARN
from smcjax.studies.sweep_eval import ChunkEvaluator as ChunkEvaluator
from smcjax.studies.sweep_eval import compute_trajectories, evaluate_chunks
from smcjax.studies.sweep_eval import use_cpu_devices as use_cpu_devices
from smcjax.studies.sweep_store import SweepResult as SweepResult
from smcjax.studies.sweep_store import SweepStore
from smcjax.studies.sweep_store import load_results as load_results
from smcjax.studies.sweep_summary import DIAGONAL_TOL as DIAGONAL_TOL
from smcjax.studies.sweep_summary import EXTRA_INFO as EXTRA_INFO
from smcjax.studies.sweep_summary import assumption_flags as assumption_flags
from smcjax.studies.sweep_summary import package_versions as package_versions
from smcjax.studies.sweep_summary import print_summary as print_summary
from smcjax.studies.sweep_summary import summarize_sweep as summarize_sweep
from smcjax.studies.sweep_summary import sweep_metadata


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
    """
    setup = make_setup(example, controller, gains, draws=draws, spread=spread, dist=dist, seed=seed,
                       fixed=fixed, params=params, chunk=chunk, settings=settings, method=method,
                       trajectories=trajectories, traj_points=traj_points, t1=t1, dt=dt, rtol=rtol,
                       atol=atol, solver=solver, max_steps=max_steps)
    tolerances = check_tolerances(tolerances)
    store = SweepStore.open(out, setup.config, setup.config_sha256, resume=resume,
                            writer=jax.process_index() == 0)
    run = evaluate_chunks(setup, store, max_chunks=max_chunks, progress=progress)
    arrays = run.arrays()
    if arrays:
        arrays.update(assumption_flags(arrays, setup.controller_name, setup.gains))
    metadata = sweep_metadata(setup, arrays, complete=run.complete, timing=run.timing,
                              resume=store.resume_info())
    if not run.complete:
        return SweepResult(arrays, metadata, None, None, out, complete=False)
    traj = compute_trajectories(setup, store) if setup.trajectories else None
    summary = summarize_sweep(arrays, metadata, tolerances)
    store.save_results(arrays, metadata, summary)
    return SweepResult(arrays, metadata, summary, traj, out, complete=True)


__all__ = ["LANES", "ChunkEvaluator", "ChunkLayout", "SweepResult", "assumption_flags", "load_results",
           "print_summary", "run_sweep", "summarize_sweep", "use_cpu_devices"]
