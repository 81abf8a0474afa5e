"""Closed-loop simulation of the nominal and the uncertain actual system together (Sect. 3).

One ODE carries both systems, driven by the same reference force Q^c computed from the nominal
state (Eq. (8)):

    nominal  M q̈ = Q + Q^c                                   (Eq. (13))
    actual   M_a q̈_c = Q_a + Q^c + M u,  u = u(e, ė, ∫e)       (Eqs. (15)-(16)), e = q_c − q (Eq. (17))

plus running metrics, so no dense output is needed: ∫e (the controllers' integral term), the
control cost ΔE_i = ∫|u_i| dt (Eq. (58)) and ∫e_i² dt as quadratures, and — updated after every
accepted step by a thin wrapper around the diffrax solver — max|e_i|, max|ė_i|, max|u_i|, the
total variation Σ|u_i(t_{k+1}) − u_i(t_k)| (chattering) and max ‖δq̈‖∞ of Eq. (20) (the Γ
estimate of Fig. 7).  The step-size controller's error norm sees only the dynamic states.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
from jaxtyping import Array, ArrayLike, Float

from smcjax.constraints import Constraint, check_constraint
from smcjax.controllers import Controller
from smcjax.fecm import constraint_force
from smcjax.mechanics import MechanicalSystem, check_mass_matrix
from smcjax.metrics import Metrics

STATUS_NAMES: tuple[str, ...] = tuple(diffrax.RESULTS._name_to_item.keys())


class TrackingProblem(eqx.Module):
    """A nominal model, the actual (uncertain) system, the requirements φ and the initial state.

    The actual system starts from the same state as the nominal one unless ``qc0``/``qcd0`` are
    given.  Shapes, finiteness and positive definiteness of both mass matrices are checked at
    construction (with concrete values).
    """

    nominal: MechanicalSystem
    actual: MechanicalSystem
    constraint: Constraint
    q0: Array = eqx.field(converter=jnp.asarray)
    qd0: Array = eqx.field(converter=jnp.asarray)
    qc0: Array | None = None
    qcd0: Array | None = None
    t0: float = eqx.field(static=True, default=0.0)

    def __check_init__(self):
        q0, qd0 = self.q0, self.qd0
        if q0.ndim != 1 or qd0.shape != q0.shape:
            raise ValueError(
                f"TrackingProblem: q0 and qd0 must be vectors of the same length, got shapes "
                f"{q0.shape} and {qd0.shape}"
            )
        for name in ("qc0", "qcd0"):
            v = getattr(self, name)
            if v is not None and jnp.shape(v) != q0.shape:
                raise ValueError(f"TrackingProblem: {name} must have shape {q0.shape}, got {jnp.shape(v)}")
        if all(isinstance(x, (np.ndarray, jax.Array)) and not isinstance(x, jax.core.Tracer)
               for x in (q0, qd0)):
            check_mass_matrix(self.nominal, q0, self.t0, name="nominal system")
            check_mass_matrix(self.actual, self.actual_initial_state()[0], self.t0, name="actual system")
            if not isinstance(jax.tree_util.tree_leaves(self.constraint), jax.core.Tracer):
                check_constraint(self.constraint, q0, qd0, self.t0)

    @property
    def n(self) -> int:
        """Number of generalised coordinates."""
        return self.q0.shape[-1]

    def actual_initial_state(self):
        qc0 = self.q0 if self.qc0 is None else jnp.asarray(self.qc0)
        qcd0 = self.qd0 if self.qcd0 is None else jnp.asarray(self.qcd0)
        return qc0, qcd0


class Monitors(eqx.Module):
    """Running extrema and the discrete total variation, updated after each accepted step."""

    max_abs_error: Array
    max_abs_error_rate: Array
    max_abs_control: Array
    total_variation: Array
    u_prev: Array
    max_uncertainty_inf_norm: Array


class ClosedLoopState(eqx.Module):
    """The ODE state: nominal (q, q̇), actual (q_c, q̇_c), ∫e, controller state, quadratures."""

    q: Array
    qd: Array
    qc: Array
    qcd: Array
    e_int: Array
    ctrl: Array
    control_cost: Array  # ΔE_i = ∫|u_i| dt, Eq. (58)
    ise: Array  # ∫ e_i² dt
    monitors: Monitors


class Signals(NamedTuple):
    """Everything the closed loop computes at one instant."""

    qdd: Array  # nominal acceleration, Eq. (7)/(13)
    qcdd: Array  # actual acceleration, Eq. (16)
    e: Array
    e_dot: Array
    u: Array
    ctrl_dot: Array
    Qc: Array  # Eq. (8)
    Qu: Array  # Q^u = M u
    dqdd: Array  # δq̈, Eq. (20)


def closed_loop_signals(problem: TrackingProblem, controller: Controller, t, y: ClosedLoopState) -> Signals:
    """Evaluate Eqs. (7), (8), (13), (16), (17) and (20) at (t, y)."""
    nom, act = problem.nominal, problem.actual
    q, qd, qc, qcd = y.q, y.qd, y.qc, y.qcd
    M = nom.mass_matrix(q, t)
    M_inv = nom.inverse_mass_matrix(q, t)
    a = M_inv @ nom.forces(q, qd, t)
    A, b = problem.constraint.matrices(q, qd, t)
    Qc = constraint_force(M_inv, a, A, b)
    qdd = a + M_inv @ Qc
    e, e_dot = qc - q, qcd - qd
    u, ctrl_dot = controller(e, e_dot, y.e_int, M, M_inv, y.ctrl)
    Qu = M @ u
    Ma_inv = act.inverse_mass_matrix(qc, t)
    a_a = Ma_inv @ act.forces(qc, qcd, t)
    qcdd = a_a + Ma_inv @ (Qc + Qu)
    dqdd = (a_a - a) + (Ma_inv - M_inv) @ Qc
    return Signals(qdd, qcdd, e, e_dot, u, ctrl_dot, Qc, Qu, dqdd)


def _vector_field(t, y: ClosedLoopState, args):
    problem, controller = args
    sig = closed_loop_signals(problem, controller, t, y)
    zeros = jax.tree_util.tree_map(jnp.zeros_like, y.monitors)
    return ClosedLoopState(
        q=y.qd, qd=sig.qdd, qc=y.qcd, qcd=sig.qcdd, e_int=sig.e, ctrl=sig.ctrl_dot,
        control_cost=jnp.abs(sig.u), ise=sig.e**2, monitors=zeros,
    )


def _update_monitors(mon: Monitors, sig: Signals) -> Monitors:
    return Monitors(
        max_abs_error=jnp.maximum(mon.max_abs_error, jnp.abs(sig.e)),
        max_abs_error_rate=jnp.maximum(mon.max_abs_error_rate, jnp.abs(sig.e_dot)),
        max_abs_control=jnp.maximum(mon.max_abs_control, jnp.abs(sig.u)),
        total_variation=mon.total_variation + jnp.abs(sig.u - mon.u_prev),
        u_prev=sig.u,
        max_uncertainty_inf_norm=jnp.maximum(
            mon.max_uncertainty_inf_norm, jnp.max(jnp.abs(sig.dqdd))
        ),
    )


def _is_imex(solver) -> bool:
    return isinstance(getattr(solver, "tableau", None), diffrax.MultiButcherTableau)


def ode_norm(y: ClosedLoopState) -> Array:
    """RMS norm over the dynamic states only (quadratures and monitors do not steer the step)."""
    return optx.rms_norm((y.q, y.qd, y.qc, y.qcd, y.e_int, y.ctrl))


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
        y1 = eqx.tree_at(lambda y: y.monitors, y1, _update_monitors(y0.monitors, sig))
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
    status: Array  # index into STATUS_NAMES; 0 = successful
    diverged: Array  # True when the solve failed or any metric is not finite

    def status_name(self) -> str:
        """The diffrax status as a name (concrete, unbatched results only)."""
        return STATUS_NAMES[int(self.status)]


def initial_state(problem: TrackingProblem, controller: Controller) -> ClosedLoopState:
    """y(t₀), with the monitors initialised from the signals at t₀."""
    n = problem.n
    dtype = jnp.result_type(problem.q0.dtype, float)
    q0 = problem.q0.astype(dtype)
    qd0 = problem.qd0.astype(dtype)
    qc0, qcd0 = (v.astype(dtype) for v in problem.actual_initial_state())
    zeros = jnp.zeros(n, dtype)
    mon = Monitors(zeros, zeros, zeros, zeros, zeros, jnp.zeros((), dtype))
    y = ClosedLoopState(q0, qd0, qc0, qcd0, zeros, controller.init_state(n).astype(dtype),
                        zeros, zeros, mon)
    sig = closed_loop_signals(problem, controller, problem.t0, y)
    mon = _update_monitors(mon, sig)
    mon = eqx.tree_at(lambda m: m.total_variation, mon, zeros)
    return eqx.tree_at(lambda s: s.monitors, y, mon)


def _default_max_steps(t0, t1, dt, adaptive) -> int:
    if adaptive:
        return 10_000_000
    return int(math.ceil((t1 - t0) / dt * (1 + 1e-12))) + 2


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
      :func:`smcjax.stability.check_step`) raises a :class:`~smcjax.stability.StepStabilityWarning`
      (concrete inputs only; nothing is checked inside jit/vmap/grad).
    """
    fixed = rtol is None and (stepsize_controller is None
                              or isinstance(stepsize_controller, diffrax.ConstantStepSize))
    if fixed and dt is not None:
        from smcjax.stability import warn_if_unstable

        warn_if_unstable(problem, controller, dt, diffrax.Dopri5() if solver is None else solver)
    return _simulate(problem, controller, t1=t1, dt=dt, solver=solver, rtol=rtol, atol=atol,
                     stepsize_controller=stepsize_controller, save_ts=save_ts,
                     max_steps=max_steps, adjoint=adjoint)


@eqx.filter_jit
def _simulate(problem, controller, *, t1, dt, solver, rtol, atol, stepsize_controller, save_ts,
              max_steps, adjoint) -> SimulationResult:
    solver = diffrax.Dopri5() if solver is None else solver
    t0 = problem.t0
    if (rtol is None) != (atol is None):
        raise ValueError("simulate: give both rtol and atol for adaptive stepping, or neither")
    adaptive = rtol is not None or stepsize_controller is not None
    if stepsize_controller is None:
        if rtol is not None:
            stepsize_controller = diffrax.PIDController(rtol=rtol, atol=atol, norm=ode_norm)
        else:
            if dt is None or not dt > 0:
                raise ValueError(f"simulate: fixed-step integration needs dt > 0, got dt = {dt}")
            stepsize_controller = diffrax.ConstantStepSize()
    if not t1 > t0:
        raise ValueError(f"simulate: need t1 > t0 = {t0}, got t1 = {t1}")
    if max_steps is None:
        max_steps = _default_max_steps(t0, t1, dt, adaptive)
    y0 = initial_state(problem, controller)
    args = (problem, controller)
    if save_ts is None:
        saveat = diffrax.SaveAt(t1=True)
    else:
        saveat = diffrax.SaveAt(
            subs=[diffrax.SubSaveAt(t1=True), diffrax.SubSaveAt(ts=save_ts, fn=_save_trajectory)]
        )
    if _is_imex(solver):
        raise ValueError(f"simulate: IMEX solver {type(solver).__name__} is not supported (an "
                         "IMEX split gave wrong results); use an implicit solver such as "
                         "diffrax.Kvaerno5() or an explicit one")
    sol = diffrax.diffeqsolve(
        diffrax.ODETerm(_vector_field),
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
    status = sol.result._value
    diverged = (status != 0) | ~metrics.all_finite()
    return SimulationResult(
        metrics=metrics,
        final_state=final,
        trajectory=trajectory,
        num_steps=sol.stats["num_steps"],
        num_accepted_steps=sol.stats["num_accepted_steps"],
        num_rejected_steps=sol.stats["num_rejected_steps"],
        status=status,
        diverged=diverged,
    )
