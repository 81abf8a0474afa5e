"""Many closed-loop runs in one compiled computation.

``simulate_batch(build, params, controller)`` maps over the leading axis of every leaf of
``params`` (e.g. ``{"m": (N,), "g": (N,), "cd": (N,)}`` of uncertain draws), builds a
:class:`TrackingProblem` per draw with ``build(params_i)`` and simulates it with one controller
(or with a batch of controllers when ``batch_controller=True``).

The integration paths give the same :class:`~smcjax.closedloop.metrics.Metrics`:

* ``method="diffrax"``: ``jax.vmap`` of :func:`smcjax.simulate.simulate` (any diffrax solver,
  adaptive steps, saved trajectories, diffrax adjoints);
* ``method="fixed-step"``: the batched fixed-step explicit Runge–Kutta kernel of
  :mod:`smcjax.batch.fixed_step` (the sweep path: several times faster per draw);
* ``method="adaptive"``: the batched kernel with per-draw error-controlled steps of
  :mod:`smcjax.batch.adaptive` (explicit Dopri5/Tsit5 pairs or the stiff Rosenbrock methods
  Rodas5P/Rodas4/ROS3P, chosen by ``adaptive_method``; ``solver=Dopri5()``/``Tsit5()`` selects
  that pair; ``dt`` is the first step as in :func:`simulate`);
* ``method="auto"`` (default): the fixed-step kernel for a fixed-step explicit RK integration,
  the adaptive kernel for ``rtol``/``atol`` with an explicit pair (Dopri5, Tsit5 or no solver)
  and no diffrax-only option (``save_ts``, ``stepsize_controller``, ``adjoint``), else diffrax.
  The adaptive kernel's loop is differentiated in forward mode (``jax.jvp``); for ``jax.grad``
  pass ``gradients="reverse"`` (a checkpointed loop bounded by ``max_steps``) or use
  ``method="diffrax"``.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from collections.abc import Callable, Mapping
from typing import Any

import diffrax
import equinox as eqx
import jax

from smcjax.batch.adaptive import ADAPTIVE_METHODS, EXPLICIT, choose_method, simulate_adaptive_batch_from_params
from smcjax.batch.fixed_step import simulate_fixed_step_batch_from_params
from smcjax.closedloop.simulate import SimulationResult, simulate
from smcjax.closedloop.tableau import fixed_grid_steps, tableau_of
from smcjax.control.controllers import Controller
from smcjax.errors import ConfigError
from smcjax.model.problem import TrackingProblem

METHODS = ("auto", "diffrax", "fixed-step", "adaptive")

# simulate() keywords the fixed-step kernel understands; anything else sends "auto" to diffrax.
_FAST_KWARGS = frozenset(
    {"t1", "dt", "solver", "max_steps", "unroll", "chunk_size", "checkpoint_every", "lower_linalg"}
)
_KERNEL_ONLY = frozenset({"unroll", "chunk_size", "checkpoint_every", "lower_linalg"})
# simulate() keywords the adaptive kernel understands, and the options only it takes
_ADAPTIVE_KWARGS = frozenset({"t1", "dt", "solver", "rtol", "atol", "max_steps"})
_ADAPTIVE_ONLY = frozenset({"adaptive_method", "pcoeff", "icoeff", "linsolve", "extrema", "stage_loop",
                            "gradients", "checkpoints"})


def fixed_step_eligible(simulate_kwargs: dict) -> tuple[bool, str]:
    """Whether ``simulate_batch(..., **kwargs)`` can use the fixed-step kernel, and why not."""
    extra = sorted(k for k, v in simulate_kwargs.items() if k not in _FAST_KWARGS and v is not None)
    if extra:
        return False, f"options {', '.join(extra)} need diffrax"
    dt = simulate_kwargs.get("dt", 1e-4)
    if dt is None:
        return False, "dt=None (adaptive step) needs diffrax"
    solver = simulate_kwargs.get("solver")
    if tableau_of(solver) is None:
        return False, f"{type(solver).__name__} is not an explicit Runge-Kutta method"
    max_steps = simulate_kwargs.get("max_steps")
    if max_steps is not None:
        try:
            n = fixed_grid_steps(0.0, float(simulate_kwargs.get("t1", 10.0)), float(dt))
        except ValueError:
            return True, ""  # let the kernel raise the clear error
        if max_steps < n:
            return False, f"max_steps={max_steps} < {n} steps (diffrax reports max_steps_reached)"
    return True, ""


def _pair_name(solver) -> str | None:
    """The adaptive kernel's name for an explicit diffrax pair (``None``: not one it has)."""
    if solver is None:
        return "dopri5"
    for name, cls in EXPLICIT.items():
        if type(solver) is cls:
            return name
    return None


def adaptive_eligible(simulate_kwargs: dict) -> tuple[bool, str]:
    """Whether ``simulate_batch(..., **kwargs)`` can use the adaptive kernel, and why not."""
    extra = sorted(k for k, v in simulate_kwargs.items()
                   if k not in _ADAPTIVE_KWARGS | _ADAPTIVE_ONLY | {"lower_linalg"} and v is not None)
    if extra:
        return False, f"options {', '.join(extra)} need diffrax"
    if simulate_kwargs.get("rtol") is None or simulate_kwargs.get("atol") is None:
        return False, "the adaptive kernel needs rtol and atol"
    if simulate_kwargs.get("adaptive_method") is None and _pair_name(simulate_kwargs.get("solver")) is None:
        solver = simulate_kwargs.get("solver")
        return False, (f"{type(solver).__name__} is not one of the kernel's explicit pairs "
                       f"({', '.join(EXPLICIT)}); give adaptive_method (e.g. 'rodas5p') for a "
                       "stiff Rosenbrock method")
    return True, ""


def _adaptive(build, params, controller, batch_controller, simulate_kwargs):
    ok, why = adaptive_eligible(simulate_kwargs)
    if not ok:
        raise ConfigError(f"simulate_batch(method='adaptive'): {why}")
    kw = dict(simulate_kwargs)
    name = kw.pop("adaptive_method", None)
    solver = kw.pop("solver", None)
    name = _pair_name(solver) if name is None else str(name).lower()
    if name not in ADAPTIVE_METHODS:
        raise ConfigError(f"adaptive_method must be one of {', '.join(ADAPTIVE_METHODS)}, got {name!r}")
    kw["dt0"] = kw.pop("dt", 1e-4)  # simulate()'s dt is the first step of an adaptive run
    return simulate_adaptive_batch_from_params(build, params, controller,
                                               batch_controller=batch_controller, method=name, **kw)


def simulate_batch(
    build: Callable[[Any], TrackingProblem],
    params: Any,
    controller: Controller,
    *,
    batch_controller: bool = False,
    method: str = "auto",
    **simulate_kwargs,
) -> SimulationResult:
    """Vectorised :func:`simulate` over the leading axis of ``params``; results are batched.

    ``method``: ``"auto"`` (default), ``"diffrax"``, ``"fixed-step"`` or ``"adaptive"`` (see
    the module docstring).  The fixed-step kernel also accepts ``unroll`` (steps per loop
    iteration), ``chunk_size`` (draws per compiled call) and ``checkpoint_every`` (steps per
    gradient checkpoint); see :func:`smcjax.batch.fixed_step.simulate_fixed_step_batch`.  The
    adaptive kernel also accepts ``adaptive_method`` (``"dopri5"``, ``"tsit5"``, ``"rodas5p"``,
    ``"rodas4"``, ``"ros3p"``, ``"auto"``), ``pcoeff``/``icoeff``, ``linsolve`` and ``extrema``;
    see :func:`smcjax.batch.adaptive.simulate_adaptive_batch`.

    A draw that diverges is flagged in ``result.diverged[i]`` and does not affect the others
    (each draw is an independent lane).
    """
    if method not in METHODS:
        raise ConfigError(
            f"simulate_batch: method must be one of {', '.join(METHODS)}, got {method!r}"
        )
    if method == "auto":
        if fixed_step_eligible(simulate_kwargs)[0]:
            method = "fixed-step"
        elif adaptive_eligible(simulate_kwargs)[0]:
            method = "adaptive"
        else:
            method = "diffrax"
    if method == "adaptive":
        return _adaptive(build, params, controller, batch_controller, simulate_kwargs)
    bad = sorted(_ADAPTIVE_ONLY & {k for k, v in simulate_kwargs.items() if v is not None})
    if bad:
        raise ConfigError(f"simulate_batch(method={method!r}): {', '.join(bad)} only apply to 'adaptive'")
    if method == "fixed-step":
        kw = dict(simulate_kwargs)
        kw.pop("max_steps", None)
        ok, why = fixed_step_eligible(simulate_kwargs)
        if not ok:
            raise ConfigError(f"simulate_batch(method='fixed-step'): {why}")
        return simulate_fixed_step_batch_from_params(
            build, params, controller, batch_controller=batch_controller, **kw
        )
    bad = sorted(_KERNEL_ONLY & set(simulate_kwargs))
    if bad:
        raise ConfigError(
            f"simulate_batch(method='diffrax'): {', '.join(bad)} only apply to 'fixed-step'"
        )
    ctrl_axis = 0 if batch_controller else None

    def one(p, c):
        return simulate(build(p), c, **simulate_kwargs)

    return eqx.filter_vmap(one, in_axes=(0, ctrl_axis))(params, controller)


def example_builder(example, nominal: dict | None = None) -> Callable[[dict], TrackingProblem]:
    """``build(params)`` for a paper example: ``params`` holds (batched) actual parameters."""

    def build(params):
        return example.problem(actual=params, nominal=nominal)

    return build


#: engines of :func:`plan_gradients`: a ``simulate_batch`` method or an adaptive-kernel method name
GRADIENT_ENGINES = tuple(dict.fromkeys((*METHODS, *(m for m in ADAPTIVE_METHODS if m != "auto"))))
#: the adaptive kernel is differentiated in forward mode (``jax.jacfwd``, one tangent per
#: differentiated scalar) when at most this many scalars are differentiated, else in reverse mode.
#: Measured (benchmarks/gradient_adaptive.py, triple pendulum Γ = 40, Rodas5P, rtol 1e-7, 1 s, the
#: tune loss over 4 gains, rows interleaved, load 8-12 on 2 shared cores): value_and_grad / forward
#: run = 5.5x in forward mode (8 and 64 draws: 5.46x, 5.45x), 12-21x in reverse mode whatever the
#: checkpoints (62 to 2,516 stored states); forward mode costs ≈ 1 + 1.1 k forward runs for k
#: tangents, so it stays cheaper than reverse mode up to k ≈ 10
FORWARD_MODE_MAX_INPUTS = 8


@dataclasses.dataclass(frozen=True)
class GradientPlan:
    """How a batch of closed loops is simulated and differentiated (:func:`plan_gradients`).

    ``engine``: ``"fixed-step"``, ``"adaptive"`` or ``"diffrax"``; ``method``: the integrator
    (``"dopri5"``, ``"rodas5p"``, ...); ``gradients``: ``"reverse"`` or ``"forward"``;
    ``reason``: why; ``forward_kwargs``/``gradient_kwargs``: the ``simulate_batch`` keywords of a
    plain forward run and of a run inside the differentiated function (same numbers).
    """

    engine: str
    method: str
    gradients: str
    reason: str
    forward_kwargs: dict
    gradient_kwargs: dict

    def value_and_grad(self, fun: Callable, has_aux: bool = False) -> Callable:
        """``jax.value_and_grad(fun, has_aux=has_aux)`` (w.r.t. the first argument) in this plan's
        mode: reverse, or forward mode (``jax.jacfwd``: one tangent per scalar of that argument)."""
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
        """The record for result metadata (``tuning.json``): engine, method, mode, reason, options."""
        opts = {k: v for k, v in self.gradient_kwargs.items()
                if k in ("checkpoints", "checkpoint_every", "max_steps", "lower_linalg") and v is not None}
        adjoint = self.gradient_kwargs.get("adjoint")
        if isinstance(adjoint, diffrax.RecursiveCheckpointAdjoint):
            opts["adjoint"] = f"RecursiveCheckpointAdjoint(checkpoints={adjoint.checkpoints})"
        return {"engine": self.engine, "method": self.method, "gradients": self.gradients,
                "reason": self.reason, "options": opts}


def _solver_label(solver) -> str:
    return "dopri5" if solver is None else type(solver).__name__.lower()


def plan_gradients(
    simulate_kwargs: Mapping,
    problem: TrackingProblem | None = None,
    controller: Controller | None = None,
    *,
    engine: str = "auto",
    inputs: int | None = None,
    gradients: str = "auto",
    checkpoints: int | None = None,
) -> GradientPlan:
    """The batch engine and AD mode for differentiating ``simulate_batch(..., **simulate_kwargs)``.

    The one place where gradient-based studies (``smcjax tune``, the worst-case search and robust
    tuning's inner search) choose how to simulate and differentiate:

    * ``engine="auto"``: a fixed explicit step → the fixed-step kernel, reverse mode through its
      vmapped loop (``lower_linalg=False``: the scalarised loop's numbers to round-off, quicker to
      compile), one checkpoint per ⌈n/``checkpoints``⌉ steps when ``checkpoints`` is given;
      tolerances (``rtol``/``atol``) and no diffrax-only option → the per-draw adaptive kernel
      with the method :func:`~smcjax.batch.adaptive.choose_method` picks on ``problem`` /
      ``controller`` (Rodas5P for stiff loops; without them the explicit pair of ``solver``),
      or ``adaptive_method`` when given; anything else → diffrax (``jax.vmap(simulate)``,
      ``RecursiveCheckpointAdjoint(checkpoints)``);
    * ``engine``: ``"diffrax"``, ``"fixed-step"``, ``"adaptive"`` or a kernel method name
      (``"rodas5p"``, ``"dopri5"``, ...) forces that engine (the escape hatch is ``"diffrax"``);
    * ``gradients`` (adaptive kernel only; the others are reverse mode): ``"auto"`` → forward mode
      (``jax.jacfwd``) when ``inputs`` (the number of differentiated scalars) is at most
      :data:`FORWARD_MODE_MAX_INPUTS`, else reverse mode (the kernel's checkpointed loop,
      ``checkpoints`` states kept); measured: see the constant's comment.
    """
    kw = {k: v for k, v in simulate_kwargs.items() if k != "method"}
    if engine == "auto":  # a method already in the simulate keywords is the caller's choice
        engine = simulate_kwargs.get("method", "auto")
    engine = str(engine).lower()
    if engine not in GRADIENT_ENGINES:
        raise ConfigError(f"method must be one of {', '.join(GRADIENT_ENGINES)}, got {engine!r}")
    if gradients not in ("auto", "forward", "reverse"):
        raise ConfigError(f"gradients must be 'auto', 'forward' or 'reverse', got {gradients!r}")
    if checkpoints is not None and (isinstance(checkpoints, bool) or not isinstance(checkpoints, numbers.Integral)
                                    or checkpoints < 1):
        raise ConfigError(f"checkpoints must be a positive integer (or None), got {checkpoints!r}")
    if engine in ADAPTIVE_METHODS and engine != "auto":  # a kernel method name forces the adaptive kernel
        kw["adaptive_method"], engine, given = engine, "adaptive", f"{engine}: given as the method"
    else:
        given = f"{engine}: given as the method"
    if engine == "auto":
        if fixed_step_eligible(kw)[0]:
            engine, given = "fixed-step", "fixed step: the fixed-step kernel"
        elif adaptive_eligible(kw)[0]:
            engine, given = "adaptive", "tolerances: the per-draw adaptive kernel"
        else:
            engine, given = "diffrax", f"diffrax ({adaptive_eligible(kw)[1] or fixed_step_eligible(kw)[1]})"
    if engine == "adaptive":
        return _adaptive_plan(kw, problem, controller, given, inputs, gradients, checkpoints)
    if gradients == "forward":
        raise ConfigError(f"gradients='forward' needs the adaptive kernel, not {engine!r}")
    if engine == "fixed-step":
        ok, why = fixed_step_eligible(kw)
        if not ok:
            raise ConfigError(f"method 'fixed-step': {why}")
        grad = {**kw, "method": "fixed-step"}
        grad.setdefault("lower_linalg", False)
        if checkpoints is not None and "checkpoint_every" not in kw:
            n = fixed_grid_steps(0.0, float(kw.get("t1", 10.0)), float(kw.get("dt", 1e-4)))
            grad["checkpoint_every"] = max(1, math.ceil(n / int(checkpoints)))
        return GradientPlan("fixed-step", _solver_label(kw.get("solver")), "reverse",
                            f"{given}; reverse mode through its loop", {**kw, "method": "fixed-step"}, grad)
    grad = {**kw, "method": "diffrax"}
    grad.setdefault("adjoint", diffrax.RecursiveCheckpointAdjoint(checkpoints=checkpoints))
    return GradientPlan("diffrax", _solver_label(kw.get("solver")), "reverse",
                        f"{given}; reverse mode by RecursiveCheckpointAdjoint", {**kw, "method": "diffrax"}, grad)


def _adaptive_plan(kw, problem, controller, given, inputs, gradients, checkpoints) -> GradientPlan:
    """:func:`plan_gradients` for the adaptive kernel: its method, then the AD mode."""
    name = kw.get("adaptive_method")
    name = None if name == "auto" else name
    if (name is None and problem is not None and controller is not None and kw.get("rtol") is not None
            and kw.get("atol") is not None):
        name, why = choose_method(problem, controller, float(kw.get("t1", 10.0)), kw["rtol"], kw["atol"])
        given = f"{given}; {why}"
    elif name is None:
        name = _pair_name(kw.get("solver"))
        if name is None:
            raise ConfigError(f"{type(kw.get('solver')).__name__} is not one of the adaptive kernel's explicit "
                              f"pairs ({', '.join(EXPLICIT)}); give a kernel method (e.g. 'rodas5p')")
    ok, why = adaptive_eligible({**kw, "adaptive_method": name})
    if not ok:
        raise ConfigError(f"method 'adaptive': {why}")
    fwd = {**kw, "method": "adaptive", "adaptive_method": name}
    if gradients == "auto":
        few = inputs is not None and inputs <= FORWARD_MODE_MAX_INPUTS
        gradients = "forward" if few else "reverse"
        mode = (f"forward mode: {inputs} differentiated scalar(s) <= {FORWARD_MODE_MAX_INPUTS}" if few else
                "reverse mode: " + ("the number of differentiated scalars is unknown" if inputs is None else
                                    f"{inputs} differentiated scalars > {FORWARD_MODE_MAX_INPUTS}"))
    else:
        mode = f"{gradients} mode: given"
    grad = {**fwd, "gradients": gradients}
    if gradients == "reverse" and checkpoints is not None:
        grad.setdefault("checkpoints", int(checkpoints))
    return GradientPlan("adaptive", name, gradients, f"{given}; {mode}", fwd, grad)


__all__ = ["FORWARD_MODE_MAX_INPUTS", "GRADIENT_ENGINES", "METHODS", "GradientPlan", "adaptive_eligible",
           "example_builder", "fixed_step_eligible", "plan_gradients", "simulate_batch"]
