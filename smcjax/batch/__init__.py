"""Layer 4 — many closed loops in one compiled computation (the sweep and tuning engine).

Engines are values (:mod:`~smcjax.batch.engine`: ``FixedStep``, ``Adaptive``, ``Diffrax``) chosen
by one rule, :func:`~smcjax.batch.engine.select_engine`, and run by ``simulate_batch``: the
batched kernels (fixed-step :mod:`~smcjax.batch.fixed_step`; per-draw adaptive steps with explicit
pairs or Rosenbrock methods :mod:`~smcjax.batch.adaptive`) or ``jax.vmap`` of
:func:`smcjax.closedloop.simulate`; the jaxpr rewriting that makes the fixed-step kernel fast is
fenced in :mod:`smcjax.batch._lowering` (see its README).
"""

from smcjax.batch.adaptive import ADAPTIVE_METHODS as ADAPTIVE_METHODS
from smcjax.batch.adaptive import choose_method as choose_method
from smcjax.batch.adaptive import simulate_adaptive_batch as simulate_adaptive_batch
from smcjax.batch.adaptive import simulate_adaptive_batch_from_params as simulate_adaptive_batch_from_params
from smcjax.batch.dispatch import GRADIENT_ENGINES as GRADIENT_ENGINES
from smcjax.batch.dispatch import METHODS as METHODS
from smcjax.batch.dispatch import GradientPlan as GradientPlan
from smcjax.batch.dispatch import adaptive_eligible as adaptive_eligible
from smcjax.batch.dispatch import example_builder as example_builder
from smcjax.batch.dispatch import fixed_step_eligible as fixed_step_eligible
from smcjax.batch.dispatch import plan_gradients as plan_gradients
from smcjax.batch.dispatch import simulate_batch as simulate_batch
from smcjax.batch.engine import ENGINE_METHODS as ENGINE_METHODS
from smcjax.batch.engine import Adaptive as Adaptive
from smcjax.batch.engine import Diffrax as Diffrax
from smcjax.batch.engine import Engine as Engine
from smcjax.batch.engine import FixedStep as FixedStep
from smcjax.batch.engine import Sampled as Sampled
from smcjax.batch.engine import differentiated as differentiated
from smcjax.batch.engine import select_engine as select_engine
from smcjax.batch.fixed_step import build_batch as build_batch
from smcjax.batch.fixed_step import simulate_fixed_step_batch as simulate_fixed_step_batch
from smcjax.batch.sampled import simulate_sampled_batch_from_params as simulate_sampled_batch_from_params
