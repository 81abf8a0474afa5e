"""Closed-loop simulation of the nominal and the uncertain actual system together (Sect. 3).

:func:`simulate` integrates the state of :mod:`smcjax.closedloop.signals` (nominal Eq. (13) +
actual Eq. (16) + ∫e + ΔE_i of Eq. (58) + ∫e_i²) with any diffrax solver; a thin wrapper
(:class:`MonitoredSolver`) updates the running monitors after every accepted step.  The
step-size controller's error norm sees only the dynamic states.
"""

from __future__ import annotations

import math

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from smcjax.closedloop.divergence import DIVERGED, DIVERGENCE_REASONS, check_divergence
from smcjax.closedloop.metrics import Metrics
from smcjax.closedloop.settings import MAX_FIXED_STEPS
from smcjax.closedloop.signals import (
    ClosedLoopState,
    closed_loop_signals,
    initial_state,
    ode_norm,
    update_monitors,
    vector_field,
)
from smcjax.closedloop.stability import warn_if_unstable
from smcjax.closedloop.tableau import fixed_grid_steps
from smcjax.control.controllers import Controller
from smcjax.errors import ConfigError
from smcjax.model.problem import TrackingProblem


def _is_imex(solver) -> bool:
    return isinstance(getattr(solver, "tableau", None), diffrax.MultiButcherTableau)


#: the statuses of ``SimulationResult.status`` (0 = successful): diffrax's solver statuses, then
#: ``"diverged"`` (index 14, :data:`~smcjax.closedloop.divergence.DIVERGED_STATUS`) for a run the
#: solver finished but :func:`~smcjax.closedloop.divergence.check_divergence` flags
STATUS_NAMES: tuple[str, ...] = (
    "successful", "max_steps_reached", "singular", "breakdown", "stagnation", "conlim",
    "nonfinite_input", "nonlinear_max_steps_reached", "nonlinear_divergence", "nonfinite",
    "dt_min_reached", "event_occurred", "max_steps_rejected", "internal_error", DIVERGED,
)


def status_index(result) -> Array:
    """The index into :data:`STATUS_NAMES` of a (batched) ``diffrax.RESULTS`` value."""
    idx = jnp.zeros(jnp.shape(result == diffrax.RESULTS.successful), jnp.int32)
    for i, name in enumerate(STATUS_NAMES[1:], start=1):
        if name == DIVERGED:  # ours, not diffrax's
            continue
        member = getattr(diffrax.RESULTS, name, None)
        if member is not None:
            idx = jnp.where(result == member, i, idx)
    return idx


class MonitoredSolver(diffrax.AbstractWrappedSolver):
    """Wraps any diffrax solver; after each step it updates the running monitors of the state.

    Rejected steps are discarded by diffrax together with their monitor updates, so the extrema
    are taken over accepted steps only.  The monitors' error estimate is zero.
    """

    solver: diffrax.AbstractSolver

    @property
    def term_structure(self):
        return self.solver.term_structure

    @property
    def interpolation_cls(self):  # pyright: ignore
        return self.solver.interpolation_cls

    @property
    def term_compatible_contr_kwargs(self):
        return self.solver.term_compatible_contr_kwargs

    @property
    def root_finder(self):
        return self.solver.root_finder

    @property
    def root_find_max_steps(self):
        return self.solver.root_find_max_steps

    def order(self, terms):
        return self.solver.order(terms)

    def strong_order(self, terms):
        return self.solver.strong_order(terms)

    def error_order(self, terms):
        return self.solver.error_order(terms)

    def init(self, terms, t0, t1, y0, args):
        return self.solver.init(terms, t0, t1, y0, args)

    def step(self, terms, t0, t1, y0, args, solver_state, made_jump):
        y1, y_error, dense_info, solver_state, result = self.solver.step(
            terms, t0, t1, y0, args, solver_state, made_jump
        )
        problem, controller = args
        sig = closed_loop_signals(problem, controller, t1, y1)
        y1 = eqx.tree_at(lambda y: y.monitors, y1, update_monitors(y0.monitors, sig))
        if y_error is not None:
            y_error = eqx.tree_at(
                lambda y: y.monitors, y_error, jax.tree_util.tree_map(jnp.zeros_like, y_error.monitors)
            )
        return y1, y_error, dense_info, solver_state, result

    def func(self, terms, t0, y0, args):
        return self.solver.func(terms, t0, y0, args)


class Trajectory(eqx.Module):
    """Signals saved at the requested times (for figures; metrics never need it)."""

    ts: Array
    q: Array
    qd: Array
    qc: Array
    qcd: Array
    e: Array
    e_dot: Array
    u: Array
    Qc: Array
    Qu: Array
    dqdd: Array
    residual: Array  # φ at the nominal state
    residual_actual: Array  # φ at the actual state


def _save_trajectory(t, y, args):
    problem, controller = args
    sig = closed_loop_signals(problem, controller, t, y)
    phi = problem.constraint.residual
    return Trajectory(
        ts=t, q=y.q, qd=y.qd, qc=y.qc, qcd=y.qcd, e=sig.e, e_dot=sig.e_dot, u=sig.u,
        Qc=sig.Qc, Qu=sig.Qu, dqdd=sig.dqdd, residual=phi(y.q, y.qd, t),
        residual_actual=phi(y.qc, y.qcd, t),
    )


class SimulationResult(eqx.Module):
    """Metrics, final state, solver statistics and (optionally) a saved trajectory."""

    metrics: Metrics
    final_state: ClosedLoopState
    trajectory: Trajectory | None
    num_steps: Array
    num_accepted_steps: Array
    num_rejected_steps: Array
    status: Array  # index into STATUS_NAMES; 0 = successful, 14 = diverged (solver finished)
    diverged: Array  # smcjax.closedloop.divergence.check_divergence: solver failed, NaN/inf or max|e| > bound
    divergence_reason: Array | None = None  # index into DIVERGENCE_REASONS (0 = not diverged)

    def status_name(self) -> str:
        """The status as a name (concrete, unbatched results only)."""
        return STATUS_NAMES[int(self.status)]

    def divergence_reason_name(self) -> str:
        """Why the run diverged, as a name of ``DIVERGENCE_REASONS`` (concrete, unbatched results only)."""
        if self.divergence_reason is not None:
            return DIVERGENCE_REASONS[int(self.divergence_reason)]
        if not bool(self.diverged):  # a kernel that does not record the reason
            return "none"
        return "solver" if STATUS_NAMES[int(self.status)] not in ("successful", DIVERGED) else "nonfinite"


#: the step cap of an adaptive :func:`simulate` when ``max_steps`` is not given
ADAPTIVE_MAX_STEPS: int = 10_000_000


def _uniform_step(t0, t1, dt):
    """h = (t₁ − t₀)/n with n = :func:`~smcjax.closedloop.tableau.fixed_grid_steps`: diffrax 0.7's
    ``ConstantStepSize`` takes a first step dt0 and then steps of (t₁ − t₀)/n, so a dt that does
    not divide t₁ − t₀ would give a non-uniform grid that the fixed-step kernel does not share."""
    return (t1 - t0) / fixed_grid_steps(float(t0), float(t1), float(dt))


def _default_max_steps(t0, t1, dt, adaptive) -> int:
    if adaptive:
        return ADAPTIVE_MAX_STEPS
    steps = (t1 - t0) / dt
    if not steps <= MAX_FIXED_STEPS:  # also catches an overflow to inf (t1 = 1e300, dt = 1e-300)
        raise ConfigError(f"simulate: (t1 - t0)/dt = {steps:.3g} fixed steps; at most {MAX_FIXED_STEPS:.0e} "
                          "are supported: choose a shorter t1 or a larger dt")
    return int(math.ceil(steps * (1 + 1e-12))) + 2


def simulate(
    problem: TrackingProblem,
    controller: Controller,
    *,
    t1: float = 10.0,
    dt: float | None = 1e-4,
    solver: diffrax.AbstractSolver | None = None,
    rtol: float | None = None,
    atol: float | None = None,
    stepsize_controller: diffrax.AbstractStepSizeController | None = None,
    save_ts: Float[ArrayLike, " k"] | None = None,
    max_steps: int | None = None,
    adjoint: diffrax.AbstractAdjoint | None = None,
    implementation=None,
) -> SimulationResult:
    """Integrate nominal Eq. (13) and actual Eq. (16) together from ``problem.t0`` to ``t1``.

    * Fixed step (default, the paper's Sect. 4.1 set-up): Dormand–Prince 5 with ``dt = 1e-4``.
    * Adaptive: give ``rtol`` and ``atol`` (the paper's Sect. 4.2 uses 1e-8, 1e-12); ``dt`` is
      then the initial step (``None`` lets diffrax choose).  Or pass any ``stepsize_controller``.
    * ``solver``: any diffrax ODE solver (``Kvaerno5()`` etc. for stiff gains).
    * ``save_ts``: times at which to save a :class:`Trajectory` (figures); metrics do not need it.

    Gains and parameters are traced (changing their values never recompiles); ``t1``, ``dt``,
    tolerances and the solver are compile-time configuration.  Works under ``jax.vmap`` and
    ``jax.grad`` (through :class:`diffrax.RecursiveCheckpointAdjoint` by default).  Failures are
    reported in ``status``/``diverged`` rather than raised.

    * IMEX solvers (``KenCarp3/4/5()``) are refused: an IMEX split with the feedback M_a⁻¹ M u of
      Eq. (19) implicit was tried and, on the triple pendulum (paper gains, 1 s, rtol 1e-6), took
      3.8e5 steps (2.3e5 rejected) and missed max|e| by ~30 % while reporting success.  Use the
      fully implicit ``Kvaerno5()`` for stiff gains (within 0.04 % of the explicit reference).
    * A fixed explicit step outside the solver's stability region for the closed loop (at q₀,
      :func:`~smcjax.closedloop.stability.check_step`) raises a
      :class:`~smcjax.closedloop.stability.StepStabilityWarning`
      (concrete inputs only; nothing is checked inside jit/vmap/grad).
    * Gains of the wrong length (e.g. ``b`` of length 2 for n = 3) raise a ``ConfigError`` naming
      the gain and the expected shape; ``diverged`` follows
      :func:`~smcjax.closedloop.divergence.check_divergence` (solver failure, NaN/inf, or max|e|
      beyond 100 system sizes), with ``status`` ``"diverged"`` when the solver itself succeeded.
    * ``implementation``: a :class:`~smcjax.closedloop.implementation.Implementation` (sample
      period, zero-order hold, delay, noise, actuator limits) runs the sampled-data loop of
      :func:`~smcjax.closedloop.sampled.simulate_sampled` instead (``dt`` is then its largest
      sub-step, ``solver`` an explicit method); ``None`` (default) is the continuous loop above.
    """
    if implementation is not None:
        return _simulate_implementation(problem, controller, implementation, t1=t1, dt=dt, solver=solver,
                                        rtol=rtol, atol=atol, stepsize_controller=stepsize_controller,
                                        save_ts=save_ts, max_steps=max_steps, adjoint=adjoint)
    controller.check_dimension(problem.n)
    fixed = rtol is None and (stepsize_controller is None
                              or isinstance(stepsize_controller, diffrax.ConstantStepSize))
    if fixed and dt is not None:
        warn_if_unstable(problem, controller, dt, diffrax.Dopri5() if solver is None else solver)
    return _simulate(problem, controller, t1=t1, dt=dt, solver=solver, rtol=rtol, atol=atol,
                     stepsize_controller=stepsize_controller, save_ts=save_ts,
                     max_steps=max_steps, adjoint=adjoint)


#: the sampled-data loop :func:`smcjax.closedloop.sampled.simulate_sampled`, registered by that module
#: (which builds on :class:`SimulationResult` here, so this module cannot import it); the package
#: ``smcjax.closedloop`` imports it, so it is always set once ``simulate`` can be imported
_SAMPLED_LOOP = None


def _simulate_implementation(problem, controller, implementation, *, t1, dt, solver, rtol, atol,
                             stepsize_controller, save_ts, max_steps, adjoint):
    """``simulate(..., implementation=...)``: the sampled-data loop, refusing the continuous-only options."""
    given = [name for name, v in (("rtol", rtol), ("atol", atol), ("stepsize_controller", stepsize_controller),
                                  ("save_ts", save_ts), ("max_steps", max_steps), ("adjoint", adjoint))
             if v is not None]
    if given:
        raise ConfigError(f"simulate: {', '.join(given)} not supported with implementation= (the sampled loop "
                          "integrates each sample period with fixed explicit sub-steps of at most dt)")
    if _SAMPLED_LOOP is None:  # only if this module was loaded without its package
        raise ConfigError("simulate: the sampled-data loop (smcjax.closedloop.sampled) is not loaded")
    return _SAMPLED_LOOP(problem, controller, implementation, t1=t1, dt=dt, solver=solver)


@eqx.filter_jit
def _simulate(problem, controller, *, t1, dt, solver, rtol, atol, stepsize_controller, save_ts,
              max_steps, adjoint) -> SimulationResult:
    solver = diffrax.Dopri5() if solver is None else solver
    t0 = problem.t0
    if (rtol is None) != (atol is None):
        raise ConfigError("simulate: give both rtol and atol for adaptive stepping, or neither")
    adaptive = rtol is not None or stepsize_controller is not None
    if stepsize_controller is None:
        if rtol is not None:
            stepsize_controller = diffrax.PIDController(rtol=rtol, atol=atol, norm=ode_norm)
        else:
            if dt is None or not dt > 0:
                raise ConfigError(f"simulate: fixed-step integration needs dt > 0, got dt = {dt}")
            stepsize_controller = diffrax.ConstantStepSize()
    if not t1 > t0:
        raise ConfigError(f"simulate: need t1 > t0 = {t0}, got t1 = {t1}")
    if max_steps is None:
        max_steps = _default_max_steps(t0, t1, dt, adaptive)
    if not adaptive:
        dt = _uniform_step(t0, t1, dt)
    y0 = initial_state(problem, controller)
    args = (problem, controller)
    if save_ts is None:
        saveat = diffrax.SaveAt(t1=True)
    else:
        saveat = diffrax.SaveAt(
            subs=[diffrax.SubSaveAt(t1=True), diffrax.SubSaveAt(ts=save_ts, fn=_save_trajectory)]
        )
    if (not adaptive and isinstance(solver, diffrax.AbstractImplicitSolver)
            and not isinstance(getattr(solver.root_finder, "rtol", None), (int, float))):
        raise ConfigError(f"simulate: the implicit solver {type(solver).__name__} with a fixed step needs tolerances "
                          "for its Newton iterations: give rtol and atol (adaptive steps), or a root_finder with "
                          "rtol/atol")
    if _is_imex(solver):
        raise ConfigError(f"simulate: IMEX solver {type(solver).__name__} is not supported (an "
                         "IMEX split gave wrong results); use an implicit solver such as "
                         "diffrax.Kvaerno5() or an explicit one")
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(vector_field),
        MonitoredSolver(solver),
        t0,
        t1,
        dt,
        y0,
        args,
        saveat=saveat,
        stepsize_controller=stepsize_controller,
        adjoint=diffrax.RecursiveCheckpointAdjoint() if adjoint is None else adjoint,
        max_steps=max_steps,
        throw=False,
    )
    if save_ts is None:
        final, trajectory = sol.ys, None
    else:
        final, trajectory = sol.ys
    final = jax.tree_util.tree_map(lambda x: x[-1], final)
    metrics = Metrics.from_state(problem, final, t1)
    verdict = check_divergence(problem, metrics, final, status_index(sol.result))
    return SimulationResult(
        metrics=metrics,
        final_state=final,
        trajectory=trajectory,
        num_steps=sol.stats["num_steps"],
        num_accepted_steps=sol.stats["num_accepted_steps"],
        num_rejected_steps=sol.stats["num_rejected_steps"],
        status=verdict.status,
        diverged=verdict.diverged,
        divergence_reason=verdict.reason,
    )


__all__ = ["ADAPTIVE_MAX_STEPS", "STATUS_NAMES", "MonitoredSolver", "SimulationResult", "Trajectory", "simulate",
           "status_index"]
