"""Evaluation of a sweep: one compiled, sharded computation per chunk shape, and the chunk loop.

:class:`ChunkEvaluator` integrates a chunk of draws (nominal Eq. (13) + actual Eq. (16) closed
loops, :func:`smcjax.batch.simulate_batch`) ``jax.shard_map``-ped over a 1-D
:class:`jax.sharding.Mesh` of this process's ``jax.local_devices()``: each device integrates its
own slice and nothing is reduced across draws, so a diverging draw cannot touch the others and
the result does not depend on the device count.  :func:`evaluate_chunks` runs the chunks of a
:class:`~smcjax.studies.sweep.config.ChunkLayout` (or of one shard of them) that a resume did not
find, with a progress bar, saving each one through the
:class:`~smcjax.studies.sweep.store.SweepStore` as it finishes.

**Program cache.**  JAX's persistent compilation cache keys on the lowered program, so even a
cache hit pays the trace of the closed loop (~15 s here, most of a small sweep's start-up).
:func:`chunk_evaluator` therefore also keeps the traced program, as a serialized
:func:`jax.export` artefact, in ``<jax_compilation_cache_dir>/smcjax-programs/`` keyed by
everything the trace depends on (:func:`program_key`: the evaluator key, the example's
parameters, a digest of the smcjax sources the program is traced from, the package versions,
``EQX_ON_ERROR``).  A
second run with the same set-up deserializes it (milliseconds) and compiles it, which the
persistent cache then serves.  The chunk program contains no host callbacks, so nothing in it
escapes either cache.  The trajectory program (``save_ts``) does: diffrax checks the save times
inside ``simulate``'s jit with Equinox runtime errors (host callbacks, ``EQX_ON_ERROR=nan``
avoids them), which neither ``jax.export`` nor the persistent cache can keep; it is traced and
compiled every run (program cache status ``unavailable``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib.metadata as md
import importlib.util
import json
import math
import os
import pathlib
import sys
import time
import warnings
from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from smcjax.batch import example_builder, simulate_batch
from smcjax.batch.engine import Adaptive, Diffrax, Engine, FixedStep, Sampled, engine_key, select_engine
from smcjax.closedloop.implementation import split_drawn
from smcjax.closedloop.metrics import METRIC_INFO
from smcjax.errors import ConfigError
from smcjax.studies.cache import ProgramCache, announced_compile
from smcjax.studies.sweep.config import LANES, SweepSetup
from smcjax.studies.sweep.store import SweepStore, tmp_name
from smcjax.systems import system_key, system_record

#: draws per CPU device above which a multi-device sweep warns (a stall was seen at 8192)
CPU_SHARD_WARN = 4096
CHUNK_KEYS = ("draw_index", "diverged", "divergence_reason", "nonfinite", "status", "num_steps", "mass_inv_diag_min",
              "mass_inv_diag_max", "mass_norm2", "mass_offdiag_rel", *METRIC_INFO)
#: the chunk program's input of the global draw indices (sampled loop only)
DRAW_INDEX = "__draw_index"
#: sub-folder of JAX's compilation cache folder that holds the traced chunk programs
PROGRAM_CACHE = "smcjax-programs"
#: packages whose version changes what a trace produces
TRACE_PACKAGES = ("jax", "jaxlib", "diffrax", "equinox", "lineax", "optimistix", "numpy")


def _mass_bounds(example, params, qc1, t1):
    """1/diag(M_a), the off-diagonal size of M_a and M_a itself at (q_c(t0), t0) and (q_c(t1), t1)."""
    problem = example.problem(actual=params)
    qc0, _ = problem.actual_initial_state()
    act = problem.actual
    Ms = jnp.stack([act.mass_matrix(qc0, problem.t0), act.mass_matrix(qc1, t1)])
    d = jnp.diagonal(Ms, axis1=1, axis2=2)
    inv = 1.0 / d
    off = jnp.max(jnp.abs(Ms - jax.vmap(jnp.diag)(d))) / jnp.max(jnp.abs(d))
    # ‖M_a‖₂ is taken on the host (ChunkEvaluator.__call__): a batched LAPACK SVD inside the
    # sharded program deadlocked with 2 host devices on a 2-core machine (benchmarks/README.md).
    return {"mass_inv_diag_min": jnp.min(inv, axis=0), "mass_inv_diag_max": jnp.max(inv, axis=0),
            "mass_offdiag_rel": off, "_mass_matrices": Ms}


def program_cache_dir() -> str | None:
    """``<jax_compilation_cache_dir>/smcjax-programs``, or None while JAX's persistent cache is off."""
    base = jax.config.jax_compilation_cache_dir
    return os.path.join(base, PROGRAM_CACHE) if base else None


def traced_sources() -> list[pathlib.Path]:
    """The files a chunk program may be traced from: every source file of the smcjax package (and
    the model files it ships), so moving a helper between modules can never leave a stale program."""
    root = pathlib.Path(__file__).resolve().parents[2]
    return sorted(p for p in root.rglob("*") if p.is_file() and p.suffix in (".py", ".xml", ".toml")
                  and "__pycache__" not in p.parts)


def source_digest() -> str:
    """SHA-256 over :func:`traced_sources` (relative path and bytes) as they are now."""
    root = pathlib.Path(__file__).resolve().parents[2]
    h = hashlib.sha256()
    for path in traced_sources():
        h.update(str(path.relative_to(root)).encode())
        h.update(path.read_bytes())
    return h.hexdigest()


#: the digest when this module was imported (after the modules it traces): the code this process runs
IMPORT_SOURCE_DIGEST = source_digest()


def _versions() -> dict[str, str | None]:
    out = {}
    for pkg in TRACE_PACKAGES:
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            out[pkg] = None
    return out


def program_key(setup: SweepSetup, evaluator_key: str) -> str | None:
    """The program cache's key for a chunk program, or None when it must not be cached on disk.

    Only systems known by their content qualify (:func:`~smcjax.systems.system_record`: a paper
    example, or a study file / MJCF file / module with a hash); one built in Python without a
    source could differ under the same name.
    """
    ex = setup.example
    record = system_record(ex)
    if record["kind"] == "python" or (record["kind"] != "paper" and record["sha256"] is None):
        return None
    text = json.dumps(["smcjax-program/2", evaluator_key, record, dict(ex.nominal_params), dict(ex.actual_params),
                       IMPORT_SOURCE_DIGEST, _versions(), os.environ.get("EQX_ON_ERROR"),
                       [d.device_kind for d in jax.local_devices()],
                       str(jax.config.jax_default_matmul_precision)], sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()


def _store_program(path: str, exported) -> str:
    """Write the serialized program atomically; the program-cache status."""
    if source_digest() != IMPORT_SOURCE_DIGEST:  # the key would name code this process does not run
        return "not stored (smcjax sources changed since import)"
    tmp = tmp_name(path)
    try:
        os.makedirs(os.path.dirname(path), exist_ok=True)
        with open(tmp, "wb") as f:
            f.write(exported.serialize())
        os.replace(tmp, path)
    except OSError as err:  # an unwritable cache folder costs the next run a trace, nothing else
        if os.path.exists(tmp):
            os.remove(tmp)
        return f"not stored ({err})"
    return "stored"


class ChunkEvaluator:
    """One compiled computation for a chunk of up to ``chunk`` draws, sharded over ``jax.local_devices()``.

    Every chunk is padded (with copies of its last draw) to ``size`` = n_devices × a multiple of
    :data:`LANES` ≥ ``chunk``, so all chunks of a sweep compile once and a draw's result does not
    depend on the chunk size or on the device count.  ``sim``: the
    :class:`~smcjax.batch.engine.Engine` (or a :class:`~smcjax.closedloop.settings.SolverSettings`
    / ``simulate_batch`` keywords, given to :func:`~smcjax.batch.engine.select_engine` with
    ``method``); ``save_ts`` adds e(t) and u(t) at those times (a diffrax engine).
    ``program_key``: keep the traced program in the program cache under this key
    (:func:`program_key`; None: trace every time).
    """

    def __init__(self, example, controller, sim, chunk: int, names, *, save_ts=None,
                 method: str | None = None, program_key: str | None = None, reason: str = "given"):
        if isinstance(sim, Engine):
            engine, why = sim, reason
        else:
            engine, why = select_engine(sim, example.problem(), controller,
                                        method="auto" if method is None else method, forward_only=True)
        self.devices = jax.local_devices()
        if isinstance(engine, (FixedStep, Adaptive)) and engine.backend in ("auto", "c") and save_ts is None:
            # the generated-C loop runs in a host callback that splits the draws over the cores itself;
            # JAX places every host device's callback arguments on the first CPU device, and with
            # several devices two callbacks deadlocked (W1, 1024 draws, 2 devices): one device
            self.devices = self.devices[:1]
        self.n_devices = len(self.devices)
        per_device = int(math.ceil(chunk / self.n_devices / LANES)) * LANES
        if self.n_devices > 1 and self.devices[0].platform == "cpu" and per_device > CPU_SHARD_WARN:
            warnings.warn(
                f"sweep: {per_device} draws per host device; with several CPU devices a run at "
                f"8192 draws per device stalled in benchmarks/run.py (2 devices, 2 cores). Keep "
                f"--chunk <= {CPU_SHARD_WARN * self.n_devices} or use --cpu-devices 1.",
                RuntimeWarning, stacklevel=3)
        self.size = per_device * self.n_devices
        self.names = tuple(names)
        self.mesh = Mesh(np.array(self.devices), ("draws",))
        self.sharding = NamedSharding(self.mesh, PartitionSpec("draws"))
        build = example_builder(example)
        if save_ts is not None:
            if not isinstance(engine, Diffrax):
                raise ConfigError(f"saved trajectories (save_ts) need the diffrax engine, not {engine.kind!r}")
            engine = Diffrax(engine.t1, {**engine.options, "save_ts": save_ts})
        self.engine = engine
        self.indexed = isinstance(engine, Sampled)  # the sampled loop keys its noise by the global draw index
        self.integration = {"method": engine.to_dict()["method"], "engine": engine.to_dict(), "reason": why}
        t1 = engine.t1

        def local(p):
            p = dict(p)
            index = p.pop(DRAW_INDEX) if self.indexed else None
            res = simulate_batch(build, p, controller, engine, draw_index=index)
            out = {k: getattr(res.metrics, k) for k in METRIC_INFO}
            out["diverged"] = res.diverged
            out["nonfinite"] = ~jax.vmap(lambda m: m.all_finite())(res.metrics)
            out["status"] = jnp.asarray(res.status, jnp.int32)
            reason = res.divergence_reason
            out["divergence_reason"] = (jnp.asarray(reason, jnp.int32) if reason is not None
                                        else jnp.zeros_like(out["status"]))
            out["num_steps"] = jnp.asarray(res.num_steps, jnp.int32)
            physical, _ = split_drawn(p)  # drawn implementation parameters are not the system's
            out.update(jax.vmap(lambda pi, qc: _mass_bounds(example, pi, qc, t1))(
                physical, res.final_state.qc))
            if self.indexed:
                out["saturation_fraction_any"] = res.saturation_fraction_any
            if save_ts is not None:
                out["e"] = res.trajectory.e
                out["u"] = res.trajectory.u
            return out

        spec = PartitionSpec("draws")
        self._fn = jax.jit(jax.shard_map(local, mesh=self.mesh, in_specs=spec, out_specs=spec,
                                         check_vma=False))
        self._compiled = None
        self.compile_s = 0.0
        self.last_run_s = 0.0
        self.program_key = program_key
        self.program_cache = "off"
        self.log = None  # a callable taking one line: compile start/end (evaluate_chunks sets it)

    @property
    def compiled(self) -> bool:
        return self._compiled is not None

    def _program_path(self) -> str | None:
        folder = program_cache_dir()
        if folder is None or self.program_key is None:
            return None
        if importlib.util.find_spec("flatbuffers") is None:
            self.program_cache = "unavailable (jax.export serialization needs the flatbuffers package)"
            return None
        return os.path.join(folder, f"{self.program_key}.jaxexport")

    def _compile(self, arrays):
        """Trace (or load the traced program from the program cache) and compile."""
        path = self._program_path()
        if path is None:
            return self._fn.lower(arrays).compile()
        exported = None
        if os.path.exists(path):
            try:
                with open(path, "rb") as f:
                    exported = jax.export.deserialize(bytearray(f.read()))
                self.program_cache = "hit"
            except Exception as err:  # a damaged or foreign file: trace again
                warnings.warn(f"program cache: ignoring {path} ({type(err).__name__}: {err})", RuntimeWarning,
                              stacklevel=3)
        if exported is None:
            try:
                exported = jax.export.export(self._fn)(arrays)
            except (ValueError, NotImplementedError) as err:  # e.g. a custom call jax.export refuses
                self.program_cache = f"unavailable ({type(err).__name__}: {str(err)[:200]})"
                return self._fn.lower(arrays).compile()
            self.program_cache = _store_program(path, exported)
        return jax.jit(exported.call).lower(arrays).compile()

    def __call__(self, params: Mapping[str, np.ndarray], indices=None) -> dict[str, np.ndarray]:
        """The chunk's per-draw arrays; ``indices``: the draws' global indices (default 0..k−1; the
        sampled loop's noise streams)."""
        k = len(params[self.names[0]])
        if not 0 < k <= self.size:
            raise ConfigError(f"a chunk holds 1..{self.size} draws, got {k}")
        dtype = jnp.zeros(()).astype(float).dtype  # float64 when x64 is enabled
        arrays = {}
        for name in self.names:
            v = np.asarray(params[name], dtype=dtype)
            v = np.concatenate([v, np.repeat(v[-1:], self.size - k)])
            arrays[name] = jax.make_array_from_callback((self.size,), self.sharding,
                                                        lambda idx, v=v: v[idx])
        if self.indexed:
            ix = np.arange(k) if indices is None else np.asarray(indices, np.int64)
            ix = np.concatenate([ix, np.repeat(ix[-1:], self.size - k)]).astype(np.int32)
            arrays[DRAW_INDEX] = jax.make_array_from_callback((self.size,), self.sharding, lambda idx: ix[idx])
        if self._compiled is None:
            what = (f"the sweep program ({self.engine.kind} {self.integration['method']}, {self.size} draws "
                    f"per chunk, {self.n_devices} device(s))")
            with announced_compile(self.log, what) as timing:
                self._compiled = self._compile(arrays)
            self.compile_s = timing["seconds"]
            if self.log is not None:
                self.log(f"  (program cache: {self.program_cache})")
        t = time.perf_counter()
        out = self._compiled(arrays)
        out = {name: np.asarray(v)[:k] for name, v in out.items()}
        ms = out.pop("_mass_matrices")  # (k, 2, n, n): M_a at t0 and t1
        out["mass_norm2"] = np.max(np.linalg.norm(ms, ord=2, axis=(2, 3)), axis=1)
        self.last_run_s = time.perf_counter() - t
        return out


_EVALUATORS = ProgramCache()


def chunk_evaluator(setup: SweepSetup, chunk: int, ts=None) -> ChunkEvaluator:
    """A compiled evaluator for chunks of ``chunk`` draws, reused while the set-up is unchanged (same process).

    The key holds what the compiled program depends on (the system's content, the engine; not the
    seed or the number of draws); a Dask worker process keeps its evaluators here between chunks.
    The traced program goes to the program cache (:func:`program_key`) when JAX's persistent cache is on.
    """
    engine = setup.engine if ts is None else setup.trajectory_engine or select_engine(setup.settings,
                                                                                    method="diffrax")[0]
    key = json.dumps([system_key(setup.example), setup.controller_name,
                      {k: np.asarray(v).tolist() for k, v in setup.gains.items()},
                      engine_key(engine), int(chunk), list(setup.names),
                      None if ts is None else np.asarray(ts).tolist(),
                      [str(d) for d in jax.local_devices()], str(jnp.zeros(()).astype(float).dtype)])

    def make() -> ChunkEvaluator:
        return ChunkEvaluator(setup.example, setup.controller, engine, chunk, setup.names,
                              save_ts=None if ts is None else jnp.asarray(ts), program_key=program_key(setup, key),
                              reason=setup.engine_reason if ts is None else "saved trajectories need diffrax")

    return _EVALUATORS.get(key, make)


@dataclasses.dataclass
class ChunkRun:
    """The chunks of a sweep (None: not computed), whether all are there, and the timings."""

    chunks: list[dict | None]
    complete: bool
    timing: dict

    def arrays(self) -> dict[str, np.ndarray]:
        """The present chunks' arrays, concatenated in draw order."""
        present = [a for a in self.chunks if a is not None]
        return {k: np.concatenate([a[k] for a in present]) for k in present[0]} if present else {}


@dataclasses.dataclass
class _Timer:
    padded: int
    compile_s: float = 0.0
    run_s: float = 0.0
    chunks: int = 0
    draws: int = 0
    chunk_run_s: list = dataclasses.field(default_factory=list)
    devices: list = dataclasses.field(default_factory=list)
    program_cache: str | None = None
    integration: dict | None = None

    def add(self, ev: ChunkEvaluator, compiled_now: bool, draws: int) -> None:
        if compiled_now:
            self.compile_s = ev.compile_s
            self.program_cache = ev.program_cache
        self.integration = {k: v for k, v in ev.integration.items() if k != "simulate_batch"}
        self.chunk_run_s.append(ev.last_run_s)
        self.run_s += ev.last_run_s
        self.chunks += 1
        self.draws += draws
        self.devices = [str(d) for d in ev.devices]

    def timing(self) -> dict:
        return {
            "compile_s": self.compile_s, "run_s": self.run_s, "chunks_computed": self.chunks,
            "draws_computed": self.draws,
            "draws_per_s": (self.draws / self.run_s) if self.draws and self.run_s > 0 else None,
            "chunk_run_s": self.chunk_run_s, "devices": self.devices, "padded_chunk": self.padded,
            "lanes_computed": self.chunks * self.padded, "program_cache": self.program_cache,
            "integration": self.integration,
        }


def progress_bar(setup: SweepSetup, done: int, progress: bool, total: int | None = None):
    if progress:
        from tqdm.auto import tqdm  # progress bar only: tqdm is not needed by the numerics
    else:
        # plain tqdm: tqdm.auto warns in kernels without ipywidgets even when disabled
        from tqdm import tqdm
    return tqdm(total=setup.layout.draws if total is None else total, initial=done, unit="draw",
                disable=not progress,
                desc=f"sweep {setup.example.name}/{setup.controller_name}", file=sys.stderr,
                dynamic_ncols=True)


def compute_chunk(setup: SweepSetup, ev: ChunkEvaluator, idx: np.ndarray) -> dict[str, np.ndarray]:
    """The per-draw arrays of the draws ``idx``: index, parameters, metrics, flags, mass bounds."""
    p = setup.chunk_params(idx)
    res = ev(p, idx)
    return {"draw_index": idx, **{f"param_{k}": np.asarray(p[k], np.float64) for k in setup.names}, **res}


def shard_chunks(n_chunks: int, shard: tuple[int, int] | None) -> list[int]:
    """The chunks c ≡ K (mod N) of shard ``(K, N)``; every chunk for ``None``."""
    return list(range(n_chunks)) if shard is None else list(range(shard[0], n_chunks, shard[1]))


def chunk_keys(setup: SweepSetup) -> tuple[str, ...]:
    """The arrays every chunk file of this sweep holds (a digital implementation adds the fraction of
    samples at which some coordinate saturated, ``saturation_fraction_any``)."""
    extra = ("saturation_fraction_any",) if isinstance(setup.engine, Sampled) else ()
    return (*CHUNK_KEYS, *extra, *(f"param_{k}" for k in setup.names))


def evaluate_chunks(setup: SweepSetup, store: SweepStore, *, max_chunks: int | None = None,
                    progress: bool = True, shard: tuple[int, int] | None = None) -> ChunkRun:
    """Reuse the chunks ``store`` verifies, compute (and save) the others, at most ``max_chunks`` new ones.

    ``shard=(K, N)``: only the chunks c ≡ K (mod N) (the others stay None); ``complete`` then
    means this shard's chunks are all there.
    """
    layout = setup.layout
    keys = chunk_keys(setup)
    mine = shard_chunks(layout.n_chunks, shard)
    chunks: list[dict | None] = [None] * layout.n_chunks
    for c in mine:
        chunks[c] = store.load_chunk(c, layout.indices(c), keys)
    timer = _Timer(padded=layout.padded(len(jax.local_devices())))
    bar = progress_bar(setup, sum(len(a["draw_index"]) for a in chunks if a is not None), progress,
                        total=sum(len(layout.indices(c)) for c in mine))
    complete, ev = True, None
    try:
        for c in mine:
            if chunks[c] is not None:
                continue
            if max_chunks is not None and timer.chunks >= max_chunks:
                complete = False
                break
            if ev is None:
                ev = chunk_evaluator(setup, layout.per_chunk)
                ev.log = bar.write if progress else None
            fresh = not ev.compiled
            idx = layout.indices(c)
            chunks[c] = compute_chunk(setup, ev, idx)
            store.save_chunk(c, chunks[c])
            timer.add(ev, fresh, len(idx))
            bar.update(len(idx))
            bar.set_postfix(chunk=f"{c + 1}/{layout.n_chunks}",
                            rate=f"{len(idx) / max(ev.last_run_s, 1e-9):.1f} draws/s")
    finally:
        bar.close()
    return ChunkRun(chunks, complete, timer.timing())


def trajectory_draws(setup: SweepSetup) -> tuple[np.ndarray, np.ndarray]:
    """``(draw indices 0..count−1, the traj_points equally spaced save times)`` of the saved trajectories."""
    idx = np.arange(setup.trajectories, dtype=np.int64)
    return idx, np.linspace(setup.example.problem().t0, setup.settings.t1, setup.traj_points)


def compute_trajectories(setup: SweepSetup, store: SweepStore) -> dict[str, np.ndarray]:
    """e(t), u(t) of draws 0..count−1 at ``traj_points`` equally spaced times (for the figures)."""
    idx, ts = trajectory_draws(setup)
    old = store.load_trajectories(idx, ts)
    if old is not None:
        return old
    ev = chunk_evaluator(setup, setup.trajectories, ts)
    res = ev(setup.chunk_params(idx), idx)
    data = {"draw_index": idx, "ts": ts, "e": res["e"], "u": res["u"], "diverged": res["diverged"]}
    store.save_trajectories(data)
    return data


def use_cpu_devices(n: int | str = "auto") -> int:
    """Ask JAX for ``n`` host (CPU) devices (``jax_num_cpu_devices``); ``"auto"`` = ``os.cpu_count()``.

    Must run before JAX's backends start (the first ``jax.devices()`` or computation).  Afterwards
    the request cannot take effect: ``"auto"`` then keeps the devices there are, an explicit ``n``
    that differs from them gets a :class:`RuntimeWarning`.  Returns the number of devices asked for.
    """
    auto = n == "auto"
    if auto:
        n = os.cpu_count() or 1
    try:
        n = int(n)
    except (TypeError, ValueError):
        raise ConfigError(f"--cpu-devices must be a positive integer or 'auto', got {n!r}") from None
    if n < 1:
        raise ConfigError(f"--cpu-devices must be >= 1, got {n}")
    try:
        jax.config.update("jax_num_cpu_devices", n)
    except RuntimeError as err:  # backends already initialised
        if not auto and len(jax.devices("cpu")) != n:
            warnings.warn(f"use_cpu_devices({n}) has no effect: {err}", RuntimeWarning, stacklevel=2)
    return n


__all__ = ["CHUNK_KEYS", "CPU_SHARD_WARN", "PROGRAM_CACHE", "ChunkEvaluator", "ChunkRun", "chunk_evaluator",
           "chunk_keys", "compute_chunk", "compute_trajectories", "evaluate_chunks", "program_cache_dir",
           "program_key", "progress_bar", "shard_chunks", "source_digest", "traced_sources", "trajectory_draws",
           "use_cpu_devices"]
