"""Scalar performance measures of one closed-loop run (the keys of ``smcjax run --json``), and
the check of the design assumptions a finished run was meant to satisfy."""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

#: Metric name -> (unit description, per-coordinate?).  Units depend on the system's coordinates.
METRIC_INFO: dict[str, tuple[str, bool]] = {
    "max_abs_error": ("max_t |e_i| (coordinate units)", True),
    "max_abs_error_rate": ("max_t |ė_i| (coordinate units / s)", True),
    "control_cost": ("ΔE_i = ∫|u_i| dt, Eq. (58) (coordinate units / s)", True),
    "max_abs_control": ("max_t |u_i| (coordinate units / s²)", True),
    "total_variation": ("Σ_k |u_i(t_k+1) − u_i(t_k)| over solver steps (coordinate units / s²)", True),
    "integral_squared_error": ("∫ e_i² dt (coordinate units² s)", True),
    "final_abs_error": ("|e_i(t1)| (coordinate units)", True),
    "max_uncertainty_inf_norm": ("max_t ‖δq̈‖∞, Eq. (20): the Γ estimate of Fig. 7", False),
    "final_constraint_residual": ("φ_j(q(t1), q̇(t1), t1), nominal system, one per constraint", False),
    "adapted_gain_max": ("max_t Γ̂(t), the adapted gain on s of the adaptive SMCs (Γ, λ_M Γ fixed: the bound; "
                         "0: none)", False),
    "adapted_gain_final": ("Γ̂(t1) (as adapted_gain_max)", False),
}


class Metrics(eqx.Module):
    """Per-run metrics; each field is per generalised coordinate unless noted."""

    max_abs_error: Array
    max_abs_error_rate: Array
    control_cost: Array
    max_abs_control: Array
    total_variation: Array
    integral_squared_error: Array
    final_abs_error: Array
    max_uncertainty_inf_norm: Array  # scalar
    final_constraint_residual: Array  # one per constraint
    adapted_gain_max: Array  # scalar: max_t Γ̂(t) (Controller.adapted_gain)
    adapted_gain_final: Array  # scalar: Γ̂(t1)

    @classmethod
    def from_state(cls, problem, y, t1) -> Metrics:
        """Read the metrics off the final closed-loop state ``y`` at ``t1``."""
        mon = y.monitors
        return cls(
            max_abs_error=mon.max_abs_error,
            max_abs_error_rate=mon.max_abs_error_rate,
            control_cost=y.control_cost,
            max_abs_control=mon.max_abs_control,
            total_variation=mon.total_variation,
            integral_squared_error=y.ise,
            final_abs_error=jnp.abs(y.qc - y.q),
            max_uncertainty_inf_norm=mon.max_uncertainty_inf_norm,
            final_constraint_residual=problem.constraint.residual(y.q, y.qd, t1),
            adapted_gain_max=mon.adapted_gain_max,
            adapted_gain_final=mon.adapted_gain_last,
        )

    def all_finite(self) -> Array:
        """True when every metric is finite (False flags a diverged run)."""
        leaves = jax.tree_util.tree_leaves(self)
        return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves]))

    def to_dict(self) -> dict:
        """Plain Python lists/floats (for JSON); works on unbatched and batched metrics."""
        return {k: np.asarray(getattr(self, k)).tolist() for k in METRIC_INFO}


class AssumptionCheck(NamedTuple):
    """One design assumption of the controller, checked on a finished run."""

    name: str  # "uncertainty_bound", "mass_bounds", "mass_norm_bound"
    equation: str  # where the paper states it
    held: bool
    detail: str  # the numbers, for people


def _actual_mass_matrices(problem, final_state, t1) -> list[np.ndarray]:
    """M_a at the actual state at t₀ and at t₁ (the only actual states a run keeps)."""
    qc0 = problem.actual_initial_state()[0]
    return [np.asarray(problem.actual.mass_matrix(qc0, problem.t0)),
            np.asarray(problem.actual.mass_matrix(final_state.qc, t1))]


def design_assumptions(problem, controller, metrics: Metrics, final_state, t1: float) -> list[AssumptionCheck]:
    """The paper's assumptions behind ``controller``'s guarantee, checked on one concrete run.

    * every controller with a gain Γ: max_t ‖δq̈(t)‖∞ < Γ over the accepted steps (Eq. (21));
    * gains μ_m, μ_M (the diagonal SMCs): μ_m < 1/μ_i < μ_M with μ_i = (M_a)_ii (Eq. (29)) and
      M_a diagonal (Eq. (27)), at the actual state at t₀ and t₁;
    * gain λ_M (the matrix SMC): ‖M_a‖₂ < λ_M (Eq. (41)) at t₀ and t₁.

    PID and u = 0 have none (an empty list).  Host-side: concrete, unbatched results only.
    """
    out: list[AssumptionCheck] = []
    gamma = getattr(controller, "gamma", None)
    if gamma is not None:
        peak, g = float(metrics.max_uncertainty_inf_norm), float(np.min(np.asarray(gamma)))
        out.append(AssumptionCheck("uncertainty_bound", "Eq. (21)", bool(peak < g),
                                   f"max‖δq̈‖∞ = {peak:.4g} {'<' if peak < g else '>='} Γ = {g:.4g}"))
    mu_min, mu_max = getattr(controller, "mu_min", None), getattr(controller, "mu_max", None)
    lam = getattr(controller, "lambda_max", None)
    if (mu_min is None or mu_max is None) and lam is None:
        return out
    mats = _actual_mass_matrices(problem, final_state, t1)
    if mu_min is not None and mu_max is not None:
        inv = np.stack([1.0 / np.diagonal(M) for M in mats])  # (2, n): t0, t1
        lo, hi = np.asarray(mu_min, float), np.asarray(mu_max, float)  # scalars or per coordinate
        off = max(float(np.max(np.abs(M - np.diag(np.diagonal(M))))) / float(np.max(np.abs(np.diagonal(M))))
                  for M in mats)
        held = bool(np.all((lo < inv) & (inv < hi)) and off <= 1e-12)
        out.append(AssumptionCheck("mass_bounds", "Eqs. (27), (29)", held,
                                   f"1/μ_i in [{inv.min():.4g}, {inv.max():.4g}] against μ_m = {lo.tolist()}, "
                                   f"μ_M = {hi.tolist()}; max |M_a,ij (i≠j)|/max|M_a,ii| = {off:.2g}"))
    if lam is not None:
        norm2 = max(float(np.linalg.norm(M, 2)) for M in mats)
        lam_v = float(np.min(np.asarray(lam)))
        out.append(AssumptionCheck("mass_norm_bound", "Eq. (41)", bool(norm2 < lam_v),
                                   f"‖M_a‖₂ = {norm2:.4g} {'<' if norm2 < lam_v else '>='} λ_M = {lam_v:.4g}"))
    return out
