"""Gradient-based tuning of the sliding-mode gains over a batch of uncertain draws (optax).

The paper picks B = diag(b), K = diag(k) (Eq. (23)), η (Eq. (37)) and the boundary ε (Eq. (32))
by hand.  Here they are tuned by ``jax.grad`` through the closed-loop simulation of Eqs. (13),
(16) for a *batch* of actual systems drawn around the nominal one (like the paper's single actual
draw, Sects. 4.1/4.2), with a loss that combines

* tracking error: ISE Σ_i ∫ e_i² dt (smooth) and/or max_t |e_i| (a max: piecewise smooth),
* control effort ΔE = Σ_i ∫|u_i| dt (Eq. (58)), as a weight and/or as a constraint
  ``ΔE ≤ effort_limit · ΔE(paper gains)`` enforced by a quadratic penalty,
* chattering: the total variation Σ_k |u(t_{k+1}) − u(t_k)|,

each normalised by its value for the initial (paper) gains on the training draws, weighted, and
reduced over draws by the mean or by CVaR_α (the mean of the worst (1 − α) fraction).

**Valid gains by construction.**  The optimiser moves unconstrained parameters θ and the gains are
``b = exp θ_b``, ``k = exp θ_k`` (B > 0, K ≥ 0, Eq. (23)), ``Γ = exp θ_Γ`` (Eq. (21)),
``μ_m = exp θ_m``, ``μ_M = μ_m (1 + 10⁻⁹ + exp θ_M)`` (0 < μ_m < μ_M, Eq. (28)), ``λ_M = exp θ_λ``
(Eq. (41)), PID gains ``= −exp θ`` (≤ 0, Eq. (57)), ``η = softplus θ_η`` (η ≥ 0, Eq. (37)) and
``ε = ε_floor + exp θ_ε`` (ε > 0).  Every θ is a valid controller (θ is clipped to
[−300, 300] so that exp neither overflows nor underflows; the gradient is zero beyond).

**Fast-rate cap.**  With u_i = −(1/m_i)[Γ/(ε μ_m) s_i + …] (Eq. (34)) the surface s relaxes at
about c/m_a with c = Γ/(ε μ_m) + η (the coefficient of s in Eq. (38); λ_M Γ/ε + η in Eq. (47)).
Lowering ε always shrinks the error bound (Eq. (32)) at almost no extra effort (the paper's
Table 1), so an unconstrained optimiser drives c up until the explicit integrator goes unstable
(Dormand–Prince 5 needs h·c/m_a ≲ 3.3).  ``max_s_gain`` = c_max keeps c ≤ c_max by construction:
η = (c_max/2)·sigmoid θ_η and ε_floor = Γ/(μ_m (c_max − η)) (resp. λ_M Γ/(c_max − η)), so
Γ/(ε μ_m) + η ≤ c_max for every θ.  Read c_max as the bandwidth the actuator/integrator allows.

**What the gradient means at the discontinuities.**  The controllers contain ``jnp.where``
switches (D_i of Eq. (35)), ``sign`` (Eqs. (30), super-twisting), ``clip`` (boundary layer),
``‖·‖∞`` (Eq. (42)) and the loss may contain ``max_t``.  The simulation is a fixed-step (or
adaptive) map θ ↦ trajectory that is *piecewise smooth*: inside a region of θ where every
switch evaluated by the solver keeps its branch (and the same step attains each max), the map is
smooth and reverse-mode AD returns its exact derivative (the derivative of the active branch).
The switching times themselves move with θ, and that motion is *not* seen by AD (the derivative
of a branch selection is 0 a.e.).  For the continuous controllers (diag-smc, matrix-smc,
boundary-layer) u is continuous across most switches — D_i switches where w = B ė + K e changes
sign, where w/D is continuous — except where s_i = 0 with w_i ≠ 0; the jump of w/D there is
O(|w|), and the crossings are transversal, so the loss is continuous with a.e. gradient equal to
AD's, and ISE (an integral of a smooth function of the state) is the smooth objective to tune.
max|e| has kinks where the argmax jumps (a.e. gradient = that of the current maximiser).  For
sign-smc the pathwise AD gradient ignores the change of the switching pattern, which is where
almost all of the sensitivity lives; do not tune sign-smc by gradients (tests show the mismatch).

**Engine.**  The training runs on the batch engine that :func:`training_plan` picks through
:func:`smcjax.batch.dispatch.plan_gradients` (the one place shared with the worst-case search): a
fixed step → the fixed-step kernel, reverse mode through its vmapped loop (same discrete scheme as
``jax.vmap(simulate)``: same gradient to round-off, tested); tolerances → the per-draw adaptive
kernel with the method of the step-stability guard (Rodas5P for the stiff triple pendulum) and
forward mode (``jax.jacfwd``) when at most :data:`~smcjax.batch.dispatch.FORWARD_MODE_MAX_INPUTS`
scalars are tuned, else its checkpointed reverse mode; ``method="diffrax"`` keeps the old path
(``RecursiveCheckpointAdjoint(checkpoints)``).  The choice and its reason are recorded
(``TuningResult.settings["engine"]``, ``tuning.json``).  With adaptive steps the step sizes carry
no derivative (as in diffrax): the gradient is that of the discrete solution along the steps
taken, checked against finite differences (tests/test_tune.py).  Use a short horizon and a step
(or tolerances) where the gains stay stable.

**Robust tuning** (``robust="worst-case"``): min over θ of the loss on the N training draws plus
K adversarial points z_k of the box P of the draws' spread (:class:`WorstCaseAdversary`).  Each
outer step first runs ``inner_steps`` steps of the projected multi-start ascent
:func:`smcjax.studies.worst_case_search.ascend` of J(z) = max_t ‖e(t)‖∞ for the current gains
(warm-started at the previous step's points; the first K training draws at step 0), keeps each
start's best finite iterate, then takes one optimiser step on the loss of the N + K draws (one
compiled program: the batch size never changes).  By Danskin's theorem ∂/∂θ max_z J(z, θ) is
∂J/∂θ at the maximiser, which the gradient at the found points approximates.  The loss of a step
is measured against that step's adversary (losses of different steps are not comparable), so the
*last* accepted θ is returned, not the lowest loss; the inner search is approximate (a few ascent
steps), hence the fresh worst-case check of :func:`smcjax.studies.tune.evaluation.tune_and_evaluate`.
The scales (and the effort reference ΔE_ref of ``effort_limit``) stay those of the *training draws*;
adversarial points usually need more effort (e.g. the heaviest m), so with ``effort_limit=1`` the
penalty can dominate and the optimiser lowers the gains: give a larger limit or ``None``.
"""

from __future__ import annotations

import dataclasses
import math
import resource
import time
from collections.abc import Callable, Mapping, Sequence

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from smcjax.batch import example_builder, simulate_batch
from smcjax.batch.dispatch import GRADIENT_ENGINES, GradientPlan, plan_gradients
from smcjax.batch.engine import Engine, Sampled, select_engine
from smcjax.closedloop.settings import SolverSettings
from smcjax.control.controllers import Controller, controller_gain_keys, make_controller
from smcjax.errors import ConfigError
from smcjax.studies.cache import timed_compile
from smcjax.studies.uncertainty import (
    DEFAULT_SPREADS,
    ParameterBox,
    UncertaintySet,
    check_seed,
    check_spread,
    default_spread,
    uses_corners,
)
from smcjax.studies.worst_case_search.ascent import ascend
from smcjax.studies.worst_case_search.objective import objective_for
from smcjax.systems import PAPER_EXAMPLES, PaperExample, resolve_system, system_record
from smcjax.systems.actuator_limits import implementation_for

#: Gains tuned by default for each controller (the issue's B, K, η, ε).
DEFAULT_TUNED: dict[str, tuple[str, ...]] = {
    "diag-smc": ("b", "k", "eps", "eta"),
    "matrix-smc": ("b", "k", "eps", "eta"),
    "boundary-layer-smc": ("b", "k", "eps"),
    "sign-smc": ("b", "k", "gamma"),
    "super-twisting": ("b", "k", "gamma"),
    "pid": ("kp", "ki", "kd"),
    "adaptive-diag-smc": ("b", "k", "eps", "adapt_rate"),
    "adaptive-matrix-smc": ("b", "k", "eps", "adapt_rate"),
}

#: Relative half-widths of the uniform draws around the nominal parameters: the project's
#: uncertainty sets (:data:`smcjax.studies.uncertainty.DEFAULT_SPREADS`, shared with ``smcjax sweep``):
#: spherical m ±20 %, g ±10 %, C_D ±25 % (a box containing the paper's actual draw m_a = 6,
#: g_a = 9.81, C_D,a = 0.47, Sect. 4.1); triple ±10 % masses, ±5 % g (Sect. 4.2).
DRAW_SPREAD = DEFAULT_SPREADS

#: Loss terms (the ``--loss`` keys) -> how they are read off the batched metrics (summed over i).
LOSS_TERMS: dict[str, str] = {
    "ise": "integral_squared_error",
    "max_error": "max_abs_error",
    "effort": "control_cost",
    "chattering": "total_variation",
}

#: ``tune(robust=...)`` modes: plain tuning on the draws, or min–max against worst-case points.
ROBUST_MODES = (None, "worst-case")
#: the inner search's metric (max_t ||e(t)||_inf) and Adam learning rate in z units
ROBUST_METRIC = "max_abs_error"
ROBUST_INNER_LR = 0.3

_THETA_BOUND = 300.0  # |θ| is clipped here so that exp(θ) neither overflows nor underflows
_MU_GAP = 1e-9  # μ_M ≥ μ_m (1 + 1e-9) so that μ_m < μ_M survives rounding
_POSITIVE = ("b", "k", "gamma", "mu_min", "lambda_max", "c1", "c2", "adapt_rate", "gamma_max", "band", "leak")
_NONPOSITIVE = ("kp", "ki", "kd")


def _simulate_draws(build, params, controller, **simulate_kwargs):
    """:func:`smcjax.batch.simulate_batch` on the diffrax path (``jax.vmap`` of ``simulate``): the
    held-out evaluation, which saves e(t) at ``save_ts`` (the batch kernels keep no trajectory)."""
    return simulate_batch(build, params, controller, method="diffrax", **simulate_kwargs)


def _engine(sim: Engine | Mapping, which: str, example: PaperExample | None = None,
            controller: Controller | None = None) -> Engine:
    """``sim`` when it is an :class:`~smcjax.batch.engine.Engine`; keywords naming a ``method`` on
    that engine as given; else the :func:`plan_gradients` choice (``which``: ``"forward"`` or
    ``"gradient"``) with ``example``'s nominal problem and ``controller``, so a bare set-up runs on
    the engine ``smcjax tune`` trains on (tolerances on a stiff loop: Rodas5P, not the explicit pair)."""
    if isinstance(sim, Engine):
        return sim
    if "method" in sim:
        return select_engine(sim)[0]
    adaptive = sim.get("rtol") is not None and sim.get("atol") is not None  # choose_method needs the loop
    problem = example.problem() if adaptive and example is not None and controller is not None else None
    plan = plan_gradients(sim, problem, controller, fixed_nominal=True)  # tuning and its adversary
    return plan.forward if which == "forward" else plan.gradient


def _given_controller(example: PaperExample, param: GainParametrisation) -> Controller | None:
    """The controller of ``param`` at the example's gains (its stiffness picks a bare set-up's engine);
    ``None`` when the example does not give every gain of it."""
    try:
        return make_controller(param.controller_name, {**example.gains.get(param.controller_name, {}),
                                                       **param.fixed})
    except ConfigError:
        return None


def _example(system: str | PaperExample) -> PaperExample:
    """``system`` itself, or the example its ``SYSTEM`` string names (:func:`~smcjax.systems.resolve_system`)."""
    return resolve_system(system) if isinstance(system, str) else system


def sample_draws(system: str | PaperExample, n: int, seed: int, spread: Mapping[str, float] | None = None,
                 nominal: Mapping[str, float] | None = None) -> dict[str, jax.Array]:
    """``n`` actual-parameter draws p_j = c_j (1 + f_j ξ_j), ξ_j ~ U(−1, 1), c = nominal.

    The same draws as ``smcjax sweep SYSTEM --draws n --seed seed`` (uniform, default spreads):
    :class:`smcjax.studies.uncertainty.UncertaintySet` draw i depends on (seed, i, j) only.
    """
    ex = _example(system)
    if n < 1:
        raise ConfigError(f"sample_draws: n (the number of draws) must be >= 1, got {n}")
    uset = UncertaintySet(
        names=ex.actual_keys,
        center=dict(ex.nominal_params if nominal is None else nominal),
        spread=dict(default_spread(ex) if spread is None else spread),
        dist="uniform",
    )
    draws = uset.sample(check_seed(seed), np.arange(n))
    return {k: jnp.asarray(v, dtype=jnp.result_type(float)) for k, v in draws.items()}


def _softplus_inv(y):
    y = np.asarray(y, dtype=float)
    return y + np.log(-np.expm1(-y))


def _logit(p):
    p = np.asarray(p, dtype=float)
    return np.log(p) - np.log1p(-p)


class GainParametrisation(eqx.Module):
    """Unconstrained θ (a dict of arrays) <-> valid gains of one controller (see module docstring).

    ``fixed`` are the gains kept at their given values; ``tuned`` are optimised; ``max_s_gain``
    (c_max) caps the coefficient of s (diag-smc: Γ/(ε μ_m) + η, Eq. (38); matrix-smc:
    λ_M Γ/ε + η, Eq. (47)) when ε is tuned; ``None`` = no cap.
    """

    controller_name: str = eqx.field(static=True)
    tuned: tuple[str, ...] = eqx.field(static=True)
    fixed: dict = eqx.field(static=True)
    max_s_gain: float | None = eqx.field(static=True, default=None)

    def __check_init__(self):
        allowed = controller_gain_keys(self.controller_name)
        bad = [g for g in self.tuned if g not in allowed]
        if bad:
            raise ConfigError(f"tune: controller {self.controller_name!r} has no gain(s) {bad}; "
                             f"its gains are {list(allowed)}")
        if self.max_s_gain is not None and not self.max_s_gain > 0:
            raise ConfigError(f"tune: max_s_gain must be > 0 (or None), got {self.max_s_gain}")

    @property
    def capped(self) -> bool:
        return (self.max_s_gain is not None and "eps" in self.tuned
                and self.controller_name in ("diag-smc", "matrix-smc"))

    def _s_gain_scale(self, g):
        """The factor a with c = a/ε + η: Γ/μ_m (Eq. (38)) or λ_M Γ (Eq. (47))."""
        if self.controller_name == "diag-smc":
            return g["gamma"] / g["mu_min"]
        return g["lambda_max"] * g["gamma"]

    def gains(self, theta: Mapping[str, jax.Array]) -> dict:
        """θ -> gains (every finite θ gives valid gains)."""
        g = dict(self.fixed)
        theta = {k: jnp.clip(v, -_THETA_BOUND, _THETA_BOUND) for k, v in theta.items()}
        for name in self.tuned:
            th = theta[name]
            if name in _POSITIVE:
                g[name] = jnp.exp(th)
            elif name in _NONPOSITIVE:
                g[name] = -jnp.exp(th)
        if "mu_max" in self.tuned:
            g["mu_max"] = g["mu_min"] * (1.0 + _MU_GAP + jnp.exp(theta["mu_max"]))
        if "eta" in self.tuned:
            if self.capped:
                g["eta"] = 0.5 * self.max_s_gain * jax.nn.sigmoid(theta["eta"])
            else:
                g["eta"] = jax.nn.softplus(theta["eta"])
        if "eps" in self.tuned:
            floor = 0.0
            if self.capped:
                floor = self._s_gain_scale(g) / (self.max_s_gain - g.get("eta", 0.0))
            g["eps"] = floor + jnp.exp(theta["eps"])
        return g

    def theta(self, gains: Mapping[str, float]) -> dict[str, jax.Array]:
        """Inverse map for initialisation; η = 0 is moved to η = 1e-3 (softplus never reaches 0)."""
        g = {**self.fixed, **{k: np.asarray(v, dtype=float) for k, v in gains.items()}}
        th = {}
        for name in self.tuned:
            v = np.asarray(g[name], dtype=float)
            if name in _POSITIVE:
                th[name] = np.log(v)
            elif name in _NONPOSITIVE:
                th[name] = np.log(-v)
            elif name == "mu_max":
                th[name] = np.log(v / np.asarray(g["mu_min"], dtype=float) - 1.0 - _MU_GAP)
            elif name == "eta":
                eta = np.maximum(v, 1e-3)
                g["eta"] = eta
                th[name] = (_logit(eta / (0.5 * self.max_s_gain)) if self.capped
                            else _softplus_inv(eta))
        if "eps" in self.tuned:
            floor = 0.0
            if self.capped:
                c = self._s_gain_scale(g) / g["eps"] + g.get("eta", 0.0)
                if not np.all(c < self.max_s_gain) or not np.all(g.get("eta", 0.0) < 0.5 * self.max_s_gain):
                    raise ConfigError(
                        f"tune: the initial gains have s-gain c = {np.asarray(c).tolist()} (and "
                        f"eta) not below max_s_gain = {self.max_s_gain} (eta < max_s_gain/2); "
                        "raise max_s_gain or start from gains with a larger eps")
                floor = self._s_gain_scale(g) / (self.max_s_gain - g.get("eta", 0.0))
            th["eps"] = np.log(np.asarray(g["eps"], dtype=float) - floor)
        return {k: jnp.asarray(v) for k, v in th.items()}

    def controller(self, theta):
        """The controller for θ (construction checks are skipped for tracers inside jit/grad)."""
        return make_controller(self.controller_name, self.gains(theta))


def s_gain(controller_name: str, gains: Mapping[str, float]) -> float:
    """c = Γ/(ε μ_m) + η (diag-smc, Eq. (38)) or λ_M Γ/ε + η (matrix-smc, Eq. (47)), max over i."""
    g = gains
    if controller_name == "diag-smc":
        c = np.asarray(g["gamma"]) / (np.asarray(g["eps"]) * np.asarray(g["mu_min"]))
    elif controller_name == "matrix-smc":
        c = np.asarray(g["lambda_max"]) * np.asarray(g["gamma"]) / np.asarray(g["eps"])
    else:
        raise ConfigError(f"s_gain: defined for diag-smc and matrix-smc, not {controller_name!r}")
    return float(np.max(c + np.asarray(g.get("eta", 0.0))))


@dataclasses.dataclass(frozen=True)
class LossSpec:
    """Weights of the per-draw loss terms (keys of :data:`LOSS_TERMS`) and the reduction over draws.

    Each term is Σ_i metric_i for a draw divided by the batch mean of the same term for the
    reference (initial) gains.  ``effort_limit`` (ratio to the reference's reduced ΔE) adds
    ``effort_penalty · max(0, ΔE/ΔE_ref − effort_limit)²``; ``None`` disables it.
    ``reduce``: ``"mean"`` or ``"cvar"`` (mean of the ⌈(1 − α) N⌉ largest per-draw losses).
    """

    weights: Mapping[str, float] = dataclasses.field(default_factory=lambda: {"ise": 1.0})
    reduce: str = "mean"
    alpha: float = 0.75
    effort_limit: float | None = 1.0
    effort_penalty: float = 1000.0

    def __post_init__(self):
        bad = sorted(set(self.weights) - set(LOSS_TERMS))
        if bad:
            raise ConfigError(f"loss: unknown term(s) {bad}; choose from {list(LOSS_TERMS)}")
        if not self.weights or any(not (w >= 0 and math.isfinite(w)) for w in self.weights.values()):
            raise ConfigError(f"loss: weights must be finite and >= 0 (at least one), got {dict(self.weights)}")
        if self.reduce not in ("mean", "cvar"):
            raise ConfigError(f"loss: reduce must be 'mean' or 'cvar', got {self.reduce!r}")
        if not 0 <= self.alpha < 1:
            raise ConfigError(f"loss: CVaR alpha must be in [0, 1), got {self.alpha}")
        if self.effort_limit is not None and not self.effort_limit > 0:
            raise ConfigError(f"loss: effort_limit must be > 0 or None, got {self.effort_limit}")


def per_draw_terms(metrics) -> dict[str, jax.Array]:
    """Σ_i of each loss term per draw, from batched :class:`~smcjax.closedloop.metrics.Metrics`."""
    return {name: jnp.sum(getattr(metrics, field), axis=-1) for name, field in LOSS_TERMS.items()}


def reduce_draws(x: jax.Array, reduce: str, alpha: float) -> jax.Array:
    """Mean over draws, or CVaR_α: the mean of the ⌈(1 − α) N⌉ largest values (a.e. differentiable)."""
    if reduce == "mean":
        return jnp.mean(x)
    n = x.shape[0]
    k = max(1, int(math.ceil((1.0 - alpha) * n)))
    return jnp.mean(jnp.sort(x)[n - k:])


def combine_loss(terms: Mapping[str, jax.Array], scales: Mapping[str, float], spec: LossSpec):
    """The scalar loss and its parts from per-draw terms and the reference scales."""
    per_draw = sum(w * terms[k] / scales[k] for k, w in spec.weights.items() if w != 0)
    loss = reduce_draws(per_draw, spec.reduce, spec.alpha)
    effort = reduce_draws(terms["effort"] / scales["effort"], spec.reduce, spec.alpha)
    penalty = jnp.zeros(())
    if spec.effort_limit is not None:
        penalty = spec.effort_penalty * jnp.maximum(effort - spec.effort_limit, 0.0) ** 2
    return loss + penalty, {"objective": loss, "effort_ratio": effort, "penalty": penalty}


@dataclasses.dataclass
class TuningResult:
    """What :func:`tune` returns (all plain Python / NumPy)."""
    controller: str
    tuned: tuple[str, ...]
    initial_gains: dict
    gains: dict  # best gains seen (lowest training loss)
    history: list  # per step: loss, objective, effort_ratio, penalty, gains, accepted
    scales: dict
    seconds_per_step: float
    compile_seconds: float
    peak_rss_mb: float
    xla_temp_mb: float | None
    settings: dict
    robust: dict | None = None  # robust="worst-case": the box and each outer step's adversarial points


def _to_py(x):
    a = np.asarray(x, dtype=float)
    return float(a) if a.ndim == 0 else a.tolist()


def _optimizer(name: str, lr: float):
    if not lr > 0:
        raise ConfigError(f"tune: lr must be > 0, got {lr}")
    table = {"adam": optax.adam, "sgd": optax.sgd, "adamw": optax.adamw, "rmsprop": optax.rmsprop}
    if name not in table:
        raise ConfigError(f"tune: unknown optimizer {name!r}; choose one of {list(table)}")
    return table[name](lr)


def make_batch_loss(system: str | PaperExample, param: GainParametrisation, spec: LossSpec, scales, *,
                    sim_kwargs: Mapping | None = None):
    """``loss(θ, draws) -> (scalar, aux)``: simulate the batch (Eqs. (13), (16)) and combine terms.

    ``sim_kwargs``: ``simulate_batch`` keywords; without a ``method`` the engine of
    :func:`~smcjax.batch.dispatch.plan_gradients` (the fixed-step kernel in reverse mode for a
    fixed step; for tolerances the adaptive kernel with the method that
    :func:`~smcjax.batch.adaptive.choose_method` picks for the system at its given gains, as
    :func:`tune`).  Not jitted; wrap with ``jax.jit(jax.value_and_grad(loss, has_aux=True))``
    (or the plan's :meth:`~smcjax.batch.dispatch.GradientPlan.value_and_grad` for forward mode).
    """
    scaled = _scaled_batch_loss(system, param, spec, sim_kwargs=sim_kwargs)
    return lambda theta, draws: scaled(theta, draws, scales)


def _scaled_batch_loss(system, param: GainParametrisation, spec: LossSpec, *, sim_kwargs: Mapping | None = None):
    """``loss(θ, draws, scales)``: :func:`make_batch_loss` with the reference scales an argument, so one
    compiled step serves the first evaluation (unit scales: the raw terms that become the scales) and training."""
    ex = _example(system)
    build = example_builder(ex)
    engine = _engine(sim_kwargs or {}, "gradient", ex, _given_controller(ex, param))

    def loss(theta, draws, scales):
        res = simulate_batch(build, draws, param.controller(theta), engine)
        terms = per_draw_terms(res.metrics)
        value, aux = combine_loss(terms, scales, spec)
        aux = {**aux, "terms": terms, "diverged": res.diverged}
        return value, aux

    return loss


def reference_scales(system: str | PaperExample, controller_name: str, gains, draws, sim_kwargs) -> dict:
    """Batch means of the loss terms for ``gains`` (the normalisation; also 'before' numbers);
    ``sim_kwargs`` as :func:`make_batch_loss` (forward keywords)."""
    ex, controller = _example(system), make_controller(controller_name, gains)
    engine = _engine(sim_kwargs, "forward", ex, controller)
    res = simulate_batch(example_builder(ex), draws, controller, engine)
    return _scales_of(per_draw_terms(res.metrics), res.diverged, engine)


def _scales_of(terms: Mapping, diverged, engine: Engine) -> dict:
    """The reference scales (batch means of the terms) of a run at the initial gains; a
    :class:`ConfigError` when some draw of it diverged."""
    if bool(jnp.any(diverged)):
        if isinstance(engine, Sampled):
            ts = engine.implementation.sample_period
            raise ConfigError(f"tune: the initial gains diverge on some training draws at the sample period "
                              f"{ts:g} s; start from gains that work at that rate (e.g. a wider boundary layer, "
                              "--gain eps=...) or check the rate limit with 'smcjax sample-rate'")
        raise ConfigError("tune: the initial gains diverge on some training draws; "
                         "choose a smaller dt or other initial gains")
    return {k: float(jnp.mean(v)) for k, v in terms.items()}


def training_plan(example, controller, *, t1: float, dt: float | None = None, rtol: float | None = None,
                  atol: float | None = None, solver=None, method: str = "auto", gradients: str = "auto",
                  checkpoints: int | None = None, inputs: int | None = None,
                  implementation=None) -> tuple[SolverSettings, GradientPlan]:
    """The validated training set-up and how it is simulated and differentiated.

    ``dt`` alone: a fixed step; ``rtol`` and ``atol``: adaptive steps (``dt`` the first step).
    ``solver``: ``None`` (Dormand–Prince 5), a name of :data:`smcjax.closedloop.settings.SOLVERS`
    or an instance of one of those diffrax solvers.  The engine (``method``: ``"auto"``, a
    ``simulate_batch`` method or an adaptive-kernel method name; ``"diffrax"`` is the escape
    hatch) and the AD mode come from :func:`~smcjax.batch.dispatch.plan_gradients` with the
    nominal problem and the initial ``controller`` (``inputs``: the number of tuned scalars).
    """
    setup = SolverSettings(t1=t1, dt=dt, rtol=rtol, atol=atol, solver="dopri5" if solver is None else solver)
    kw = setup.simulate_kwargs()
    if solver is not None and not isinstance(solver, str):
        kw["solver"] = solver
    plan = plan_gradients(kw, example.problem(), controller, engine=method, inputs=inputs,
                          gradients=gradients, checkpoints=checkpoints, implementation=implementation,
                          fixed_nominal=True)  # the gains do not enter the nominal system, Eq. (13)
    return setup, plan


def _moved_gains(given: Mapping, start: Mapping, tuned: Sequence[str]) -> dict[str, tuple[float, float]]:
    """The tuned scalar gains whose start differs from the given value beyond rounding: name -> (given, start)."""
    out = {}
    for k in tuned:
        a, b = np.asarray(given[k], dtype=float), np.asarray(start[k], dtype=float)
        if a.shape == () and b.shape == () and not np.isclose(a, b, rtol=1e-9, atol=0.0):
            out[k] = (float(a), float(b))
    return out


def _initial_theta(param: GainParametrisation, init: Mapping, per_coordinate: Sequence[str],
                   n: int) -> dict[str, jax.Array]:
    """θ of the initial gains; the ``per_coordinate`` gains (b, k) broadcast to n entries (Eq. (23))."""
    theta = param.theta({k: init[k] for k in param.tuned})
    for k in per_coordinate:
        if k not in ("b", "k") or k not in param.tuned:
            raise ConfigError(f"tune: per_coordinate gains must be tuned 'b'/'k', got {k!r}")
        theta[k] = jnp.broadcast_to(theta[k], (n,))
    return theta


def _compile(loss_fn, theta, draws, plan: GradientPlan, log=None, *, scales):
    """``jax.jit`` of the plan's ``value_and_grad(loss)`` w.r.t. θ (reverse or forward mode) compiled ahead
    of time, ``loss_fn(θ, draws, scales)``: (compiled, seconds, XLA temp MB)."""
    vg = jax.jit(plan.value_and_grad(loss_fn, has_aux=True))
    compiled, compile_s = timed_compile(vg, theta, draws, scales, log=log,
                                        what=f"the training step ({plan.engine} {plan.method}, {plan.gradients} mode)")
    try:
        xla_temp_mb = compiled.memory_analysis().temp_size_in_bytes / 2**20
    except Exception:  # noqa: BLE001 - not every backend reports it
        xla_temp_mb = None
    return compiled, compile_s, xla_temp_mb


def _step_record(step, value, aux, grad, gains, tuned, finite) -> dict:
    return {"step": step, "loss": float(value), "objective": float(aux["objective"]),
            "effort_ratio": float(aux["effort_ratio"]), "penalty": float(aux["penalty"]),
            "diverged_draws": int(jnp.sum(aux["diverged"])), "accepted": finite,
            "gains": {k: _to_py(v) for k, v in gains.items() if k in tuned},
            "grad": {k: _to_py(v) for k, v in grad.items()}}


def _optimise(compiled, theta, draws, opt, steps: int, param: GainParametrisation, callback,
              adversary=None):
    """``steps`` optimiser updates of θ: (history, best θ, seconds per evaluation).

    A step whose loss or gradient is not finite is rejected: θ goes back to the best point and
    the learning rate is halved.  ``adversary(θ) -> (extra draws, record)`` (robust tuning) is
    called before each evaluation; the loss is then taken on ``draws`` + the extra draws, and the
    returned θ is the last accepted one (losses against different adversaries are not comparable).
    """
    state = opt.init(theta)
    history, best, best_loss, step_times = [], theta, math.inf, []
    scale_lr = 1.0
    for step in range(steps + 1):
        batch, adv_rec = draws, None
        if adversary is not None:
            extra, adv_rec = adversary(theta)
            batch = {k: jnp.concatenate([draws[k], extra[k]]) for k in draws}
        t0 = time.perf_counter()
        (value, aux), grad = jax.block_until_ready(compiled(theta, batch))
        step_times.append(time.perf_counter() - t0)
        finite = bool(jnp.isfinite(value)) and all(
            bool(jnp.all(jnp.isfinite(g))) for g in jax.tree_util.tree_leaves(grad))
        rec = _step_record(step, value, aux, grad, param.gains(theta), param.tuned, finite)
        if adv_rec is not None:
            rec["adversary"] = adv_rec
        history.append(rec)
        if callback is not None:
            callback(step, rec)
        # robust: each loss is against that step's adversary (not comparable): keep the last accepted θ
        if finite and (adversary is not None or float(value) < best_loss):
            best_loss, best = float(value), theta
        if step == steps:
            break
        if not finite:  # back off from the last good point with a smaller step
            theta, scale_lr = best, scale_lr * 0.5
            state = opt.init(theta)
            continue
        updates, state = opt.update(grad, state, theta)
        theta = optax.apply_updates(theta, jax.tree_util.tree_map(lambda u: scale_lr * u, updates))
    return history, best, step_times


def _check_robust(robust, inner_steps, inner_starts) -> None:
    if robust not in ROBUST_MODES:
        raise ConfigError(f"tune: robust must be None or 'worst-case', got {robust!r}")
    for option, v in (("inner_steps", inner_steps), ("inner_starts", inner_starts)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 1:
            raise ConfigError(f"tune: {option} must be an integer >= 1, got {v!r}")


def draw_box(ex, spread: Mapping[str, float] | None = None) -> ParameterBox:
    """The box of the training draws: ``spread`` (default: the system's own,
    :func:`~smcjax.studies.uncertainty.default_spread`) around the nominal parameters."""
    uset = UncertaintySet(ex.actual_keys, dict(ex.nominal_params), dict(default_spread(ex) if spread is None
                                                                       else spread))
    return ParameterBox.from_uncertainty(uset)


class WorstCaseAdversary:
    """The inner max of robust tuning: K points z ∈ [−1, 1]^d of the draws' box, pushed towards the
    largest max_t ‖e(t)‖∞ for the current gains by projected Adam (:func:`ascend`).

    ``engine``: the training set-up's forward engine (:func:`training_plan`), so the inner search
    sees the same closed loop as the outer loss; its gradients in z take the AD mode
    :func:`~smcjax.batch.engine.differentiated` picks for d inputs.  ``scale``: J_ref of
    :func:`ascend` (Adam is nearly invariant to it).  ``corners``:
    before each inner search, simulate the 2^d corners of the box with the current points (one
    forward pass of 2^d + K lanes, K at a time) and, when the worst corner beats the weakest
    point, restart that point from it (the local ascent alone never leaves the basin of the
    training draws it starts at); ``"auto"``: when 2^d ≤ :data:`MAX_CORNERS` (d ≤ 6).
    Calling it with θ returns (the K points' actual parameters, a record).
    """

    def __init__(self, ex, param: GainParametrisation, engine: Engine, z0, *, steps: int,
                 scale: float, lr: float = ROBUST_INNER_LR, corners="auto", spread=None):
        self.box = draw_box(ex, spread)
        self.objective = objective_for(ex, self.box, ROBUST_METRIC, engine)
        self.param, self.steps, self.scale, self.lr = param, int(steps), float(scale), float(lr)
        self.z = np.clip(np.asarray(z0, dtype=float), -1.0, 1.0)
        if corners not in (True, False, "auto"):
            raise ConfigError(f"tune: inner_corners must be True, False or 'auto', got {corners!r}")
        self.corners = self.box.corners() if uses_corners(corners, self.box.d) else None

    @classmethod
    def warm_started(cls, ex, param, engine, seed: int, starts: int, spread=None, **kwargs) -> WorstCaseAdversary:
        """Start at the first ``starts`` training draws of ``seed`` (draw i depends on (seed, i) only)."""
        z0 = draw_box(ex, spread).z_of({k: np.asarray(v) for k, v in sample_draws(ex, starts, seed, spread).items()})
        return cls(ex, param, engine, z0, spread=spread, **kwargs)

    def params(self) -> dict:
        return self.box.params(jnp.asarray(self.z, jnp.result_type(float)))

    def report(self, history) -> dict:
        """The ``robust`` record of :class:`TuningResult`: set-up, box, each outer step's points."""
        return {"mode": "worst-case", "metric": ROBUST_METRIC, "inner_steps": self.steps,
                "inner_starts": int(self.z.shape[0]), "inner_lr": self.lr, "objective_scale": self.scale,
                "inner_corners": None if self.corners is None else int(self.corners.shape[0]),
                "engine": self.objective.plan.to_dict(),
                "box": self.box.to_dict(), "steps": [{"step": h["step"], **h["adversary"]} for h in history]}

    def _seed_with_corner(self, controller) -> dict | None:
        """Restart the weakest point at the worst corner when that corner is worse (module docstring)."""
        if self.corners is None:
            return None
        k = self.z.shape[0]
        v, div, _ = self.objective.evaluate(np.concatenate([self.corners, self.z]), controller, k)
        v = np.where(np.isfinite(v) & ~div, v, -np.inf)
        corner_v, point_v = v[:-k], v[-k:]
        c, weakest = int(np.argmax(corner_v)), int(np.argmin(point_v))
        rec = {"worst_corner": self.corners[c].tolist(), "worst_corner_value": _finite_or_none(corner_v[c]),
               "replaced_start": None}
        already = np.any(np.all(self.z == self.corners[c], axis=1))
        if np.isfinite(corner_v[c]) and corner_v[c] > point_v[weakest] and not already:
            self.z = self.z.copy()
            self.z[weakest] = self.corners[c]
            rec["replaced_start"] = weakest
        return rec

    def __call__(self, theta):
        controller = self.param.controller(theta)
        seeded = self._seed_with_corner(controller)
        path = ascend(self.objective, controller, self.z, steps=self.steps, lr=self.lr, scale=self.scale)
        v = np.where(np.isfinite(path.values) & ~path.diverged, path.values, -np.inf)
        best = v.max(axis=0)
        found = path.z[v.argmax(axis=0), np.arange(self.z.shape[0])]
        self.z = np.where(np.isfinite(best)[:, None], found, self.z)  # a start with no finite iterate stays
        rec = {"z": self.z.tolist(), "values": [_finite_or_none(x) for x in best],
               "start_values": [_finite_or_none(x) for x in v[0]],
               "gradient_evaluations": path.gradient_evaluations}
        if seeded is not None:
            rec["corner_seed"] = seeded
        return self.params(), rec


def _finite_or_none(x) -> float | None:
    return float(x) if np.isfinite(x) else None


def tune(
    system: str,
    controller_name: str | None = None,
    *,
    draws: int = 8,
    steps: int = 30,
    optimizer: str = "adam",
    lr: float = 0.1,
    loss: LossSpec | None = None,
    seed: int = 0,
    tuned: Sequence[str] | None = None,
    initial_gains: Mapping[str, float] | None = None,
    max_s_gain: float | None | str = "auto",
    t1: float | None = None,
    dt: float | None = None,
    rtol: float | None = None,
    atol: float | None = None,
    spread: Mapping[str, float] | None = None,
    method: str = "auto",
    gradients: str = "auto",
    checkpoints: int | None = None,
    per_coordinate: Sequence[str] = (),
    solver: diffrax.AbstractSolver | str | None = None,
    callback: Callable[[int, dict], None] | None = None,
    robust: str | None = None,
    inner_steps: int = 3,
    inner_starts: int = 4,
    inner_corners="auto",
    log: Callable[[str], None] | None = None,
    implementation=None,
    before_compile: Callable[[dict], None] | None = None,
) -> TuningResult:
    """Tune ``tuned`` gains of ``controller_name`` on ``draws`` draws (seed ``seed``) with optax.

    ``per_coordinate`` (subset of ``("b", "k")``) tunes the diagonals of B, K entry by entry
    (Eq. (23)); otherwise B = b I, K = k I as in the paper.
    Each step is one ``value_and_grad`` of the batch loss through ``simulate_batch`` over the
    horizon ``t1`` — a fixed step ``dt`` (Dormand–Prince 5 by default) or, with ``rtol``/``atol``,
    adaptive steps — on the batch engine of :func:`training_plan` (``method``: ``"auto"``: the
    fixed-step kernel, or the adaptive kernel with the method the step-stability guard picks;
    ``"diffrax"``: ``jax.vmap(simulate)`` with ``RecursiveCheckpointAdjoint``; ``gradients``:
    reverse or forward mode, ``"auto"`` by the number of tuned scalars; ``checkpoints``: stored
    states of reverse mode), then one optimiser update of θ.  The choice and its reason are in
    ``settings["engine"]``.  A step whose loss or gradient is not finite (a draw diverged) is
    rejected and the learning rate halved.  Returns the best gains seen (lowest training loss).
    ``robust="worst-case"``: min–max tuning, ``inner_steps`` ascent steps of ``inner_starts``
    adversarial points per outer step, seeded with the box's worst corner (``inner_corners``;
    module docstring, :class:`WorstCaseAdversary`); the returned gains are then the last accepted step's.
    ``log``: a callable taking one line (the engine and its reason, compile start and end).
    ``implementation``: a digital :class:`~smcjax.closedloop.implementation.Implementation` — train
    through the sampled-data loop (gains that work at that rate, with that noise and force limit).
    ``before_compile(start_gains)``: called once the options are checked, just before the training step
    compiles (:func:`~smcjax.studies.tune.evaluation.tune_and_evaluate` starts its held-out run there).

    Long: the signature alone, one keyword per ``smcjax tune`` option, takes 32 lines.
    """
    ex = _example(system)
    name = controller_name or ex.default_controller
    spec = LossSpec() if loss is None else loss
    setup = training_settings(ex, t1=t1, dt=dt, rtol=rtol, atol=atol, solver=solver)
    implementation = implementation_for(ex, implementation)  # + the model's actuator limits
    if isinstance(max_s_gain, str):
        if max_s_gain != "auto":
            raise ConfigError(f"tune: max_s_gain must be a number, None (no cap) or 'auto', got {max_s_gain!r}")
        max_s_gain = training_defaults(ex, name).get("max_s_gain")
    spread = None if spread is None else check_spread(ex, spread)
    tuned = tuple(DEFAULT_TUNED.get(name, ()) if tuned is None else tuned)
    if not tuned:
        raise ConfigError(f"tune: nothing to tune for controller {name!r}")
    if steps < 0:
        raise ConfigError(f"tune: steps must be >= 0, got {steps}")
    _check_robust(robust, inner_steps, inner_starts)
    opt = _optimizer(optimizer, lr)
    init = {**ex.gains.get(name, {}), **dict(initial_gains or {})}
    param = GainParametrisation(name, tuned, {k: float(v) for k, v in init.items() if k not in tuned},
                                max_s_gain)
    theta = _initial_theta(param, init, per_coordinate, ex.problem().n)
    setup, plan = training_plan(ex, param.controller(theta), t1=setup.t1, dt=setup.dt, rtol=setup.rtol,
                                atol=setup.atol, solver=solver if solver is not None else setup.solver,
                                method=method, gradients=gradients, checkpoints=checkpoints,
                                inputs=sum(int(np.size(v)) for v in theta.values()), implementation=implementation)
    start_gains = {k: _to_py(v) for k, v in param.gains(theta).items()}
    moved = _moved_gains(init, start_gains, tuned)
    # the start is the given gains exactly (log/exp round trips differ in the last bits), except where moved
    start_gains = {k: (_to_py(init[k]) if k in init and k not in moved and np.shape(init[k]) == np.shape(v) else v)
                   for k, v in start_gains.items()}
    if moved and log is not None:
        log("note: tune starts from " + ", ".join(f"{k} = {new:g} instead of the given {old:g}" for k, (old, new)
                                                 in moved.items())
            + " (eta = softplus(theta) > 0 cannot start at 0); the held-out 'initial' row and steps=0 use "
              "these start gains; give --gain eta=VALUE (> 0) to choose the start, or leave eta out of --tune")
    draw_params = sample_draws(ex, draws, seed, spread)
    adversary = None
    if robust == "worst-case":  # the adversary's scale is needed before the step (with its draws) is compiled
        scales = reference_scales(ex, name, start_gains, draw_params, plan.forward)
        adversary = WorstCaseAdversary.warm_started(ex, param, plan.forward, seed, inner_starts, spread=spread,
                                                    steps=inner_steps, corners=inner_corners,
                                                    scale=scales["max_error"] / ex.problem().n or 1.0)
        batch = {k: jnp.concatenate([draw_params[k], v]) for k, v in adversary.params().items()}
    else:
        scales, batch = None, draw_params
    if log is not None:
        log(f"engine: {plan.reason}")
    # one compiled step, the scales an argument: its first run at unit scales gives the raw terms at the start
    # gains (the scales), so no separate forward program is compiled for them (issue 20: ~17 % of the arm's tune)
    loss_fn = _scaled_batch_loss(ex, param, spec, sim_kwargs=plan.gradient)
    unit = {k: jnp.ones(()) for k in LOSS_TERMS}
    if before_compile is not None:
        before_compile(dict(start_gains))
    step_fn, compile_s, xla_temp_mb = _compile(loss_fn, theta, batch, plan, log, scales=unit)
    if scales is None:
        (_, aux0), _ = step_fn(theta, draw_params, unit)
        scales = _scales_of(aux0["terms"], aux0["diverged"], plan.forward)
    fixed = {k: jnp.asarray(v) for k, v in scales.items()}
    history, best, step_times = _optimise(lambda th, d: step_fn(th, d, fixed), theta, draw_params, opt, steps,
                                          param, callback, adversary)
    return TuningResult(
        controller=name, tuned=tuned, initial_gains=start_gains,
        gains=dict(start_gains) if best is theta else {k: _to_py(v) for k, v in param.gains(best).items()},
        history=history, scales=scales,
        seconds_per_step=float(np.median(step_times[1:] if len(step_times) > 1 else step_times)),
        compile_seconds=compile_s,
        peak_rss_mb=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        xla_temp_mb=xla_temp_mb,
        settings=dict(system=ex.name, system_source=system_record(ex),
                      spread=dict(default_spread(ex) if spread is None else spread), draws=draws, steps=steps,
                      optimizer=optimizer, lr=lr, seed=seed,
                      **_setup_record(setup, plan, method, gradients, checkpoints), max_s_gain=max_s_gain,
                      per_coordinate=list(per_coordinate),
                      given_gains={k: _to_py(v) for k, v in init.items()},
                      moved_initial_gains={k: list(v) for k, v in moved.items()},
                      loss=dataclasses.asdict(spec) | {"weights": dict(spec.weights)},
                      robust=robust, inner_steps=inner_steps, inner_starts=inner_starts,
                      inner_corners=inner_corners),
        robust=None if adversary is None else adversary.report(history),
    )


def _setup_record(setup: SolverSettings, plan: GradientPlan, method, gradients, checkpoints) -> dict:
    """The training set-up's keys of ``TuningResult.settings`` (and ``tuning.json``'s ``training``)."""
    return dict(t1=setup.t1, dt=setup.dt, rtol=setup.rtol, atol=setup.atol, checkpoints=checkpoints,
                solver=setup.solver, method=method, gradients=gradients,
                engine=plan.to_dict())


def evaluate(system: str | PaperExample, controller_name: str, gains: Mapping, draws, *, save_ts=None,
             implementation=None, **sim_kwargs):
    """Forward-only batch simulation for held-out evaluation: (per-draw terms, result).  With a digital
    ``implementation`` the sampled-data engine (no saved trajectory: ``save_ts`` is ignored)."""
    build, controller = example_builder(_example(system)), make_controller(controller_name, dict(gains))
    if implementation is not None:
        res = simulate_batch(build, draws, controller, select_engine(sim_kwargs, implementation=implementation)[0])
    else:
        res = _simulate_draws(build, draws, controller, save_ts=save_ts, **sim_kwargs)
    return {k: np.asarray(v) for k, v in per_draw_terms(res.metrics).items()}, res


def gains_command(system: str, controller_name: str, gains: Mapping) -> str | None:
    """The ``smcjax run`` command line for scalar gains (``None`` if some gain is a vector)."""
    parts = ["smcjax", "run", system, "--controller", controller_name]
    for k, v in gains.items():
        if np.ndim(v) != 0:
            return None
        parts += ["--gain", f"{k}={float(v)!r}"]
    return " ".join(parts)


#: Training set-up per paper system when ``smcjax tune`` gets no --t1/--dt/--rtol/--atol/--max-s-gain:
#: spherical: fixed step, c ≤ 5e4 keeps h·c/m_a ≤ 2.5 at h = 2e-4 (m_a ≥ 4 kg; DP5 is stable to ≈ 3.3);
#: triple: the paper's c = λ_M Γ/ε + η ≈ 1.2e5 needs explicit steps ≈ 1e-5 (stiff), so it trains with
#: adaptive steps at the adaptive kernel's default tolerances (the accuracy contract of issue 11),
#: where the step-stability guard picks Rodas5P (≈ 92 attempts per simulated second).
TRAINING_DEFAULTS: dict[str, dict] = {
    "spherical-pendulum": dict(t1=1.0, dt=2e-4, max_s_gain=5e4),
    "triple-pendulum": dict(t1=1.0, rtol=1e-7, atol=1e-10, max_s_gain=1.5e5),
}
#: controllers whose s-gain cap (``max_s_gain``) the training defaults set
CAPPED_CONTROLLERS = ("diag-smc", "matrix-smc")


def training_defaults(example: PaperExample, controller_name: str | None = None) -> dict:
    """The system's training set-up: ``t1``, its stepping (``dt``, or ``rtol``/``atol``) and, for the
    continuous SMCs, the s-gain cap ``max_s_gain`` — :data:`TRAINING_DEFAULTS` for the paper's
    examples, else the system's own stepping over at most 1 s (no cap).  Used by :func:`tune` and
    ``smcjax tune`` alike (the one home of this rule)."""
    paper = PAPER_EXAMPLES.get(example.name)
    d = dict(TRAINING_DEFAULTS[example.name]) if paper is example else {
        "t1": min(float(example.t1), 1.0),
        **({"dt": example.dt} if example.dt is not None else {"rtol": example.rtol, "atol": example.atol})}
    if (controller_name or example.default_controller) not in CAPPED_CONTROLLERS:
        d.pop("max_s_gain", None)
    return d


def training_settings(example: PaperExample, *, t1=None, dt=None, rtol=None, atol=None, solver=None) -> SolverSettings:
    """The validated training set-up: the given values, :func:`training_defaults` for the rest (its
    stepping only when none of ``dt``/``rtol``/``atol`` is given); errors name the parameter."""
    d = training_defaults(example)
    if dt is None and rtol is None and atol is None:
        dt, rtol, atol = d.get("dt"), d.get("rtol"), d.get("atol")
    return SolverSettings(t1=d["t1"] if t1 is None else t1, dt=dt, rtol=rtol, atol=atol,
                          solver="dopri5" if solver is None or not isinstance(solver, str) else solver)


__all__ = [
    "CAPPED_CONTROLLERS", "DEFAULT_TUNED", "DRAW_SPREAD", "LOSS_TERMS", "ROBUST_METRIC", "ROBUST_MODES",
    "TRAINING_DEFAULTS",
    "GRADIENT_ENGINES", "GainParametrisation", "LossSpec", "TuningResult", "WorstCaseAdversary", "combine_loss",
    "draw_box", "evaluate", "gains_command", "make_batch_loss", "per_draw_terms",
    "reduce_draws", "reference_scales", "s_gain", "sample_draws", "training_defaults", "training_plan",
    "training_settings", "tune",
]
