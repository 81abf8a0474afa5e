"""Many sampled-data closed loops in one computation (issue 21): ``jax.vmap`` of
:func:`smcjax.closedloop.sampled.sampled_core` over draws.

Between samples the force is held, so the high-gain feedback of the continuous laws no longer
makes the integration stiff: each period is integrated with fixed explicit Runge–Kutta sub-steps
(:mod:`smcjax.closedloop.sampled`).  Each draw gets its global index (``draw_offset + i``), which
keys its measurement noise, so a draw's result does not depend on the batch it is in or on the
chunking.  Returns a batched :class:`~smcjax.closedloop.sampled.SampledSimulationResult`: the
same :class:`~smcjax.closedloop.metrics.Metrics` and verdict fields as the other batch kernels,
plus the per-draw saturation fractions.

Drawn implementation parameters (``delay``, ``force_limit``, ``noise:q``, ``noise:qd``;
:data:`~smcjax.closedloop.implementation.DRAWN_PARAMETERS`) may sit in ``params`` next to the
actual system's: they are taken out before the system is built and put into each draw's
implementation (:meth:`~smcjax.closedloop.implementation.Implementation.with_values`), vmapped
like the physical parameters (one program for every value).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp

from smcjax.batch._lowering import lower_small_linalg
from smcjax.batch.fixed_step import build_batch
from smcjax.closedloop.implementation import Implementation, split_drawn
from smcjax.closedloop.sampled import SampledSimulationResult, check_sampled_inputs, sampled_core
from smcjax.closedloop.tableau import Tableau
from smcjax.control.controllers import Controller
from smcjax.errors import ConfigError

#: the small-linear-algebra lowering of the per-step right-hand side, by ``lower_linalg`` value
_LOWERINGS = {"none": None, "scalar": lower_small_linalg,
              "vector": lambda f: lower_small_linalg(f, vector=True)}


@eqx.filter_jit
def _kernel(problems, axes, controller, ctrl_axis, implementation, impl_axis, draws, values, *, t1, dt,
            tab: Tableau, lower_linalg: str = "scalar") -> SampledSimulationResult:
    lower = _LOWERINGS[lower_linalg]

    def one(problem, ctrl, impl, draw, vals):
        return sampled_core(problem, ctrl, impl.with_values(vals) if vals else impl, draw, t1=t1, dt=dt, tab=tab,
                            lower=lower)

    return eqx.filter_vmap(one, in_axes=(axes, ctrl_axis, impl_axis, 0, 0))(problems, controller, implementation,
                                                                            draws, values)


def _leading_size(tree) -> int:
    sizes = {int(jnp.shape(x)[0]) for x in jax.tree_util.tree_leaves(tree) if jnp.ndim(x) > 0}
    if len(sizes) != 1:
        raise ConfigError("simulate_sampled_batch: every leaf of params must share one leading (draw) size, "
                          f"got {sorted(sizes)}")
    return sizes.pop()


def _take(tree, idx):
    return jax.tree_util.tree_map(lambda x: x[idx] if eqx.is_array(x) else x, tree)


def _first(tree):
    return jax.tree_util.tree_map(lambda x: x[0] if eqx.is_array(x) else x, tree)


def simulate_sampled_batch_from_params(
    build,
    params,
    controller: Controller,
    implementation: Implementation,
    *,
    t1: float = 10.0,
    dt: float | None = 1e-4,
    solver=None,
    batch_controller: bool = False,
    batch_implementation: bool = False,
    chunk_size: int | None = None,
    draw_offset: int = 0,
    draw_index=None,
    lower_linalg: str = "scalar",
) -> SampledSimulationResult:
    """Simulate ``build(params[i])`` for every draw i with the digital ``implementation``.

    ``params``: a pytree of per-draw arrays (leading axis = draws), as for
    :func:`smcjax.batch.simulate_batch`; ``controller``: shared, or batched on axis 0 with
    ``batch_controller``; ``implementation``: shared, or (``batch_implementation``) one whose
    array fields (delay, noise σ, limits) all carry a leading draw axis, e.g. made by
    ``eqx.filter_vmap(lambda d: Implementation(1e-3, delay=d, max_delay=2e-3))(delays)``.
    ``t1``, ``dt`` (the largest sub-step), ``solver`` as for
    :func:`~smcjax.closedloop.sampled.simulate_sampled`.  Draw i has the global index
    ``draw_offset + i`` (its noise stream).  ``chunk_size``: draws per compiled call (the last
    chunk is padded; the padding is dropped).  ``draw_index``: the draws' global indices as an
    (int) array of the draws' length, traced (a sweep's chunk program passes them, so one program
    serves every chunk); it replaces ``draw_offset`` and needs ``chunk_size=None``.
    ``params`` may also hold drawn implementation parameters (module docstring), one value per draw.
    ``lower_linalg``: ``"scalar"`` (default) unrolls each draw's small matrix algebra (M⁻¹, the FECM's
    solves, Eqs. (7)-(8)) into elementwise arithmetic across the draws
    (:func:`~smcjax.batch._lowering.lower_small_linalg`), ``"vector"`` its whole-vector form, ``"none"``
    the plain vmapped body (batched LAPACK calls); the results agree to rounding.
    """
    if lower_linalg not in _LOWERINGS:
        raise ConfigError(f"lower_linalg must be one of {', '.join(_LOWERINGS)}, got {lower_linalg!r}")
    size = _leading_size(params)
    params, values = split_drawn(params)
    if values:
        if batch_implementation:
            raise ConfigError("simulate_sampled_batch: give drawn implementation parameters in params or a "
                              "batched implementation, not both")
        for name in values:  # the checks of with_values, on the concrete implementation
            implementation.with_values({name: 0.0})
    values = {k: jnp.asarray(v) for k, v in values.items()}
    if draw_index is not None:
        if chunk_size is not None:
            raise ConfigError("simulate_sampled_batch: give draw_index or chunk_size, not both")
        ctrl_axis, impl_axis = (0 if batch_controller else None), (0 if batch_implementation else None)
        tab = check_sampled_inputs(build(_first(params)), _first(controller) if batch_controller else controller,
                                   _first(implementation) if batch_implementation else implementation, solver)
        problems, axes = build_batch(build, params)
        return _kernel(problems, axes, controller, ctrl_axis, implementation, impl_axis,
                       jnp.asarray(draw_index, jnp.int32), values, t1=float(t1), dt=None if dt is None else float(dt),
                       tab=tab, lower_linalg=lower_linalg)
    if int(draw_offset) != draw_offset or draw_offset < 0:
        raise ConfigError(f"draw_offset must be an integer >= 0, got {draw_offset!r}")
    if chunk_size is None or chunk_size >= size:
        chunk = size
    elif int(chunk_size) != chunk_size or chunk_size < 1:
        raise ConfigError(f"chunk_size must be a positive integer, got {chunk_size!r}")
    else:
        chunk = int(chunk_size)
    ctrl_axis = 0 if batch_controller else None
    impl_axis = 0 if batch_implementation else None
    tab = check_sampled_inputs(build(_first(params)), _first(controller) if batch_controller else controller,
                               _first(implementation) if batch_implementation else implementation, solver)
    parts = []
    for start in range(0, size, chunk):
        stop = min(start + chunk, size)
        idx = jnp.arange(start, start + chunk)
        idx = jnp.minimum(idx, size - 1)  # pad by repeating the last draw
        p = _take(params, idx)
        c = _take(controller, idx) if batch_controller else controller
        im = _take(implementation, idx) if batch_implementation else implementation
        problems, axes = build_batch(build, p)
        draws = (int(draw_offset) + idx).astype(jnp.int32)
        r = _kernel(problems, axes, c, ctrl_axis, im, impl_axis, draws, _take(values, idx), t1=float(t1),
                    dt=None if dt is None else float(dt), tab=tab, lower_linalg=lower_linalg)
        parts.append(jax.tree_util.tree_map(lambda x, k=stop - start: x[:k], r))
    if len(parts) == 1:
        return parts[0]
    return jax.tree_util.tree_map(lambda *xs: jnp.concatenate(xs), *parts)


__all__ = ["simulate_sampled_batch_from_params"]
