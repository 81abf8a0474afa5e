"""The closed loop at one instant: its state, its signals and the running monitors (Sect. 3).

One ODE carries both systems, driven by the same reference force Q^c computed from the nominal
state (Eq. (8)):

    nominal  M q̈ = Q + Q^c                                   (Eq. (13))
    actual   M_a q̈_c = Q_a + Q^c + M u,  u = u(e, ė, ∫e)       (Eqs. (15)-(16)), e = q_c − q (Eq. (17))

plus the quadratures ∫e (the controllers' integral term), ΔE_i = ∫|u_i| dt (Eq. (58)) and
∫e_i² dt, and the running monitors (max|e_i|, max|ė_i|, max|u_i|, the total variation
Σ|u_i(t_{k+1}) − u_i(t_k)|, max ‖δq̈‖∞ of Eq. (20) and the max and latest value of the gain on s,
Γ̂(t) for the adaptive SMCs), updated after every accepted step by
whichever integrator advances the state (:mod:`smcjax.closedloop.simulate`, :mod:`smcjax.batch`).
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import optimistix as optx
from jaxtyping import Array

from smcjax.control.controllers import Controller
from smcjax.model.fecm import constraint_force
from smcjax.model.problem import TrackingProblem

#: the integrated (dynamic and quadrature) fields of :class:`ClosedLoopState`, in order
DYNAMIC_FIELDS = ("q", "qd", "qc", "qcd", "e_int", "ctrl", "control_cost", "ise")


class Monitors(eqx.Module):
    """Running extrema and the discrete total variation, updated after each accepted step."""

    max_abs_error: Array
    max_abs_error_rate: Array
    max_abs_control: Array
    total_variation: Array
    u_prev: Array
    max_uncertainty_inf_norm: Array
    adapted_gain_max: Array  # max_t of the controller's gain on s (Controller.adapted_gain)
    adapted_gain_last: Array  # its value at the latest accepted step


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
    adapted_gain: Array  # the gain on s: Γ̂(t) of an adaptive SMC, else fixed (Controller.adapted_gain)


def closed_loop_signals(problem: TrackingProblem, controller: Controller, t, y: ClosedLoopState) -> Signals:
    """Evaluate Eqs. (7), (8), (13), (16), (17) and (20) at (t, y)."""
    nom, act = problem.nominal, problem.actual
    q, qd, qc, qcd = y.q, y.qd, y.qc, y.qcd
    M, Q = nom.mass_matrix_and_forces(q, qd, t)  # one pass: a robot's kinematics are shared by M and Q
    M_inv = nom.inverse_of_mass_matrix(M, q, t)
    a = M_inv @ Q
    A, b = problem.constraint.matrices(q, qd, t)
    Qc = constraint_force(M_inv, a, A, b)
    qdd = a + M_inv @ Qc
    e, e_dot = qc - q, qcd - qd
    u, ctrl_dot = controller(e, e_dot, y.e_int, M, M_inv, y.ctrl)
    Qu = M @ u
    M_a, Q_a = act.mass_matrix_and_forces(qc, qcd, t)
    Ma_inv = act.inverse_of_mass_matrix(M_a, qc, t)
    a_a = Ma_inv @ Q_a
    qcdd = a_a + Ma_inv @ (Qc + Qu)
    dqdd = (a_a - a) + (Ma_inv - M_inv) @ Qc
    return Signals(qdd, qcdd, e, e_dot, u, ctrl_dot, Qc, Qu, dqdd, controller.adapted_gain(y.ctrl).astype(u.dtype))


def state_derivatives(y: ClosedLoopState, sig: Signals) -> tuple:
    """d/dt of the :data:`DYNAMIC_FIELDS`: (q̇, q̈ Eq. (13), q̇_c, q̈_c Eq. (16), e, ż, |u| (Eq. (58)), e²)."""
    return (y.qd, sig.qdd, y.qcd, sig.qcdd, sig.e, sig.ctrl_dot, jnp.abs(sig.u), sig.e**2)


def vector_field(t, y: ClosedLoopState, args):
    """The closed loop's right-hand side as a diffrax vector field (monitors have zero rate)."""
    problem, controller = args
    sig = closed_loop_signals(problem, controller, t, y)
    zeros = jax.tree_util.tree_map(jnp.zeros_like, y.monitors)
    return ClosedLoopState(*state_derivatives(y, sig), monitors=zeros)


def update_monitors(mon: Monitors, sig: Signals) -> Monitors:
    return Monitors(
        max_abs_error=jnp.maximum(mon.max_abs_error, jnp.abs(sig.e)),
        max_abs_error_rate=jnp.maximum(mon.max_abs_error_rate, jnp.abs(sig.e_dot)),
        max_abs_control=jnp.maximum(mon.max_abs_control, jnp.abs(sig.u)),
        total_variation=mon.total_variation + jnp.abs(sig.u - mon.u_prev),
        u_prev=sig.u,
        max_uncertainty_inf_norm=jnp.maximum(
            mon.max_uncertainty_inf_norm, jnp.max(jnp.abs(sig.dqdd))
        ),
        adapted_gain_max=jnp.maximum(mon.adapted_gain_max, sig.adapted_gain),
        adapted_gain_last=sig.adapted_gain,
    )


def ode_norm(y: ClosedLoopState) -> Array:
    """RMS norm over the dynamic states only (quadratures and monitors do not steer the step)."""
    return optx.rms_norm((y.q, y.qd, y.qc, y.qcd, y.e_int, y.ctrl))


def initial_state(problem: TrackingProblem, controller: Controller, *,
                  monitors: bool = True) -> ClosedLoopState:
    """y(t₀), with the monitors initialised from the signals at t₀ (``monitors=False``: zero
    monitors, no evaluation of the signals — for a caller that computes them itself)."""
    n = problem.n
    dtype = jnp.result_type(problem.q0.dtype, float)
    q0 = problem.q0.astype(dtype)
    qd0 = problem.qd0.astype(dtype)
    qc0, qcd0 = (v.astype(dtype) for v in problem.actual_initial_state())
    zeros = jnp.zeros(n, dtype)
    scalar = jnp.zeros((), dtype)
    mon = Monitors(zeros, zeros, zeros, zeros, zeros, scalar, scalar - jnp.inf, scalar)
    y = ClosedLoopState(q0, qd0, qc0, qcd0, zeros, controller.init_state(n).astype(dtype),
                        zeros, zeros, mon)
    if not monitors:
        return y
    sig = closed_loop_signals(problem, controller, problem.t0, y)
    mon = update_monitors(mon, sig)
    mon = eqx.tree_at(lambda m: m.total_variation, mon, zeros)
    return eqx.tree_at(lambda s: s.monitors, y, mon)


__all__ = ["DYNAMIC_FIELDS", "ClosedLoopState", "Monitors", "Signals", "closed_loop_signals",
           "initial_state", "ode_norm", "state_derivatives", "update_monitors", "vector_field"]
