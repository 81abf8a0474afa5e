"""Layer 4 — many closed loops in one compiled computation (the sweep and tuning engine).

``simulate_batch`` dispatches to ``jax.vmap`` of :func:`smcjax.closedloop.simulate` or to the
batched kernels; the jaxpr rewriting that makes the fixed-step kernel fast is fenced in
:mod:`smcjax.batch._lowering` (see its README).
"""

from smcjax.batch.dispatch import METHODS as METHODS
from smcjax.batch.dispatch import example_builder as example_builder
from smcjax.batch.dispatch import fixed_step_eligible as fixed_step_eligible
from smcjax.batch.dispatch import simulate_batch as simulate_batch
from smcjax.batch.fixed_step import build_batch as build_batch
from smcjax.batch.fixed_step import simulate_fixed_step_batch as simulate_fixed_step_batch
