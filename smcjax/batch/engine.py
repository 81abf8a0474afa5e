"""Integration engines as values, and the one rule that chooses them (:func:`select_engine`).

An engine says *how* a batch of closed loops (nominal Eq. (13) + actual Eq. (16)) is integrated,
the way diffrax takes ``solver=``, ``stepsize_controller=`` and ``adjoint=`` values:

* :class:`FixedStep` — the batched fixed-step explicit Runge–Kutta kernel
  (:mod:`smcjax.batch.fixed_step`; the paper's Sect. 4.1 set-up, DP5 with h = 1e-4);
* :class:`Adaptive` — the per-draw error-controlled kernel (:mod:`smcjax.batch.adaptive`):
  explicit pairs (Dopri5, Tsit5) or the stiff Rosenbrock methods (Rodas5P, Rodas4, ROS3P),
  differentiated in forward mode (``jax.jacfwd``) or by its checkpointed reverse-mode loop;
* :class:`Diffrax` — ``jax.vmap`` of :func:`smcjax.closedloop.simulate.simulate` (any diffrax
  solver, saved trajectories, diffrax adjoints): the escape hatch;
* :class:`Sampled` — the digital implementation (sample period, zero-order hold, delay, noise,
  actuator limits; :mod:`smcjax.closedloop.implementation`): each period integrated with fixed
  explicit Runge–Kutta sub-steps (:mod:`smcjax.batch.sampled`), chosen whenever an
  ``implementation`` is given.

Every engine has ``run(build, params, controller)`` (a batched
:class:`~smcjax.closedloop.simulate.SimulationResult`), ``value_and_grad(fun)`` in its AD mode,
``to_dict()`` (what studies
record, and what a sweep's hashed configuration holds).

:func:`select_engine` is the only place that applies the eligibility rules, the stiffness choice
(:func:`~smcjax.batch.adaptive.choose_method`) and the forward/reverse gradient choice; sweeps,
tuning, the worst-case search and the command line all ask it.
"""

from __future__ import annotations

import dataclasses
import json
import math
import numbers
from collections.abc import Callable, Mapping
from typing import Any, ClassVar

import diffrax
import equinox as eqx
import jax

from smcjax.batch._native import available as native_available
from smcjax.batch.adaptive import ADAPTIVE_METHODS, EXPLICIT, choose_method, simulate_adaptive_batch_from_params
from smcjax.batch.fixed_step import BACKENDS as BACKENDS
from smcjax.batch.fixed_step import SCALARISE_MAX_N, simulate_fixed_step_batch_from_params
from smcjax.batch.rosenbrock import ROSENBROCK
from smcjax.batch.sampled import simulate_sampled_batch_from_params
from smcjax.closedloop.implementation import Implementation
from smcjax.closedloop.simulate import SimulationResult, simulate
from smcjax.closedloop.tableau import fixed_grid_steps, tableau_of
from smcjax.control.controllers import Controller
from smcjax.errors import ConfigError
from smcjax.model.problem import TrackingProblem

#: the ``method`` values :func:`select_engine` accepts besides a kernel method name
METHODS = ("auto", "diffrax", "fixed-step", "adaptive", "sampled")
#: every ``method`` value: an engine, or an adaptive-kernel method name (forces :class:`Adaptive`)
ENGINE_METHODS = tuple(dict.fromkeys((*METHODS, *(m for m in ADAPTIVE_METHODS if m != "auto"))))
#: what :func:`select_engine` is asked for: a plain (forward) run, or the run inside a differentiated function
PURPOSES = ("simulate", "gradient")
#: the adaptive kernel is differentiated in forward mode (``jax.jacfwd``, one tangent per
#: differentiated scalar) when at most this many scalars are differentiated, else in reverse mode
#: (benchmarks/gradient_adaptive.py and benchmarks/README.md give the measured costs)
FORWARD_MODE_MAX_INPUTS = 8

# options of each engine (simulate_batch keywords); anything else is diffrax-only
_COMMON = frozenset({"t1", "dt", "solver", "max_steps"})
_FIXED_ONLY = frozenset({"unroll", "chunk_size", "checkpoint_every", "lower_linalg", "backend"})
_ADAPTIVE_ONLY = frozenset({"rtol", "atol", "adaptive_method", "pcoeff", "icoeff", "linsolve", "extrema",
                            "stage_loop", "gradients", "checkpoints", "lower_linalg", "fixed_nominal", "backend"})


def _given(kw: Mapping) -> set[str]:
    return {k for k, v in kw.items() if v is not None}


def _pair_name(solver) -> str | None:
    """The adaptive kernel's name for an explicit diffrax pair (``None``: not one it has)."""
    if solver is None:
        return "dopri5"
    for name, cls in EXPLICIT.items():
        if type(solver) is cls:
            return name
    return None


def fixed_step_eligible(kw: Mapping) -> tuple[bool, str]:
    """Whether the keywords ``kw`` can run on :class:`FixedStep`, and why not."""
    extra = sorted(_given(kw) - _COMMON - _FIXED_ONLY)
    if extra:
        return False, f"options {', '.join(extra)} need diffrax"
    dt = kw.get("dt", 1e-4)
    if dt is None:
        return False, "dt=None (adaptive step) needs diffrax"
    solver = kw.get("solver")
    if tableau_of(solver) is None:
        return False, f"{type(solver).__name__} is not an explicit Runge-Kutta method"
    max_steps = kw.get("max_steps")
    if max_steps is not None:
        try:
            n = fixed_grid_steps(0.0, float(kw.get("t1", 10.0)), float(dt))
        except ValueError:
            return True, ""  # let the kernel raise the clear error
        if max_steps < n:
            return False, f"max_steps={max_steps} < {n} steps (diffrax reports max_steps_reached)"
    return True, ""


def adaptive_eligible(kw: Mapping) -> tuple[bool, str]:
    """Whether the keywords ``kw`` can run on :class:`Adaptive`, and why not."""
    extra = sorted(_given(kw) - _COMMON - _ADAPTIVE_ONLY)
    if extra:
        return False, f"options {', '.join(extra)} need diffrax"
    if kw.get("rtol") is None or kw.get("atol") is None:
        return False, "the adaptive kernel needs rtol and atol"
    if kw.get("adaptive_method") is None and _pair_name(kw.get("solver")) is None:
        return False, (f"{type(kw.get('solver')).__name__} is not one of the kernel's explicit pairs "
                       f"({', '.join(EXPLICIT)}); give adaptive_method (e.g. 'rodas5p') for a stiff "
                       "Rosenbrock method")
    return True, ""


def _solver_label(solver) -> str:
    return "dopri5" if solver is None else type(solver).__name__.lower()


class Engine(eqx.Module):
    """How a batch of closed loops is integrated (abstract): see the module docstring."""

    kind: ClassVar[str] = ""
    t1: eqx.AbstractVar[float]

    def run(self, build: Callable[[Any], TrackingProblem], params: Any, controller: Controller, *,
            batch_controller: bool = False, draw_index=None) -> SimulationResult:
        """The batched result of ``build(params[i])`` under ``controller``; ``draw_index``: the draws'
        global indices (only the sampled loop's noise streams use them)."""
        raise NotImplementedError


    @property
    def gradients(self) -> str:
        """The AD mode of :meth:`value_and_grad`: ``"reverse"`` or ``"forward"``."""
        return "reverse"

    def value_and_grad(self, fun: Callable, has_aux: bool = False) -> Callable:
        """``jax.value_and_grad(fun, has_aux=has_aux)`` w.r.t. the first argument, in this engine's
        AD mode (forward mode: ``jax.jacfwd``, one tangent per scalar of that argument)."""
        if self.gradients == "reverse":
            return jax.value_and_grad(fun, has_aux=has_aux)

        def value_and_grad(x, *args):
            def value(y):
                out = fun(y, *args)
                return (out[0] if has_aux else out), out

            grad, out = jax.jacfwd(value, has_aux=True)(x)
            return out, grad

        return value_and_grad

    def to_dict(self) -> dict:
        raise NotImplementedError


def _record(d: dict) -> dict:
    return {k: v for k, v in d.items() if v is not None}


class FixedStep(Engine):
    """The batched fixed-step explicit Runge–Kutta kernel (:mod:`smcjax.batch.fixed_step`).

    ``dt``: the step (the uniform grid h = (t1 − t0)/n ≤ dt); ``solver``: an explicit diffrax
    Runge–Kutta solver (default Dormand–Prince 5); ``lower_linalg``: the scalarised loop body
    (``False``: ``vmap`` of the per-draw step, what reverse mode differentiates);
    ``checkpoint_every``: steps per gradient checkpoint; ``unroll``, ``chunk_size`` as the kernel;
    ``backend``: ``"xla"`` (the default), ``"c"`` (the scalarised step as generated C, forward
    runs only: :func:`~smcjax.batch.fixed_step.simulate_fixed_step_batch`) or ``"auto"`` (C where
    it applies and builds, else XLA: what :func:`select_engine` picks for runs that are never
    differentiated, ``forward_only=True``).
    """

    kind: ClassVar[str] = "fixed-step"
    t1: float = eqx.field(static=True)
    dt: float = eqx.field(static=True)
    solver: Any = eqx.field(static=True, default=None)
    unroll: int | None = eqx.field(static=True, default=None)
    chunk_size: int | None = eqx.field(static=True, default=None)
    checkpoint_every: int | None = eqx.field(static=True, default=None)
    lower_linalg: bool | None = eqx.field(static=True, default=None)
    backend: str | None = eqx.field(static=True, default=None)

    def _kw(self) -> dict:
        return _record({"t1": self.t1, "dt": self.dt, "solver": self.solver, "unroll": self.unroll,
                        "chunk_size": self.chunk_size, "checkpoint_every": self.checkpoint_every,
                        "lower_linalg": self.lower_linalg, "backend": self.backend})

    def run(self, build, params, controller, *, batch_controller=False, draw_index=None) -> SimulationResult:
        return simulate_fixed_step_batch_from_params(build, params, controller, batch_controller=batch_controller,
                                                     **self._kw())

    def to_dict(self) -> dict:
        return _record({"engine": self.kind, "method": _solver_label(self.solver), "t1": self.t1, "dt": self.dt,
                        "gradients": self.gradients, "unroll": self.unroll, "chunk_size": self.chunk_size,
                        "checkpoint_every": self.checkpoint_every, "lower_linalg": self.lower_linalg,
                        # the loop's code generator changes round-off only: recorded when forced
                        "backend": None if self.backend in (None, "auto") else self.backend})


class Adaptive(Engine):
    """The per-draw adaptive kernel (:func:`smcjax.batch.adaptive.simulate_adaptive_batch`).

    ``method``: ``"dopri5"``, ``"tsit5"``, ``"rodas5p"``, ``"rodas4"`` or ``"ros3p"``;
    ``rtol``/``atol``: the error tolerances; ``dt0``: the first step (None: diffrax's estimate);
    ``gradients``: ``"forward"`` (a ``lax.while_loop``, ``jax.jacfwd``) or ``"reverse"`` (the
    loop bounded by ``max_steps`` with ``checkpoints`` stored states); ``backend``: the loop in
    ``"xla"`` (default), as generated C (``"c"``, forward runs only) or ``"auto"`` (C where it
    applies and builds: what :func:`select_engine` picks for a never-differentiated run of an
    explicit pair); the other fields as the kernel.
    """

    kind: ClassVar[str] = "adaptive"
    t1: float = eqx.field(static=True)
    rtol: float = eqx.field(static=True)
    atol: float = eqx.field(static=True)
    method: str = eqx.field(static=True, default="dopri5")
    dt0: float | None = eqx.field(static=True, default=None)
    max_steps: int | None = eqx.field(static=True, default=None)
    mode: str = eqx.field(static=True, default="forward")
    checkpoints: int | None = eqx.field(static=True, default=None)
    options: tuple = eqx.field(static=True, default=())  # (name, value) pairs: pcoeff, icoeff, linsolve, ...
    backend: str | None = eqx.field(static=True, default=None)

    def __check_init__(self):
        if self.method not in ADAPTIVE_METHODS or self.method == "auto":
            raise ConfigError(f"Adaptive: method must be one of "
                              f"{', '.join(m for m in ADAPTIVE_METHODS if m != 'auto')}, got {self.method!r}")
        if self.mode not in ("forward", "reverse"):
            raise ConfigError(f"Adaptive: gradients must be 'forward' or 'reverse', got {self.mode!r}")
        if self.backend is not None and self.backend not in BACKENDS:
            raise ConfigError(f"Adaptive: backend must be one of {', '.join(BACKENDS)}, got {self.backend!r}")

    @property
    def gradients(self) -> str:
        return self.mode

    def run(self, build, params, controller, *, batch_controller=False, draw_index=None) -> SimulationResult:
        kw = _record({"t1": self.t1, "rtol": self.rtol, "atol": self.atol, "dt0": self.dt0,
                      "max_steps": self.max_steps, "gradients": self.mode, "checkpoints": self.checkpoints,
                      "backend": self.backend})
        return simulate_adaptive_batch_from_params(build, params, controller, batch_controller=batch_controller,
                                                   method=self.method, **kw, **dict(self.options))

    def to_dict(self) -> dict:
        return _record({"engine": self.kind, "method": self.method, "t1": self.t1, "rtol": self.rtol,
                        "atol": self.atol, "dt0": self.dt0, "max_steps": self.max_steps, "gradients": self.mode,
                        "checkpoints": self.checkpoints, **dict(self.options),
                        # the loop's code generator changes round-off only: recorded when forced
                        "backend": None if self.backend in (None, "auto") else self.backend})


class Diffrax(Engine):
    """``jax.vmap`` of :func:`smcjax.closedloop.simulate.simulate` with ``options`` (its keywords:
    ``dt``, ``solver``, ``rtol``/``atol``, ``max_steps``, ``save_ts``, ``stepsize_controller``,
    ``adjoint``, ...): any diffrax solver, saved trajectories and diffrax adjoints."""

    kind: ClassVar[str] = "diffrax"
    t1: float = eqx.field(static=True)
    options: dict = eqx.field(default_factory=dict)

    def run(self, build, params, controller, *, batch_controller=False, draw_index=None) -> SimulationResult:
        def one(p, c):
            return simulate(build(p), c, t1=self.t1, **self.options)

        return eqx.filter_vmap(one, in_axes=(0, 0 if batch_controller else None))(params, controller)

    def to_dict(self) -> dict:
        out = {"engine": self.kind, "method": _solver_label(self.options.get("solver")), "t1": self.t1,
               "gradients": self.gradients}
        for k, v in self.options.items():
            if k in ("solver", "save_ts") or v is None:
                continue
            if isinstance(v, diffrax.RecursiveCheckpointAdjoint):
                v = f"RecursiveCheckpointAdjoint(checkpoints={v.checkpoints})"
            elif not isinstance(v, (int, float, str, bool)):
                v = type(v).__name__
            out[k] = v
        if self.options.get("save_ts") is not None:
            out["save_ts"] = len(self.options["save_ts"])
        return out


def as_engine(engine) -> Engine:
    """``engine`` itself, or the :func:`select_engine` choice for settings / ``simulate_batch`` keywords."""
    return engine if isinstance(engine, Engine) else select_engine(engine)[0]


class Sampled(Engine):
    """The sampled-data loop of a digital ``implementation``
    (:func:`smcjax.batch.sampled.simulate_sampled_batch_from_params`): each sample period Ts
    integrated with ⌈Ts/``dt``⌉ explicit Runge–Kutta sub-steps of ``solver`` (default
    Dormand–Prince 5) under the held force; reverse-mode differentiable.  A draw's measurement noise
    is keyed by its global index (``draw_index``), so chunking never changes it."""

    kind: ClassVar[str] = "sampled"
    t1: float = eqx.field(static=True)
    dt: float = eqx.field(static=True)
    implementation: Any = None
    solver: Any = eqx.field(static=True, default=None)
    #: the kernel's small-linear-algebra lowering (``"scalar"``: 3.5x faster forward runs,
    #: benchmarks/sampled.py; :func:`differentiated` takes ``"none"``, quicker to compile)
    lower_linalg: str = eqx.field(static=True, default="scalar")

    def run(self, build, params, controller, *, batch_controller=False, draw_index=None) -> SimulationResult:
        return simulate_sampled_batch_from_params(build, params, controller, self.implementation, t1=self.t1,
                                                  dt=self.dt, solver=self.solver, batch_controller=batch_controller,
                                                  draw_index=draw_index, lower_linalg=self.lower_linalg)

    def to_dict(self) -> dict:
        return {"engine": self.kind, "method": _solver_label(self.solver), "t1": self.t1, "dt": self.dt,
                "gradients": self.gradients, "implementation": self.implementation.to_dict()}


#: the largest sub-step of the sampled loop when the set-up gives no fixed step (adaptive set-ups)
DEFAULT_SUB_STEP = 1e-4


def sampled_sub_step(kw: Mapping) -> float:
    """The sampled loop's largest sub-step for a set-up's keywords: its ``dt`` (the fixed step, or
    an adaptive set-up's initial step), else :data:`DEFAULT_SUB_STEP`."""
    return float(kw["dt"]) if kw.get("dt") is not None else DEFAULT_SUB_STEP


def engine_key(engine: Engine) -> str:
    """A key of ``engine`` for in-process caches (its record, and for diffrax the options' reprs)."""
    extra = sorted((k, repr(v)) for k, v in engine.options.items()) if isinstance(engine, Diffrax) else []
    return json.dumps([engine.to_dict(), extra, repr(getattr(engine, "solver", None))], sort_keys=True, default=repr)


def _keywords(settings) -> dict:
    """``simulate_batch`` keywords of ``settings`` (a SolverSettings-like value or a mapping)."""
    if hasattr(settings, "simulate_kwargs"):
        return settings.simulate_kwargs()
    if isinstance(settings, Mapping):
        return dict(settings)
    raise ConfigError(f"select_engine: settings must be a SolverSettings or a mapping of simulate keywords, "
                      f"got {type(settings).__name__}")


def _check_checkpoints(checkpoints) -> None:
    if checkpoints is not None and (isinstance(checkpoints, bool) or not isinstance(checkpoints, numbers.Integral)
                                    or checkpoints < 1):
        raise ConfigError(f"checkpoints must be a positive integer (or None), got {checkpoints!r}")


def select_engine(settings, problem: TrackingProblem | None = None, controller: Controller | None = None, *,
                  method: str = "auto", purpose: str = "simulate", inputs: int | None = None,
                  gradients: str = "auto", checkpoints: int | None = None,
                  implementation=None, forward_only: bool = False,
                  draws: int | None = None) -> tuple[Engine, str]:
    """The engine for ``settings`` and why: the one place that decides.

    ``settings``: a :class:`~smcjax.closedloop.settings.SolverSettings` or ``simulate_batch``
    keywords (``t1``, ``dt``, ``rtol``/``atol``, ``solver``, ``max_steps`` and engine options).

    * ``method="auto"``: a fixed explicit step → :class:`FixedStep`; tolerances with no
      diffrax-only option (``save_ts``, ``stepsize_controller``, ``adjoint``, ...) and an explicit
      pair (or ``adaptive_method``) → :class:`Adaptive` with the method
      :func:`~smcjax.batch.adaptive.choose_method` picks on the nominal ``problem`` and
      ``controller`` (Rodas5P for stiff loops; without them the pair of ``solver``); anything
      else → :class:`Diffrax`;
    * ``"fixed-step"``, ``"adaptive"``, ``"diffrax"`` force that engine (a clear error when the
      options do not fit it); a kernel method name (``"rodas5p"``, ``"dopri5"``, ...) forces
      :class:`Adaptive` with it;
    * ``purpose="gradient"``: the engine for a differentiated run — the fixed-step kernel's vmapped
      loop (``lower_linalg=False``) with one checkpoint per ⌈n/``checkpoints``⌉ steps; the
      adaptive kernel in forward mode when ``inputs`` (differentiated scalars) ≤
      :data:`FORWARD_MODE_MAX_INPUTS`, else its checkpointed reverse mode (``gradients`` forces
      one); diffrax with ``RecursiveCheckpointAdjoint(checkpoints)``;
    * ``implementation`` (a digital :class:`~smcjax.closedloop.implementation.Implementation`):
      :class:`Sampled`, sub-steps of at most the set-up's ``dt`` (:func:`sampled_sub_step`) with its
      explicit ``solver``; ``method`` must then be ``"auto"`` or ``"sampled"``;
    * ``forward_only`` (a run that is never differentiated, e.g. a sweep): the fixed-step kernel's
      loop, or the adaptive kernel's loop for an explicit pair, as generated C (``backend="auto"``)
      on a CPU backend where a C compiler exists, the system has at most
      :data:`~smcjax.batch.fixed_step.SCALARISE_MAX_N` joints and no backend is given.
    """
    kw = _keywords(settings)
    if implementation is not None:
        return _sampled(kw, implementation, method, purpose, gradients)
    given_mode = kw.get("gradients")
    if "method" in kw:  # a method already in the keywords is the caller's choice
        given_method = kw.pop("method")
        method = given_method if method == "auto" else method
    method = str(method).lower()
    if method not in ENGINE_METHODS:
        raise ConfigError(f"method must be one of {', '.join(ENGINE_METHODS)}, got {method!r}")
    if purpose not in PURPOSES:
        raise ConfigError(f"select_engine: purpose must be one of {', '.join(PURPOSES)}, got {purpose!r}")
    if method in ADAPTIVE_METHODS and method != "auto":
        kw["adaptive_method"], method, why = method, "adaptive", f"{method}: given as the method"
    else:
        why = f"{method}: given as the method"
    if method == "auto":
        if fixed_step_eligible(kw)[0]:
            method, why = "fixed-step", "fixed step: the fixed-step kernel"
        elif adaptive_eligible(kw)[0]:
            method, why = "adaptive", "tolerances: the per-draw adaptive kernel"
        else:
            method, why = "diffrax", f"diffrax ({adaptive_eligible(kw)[1] or fixed_step_eligible(kw)[1]})"
    if method == "sampled":
        raise ConfigError("method 'sampled' needs a digital implementation (implementation=..., --sample-period)")
    if method == "adaptive":
        engine, why = _adaptive(kw, problem, controller, why)
    else:
        bad = sorted(_given(kw) & (_ADAPTIVE_ONLY - _COMMON - {"rtol", "atol", "lower_linalg", "backend"}))
        if bad:
            raise ConfigError(f"method {method!r}: {', '.join(bad)} only apply to 'adaptive'")
        if method == "fixed-step":
            engine, why = _fixed(kw, why)
        else:
            bad = sorted(_given(kw) & _FIXED_ONLY)
            if bad:
                raise ConfigError(f"method 'diffrax': {', '.join(bad)} only apply to 'fixed-step'")
            engine = Diffrax(float(kw.pop("t1", 10.0)), kw)
    if forward_only and purpose == "simulate" and isinstance(engine, (FixedStep, Adaptive)):
        engine, why = _native_choice(engine, problem, why, draws)
    if purpose == "gradient":
        if gradients == "auto" and isinstance(engine, Adaptive) and given_mode is not None:
            gradients = given_mode  # simulate_batch(..., gradients="reverse") is the caller's choice
        engine, mode = differentiated(engine, inputs=inputs, gradients=gradients, checkpoints=checkpoints)
        why = f"{why}; {mode}"
    return engine, why


def _sampled(kw: dict, implementation, method: str, purpose: str, gradients: str) -> tuple[Sampled, str]:
    if not isinstance(implementation, Implementation):
        raise ConfigError(f"implementation must be an smcjax Implementation, got {type(implementation).__name__}")
    if str(kw.pop("method", method)).lower() not in ("auto", "sampled") or method not in ("auto", "sampled"):
        raise ConfigError(f"method {method!r}: a digital implementation runs on the sampled-data loop; "
                          "give method 'auto' (or 'sampled')")
    if purpose == "gradient" and gradients == "forward":
        raise ConfigError("gradients='forward' needs the adaptive kernel, not the sampled loop")
    solver = kw.get("solver")
    if tableau_of(solver) is None:
        raise ConfigError(f"the sampled loop integrates each period with an explicit Runge-Kutta method; "
                          f"{type(solver).__name__} has none")
    dt = sampled_sub_step(kw)
    ts = implementation.sample_period
    why = (f"digital implementation: Ts = {ts:g} s, zero-order hold, ⌈Ts/dt⌉ = {math.ceil(ts / dt - 1e-9)} "
           f"{_solver_label(solver)} sub-step(s) of at most {dt:g} s per period")
    if purpose == "gradient":
        why += "; reverse mode through its loop"
    return Sampled(float(kw.get("t1", 10.0)), dt, implementation, solver), why


#: a forward Rosenbrock run (a sweep) takes the generated-C loop from this much work on
#: (draws × t₁ in simulated seconds).  Its first build costs more than XLA's compile: measured
#: whole process at 1,024 draws × 10 s (benchmarks/engine.py --whole-process, empty caches) the C
#: path took 69.2 s on the triple pendulum and 62.4 s on the spherical one against XLA's 53.7–58.4 s
#: and 33.4–34.0 s, i.e. ~45 s more of scalarising, cc and compile; its run is 1/4–1/7 of XLA's
#: (triple pendulum 4.3–8.6 against 24–36 ms per draw and 10 s; spherical 1.3–2.2 against 6.5–15).
#: Break-even for the first sweep: ~16k-24k draw-seconds (triple), ~80k (spherical); later sweeps
#: of the same system reuse the build (tolerances, t₁ and draws are not part of it)
NATIVE_ROSENBROCK_DRAW_SECONDS = 50_000.0


def _native_choice(engine, problem, why: str, draws: int | None = None):
    """``backend="auto"`` for a forward-only fixed-step run, or an adaptive run of an explicit
    pair, where the generated-C loop applies; for a Rosenbrock method when the run has at least
    :data:`NATIVE_ROSENBROCK_DRAW_SECONDS` of work (``draws`` × t₁; unknown ``draws``: XLA's
    loop).  ``backend="c"`` forces it."""
    ok, _ = native_available()
    ok = ok and jax.default_backend() == "cpu"  # on an accelerator XLA's loop stays on the device
    small_stiff = False  # a forward Rosenbrock run below the work threshold
    if isinstance(engine, Adaptive):
        opts = dict(engine.options)
        work = None if draws is None else float(draws) * float(engine.t1)
        forward = engine.mode == "forward" and opts.get("lower_linalg", True) is not False
        small_stiff = forward and engine.method in ROSENBROCK and (work is None
                                                                     or work < NATIVE_ROSENBROCK_DRAW_SECONDS)
        fits = forward and (engine.method in EXPLICIT or (engine.method in ROSENBROCK and not small_stiff))
    else:
        fits = engine.lower_linalg is not False and engine.checkpoint_every is None
    if (engine.backend is not None or not ok
            or (problem is not None and problem.n > SCALARISE_MAX_N)):
        return engine, why
    if small_stiff:
        size = ("its size is not known here" if work is None else
                f"{draws} draws × {engine.t1:g} s = {work:g} draw-seconds")
        return engine, (f"{why}; XLA's loop (a Rosenbrock method's generated C pays for its one-off build "
                        f"from {NATIVE_ROSENBROCK_DRAW_SECONDS:g} draw-seconds on, {size}; backend='c' forces it)")
    if not fits:
        return engine, why
    return (dataclasses.replace(engine, backend="auto"),
            f"{why}; its loop as generated C (the system's cc; XLA where the translation does not apply)")


def _fixed(kw: dict, why: str) -> tuple[FixedStep, str]:
    ok, no = fixed_step_eligible(kw)
    if not ok:
        raise ConfigError(f"method 'fixed-step': {no}")
    kw = dict(kw)
    kw.pop("max_steps", None)
    return FixedStep(float(kw.pop("t1", 10.0)), float(kw.pop("dt", 1e-4)), **kw), why


def _adaptive(kw, problem, controller, why) -> tuple[Adaptive, str]:
    """:func:`select_engine` for the adaptive kernel: its method (given, by stiffness, or the pair)."""
    kw = dict(kw)
    name = kw.pop("adaptive_method", None)
    name = None if name == "auto" else (None if name is None else str(name).lower())
    solver = kw.pop("solver", None)
    if name is None and problem is not None and controller is not None and kw.get("rtol") is not None \
            and kw.get("atol") is not None:
        name, reason = choose_method(problem, controller, float(kw.get("t1", 10.0)), kw["rtol"], kw["atol"])
        why = f"{why}; {reason}"
    elif name is None:
        name = _pair_name(solver)
        if name is None:
            raise ConfigError(f"{type(solver).__name__} is not one of the adaptive kernel's explicit pairs "
                              f"({', '.join(EXPLICIT)}); give a kernel method (e.g. 'rodas5p')")
    if name not in ADAPTIVE_METHODS:
        raise ConfigError(f"adaptive_method must be one of {', '.join(ADAPTIVE_METHODS)}, got {name!r}")
    ok, no = adaptive_eligible({**kw, "adaptive_method": name})
    if not ok:
        raise ConfigError(f"method 'adaptive': {no}")
    mode = kw.pop("gradients", None) or "forward"
    engine = Adaptive(t1=float(kw.pop("t1", 10.0)), rtol=float(kw.pop("rtol")), atol=float(kw.pop("atol")),
                      method=name, dt0=kw.pop("dt", None), max_steps=kw.pop("max_steps", None), mode=mode,
                      checkpoints=kw.pop("checkpoints", None), backend=kw.pop("backend", None),
                      options=tuple(sorted((k, v) for k, v in kw.items() if v is not None)))
    return engine, why


def differentiated(engine: Engine, *, inputs: int | None = None, gradients: str = "auto",
                   checkpoints: int | None = None, fixed_nominal: bool = False) -> tuple[Engine, str]:
    """The engine a differentiated run of ``engine`` uses, and the AD mode's reason (the one rule).

    :class:`FixedStep`: reverse mode through its vmapped loop (``lower_linalg=False``: the
    scalarised loop's numbers to round-off, quicker to compile), one checkpoint per
    ⌈n/``checkpoints``⌉ steps; :class:`Adaptive`: forward mode (``jax.jacfwd``) when ``inputs``
    (the differentiated scalars) ≤ :data:`FORWARD_MODE_MAX_INPUTS`, else its checkpointed
    reverse mode with ``checkpoints`` stored states (``gradients`` forces one); :class:`Diffrax`:
    ``RecursiveCheckpointAdjoint(checkpoints)`` unless an adjoint is given.

    ``fixed_nominal``: the caller differentiates only inputs that do not enter the nominal system
    of Eq. (13) (gains, actual parameters: tuning and the worst-case search), so the adaptive
    kernel holds the nominal states out of the derivative
    (:func:`~smcjax.batch.adaptive.simulate_adaptive_batch`'s ``fixed_nominal``): the same
    gradient from a smaller program.
    """
    if gradients not in ("auto", "forward", "reverse"):
        raise ConfigError(f"gradients must be 'auto', 'forward' or 'reverse', got {gradients!r}")
    _check_checkpoints(checkpoints)
    if isinstance(engine, Adaptive):
        if engine.backend == "c":
            raise ConfigError("backend 'c' (the generated-C loop) runs forward only: a differentiated run "
                              "needs backend 'xla' (or None)")
        engine = dataclasses.replace(engine, backend=None)  # "auto": XLA's loop, which JAX differentiates
        if gradients == "auto":
            few = inputs is not None and inputs <= FORWARD_MODE_MAX_INPUTS
            mode = "forward" if few else "reverse"
            why = (f"forward mode: {inputs} differentiated scalar(s) <= {FORWARD_MODE_MAX_INPUTS}" if few else
                   "reverse mode: " + ("the number of differentiated scalars is unknown" if inputs is None else
                                       f"{inputs} differentiated scalars > {FORWARD_MODE_MAX_INPUTS}"))
        else:
            mode, why = gradients, f"{gradients} mode: given"
        ckpt = engine.checkpoints if engine.checkpoints is not None else checkpoints
        out = dataclasses.replace(engine, mode=mode, checkpoints=ckpt if mode == "reverse" else None)
        if fixed_nominal:
            out = dataclasses.replace(out, options=tuple(sorted({**dict(out.options), "fixed_nominal": True}.items())))
            why += "; the nominal motion (Eq. (13)) held out of the derivative"
        return out, why
    if gradients == "forward":
        raise ConfigError(f"gradients='forward' needs the adaptive kernel, not {engine.kind!r}")
    if isinstance(engine, FixedStep):
        every = engine.checkpoint_every
        if checkpoints is not None and every is None:
            every = max(1, math.ceil(fixed_grid_steps(0.0, engine.t1, engine.dt) / int(checkpoints)))
        out = dataclasses.replace(engine, lower_linalg=False if engine.lower_linalg is None else engine.lower_linalg,
                                  checkpoint_every=every)
        return out, "reverse mode through its loop"
    if isinstance(engine, Sampled):  # the plain vmapped body: the lowered one's gradient programs compiled 3-4x slower
        return dataclasses.replace(engine, lower_linalg="none"), "reverse mode through its loop"
    if isinstance(engine, Diffrax):
        if "adjoint" in engine.options:
            return engine, "reverse mode by the given adjoint"
        return (Diffrax(engine.t1, {**engine.options,
                                    "adjoint": diffrax.RecursiveCheckpointAdjoint(checkpoints=checkpoints)}),
                "reverse mode by RecursiveCheckpointAdjoint")
    raise ConfigError(f"differentiated: unknown engine {type(engine).__name__}")


__all__ = ["Adaptive", "BACKENDS", "DEFAULT_SUB_STEP", "Diffrax", "ENGINE_METHODS", "Engine", "FORWARD_MODE_MAX_INPUTS",
           "FixedStep", "METHODS", "PURPOSES", "Sampled", "adaptive_eligible", "as_engine", "differentiated",
           "engine_key", "fixed_step_eligible", "sampled_sub_step", "select_engine"]
