"""Planar triple pendulum with the energy constraint E₁ = 0 (Sect. 4.2, Eqs. (59)-(66)).

q = (θ₁, θ₂, θ₃) measured from the downward vertical; the mass matrix (Eq. (60)) is full.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from smcjax._validation import require
from smcjax.model.constraints import NonholonomicConstraint
from smcjax.model.mechanics import MechanicalSystem


def _field(default):
    return eqx.field(converter=jnp.asarray, default=default)


class TriplePendulum(MechanicalSystem):
    """Three point masses on massless rods (Eqs. (59)-(61))."""

    m1: Array = _field(1.0)
    m2: Array = _field(2.0)
    m3: Array = _field(3.0)
    g: Array = _field(9.81)
    l1: Array = _field(1.0)
    l2: Array = _field(1.5)
    l3: Array = _field(2.0)

    def __check_init__(self):
        for name in ("m1", "m2", "m3", "l1", "l2", "l3"):
            require("TriplePendulum", name, getattr(self, name), lambda v: v > 0, "> 0")
        # any finite g (g < 0 reverses gravity; the Γ check of Eq. (21) warns after the run)
        require("TriplePendulum", "g", self.g, lambda v: np.ones_like(v, bool), "any finite value (m/s²)")

    def mass_matrix(self, q, t):
        """Eq. (60)."""
        m1, m2, m3, L1, L2, L3 = self.m1, self.m2, self.m3, self.l1, self.l2, self.l3
        c12, c13, c23 = jnp.cos(q[0] - q[1]), jnp.cos(q[0] - q[2]), jnp.cos(q[1] - q[2])
        M11 = (m1 + m2 + m3) * L1**2
        M12 = (m2 + m3) * L1 * L2 * c12
        M13 = m3 * L1 * L3 * c13
        M22 = (m2 + m3) * L2**2
        M23 = m3 * L2 * L3 * c23
        M33 = m3 * L3**2 * jnp.ones_like(c12)
        return jnp.stack(
            [jnp.stack([M11 * jnp.ones_like(c12), M12, M13]),
             jnp.stack([M12, M22 * jnp.ones_like(c12), M23]),
             jnp.stack([M13, M23, M33])]
        )

    def forces(self, q, qd, t):
        """Eq. (61)."""
        m1, m2, m3, L1, L2, L3, g = self.m1, self.m2, self.m3, self.l1, self.l2, self.l3, self.g
        s12, s13, s23 = jnp.sin(q[0] - q[1]), jnp.sin(q[0] - q[2]), jnp.sin(q[1] - q[2])
        w1, w2, w3 = qd[0] ** 2, qd[1] ** 2, qd[2] ** 2
        Q1 = (-(m2 + m3) * L1 * L2 * w2 * s12 - m3 * L1 * L3 * w3 * s13
              - (m1 + m2 + m3) * g * L1 * jnp.sin(q[0]))
        Q2 = ((m2 + m3) * L1 * L2 * w1 * s12 - m3 * L2 * L3 * w3 * s23
              - (m2 + m3) * g * L2 * jnp.sin(q[1]))
        Q3 = m3 * L1 * L3 * w1 * s13 + m3 * L2 * L3 * w2 * s23 - m3 * g * L3 * jnp.sin(q[2])
        return jnp.stack([Q1, Q2, Q3])


def lagrangian(q, qd, t, p):
    """L = T − V of the triple pendulum (datum OX, y up), for the autodiff cross-check."""
    lengths = jnp.stack([p["l1"], p["l2"], p["l3"]])
    y = -jnp.cumsum(lengths * jnp.cos(q))  # heights of the masses
    xd = jnp.cumsum(lengths * jnp.cos(q) * qd)
    yd = jnp.cumsum(lengths * jnp.sin(q) * qd)
    m = jnp.stack([p["m1"], p["m2"], p["m3"]])
    return 0.5 * jnp.sum(m * (xd**2 + yd**2)) - p["g"] * jnp.sum(m * y)


class MassOneEnergy(eqx.Module):
    """E₁/m₁ = ½ L₁² θ̇₁² − g L₁ cos θ₁ (Eq. (62) per unit mass).

    Dividing Eq. (62) by m₁ gives exactly the paper's A = [L₁² θ̇₁, 0, 0] of Eq. (64) (and leaves
    Q^c of Eq. (8) unchanged, which is invariant to scaling a constraint row).  The constraint is
    part of the nominal design, so g is the nominal 9.81 m/s².
    """

    l1: Array = _field(1.0)
    g: Array = _field(9.81)

    def __call__(self, q, qd, t):
        return jnp.stack([0.5 * self.l1**2 * qd[0] ** 2 - self.g * self.l1 * jnp.cos(q[0])])


def energy_gain(q, qd, t, A):
    """α = 0.1 ‖A‖₂² (Sect. 4.2); for the single-row A of Eq. (64), ‖A‖₂² = Σ A²."""
    return 0.1 * jnp.sum(A**2)


def energy_constraint(l1=1.0, g=9.81) -> NonholonomicConstraint:
    """Ė₁ + α E₁ = 0 (Eq. (63)) with α = 0.1‖A‖₂²."""
    return NonholonomicConstraint(phi=MassOneEnergy(l1, g), alpha=energy_gain)


def initial_state():
    """θ(0) = (1, 0, 0) rad, θ̇(0) = (0.01, 0, 0) rad/s (Sect. 4.2)."""
    return jnp.array([1.0, 0.0, 0.0]), jnp.array([0.01, 0.0, 0.0])


NOMINAL = {"m1": 1.0, "m2": 2.0, "m3": 3.0, "g": 9.81}
ACTUAL = {"m1": 1.1, "m2": 1.8, "m3": 3.3, "g": 10.3}
