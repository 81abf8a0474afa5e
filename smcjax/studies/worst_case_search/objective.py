"""The worst-case objective J(z) over the parameter box: the metrics, the engine of its runs, its compiled
forward and gradient programs (cached by content)."""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import math
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from smcjax.batch import example_builder, simulate_batch
from smcjax.batch.dispatch import GradientPlan
from smcjax.batch.engine import Engine, FixedStep, Sampled, as_engine, differentiated, engine_key, select_engine
from smcjax.closedloop.settings import SolverSettings
from smcjax.errors import ConfigError
from smcjax.studies.cache import ProgramCache, announced_compile
from smcjax.studies.uncertainty import ParameterBox
from smcjax.systems import PaperExample, system_key

#: metric name -> (definition, what its gradient is)
WORST_CASE_METRICS: dict[str, tuple[str, str]] = {
    "max_abs_error": ("max_t ||e(t)||_inf = max_i max_t |e_i(t)| over the solver steps (coordinate units)",
                      "d|e_i(t*)|/dp at the step t* and coordinate i of the maximum (a subgradient)"),
    "control_cost": ("Delta E = sum_i int |u_i| dt (Eq. (58)), summed over the coordinates",
                     "the derivative of the quadrature (kinks where some u_i crosses 0)"),
    "max_abs_control": ("max_t ||u(t)||_inf = max_i max_t |u_i(t)| over the solver steps",
                        "d|u_i(t*)|/dp at the step and coordinate of the maximum (a subgradient)"),
    "max_uncertainty_inf_norm": ("max_t ||delta qdd(t)||_inf (Eq. (20)); the paper assumes it < Gamma (Eq. (21))",
                                 "d|delta qdd_i(t*)|/dp at the step and coordinate of the maximum"),
}

def check_metric(name: str) -> str:
    """``name`` if it is a worst-case metric, else a :class:`ConfigError` naming the allowed ones."""
    if name not in WORST_CASE_METRICS:
        raise ConfigError(f"--metric: unknown metric {name!r}; choose one of: {', '.join(WORST_CASE_METRICS)}")
    return name


def metric_value(metrics, name: str):
    """The scalar J of (batched) :class:`~smcjax.closedloop.metrics.Metrics` (see :data:`WORST_CASE_METRICS`)."""
    if name == "max_abs_error":
        return jnp.max(metrics.max_abs_error, axis=-1)
    if name == "control_cost":
        return jnp.sum(metrics.control_cost, axis=-1)
    if name == "max_abs_control":
        return jnp.max(metrics.max_abs_control, axis=-1)
    if name == "max_uncertainty_inf_norm":
        return metrics.max_uncertainty_inf_norm
    raise ConfigError(f"--metric: unknown metric {name!r}; choose one of: {', '.join(WORST_CASE_METRICS)}")



def search_engine(settings: SolverSettings, method: str = "auto", checkpoint_every: int | None = None,
                  problem=None, controller=None, implementation=None) -> Engine:
    """The engine of the search's forward runs: :func:`~smcjax.batch.engine.select_engine` for
    ``settings`` and ``method`` (with ``problem``/``controller`` concrete, the adaptive kernel's
    method from the step-stability guard, as ``smcjax sweep``), with ``checkpoint_every`` (the
    fixed-step kernel's steps per gradient checkpoint); ``implementation``: a digital implementation
    (the sampled-data engine)."""
    engine, _ = select_engine(settings, problem, controller, method=method, implementation=implementation)
    if checkpoint_every is not None:
        if not isinstance(engine, FixedStep):
            raise ConfigError(f"checkpoint_every applies to the fixed-step kernel, not the {engine.kind} engine")
        engine = dataclasses.replace(engine, checkpoint_every=int(checkpoint_every))
    return engine


def gradient_plan(engine: Engine, inputs: int | None = None) -> GradientPlan:
    """How the search differentiates runs of ``engine`` (:func:`search_engine`) in ``inputs``
    scalars per point: :func:`~smcjax.batch.engine.differentiated` (on the fixed-step kernel its
    vmapped loop, ``lower_linalg=False``; on the adaptive kernel forward mode for few inputs, else
    its checkpointed reverse mode)."""
    grad, why = differentiated(engine, inputs=inputs, fixed_nominal=True)  # actual parameters only
    return GradientPlan(engine, grad, why)


def _strongly_typed(controller):
    """The controller with every float array leaf at the default float dtype, not weakly typed
    (``jnp.asarray(4.0)`` is weak: it would make a new signature and recompile)."""
    dtype = jnp.result_type(float)
    return jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype) if eqx.is_inexact_array(x) else x, controller)


class WorstCaseObjective:
    """J(z_k) of K points z (K, d) of a :class:`ParameterBox` for one controller, and its gradient.

    ``values(z, controller)`` is the traced per-point metric (for use inside another ``jax.grad``,
    e.g. over the gains); :meth:`forward` and :meth:`value_and_grad` are compiled once per batch
    size K and take the controller as an argument (its gains are traced: new gains do not recompile).
    ``engine``: :func:`search_engine`.  On the fixed-step kernel the forward runs use its
    scalarised loop (the sweep's) and the gradients its vmapped loop (``lower_linalg=False``: the
    same numbers to round-off; measured as fast in reverse mode, 1.03 vs 1.09 s for 8 lanes x 5,000
    steps, and quicker to compile, 23 vs 31-35 s, on the shared 2-core machine).  ``plan``
    (:func:`gradient_plan` for d inputs) says how ∂J/∂z is taken; in forward mode it is d
    Jacobian-vector products, the j-th moving coordinate j of *every* point at once (the points
    are independent lanes, so J_k depends on z_k only), whatever K.
    """

    def __init__(self, example: PaperExample, box: ParameterBox, metric: str, engine: Engine):
        self.example, self.box, self.metric = example, box, check_metric(metric)
        self.engine = engine
        self.plan = gradient_plan(engine, box.d)
        self.build = example_builder(example)
        self._forward = eqx.filter_jit(functools.partial(self._values, engine=engine))
        self._vg = eqx.filter_jit(self._lanewise_forward if self.plan.gradients == "forward"
                                  else jax.value_and_grad(self._scaled_total, has_aux=True))
        self.forward_s: list[float] = []
        self.gradient_s: list[float] = []
        self._compiled: set[tuple[str, int]] = set()  # (program, points) already compiled

    def _values(self, z, controller, engine):
        # a digital implementation's measurement noise: every point sees the noise stream of draw 0
        # (the reference re-simulation's), so J is a function of the point, not of its lane
        draws = jnp.zeros(z.shape[:1], jnp.int32) if isinstance(engine, Sampled) else None
        res = simulate_batch(self.build, self.box.params(z), controller, engine, draw_index=draws)
        return metric_value(res.metrics, self.metric), res.diverged

    def values(self, z, controller):
        """(J (K,), diverged (K,)) of the points z — traced; differentiable in z and the gains."""
        return self._values(z, controller, self.plan.gradient)

    def _scaled_total(self, z, controller, scale):
        v, diverged = self.values(z, controller)
        return jnp.sum(v) / scale, (v, diverged)

    def _lanewise_forward(self, z, controller, scale):
        """``value_and_grad(_scaled_total)`` in forward mode: d tangents, column j of every point."""
        def total(zz):
            v, diverged = self.values(zz, controller)
            return v, (v, diverged)

        tangents = jnp.broadcast_to(jnp.eye(z.shape[1], dtype=z.dtype)[:, None, :], (z.shape[1], *z.shape))
        dv, (v, diverged) = jax.vmap(lambda t: jax.jvp(total, (z,), (t,), has_aux=True)[1:],
                                     out_axes=(0, None))(tangents)
        return (jnp.sum(v) / scale, (v, diverged)), dv.T / scale

    def _announced(self, program: str, k: int, log):
        """:func:`~smcjax.studies.cache.announced_compile` around the first call of ``program`` for k points
        (its compile, and that call's run), nothing after it."""
        key = (program, k)
        if key in self._compiled:
            return contextlib.nullcontext()
        self._compiled.add(key)
        if log is None:
            return contextlib.nullcontext()
        what = (f"the search's {program} program ({k} points, {self.plan.engine} {self.plan.method}"
                + (f", {self.plan.gradients} mode" if program == "gradient" else "") + "; with its first run)")
        return announced_compile(log, what)

    def forward(self, z, controller, log=None, program: str = "forward") -> tuple[np.ndarray, np.ndarray]:
        """(J, diverged) of a batch z (K, d), as NumPy; records the wall time.  ``log``: compile lines.
        ``program="gradient"``: J from the compiled gradient program (its derivative discarded), so a
        search with few forward batches compiles one program, not two (:func:`forward_program`)."""
        t = time.perf_counter()
        with self._announced(program, len(z), log):
            if program == "gradient":
                (_, (v, div)), _ = self._gradient_batch(z, controller, 1.0)
            else:
                v, div = jax.block_until_ready(self._forward(jnp.asarray(z), _strongly_typed(controller)))
        self.forward_s.append(time.perf_counter() - t)
        return np.asarray(v, dtype=float), np.asarray(div, dtype=bool)

    def _gradient_batch(self, z, controller, scale: float):
        """The compiled gradient program on a batch: ``((J_total, (J, diverged)), ∂J_total/∂z)``."""
        return jax.block_until_ready(
            self._vg(jnp.asarray(z), _strongly_typed(controller), jnp.asarray(scale, jnp.result_type(float))))

    def value_and_grad(self, z, controller, scale: float, log=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(J (K,), ∂J/∂z (K, d), diverged (K,)): one compiled forward + reverse sweep of the batch."""
        t = time.perf_counter()
        with self._announced("gradient", len(z), log):
            (_, (v, div)), g = self._gradient_batch(z, controller, scale)
        self.gradient_s.append(time.perf_counter() - t)
        return np.asarray(v, dtype=float), np.asarray(g, dtype=float) * scale, np.asarray(div, dtype=bool)

    def evaluate(self, z, controller, lanes: int, log=None,
                 program: str = "forward") -> tuple[np.ndarray, np.ndarray, int]:
        """(J, diverged, lanes computed) of any number of points, ``lanes`` at a time (last batch padded)."""
        z = np.asarray(z, dtype=float)
        m = z.shape[0]
        n_batches = math.ceil(m / lanes)
        zp = np.concatenate([z, np.repeat(z[-1:], n_batches * lanes - m, axis=0)])
        parts = [self.forward(zp[i * lanes:(i + 1) * lanes], controller, log, program) for i in range(n_batches)]
        v = np.concatenate([p[0] for p in parts])[:m]
        div = np.concatenate([p[1] for p in parts])[:m]
        return v, div, n_batches * lanes


_OBJECTIVES = ProgramCache()


def objective_for(example: PaperExample, box: ParameterBox, metric: str, engine: Engine) -> WorstCaseObjective:
    """A :class:`WorstCaseObjective`, reused (with its compiled programs) while the set-up is unchanged:
    keyed by the system's content (:func:`~smcjax.systems.system_key`), not its name.  ``engine``: an
    :class:`~smcjax.batch.engine.Engine` (or ``simulate_batch`` keywords, given to ``select_engine``)."""
    engine = as_engine(engine)
    key = repr((system_key(example), box, metric, engine_key(engine), str(jnp.zeros(()).astype(float).dtype)))
    return _OBJECTIVES.get(key, lambda: WorstCaseObjective(example, box, metric, engine))


__all__ = ["WORST_CASE_METRICS", "WorstCaseObjective", "check_metric", "gradient_plan", "metric_value",
           "objective_for", "search_engine"]
