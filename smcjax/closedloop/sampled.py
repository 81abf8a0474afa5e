"""The sampled-data closed loop: one digital controller on the paper's tracking problem (issue 21).

The contract is :mod:`smcjax.closedloop.implementation`'s docstring.  In short, per sample
k = 0, 1, …, K−1 at t_k = t0 + k·Ts:

1. measure q_c,k (+ noise, quantisation) and q̇_c,k (+ noise, or the backward difference of the
   measured positions); the nominal (q, q̇)(t_k) is exact;
2. e_k = q_c,k − q(t_k) (Eq. (17)), ė_k likewise, I_k = Ts·Σ_{j<k} e_j (I_0 = 0) for ∫e;
3. u_k, ż_k = controller(e_k, ė_k, I_k, M(t_k), M(t_k)⁻¹, z_k) — the same law as the continuous
   loop (e.g. Eqs. (34)-(35), (39), (57)); z_{k+1} = z_k + Ts·ż_k (forward Euler);
4. F_k = Q^c(t_k) + M(t_k)·u_k (Eq. (16) with Q^c of Eq. (8) from the nominal state), then the
   rate limit |F_k − F_{k−1}| ≤ r·Ts and the clip |F_k,i| ≤ F_max,i; a coordinate is *saturated* at
   sample k when the applied F_k,i differs from the commanded one;
5. the applied force is held (zero-order hold), F_k acting from t_k + τ (until then F_{k−1}).

Between samples the nominal system M q̈ = Q + Q^c(t) (Eq. (13)) runs continuously and the actual
system M_a q̈_c = Q_a + F (Eq. (16) with the held force) is integrated with ``n_sub`` = ⌈Ts/dt⌉
fixed explicit Runge–Kutta sub-steps of Ts/n_sub per period (Dormand–Prince 5 by default; any
explicit diffrax tableau, :func:`~smcjax.closedloop.tableau.tableau_of`).  With a delay τ that is
not a multiple of Ts each period is split at t_k + (τ mod Ts) and each part gets ``n_sub``
sub-steps, so the force switch falls on a step boundary.  The last period ends at t1 (it is shorter
when Ts does not divide t1 − t0).

Metrics (:class:`~smcjax.closedloop.metrics.Metrics`) as in the continuous loop: max|e_i|,
max|ė_i| and max‖δq̈‖∞ (Eq. (20)) over the integration sub-steps (the continuous trajectory, true
states); ∫e_i² dt integrated; ΔE_i = ∫|u_i| dt of the held u (Eq. (58): Σ_k |u_k,i|·(period length)
= Ts·Σ_k |u_k,i|); max|u_i| and the total variation Σ_k |u_k,i − u_{k−1},i| over the samples; plus
the fraction of samples saturated (per coordinate and any coordinate).  ``final_state.e_int`` is
the discrete integral I_K, ``final_state.ctrl`` z_K.  Divergence:
:func:`~smcjax.closedloop.divergence.check_divergence`; a run stops advancing after the sample period
in which its max|e_i| left the divergence bound (100 system sizes), so it ends finite with the reason
``error_bound`` (its saturation counters freeze too).

Pure JAX: :func:`sampled_core` works under ``jax.vmap`` (the draw index selects the noise stream)
and ``jax.grad`` (F_k is smooth in the gains away from the switching surfaces of the laws).
"""

from __future__ import annotations

import math
import sys
from collections.abc import Callable
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array

from smcjax.closedloop.divergence import check_divergence, error_bound
from smcjax.closedloop.implementation import Implementation
from smcjax.closedloop.metrics import Metrics
from smcjax.closedloop.signals import ClosedLoopState, Monitors
from smcjax.closedloop.simulate import SimulationResult
from smcjax.closedloop.tableau import Tableau, tableau_of
from smcjax.control.controllers import Controller
from smcjax.errors import ConfigError
from smcjax.model.fecm import constraint_force
from smcjax.model.problem import TrackingProblem

#: relative slack when counting periods: (t1 − t0)/Ts within this of an integer counts as one
_PERIOD_TOL = 1e-9


class SampledSimulationResult(SimulationResult):
    """A :class:`~smcjax.closedloop.simulate.SimulationResult` of the sampled loop, plus the
    per-draw saturation: the fraction of samples at which coordinate i was saturated
    (``saturation_fraction``, shape (n,)) and at which any coordinate was (``saturation_fraction_any``)."""

    saturation_fraction: Array | None = None
    saturation_fraction_any: Array | None = None
    num_samples: Array | None = None
    #: u_k at every sample, shape (K, n) (``save_control=True``; None otherwise): its spectrum shows chattering
    control_samples: Array | None = None


def sample_counts(t0: float, t1: float, sample_period: float, dt: float | None) -> tuple[int, int]:
    """(K, n_sub): K = ⌈(t1 − t0)/Ts⌉ periods (the last one ends at t1) and n_sub = ⌈Ts/dt⌉ ≥ 1
    sub-steps per period (``dt=None``: one sub-step)."""
    if not t1 > t0:
        raise ConfigError(f"sampled loop: need t1 > t0 = {t0}, got t1 = {t1}")
    ratio = (t1 - t0) / sample_period
    K = max(1, int(math.ceil(ratio * (1 - _PERIOD_TOL))))
    if dt is None:
        return K, 1
    if not dt > 0:
        raise ConfigError(f"sampled loop: the sub-step dt must be > 0, got dt = {dt}")
    return K, max(1, int(math.ceil(sample_period / dt * (1 - _PERIOD_TOL))))


def _axpy(y, h, coeffs, ks):
    terms = [(a, k) for a, k in zip(coeffs, ks, strict=True) if a != 0.0]
    if not terms:
        return y
    return jax.tree_util.tree_map(
        lambda yl, *kl: yl + h * sum((a * x for (a, _), x in zip(terms[1:], kl[1:], strict=True)),
                                     terms[0][0] * kl[0]),
        y, *[k for _, k in terms])


def _nominal_reference(problem: TrackingProblem, q, qd, t):
    """(M, M⁻¹, a = M⁻¹Q, Q^c) of the nominal system at (q, q̇, t): Eqs. (7)-(8)."""
    nom = problem.nominal
    M, Q = nom.mass_matrix_and_forces(q, qd, t)
    M_inv = nom.inverse_of_mass_matrix(M, q, t)
    a = M_inv @ Q
    A, b = problem.constraint.matrices(q, qd, t)
    return M, M_inv, a, constraint_force(M_inv, a, A, b)


def held_rhs(problem: TrackingProblem, t, dyn, F):
    """Right-hand side between samples with the held force F: ``(derivatives, (e, ė, ‖δq̈‖∞))``.

    ``dyn`` = (q, q̇, q_c, q̇_c, ∫e²): q̈ = a + M⁻¹Q^c(t) (Eq. (13)), q̈_c = M_a⁻¹(Q_a + F)
    (Eq. (16), F = Q^c(t_k) + M(t_k)u_k held), δq̈ = (a_a − a) + (M_a⁻¹ − M⁻¹)Q^c (Eq. (20)).
    """
    q, qd, qc, qcd, _ = dyn
    _, M_inv, a, Qc = _nominal_reference(problem, q, qd, t)
    act = problem.actual
    M_a, Q_a = act.mass_matrix_and_forces(qc, qcd, t)
    Ma_inv = act.inverse_of_mass_matrix(M_a, qc, t)
    a_a = Ma_inv @ Q_a
    qdd = a + M_inv @ Qc
    qcdd = a_a + Ma_inv @ F
    dqdd = (a_a - a) + (Ma_inv - M_inv) @ Qc
    e = qc - q
    return (qd, qdd, qcd, qcdd, e**2), (e, qcd - qd, jnp.max(jnp.abs(dqdd)))


def _monitor(mon: Monitors, obs) -> Monitors:
    e, e_dot, dq = obs
    return eqx.tree_at(
        lambda m: (m.max_abs_error, m.max_abs_error_rate, m.max_uncertainty_inf_norm), mon,
        (jnp.maximum(mon.max_abs_error, jnp.abs(e)), jnp.maximum(mon.max_abs_error_rate, jnp.abs(e_dot)),
         jnp.maximum(mon.max_uncertainty_inf_norm, dq)))


def _sample_monitor(mon: Monitors, k, u, gain) -> Monitors:
    """The per-sample monitors: max|u_i|, the total variation over the samples and the gain on s
    (Γ̂ of an adaptive SMC, after the sample's forward-Euler update of z)."""
    return eqx.tree_at(
        lambda m: (m.max_abs_control, m.total_variation, m.u_prev, m.adapted_gain_max, m.adapted_gain_last), mon,
        (jnp.maximum(mon.max_abs_control, jnp.abs(u)),
         mon.total_variation + jnp.where(k > 0, jnp.abs(u - mon.u_prev), 0.0), u,
         jnp.maximum(mon.adapted_gain_max, gain), gain))


def _integrate(problem, tab: Tableau, n_sub: int, ta, length, dyn, mon, F, rhs=held_rhs):
    """``n_sub`` explicit RK steps of length/n_sub from ``ta`` with the force F held; the
    monitors after every step (an FSAL tableau's last stage is the next step's first)."""
    h = length / n_sub
    k1, _ = rhs(problem, ta, dyn, F)

    def step(j, carry):
        y, m, k = carry
        t = ta + j * h
        ks = [k]
        obs = None
        yi = y
        for i in range(1, tab.stages):
            yi = _axpy(y, h, tab.a[i - 1], ks)
            ki, obs = rhs(problem, t + tab.c[i - 1] * h, yi, F)
            ks.append(ki)
        if tab.fsal:
            y1, k_next = yi, ks[-1]
        else:
            y1 = _axpy(y, h, tab.b, ks)
            k_next, obs = rhs(problem, t + h, y1, F)
        return y1, _monitor(m, obs), k_next

    if tab.stages == 1:  # Euler: no stage evaluation to reuse
        def step(j, carry):  # noqa: F811 - the one-stage variant
            y, m, k = carry
            y1 = _axpy(y, h, (1.0,), [k])
            k_next, obs = rhs(problem, ta + (j + 1) * h, y1, F)
            return y1, _monitor(m, obs), k_next

    dyn, mon, _ = jax.lax.fori_loop(0, n_sub, step, (dyn, mon, k1))
    return dyn, mon


class _Spec(NamedTuple):
    """The per-coordinate (n,) vectors of an :class:`Implementation` (``None``: off)."""

    sig_q: Array | None
    sig_qd: Array | None
    quant: Array | None
    velocity: str
    f_max: Array | None
    r_max: Array | None


def _measure(spec: _Spec, base_key, k, qc, qcd, qm_prev, Ts):
    """Step 1: the measured (q_c,k, q̇_c,k): noise keyed by (seed, draw, k), quantisation, and
    q̇_c,k measured or the backward difference of the measured positions (k = 0: q̇_c(t0))."""
    n = qc.shape[0]
    if spec.sig_q is not None or spec.sig_qd is not None:
        kq, kqd = jax.random.split(jax.random.fold_in(base_key, k.astype(jnp.uint32)))
    qm = qc if spec.sig_q is None else qc + spec.sig_q * jax.random.normal(kq, (n,), qc.dtype)
    if spec.quant is not None:
        qm = spec.quant * jnp.round(qm / spec.quant)
    if spec.velocity == "difference":
        return qm, jnp.where(k == 0, qcd, (qm - qm_prev) / Ts)
    return qm, qcd if spec.sig_qd is None else qcd + spec.sig_qd * jax.random.normal(kqd, (n,), qc.dtype)


def _command(controller, anti_windup, spec: _Spec, e, e_dot, I, z, M, M_inv, Qc, F_prev, Ts):
    """Steps 3-4: u_k (the controller's law with I_k for ∫e), F_k = Q^c + M u_k (Eq. (16)), the
    rate limit and clip, the saturated coordinates and the increments (ΔI, Δz) = Ts·(e_k, ż_k),
    frozen by conditional anti-windup where saturated and pushing further into saturation."""
    n = e.shape[0]

    def force_of(I_, z_):
        u_, zd_ = controller(e, e_dot, I_, M, M_inv, z_)
        return Qc + M @ u_, (u_, zd_)

    F_cmd, (u, z_dot) = force_of(I, z)
    F = F_cmd
    if spec.r_max is not None:
        F = F_prev + jnp.clip(F - F_prev, -spec.r_max * Ts, spec.r_max * Ts)
    if spec.f_max is not None:
        F = jnp.clip(F, -spec.f_max, spec.f_max)
    # saturated: the applied force differs from the commanded one (NaN compares False)
    limited = spec.r_max is not None or spec.f_max is not None
    sat = jnp.abs(F - F_cmd) > 0 if limited else jnp.zeros((n,), bool)
    dI, dz = Ts * e, Ts * z_dot
    if anti_windup == "conditional":
        over = F_cmd - F  # > 0: commanded beyond the upper limit, < 0: below the lower one
        _, dF_I = jax.jvp(lambda I_: force_of(I_, z)[0], (I,), (dI,))
        dI = jnp.where(sat & (dF_I * over > 0), 0.0, dI)
        if z.shape == (n,):
            _, dF_z = jax.jvp(lambda z_: force_of(I, z_)[0], (z,), (dz,))
            dz = jnp.where(sat & (dF_z * over > 0), 0.0, dz)
    return u, F, sat, dI, dz


def sampled_core(problem: TrackingProblem, controller: Controller, impl: Implementation, draw_index,
                 *, t1: float, dt: float | None, tab: Tableau, save_control: bool = False,
                 lower: Callable[[Callable], Callable] | None = None) -> SampledSimulationResult:
    """One sampled-data closed loop from ``problem.t0`` to ``t1`` (pure JAX; see the module docstring).

    ``draw_index``: the draw's index in its study (an integer, traced or not): with ``impl.seed``
    and the sample index it keys the measurement noise.  ``save_control``: also return the
    commanded u_k of every sample (``control_samples``, (K, n); a frozen diverged run repeats its last).
    ``lower``: a function transform applied to the per-step right-hand side and the per-sample reference and
    command (the batch kernel passes its small-linear-algebra lowering; default: none, the plain functions).

    Long: the five steps of one period share its local state (error, force history, monitors) in one scan body.
    """
    n = problem.n
    dtype = jnp.result_type(problem.q0.dtype, float)
    t0 = float(problem.t0)
    Ts = impl.sample_period
    rhs, reference, command = (held_rhs, _nominal_reference, _command) if lower is None else (
        lower(held_rhs), lower(_nominal_reference), lower(_command))
    K, n_sub = sample_counts(t0, float(t1), Ts, dt)
    q0, qd0 = problem.q0.astype(dtype), problem.qd0.astype(dtype)
    qc0, qcd0 = (v.astype(dtype) for v in problem.actual_initial_state())
    zeros = jnp.zeros(n, dtype)
    z0 = controller.init_state(n).astype(dtype)
    spec = _Spec(sig_q=impl.per_coordinate("noise_q", n, dtype),
                 sig_qd=impl.per_coordinate("noise_qd", n, dtype) if impl.velocity == "measured" else None,
                 quant=impl.per_coordinate("quantization", n, dtype), velocity=impl.velocity,
                 f_max=impl.per_coordinate("force_limit", n, dtype),
                 r_max=impl.per_coordinate("rate_limit", n, dtype))
    base_key = jax.random.fold_in(jax.random.PRNGKey(impl.seed), jnp.asarray(draw_index, jnp.uint32))

    # F_{-1} = Q^c(t0) (u = 0): what the actuator holds before the first command acts
    _, _, _, Qc0 = _nominal_reference(problem, q0, qd0, t0)
    hist0 = jnp.broadcast_to(Qc0.astype(dtype), (impl.delay_slots + 1, n))
    _, obs0 = held_rhs(problem, t0, (q0, qd0, qc0, qcd0, zeros), Qc0)
    g0 = controller.adapted_gain(z0).astype(dtype)  # the gain on s (Γ̂ of an adaptive SMC): sampled with z
    mon0 = _monitor(Monitors(zeros, zeros, zeros, zeros, zeros, jnp.zeros((), dtype), g0, g0), obs0)
    Ts_a = jnp.asarray(Ts, dtype)
    delay_ratio = jnp.asarray(impl.delay, dtype) / Ts_a
    if impl.fractional_delay:
        m_int = jnp.clip(jnp.floor(delay_ratio), 0, impl.delay_slots - 1).astype(jnp.int32)
        frac = delay_ratio - m_int.astype(dtype)
    else:
        m_int, frac = impl.delay_slots, None

    def period(carry, k):
        dyn, I, z, cost, hist, qm_prev, mon, sat_n, sat_any = carry
        q, qd, qc, qcd, _ = dyn
        kf = k.astype(dtype)
        tk = t0 + kf * Ts_a
        tend = jnp.minimum(t0 + (kf + 1) * Ts_a, jnp.asarray(t1, dtype))
        length = tend - tk
        qm, qdm = _measure(spec, base_key, k, qc, qcd, qm_prev, Ts_a)
        # 2.-4. error, law, force (Eqs. (17), (16), (8))
        M, M_inv, _, Qc = reference(problem, q, qd, tk)
        e, e_dot = qm - q, qdm - qd
        u, F, sat, dI, dz = command(controller, impl.anti_windup, spec, e, e_dot, I, z, M, M_inv, Qc, hist[0],
                                     Ts_a)
        I1, z1 = I + dI, z + dz
        cost1 = cost + length * jnp.abs(u)
        mon = _sample_monitor(mon, k, u, controller.adapted_gain(z1).astype(dtype))
        hist = jnp.concatenate([F[None], hist[:-1]])
        # 5. zero-order hold with the delay
        if impl.fractional_delay:
            first = jnp.minimum(frac * Ts_a, length)
            dyn, mon = _integrate(problem, tab, n_sub, tk, first, dyn, mon, hist[m_int + 1], rhs)
            dyn, mon = _integrate(problem, tab, n_sub, tk + first, length - first, dyn, mon, hist[m_int], rhs)
        else:
            dyn, mon = _integrate(problem, tab, n_sub, tk, length, dyn, mon, hist[m_int], rhs)
        sat_n = sat_n + sat.astype(dtype)
        sat_any = sat_any + jnp.any(sat).astype(dtype)
        new = (dyn, I1, z1, cost1, hist, qm, mon, sat_n, sat_any)
        # a run whose error has left the divergence bound stays where it was (finite, flagged with the
        # reason error_bound) instead of overflowing to NaN
        alive = jnp.all(carry[6].max_abs_error <= bound)
        out = jax.tree_util.tree_map(lambda a, b: jnp.where(alive, a, b), new, carry)
        return out, (out[6].u_prev if save_control else None)

    bound = error_bound(problem)
    carry0 = ((q0, qd0, qc0, qcd0, zeros), zeros, z0, zeros, hist0, qc0, mon0, zeros, jnp.zeros((), dtype))
    carry, u_samples = jax.lax.scan(period, carry0, jnp.arange(K))
    (q, qd, qc, qcd, ise), I, z, cost, _, _, mon, sat_n, sat_any = carry
    final = ClosedLoopState(q, qd, qc, qcd, I, z, cost, ise, mon)
    metrics = Metrics.from_state(problem, final, t1)
    verdict = check_divergence(problem, metrics, final, jnp.zeros((), jnp.int32))
    segments = 2 if impl.fractional_delay else 1
    steps = jnp.asarray(K * n_sub * segments)
    return SampledSimulationResult(
        metrics=metrics, final_state=final, trajectory=None, num_steps=steps, num_accepted_steps=steps,
        num_rejected_steps=jnp.zeros((), jnp.int32), status=verdict.status, diverged=verdict.diverged,
        divergence_reason=verdict.reason, saturation_fraction=sat_n / K, saturation_fraction_any=sat_any / K,
        num_samples=jnp.asarray(K), control_samples=u_samples)


def check_sampled_inputs(problem, controller, implementation, solver) -> Tableau:
    """Validate the inputs of the sampled loop; the explicit tableau of ``solver``."""
    if not isinstance(implementation, Implementation):
        raise ConfigError(f"implementation must be an smcjax Implementation, got {type(implementation).__name__}")
    controller.check_dimension(problem.n)
    implementation.check_dimension(problem.n)
    tab = tableau_of(solver)
    if tab is None:
        raise ConfigError(f"the sampled loop integrates each period with an explicit Runge-Kutta method; "
                          f"{type(solver).__name__} has no explicit tableau (use e.g. diffrax.Dopri5())")
    return tab


@eqx.filter_jit
def _simulate_sampled(problem, controller, implementation, draw_index, *, t1, dt, tab, save_control=False):
    return sampled_core(problem, controller, implementation, draw_index, t1=t1, dt=dt, tab=tab,
                        save_control=save_control)


def simulate_sampled(problem: TrackingProblem, controller: Controller, implementation: Implementation, *,
                     t1: float = 10.0, dt: float | None = 1e-4, solver=None,
                     draw_index: int = 0, save_control: bool = False) -> SampledSimulationResult:
    """One sampled-data closed loop (``simulate(..., implementation=...)`` calls this).

    ``dt``: the largest integration sub-step (``n_sub = ⌈Ts/dt⌉`` per period); ``solver``: an
    explicit diffrax solver whose tableau integrates each period (default Dormand–Prince 5);
    ``draw_index``: selects the noise stream (the draw's index in a batch); ``save_control``: keep
    u_k of every sample (``control_samples``).  Gains, parameters and the traced fields of
    ``implementation`` never recompile; ``t1``, ``dt``, Ts and the solver do.
    """
    tab = check_sampled_inputs(problem, controller, implementation, solver)
    return _simulate_sampled(problem, controller, implementation, jnp.asarray(draw_index, jnp.int32), t1=float(t1),
                             dt=None if dt is None else float(dt), tab=tab, save_control=bool(save_control))


__all__ = ["SampledSimulationResult", "check_sampled_inputs", "held_rhs", "sample_counts", "sampled_core",
           "simulate_sampled"]


# simulate(..., implementation=...) routes here (the package re-exports the function ``simulate``
# under the module's name, so the module is looked up in sys.modules)
sys.modules[SimulationResult.__module__]._SAMPLED_LOOP = simulate_sampled
