"""Configuration of a Monte-Carlo sweep: validated inputs, the chunk layout and the configuration hash.

:func:`make_setup` turns the arguments of :func:`smcjax.studies.sweep.run_sweep` into one
:class:`SweepSetup`: the controller of Eqs. (30)/(34)/(38)/(42)/(57) with its gains, the
:class:`~smcjax.closedloop.settings.SolverSettings`, the source of the draws (an
:class:`~smcjax.studies.uncertainty.UncertaintySet` and a seed, or an explicit table), the
:class:`ChunkLayout` and the JSON ``config`` recorded in ``sweep.json`` with its SHA-256
(``config_sha256``, carried by every chunk file so that a resume cannot mix sweeps).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
from collections.abc import Mapping

import numpy as np

from smcjax.batch.engine import BACKENDS, Adaptive, Engine, FixedStep, select_engine
from smcjax.closedloop.implementation import DRAWN_PARAMETERS, Implementation
from smcjax.closedloop.metrics import METRIC_INFO
from smcjax.closedloop.settings import SolverSettings
from smcjax.control.controllers import Controller, make_controller
from smcjax.errors import ConfigError
from smcjax.studies.uncertainty import UncertaintySet, check_seed, default_spread, with_implementation
from smcjax.systems import PaperExample, resolve_system, system_from_record, system_record
from smcjax.systems.actuator_limits import CONTINUOUS, implementation_for

#: version of the sweep folder's layout; /2: chunks sized from the work (:class:`ChunkLayout`),
#: chunk files carrying the configuration hash, their index and a checksum of their arrays
FORMAT = "smcjax-sweep/2"
#: every device's share of a chunk is padded to a multiple of this many draws: XLA's vectorised
#: CPU loops then run every draw through the same instructions, so results are bit-identical for
#: any chunk size (a batch with a scalar remainder can differ in the last ulp).  Across device
#: counts the per-device program is a separate compile: flags, statuses and step counts are
#: identical, float metrics agree to round-off (measured <= 3e-15 relative; bitwise with the
#: fast kernel's ``lower_linalg=False``)
LANES = 8
PRNG = "threefry2x32: draw i, parameter j <- fold_in(fold_in(key(seed), i), j)"


@dataclasses.dataclass(frozen=True)
class ChunkLayout:
    """How ``draws`` = N draws are cut into chunks of at most ``chunk`` = K draws.

    n_chunks = ⌈N / K⌉ chunks of ``per_chunk`` = ⌈N / n_chunks⌉ draws (the last one may hold
    fewer); chunk c holds the draws [c·per_chunk, min(N, (c+1)·per_chunk)).  Every chunk is
    computed at :meth:`padded` draws, ``per_chunk`` rounded up to LANES × devices: one shape (one
    compile) and less than one lane group of padding per chunk.
    """

    draws: int
    chunk: int

    def __post_init__(self):
        for option, v in (("--draws", self.draws), ("--chunk", self.chunk)):
            if isinstance(v, bool) or int(v) != v or v < 1:
                raise ConfigError(f"{option} must be an integer >= 1, got {v!r}")
        object.__setattr__(self, "draws", int(self.draws))
        object.__setattr__(self, "chunk", int(self.chunk))

    @property
    def per_chunk(self) -> int:
        return math.ceil(self.draws / math.ceil(self.draws / self.chunk))

    @property
    def n_chunks(self) -> int:
        return math.ceil(self.draws / self.per_chunk)

    def indices(self, c: int) -> np.ndarray:
        """The draw indices of chunk ``c``."""
        return np.arange(c * self.per_chunk, min(self.draws, (c + 1) * self.per_chunk), dtype=np.int64)

    def padded(self, n_devices: int = 1) -> int:
        """Draws computed per chunk on ``n_devices`` devices (:class:`ChunkEvaluator`'s ``size``)."""
        lane = LANES * int(n_devices)
        return math.ceil(self.per_chunk / lane) * lane

    def to_dict(self) -> dict:
        return {"chunks": self.n_chunks, "draws_per_chunk": self.per_chunk}


@dataclasses.dataclass(frozen=True)
class SweepSetup:
    """Everything a sweep computes from, validated; ``config`` is the JSON of ``sweep.json``."""

    example: PaperExample
    controller_name: str
    gains: dict
    controller: Controller
    settings: SolverSettings
    method: str | None
    engine: Engine
    engine_reason: str
    trajectory_engine: Engine | None
    uncertainty: UncertaintySet
    table: dict[str, np.ndarray] | None
    seed: int
    layout: ChunkLayout
    trajectories: int
    traj_points: int
    config: dict
    config_sha256: str

    @property
    def names(self) -> tuple[str, ...]:
        """The drawn parameters, in the order that fixes their random streams: the actual system's,
        then any drawn implementation parameters (``delay``, ``force_limit``, ``noise:q``, ...)."""
        return tuple(self.uncertainty.names)

    def chunk_params(self, idx: np.ndarray) -> dict[str, np.ndarray]:
        """Parameter values of the draws ``idx`` (independent of how the draws are chunked)."""
        if self.table is None:
            return self.uncertainty.sample(self.seed, idx)
        return {k: self.table[k][idx] for k in self.names}


def config_digest(config: Mapping) -> str:
    """SHA-256 of the configuration's canonical JSON (sorted keys, no spaces)."""
    text = json.dumps(config, sort_keys=True, separators=(",", ":"), allow_nan=True)
    return hashlib.sha256(text.encode()).hexdigest()


def params_digest(params: Mapping[str, np.ndarray]) -> str:
    h = hashlib.sha256()
    for k in sorted(params):
        h.update(k.encode())
        h.update(np.ascontiguousarray(params[k], dtype=np.float64).tobytes())
    return h.hexdigest()


def resolve_settings(example, settings=None, **options) -> SolverSettings:
    """``settings`` as given, or :meth:`SolverSettings.resolve` of ``t1, dt, rtol, atol, solver, max_steps``."""
    given = sorted(k for k, v in options.items() if v is not None)
    if settings is None:
        return SolverSettings.resolve(example, **options)
    if not isinstance(settings, SolverSettings):
        raise ConfigError(f"settings must be a SolverSettings, got {type(settings).__name__}")
    if given:
        raise ConfigError(f"give either settings or {', '.join(given)}, not both")
    return settings


def check_tolerances(tolerances: Mapping[str, float] | None) -> dict[str, float]:
    """The ``--tol`` metric tolerances, checked before any computation."""
    out = {}
    for k, v in dict(tolerances or {}).items():
        if k not in METRIC_INFO:
            raise ConfigError(f"--tol: unknown metric {k!r}; choose from: {', '.join(METRIC_INFO)}")
        try:
            tol = float(v)
        except (TypeError, ValueError):
            raise ConfigError(f"--tol {k}: {v!r} is not a number") from None
        if not (math.isfinite(tol) and tol > 0):
            raise ConfigError(f"--tol {k}: the tolerance must be finite and > 0, got {v!r}")
        out[k] = tol
    return out


def _explicit_table(params, names, center, draws) -> dict[str, np.ndarray]:
    """Explicit parameter draws: every parameter the same length; missing ones at ``center``."""
    bad = sorted(set(params) - set(names))
    if bad:
        raise ConfigError(f"params: unknown parameter(s) {', '.join(bad)}; allowed: {', '.join(names)}")
    arrays = {k: np.asarray(v, dtype=np.float64) for k, v in params.items()}
    shapes = {v.shape for v in arrays.values()}
    if len(shapes) != 1 or len(next(iter(shapes))) != 1:
        raise ConfigError(f"params: every parameter needs a 1-D array of the same length, got shapes {shapes}")
    n_draws = next(iter(shapes))[0]
    if draws is not None and draws != n_draws:
        raise ConfigError(f"draws = {draws} but params hold {n_draws} draws")
    return {k: arrays[k] if k in arrays else np.full(n_draws, center[k]) for k in names}


def resolve_draws(ex, *, draws, spread, dist, fixed, params, implementation=None):
    """``(uncertainty set, explicit table or None, number of draws)`` from the draw options.

    ``spread`` may also draw implementation parameters of ``implementation`` (``delay``,
    ``force_limit``, ``noise:q``, ``noise:qd``; :func:`~smcjax.studies.uncertainty.with_implementation`);
    the implementation they need is :func:`drawn_implementation`."""
    names = ex.actual_keys
    fixed = dict(fixed or {})
    unknown = sorted(set(fixed) - set(names))
    if unknown:
        raise ConfigError(f"unknown fixed parameter(s) {', '.join(unknown)}; allowed: {', '.join(names)}")
    center = {**ex.nominal_params, **fixed}
    if params is not None:
        if spread:
            raise ConfigError("give either explicit params or a spread, not both")
        table = _explicit_table(params, names, center, draws)
        return UncertaintySet(names, center, {}, dist), table, len(table[names[0]])
    if draws is None:
        raise ConfigError("give the number of draws (--draws N)")
    spread = default_spread(ex) if spread is None else spread
    return with_implementation(names, center, spread, dist, implementation)[0], None, draws


def drawn_implementation(uset: UncertaintySet, implementation):
    """``implementation`` prepared for the implementation parameters ``uset`` draws (the force
    history sized for the largest drawn delay); unchanged when it draws none."""
    extra = [k for k in uset.names if k in DRAWN_PARAMETERS]
    if not extra:
        return implementation
    bounds = uset.bounds()
    return implementation.for_bounds({k: bounds[k] for k in extra})


def sweep_config(ex, name, gains, settings, method, uset, table, seed, layout, trajectories,
                 traj_points, engine=None, trajectory_engine=None) -> dict:
    """The JSON configuration of a sweep (``sweep.json``): what its results depend on, the engines
    included (a resume or a shard computed with another engine is refused, never mixed)."""
    return json.loads(json.dumps({
        "format": FORMAT,
        "system": ex.name,
        "system_source": system_record(ex),
        "engine": None if engine is None else engine.to_dict(),
        "trajectory_engine": None if trajectory_engine is None else trajectory_engine.to_dict(),
        "section": ex.section,
        "controller": name,
        "gains": {k: np.asarray(v).tolist() for k, v in gains.items()},
        "uncertainty": uset.to_dict(),
        "bounds": uset.bounds(),
        "nominal": dict(ex.nominal_params),
        "explicit_params_sha256": None if table is None else params_digest(table),
        "seed": seed,
        "prng": PRNG,
        "draws": layout.draws,
        "chunk": layout.chunk,
        "chunk_layout": layout.to_dict(),
        "simulation": {**settings.to_dict(), "method": method},
        "trajectories": {"count": trajectories, "points": traj_points},
        "coordinates": list(ex.coordinates),
        "coordinate_unit": ex.unit,
    }))


def make_setup(example, controller=None, gains=None, *, draws=None, spread=None, dist="uniform",
               seed=0, fixed=None, params=None, chunk=1000, settings=None, method=None,
               trajectories=0, traj_points=201, implementation=None, backend=None,
               **solver_options) -> SweepSetup:
    """Validate :func:`~smcjax.studies.sweep.run_sweep`'s arguments into a :class:`SweepSetup`.

    ``solver_options``: ``t1, dt, rtol, atol, solver, max_steps`` (or one ``settings``);
    ``implementation``: a digital implementation (the sampled-data engine; recorded in ``engine``).
    """
    ex = resolve_system(example) if isinstance(example, str) else example
    name = controller or ex.default_controller
    all_gains = {**ex.gains.get(name, {}), **dict(gains or {})}
    ctrl = make_controller(name, all_gains)
    ctrl.check_dimension(len(ex.coordinates))
    settings = resolve_settings(ex, settings, **solver_options)
    seed = check_seed(seed)
    implementation = implementation_for(ex, implementation)  # + the model's actuator limits
    uset, table, n_draws = resolve_draws(ex, draws=draws, spread=spread, dist=dist, fixed=fixed, params=params,
                                         implementation=implementation)
    implementation = drawn_implementation(uset, implementation)
    layout = ChunkLayout(n_draws, chunk)
    if int(trajectories) != trajectories or trajectories < 0:
        raise ConfigError(f"trajectories (--trajectories) must be an integer >= 0, got {trajectories!r}")
    trajectories = int(min(int(trajectories), layout.draws))
    if trajectories and int(traj_points) < 2:
        raise ConfigError(f"traj_points must be >= 2, got {traj_points}")
    engine, why = select_engine(settings, ex.problem(), ctrl, method="auto" if method is None else method,
                                implementation=implementation, forward_only=backend is None, draws=n_draws)
    if backend is not None:
        engine, why = _forced_backend(engine, why, backend)
    if implementation is not None and trajectories:
        raise ConfigError("saved trajectories (trajectories > 0, --plot) are not available for a digital "
                          "implementation (the sampled loop keeps none); give trajectories=0")
    traj_engine = select_engine(settings, method="diffrax")[0] if trajectories else None
    config = sweep_config(ex, name, all_gains, settings, method, uset, table, seed, layout,
                          trajectories, int(traj_points), engine, traj_engine)
    return SweepSetup(ex, name, all_gains, ctrl, settings, method, engine, why, traj_engine, uset, table, seed,
                      layout, trajectories, int(traj_points), config, config_digest(config))


def check_shard(shard) -> tuple[int, int] | None:
    """``--shard K/N`` (a ``"K/N"`` string or a ``(K, N)`` pair) as ``(K, N)`` with 0 <= K < N; None stays None."""
    if shard is None:
        return None
    text = shard if isinstance(shard, str) else None
    if text is not None:
        parts = text.split("/")
        try:
            shard = tuple(int(p) for p in parts) if len(parts) == 2 else None
        except ValueError:
            shard = None
    ok = (isinstance(shard, (tuple, list)) and len(shard) == 2
          and all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) for v in shard))
    if not ok or not (shard[1] >= 1 and 0 <= shard[0] < shard[1]):
        raise ConfigError(f"--shard must be K/N with integers 0 <= K < N (e.g. 0/4), got {text or shard!r}")
    return int(shard[0]), int(shard[1])


def config_differences(old: Mapping, new: Mapping) -> list[str]:
    """The top-level keys in which two ``sweep.json`` configurations differ, sorted."""
    return sorted(k for k in set(old) | set(new) if old.get(k) != new.get(k))


def _implementation_of(engine: Mapping | None) -> Implementation | str:
    """The digital implementation a recorded engine ran (:data:`CONTINUOUS`: a continuous-loop
    engine, even for a system whose description asks for a digital one: ``--continuous``)."""
    record = None if engine is None else engine.get("implementation")
    return CONTINUOUS if record is None else Implementation.from_dict(record)


def _forced_backend(engine, why: str, backend: str):
    """``engine`` with the kernel loop's ``backend`` (``"xla"``/``"c"``) as given."""
    if backend not in BACKENDS[:2]:
        raise ConfigError(f"backend (--backend) must be one of {', '.join(BACKENDS[:2])}, got {backend!r}")
    if not isinstance(engine, (FixedStep, Adaptive)):
        raise ConfigError(f"backend (--backend) applies to the fixed-step and adaptive kernels, not the "
                          f"{engine.kind!r} engine")
    return dataclasses.replace(engine, backend=backend), f"{why}; loop backend {backend!r} (given)"


def setup_from_config(config: Mapping, params: Mapping[str, np.ndarray] | None = None) -> SweepSetup:
    """The :class:`SweepSetup` that a ``sweep.json`` configuration describes (for merges and Dask workers).

    Rebuilt with :func:`make_setup` from the recorded system (its source, rebuilt and checked by
    :func:`~smcjax.systems.system_from_record`: a study file's sweep merges in a fresh process),
    controller, gains, uncertainty set
    (its centre as ``fixed``), seed, chunk layout and solver settings, and checked: the rebuilt
    configuration must equal ``config`` (a different smcjax version, or an edited file, is
    refused naming the differing keys).  A sweep of explicit ``params`` needs them again.
    """
    if config.get("format") != FORMAT:
        raise ConfigError(f"sweep.json is format {config.get('format')!r}, this smcjax reads {FORMAT!r}")
    if config.get("explicit_params_sha256") is not None and params is None:
        raise ConfigError("this sweep was run on explicit params: give the same params again")
    unc, sim = config["uncertainty"], dict(config["simulation"])
    method = sim.pop("method", None)
    source = config.get("system_source")
    system = config["system"] if source is None else system_from_record(source)
    uset = UncertaintySet(unc["names"], unc["center"], unc["spread"], unc["dist"], unc.get("intervals") or {})
    physical = {k: v for k, v in unc["center"].items() if k not in DRAWN_PARAMETERS}
    setup = make_setup(
        system, config["controller"], config["gains"], draws=config["draws"],
        spread=None if params is not None else uset.spread_argument(), dist=unc["dist"], seed=config["seed"],
        fixed=physical, params=params, chunk=config["chunk"], settings=SolverSettings(**sim),
        method=method, trajectories=config["trajectories"]["count"],
        traj_points=config["trajectories"]["points"],
        implementation=_implementation_of(config.get("engine")),
        backend=(config.get("engine") or {}).get("backend"))
    diff = config_differences(config, setup.config)
    if diff:
        raise ConfigError(f"sweep.json does not describe a sweep this smcjax can rebuild (differs in: "
                          f"{', '.join(diff)}); merge it with the smcjax version that ran it")
    return setup


__all__ = ["FORMAT", "LANES", "ChunkLayout", "SweepSetup", "check_shard", "check_tolerances", "config_differences",
           "config_digest", "drawn_implementation", "make_setup", "params_digest", "resolve_draws", "resolve_settings",
           "setup_from_config", "sweep_config"]
