"""Fast batched fixed-step integration of the closed loop (the sweep path of issue 6).

``simulate_fixed_step_batch(problems, controller, ...)`` integrates a *batch* of closed loops
(nominal Eq. (13) + actual Eq. (16) + ∫e + the quadratures ΔE_i = ∫|u_i| dt of Eq. (58) and
∫e_i² dt) with an explicit Runge–Kutta method on a fixed grid, as one ``lax.fori_loop`` over a
vectorised step.  It gives the same :class:`~smcjax.metrics.Metrics` as
``jax.vmap(simulate)`` with ``diffrax.ConstantStepSize`` (the reference path), but

* it carries only the dynamic states and the running monitors (no diffrax bookkeeping, no
  solver state, no error estimate, no dense output);
* an FSAL tableau (Dormand–Prince 5) evaluates the right-hand side 6 times per step, the
  7th stage f(t_{k+1}, y_{k+1}) doubling as the monitors' signals (max|e|, max|ė|, max|u|,
  Σ|u_{k+1} − u_k|, max‖δq̈‖∞ of Eq. (20)); diffrax's ``MonitoredSolver`` spends a 7th;
* the draw axis is laid out for SIMD and processed in cache-sized chunks, and a batch whose
  draws are sharded over several devices (e.g. two host CPU devices) runs on all of them.

The grid is the one ``diffrax.ConstantStepSize`` produces: t_k = t₀ + k h, the last step
clipped to t₁ (diffrax clips a step that would end within 1e-10 of t₁ in float64).  Each draw is
an independent lane: a NaN or diverging draw is flagged by ``diverged`` and never touches the
other lanes (nothing reduces across the draw axis).
"""

from __future__ import annotations

import dataclasses
import math

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from smcjax._simd import lower_small_linalg
from smcjax.controllers import Controller
from smcjax.metrics import Metrics
from smcjax.simulate import (
    ClosedLoopState,
    SimulationResult,
    TrackingProblem,
    _update_monitors,
    closed_loop_signals,
    initial_state,
)


@dataclasses.dataclass(frozen=True)
class Tableau:
    """An explicit Butcher tableau (c, A strictly lower, b); ``fsal`` when A's last row is b."""

    name: str
    c: tuple[float, ...]  # nodes of stages 2..s
    a: tuple[tuple[float, ...], ...]  # rows of stages 2..s
    b: tuple[float, ...]
    fsal: bool

    @property
    def stages(self) -> int:
        return len(self.b)


def tableau_of(solver) -> Tableau | None:
    """The Butcher tableau of an explicit diffrax solver (``None`` if it has none).

    Supports every :class:`diffrax.AbstractERK` (Dopri5, Tsit5, Bosh3, Heun, Midpoint, Ralston,
    Dopri8, ...) and :class:`diffrax.Euler`.  Implicit or IMEX solvers return ``None``.
    """
    if solver is None:
        solver = diffrax.Dopri5()
    if type(solver) is diffrax.Euler:
        return Tableau("Euler", (), (), (1.0,), False)
    if not isinstance(solver, diffrax.AbstractERK):
        return None
    tab = solver.tableau
    if not isinstance(tab, diffrax.ButcherTableau):  # e.g. multi-tableau (IMEX) solvers
        return None
    if getattr(tab, "c1", 0.0) != 0.0:
        return None
    a = tuple(tuple(float(x) for x in row) for row in tab.a_lower)
    b = tuple(float(x) for x in tab.b_sol)
    fsal = bool(tab.fsal) and len(a) > 0 and np.allclose(a[-1], b[:-1], rtol=0, atol=0) \
        and b[-1] == 0.0
    return Tableau(type(solver).__name__, tuple(float(x) for x in tab.c), a, b, fsal)


def fixed_grid_steps(t0: float, t1: float, dt: float) -> int:
    """Number of steps of diffrax's ConstantStepSize grid t_k = t₀ + k h (last step clipped).

    diffrax ends the integration at the first t_k > t₁ − 1e-10 (its float64 clipping
    tolerance), so n = ⌊(t₁ − t₀ − 1e-10)/h⌋ + 1.
    """
    if not dt > 0:
        raise ValueError(f"fixed-step integration needs dt > 0, got dt = {dt}")
    if not t1 > t0:
        raise ValueError(f"need t1 > t0 = {t0}, got t1 = {t1}")
    return int(math.floor((t1 - t0 - 1e-10) / dt)) + 1


# The dynamic part of the state (integrated); the monitors are updated after each step.
_DYN = ("q", "qd", "qc", "qcd", "e_int", "ctrl", "control_cost", "ise")


def _lane_rhs(problem, controller, t, dyn):
    """Right-hand side of one draw: d/dt (q, q̇, q_c, q̇_c, ∫e, z, ΔE, ∫e²) and the signals."""
    y = ClosedLoopState(*dyn, monitors=None)
    sig = closed_loop_signals(problem, controller, t, y)
    d = (y.qd, sig.qdd, y.qcd, sig.qcdd, sig.e, sig.ctrl_dot, jnp.abs(sig.u), sig.e**2)
    return d, sig


def _axpy(y, h, coeffs, ks):
    """y + h Σ_j a_j k_j over the pytree (zero coefficients skipped)."""
    terms = [(a, k) for a, k in zip(coeffs, ks, strict=True) if a != 0.0]
    if not terms:
        return y

    def comb(yl, *kl):
        acc = terms[0][0] * kl[0]
        for (a, _), x in zip(terms[1:], kl[1:], strict=True):
            acc = acc + a * x
        return yl + h * acc

    return jax.tree_util.tree_map(comb, y, *[k for _, k in terms])


def build_batch(build, params):
    """``eqx.filter_vmap(build)(params)`` and its in-axes (0 = batched, None = shared).

    A leaf is batched when its leading size follows the batch size (checked by tracing ``build``
    at a second batch size with :func:`jax.eval_shape`, so a shared leaf of length N is not
    mistaken for a batched one).
    """
    leaves = jax.tree_util.tree_leaves(params)
    if not leaves:
        raise ValueError("simulate_batch: params has no array leaves to batch over")
    size = int(jnp.shape(leaves[0])[0])
    problems = eqx.filter_vmap(build)(params)
    bigger = jax.tree_util.tree_map(
        lambda x: jax.ShapeDtypeStruct((size + 1,) + jnp.shape(x)[1:], jnp.result_type(x)), params
    )
    shapes = eqx.filter_eval_shape(eqx.filter_vmap(build), bigger)
    axes = jax.tree_util.tree_map(
        lambda x, s: 0 if eqx.is_array(x) and x.ndim > 0 and s.shape[:1] == (size + 1,) else None,
        problems, shapes,
    )
    return problems, axes


@eqx.filter_jit
def _kernel(problems, axes, controller, ctrl_axis, t1, dt, tab: Tableau, unroll, checkpoint_every,
            lower_linalg, draws_last=True):
    t0 = problems.t0
    n = fixed_grid_steps(t0, t1, dt)
    y0 = eqx.filter_vmap(initial_state, in_axes=(axes, ctrl_axis))(problems, controller)
    lane = lower_small_linalg(_lane_rhs) if lower_linalg else _lane_rhs
    # Draws on the last (contiguous) axis: every per-draw scalar is one unit-stride vector.
    ax = -1 if draws_last else 0
    rhs = eqx.filter_vmap(lane, in_axes=(axes, ctrl_axis, None, ax), out_axes=ax)
    update = jax.vmap(_update_monitors, in_axes=ax, out_axes=ax)
    dyn0 = tuple(jnp.moveaxis(getattr(y0, f), 0, ax) for f in _DYN)
    mon0 = jax.tree_util.tree_map(lambda x: jnp.moveaxis(x, 0, ax), y0.monitors)
    dtype = y0.q.dtype
    k1_0, _ = rhs(problems, controller, jnp.asarray(t0, dtype), dyn0)

    def step(k, carry):
        dyn, mon, k1 = carry
        kf = k.astype(dtype)
        tk = t0 + kf * dt
        tn = jnp.where(k == n - 1, jnp.asarray(t1, dtype), t0 + (kf + 1) * dt)
        h = tn - tk
        ks = [k1]
        sig = None
        for i in range(1, tab.stages):
            yi = _axpy(dyn, h, tab.a[i - 1], ks)
            ki, sig = rhs(problems, controller, tk + tab.c[i - 1] * h, yi)
            ks.append(ki)
        if tab.fsal:
            dyn1 = yi  # A's last row is b: the last stage point is y_{k+1}
            k_next = ks[-1]
        else:
            dyn1 = _axpy(dyn, h, tab.b, ks)
            k_next, sig = rhs(problems, controller, tn, dyn1)
        mon = update(mon, sig)
        return dyn1, mon, k_next

    carry = (dyn0, mon0, k1_0)
    if checkpoint_every is None or checkpoint_every >= n:
        carry = jax.lax.fori_loop(0, n, step, carry, unroll=unroll)
    else:
        # Reverse mode stores one carry per block of ``checkpoint_every`` steps and recomputes
        # the steps inside a block (memory ~ (n/B + B) carries instead of n·stages).
        B = int(checkpoint_every)
        nblocks, rest = divmod(n, B)

        @jax.checkpoint
        def block(j, c):
            return jax.lax.fori_loop(j * B, (j + 1) * B, step, c, unroll=unroll)

        carry = jax.lax.fori_loop(0, nblocks, block, carry)
        if rest:
            carry = jax.lax.fori_loop(nblocks * B, n, step, carry, unroll=unroll)
    dyn, mon, _ = jax.tree_util.tree_map(lambda x: jnp.moveaxis(x, ax, 0), carry)
    final = ClosedLoopState(*dyn, monitors=mon)
    metrics = eqx.filter_vmap(Metrics.from_state, in_axes=(axes, 0, None))(problems, final, t1)
    finite = jax.vmap(Metrics.all_finite)(metrics)
    nb = final.q.shape[0]
    steps = jnp.full((nb,), n, dtype=jnp.asarray(0).dtype)  # diffrax's integer type
    return SimulationResult(
        metrics=metrics,
        final_state=final,
        trajectory=None,
        num_steps=steps,
        num_accepted_steps=steps,
        num_rejected_steps=jnp.zeros((nb,), jnp.int32),
        status=jnp.zeros((nb,), jnp.int32),
        diverged=~finite,
    )


def simulate_fixed_step_batch(
    problems: TrackingProblem,
    axes,
    controller: Controller,
    *,
    batch_controller: bool = False,
    t1: float = 10.0,
    dt: float = 1e-4,
    solver=None,
    unroll: int = 1,
    checkpoint_every: int | None = None,
    lower_linalg: bool = True,
) -> SimulationResult:
    """Integrate a batch of closed loops on a fixed grid (one compiled call, no chunking).

    ``problems``: a :class:`TrackingProblem` whose leaves marked 0 in ``axes`` are batched on
    axis 0 (see :func:`build_batch`).  ``solver``: an explicit diffrax solver whose Butcher
    tableau is used (default Dormand–Prince 5).  ``unroll``: steps per loop iteration.
    ``checkpoint_every``: steps per gradient checkpoint (bounds reverse-mode memory).
    ``lower_linalg``: evaluate each draw's small matrix algebra elementwise
    (:func:`smcjax._simd.lower_small_linalg`; ``False`` keeps XLA's batched LAPACK/dot calls).
    Returns a batched :class:`SimulationResult` (no trajectory) with the metrics of
    :func:`smcjax.simulate.simulate` on the same grid.
    """
    tab = tableau_of(solver)
    if tab is None:
        raise ValueError(
            f"fixed-step kernel needs an explicit Runge-Kutta solver, got {type(solver).__name__}; "
            "use method='diffrax' for implicit/IMEX solvers"
        )
    if dt is None:
        raise ValueError("fixed-step kernel needs a step dt > 0, got dt = None")
    fixed_grid_steps(problems.t0, t1, dt)
    for name, v in (("unroll", unroll), ("checkpoint_every", checkpoint_every)):
        if v is not None and (int(v) != v or v < 1):
            raise ValueError(f"{name} must be a positive integer, got {v!r}")
    ctrl_axis = 0 if batch_controller else None
    ce = None if checkpoint_every is None else int(checkpoint_every)
    return _kernel(
        problems, axes, controller, ctrl_axis, float(t1), float(dt), tab, int(unroll), ce,
        bool(lower_linalg),
    )


def _leading_size(tree) -> int:
    sizes = {int(jnp.shape(x)[0]) for x in jax.tree_util.tree_leaves(tree) if jnp.ndim(x) > 0}
    if len(sizes) != 1:
        raise ValueError(
            "simulate_batch: every leaf of params must share one leading (draw) size, "
            f"got {sorted(sizes)}"
        )
    return sizes.pop()


def _take(tree, start, stop, pad_to):
    """Rows [start, stop) of every leaf, padded to ``pad_to`` rows by repeating the last row."""
    def f(x):
        x = x[start:stop]
        if x.shape[0] < pad_to:
            x = jnp.concatenate([x, jnp.repeat(x[-1:], pad_to - x.shape[0], axis=0)])
        return x

    return jax.tree_util.tree_map(f, tree)


def simulate_fixed_step_batch_from_params(
    build,
    params,
    controller: Controller,
    *,
    batch_controller: bool = False,
    t1: float = 10.0,
    dt: float = 1e-4,
    solver=None,
    unroll: int = 1,
    chunk_size: int | None = None,
    checkpoint_every: int | None = None,
    lower_linalg: bool = True,
) -> SimulationResult:
    """``simulate_batch(build, params, controller, method="fixed-step")``.

    Draws are processed ``chunk_size`` at a time (default: all at once); every chunk has the
    same shape (the last one is padded), so one compilation serves all of them.
    """
    size = _leading_size(params)
    if chunk_size is None or chunk_size >= size:
        problems, axes = build_batch(build, params)
        return simulate_fixed_step_batch(
            problems, axes, controller, batch_controller=batch_controller, t1=t1, dt=dt,
            solver=solver, unroll=unroll, checkpoint_every=checkpoint_every,
            lower_linalg=lower_linalg,
        )
    if int(chunk_size) != chunk_size or chunk_size < 1:
        raise ValueError(f"chunk_size must be a positive integer, got {chunk_size!r}")
    parts = []
    for start in range(0, size, chunk_size):
        stop = min(start + chunk_size, size)
        p = _take(params, start, stop, chunk_size)
        c = _take(controller, start, stop, chunk_size) if batch_controller else controller
        problems, axes = build_batch(build, p)
        r = simulate_fixed_step_batch(
            problems, axes, c, batch_controller=batch_controller, t1=t1, dt=dt, solver=solver,
            unroll=unroll, checkpoint_every=checkpoint_every, lower_linalg=lower_linalg,
        )
        parts.append(jax.tree_util.tree_map(lambda x, k=stop - start: x[:k], r))
    return jax.tree_util.tree_map(lambda *xs: jnp.concatenate(xs), *parts)


__all__ = [
    "Tableau",
    "build_batch",
    "fixed_grid_steps",
    "simulate_fixed_step_batch",
    "simulate_fixed_step_batch_from_params",
    "tableau_of",
]
