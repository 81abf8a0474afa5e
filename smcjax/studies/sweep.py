"""Monte-Carlo robustness sweeps: many uncertain actual systems, one controller, chunked and sharded.

``run_sweep(example, controller, gains, draws=N, spread={...})`` draws N actual parameter sets
around the nominal ones (:mod:`smcjax.studies.uncertainty`), simulates each closed loop (nominal
Eq. (13) + actual Eq. (16) with u of Eqs. (30)/(34)/(42)/(57) ...) with
:func:`smcjax.batch.simulate_batch`, and records per draw the metrics of ``smcjax run``, the
diverged / non-finite flags, the solver status and step count, and what is needed to check the
paper's assumptions:

* ‖δq̈‖∞ < Γ (Eq. (21)), with max_t ‖δq̈(t)‖∞ over the accepted solver steps (Eq. (20));
* diagonal controllers (sign / boundary-layer / diagonal / super-twisting SMC):
  μ_m < 1/μ_i < μ_M (Eq. (29)) and M_a diagonal (Eq. (27));
* the matrix controller: ‖M_a‖₂ < λ_M (Eq. (41));

the mass conditions are evaluated at the actual system's state at t₀ and at t₁ (the only states
kept per draw; exact for the spherical pendulum, whose M_a = m_a I is constant).

Scale: the draw axis is cut in chunks of ``chunk`` draws (memory does not grow with N); each chunk
is one compiled computation, ``jax.shard_map``-ped over a 1-D :class:`jax.sharding.Mesh` of all
``jax.devices()`` (each device integrates its own slice; nothing is reduced across draws, so a
diverging draw cannot touch the others and the result does not depend on the device count).
Reliability: each finished chunk is written atomically to ``out/chunks/``; ``resume=True``
skips finished chunks.  Results: ``out/results.npz`` (NumPy arrays + the metadata as JSON),
``out/metadata.json`` and ``out/summary.json`` (:mod:`smcjax.studies.stats`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import importlib.metadata as md
import inspect
import json
import math
import os
import platform
import sys
import time
import warnings
from collections.abc import Mapping

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
from jax.experimental import multihost_utils
from jax.sharding import Mesh, NamedSharding, PartitionSpec

from smcjax._io import write_json
from smcjax._version import __version__
from smcjax.batch import example_builder, simulate_batch
from smcjax.closedloop.metrics import METRIC_INFO
from smcjax.closedloop.simulate import STATUS_NAMES
from smcjax.control.controllers import controller_gain_keys, make_controller
from smcjax.errors import ConfigError
from smcjax.studies.stats import summarize
from smcjax.studies.uncertainty import DEFAULT_SPREADS, UncertaintySet, check_seed
from smcjax.systems import get_example

FORMAT = "smcjax-sweep/1"
#: relative size of the off-diagonal entries of M_a below which M_a counts as diagonal (Eq. (27))
DIAGONAL_TOL = 1e-12
#: per-draw arrays besides the metrics (name -> (unit, description))
EXTRA_INFO: dict[str, tuple[str, str]] = {
    "draw_index": ("-", "index i of the draw (its random stream is fold_in(key(seed), i))"),
    "diverged": ("bool", "solver failed or some metric is not finite"),
    "nonfinite": ("bool", "some metric is NaN or inf"),
    "status": ("-", "diffrax status, index into metadata['status_names'] (0 = successful)"),
    "num_steps": ("-", "solver steps taken"),
    "mass_inv_diag_min": ("1/mass unit", "min over {t0, t1} of 1/μ_i, μ_i = (M_a)_ii (Eq. (29))"),
    "mass_inv_diag_max": ("1/mass unit", "max over {t0, t1} of 1/μ_i (Eq. (29))"),
    "mass_norm2": ("mass unit", "max over {t0, t1} of ‖M_a‖₂ (Eq. (41))"),
    "mass_offdiag_rel": ("-", "max over {t0, t1} of max_ij≠ |M_a,ij| / max_i |M_a,ii|"),
    "assume_gamma": ("bool", "max_t ‖δq̈‖∞ < Γ over accepted steps (Eq. (21))"),
    "assume_mass": ("bool", "Eq. (29) and M_a diagonal (diagonal SMCs) or Eq. (41) (matrix SMC), "
                            "at t0 and t1"),
    "assumptions_held": ("bool", "assume_gamma and assume_mass and not diverged"),
}
#: every device's share of a chunk is padded to a multiple of this many draws: XLA's vectorised
#: CPU loops then run every draw through the same instructions, so results are bit-identical for
#: any chunk size (a batch with a scalar remainder can differ in the last ulp).  Across device
#: counts the per-device program is a separate compile: flags, statuses and step counts are
#: identical, float metrics agree to round-off (measured <= 3e-15 relative; bitwise with the
#: fast kernel's ``lower_linalg=False``)
LANES = 8
#: draws per CPU device above which a multi-device sweep warns (a stall was seen at 8192)
CPU_SHARD_WARN = 4096
CHUNK_KEYS = ("draw_index", "diverged", "nonfinite", "status", "num_steps", "mass_inv_diag_min",
              "mass_inv_diag_max", "mass_norm2", "mass_offdiag_rel", *METRIC_INFO)


# ---------------------------------------------------------------------------------------------
# simulation settings and the compiled, sharded chunk


def sim_settings(example, *, t1=None, dt=None, rtol=None, atol=None, solver=None,
                 max_steps=None) -> dict:
    """``simulate`` keyword arguments with the rules of ``smcjax run``: an explicit ``dt`` without
    tolerances is fixed-step; tolerances make it adaptive; otherwise the example's set-up."""
    if dt is not None and not dt > 0:
        raise ConfigError(f"--dt must be > 0, got {dt}")
    if dt is not None and rtol is None and atol is None:
        sim = dict(dt=dt)
    elif rtol is not None or atol is not None:
        sim = dict(dt=dt, rtol=rtol or 1e-8, atol=atol or 1e-12)
    elif example.dt is not None:
        sim = dict(dt=example.dt)
    else:
        sim = dict(dt=None, rtol=example.rtol, atol=example.atol)
    sim["t1"] = float(example.t1 if t1 is None else t1)
    if not sim["t1"] > 0:
        raise ConfigError(f"--t1 must be > 0, got {sim['t1']}")
    if solver is None:

        solver = diffrax.Dopri5()  # simulate's default, made explicit
    sim["solver"] = solver
    if max_steps is not None:
        if int(max_steps) < 1:
            raise ConfigError(f"max_steps must be >= 1, got {max_steps}")
        sim["max_steps"] = int(max_steps)
    return sim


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


class ChunkEvaluator:
    """One compiled computation for a chunk of draws, sharded over ``jax.devices()``.

    Every chunk is padded (with copies of its last draw) to ``size`` = n_devices × a multiple of
    :data:`LANES`, so the whole sweep compiles once and a draw's result does not depend on the
    chunk size or on the device count.  ``save_ts`` adds e(t) and u(t) at those times.
    """

    def __init__(self, example, controller, sim: dict, chunk: int, names, *, save_ts=None,
                 method: str | None = None):


        self.devices = jax.devices()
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
        kw = dict(sim)
        if save_ts is not None:
            kw["save_ts"] = save_ts
        if method is not None:
            if "method" not in inspect.signature(simulate_batch).parameters:
                raise ConfigError("this smcjax's simulate_batch has no 'method' option")
            kw["method"] = method
        t1 = sim["t1"]

        def local(p):

            res = simulate_batch(build, p, controller, **kw)
            out = {k: getattr(res.metrics, k) for k in METRIC_INFO}
            out["diverged"] = res.diverged
            out["nonfinite"] = ~jax.vmap(lambda m: m.all_finite())(res.metrics)
            out["status"] = jnp.asarray(res.status, jnp.int32)
            out["num_steps"] = jnp.asarray(res.num_steps, jnp.int32)
            out.update(jax.vmap(lambda pi, qc: _mass_bounds(example, pi, qc, t1))(
                p, res.final_state.qc))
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

    def __call__(self, params: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:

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
        if self._compiled is None:
            t = time.perf_counter()
            self._compiled = self._fn.lower(arrays).compile()
            self.compile_s = time.perf_counter() - t
        t = time.perf_counter()
        out = self._compiled(arrays)
        if jax.process_count() > 1:

            out = multihost_utils.process_allgather(out, tiled=True)
        out = {name: np.asarray(v)[:k] for name, v in out.items()}
        ms = out.pop("_mass_matrices")  # (k, 2, n, n): M_a at t0 and t1
        out["mass_norm2"] = np.max(np.linalg.norm(ms, ord=2, axis=(2, 3)), axis=1)
        self.last_run_s = time.perf_counter() - t
        return out


# ---------------------------------------------------------------------------------------------
# files


def _save_npz_atomic(path: str, arrays: Mapping[str, np.ndarray]) -> None:
    """np.savez to ``path.tmp`` then rename: a reader sees the old file or the complete new one."""
    tmp = f"{path}.tmp"
    with open(tmp, "wb") as f:
        np.savez(f, **arrays)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _json_normal(obj):
    return json.loads(json.dumps(obj))


def _load_chunk(path: str, indices: np.ndarray, keys) -> dict | None:
    """A finished chunk file, or None when it is missing, unreadable or for other draws."""
    if not os.path.exists(path):
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            data = {k: z[k] for k in z.files}
    except Exception:  # a damaged file is recomputed
        return None
    if not set(keys) <= set(data) or not np.array_equal(data["draw_index"], indices):
        return None
    return data


def package_versions() -> dict[str, str]:
    out = {"python": platform.python_version()}
    for pkg in ("smcjax", "jax", "jaxlib", "diffrax", "equinox", "numpy"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            if pkg == "smcjax":

                out[pkg] = __version__
    return out


# ---------------------------------------------------------------------------------------------
# assumptions and summary


def assumption_flags(arrays: Mapping[str, np.ndarray], controller: str, gains: Mapping) -> dict:
    """Per-draw flags of the paper's assumptions for this controller (empty for none / PID)."""
    keys = set(controller_gain_keys(controller))
    g = {k: np.asarray(v, dtype=float) for k, v in gains.items()}
    out = {}
    if "gamma" in keys:
        out["assume_gamma"] = arrays["max_uncertainty_inf_norm"] < np.min(g["gamma"])
    if {"mu_min", "mu_max"} <= keys:
        inside = (g["mu_min"] < arrays["mass_inv_diag_min"]) & (arrays["mass_inv_diag_max"] < g["mu_max"])
        out["assume_mass"] = np.all(inside, axis=1) & (arrays["mass_offdiag_rel"] <= DIAGONAL_TOL)
    elif "lambda_max" in keys:
        out["assume_mass"] = arrays["mass_norm2"] < np.min(g["lambda_max"])
    if out:
        held = ~np.asarray(arrays["diverged"], dtype=bool)
        for v in out.values():
            held = held & v
        out["assumptions_held"] = held
    return out


def component_labels(metadata: Mapping) -> dict[str, list[str]]:
    return {k: v["components"] for k, v in metadata["arrays"].items() if "components" in v}


def summarize_sweep(arrays: Mapping[str, np.ndarray], metadata: Mapping,
                    tolerances: Mapping[str, float] | None = None) -> dict:
    """The content of ``summary.json`` (see :mod:`smcjax.studies.stats` for the statistics)."""
    diverged = np.asarray(arrays["diverged"], dtype=bool)
    n = int(diverged.size)
    valid = ~diverged
    metric_names = list(METRIC_INFO)
    s = summarize(arrays, metric_names, valid=valid, labels=component_labels(metadata),
                  tolerances=tolerances)
    status_names = metadata["status_names"]
    counts = np.bincount(np.asarray(arrays["status"], dtype=np.int64), minlength=len(status_names))
    assumptions = {}
    for k in ("assume_gamma", "assume_mass", "assumptions_held"):
        if k in arrays:
            assumptions[k] = {"fraction": float(np.mean(arrays[k])) if n else float("nan"),
                              "statement": EXTRA_INFO[k][1]}
    cfg = metadata["config"]
    return {
        "system": cfg["system"], "controller": cfg["controller"], "gains": cfg["gains"],
        "uncertainty": cfg["uncertainty"], "seed": cfg["seed"], "draws": n,
        "valid_draws": int(valid.sum()), "diverged_draws": int(diverged.sum()),
        "fraction_diverged": float(diverged.mean()) if n else float("nan"),
        "nonfinite_draws": int(np.sum(arrays["nonfinite"])),
        "status_counts": {status_names[i]: int(c) for i, c in enumerate(counts) if c},
        "statistics_over": "valid (non-diverged) draws; std is the population std (ddof=0); "
                           "cvar95 = mean of the values >= q95",
        "assumptions": assumptions or None,
        "assumptions_note": None if assumptions else
        f"controller {cfg['controller']!r} makes no assumption of the paper's form",
        "metrics": s["metrics"],
        "within_tolerance": s["within_tolerance"],
        "tolerance_rule": "max over components of |metric| <= tol; diverged draws count as outside",
        "timing": metadata.get("timing"),
    }


# ---------------------------------------------------------------------------------------------
# the sweep


@dataclasses.dataclass
class SweepResult:
    """Per-draw arrays (N leading), metadata, ``summary.json`` content and saved trajectories."""
    arrays: dict[str, np.ndarray]
    metadata: dict
    summary: dict | None
    trajectories: dict[str, np.ndarray] | None = None
    out: str | None = None
    complete: bool = True

    def params(self) -> dict[str, np.ndarray]:
        """The parameter draws, by name."""
        return {k: self.arrays[f"param_{k}"] for k in self.metadata["config"]["uncertainty"]["names"]}


def _params_digest(params: Mapping[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for k in sorted(params):
        h.update(k.encode())
        h.update(np.ascontiguousarray(params[k], dtype=np.float64).tobytes())
    return h.hexdigest()


def _array_info(ex, arrays: Mapping[str, np.ndarray]) -> dict:
    coords = list(ex.coordinates)
    info = {}
    for k, v in arrays.items():
        entry = {"shape": list(v.shape), "dtype": str(v.dtype)}
        if k in METRIC_INFO:
            unit, per_coord = METRIC_INFO[k]
            entry["description"] = unit
            entry["unit"] = unit
            if per_coord:
                entry["components"] = coords
            elif v.ndim == 2:
                entry["components"] = [f"phi{i + 1}" for i in range(v.shape[1])]
            else:
                entry["components"] = [k]
            entry["coordinate_unit"] = ex.unit
        elif k.startswith("param_"):
            entry["description"] = f"actual-system parameter {k[6:]}"
            entry["unit"] = {"m": "kg", "m1": "kg", "m2": "kg", "m3": "kg", "g": "m/s^2",
                             "cd": "-"}.get(k[6:], "-")
        elif k in EXTRA_INFO:
            entry["unit"], entry["description"] = EXTRA_INFO[k]
            if k.startswith("mass_inv_diag"):
                entry["components"] = coords
        info[k] = entry
    return info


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
) -> SweepResult:
    """Simulate ``draws`` uncertain actual systems of a paper ``example`` with one controller.

    * ``controller``/``gains``: a CLI controller name and gain overrides (default: the example's
      controller and the paper's gains, as ``smcjax run``).
    * ``spread``: parameter -> fraction (default :data:`~smcjax.studies.uncertainty.DEFAULT_SPREADS`),
      ``dist`` ``"uniform"`` or ``"normal"``; draws are centred on the nominal parameters, moved
      by ``fixed`` (which also pins parameters without a spread).  Or give explicit ``params``.
    * ``t1``, ``dt``, ``rtol``, ``atol``, ``solver``, ``max_steps``: as ``smcjax run``/``simulate``.
    * ``trajectories``: save e(t), u(t) at ``traj_points`` times for the first that many draws.
    * ``out``: folder for chunks and results; ``resume`` reuses its finished chunks;
      ``max_chunks`` stops after computing that many new chunks (``complete=False``).
    """

    ex = get_example(example) if isinstance(example, str) else example
    name = controller or ex.default_controller
    all_gains = {**ex.gains.get(name, {}), **dict(gains or {})}
    ctrl = make_controller(name, all_gains)
    n = len(ex.coordinates)
    ctrl.check_dimension(n)
    sim = sim_settings(ex, t1=t1, dt=dt, rtol=rtol, atol=atol, solver=solver, max_steps=max_steps)
    seed = check_seed(seed)
    chunk = int(chunk)
    if chunk < 1:
        raise ConfigError(f"--chunk must be >= 1, got {chunk}")
    names = ex.actual_keys
    fixed = dict(fixed or {})
    unknown = sorted(set(fixed) - set(names))
    if unknown:
        raise ConfigError(f"unknown fixed parameter(s) {', '.join(unknown)}; allowed: {', '.join(names)}")
    center = {**ex.nominal_params, **fixed}
    if params is not None:
        if spread:
            raise ConfigError("give either explicit params or a spread, not both")
        bad = sorted(set(params) - set(names))
        if bad:
            raise ConfigError(f"params: unknown parameter(s) {', '.join(bad)}; allowed: {', '.join(names)}")
        lengths = {len(np.asarray(v)) for v in params.values()}
        if len(lengths) != 1:
            raise ConfigError(f"params: every parameter needs the same number of draws, got {lengths}")
        n_draws = lengths.pop()
        if draws is not None and draws != n_draws:
            raise ConfigError(f"draws = {draws} but params hold {n_draws} draws")
        table = {k: np.asarray(params[k], dtype=np.float64) if k in params
                 else np.full(n_draws, center[k]) for k in names}
        uset = UncertaintySet(names, center, {}, dist)
    else:
        if draws is None:
            raise ConfigError("give the number of draws (--draws N)")
        n_draws = int(draws)
        spread = DEFAULT_SPREADS.get(ex.name, {}) if spread is None else spread
        uset = UncertaintySet(names, center, spread, dist)
        table = None
    if n_draws < 1:
        raise ConfigError(f"--draws must be >= 1, got {n_draws}")
    trajectories = int(min(max(int(trajectories), 0), n_draws))
    if trajectories and int(traj_points) < 2:
        raise ConfigError(f"traj_points must be >= 2, got {traj_points}")

    config = _json_normal({
        "format": FORMAT,
        "system": ex.name,
        "section": ex.section,
        "controller": name,
        "gains": {k: np.asarray(v).tolist() for k, v in all_gains.items()},
        "uncertainty": uset.to_dict(),
        "bounds": uset.bounds(),
        "nominal": dict(ex.nominal_params),
        "explicit_params_sha256": None if table is None else _params_digest(table),
        "seed": seed,
        "prng": "threefry2x32: draw i, parameter j <- fold_in(fold_in(key(seed), i), j)",
        "draws": n_draws,
        "chunk": chunk,
        "simulation": {"t1": sim["t1"], "dt": sim.get("dt"), "rtol": sim.get("rtol"),
                       "atol": sim.get("atol"),
                       "solver": type(sim["solver"]).__name__,
                       "max_steps": sim.get("max_steps"), "method": method},
        "trajectories": {"count": trajectories, "points": int(traj_points)},
        "coordinates": list(ex.coordinates),
        "coordinate_unit": ex.unit,
    })

    writer = out is not None and _is_writer()
    chunk_dir = None
    if out is not None:
        chunk_dir = os.path.join(out, "chunks")
        cfg_path = os.path.join(out, "sweep.json")
        if os.path.exists(cfg_path):
            with open(cfg_path) as f:
                old = json.load(f)
            if not resume:
                raise ConfigError(f"{out} already holds a sweep; pass --resume to continue it or "
                                 f"choose another --out")
            diff = sorted(k for k in set(old) | set(config) if old.get(k) != config.get(k))
            if diff:
                raise ConfigError(f"--resume: {out} holds a different sweep (differs in: "
                                 f"{', '.join(diff)})")
        elif writer:
            os.makedirs(chunk_dir, exist_ok=True)
            write_json(cfg_path, config)

    n_chunks = math.ceil(n_draws / chunk)
    evaluator = None
    arrays_by_chunk: list[dict | None] = [None] * n_chunks
    param_keys = [f"param_{k}" for k in names]

    def chunk_params(idx):
        return uset.sample(seed, idx) if table is None else {k: table[k][idx] for k in names}

    for c in range(n_chunks):
        idx = np.arange(c * chunk, min(n_draws, (c + 1) * chunk), dtype=np.int64)
        if chunk_dir is not None and resume:
            arrays_by_chunk[c] = _load_chunk(_chunk_path(chunk_dir, c), idx,
                                             (*CHUNK_KEYS, *param_keys))
    done = sum(len(a["draw_index"]) for a in arrays_by_chunk if a is not None)
    if progress:
        from tqdm.auto import tqdm
    else:  # plain tqdm: tqdm.auto warns in kernels without ipywidgets even when disabled
        from tqdm import tqdm

    bar = tqdm(total=n_draws, initial=done, unit="draw", disable=not progress,
               desc=f"sweep {ex.name}/{name}", file=sys.stderr, dynamic_ncols=True)
    computed = 0
    compile_s = 0.0
    computed_draws = 0
    run_s = 0.0
    chunk_times = []
    complete = True
    try:
        for c in range(n_chunks):
            if arrays_by_chunk[c] is not None:
                continue
            if max_chunks is not None and computed >= max_chunks:
                complete = False
                break
            idx = np.arange(c * chunk, min(n_draws, (c + 1) * chunk), dtype=np.int64)
            p = chunk_params(idx)
            if evaluator is None:
                evaluator = _evaluator(ex, name, all_gains, ctrl, sim, chunk, names, method)
                compile_s = 0.0 if evaluator._compiled is not None else None
            res = evaluator(p)
            if compile_s is None:
                compile_s = evaluator.compile_s
            dt_chunk = evaluator.last_run_s
            chunk_times.append(dt_chunk)
            run_s += dt_chunk
            computed_draws += len(idx)
            data = {"draw_index": idx, **{f"param_{k}": np.asarray(p[k], np.float64) for k in names},
                    **res}
            if writer:
                _save_npz_atomic(_chunk_path(chunk_dir, c), data)
            arrays_by_chunk[c] = data
            computed += 1
            bar.update(len(idx))
            bar.set_postfix(chunk=f"{c + 1}/{n_chunks}", rate=f"{len(idx) / max(dt_chunk, 1e-9):.1f} draws/s")
    finally:
        bar.close()

    timing = {
        "compile_s": compile_s,
        "run_s": run_s,
        "chunks_computed": computed,
        "draws_computed": computed_draws,
        "draws_per_s": (computed_draws / run_s) if computed_draws and run_s > 0 else None,
        "chunk_run_s": chunk_times,
        "devices": [str(d) for d in (evaluator.devices if evaluator else [])],
        "padded_chunk": evaluator.size if evaluator else None,
    }
    present = [a for a in arrays_by_chunk if a is not None]
    arrays = {k: np.concatenate([a[k] for a in present]) for k in present[0]} if present else {}
    if arrays:
        arrays.update(assumption_flags(arrays, name, all_gains))
    metadata = {
        "format": FORMAT,
        "config": config,
        "complete": complete,
        "status_names": list(STATUS_NAMES),
        "arrays": _array_info(ex, arrays),
        "versions": package_versions(),
        "platform": {"machine": platform.machine(), "system": platform.system(),
                     "jax_backend": _backend(), "process_count": _process_count()},
        "timing": timing,
    }
    if not complete:
        return SweepResult(arrays, metadata, None, None, out, complete=False)

    traj = None
    if trajectories:
        traj = _trajectories(ex, name, all_gains, ctrl, sim, names, chunk_params, trajectories,
                             int(traj_points), method, out if writer else None,
                             resume and out is not None)
    summary = summarize_sweep(arrays, metadata, tolerances)
    if writer:
        _save_npz_atomic(os.path.join(out, "results.npz"),
                         {**arrays, "metadata_json": np.array(json.dumps(metadata))})
        write_json(os.path.join(out, "metadata.json"), metadata)
        write_json(os.path.join(out, "summary.json"), summary)
    return SweepResult(arrays, metadata, summary, traj, out, complete=True)


_EVALUATORS: dict[str, ChunkEvaluator] = {}
_MAX_EVALUATORS = 8


def _evaluator(ex, ctrl_name, gains, ctrl, sim, chunk, names, method, ts=None) -> ChunkEvaluator:
    """A compiled chunk evaluator, reused while the sweep set-up is unchanged (same process)."""
    key = json.dumps([ex.name, ctrl_name, {k: np.asarray(v).tolist() for k, v in gains.items()},
                      {k: repr(v) for k, v in sorted(sim.items())}, int(chunk), list(names),
                      method, None if ts is None else np.asarray(ts).tolist(),
                      [str(d) for d in jax.devices()], str(jnp.zeros(()).astype(float).dtype)])
    ev = _EVALUATORS.get(key)
    if ev is None:
        save_ts = None if ts is None else jnp.asarray(ts)
        ev = ChunkEvaluator(ex, ctrl, sim, chunk, names, save_ts=save_ts, method=method)
        if len(_EVALUATORS) >= _MAX_EVALUATORS:
            _EVALUATORS.pop(next(iter(_EVALUATORS)))
        _EVALUATORS[key] = ev
    return ev


def _chunk_path(chunk_dir: str, c: int) -> str:
    return os.path.join(chunk_dir, f"chunk_{c:06d}.npz")


def _is_writer() -> bool:
    return jax.process_index() == 0


def _backend() -> str:
    return jax.default_backend()


def _process_count() -> int:
    return jax.process_count()


def _trajectories(ex, ctrl_name, gains, ctrl, sim, names, chunk_params, count, points, method,
                  out, resume):
    """e(t), u(t) of draws 0..count−1 at ``points`` equally spaced times (for the figures)."""
    idx = np.arange(count, dtype=np.int64)
    t0 = ex.problem().t0
    ts = np.linspace(t0, sim["t1"], points)
    path = None if out is None else os.path.join(out, "trajectories.npz")
    if path is not None and resume:
        old = _load_chunk(path, idx, ("draw_index", "ts", "e", "u"))
        if old is not None and np.array_equal(old["ts"], ts):
            return old
    ev = _evaluator(ex, ctrl_name, gains, ctrl, sim, count, names, method, ts)
    res = ev(chunk_params(idx))
    data = {"draw_index": idx, "ts": ts, "e": res["e"], "u": res["u"], "diverged": res["diverged"]}
    if path is not None:
        _save_npz_atomic(path, data)
    return data


def load_results(path: str) -> SweepResult:
    """Load ``results.npz`` (or a sweep folder) with NumPy and json only."""
    folder = path if os.path.isdir(path) else os.path.dirname(path)
    file = os.path.join(path, "results.npz") if os.path.isdir(path) else path
    with np.load(file, allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files if k != "metadata_json"}
        metadata = json.loads(str(z["metadata_json"]))
    summary = None
    sp = os.path.join(folder, "summary.json")
    if os.path.exists(sp):
        with open(sp) as f:
            summary = json.load(f)
    traj = None
    tp = os.path.join(folder, "trajectories.npz")
    if os.path.exists(tp):
        with np.load(tp, allow_pickle=False) as z:
            traj = {k: z[k] for k in z.files}
    return SweepResult(arrays, metadata, summary, traj, folder, complete=True)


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


def print_summary(summary: dict, wall: float | None = None) -> None:
    t = summary.get("timing") or {}
    print(f"{summary['system']} / {summary['controller']}: {summary['draws']} draws, "
          f"{summary['diverged_draws']} diverged, status {summary['status_counts']}")
    if t.get("draws_per_s"):
        print(f"  compile {t['compile_s']:.1f} s, run {t['run_s']:.1f} s "
              f"({t['draws_per_s']:.2f} draws/s on {len(t['devices'])} device(s))"
              + (f", wall {wall:.1f} s" if wall else ""))
    print(f"  {'metric (max over coords)':<28}{'q50':>11}{'q95':>11}{'q99':>11}{'max':>11}{'cvar95':>11}")
    for k in ("max_abs_error", "final_abs_error", "control_cost", "max_abs_control",
              "total_variation", "max_uncertainty_inf_norm"):
        m = summary["metrics"][k]
        d = m.get("max_over_components") or {s: v[0] for s, v in m["per_component"].items()}
        print(f"  {k:<28}" + "".join(f"{d[s]:>11.3g}" for s in ("q50", "q95", "q99", "max", "cvar95")))
    for k, v in (summary.get("assumptions") or {}).items():
        print(f"  fraction {k:<20} {v['fraction']:.4f}   ({v['statement']})")
    for k, v in summary["within_tolerance"].items():
        print(f"  fraction {k} <= {v['tol']:g}: {v['fraction']:.4f}")


__all__ = ["ChunkEvaluator", "SweepResult", "assumption_flags", "load_results", "run_sweep",
           "sim_settings", "summarize_sweep", "use_cpu_devices"]
