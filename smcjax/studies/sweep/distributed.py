"""Sweeps on a Dask cluster: every chunk is a task, the driver is the single writer.

:func:`evaluate_chunks_dask` submits each chunk that a resume did not find as one task
(:func:`run_chunk_task`) with ``retries``; the driver collects the results as they complete
(:func:`distributed.as_completed`), checks that each holds its chunk's draws, saves it through
the :class:`~smcjax.studies.sweep.store.SweepStore` (atomic, checksummed, as a local sweep) and
advances its progress bar.  A worker that dies mid-chunk loses nothing: the scheduler runs the
task again elsewhere, and the file is written once, by the driver, when a result arrives.

A task carries only the sweep's ``sweep.json`` configuration (and an explicit parameter table,
if any) in a :class:`WorkerSpec`; the worker rebuilds the set-up
(:func:`~smcjax.studies.sweep.config.setup_from_config`, checked against the configuration) and
keeps it and its compiled evaluator between chunks (the per-process cache of
:func:`~smcjax.studies.sweep.evaluate.chunk_evaluator`), with float64 and JAX's persistent
compilation cache (plus the program cache) configured like the driver's.  Draw i depends only
on (seed, i) and the chunk program is the one a local sweep runs, so a Dask sweep is bitwise
the local sweep with the workers' device count.

Dask is optional (``pip install 'smcjax[dask]'``); without it :func:`import_distributed` raises a
:class:`~smcjax.errors.ConfigError` naming the extra.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import platform
import secrets

import jax
import numpy as np

from smcjax.errors import ConfigError
from smcjax.studies.sweep.config import SweepSetup, config_digest, setup_from_config
from smcjax.studies.sweep.evaluate import (
    ChunkRun,
    chunk_evaluator,
    chunk_keys,
    compute_chunk,
    compute_trajectories,
    progress_bar,
    trajectory_draws,
    use_cpu_devices,
)
from smcjax.studies.sweep.store import SweepStore

#: how often a chunk task that raised is tried again (a worker's death is rescheduled by Dask itself,
#: up to the scheduler's ``distributed.scheduler.allowed-failures``)
DEFAULT_RETRIES = 3
EXTRA = "pip install 'smcjax[dask]'"
#: task keys: ``smcjax-chunk-<c>-<config sha256[:12]>-<run token>`` (``trajectories`` for the saved e(t), u(t))
TASK_PREFIX = "smcjax-chunk"


def import_distributed():
    """The ``distributed`` module, or a :class:`ConfigError` naming the ``dask`` extra."""
    try:
        import distributed  # optional extra smcjax[dask]: only Dask sweeps need it
    except ImportError as err:
        raise ConfigError(f"--scheduler / --dask-workers need Dask's distributed scheduler, which is not "
                          f"installed ({err}); install the dask extra: {EXTRA}") from None
    return distributed


def check_scheduler(address: str) -> str:
    """``--scheduler ADDRESS`` checked before any compute: ``tcp://host:port`` (or ``host:port``, ``tls://...``,
    ``inproc://...``); a :class:`ConfigError` naming the option otherwise (not Dask's ValueError)."""
    from distributed.comm.addressing import parse_address, parse_host_port  # optional extra smcjax[dask]

    try:
        scheme, location = parse_address(str(address))
        if scheme in ("tcp", "tls", "ws", "wss"):
            parse_host_port(location)
    except (ValueError, TypeError) as err:
        raise ConfigError(f"--scheduler {address}: not a scheduler address ({err}); give tcp://HOST:PORT, e.g. "
                          f"tcp://10.0.0.5:8786") from None
    return str(address)


def check_workers(workers) -> int:
    if isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or workers < 1:
        raise ConfigError(f"--dask-workers must be an integer >= 1, got {workers!r}")
    return int(workers)


@contextlib.contextmanager
def dask_client(scheduler: str | None = None, workers: int | None = None):
    """A ``distributed.Client``: of the scheduler at ``scheduler``, or of a local cluster.

    ``workers=N``: a ``LocalCluster`` of N worker processes with one thread each (each one a
    single JAX CPU device, see :func:`worker_cpu_devices`), closed on exit.
    """
    if (scheduler is None) == (workers is None):
        raise ConfigError("give either --scheduler ADDRESS or --dask-workers N")
    if workers is not None:
        workers = check_workers(workers)
    distributed = import_distributed()
    if scheduler is not None:
        try:
            client = distributed.Client(scheduler, timeout="30s")
        except (OSError, TimeoutError, ValueError) as err:
            raise ConfigError(f"--scheduler {scheduler}: cannot connect ({err})") from None
        with client:
            yield client
        return
    with distributed.LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                                  dashboard_address=None) as cluster, distributed.Client(cluster) as client:
        yield client


def worker_cpu_devices(client) -> int | None:
    """1 for a local cluster (one JAX CPU device per single-threaded worker), else the workers' own default."""
    return 1 if isinstance(getattr(client, "cluster", None), import_distributed().LocalCluster) else None


@dataclasses.dataclass(frozen=True)
class WorkerSpec:
    """What a worker needs to compute chunks of one sweep (small and picklable)."""

    config: dict
    table: dict | None
    x64: bool
    cache_dir: str | None
    min_compile_s: float
    cpu_devices: int | None

    @classmethod
    def of(cls, setup: SweepSetup, cpu_devices: int | None = None) -> WorkerSpec:
        return cls(setup.config, setup.table, bool(jax.config.jax_enable_x64),
                   jax.config.jax_compilation_cache_dir, float(jax.config.jax_persistent_cache_min_compile_time_secs),
                   cpu_devices)


_WORKER_SETUPS: dict[str, SweepSetup] = {}
_WORKER_STATE = {"cpu_devices_set": False}


def worker_setup(spec: WorkerSpec) -> SweepSetup:
    """Configure this worker's JAX like the driver's (once) and return the sweep's set-up (cached)."""
    if spec.cpu_devices is not None and not _WORKER_STATE["cpu_devices_set"]:
        use_cpu_devices(spec.cpu_devices)
        _WORKER_STATE["cpu_devices_set"] = True
    jax.config.update("jax_enable_x64", spec.x64)
    if spec.cache_dir and not jax.config.jax_compilation_cache_dir:  # a worker's own setting wins
        jax.config.update("jax_compilation_cache_dir", spec.cache_dir)
        jax.config.update("jax_persistent_cache_min_compile_time_secs", spec.min_compile_s)
    key = config_digest(spec.config)
    if key not in _WORKER_SETUPS:
        _WORKER_SETUPS[key] = setup_from_config(spec.config, spec.table)
    return _WORKER_SETUPS[key]


def run_chunk_task(spec: WorkerSpec, c: int) -> dict:
    """Worker side: the arrays of chunk ``c`` and how they were computed (the evaluator is kept)."""
    setup = worker_setup(spec)
    ev = chunk_evaluator(setup, setup.layout.per_chunk)
    fresh = not ev.compiled
    arrays = compute_chunk(setup, ev, setup.layout.indices(c))
    return {"chunk": c, "arrays": arrays, "fresh": fresh, "compile_s": ev.compile_s if fresh else 0.0,
            "run_s": ev.last_run_s, "padded": ev.size, "program_cache": ev.program_cache,
            "worker": f"{platform.node()}:{os.getpid()}", "devices": [str(d) for d in ev.devices]}


def run_trajectories_task(spec: WorkerSpec) -> dict:
    """Worker side: the saved e(t), u(t) of draws 0..count−1 (written by the driver)."""
    setup = worker_setup(spec)
    return compute_trajectories(setup, SweepStore(None, setup.config_sha256, resume=False))


@dataclasses.dataclass
class _DaskTimer:
    chunks: int = 0
    draws: int = 0
    lanes: int = 0
    run_s: float = 0.0
    compile_s: dict = dataclasses.field(default_factory=dict)
    chunk_run_s: list = dataclasses.field(default_factory=list)
    devices: set = dataclasses.field(default_factory=set)
    program_cache: dict = dataclasses.field(default_factory=dict)
    padded: int | None = None

    def add(self, res: dict) -> None:
        w = res["worker"]
        self.padded = res["padded"]
        if res["fresh"]:
            self.compile_s[w] = res["compile_s"]
            self.program_cache[w] = res["program_cache"]
        self.chunks += 1
        self.draws += len(res["arrays"]["draw_index"])
        self.lanes += res["padded"]
        self.run_s += res["run_s"]
        self.chunk_run_s.append(res["run_s"])
        self.devices.update(f"{w}/{d}" for d in res["devices"])

    def timing(self, padded: int) -> dict:
        """As a local sweep's timing; compile_s is the slowest worker's (they compile in parallel)."""
        return {
            "compile_s": max(self.compile_s.values(), default=0.0), "run_s": self.run_s,
            "chunks_computed": self.chunks, "draws_computed": self.draws,
            "draws_per_s": (self.draws / self.run_s) if self.draws and self.run_s > 0 else None,
            "chunk_run_s": self.chunk_run_s, "devices": sorted(self.devices),
            "padded_chunk": padded if self.padded is None else self.padded,
            "lanes_computed": self.lanes, "executor": "dask", "workers_compile_s": self.compile_s,
            "program_cache": self.program_cache,
        }


def _collect(distributed, futures: dict, setup: SweepSetup, store: SweepStore, chunks: list, bar) -> _DaskTimer:
    """Save each chunk as its task completes (the driver is the only writer).

    A result is released as soon as it is saved, so that a worker lost later is not asked to
    recompute the chunks it had finished; ``futures`` keeps only the pending ones.
    """
    timer, n = _DaskTimer(), len(futures)
    for fut in distributed.as_completed(list(futures)):
        c = futures.pop(fut)
        res = fut.result()
        fut.release()
        idx = setup.layout.indices(c)
        if res["chunk"] != c or not np.array_equal(res["arrays"]["draw_index"], idx):
            raise RuntimeError(f"dask: the task of chunk {c} returned chunk {res['chunk']}'s draws")
        if chunks[c] is not None:  # cannot happen with futures; never save a chunk twice
            continue
        chunks[c] = res["arrays"]
        store.save_chunk(c, chunks[c])
        timer.add(res)
        bar.update(len(idx))
        bar.set_postfix(chunk=f"{timer.chunks}/{n}", worker=res["worker"])
    return timer


def evaluate_chunks_dask(setup: SweepSetup, store: SweepStore, client, *, max_chunks: int | None = None,
                         progress: bool = True, retries: int = DEFAULT_RETRIES) -> ChunkRun:
    """Reuse the chunks ``store`` verifies; compute the others as tasks on ``client``'s cluster.

    At most ``max_chunks`` new chunks (``complete=False`` when some are left).  Failed tasks are
    retried ``retries`` times; a chunk whose tries are exhausted raises here, after the chunks
    finished before it have been saved (so ``resume=True`` continues from them).
    """
    distributed = import_distributed()
    layout = setup.layout
    keys = chunk_keys(setup)
    chunks = [store.load_chunk(c, layout.indices(c), keys) for c in range(layout.n_chunks)]
    todo = [c for c in range(layout.n_chunks) if chunks[c] is None]
    complete = max_chunks is None or len(todo) <= max_chunks
    todo = todo if max_chunks is None else todo[:max_chunks]
    spec = WorkerSpec.of(setup, worker_cpu_devices(client))
    token = secrets.token_hex(4)
    futures = {client.submit(run_chunk_task, spec, c, key=f"{TASK_PREFIX}-{c}-{setup.config_sha256[:12]}-{token}",
                             retries=retries, pure=False): c for c in todo}
    bar = progress_bar(setup, sum(len(a["draw_index"]) for a in chunks if a is not None), progress)
    try:
        timer = _collect(distributed, futures, setup, store, chunks, bar)
    finally:
        bar.close()
        if futures:  # an error: do not leave the remaining chunks running
            client.cancel(list(futures))
    return ChunkRun(chunks, complete, timer.timing(layout.padded(1)))


def compute_trajectories_dask(setup: SweepSetup, store: SweepStore, client, *,
                              retries: int = DEFAULT_RETRIES) -> dict[str, np.ndarray]:
    """The saved e(t), u(t) (as :func:`~smcjax.studies.sweep.evaluate.compute_trajectories`), computed by a worker."""
    old = store.load_trajectories(*trajectory_draws(setup))
    if old is not None:
        return old
    spec = WorkerSpec.of(setup, worker_cpu_devices(client))
    data = client.submit(run_trajectories_task, spec, retries=retries, pure=False,
                         key=f"{TASK_PREFIX}-trajectories-{setup.config_sha256[:12]}-{secrets.token_hex(4)}").result()
    store.save_trajectories(data)
    return data


__all__ = ["DEFAULT_RETRIES", "EXTRA", "TASK_PREFIX", "WorkerSpec", "check_scheduler", "check_workers",
           "compute_trajectories_dask",
           "dask_client", "evaluate_chunks_dask", "import_distributed", "run_chunk_task", "run_trajectories_task",
           "worker_cpu_devices", "worker_setup"]
