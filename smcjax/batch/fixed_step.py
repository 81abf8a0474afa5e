"""Fast batched fixed-step integration of the closed loop (the sweep path of issue 6).

``simulate_fixed_step_batch(problems, controller, ...)`` integrates a *batch* of closed loops
(nominal Eq. (13) + actual Eq. (16) + ∫e + the quadratures ΔE_i = ∫|u_i| dt of Eq. (58) and
∫e_i² dt) with an explicit Runge–Kutta method on a fixed grid, as one ``lax.fori_loop`` over a
vectorised step.  It gives the same :class:`~smcjax.closedloop.metrics.Metrics` as
``jax.vmap(simulate)`` with ``diffrax.ConstantStepSize`` (the reference path), but

* it carries only the dynamic states and the running monitors (no diffrax bookkeeping, no
  solver state, no error estimate, no dense output);
* an FSAL tableau (Dormand–Prince 5) evaluates the right-hand side 6 times per step, the
  7th stage f(t_{k+1}, y_{k+1}) doubling as the monitors' signals (max|e|, max|ė|, max|u|,
  Σ|u_{k+1} − u_k|, max‖δq̈‖∞ of Eq. (20)); diffrax's ``MonitoredSolver`` spends a 7th;
* with ``lower_linalg`` (default) the per-draw step is *scalarised*
  (:func:`smcjax.batch._lowering.evaluate_scalar`): the carry is a struct of arrays, one (N,)
  vector per scalar of the state, and the loop body holds only elementwise operations on such
  vectors (data movement resolved at trace time, small matrix algebra unrolled, structural zeros
  such as the off-diagonal of M = m I dropped), with a fusion barrier between Runge–Kutta
  stages; measured 1.5–1.8x faster than the vmapped (3, N)-array body with unrolled linear
  algebra, several times faster than the plain vmapped body (``lower_linalg=False``, batched
  LAPACK) on the spherical pendulum (numbers: ``smcjax/batch/_lowering/README.md``);
* the draw axis is laid out for SIMD and processed in cache-sized chunks, and a batch whose
  draws are sharded over several devices (e.g. two host CPU devices) runs on all of them.

The grid is uniform: n = ⌊(t₁ − t₀ − 1e-10)/dt⌋ + 1 steps of h = (t₁ − t₀)/n ≤ dt
(:func:`~smcjax.closedloop.tableau.fixed_grid_steps`; h = dt when t₁ − t₀ is a multiple of dt), with
t_k = t₀ + (t₁ − t₀)(k/n) — the grid :func:`~smcjax.closedloop.simulate.simulate` hands
``diffrax.ConstantStepSize`` (as ``dt0 = h``), so both paths step through the same times.  Each draw is
an independent lane: a NaN or diverging draw is flagged by ``diverged`` and never touches the
other lanes (nothing reduces across the draw axis).
"""

from __future__ import annotations

import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from smcjax.batch._lowering import evaluate_scalar, lower_small_linalg, pack_scalars, scalar_objects
from smcjax.batch._native import BuildError, Unsupported, available, native_steps, step_key
from smcjax.closedloop.divergence import check_divergence
from smcjax.closedloop.metrics import Metrics
from smcjax.closedloop.signals import (
    DYNAMIC_FIELDS,
    ClosedLoopState,
    closed_loop_signals,
    initial_state,
    state_derivatives,
    update_monitors,
)
from smcjax.closedloop.simulate import SimulationResult
from smcjax.closedloop.tableau import Tableau, fixed_grid_steps, tableau_of
from smcjax.control.controllers import Controller
from smcjax.errors import ConfigError
from smcjax.model.problem import TrackingProblem

#: ``lower_linalg=True`` scalarises the step (one traced operation per scalar operation of a step,
#: so the program grows with the step's flops, ~n³) up to this many joints — the paper's systems
#: (n ≤ 3) — and above it runs the vmapped step with :func:`lower_small_linalg` applied to the
#: right-hand side (whole-vector formulas: O(n) traced operations, no LAPACK in the loop).
#: Measured (benchmarks/compile_scaling.py, issue 20): the scalarised DP5 program of an n-link
#: chain had 30,072 / 89,882 StableHLO operations at n = 2 / 4
SCALARISE_MAX_N = 3


def lane_rhs(problem: TrackingProblem, controller: Controller, t, dyn: tuple):
    """Right-hand side of one draw: ``(derivatives, signals)``.

    ``dyn`` = (q, q̇, q_c, q̇_c, ∫e, z, ΔE, ∫e²), the fields :data:`DYNAMIC_FIELDS` of
    :class:`ClosedLoopState` (nominal q, actual q_c).  ``derivatives``: their time derivatives,
    q̈ of the nominal system Eq. (13), q̈_c of the actual one Eq. (16), e = q_c − q (Eq. (17)),
    the controller's own state rate, |u| (the integrand of ΔE, Eq. (58)) and e².  ``signals``:
    the :class:`~smcjax.closedloop.signals.Signals` at (t, dyn), for the monitors.
    """
    y = ClosedLoopState(*dyn, monitors=None)
    sig = closed_loop_signals(problem, controller, t, y)
    return state_derivatives(y, sig), sig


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
        raise ConfigError("simulate_batch: params has no array leaves to batch over")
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


def _fusion_barrier(pred, tree):
    """``tree`` unchanged, through a conditional XLA cannot see through (``pred`` is always true
    where it is used; the other branch is −(−x), also the identity).

    XLA:CPU drops ``optimization_barrier`` before fusion; without a barrier it re-computes each
    Runge-Kutta stage inside the fusions of every later stage (measured: ~7x the fused ops).
    """
    return jax.lax.cond(pred, lambda x: x,
                        lambda x: jax.tree_util.tree_map(lambda y: jax.lax.neg(jax.lax.neg(y)), x),
                        tree)


def _lane_step(problem, controller, k, carry, *, tab: Tableau, n, t0, t1, barrier=True, rhs=lane_rhs):
    """One step of one draw: (dyn, monitors, k₁) at t_k -> the same at t_{k+1}; ``barrier``:
    a fusion barrier between stages (the scalarised body needs it, the vmapped one does not);
    ``rhs``: :func:`lane_rhs` or a rewrite of it."""
    dyn, mon, k1 = carry
    dtype = dyn[0].dtype
    kf, nf = k.astype(dtype), jnp.asarray(n, dtype)

    def grid(j):  # diffrax 0.7's ConstantStepSize times for dt0 = (t1 - t0)/n: t0, t0 + dt0, t0 + (t1 - t0)(j/n), t1
        return jnp.where(j == 0, jnp.asarray(t0, dtype), jnp.where(
            j == 1, t0 + (t1 - t0) / n, jnp.where(j == n, jnp.asarray(t1, dtype), t0 + (t1 - t0) * (j / nf))))

    tk, tn = grid(kf), grid(kf + 1)
    h = tn - tk
    ks = [k1]
    sig = None
    for i in range(1, tab.stages):
        yi = _axpy(dyn, h, tab.a[i - 1], ks)
        ki, sig = rhs(problem, controller, tk + tab.c[i - 1] * h, yi)
        if barrier and i < tab.stages - 1:
            # keep XLA from re-computing each stage inside every later stage's fusions
            yi, ki = _fusion_barrier(h > 0, (yi, ki))
        ks.append(ki)
    if tab.fsal:
        dyn1 = yi  # A's last row is b: the last stage point is y_{k+1}
        k_next = ks[-1]
    else:
        dyn1 = _axpy(dyn, h, tab.b, ks)
        k_next, sig = rhs(problem, controller, tn, dyn1)
    return dyn1, update_monitors(mon, sig), k_next


# --- the scalarised struct-of-arrays step -------------------------------------------------------

def _param_leaves(problems, axes, controller, ctrl_axis):
    """The array leaves of ``(problems, controller)``, whether each is batched (leading draw
    axis) or shared, and ``rebuild(leaves) -> (problems, controller)``."""
    def flags(tree, batched):  # one bool per leaf of ``tree``
        return jax.tree_util.tree_map(lambda y: batched and eqx.is_array(y), tree)

    params = (problems, controller)
    batched = (jax.tree_util.tree_map(lambda a, x: flags(x, a == 0), axes, problems,
                                      is_leaf=lambda x: x is None),
               flags(controller, ctrl_axis == 0))
    is_array = jax.tree_util.tree_leaves(jax.tree_util.tree_map(eqx.is_array, params))
    arrays, static = eqx.partition(params, eqx.is_array)
    leaves, treedef = jax.tree_util.tree_flatten(arrays)
    bflags = [f for f, a in zip(jax.tree_util.tree_leaves(batched), is_array, strict=True) if a]

    def rebuild(flat):
        return eqx.combine(jax.tree_util.tree_unflatten(treedef, list(flat)), static)

    return leaves, bflags, rebuild


def _per_draw(x, batched):
    return jax.ShapeDtypeStruct(x.shape[1:] if batched else x.shape, x.dtype)


def _scalars(x, batched):
    """An array -> its scalars ((N,) vectors where batched), row-major."""
    shape = x.shape[1:] if batched else x.shape
    return [x[(slice(None),) + i] if batched else x[i] for i in np.ndindex(shape)]


def _parts(seq, sizes):
    """``seq`` cut into consecutive pieces of the given sizes."""
    out, off = [], 0
    for m in sizes:
        out.append(seq[off:off + m])
        off += m
    return out


def _join(scalars, specs, treedef, nb):
    """The inverse of :func:`_scalars` over a pytree: (N,) vectors -> (N, ...) arrays."""
    out = []
    for part, sp in zip(_parts(scalars, [math.prod(s.shape) for s in specs]), specs, strict=True):
        x = jnp.stack(part, axis=-1) if part else jnp.zeros((nb, 0), sp.dtype)
        out.append(x.reshape((nb,) + sp.shape))
    return jax.tree_util.tree_unflatten(treedef, out)


def _soa_step(problems, axes, controller, ctrl_axis, carry0, step_kw):
    """The step as a function of a struct-of-arrays carry (one (N,) vector per scalar).

    The per-draw step is traced once and evaluated scalar by scalar
    (:func:`smcjax.batch._lowering.evaluate_scalar`), then vmapped: the loop body holds only
    elementwise operations on (N,) vectors (no (3, N) slices, concatenations, transposes or
    small batched matrices), which XLA fuses into a few loops.  Returns ``(step, scalars0, unpack)``.
    """
    leaves, batched, rebuild = _param_leaves(problems, axes, controller, ctrl_axis)
    c_leaves, c_def = jax.tree_util.tree_flatten(carry0)
    p_specs = [_per_draw(x, b) for x, b in zip(leaves, batched, strict=True)]
    c_specs = [_per_draw(x, True) for x in c_leaves]

    def flat_step(k, *flat):
        problem, ctrl = rebuild(flat[: len(leaves)])
        carry = jax.tree_util.tree_unflatten(c_def, flat[len(leaves):])
        return jax.tree_util.tree_leaves(_lane_step(problem, ctrl, k, carry, **step_kw))

    k_spec = jax.ShapeDtypeStruct((), jnp.asarray(0).dtype)
    closed = jax.make_jaxpr(flat_step)(k_spec, *p_specs, *c_specs)
    scalars = [_scalars(x, b) for x, b in zip(leaves, batched, strict=True)]
    shared = [s for s, b in zip(scalars, batched, strict=True) if not b]
    c_sizes = [math.prod(sp.shape) for sp in c_specs]

    def lane(p_batched, k, cs):  # one draw, everything scalar
        it_b, it_s = iter(p_batched), iter(shared)
        ins = [pack_scalars(next(it_b) if b else next(it_s), sp.shape)
               for b, sp in zip(batched, p_specs, strict=True)]
        ins += [pack_scalars(part, sp.shape)
                for part, sp in zip(_parts(cs, c_sizes), c_specs, strict=True)]
        outs = evaluate_scalar(closed.jaxpr, closed.consts, scalar_objects(k), *ins)
        return tuple(jnp.asarray(e, sp.dtype) for o, sp in zip(outs, c_specs, strict=True)
                     for e in o.reshape(-1))

    p_batched = tuple(s for s, b in zip(scalars, batched, strict=True) if b)
    vlane = jax.vmap(lane, in_axes=(0, None, 0))

    def step(k, cs):
        return vlane(p_batched, k, cs)

    scalars0 = tuple(e for x in c_leaves for e in _scalars(x, True))
    nb = c_leaves[0].shape[0]
    return step, scalars0, functools.partial(_join, specs=c_specs, treedef=c_def, nb=nb)


# --- the same step as generated C (backend="c") -----------------------------------------------

#: ``backend`` values of the fixed-step kernel: XLA's loop, or the scalarised step as generated C
BACKENDS = ("xla", "c", "auto")


def native_loop(problems, axes, controller, ctrl_axis, carry0, lane_step, k1: int, *, shared=(),
                until=None):
    """The per-draw ``lane_step(problem, controller, k, carry, *shared) -> carry`` for k = 0 …
    k1 − 1 as one generated C function over blocks of lanes (:mod:`smcjax.batch._native`), all
    steps in one host call; the step's jaxpr is evaluated scalar by scalar first.  ``carry0``:
    the draws' carry (a pytree, draws on axis 0); ``shared``: arrays passed to every draw (values
    that must not be baked into the generated code, e.g. tolerances: the build is cached by the
    step's jaxpr); ``until``: a boolean leaf of ``carry0`` (the leaf itself) — a group of lanes
    stops once it is set in all of them.  Returns the carry after the last step (forward only:
    no derivative).  Raises ``Unsupported``/``BuildError``."""
    leaves, batched, rebuild = _param_leaves(problems, axes, controller, ctrl_axis)
    shared = [jnp.asarray(x) for x in shared]
    c_leaves, c_def = jax.tree_util.tree_flatten(carry0)
    p_specs = [_per_draw(x, b) for x, b in zip(leaves, batched, strict=True)]
    p_specs += [jax.ShapeDtypeStruct(x.shape, x.dtype) for x in shared]
    c_specs = [_per_draw(x, True) for x in c_leaves]
    n_leaves = len(leaves)

    def flat_step(k, *flat):
        problem, ctrl = rebuild(flat[:n_leaves])
        extra = flat[n_leaves:len(p_specs)]
        carry = jax.tree_util.tree_unflatten(c_def, flat[len(p_specs):])
        return jax.tree_util.tree_leaves(lane_step(problem, ctrl, k, carry, *extra))

    k_spec = jax.ShapeDtypeStruct((), jnp.asarray(0).dtype)
    closed = jax.make_jaxpr(flat_step)(k_spec, *p_specs, *c_specs)
    p_sizes = [math.prod(sp.shape) for sp in p_specs]
    c_sizes = [math.prod(sp.shape) for sp in c_specs]

    def lane(k, *scalars):  # one draw, every input and output a scalar
        ps, cs = scalars[:sum(p_sizes)], scalars[sum(p_sizes):]
        ins = [pack_scalars(part, sp.shape) for part, sp in zip(_parts(ps, p_sizes), p_specs, strict=True)]
        ins += [pack_scalars(part, sp.shape) for part, sp in zip(_parts(cs, c_sizes), c_specs, strict=True)]
        outs = evaluate_scalar(closed.jaxpr, closed.consts, scalar_objects(k), *ins, loops=True)
        return [jnp.asarray(e, sp.dtype) for o, sp in zip(outs, c_specs, strict=True) for e in o.reshape(-1)]

    scalar_specs = [jax.ShapeDtypeStruct((), sp.dtype) for sp, m in zip(p_specs + c_specs, p_sizes + c_sizes,
                                                                       strict=True) for _ in range(m)]
    nb = c_leaves[0].shape[0]
    p_rows = [jnp.broadcast_to(s, (nb,)) for x, b in zip(leaves, batched, strict=True) for s in _scalars(x, b)]
    p_rows += [jnp.broadcast_to(s, (nb,)) for x in shared for s in _scalars(x, False)]
    c_rows = [e for x in c_leaves for e in _scalars(x, True)]
    row = None
    if until is not None:
        at = [i for i, x in enumerate(c_leaves) if x is until]
        if len(at) != 1 or c_sizes[at[0]] != 1:
            raise Unsupported("until must be one scalar-per-draw leaf of the carry")
        row = sum(c_sizes[:at[0]])
    key = step_key(closed, len(p_rows), len(c_rows), until=row)
    rows = native_steps(key, lambda: jax.make_jaxpr(lane)(k_spec, *scalar_specs), p_rows, c_rows, 0, k1,
                        until=row)
    return _join(list(rows), specs=c_specs, treedef=c_def, nb=nb)


def _native_loop(problems, axes, controller, ctrl_axis, y0, step_kw):
    """The scalarised fixed step as generated C (:func:`native_loop`): ``(dyn, monitors)`` after
    the last step, draws on axis 0.  Forward only (no derivative)."""
    dyn0 = tuple(getattr(y0, f) for f in DYNAMIC_FIELDS)
    t0 = jnp.asarray(step_kw["t0"], y0.q.dtype)
    k1_0, _ = eqx.filter_vmap(lane_rhs, in_axes=(axes, ctrl_axis, None, 0))(problems, controller, t0, dyn0)

    def step(problem, ctrl, k, carry):  # no fusion barrier: it only steers XLA
        return _lane_step(problem, ctrl, k, carry, barrier=False, **step_kw)

    dyn, mon, _ = native_loop(problems, axes, controller, ctrl_axis, (dyn0, y0.monitors, k1_0), step,
                              step_kw["n"])
    return dyn, mon


# --- the kernel ----------------------------------------------------------------------------------

def _scalarised_loop(problems, axes, controller, ctrl_axis, y0, step_kw):
    """``(step, carry0, to_axis0)`` of the scalarised struct-of-arrays body (``lower_linalg``)."""
    dyn0 = tuple(getattr(y0, f) for f in DYNAMIC_FIELDS)
    t0 = jnp.asarray(step_kw["t0"], y0.q.dtype)
    k1_0, _ = eqx.filter_vmap(lane_rhs, in_axes=(axes, ctrl_axis, None, 0))(
        problems, controller, t0, dyn0)
    return _soa_step(problems, axes, controller, ctrl_axis, (dyn0, y0.monitors, k1_0), step_kw)


def _vmapped_loop(problems, axes, controller, ctrl_axis, y0, step_kw, lane=lane_rhs):
    """``(step, carry0, to_axis0)`` of ``vmap`` of the per-draw step (``lower_linalg=False``; or,
    for more than :data:`SCALARISE_MAX_N` joints, with ``lane`` = :func:`lower_small_linalg` of
    :func:`lane_rhs`), draws on the last (contiguous) axis: every per-draw scalar is one
    unit-stride vector."""
    ax = -1
    rhs = eqx.filter_vmap(lane, in_axes=(axes, ctrl_axis, None, ax), out_axes=ax)
    dyn0 = tuple(jnp.moveaxis(getattr(y0, f), 0, ax) for f in DYNAMIC_FIELDS)
    mon0 = jax.tree_util.tree_map(lambda x: jnp.moveaxis(x, 0, ax), y0.monitors)
    k1_0, _ = rhs(problems, controller, jnp.asarray(step_kw["t0"], y0.q.dtype), dyn0)
    vstep = eqx.filter_vmap(functools.partial(_lane_step, barrier=False, rhs=lane, **step_kw),
                            in_axes=(axes, ctrl_axis, None, ax), out_axes=ax)

    def step(k, carry):
        return vstep(problems, controller, k, carry)

    def to_axis0(c):
        return jax.tree_util.tree_map(lambda x: jnp.moveaxis(x, ax, 0), c)

    return step, (dyn0, mon0, k1_0), to_axis0


def _run_steps(step, carry, n, unroll, checkpoint_every):
    """``n`` steps of ``step(k, carry)``; with ``checkpoint_every`` B, reverse mode stores one
    carry per block of B steps and recomputes the steps inside a block (memory ~ (n/B + B)
    carries instead of n·stages)."""
    if checkpoint_every is None or checkpoint_every >= n:
        return jax.lax.fori_loop(0, n, step, carry, unroll=unroll)
    B = int(checkpoint_every)
    nblocks, rest = divmod(n, B)

    @jax.checkpoint
    def block(c, j):
        # static trip count (a scan), so reverse mode works; k = j B + i is the global step index
        return jax.lax.fori_loop(0, B, lambda i, ci: step(j * B + i, ci), c, unroll=unroll), None

    carry, _ = jax.lax.scan(block, carry, jnp.arange(nblocks))
    if rest:
        carry = jax.lax.fori_loop(nblocks * B, n, step, carry, unroll=unroll)
    return carry


@eqx.filter_jit
def _kernel(problems, axes, controller, ctrl_axis, t1, dt, tab: Tableau, unroll, checkpoint_every,
            lower_linalg, backend="xla"):
    t0 = problems.t0
    n = fixed_grid_steps(t0, t1, dt)
    y0 = eqx.filter_vmap(initial_state, in_axes=(axes, ctrl_axis))(problems, controller)
    step_kw = dict(tab=tab, n=n, t0=t0, t1=t1)
    if backend in ("c", "auto") and _native_applies(problems, lower_linalg, checkpoint_every):
        try:
            dyn, mon = _native_loop(problems, axes, controller, ctrl_axis, y0, step_kw)
            return _result(problems, axes, ClosedLoopState(*dyn, monitors=mon), t1, n)
        except (BuildError, Unsupported):
            if backend == "c":
                raise  # "auto": the XLA loop below
    if not lower_linalg:
        loop = _vmapped_loop
    elif problems.n <= SCALARISE_MAX_N:
        loop = _scalarised_loop
    else:  # the scalarised body grows with the flops of a step (~n³): see SCALARISE_MAX_N
        loop = functools.partial(_vmapped_loop, lane=lower_small_linalg(lane_rhs, vector=True))
    step, carry, to_axis0 = loop(problems, axes, controller, ctrl_axis, y0, step_kw)
    dyn, mon, _ = to_axis0(_run_steps(step, carry, n, unroll, checkpoint_every))
    return _result(problems, axes, ClosedLoopState(*dyn, monitors=mon), t1, n)


def _result(problems, axes, final: ClosedLoopState, t1, n) -> SimulationResult:
    """The batched result of the final states after n steps (metrics, divergence verdict)."""
    metrics = eqx.filter_vmap(Metrics.from_state, in_axes=(axes, 0, None))(problems, final, t1)
    nb = final.q.shape[0]
    verdict = eqx.filter_vmap(check_divergence, in_axes=(axes, 0, 0, 0))(
        problems, metrics, final, jnp.zeros((nb,), jnp.int32))
    steps = jnp.full((nb,), n, dtype=jnp.asarray(0).dtype)  # diffrax's integer type
    return SimulationResult(
        metrics=metrics,
        final_state=final,
        trajectory=None,
        num_steps=steps,
        num_accepted_steps=steps,
        num_rejected_steps=jnp.zeros((nb,), jnp.int32),
        status=verdict.status,
        diverged=verdict.diverged,
        divergence_reason=verdict.reason,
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
    backend: str = "xla",
) -> SimulationResult:
    """Integrate a batch of closed loops on a fixed grid (one compiled call, no chunking).

    ``problems``: a :class:`TrackingProblem` whose leaves marked 0 in ``axes`` are batched on
    axis 0 (see :func:`build_batch`).  ``solver``: an explicit diffrax solver whose Butcher
    tableau is used (default Dormand–Prince 5).  ``unroll``: steps per loop iteration.
    ``checkpoint_every``: steps per gradient checkpoint (bounds reverse-mode memory).
    ``lower_linalg``: the scalarised struct-of-arrays loop body, each draw's small matrix algebra
    unrolled elementwise (see the module docstring); ``False``: ``vmap`` of the per-draw step,
    with XLA's batched LAPACK/dot calls.  ``backend``: ``"xla"`` (the loop XLA compiles), or
    ``"c"``: the scalarised step generated as C and compiled by the system's compiler, the whole
    loop in one host call (:mod:`smcjax.batch._native`; forward runs only, ≤ 3 joints, a
    primitive it cannot translate or a missing compiler is a :class:`ConfigError`); ``"auto"``:
    ``"c"`` where it applies and builds, else the XLA loop.
    Returns a batched :class:`SimulationResult` (no trajectory) with the metrics of
    :func:`smcjax.simulate.simulate` on the same grid.
    """
    tab = tableau_of(solver)
    if tab is None:
        raise ConfigError(
            f"fixed-step kernel needs an explicit Runge-Kutta solver, got {type(solver).__name__}; "
            "use method='diffrax' for implicit/IMEX solvers"
        )
    if dt is None:
        raise ConfigError("fixed-step kernel needs a step dt > 0, got dt = None")
    fixed_grid_steps(problems.t0, t1, dt)
    for name, v in (("unroll", unroll), ("checkpoint_every", checkpoint_every)):
        if v is not None and (int(v) != v or v < 1):
            raise ConfigError(f"{name} must be a positive integer, got {v!r}")
    ctrl_axis = 0 if batch_controller else None
    ce = None if checkpoint_every is None else int(checkpoint_every)
    _check_backend(backend, problems, lower_linalg, checkpoint_every)
    try:
        return _kernel(
            problems, axes, controller, ctrl_axis, float(t1), float(dt), tab, int(unroll), ce,
            bool(lower_linalg), backend,
        )
    except (_native_errors()) as err:
        raise ConfigError(f"fixed-step kernel, backend='c': {err}; use backend='xla'") from None


def _native_errors() -> tuple:
    return (BuildError, Unsupported)


def _native_applies(problems, lower_linalg, checkpoint_every) -> bool:
    """The generated-C loop applies: the scalarised body, no checkpoints, a C compiler."""
    return (bool(lower_linalg) and problems.n <= SCALARISE_MAX_N and checkpoint_every is None
            and available()[0])


def check_backend(backend, unfit: str | None = None) -> None:
    """``backend`` is one of :data:`BACKENDS`; ``"c"`` needs a C compiler and a run the
    generated loop applies to (``unfit``: what it runs and what was given, else None)."""
    if backend not in BACKENDS:
        raise ConfigError(f"backend must be one of {', '.join(BACKENDS)}, got {backend!r}")
    if backend != "c":
        return
    if unfit is not None:
        raise ConfigError(f"backend='c' {unfit}")
    ok, why = available()
    if not ok:
        raise ConfigError(f"backend='c': {why}")


def _check_backend(backend, problems, lower_linalg, checkpoint_every) -> None:
    fits = lower_linalg and problems.n <= SCALARISE_MAX_N and checkpoint_every is None
    check_backend(backend, None if fits else (
        f"runs the scalarised loop body only (lower_linalg=True, at most {SCALARISE_MAX_N} joints, no "
        f"checkpoint_every), got lower_linalg={lower_linalg}, {problems.n} joints"))


def _leading_size(tree) -> int:
    sizes = {int(jnp.shape(x)[0]) for x in jax.tree_util.tree_leaves(tree) if jnp.ndim(x) > 0}
    if len(sizes) != 1:
        raise ConfigError(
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
    backend: str = "xla",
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
            lower_linalg=lower_linalg, backend=backend,
        )
    if int(chunk_size) != chunk_size or chunk_size < 1:
        raise ConfigError(f"chunk_size must be a positive integer, got {chunk_size!r}")
    parts = []
    for start in range(0, size, chunk_size):
        stop = min(start + chunk_size, size)
        p = _take(params, start, stop, chunk_size)
        c = _take(controller, start, stop, chunk_size) if batch_controller else controller
        problems, axes = build_batch(build, p)
        r = simulate_fixed_step_batch(
            problems, axes, c, batch_controller=batch_controller, t1=t1, dt=dt, solver=solver,
            unroll=unroll, checkpoint_every=checkpoint_every, lower_linalg=lower_linalg, backend=backend,
        )
        parts.append(jax.tree_util.tree_map(lambda x, k=stop - start: x[:k], r))
    return jax.tree_util.tree_map(lambda *xs: jnp.concatenate(xs), *parts)


__all__ = [
    "BACKENDS",
    "Tableau",
    "build_batch",
    "lane_rhs",
    "fixed_grid_steps",
    "simulate_fixed_step_batch",
    "simulate_fixed_step_batch_from_params",
    "tableau_of",
]
