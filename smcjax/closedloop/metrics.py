"""Scalar performance measures of one closed-loop run (the keys of ``smcjax run --json``)."""

from __future__ import annotations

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
        )

    def all_finite(self) -> Array:
        """True when every metric is finite (False flags a diverged run)."""
        leaves = jax.tree_util.tree_leaves(self)
        return jnp.all(jnp.stack([jnp.all(jnp.isfinite(x)) for x in leaves]))

    def to_dict(self) -> dict:
        """Plain Python lists/floats (for JSON); works on unbatched and batched metrics."""
        return {k: np.asarray(getattr(self, k)).tolist() for k in METRIC_INFO}
