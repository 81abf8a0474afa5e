"""Worst case over the uncertainty set: multi-start projected gradient ascent in the actual parameters.

A Monte-Carlo sweep samples the box P = {p : lo ≤ p ≤ hi} of the actual system's parameters
(:meth:`~smcjax.studies.uncertainty.UncertaintySet.bounds`: ±spread for ``dist="uniform"``, the
±3σ support for ``"normal"``); :func:`worst_case` *searches* it for

    p* = argmax_{p ∈ P} J(p)

with J one scalar per closed-loop run (:data:`WORST_CASE_METRICS`): max_t ‖e(t)‖∞
(``max_abs_error``, e of Eq. (17)), ΔE = Σ_i ∫|u_i| dt (``control_cost``, Eq. (58), *summed* over
the coordinates), max_t ‖u(t)‖∞ (``max_abs_control``) or max_t ‖δq̈(t)‖∞ (``max_uncertainty_inf_norm``,
Eq. (20), to be compared with Γ of Eq. (21)).

**Coordinates.**  Only the d parameters with a spread are searched, in normalised coordinates
z ∈ [−1, 1]^d: p_j = mid_j + half_j z_j (:class:`ParameterBox`); the others stay at their centre.

**Algorithm** (:func:`worst_case`):

1. a small sweep: draws 0..N₀−1 of the uncertainty set with ``seed`` (the same draws as
   ``smcjax sweep --draws N₀ --seed seed``), simulated forward;
2. K starts: the K_s worst sweep draws plus K − K_s random points uniform in the box (draws
   N₀, N₀+1, … of the same random stream, mapped to the box);
3. S steps of Adam (optax, learning rate ``lr`` in z units with a cosine decay to lr/10) on
   −J(z)/J_ref, each followed by the projection z ← clip(z, −1, 1) onto the box.  All K starts are
   *one batch*: a step is one compiled ``value_and_grad`` of Σ_k J(z_k)/J_ref through
   :func:`smcjax.batch.simulate_batch`; the draws are independent lanes and Adam acts elementwise,
   so each start follows its own projected ascent.  J_ref is the largest |J| of the sweep (Adam
   then sees O(1) gradients whatever the metric's unit).  A start whose run diverges or whose
   value/gradient is not finite stops there (a diverging point inside the box is reported);
4. the 2^d corners of the box (when 2^d ≤ :data:`MAX_CORNERS`), simulated forward;
5. the worst point of all simulated ones (sweep, ascent iterates, corners) is re-simulated with the
   reference solver (:func:`reference_settings`: :func:`~smcjax.closedloop.simulate.simulate` with
   a 4× finer fixed step, or 100× tighter tolerances) and both values are reported; the report
   says whether it sits on a corner, on a face or inside the box, and compares it with the corners.

**What the gradient is.**  The run is a fixed-step (or adaptive) map z ↦ trajectory; reverse-mode
AD differentiates the computation that was executed.  For max_t metrics the monitor is
m_{k+1} = max(m_k, |x(t_{k+1})|) over the solver's steps, so the derivative is that of |x_i(t*)| at
the step t* and component i attaining the maximum (``jnp.maximum`` splits a tie evenly): a
subgradient of the piecewise-smooth J, exact wherever the argmax does not jump.  The controller's
switches (D_i of Eq. (35), sign, ‖·‖∞) are differentiated on their active branch; a change of the
switching pattern with p is not seen (the derivative of a branch selection is 0).  ΔE = ∫|u| dt is
smooth except where some u_i crosses 0.  Because of these kinks the found point is checked by the
reference re-simulation, and the corners and the sweep are kept as candidates.

**Cost** (``simulations`` of ``worst_case.json``): one simulation = one forward integration of
one draw over [t₀, t₁].  One ``value_and_grad`` of one draw counts :data:`GRADIENT_COST`
simulations (its measured time ratio to a forward run on this project's kernels, see the constant;
each run also reports its own measured ratio in ``timing``).  Forward batches are computed K
lanes at a time and padded lanes are counted.  The reference re-simulation is a check and is
reported separately (``verification_simulations``), not counted.  With ``budget`` the number of
ascent steps is cut so that the total stays within it.

**Robust tuning** (min over gains of this max): :class:`WorstCaseObjective` takes the controller
(its gains are traced arrays) as an argument, so an outer loop over gains can call :func:`ascend`
for the inner search with new gains without recompiling, and differentiate
``objective.values(z_worst, controller(θ))`` with respect to θ at the found points (Danskin: the
gradient of max_z J(z, θ) is ∂J/∂θ at the maximiser).
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable, Mapping

import jax.numpy as jnp
import numpy as np

from smcjax._io import write_json
from smcjax.batch.dispatch import GRADIENT_ENGINES
from smcjax.batch.engine import Adaptive, Engine, Sampled
from smcjax.closedloop.implementation import split_drawn
from smcjax.closedloop.settings import SolverSettings
from smcjax.closedloop.simulate import STATUS_NAMES, simulate
from smcjax.control.controllers import make_controller
from smcjax.errors import ConfigError
from smcjax.studies.sweep.config import drawn_implementation, resolve_draws, resolve_settings
from smcjax.studies.sweep.summary import PARAM_UNITS, package_versions
from smcjax.studies.uncertainty import (
    MAX_CORNERS,
    ParameterBox,
    UncertaintySet,
    check_seed,
    standard_draws,
    uses_corners,
)
from smcjax.studies.worst_case_search.ascent import AscentPath, ascend
from smcjax.studies.worst_case_search.objective import (
    WORST_CASE_METRICS,
    WorstCaseObjective,
    check_metric,
    metric_value,
    objective_for,
    search_engine,
)
from smcjax.systems import PaperExample, resolve_system
from smcjax.systems.actuator_limits import implementation_for

FORMAT = "smcjax-worst-case/1"
#: simulations counted for one value_and_grad of one draw (forward + reverse sweep): the wall time
#: of a gradient batch over that of a forward batch of the same K lanes, measured on a 2-core CPU
#: shared with other jobs (medians of interleaved calls): spherical pendulum (diag-smc, DP5
#: h = 1e-4, t1 = 0.5 s) 6.2 at K = 8 and 8.3 at K = 16; triple pendulum (matrix-smc, h = 1e-5,
#: t1 = 0.1 s) 11.3 at K = 8.  Every run also reports its own ratio (timing.measured_gradient_cost)
#: and the count with it (simulations.measured_equivalent).
GRADIENT_COST = 10
#: a search on the adaptive kernel whose forward batches (sweep, corners, final point) are at most this many
#: evaluates them with the compiled gradient program (its value; :func:`forward_program`): one compile instead
#: of two.  Measured (the 4-joint arm, ``--budget 40``: 3 starts, 6 sweep draws, 3 forward batches): the
#: forward program's first call 56.3 s (its compile), a forward batch 0.22 s, the gradient program's first
#: call 113.6 s
FORWARD_BATCHES_ON_GRADIENT_PROGRAM = 4
#: reference re-simulation: fixed step divided by this, or tolerances divided by REFERENCE_TOL_FACTOR
REFERENCE_STEP_FACTOR = 4
REFERENCE_TOL_FACTOR = 100.0




def reference_settings(settings: SolverSettings) -> SolverSettings:
    """The re-simulation check: the same solver with a :data:`REFERENCE_STEP_FACTOR`× finer fixed step,
    or (adaptive) rtol, atol divided by :data:`REFERENCE_TOL_FACTOR` (floored at 1e-14, 1e-16)."""
    if settings.adaptive:
        return SolverSettings(t1=settings.t1, dt=settings.dt, solver=settings.solver,
                              rtol=max(settings.rtol / REFERENCE_TOL_FACTOR, 1e-14),
                              atol=max(settings.atol / REFERENCE_TOL_FACTOR, 1e-16), max_steps=settings.max_steps)
    return SolverSettings(t1=settings.t1, dt=settings.dt / REFERENCE_STEP_FACTOR, solver=settings.solver)


@dataclasses.dataclass(frozen=True)
class SearchPlan:
    """Sizes of a search and its cost in simulations before it runs (see the module docstring)."""

    starts: int
    sweep_draws: int
    sweep_starts: int
    steps: int
    steps_asked: int
    corners: bool
    n_corners: int
    budget: int | None

    def lanes(self, m: int) -> int:
        return math.ceil(m / self.starts) * self.starts if m else 0

    def fixed_cost(self) -> int:
        return self.lanes(self.sweep_draws) + (self.lanes(self.n_corners) if self.corners else 0) + self.starts

    def step_cost(self) -> int:
        return GRADIENT_COST * self.starts

    def planned(self) -> int:
        return self.fixed_cost() + self.steps * self.step_cost()


def _positive_int(option: str, v, minimum: int = 1) -> int:
    if isinstance(v, bool) or v is None or int(v) != v or v < minimum:
        raise ConfigError(f"{option} must be an integer >= {minimum}, got {v!r}")
    return int(v)


#: the initial sweep's draws and the starts when neither is given (shrunk to fit a budget, :func:`plan_search`)
DEFAULT_SWEEP_DRAWS, DEFAULT_STARTS = 64, 8


def _fitted_sizes(budget: int, corner_cost, starts: int, sweep_draws: int, *, shrink_starts: bool,
                  shrink_sweep: bool) -> tuple[int, int] | None:
    """(starts, sweep draws) for which the sweep, the corners, the final evaluation and one ascent step fit
    ``budget``: the most starts (down from ``starts`` when ``shrink_starts``), then the largest sweep (a
    multiple of the starts, at most ``sweep_draws``; only ``sweep_draws`` itself unless ``shrink_sweep``);
    ``None`` when nothing fits.  ``corner_cost(k)``: the corners' lanes at k starts."""
    for k in range(starts, 0 if shrink_starts else starts - 1, -1):
        room = budget - corner_cost(k) - k - GRADIENT_COST * k
        m = min(sweep_draws, room) // k * k if shrink_sweep else sweep_draws
        if m >= (k if shrink_sweep else 1) and math.ceil(m / k) * k <= room:
            return k, m
    return None


def plan_search(d: int, *, starts: int | None, sweep_draws: int | None, sweep_starts: int | None, steps: int,
                corners, budget: int | None) -> SearchPlan:
    """Validate the sizes and cut ``steps`` to the ``budget`` (a :class:`ConfigError` if even one step does not fit).

    ``starts``/``sweep_draws`` ``None``: :data:`DEFAULT_STARTS` / :data:`DEFAULT_SWEEP_DRAWS`, shrunk (fewer
    starts first, then a smaller sweep) when a ``budget`` cannot hold them and one ascent step; given sizes
    are never changed (a budget too small for them is refused).
    """
    if budget is not None and (starts is None or sweep_draws is None):
        b = _positive_int("--budget", budget)
        k0 = DEFAULT_STARTS if starts is None else _positive_int("--starts", starts)
        m0 = DEFAULT_SWEEP_DRAWS if sweep_draws is None else _positive_int("--draws (the initial sweep)",
                                                                         sweep_draws)
        n_c = 2 ** d if uses_corners(corners, d) else 0
        fitted = _fitted_sizes(b, lambda k: math.ceil(n_c / k) * k if n_c else 0, k0, m0,
                               shrink_starts=starts is None, shrink_sweep=sweep_draws is None)
        if fitted is not None:
            k, m = fitted
            starts = k if starts is None else starts
            sweep_draws = m if sweep_draws is None else sweep_draws
    starts = DEFAULT_STARTS if starts is None else _positive_int("--starts", starts)
    sweep_draws = DEFAULT_SWEEP_DRAWS if sweep_draws is None else _positive_int("--draws (the initial sweep)",
                                                                                sweep_draws)
    steps = _positive_int("--steps", steps, 0)
    if sweep_starts is None:
        ks = min(starts // 2, sweep_draws)
    else:  # refused, never clipped, when it asks for more starts than there are (or sweep draws to take them from)
        ks = _positive_int("--sweep-starts", sweep_starts, 0)
        if ks > min(starts, sweep_draws):
            raise ConfigError(f"--sweep-starts must be an integer in [0, min(--starts, --draws)] = "
                              f"[0, {min(starts, sweep_draws)}], got {sweep_starts}")
    n_corners = 2 ** d
    use_corners = uses_corners(corners, d)
    plan = SearchPlan(starts, sweep_draws, ks, steps, steps, use_corners, n_corners, None)
    if budget is None:
        return plan
    budget = _positive_int("--budget", budget)
    fit = (budget - plan.fixed_cost()) // plan.step_cost()
    if fit < 1:
        raise ConfigError(
            f"--budget {budget}: too small; the sweep ({plan.lanes(sweep_draws)}), the corners "
            f"({plan.lanes(n_corners) if use_corners else 0}), the final evaluation ({starts}) and one ascent "
            f"step of {starts} starts ({plan.step_cost()}) need at least {plan.fixed_cost() + plan.step_cost()} "
            "simulations")
    return dataclasses.replace(plan, steps=min(steps, int(fit)), budget=budget)


@dataclasses.dataclass(frozen=True)
class WorstCaseSetup:
    """Validated inputs of :func:`worst_case`."""

    example: PaperExample
    controller_name: str
    gains: dict
    metric: str
    uncertainty: UncertaintySet
    box: ParameterBox
    settings: SolverSettings
    reference: SolverSettings | None
    engine: Engine
    plan: SearchPlan
    seed: int
    lr: float

    def controller(self):
        """The controller with its gains as float arrays (traced inside the compiled programs)."""
        dtype = jnp.result_type(float)
        return make_controller(self.controller_name, {k: jnp.asarray(v, dtype) for k, v in self.gains.items()})


def make_worst_case_setup(example, controller=None, gains=None, *, metric, spread=None, dist="uniform",
                          fixed=None, seed=0, starts=None, sweep_starts=None, steps=10, budget=None,
                          sweep_draws=None, lr=0.3, corners="auto", verify=True, reference=None,
                          settings=None, method="auto", checkpoint_every=None, implementation=None,
                          **solver_options) -> WorstCaseSetup:
    """Validate :func:`worst_case`'s arguments (everything is checked before any simulation)."""
    ex = resolve_system(example) if isinstance(example, str) else example
    metric = check_metric(metric)
    name = controller or ex.default_controller
    all_gains = {**ex.gains.get(name, {}), **dict(gains or {})}
    make_controller(name, all_gains).check_dimension(len(ex.coordinates))
    settings = resolve_settings(ex, settings, **solver_options)
    implementation = implementation_for(ex, implementation)  # + the model's actuator limits
    uset, _, _ = resolve_draws(ex, draws=DEFAULT_SWEEP_DRAWS if sweep_draws is None else sweep_draws, spread=spread,
                               dist=dist, fixed=fixed, params=None, implementation=implementation)
    implementation = drawn_implementation(uset, implementation)
    box = ParameterBox.from_uncertainty(uset)
    plan = plan_search(box.d, starts=starts, sweep_draws=sweep_draws, sweep_starts=sweep_starts, steps=steps,
                       corners=corners, budget=budget)
    if not (isinstance(lr, (int, float)) and math.isfinite(lr) and lr > 0):
        raise ConfigError(f"--lr must be finite and > 0, got {lr!r}")
    if reference is not None and not isinstance(reference, SolverSettings):
        raise ConfigError(f"reference must be a SolverSettings, got {type(reference).__name__}")
    if method not in GRADIENT_ENGINES:
        raise ConfigError(f"--method must be one of {', '.join(GRADIENT_ENGINES)}, got {method!r}")
    if checkpoint_every is not None:
        checkpoint_every = _positive_int("--checkpoint-every", checkpoint_every)
    ref = (reference or reference_settings(settings)) if verify else None
    engine = search_engine(settings, method, checkpoint_every, ex.problem(), make_controller(name, all_gains),
                           implementation)
    return WorstCaseSetup(ex, name, all_gains, metric, uset, box, settings, ref, engine, plan, check_seed(seed),
                          float(lr))


def _point(setup: WorstCaseSetup, z, value, diverged, source, where) -> dict:
    kind, at = setup.box.location(z)
    p = setup.box.params_np(np.asarray(z)[None])
    return {"value": float(value), "diverged": bool(diverged or not np.isfinite(value)), "source": source, **where,
            "params": {k: float(v[0]) for k, v in p.items()}, "z": np.asarray(z, dtype=float).tolist(),
            "location": kind, "at_bounds": at}


def _reference_run(setup: WorstCaseSetup, params: Mapping[str, float], traj_points: int) -> dict:
    """Re-simulate one point with :func:`simulate` and the reference settings; the metric and e(t)."""
    ex = setup.example
    params, drawn = split_drawn(dict(params))  # drawn implementation parameters (delay, force_limit, ...)
    problem = ex.problem(actual=params)
    ts = np.linspace(problem.t0, setup.reference.t1, int(traj_points))
    t = time.perf_counter()
    controller = make_controller(setup.controller_name, setup.gains)
    if isinstance(setup.engine, Sampled):  # the same digital implementation, sub-steps REFERENCE_STEP_FACTOR finer
        impl = setup.engine.implementation.with_values({k: float(v) for k, v in drawn.items()})
        res = simulate(problem, controller, t1=setup.engine.t1, dt=setup.engine.dt / REFERENCE_STEP_FACTOR,
                       solver=setup.engine.solver, implementation=impl)
        value = float(metric_value(res.metrics, setup.metric))
        status = int(res.status)
        return {"value": value, "status": STATUS_NAMES[status] if 0 <= status < len(STATUS_NAMES) else str(status),
                "diverged": bool(res.diverged), "num_steps": int(res.num_steps), "wall_s": time.perf_counter() - t,
                "settings": {"sub_step": setup.engine.dt / REFERENCE_STEP_FACTOR,
                             "implementation": impl.to_dict()},
                "describe": f"sampled loop, sub-steps <= {setup.engine.dt / REFERENCE_STEP_FACTOR:g} s",
                "_trajectory": None}
    res = simulate(problem, controller, save_ts=jnp.asarray(ts), **setup.reference.simulate_kwargs())
    value = float(metric_value(res.metrics, setup.metric))
    status = int(res.status)
    return {"value": value, "status": STATUS_NAMES[status] if 0 <= status < len(STATUS_NAMES) else str(status),
            "diverged": bool(res.diverged), "num_steps": int(res.num_steps), "wall_s": time.perf_counter() - t,
            "settings": setup.reference.to_dict(), "describe": setup.reference.describe(),
            "_trajectory": {"t": ts, "e": np.asarray(res.trajectory.e), "coordinates": list(ex.coordinates),
                            "unit": ex.unit}}


def forward_program(setup: WorstCaseSetup) -> str:
    """``"gradient"`` when the search's forward batches (sweep, corners, the final point) are at most
    :data:`FORWARD_BATCHES_ON_GRADIENT_PROGRAM`, it takes an ascent step and runs on the adaptive kernel
    (whose forward and differentiated runs are the same loop): they then reuse the compiled gradient
    program; else ``"forward"`` (a program of its own, cheaper per batch)."""
    plan = setup.plan
    batches = plan.lanes(plan.sweep_draws) // plan.starts + 1
    batches += plan.lanes(plan.n_corners) // plan.starts if plan.corners else 0
    few = plan.steps >= 1 and batches <= FORWARD_BATCHES_ON_GRADIENT_PROGRAM
    return "gradient" if few and isinstance(setup.engine, Adaptive) else "forward"


def _initial_sweep(setup: WorstCaseSetup, objective: WorstCaseObjective, controller, log=None,
                   program: str = "forward"):
    """Draws 0..N₀−1 of the uncertainty set (as ``smcjax sweep --seed``): (z, J, diverged, lanes)."""
    params = setup.uncertainty.sample(setup.seed, np.arange(setup.plan.sweep_draws))
    z = setup.box.z_of(params)
    v, div, lanes = objective.evaluate(z, controller, setup.plan.starts, log, program)
    return z, v, div, lanes


def _start_points(setup: WorstCaseSetup, sweep_z, sweep_v, sweep_div) -> tuple[np.ndarray, list[dict]]:
    """The K starts: the worst finite sweep draws, then random points uniform in the box."""
    plan, box = setup.plan, setup.box
    ok = np.isfinite(sweep_v) & ~sweep_div
    order = [int(i) for i in np.argsort(-np.where(ok, sweep_v, -np.inf), kind="stable") if ok[i]]
    chosen = order[:plan.sweep_starts]
    n_random = plan.starts - len(chosen)
    xi = standard_draws(setup.seed, plan.sweep_draws + np.arange(n_random), len(box.names), "uniform")
    z_random = xi[:, [box.names.index(k) for k in box.drawn]]
    z = np.concatenate([sweep_z[chosen], z_random]) if chosen else z_random
    origins = [{"origin": "sweep", "draw": i} for i in chosen]
    origins += [{"origin": "random", "draw": plan.sweep_draws + j} for j in range(n_random)]
    return z, origins


def _timing(objective: WorstCaseObjective, n_fwd0: int, n_grad0: int, lanes: int, wall: float) -> dict:
    """Compile (first call) and run times of this search's calls, and the measured gradient/forward ratio."""
    fwd, grad = objective.forward_s[n_fwd0:], objective.gradient_s[n_grad0:]
    f_run = float(np.median(fwd[1:])) if len(fwd) > 1 else None
    g_run = float(np.median(grad[1:])) if len(grad) > 1 else None
    return {"wall_s": wall, "forward_calls": len(fwd), "gradient_calls": len(grad), "lanes_per_call": lanes,
            "forward_first_call_s": fwd[0] if fwd else None, "gradient_first_call_s": grad[0] if grad else None,
            "forward_call_s": f_run, "gradient_call_s": g_run,
            "measured_gradient_cost": (g_run / f_run) if f_run and g_run else None,
            "note": "first calls include compilation unless this process compiled the same set-up before"}


def _start_paths(setup: WorstCaseSetup, path: AscentPath, origins) -> list[dict]:
    out = []
    for k, origin in enumerate(origins):
        v = path.values[:, k]
        finite = np.where(np.isfinite(v) & ~path.diverged[:, k], v, -np.inf)
        steps = [{"step": t, "z": path.z[t, k].tolist(),
                  "params": {n: float(x) for n, x in setup.box.params_np(path.z[t, k]).items()},
                  "value": float(v[t]), "diverged": bool(path.diverged[t, k])} for t in range(v.size)]
        out.append({"start": k, **origin, "best_value": float(finite.max()), "best_step": int(np.argmax(finite)),
                    "path": steps})
    return out


def _best(candidates) -> tuple | None:
    finite = [c for c in candidates if np.isfinite(c[0]) and not c[1]]
    return max(finite, key=lambda c: c[0]) if finite else None


def _corner_report(setup: WorstCaseSetup, corners_z, corner_v, corner_div, worst: dict) -> dict | None:
    if corners_z is None:
        return None
    ok = np.isfinite(corner_v) & ~corner_div
    best = int(np.argmax(np.where(ok, corner_v, -np.inf))) if ok.any() else None
    rep = {"count": int(corners_z.shape[0]), "values": [float(v) for v in corner_v],
           "diverged": [bool(d) for d in corner_div], "z": corners_z.tolist()}
    if best is not None:
        rep.update(worst_corner=best, worst_value=float(corner_v[best]),
                   worst_params={k: float(v[0]) for k, v in setup.box.params_np(corners_z[best][None]).items()},
                   worst_is_on_a_corner=worst["location"] == "corner",
                   found_over_best_corner=worst["value"] / float(corner_v[best]) if corner_v[best] else None)
    return rep


def _gamma_report(setup: WorstCaseSetup, worst: dict) -> dict | None:
    if "gamma" not in setup.gains:
        return None
    gamma = float(np.min(np.asarray(setup.gains["gamma"], dtype=float)))
    rep = {"gamma": gamma, "statement": "Eq. (21): max_t ||delta qdd||_inf < Gamma"}
    if setup.metric == "max_uncertainty_inf_norm":
        rep.update(worst_over_gamma=worst["value"] / gamma, eq21_holds_at_worst=worst["value"] < gamma)
    return rep


@dataclasses.dataclass
class WorstCaseResult:
    """What :func:`worst_case` returns: ``report`` (the content of ``worst_case.json``), the ascent
    ``path``, the worst point's reference ``trajectory`` (``t``, ``e`` (T, n)) and the ``out`` folder."""

    report: dict
    path: AscentPath
    trajectory: dict | None
    out: str | None

    @property
    def worst(self) -> dict:
        return self.report["worst"]


@dataclasses.dataclass
class _SearchRun:
    """Everything :func:`_search` simulated: the sweep, the ascent path and the corners."""

    objective: WorstCaseObjective
    calls_before: tuple[int, int]  # forward / gradient calls of the (shared) objective before this search
    sweep_z: np.ndarray
    sweep_v: np.ndarray
    sweep_div: np.ndarray
    origins: list
    scale: float
    path: AscentPath
    corners_z: np.ndarray | None
    corner_v: np.ndarray
    corner_div: np.ndarray
    lanes: dict

    def candidates(self, source: str | None = None) -> list[tuple]:
        """Every simulated point as (value, diverged, source, where) (optionally of one source only)."""
        out = [(self.sweep_v[i], bool(self.sweep_div[i]), "sweep", {"draw": i}) for i in range(self.sweep_v.size)]
        out += [(self.path.values[t, k], bool(self.path.diverged[t, k]), "ascent", {"start": k, "step": t})
                for t in range(self.path.values.shape[0]) for k in range(self.path.values.shape[1])]
        out += [(self.corner_v[c], bool(self.corner_div[c]), "corner", {"corner": c})
                for c in range(self.corner_v.size)]
        return [c for c in out if source is None or c[2] == source]

    def z_of(self, cand) -> np.ndarray:
        src, where = cand[2], cand[3]
        if src == "sweep":
            return self.sweep_z[where["draw"]]
        if src == "ascent":
            return self.path.z[where["step"], where["start"]]
        return self.corners_z[where["corner"]]


def _search(setup: WorstCaseSetup, callback, log=None) -> _SearchRun:
    """Run the sweep, the ascent from the K starts and the corners (``log``: a line per compile)."""
    objective = objective_for(setup.example, setup.box, setup.metric, setup.engine)
    before = (len(objective.forward_s), len(objective.gradient_s))
    controller = setup.controller()
    program = forward_program(setup)  # the program of the forward batches
    sweep_z, sweep_v, sweep_div, sweep_lanes = _initial_sweep(setup, objective, controller, log, program)
    finite = np.abs(sweep_v[np.isfinite(sweep_v) & ~sweep_div])
    scale = float(finite.max()) if finite.size and finite.max() > 0 else 1.0
    z0, origins = _start_points(setup, sweep_z, sweep_v, sweep_div)
    path = ascend(objective, controller, z0, steps=setup.plan.steps, lr=setup.lr, scale=scale, callback=callback,
                  log=log, forward_program=program)
    corners_z, corner_v, corner_div, corner_lanes = None, np.zeros(0), np.zeros(0, bool), 0
    if setup.plan.corners:
        corners_z = setup.box.corners()
        corner_v, corner_div, corner_lanes = objective.evaluate(corners_z, controller, setup.plan.starts, log,
                                                                program)
    return _SearchRun(objective, before, sweep_z, sweep_v, sweep_div, origins, scale, path, corners_z, corner_v,
                      corner_div, {"sweep": sweep_lanes, "corners": corner_lanes})


def _simulations(setup: WorstCaseSetup, path: AscentPath, lanes: dict, verified: bool, timing: dict) -> dict:
    k = setup.plan.starts
    ascent = GRADIENT_COST * path.gradient_evaluations * k
    final = k if path.final_forward else 0
    ratio = timing.get("measured_gradient_cost")
    forward = lanes["sweep"] + final + lanes["corners"]
    return {"measured_equivalent": None if ratio is None else forward + ratio * path.gradient_evaluations * k,
            "sweep": lanes["sweep"], "ascent_gradient_evaluations": path.gradient_evaluations * k,
            "ascent": ascent, "final_iterates": final, "corners": lanes["corners"],
            "total": lanes["sweep"] + ascent + final + lanes["corners"], "budget": setup.plan.budget,
            "planned": setup.plan.planned(), "gradient_cost": GRADIENT_COST,
            "verification_simulations": 1 if verified else 0,
            "rule": f"1 = one forward run of one draw; one value_and_grad of one draw = {GRADIENT_COST}; padded "
                    "lanes counted; the reference re-simulation (verification) is not counted; "
                    "measured_equivalent counts a gradient at this run's measured_gradient_cost instead"}


def _setup_report(setup: WorstCaseSetup, scale: float) -> dict:
    p = setup.plan
    return {
        "format": FORMAT, "system": setup.example.name, "section": setup.example.section,
        "controller": setup.controller_name,
        "gains": {k: np.asarray(v).tolist() for k, v in setup.gains.items()},
        "metric": {"name": setup.metric, "definition": WORST_CASE_METRICS[setup.metric][0],
                   "gradient": WORST_CASE_METRICS[setup.metric][1], "coordinate_unit": setup.example.unit},
        "uncertainty": setup.uncertainty.to_dict(), "bounds": setup.uncertainty.bounds(), "box": setup.box.to_dict(),
        "parameter_units": {k: PARAM_UNITS.get(k, "-") for k in setup.box.names},
        "settings": {**setup.settings.to_dict(), "describe": setup.settings.describe(),
                     "engine": setup.engine.to_dict()},
        "search": {"starts": p.starts, "sweep_draws": p.sweep_draws, "sweep_starts": p.sweep_starts,
                   "random_starts": p.starts - p.sweep_starts, "steps_asked": p.steps_asked, "steps": p.steps,
                   "lr": setup.lr, "optimizer": "optax.adam, cosine decay lr -> lr/10, projection z <- clip(z, -1, 1)",
                   "objective_scale": scale, "seed": setup.seed, "corners": p.corners},
        "versions": package_versions(),
    }


def worst_case(example, controller: str | None = None, gains: Mapping | None = None, *,
               metric: str = "max_abs_error", spread: Mapping[str, float] | None = None, dist: str = "uniform",
               fixed: Mapping[str, float] | None = None, seed: int = 0, starts: int | None = None,
               sweep_starts: int | None = None, steps: int = 10, budget: int | None = None,
               sweep_draws: int | None = None, lr: float = 0.3, corners="auto", verify: bool = True,
               reference: SolverSettings | None = None, t1=None, dt=None, rtol=None, atol=None, solver=None,
               max_steps=None, settings: SolverSettings | None = None, method: str = "auto",
               checkpoint_every: int | None = None, traj_points: int = 401, out: str | None = None,
               callback: Callable[[int, np.ndarray], None] | None = None, implementation=None,
               log: Callable[[str], None] | None = None) -> WorstCaseResult:
    """Search the actual-parameter box of ``spread`` for the worst ``metric`` (see the module docstring).

    * ``controller``/``gains``/``spread``/``dist``/``fixed``/``seed`` and the solver options (or one
      ``settings``): as :func:`~smcjax.studies.sweep.run_sweep`; the default spread is the sweep's.
    * ``starts`` K (one batch, default 8), ``sweep_starts`` K_s of them from the worst of a ``sweep_draws``
      N₀-draw sweep (default 64; K_s default K // 2), ``steps`` S ascent steps of Adam (``lr`` in z units),
      ``budget``: at most that many simulations (cuts S; K and N₀ left at their defaults shrink to fit
      one step, :func:`plan_search`); ``corners``: simulate the 2^d corners
      (``"auto"``: when 2^d ≤ :data:`MAX_CORNERS`).
    * ``verify``: re-simulate the worst point with ``reference`` (default :func:`reference_settings`).
    * ``method``/``checkpoint_every``: :func:`~smcjax.batch.simulate_batch`'s integration path
      (``"auto"``: the fixed-step kernel for a fixed explicit step) and gradient checkpointing.
    * ``out``: write ``out/worst_case.json``; ``callback(step, values)`` after each ascent step;
      ``log(line)``: the engine and a line when each program's compile starts and ends (with a heartbeat).
    * ``implementation``: a digital implementation — every run is the sampled-data loop (the
      reference re-simulation too, with sub-steps ``REFERENCE_STEP_FACTOR`` finer; no e(t) saved);
      its measurement noise is the stream of draw 0 at every point.  ``spread`` may then also
      search implementation parameters (``delay``, ``force_limit``, ``noise:q``, ``noise:qd``:
      a fraction of the implementation's value or an interval ``(lo, hi)``, e.g. the worst delay
      in [0, 2 Ts] with ``spread={"delay": (0.0, 2 * Ts)}``).
    """
    setup = make_worst_case_setup(
        example, controller, gains, metric=metric, spread=spread, dist=dist, fixed=fixed, seed=seed,
        starts=starts, sweep_starts=sweep_starts, steps=steps, budget=budget, sweep_draws=sweep_draws, lr=lr,
        corners=corners, verify=verify, reference=reference, settings=settings, method=method,
        checkpoint_every=checkpoint_every, t1=t1, dt=dt, rtol=rtol, atol=atol, solver=solver, max_steps=max_steps,
        implementation=implementation)
    if log is not None:
        log(f"engine: {setup.engine.kind} {setup.engine.to_dict().get('method', '')}; "
            f"{setup.plan.starts} starts from a {setup.plan.sweep_draws}-draw sweep, {setup.plan.steps} ascent step(s)")
    t0 = time.perf_counter()
    run = _search(setup, callback, log)
    best = _best(run.candidates())
    if best is None:
        raise ConfigError("worst case: every simulated point diverged or is not finite; check the step and gains")
    worst = _point(setup, run.z_of(best), *best)
    asc, swp = _best(run.candidates("ascent")), _best(run.candidates("sweep"))
    report = _setup_report(setup, run.scale)
    report["worst"] = worst
    report["ascent_best"] = None if asc is None else _point(setup, run.z_of(asc), *asc)
    report["sweep"] = {"draws": setup.plan.sweep_draws, "seed": setup.seed,
                       "worst": None if swp is None else _point(setup, run.z_of(swp), *swp),
                       "diverged_draws": int(np.sum(run.sweep_div | ~np.isfinite(run.sweep_v)))}
    report["corners"] = _corner_report(setup, run.corners_z, run.corner_v, run.corner_div, worst)
    report["gamma"] = _gamma_report(setup, worst)
    report["diverged_points"] = [_point(setup, run.z_of(c), *c) for c in run.candidates()
                                 if c[1] or not np.isfinite(c[0])]
    trajectory = None
    if setup.reference is not None:
        ref = _reference_run(setup, worst["params"], traj_points)
        trajectory = ref.pop("_trajectory")  # None for the sampled loop (it saves no e(t))
        ref["search_value"] = worst["value"]
        ref["relative_difference"] = (ref["value"] - worst["value"]) / abs(worst["value"]) if worst["value"] else None
        report["reference"] = ref
    else:
        report["reference"] = None
    report["starts"] = _start_paths(setup, run.path, run.origins)
    report["stopped_early"] = run.path.stopped_early
    report["timing"] = _timing(run.objective, *run.calls_before, setup.plan.starts, time.perf_counter() - t0)
    report["timing"]["forward_program"] = forward_program(setup)  # "gradient": forward batches on its program
    report["engine"] = run.objective.plan.to_dict()  # how the runs were integrated and differentiated
    report["simulations"] = _simulations(setup, run.path, run.lanes, setup.reference is not None, report["timing"])
    if trajectory is not None:
        report["worst_trajectory"] = {"t": trajectory["t"].tolist(), "e": trajectory["e"].tolist(),
                                      "coordinates": trajectory["coordinates"], "unit": trajectory["unit"]}
    result = WorstCaseResult(report, run.path, trajectory, out)
    if out is not None:
        write_json(f"{out}/worst_case.json", report)
    return result


__all__ = ["FORMAT", "FORWARD_BATCHES_ON_GRADIENT_PROGRAM", "GRADIENT_COST", "MAX_CORNERS", "REFERENCE_STEP_FACTOR",
           "REFERENCE_TOL_FACTOR", "SearchPlan", "WorstCaseResult", "WorstCaseSetup", "forward_program",
           "make_worst_case_setup", "plan_search",
           "reference_settings", "worst_case"]
