"""Batched closed-loop integration with per-draw adaptive steps: explicit pairs and Rosenbrock methods.

``simulate_adaptive_batch(problems, axes, controller, t1=, rtol=, atol=)`` integrates a batch of
closed loops (nominal Eq. (13) + actual Eq. (16) + ∫e + the quadratures ΔE_i = ∫|u_i| dt of
Eq. (58) and ∫e_i² dt) with error-controlled steps, **each draw with its own step size**:

* one ``lax.while_loop`` iteration is one attempted step for every unfinished draw; each draw has
  its own t, h, accept/reject and PID step-controller state (:mod:`smcjax.batch.stepping`, the
  formulas of diffrax's ``PIDController``); a draw that reached t₁, hit ``max_steps`` or failed is
  frozen (its state is selected unchanged) while the others go on; the loop ends when every
  draw is finished;
* nothing reduces across draws except the loop's "any draw unfinished" test, so a NaN or
  diverging draw never changes another draw's numbers: its error norm is NaN → the step is
  rejected and shrunk, and once the step falls below 1e-12·(t₁ − t₀) (or the state is not
  finite) the draw stops with status ``nonfinite`` (or ``dt_min_reached``);
* the error norm is the RMS over the dynamic states (q, q̇, q_c, q̇_c, ∫e, controller state)
  of err/(atol + rtol·max(|y_n|, |y_{n+1}|)) — as ``ode_norm`` — never over the quadratures;
* **methods**: the explicit embedded pairs Dormand–Prince 5(4) (``"dopri5"``) and Tsitouras
  5(4) (``"tsit5"``), with the Butcher tableaus and error weights read from diffrax's solver
  objects (``diffrax.Dopri5().tableau.b_error``; both FSAL: 6 new right-hand sides per
  attempt), and the stiff family of linearly implicit **Rosenbrock methods** Rodas5P, Rodas4 and
  ROS3P (:mod:`smcjax.batch.rosenbrock`): per attempt one forward-mode Jacobian of the
  closed-loop field w.r.t. the dynamic state and ∂f/∂t (``jax.jacfwd`` of one draw's field),
  one factorisation of W = I/(hγ) − J_dd (Gauss–Jordan with partial pivoting, elementwise over
  the draws, :mod:`smcjax.batch.linsolve`; the quadratures follow explicitly, W being block
  lower-triangular) and s stage solves;
  ``"auto"`` picks one with :func:`choose_method`.

**Monitors with variable steps.**  The running monitors (max|e_i|, max|ė_i|, max|u_i|, the
total variation and max‖δq̈‖∞ of Eq. (20)) are updated after every *accepted* step with the
signals at (t_{n+1}, y_{n+1}) (:func:`~smcjax.closedloop.signals.update_monitors`), exactly as
diffrax's ``MonitoredSolver`` does; rejected attempts leave no trace.  "Total variation over
steps" is then Σ_{accepted n} |u_i(t_{n+1}) − u_i(t_n)|: for a u that is smooth on the scale of
the steps this is the total variation of u on [t₀, t₁] sampled at the step points — independent
of the step sequence once the steps resolve u, and differing from the fixed-step sum only by
resolution (a fixed grid finer than the adaptive steps may see more of a fast oscillation of u,
e.g. chattering).  Large steps (a Rosenbrock method takes ~10 steps where DP5 takes ~100) sample
a peak coarsely — the max over end points is off by O(h²) (measured: 1.5 % on max|ė| of the
spherical pendulum, Rodas5P at rtol 1e-6, 0.1 s) — so by default (``extrema="hermite"``) max|e_i|
and max|ė_i| are taken over each accepted step's cubic Hermite interpolant (e, ė at both ends
for e; ė, ë for ė; :func:`hermite_absmax`, error O(h⁴)), and, for the Rosenbrock methods, whose
Jacobian gives d(δq̈)/dt for free, max‖δq̈‖∞ too.  For the Rosenbrock methods max|ė_i| is the
max of the rate of e's interpolant (:func:`hermite_rate_absmax`, O(h²), no ë): on a stiff loop
ë at a step end carries the fast modes' residual × their rate, and the (ė, ë) cubic overshot
(measured: max|ė| 5.9 % high at Γ = 40 and 200 % at Γ = 400/λ_M = 50 over 10 s).
max|u_i| stays the max over end points: u̇
of a high-gain u amplifies the state's error by the gain (measured, triple pendulum Γ = 40,
1 s, Rodas5P at rtol 1e-6: a Hermite max|u| 1.6 % too high, the end-point max 0.12 % low).
``extrema="steps"`` reproduces ``MonitoredSolver``.

The result is a batched :class:`~smcjax.closedloop.simulate.SimulationResult` (no trajectory)
with per-draw ``num_steps`` (attempts), ``num_accepted_steps``, ``num_rejected_steps`` and
``status`` (an index into :data:`~smcjax.closedloop.simulate.STATUS_NAMES`: 0 successful,
``max_steps_reached`` where the cap was hit) and ``diverged``/``divergence_reason`` from
:func:`~smcjax.closedloop.divergence.check_divergence` (solver failure, NaN/inf, max|e| beyond
the system's bound), as the other paths.
With ``method="dopri5"``, the same tolerances and the same first step ``dt0`` it takes exactly the
steps of ``jax.vmap(simulate)`` (tested).  With ``dt0=None`` the kernel starts from the
Hairer–Nørsett–Wanner estimate, while diffrax 0.7.2's ``diffeqsolve`` starts from 0.01 (its
estimate is skipped for the ``WrapTerm`` it wraps every term in; observed: first attempt
[0, 0.01], three rejections on the spherical pendulum).

Gradients: forward mode (``jax.jvp``/``jax.jacfwd``) through the ``while_loop`` (default), or
reverse mode with ``gradients="reverse"`` (the loop bounded by ``max_steps``, online
checkpointing with ``checkpoints`` stored loop states); the step sizes carry no derivative (as in
diffrax).  Both are checked against finite differences (tests/test_adaptive.py).  Reverse mode's
cost is the backward step (the vjp of one attempt, the Jacobian's second derivatives included),
which every step needs once; a step recomputed from a checkpoint costs only a forward step, so a
few checkpoints suffice (c states: c(c+1)/2 steps with at most one recomputation each) and more
did not pay (measured, benchmarks/gradient_adaptive.py: see :data:`MAX_CHECKPOINTS`).  Forward
mode over a few parameters (``jax.jacfwd``, one tangent each) is cheaper: 5.5x the forward run
for 4 gains against 12-21x in reverse mode (same benchmark).
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from typing import NamedTuple

import diffrax
import equinox as eqx
import equinox.internal as eqxi
import jax
import jax.numpy as jnp
import numpy as np

from smcjax._validation import is_concrete
from smcjax.batch import tangents
from smcjax.batch._lowering import lower_small_linalg
from smcjax.batch._native import BuildError, Unsupported, available
from smcjax.batch._native import kernels as native_kernels
from smcjax.batch.fixed_step import BACKENDS as BACKENDS  # the adaptive kernel's too
from smcjax.batch.fixed_step import SCALARISE_MAX_N, build_batch, check_backend, native_loop
from smcjax.batch.linsolve import SOLVERS as LINEAR_SOLVERS
from smcjax.batch.rosenbrock import ROSENBROCK, RosenbrockTableau, rosenbrock_step
from smcjax.batch.stepping import (
    StepController,
    adapt,
    clip_floor,
    initial_step,
    next_interval,
    scaled_error,
)
from smcjax.closedloop.divergence import check_divergence
from smcjax.closedloop.metrics import Metrics
from smcjax.closedloop.signals import (
    ClosedLoopState,
    Monitors,
    closed_loop_signals,
    initial_state,
    update_monitors,
)
from smcjax.closedloop.simulate import STATUS_NAMES, SimulationResult
from smcjax.closedloop.stability import check_step
from smcjax.control.controllers import Controller
from smcjax.errors import ConfigError
from smcjax.model.problem import TrackingProblem

#: the explicit embedded pairs (diffrax solver classes whose tableaus are used)
EXPLICIT = {"dopri5": diffrax.Dopri5, "tsit5": diffrax.Tsit5}
#: every method name accepted by :func:`simulate_adaptive_batch`
ADAPTIVE_METHODS = ("auto", *EXPLICIT, *ROSENBROCK)
#: default tolerances of the adaptive kernel: the accuracy contract of issue 11 (every reported
#: metric within 1 % of a converged fixed-step reference) is tested at these
#: (tests/test_adaptive.py::test_accuracy_contract: measured ≤ 0.12 %; on 64 sweep draws of the
#: triple pendulum ≤ 0.70 %, max|u|), while rtol 1e-6 missed a sharp early peak of max|u| by 2.1 %
#: on the triple pendulum at Γ = 400
DEFAULT_RTOL = 1e-7
DEFAULT_ATOL = 1e-10
#: default cap on attempted steps per draw (as :func:`smcjax.closedloop.simulate.simulate`)
DEFAULT_MAX_STEPS = 10_000_000
#: a draw whose step falls below this fraction of (t₁ − t₀) is stopped (it cannot progress)
DT_MIN_FRACTION = 1e-12
#: :func:`choose_method` picks a Rosenbrock method when the explicit pair needs more than this
#: many steps per simulated second for stability alone (see its docstring for the measurement)
STIFF_RATE = 500.0

#: the loop carries that every derivative reaches (the state, quadratures, monitors, f, the
#: Rosenbrock linearisation, the extrema's edge values), seeded with the inputs' tangents before the
#: while loop (:mod:`smcjax.batch.tangents`): the jvp and vmap fixpoints close in one pass.  Measured
#: (the tune training step, forward mode over 4 gains, 2 draws × 0.1 s, same loss and gradient bit
#: for bit): trace + lowering 37.5 → 24.9 s on the 4-joint arm, 15.9–17.7 → 9.3–14.6 s on the triple
#: pendulum, +0.5–1.6 % StableHLO ops; seeding the step controller's history too (it carries no
#: derivative) made the program bigger and slower
SEEDED_CARRIES = ("x", "quad", "mon", "f", "lin", "edge")

#: reverse mode (``gradients="reverse"``) stores by default (``checkpoints=None``) at most
#: MAX_CHECKPOINTS loop states, fewer where they would take more than CHECKPOINT_BYTES, but at
#: least MIN_CHECKPOINTS (:func:`default_checkpoints`): c states cover c(c+1)/2 steps with each
#: step recomputed at most once, and a recomputed step costs one forward step, ~1/10 of the
#: backward step every step needs.  Measured (benchmarks/gradient_adaptive.py, triple pendulum,
#: Rodas5P, 1 s, ~93 attempts, 8 and 64 draws, load 8-12 on 2 shared cores): value_and_grad /
#: forward 12-21x with 62, 128 or 2,516 states (equinox's default for max_steps = 1e7 would be
#: 4,471), the differences within the run-to-run noise; memory is what the count changes
MAX_CHECKPOINTS = 128
CHECKPOINT_BYTES = 256 * 2**20
MIN_CHECKPOINTS = 16

#: ``lower_linalg=True`` writes each draw's small matrix algebra scalar by scalar below this many
#: joints (the paper's systems, as before) and with whole-vector formulas from it on
#: (:func:`~smcjax.batch._lowering.lower_small_linalg` with ``vector=True``): the scalar form
#: made the lowered closed-loop right-hand side ~6x the plain one (11,620 / 24,617 StableHLO ops
#: against 2,002 / 3,604 for a 2- / 4-link chain, benchmarks/compile_scaling.py, issue 20)
VECTOR_LOWERING_MIN_N = 4

_STATUS = {name: i for i, name in enumerate(STATUS_NAMES)}


@dataclasses.dataclass(frozen=True)
class EmbeddedPair:
    """An explicit Runge–Kutta pair: nodes c₂..c_s, rows a₂..a_s, weights b, error weights e."""

    name: str
    c: tuple[float, ...]
    a: tuple[tuple[float, ...], ...]
    b: tuple[float, ...]
    e: tuple[float, ...]
    fsal: bool
    error_order: int

    @property
    def stages(self) -> int:
        return len(self.b)


def embedded_pair(name: str) -> EmbeddedPair:
    """The pair of diffrax's ``Dopri5``/``Tsit5`` (``tableau.a_lower``, ``b_sol``, ``b_error``)."""
    if name not in EXPLICIT:
        raise ConfigError(f"unknown explicit pair {name!r}; choose one of: {', '.join(EXPLICIT)}")
    solver = EXPLICIT[name]()
    tab = solver.tableau
    a = tuple(tuple(float(x) for x in row) for row in tab.a_lower)
    b = tuple(float(x) for x in tab.b_sol)
    fsal = bool(tab.fsal) and np.array_equal(a[-1], b[:-1]) and b[-1] == 0.0
    return EmbeddedPair(name, tuple(float(x) for x in tab.c), a, b,
                        tuple(float(x) for x in tab.b_error), fsal,
                        int(solver.error_order(diffrax.ODETerm(lambda t, y, args: y))))


def _tableau(method: str):
    return embedded_pair(method) if method in EXPLICIT else ROSENBROCK[method]


# ---------------------------------------------------------------------------------------------
# one draw's closed loop on flat vectors: x = (q, q̇, q_c, q̇_c, ∫e, z), quadratures (ΔE, ∫e²)


def _split(x, n):
    return x[:n], x[n:2 * n], x[2 * n:3 * n], x[3 * n:4 * n], x[4 * n:5 * n], x[5 * n:]


def parts_rhs(problem: TrackingProblem, controller: Controller, t, q, qd, qc, qcd, e_int, ctrl):
    """:func:`flat_rhs` on the state's parts (q, q̇, q_c, q̇_c, ∫e, z) as separate arrays."""
    y = ClosedLoopState(q, qd, qc, qcd, e_int, ctrl, None, None, None)
    sig = closed_loop_signals(problem, controller, t, y)
    fd = jnp.concatenate([qd, sig.qdd, qcd, sig.qcdd, sig.e, sig.ctrl_dot])
    fq = jnp.concatenate([jnp.abs(sig.u), sig.e**2])
    return fd, fq, sig


def flat_rhs(problem: TrackingProblem, controller: Controller, t, x):
    """(d x/dt, d(ΔE, ∫e²)/dt, Signals) of one draw at (t, x), x the flat dynamic state."""
    return parts_rhs(problem, controller, t, *_split(x, problem.n))


def _state_parts(x, n, fixed_nominal: bool):
    """The parts of x; with ``fixed_nominal`` the nominal motion's (q, q̇) of Eq. (13) held out of
    every outer derivative (``stop_gradient``; q_c, q̇_c are the controlled actual system's):
    exact when the differentiated inputs do not enter Eq. (13) (the gains, the actual parameters)."""
    q, qd, qc, qcd, e_int, ctrl = _split(x, n)
    if fixed_nominal:
        q, qd = jax.lax.stop_gradient(q), jax.lax.stop_gradient(qd)
    return q, qd, qc, qcd, e_int, ctrl


def _flat(parts, fixed_nominal: bool):
    """``rhs(problem, controller, t, x)`` of a parts right-hand side (:func:`parts_rhs`)."""
    def rhs(problem, controller, t, x):
        return parts(problem, controller, t, *_state_parts(x, problem.n, fixed_nominal))

    rhs.parts, rhs.fixed_nominal = parts, fixed_nominal
    return rhs


def _linearise(rhs, problem, controller, t, x):
    """f, ∂f/∂x and ∂f/∂t of both parts at (t, x) in one forward-mode pass, the signals and
    d(δq̈)/dt = ∂δq̈/∂t + ∂δq̈/∂x·f (for the interpolated max‖δq̈‖∞).

    The Jacobian is taken with respect to the state's parts as separate arrays (t, q, q̇, q_c,
    q̇_c, ∫e, z) of ``rhs`` from :func:`_flat`: with a fixed nominal the nominal parts q, q̇ carry
    the Jacobian's own tangents but no outer derivative, so a differentiated program (tuning, the
    worst-case search) holds no derivative of the nominal FECM side (a flat x would pass the
    outer tangent of any of its entries to all of them)."""
    parts, fixed = getattr(rhs, "parts", None), getattr(rhs, "fixed_nominal", False)
    if parts is None:  # a plain rhs(problem, controller, t, x)
        def parts(problem, controller, t, *ps):
            return rhs(problem, controller, t, jnp.concatenate(ps))

    def g(tz, *ps):
        fd, fq, sig = parts(problem, controller, tz, *ps)
        return (fd, fq, sig.dqdd), (fd, fq, sig)

    ps = _state_parts(x, problem.n, fixed)
    tz = jnp.asarray(t, x.dtype)
    blocks, (fd, fq, sig) = jax.jacfwd(g, argnums=tuple(range(1 + len(ps))), has_aux=True)(tz, *ps)
    jd, jq, jdq = (jnp.concatenate(out[1:], axis=1) for out in blocks)
    ft, ftq, fdq = (out[0] for out in blocks)
    dqdd_dot = fdq + jnp.sum(jdq * fd[None, :], axis=1)
    return (fd, fq), jd, jq, ft, ftq, sig, dqdd_dot


def hermite_absmax(p0, m0, p1, m1, h):
    """max_{θ∈[0,1]} |p(θ)| of the cubic Hermite interpolant with p(0) = p0, p(1) = p1,
    dp/dt = m0, m1 at the ends of a step of length h (elementwise).

    p(θ) = (2θ³−3θ²+1) p0 + (θ³−2θ²+θ) h m0 + (−2θ³+3θ²) p1 + (θ³−θ²) h m1; its interior
    extrema are the roots of p'(θ) = aθ² + bθ + c with a = 6(p0−p1) + 3h(m0+m1),
    b = −6(p0−p1) − h(4m0 + 2m1), c = h m0 (roots outside [0, 1] are clipped to the ends).
    The interpolation error is O(h⁴), against O(h²) for the max over the step end points.
    """
    dp = p0 - p1
    a = 6 * dp + 3 * h * (m0 + m1)
    b = -6 * dp - h * (4 * m0 + 2 * m1)
    c = h * m0
    disc = b * b - 4 * a * c
    pos = disc > 0
    sq = jnp.where(pos, jnp.sqrt(jnp.where(pos, disc, 1.0)), 0.0)  # no 0·∞ in reverse mode
    qq = -0.5 * (b + jnp.where(b >= 0, sq, -sq))
    safe = lambda v: jnp.where(v == 0, 1.0, v)  # noqa: E731
    r1 = jnp.where(a == 0, jnp.where(b == 0, 0.0, -c / safe(b)), qq / safe(a))
    r2 = jnp.where(qq == 0, 0.0, c / safe(qq))

    def p(th):
        th = jnp.clip(jnp.where(disc >= 0, th, 0.0), 0.0, 1.0)
        t2, t3 = th * th, th * th * th
        return ((2 * t3 - 3 * t2 + 1) * p0 + (t3 - 2 * t2 + th) * h * m0
                + (3 * t2 - 2 * t3) * p1 + (t3 - t2) * h * m1)

    return jnp.maximum(jnp.maximum(jnp.abs(p0), jnp.abs(p1)),
                       jnp.maximum(jnp.abs(p(r1)), jnp.abs(p(r2))))


def hermite_rate_absmax(p0, m0, p1, m1, h):
    """max_{θ∈[0,1]} |dp/dt| of the same cubic Hermite interpolant p (:func:`hermite_absmax`):
    dp/dt = Aθ² + Bθ + C with A = (6(p0−p1) + 3h(m0+m1))/h, B = (6(p1−p0) − h(4m0 + 2m1))/h,
    C = m0 (so dp/dt = m0, m1 at the ends); the max is at an end or at θ* = −B/(2A).  Error
    O(h²), but it uses only p and its rate at the step ends, never the second derivative."""
    a = (6 * (p0 - p1) + 3 * h * (m0 + m1)) / h
    b = (6 * (p1 - p0) - h * (4 * m0 + 2 * m1)) / h
    safe_a = jnp.where(a == 0, 1.0, a)
    th = jnp.where(a == 0, 0.0, jnp.clip(-b / (2 * safe_a), 0.0, 1.0))
    return jnp.maximum(jnp.maximum(jnp.abs(m0), jnp.abs(m1)), jnp.abs((a * th + b) * th + m0))


def _edge(sig, dqdd_dot):
    """(e, ė, ë, δq̈, d(δq̈)/dt) at a step end (ë = q̈_c − q̈; d(δq̈)/dt is None for the explicit
    pairs, which have no Jacobian)."""
    return (sig.e, sig.e_dot, sig.qcdd - sig.qdd, sig.dqdd,
            jnp.zeros_like(sig.dqdd) if dqdd_dot is None else dqdd_dot)


def _monitors_after(mon, sig, e0, e1, h, with_dqdd, extrema):
    """The monitors after an accepted step: the end-point update of ``MonitoredSolver`` and,
    with ``extrema="hermite"``, max|e|, max|ė| (and max‖δq̈‖∞ where its rate is known) over the
    step's cubic Hermite interpolants."""
    new = update_monitors(mon, sig)
    if extrema == "steps":
        return new
    (e_0, ed0, edd0, d0, dd0), (e_1, ed1, edd1, d1, dd1) = e0, e1
    # max|ė|: the explicit pairs interpolate ė with ë at the ends; the Rosenbrock methods
    # (with_dqdd) take the rate of e's interpolant instead — at a stiff step's ends ë carries the
    # fast modes' residual times their rate, and a cubic through it overshot max|ė| by up to 200 %
    # (triple pendulum Γ = 400, 10 s; measured against a DP5 run at h = 5e-7)
    rate = (hermite_rate_absmax(e_0, ed0, e_1, ed1, h) if with_dqdd
            else hermite_absmax(ed0, edd0, ed1, edd1, h))
    new = dataclasses.replace(
        new,
        max_abs_error=jnp.maximum(new.max_abs_error, hermite_absmax(e_0, ed0, e_1, ed1, h)),
        max_abs_error_rate=jnp.maximum(new.max_abs_error_rate, rate))
    if with_dqdd:
        new = dataclasses.replace(
            new, max_uncertainty_inf_norm=jnp.maximum(
                new.max_uncertainty_inf_norm, jnp.max(hermite_absmax(d0, dd0, d1, dd1, h))))
    return new


def _comb(coeffs, vs):
    acc = None
    for c, v in zip(coeffs, vs, strict=False):
        if c != 0.0:
            acc = c * v if acc is None else acc + c * v
    return acc


def _pair_step(pair: EmbeddedPair, f, t, tn, h, x, q, f0, stage_loop=True):
    """One explicit step (x1, q1, err, (fd1, fq1), sig at (tn, x1)); ``f(t, x) -> (fd, fq, sig)``.

    ``stage_loop``: stages 2..s in a ``lax.fori_loop`` (``f`` traced once) instead of unrolled.
    """
    s = pair.stages
    if stage_loop:
        dtype = x.dtype
        a = np.zeros((s, s))
        for i, row in enumerate(pair.a, start=1):
            a[i, :len(row)] = row
        a, c = jnp.asarray(a, dtype), jnp.asarray((0.0,) + pair.c, dtype)
        Kd = jnp.zeros((s,) + f0[0].shape, dtype).at[0].set(f0[0])
        Kq = jnp.zeros((s,) + f0[1].shape, dtype).at[0].set(f0[1])
        sig0 = jax.tree_util.tree_map(jnp.zeros_like, jax.eval_shape(f, t, x)[2])

        def body(i, carry):
            Kd, Kq, _, _ = carry
            xi = x + h * jnp.sum(a[i][:, None] * Kd, axis=0)
            ti = t + c[i] * h
            if pair.fsal:
                ti = jnp.where(i == s - 1, tn, ti)
            fd, fq, sig = f(ti, xi)
            return Kd.at[i].set(fd), Kq.at[i].set(fq), xi, sig

        Kd, Kq, xi, sig = jax.lax.fori_loop(1, s, body, (Kd, Kq, x, sig0))
        kd, kq = list(Kd), list(Kq)
    else:
        kd, kq = [f0[0]], [f0[1]]
        xi, sig = x, None
        for i in range(1, s):
            dx = _comb(pair.a[i - 1], kd)
            xi = x if dx is None else x + h * dx
            last = pair.fsal and i == s - 1
            fd, fq, sig = f(tn if last else t + pair.c[i - 1] * h, xi)
            kd.append(fd)
            kq.append(fq)
    if pair.fsal:
        x1, f1 = xi, (kd[-1], kq[-1])
    else:
        x1 = x + h * _comb(pair.b, kd)
        fd, fq, sig = f(tn, x1)
        f1 = (fd, fq)
    q1 = q + h * _comb(pair.b, kq)
    err = h * _comb(pair.e, kd)
    return x1, q1, err, f1, sig


class _Lane(NamedTuple):
    """One draw's loop state (batched over draws in the kernel)."""

    tprev: jax.Array
    tnext: jax.Array
    x: jax.Array  # dynamic state (d,)
    quad: jax.Array  # (ΔE, ∫e²) (2n,)
    mon: Monitors
    f: tuple  # (f_d, f_q) at (tprev, x)
    lin: tuple  # Rosenbrock: (J_dd, J_qd, f_t, f_t,q) at (tprev, x); () for explicit pairs
    edge: tuple  # (e, ė, ë, δq̈, d(δq̈)/dt) at (tprev, x), for the interpolated extrema
    pid: tuple  # (1/ε_{n-1}, 1/ε_{n-2})
    num_steps: jax.Array
    num_accepted: jax.Array
    num_rejected: jax.Array
    status: jax.Array
    done: jax.Array
    fresh: jax.Array  # Rosenbrock: the first iteration linearises at t₀ instead of stepping


def _sizes(problem):
    n = problem.n
    return (n, n, n, n, n)


def _attempt(problem, controller, lane: _Lane, *, tab, ctrl: StepController, t1, floor,
             hmin, max_steps, rhs, linsolve, extrema, stage_loop, dt0=None) -> _Lane:
    """One attempted step of one draw, masked when the draw is finished."""
    f = lambda t, x: rhs(problem, controller, t, x)  # noqa: E731
    t, tn = lane.tprev, lane.tnext
    # a finished draw (h = 0 at t₁) computes a discarded attempt, and so does a fresh Rosenbrock
    # draw (its f and J are not known yet); give it a harmless step so that nothing in it is
    # inf/NaN (reverse mode multiplies the discarded branch's partials by 0)
    h = jnp.where(lane.done | lane.fresh, 1e-9 * (t1 - problem.t0), tn - t)
    x, quad = lane.x, lane.quad
    if isinstance(tab, RosenbrockTableau):
        jd, jq, ft, ftq = lane.lin
        factor, solve = LINEAR_SOLVERS[linsolve] if isinstance(linsolve, str) else linsolve
        x1, q1, err = rosenbrock_step(tab, lambda s, y: f(s, y)[:2], t, h, x, quad, lane.f,
                                      jd, jq, ft, ftq, factor=factor, solve=solve,
                                      stage_loop=stage_loop)
        # one linearisation per iteration, at the candidate point — or, in a draw's first
        # iteration, at (t₀, x₀): the start shares the loop body's traced Jacobian (a second copy
        # outside the loop was ~25 % of the arm's program, issue 20)
        tz = jnp.where(lane.fresh, t, tn)
        xz = jnp.where(lane.fresh, x, x1)
        f1, jd1, jq1, ft1, ftq1, sig, rate = _linearise(rhs, problem, controller, tz, xz)
        lin1 = (jd1, jq1, ft1, ftq1)
        first = _first_iteration(problem, lane, ctrl=ctrl, tab=tab, t1=t1, dt0=dt0,
                                 lin=((f1[0], f1[1]), lin1), sig=sig, rate=rate)
    else:
        x1, q1, err, f1, sig = _pair_step(tab, f, t, tn, h, x, quad, lane.f, stage_loop)
        lin1, rate = (), None
    edge1 = _edge(sig, rate)
    nd = sum(_sizes(problem))
    sizes = _sizes(problem) + ((x.shape[0] - nd,) if x.shape[0] > nd else ())
    eps = scaled_error(ctrl, x, x1, err, sizes)
    accept, h_next, pid = adapt(ctrl, tab.error_order, eps, h, lane.pid)
    tprev, tnext = next_interval(t, tn, h_next, accept, t1, floor)
    keep = lambda new, old: jax.tree_util.tree_map(  # noqa: E731
        lambda a, b: jnp.where(accept, a, b), new, old)
    x_new, q_new = keep(x1, x), keep(q1, quad)
    f_new, lin_new = keep(f1, lane.f), keep(lin1, lane.lin)
    mon = keep(_monitors_after(lane.mon, sig, lane.edge, edge1, h, rate is not None, extrema),
               lane.mon)
    num_steps = lane.num_steps + 1
    # failures: a non-finite accepted point, a step too small to progress, the step cap
    bad_point = accept & ~(jnp.all(jnp.isfinite(x1)) & jnp.all(jnp.isfinite(f1[0])))
    tiny = ~accept & (h_next < hmin)
    status = jnp.where(bad_point | (tiny & ~jnp.isfinite(eps)), _STATUS["nonfinite"],
                       jnp.where(tiny, _STATUS["dt_min_reached"], 0))
    status = jnp.where((status == 0) & (num_steps >= max_steps) & (tprev < t1),
                       _STATUS["max_steps_reached"], status).astype(jnp.int32)
    new = _Lane(tprev, tnext, x_new, q_new, mon, f_new, lin_new, keep(edge1, lane.edge), pid,
                num_steps,
                lane.num_accepted + accept.astype(lane.num_accepted.dtype),
                lane.num_rejected + (~accept).astype(lane.num_rejected.dtype),
                status, (tprev >= t1) | (status != 0), lane.fresh)
    if isinstance(tab, RosenbrockTableau):
        new = jax.tree_util.tree_map(lambda a, b: jnp.where(lane.fresh, b, a), new, first)
    return jax.tree_util.tree_map(lambda a, b: jnp.where(lane.done, b, a), new, lane)


def _first_iteration(problem, lane: _Lane, *, ctrl, tab, t1, dt0, lin, sig, rate) -> _Lane:
    """A Rosenbrock draw's state after its first iteration: f, J and the signals at (t₀, x₀)
    (``lin``, ``sig``, ``rate``: the loop body's linearisation there), the monitors initialised
    from those signals (as :func:`~smcjax.closedloop.signals.initial_state`), and the first step:
    ``dt0`` or the Hairer–Nørsett–Wanner estimate with ‖y''‖ = ‖J f₀ + ∂f/∂t‖ from the Jacobian
    (:func:`~smcjax.batch.stepping.initial_step` with ``second_derivative``), not a second
    evaluation of f."""
    f0, (jd, jq, ft, ftq) = lin
    t0, x0 = lane.tprev, lane.x
    mon = update_monitors(lane.mon, sig)
    mon = dataclasses.replace(mon, total_variation=jnp.zeros_like(mon.total_variation))
    if dt0 is None:
        ydd = jnp.sum(jd * f0[0][None, :], axis=1) + ft
        h0 = initial_step(ctrl, tab.error_order, None, t0, x0, f0[0], second_derivative=ydd)
    else:
        h0 = jnp.asarray(dt0, x0.dtype)
    finite = jnp.all(jnp.isfinite(x0)) & jnp.all(jnp.isfinite(f0[0])) & jnp.isfinite(h0)
    status = jnp.where(finite, 0, _STATUS["nonfinite"]).astype(jnp.int32)
    return lane._replace(tnext=jnp.minimum(t0 + h0, t1), mon=mon, f=f0, lin=(jd, jq, ft, ftq),
                         edge=_edge(sig, rate), status=status, done=~finite,
                         fresh=jnp.zeros_like(lane.fresh))


def _start(problem, controller, *, tab, ctrl, t0, t1, dt0, rhs) -> _Lane:
    """The loop state at t₀: initial state, monitors, f at t₀, the first step — for the
    Rosenbrock methods a *fresh* lane whose first loop iteration computes f, J, the monitors and
    the first step (:func:`_first_iteration`), so that the Jacobian is traced once."""
    dtype = jnp.result_type(problem.q0.dtype, float)
    tt0 = jnp.asarray(t0, dtype)
    zero = jnp.zeros((), jnp.asarray(0).dtype)
    one = jnp.ones((), dtype)
    if isinstance(tab, RosenbrockTableau):
        y0 = initial_state(problem, controller, monitors=False)
        x0 = jnp.concatenate([y0.q, y0.qd, y0.qc, y0.qcd, y0.e_int, y0.ctrl])
        quad0 = jnp.concatenate([y0.control_cost, y0.ise])
        d, m, n = x0.shape[0], quad0.shape[0], problem.n
        z = lambda *shape: jnp.zeros(shape, dtype)  # noqa: E731
        return _Lane(tt0, tt0, x0, quad0, y0.monitors, (z(d), z(m)), (z(d, d), z(m, d), z(d), z(m)),
                     tuple(z(n) for _ in range(5)), (one, one), zero, zero, zero,
                     jnp.zeros((), jnp.int32), jnp.zeros((), bool), jnp.ones((), bool))
    y0 = initial_state(problem, controller)
    x0 = jnp.concatenate([y0.q, y0.qd, y0.qc, y0.qcd, y0.e_int, y0.ctrl])
    quad0 = jnp.concatenate([y0.control_cost, y0.ise])
    fd, fq, sig = rhs(problem, controller, tt0, x0)
    f0, lin, rate = (fd, fq), (), None
    if dt0 is None:
        h0 = initial_step(ctrl, tab.error_order, lambda t, x: rhs(problem, controller, t, x)[0],
                          tt0, x0, f0[0])
    else:
        h0 = jnp.asarray(dt0, dtype)
    tnext = jnp.minimum(tt0 + h0, t1)
    finite = jnp.all(jnp.isfinite(x0)) & jnp.all(jnp.isfinite(f0[0])) & jnp.isfinite(h0)
    status = jnp.where(finite, 0, _STATUS["nonfinite"]).astype(jnp.int32)
    return _Lane(tt0, tnext, x0, quad0, y0.monitors, f0, lin, _edge(sig, rate), (one, one),
                 zero, zero, zero, status, ~finite, jnp.zeros((), bool))


def _final_state(problem, lane: _Lane) -> ClosedLoopState:
    n = problem.n
    q, qd, qc, qcd, e_int, ctrl = _split(lane.x, n)
    return ClosedLoopState(q, qd, qc, qcd, e_int, ctrl, lane.quad[:n], lane.quad[n:], lane.mon)


@eqx.filter_jit
def _kernel(problems, axes, controller, ctrl_axis, method, ctrl, t1, dt0, max_steps, lower_linalg,
            linsolve, extrema, stage_loop, reverse_steps, checkpoints, fixed_nominal, backend="xla"):
    tab = _tableau(method)
    t0 = problems.t0
    # the small linear algebra scalar by scalar for the paper's sizes, whole-vector formulas for
    # more joints (the scalar form's program grows with the flops: VECTOR_LOWERING_MIN_N)
    parts = (lower_small_linalg(parts_rhs, vector=problems.n >= VECTOR_LOWERING_MIN_N) if lower_linalg
             else parts_rhs)
    rhs = _flat(parts, fixed_nominal)
    dtype = jnp.result_type(float)
    floor = clip_floor(t1, dtype)
    hmin = DT_MIN_FRACTION * (t1 - t0)
    start = eqx.filter_vmap(
        lambda p, c: _start(p, c, tab=tab, ctrl=ctrl, t0=t0, t1=t1, dt0=dt0, rhs=rhs),
        in_axes=(axes, ctrl_axis))
    lanes = start(problems, controller)
    # the carries a derivative reaches anyway get its tangent from the start, so that the while
    # loop's jvp and vmap fixpoints close in one pass (smcjax.batch.tangents; values unchanged)
    zero = eqx.filter_vmap(tangents.anchor, in_axes=(axes, ctrl_axis))(problems, controller)
    lanes = lanes._replace(**{k: tangents.seeded(getattr(lanes, k), zero) for k in SEEDED_CARRIES})
    step = eqx.filter_vmap(
        lambda p, c, lane: _attempt(p, c, lane, tab=tab, ctrl=ctrl, t1=t1, floor=floor,
                                    hmin=hmin, max_steps=max_steps, rhs=rhs, linsolve=linsolve,
                                    extrema=extrema, stage_loop=stage_loop, dt0=dt0),
        in_axes=(axes, ctrl_axis, 0))
    def unfinished(ls):
        return jnp.any(~ls.done)

    def attempt_all(ls):
        return step(problems, controller, ls)

    native = None
    if backend in ("c", "auto") and _native_applies(problems, lower_linalg, reverse_steps):
        try:
            native = _native_attempts(problems, axes, controller, ctrl_axis, lanes, tab=tab, ctrl=ctrl,
                                      t1=t1, dt0=dt0, max_steps=max_steps, rhs=rhs, linsolve=linsolve,
                                      extrema=extrema)
        except (BuildError, Unsupported):
            if backend == "c":
                raise  # "auto": XLA's loop below
    if native is not None:
        lanes = native
    elif reverse_steps is None:
        lanes = jax.lax.while_loop(unfinished, attempt_all, lanes)
    else:
        # bounded by max_steps with online checkpointing (the loop diffrax's
        # RecursiveCheckpointAdjoint runs on): reverse mode, no forward mode
        # (a Rosenbrock draw spends its first iteration on the linearisation at t₀)
        iterations = reverse_steps + int(isinstance(tab, RosenbrockTableau))
        if checkpoints is None:
            checkpoints = default_checkpoints(lanes, iterations)
        lanes = eqxi.while_loop(unfinished, attempt_all, lanes, max_steps=iterations,
                                kind="checkpointed", checkpoints=min(int(checkpoints), iterations))
    final = eqx.filter_vmap(_final_state, in_axes=(axes, 0))(problems, lanes)
    metrics = eqx.filter_vmap(Metrics.from_state, in_axes=(axes, 0, None))(problems, final, t1)
    verdict = eqx.filter_vmap(check_divergence, in_axes=(axes, 0, 0, 0))(
        problems, metrics, final, lanes.status)
    return SimulationResult(
        metrics=metrics, final_state=final, trajectory=None, num_steps=lanes.num_steps,
        num_accepted_steps=lanes.num_accepted, num_rejected_steps=lanes.num_rejected,
        status=verdict.status, diverged=verdict.diverged, divergence_reason=verdict.reason)


def _native_applies(problems, lower_linalg, reverse_steps) -> bool:
    """The generated-C loop applies: the scalarised attempt (≤ SCALARISE_MAX_N joints), forward
    runs (no checkpointed reverse loop), a C compiler."""
    return (bool(lower_linalg) and problems.n <= SCALARISE_MAX_N and reverse_steps is None
            and available()[0])


def _check_backend(backend, problems, lower_linalg, gradients) -> None:
    fits = lower_linalg and problems.n <= SCALARISE_MAX_N and gradients == "forward"
    check_backend(backend, None if fits else (
        f"runs the scalarised attempt of a forward run only (lower_linalg=True, at most {SCALARISE_MAX_N} "
        f"joints, gradients='forward'), got lower_linalg={lower_linalg}, {problems.n} joints, gradients={gradients!r}"))


def _traced_tolerances(ctrl: StepController, rtol, atol) -> StepController:
    """``ctrl`` with rtol/atol as (traced) values: the generated code takes them as inputs, so
    another tolerance reuses the build (they come from a validated controller)."""
    out = object.__new__(StepController)
    for f in dataclasses.fields(StepController):
        object.__setattr__(out, f.name, getattr(ctrl, f.name))
    object.__setattr__(out, "rtol", rtol)
    object.__setattr__(out, "atol", atol)
    return out


def _native_attempts(problems, axes, controller, ctrl_axis, lanes: _Lane, *, tab, ctrl, t1, dt0,
                     max_steps, rhs, linsolve, extrema) -> _Lane:
    """Every draw's attempts until it is done, as one generated C loop
    (:func:`~smcjax.batch.fixed_step.native_loop`): the same :func:`_attempt` (stages unrolled,
    the small algebra scalar by scalar), four draws per vector stepping together until all four are
    done (a finished draw's attempts are masked, as in XLA's loop).  t₁, the tolerances, the step
    cap and ``dt0`` are inputs of the generated code, not constants.  Forward only."""
    dtype = lanes.x.dtype
    shared = [jnp.asarray(t1, dtype), jnp.asarray(clip_floor(t1, dtype)),
              jnp.asarray(DT_MIN_FRACTION * (t1 - problems.t0), dtype), jnp.asarray(max_steps),
              jnp.asarray(ctrl.rtol, dtype), jnp.asarray(ctrl.atol, dtype)]
    if dt0 is not None:
        shared.append(jnp.asarray(dt0, dtype))

    # the pivoted inverse as one C kernel (loops) instead of ~2n³ scalar statements with selects
    solver = (native_kernels.gauss_jordan_inverse, LINEAR_SOLVERS[linsolve][1]) if linsolve == "inverse" \
        else linsolve

    def step(problem, c, k, lane, t1_, floor_, hmin_, max_steps_, rtol_, atol_, *dt0_):
        return _attempt(problem, c, lane, tab=tab, ctrl=_traced_tolerances(ctrl, rtol_, atol_), t1=t1_,
                        floor=floor_, hmin=hmin_, max_steps=max_steps_, rhs=rhs, linsolve=solver,
                        extrema=extrema, stage_loop=False, dt0=dt0_[0] if dt0_ else None)

    # no bound of the loop's own: every draw is done after at most max_steps attempts (status
    # max_steps_reached), plus a Rosenbrock draw's first (linearising) iteration
    k1 = int(np.iinfo(np.int64).max // 2)
    return native_loop(problems, axes, controller, ctrl_axis, lanes, step, k1, shared=shared,
                       until=lanes.done)


def state_bytes(lanes) -> int:
    """Bytes of one copy of the kernel's loop state (all draws): what one checkpoint stores."""
    return sum(int(np.prod(x.shape)) * x.dtype.itemsize for x in jax.tree_util.tree_leaves(lanes)
               if hasattr(x, "dtype"))


def default_checkpoints(lanes, max_steps: int) -> int:
    """Reverse mode's stored loop states: :data:`MAX_CHECKPOINTS`, fewer where they would exceed
    :data:`CHECKPOINT_BYTES` (memory: checkpoints × draws × state bytes), at least
    :data:`MIN_CHECKPOINTS`, at most ``max_steps``."""
    fit = CHECKPOINT_BYTES // max(state_bytes(lanes), 1)
    return int(max(1, min(max_steps, MAX_CHECKPOINTS, max(MIN_CHECKPOINTS, fit))))


def _check_method(method: str) -> str:
    key = str(method).lower()
    if key not in ADAPTIVE_METHODS:
        raise ConfigError(f"method must be one of {', '.join(ADAPTIVE_METHODS)}, got {method!r}")
    return key


def _nominal_draw(problems, axes):
    """The first draw of a batch (concrete), for :func:`choose_method`."""
    return jax.tree_util.tree_map(lambda x, a: x[0] if a == 0 else x, problems, axes,
                                  is_leaf=lambda x: x is None)


def simulate_adaptive_batch(
    problems: TrackingProblem,
    axes,
    controller: Controller,
    *,
    batch_controller: bool = False,
    t1: float = 10.0,
    rtol: float = DEFAULT_RTOL,
    atol: float = DEFAULT_ATOL,
    dt0: float | None = None,
    method: str = "dopri5",
    max_steps: int | None = None,
    pcoeff: float = 0.0,
    icoeff: float = 1.0,
    lower_linalg: bool = True,
    linsolve: str = "inverse",
    extrema: str = "hermite",
    stage_loop: bool = True,
    gradients: str = "forward",
    checkpoints: int | None = None,
    fixed_nominal: bool = False,
    backend: str = "xla",
) -> SimulationResult:
    """Integrate a batch of closed loops with per-draw adaptive steps (one compiled call).

    ``problems``/``axes``: a batched :class:`TrackingProblem` and its in-axes
    (:func:`~smcjax.batch.fixed_step.build_batch`).  ``method``: ``"dopri5"``, ``"tsit5"``,
    ``"rodas5p"``, ``"rodas4"``, ``"ros3p"`` or ``"auto"`` (:func:`choose_method` on the first
    draw; needs concrete inputs).  ``rtol``/``atol``: the error tolerances; ``dt0``: the first
    step (default: diffrax's estimate); ``max_steps``: attempted steps per draw (default 1e7);
    ``pcoeff``/``icoeff``: the PI step controller (default the I-controller of diffrax).
    ``lower_linalg``: evaluate each draw's small matrix algebra as unrolled elementwise
    arithmetic (:func:`~smcjax.batch._lowering.lower_small_linalg`).  ``linsolve``: how the
    Rosenbrock methods solve with W (``"inverse"``, ``"lapack"``, ``"unrolled"``;
    :mod:`smcjax.batch.linsolve`).  ``extrema``: ``"hermite"`` (default) takes max|e_i|,
    max|ė_i| (and, for the Rosenbrock methods, max‖δq̈‖∞) over each accepted step's cubic
    Hermite interpolant; ``"steps"`` over the step end points only,
    exactly as ``simulate``'s ``MonitoredSolver`` (module docstring).  ``stage_loop``: the
    Runge–Kutta/Rosenbrock stages in a ``lax.fori_loop`` (the right-hand side traced once; the
    default, it compiles several times faster) or unrolled.

    ``gradients``: ``"forward"`` (default: a ``lax.while_loop``, differentiable by ``jax.jvp``/
    ``jax.jacfwd``) or ``"reverse"`` (the loop bounded by ``max_steps`` with recursive
    checkpointing, ``equinox.internal.while_loop(kind="checkpointed")`` as diffrax's
    ``RecursiveCheckpointAdjoint`` uses: ``jax.grad``/``jax.vjp``, no forward mode; ``max_steps``
    is then compile-time; ``checkpoints``: the loop states stored, default
    :func:`default_checkpoints`, memory checkpoints × draws × :func:`state_bytes` per draw).  In
    both, the step sizes and accept/reject decisions carry no derivative (as in diffrax), so the
    gradient is that of the discrete solution along the step sequence taken.  Measured: see
    benchmarks/gradient_adaptive.py (forward mode over a few gains is cheaper than reverse mode:
    :func:`smcjax.batch.dispatch.plan_gradients` picks it); a rejected attempt whose candidate
    overflows to inf would make a reverse-mode gradient NaN.

    ``fixed_nominal``: the differentiated inputs do not enter the nominal system of Eq. (13)
    (true of the gains and of the actual parameters: tuning and the worst-case search set it), so
    its states q, q̇ are held out of the outer derivative (``jax.lax.stop_gradient``; the
    Rosenbrock Jacobian keeps their columns).  Same numbers and the same gradient; the
    differentiated program then holds no derivative of the nominal FECM side (measured on the
    4-joint arm, benchmarks/fixed_nominal.py).  Wrong if a nominal parameter is differentiated.

    ``backend``: ``"xla"`` (default) runs the loop in XLA; ``"c"`` runs every draw's attempts as
    one generated C loop (the attempt scalarised and translated to vector C, compiled by the
    system's C compiler and cached on disk by its jaxpr, called once through
    ``jax.pure_callback``: forward runs only, no ``jax.jvp``/``grad`` through it, at most
    :data:`~smcjax.batch.fixed_step.SCALARISE_MAX_N` joints, ``lower_linalg=True``,
    ``gradients="forward"``); ``"auto"``: C where it applies, else XLA.  The same steps, and the
    numbers to round-off (tests/test_native.py).
    (Over 80 lines: one validation per keyword.)
    """
    method = _check_method(method)
    if not t1 > problems.t0:
        raise ConfigError(f"t1 must be > t0 = {problems.t0}, got {t1!r}")
    ctrl = StepController(rtol=float(rtol), atol=float(atol), pcoeff=float(pcoeff),
                          icoeff=float(icoeff))
    if dt0 is not None and not (math.isfinite(dt0) and dt0 > 0):
        raise ConfigError(f"dt0 must be a finite step > 0 (or None), got {dt0!r}")
    if max_steps is None:
        max_steps = DEFAULT_MAX_STEPS
    if isinstance(max_steps, bool) or int(max_steps) != max_steps or max_steps < 1:
        raise ConfigError(f"max_steps must be a positive integer, got {max_steps!r}")
    if gradients not in ("forward", "reverse"):
        raise ConfigError(f"gradients must be 'forward' or 'reverse', got {gradients!r}")
    if checkpoints is not None and (isinstance(checkpoints, bool) or not isinstance(checkpoints, numbers.Integral)
                                    or checkpoints < 1):
        raise ConfigError(f"checkpoints must be a positive integer (or None), got {checkpoints!r}")
    if extrema not in ("hermite", "steps"):
        raise ConfigError(f"extrema must be 'hermite' or 'steps', got {extrema!r}")
    if not isinstance(fixed_nominal, bool):
        raise ConfigError(f"fixed_nominal must be True or False, got {fixed_nominal!r}")
    if linsolve not in LINEAR_SOLVERS:
        raise ConfigError(f"linsolve must be one of {', '.join(LINEAR_SOLVERS)}, got {linsolve!r}")
    _check_backend(backend, problems, lower_linalg, gradients)
    ctrl_axis = 0 if batch_controller else None
    if method == "auto":
        if not all(is_concrete(x) for x in jax.tree_util.tree_leaves((problems, controller))):
            raise ConfigError("method='auto' needs concrete inputs (it runs the step-stability "
                              "guard on the host): call choose_method() outside jit and pass "
                              "its choice as method")
        c0 = jax.tree_util.tree_map(lambda x: x[0], controller) if batch_controller else controller
        method, _ = choose_method(_nominal_draw(problems, axes), c0, t1, rtol, atol)
    return _kernel(problems, axes, controller, ctrl_axis, method, ctrl, float(t1),
                   None if dt0 is None else jnp.asarray(float(dt0)),
                   jnp.asarray(int(max_steps)), bool(lower_linalg), linsolve, extrema,
                   bool(stage_loop), int(max_steps) if gradients == "reverse" else None,
                   None if checkpoints is None else int(checkpoints), fixed_nominal, backend)


def simulate_adaptive_batch_from_params(
    build, params, controller: Controller, *, batch_controller: bool = False, **kwargs,
) -> SimulationResult:
    """``simulate_batch(build, params, controller, method="adaptive", ...)``: build the batch of
    problems with :func:`~smcjax.batch.fixed_step.build_batch`, then
    :func:`simulate_adaptive_batch` (same keywords)."""
    problems, axes = build_batch(build, params)
    return simulate_adaptive_batch(problems, axes, controller, batch_controller=batch_controller,
                                   **kwargs)


def choose_method(problem: TrackingProblem, controller: Controller, t1: float,
                  rtol: float = DEFAULT_RTOL, atol: float = DEFAULT_ATOL,
                  *, explicit: str = "dopri5", stiff: str = "rodas5p") -> tuple[str, str]:
    """Explicit pair or Rosenbrock method for this closed loop, and the reason (for metadata).

    The step-stability guard (:func:`~smcjax.closedloop.stability.check_step`) linearises the
    error dynamics of Eq. (19) at q₀ and gives the largest stable explicit step h_s (DP5:
    h_s ≈ 3.3/|λ_max|).  Whatever the tolerance, the explicit pair then needs at least 1/h_s
    steps per simulated second, and it runs at the edge of its stability region, where its error
    estimate does not see the error of the high-gain u (measured, triple pendulum Γ = 40, 1 s,
    rtol 1e-6: ΔE off by 15 %, max|u| by 44 %).  The L-stable Rosenbrock method's steps are
    limited by accuracy only: measured 45–205 attempts per simulated second at rtol 1e-7
    (spherical pendulum 45, triple pendulum Γ = 40: 92, Γ = 400: 205), each costing ≈ 3.6–4.6
    DP5 attempts (8–64 draws, benchmarks/adaptive.py), so it is cheaper once 1/h_s exceeds
    ≈ 200–950 /s.  The stiff method is chosen when 1/h_s > :data:`STIFF_RATE` (500 /s: the
    spherical pendulum's paper gains, 1/h_s ≈ 1,000 /s, are stiff; its PID gains, ≈ 9 /s, are
    not).  Controllers without a linear rate (sign SMC, super-twisting: switching
    terms, for which a Jacobian says nothing) get the explicit pair.  Concrete inputs only (the
    guard runs on the host); ``t1`` only enters the reason.
    """
    rep = check_step(problem, controller, None)
    span = float(t1) - float(problem.t0)
    if rep.max_stable_dt is None:
        why = rep.note or "no stability limit"
        return explicit, f"{explicit}: the step-stability guard found no rate bound ({why})"
    rate = 1.0 / rep.max_stable_dt
    head = (f"fastest closed-loop rate |λ| ≈ {rep.rate:.3g} /s: {explicit} is stable for "
            f"h <= {rep.max_stable_dt:.3g} s, i.e. >= {rate:.3g} steps per simulated second "
            f"({rate * span:.3g} over {span:g} s)")
    if rate > STIFF_RATE:
        return stiff, f"{stiff}: {head} > {STIFF_RATE:g} /s (stiff; rtol={rtol:g}, atol={atol:g})"
    return explicit, f"{explicit}: {head} <= {STIFF_RATE:g} /s (not stiff; rtol={rtol:g}, atol={atol:g})"


__all__ = [
    "ADAPTIVE_METHODS",
    "BACKENDS",
    "CHECKPOINT_BYTES",
    "MAX_CHECKPOINTS",
    "MIN_CHECKPOINTS",
    "default_checkpoints",
    "state_bytes",
    "DEFAULT_ATOL",
    "STIFF_RATE",
    "DEFAULT_RTOL",
    "EXPLICIT",
    "EmbeddedPair",
    "choose_method",
    "embedded_pair",
    "hermite_absmax",
    "hermite_rate_absmax",
    "flat_rhs",
    "simulate_adaptive_batch",
    "simulate_adaptive_batch_from_params",
]
