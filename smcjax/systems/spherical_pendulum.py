"""Spherical pendulum with air drag (Sect. 4.1, Eqs. (49)-(56)).

Cartesian coordinates q = (x, y, z) of the bob; the rod's tension is already in the
unconstrained acceleration of Eq. (49), so M = m I (Eq. (50)) and Q = m a.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from smcjax._validation import require
from smcjax.model.constraints import HolonomicConstraint
from smcjax.model.mechanics import MechanicalSystem

#: the rod length L of Sect. 4.1 (m)
LENGTH = 3.0


class SphericalPendulum(MechanicalSystem):
    """Bob of mass m on a massless rod of length L with quadratic drag (Eq. (49)).

    a = [0, 0, −g] + (g z − |v|²)/|r|² r − ½ C_D (S_ref/m) ρ₀ |v| v
    """

    m: Array = eqx.field(converter=jnp.asarray, default=5.0)
    g: Array = eqx.field(converter=jnp.asarray, default=9.0)
    cd: Array = eqx.field(converter=jnp.asarray, default=0.6)
    length: Array = eqx.field(converter=jnp.asarray, default=LENGTH)
    s_ref: Array = eqx.field(converter=jnp.asarray, default=0.01 * jnp.pi)
    rho0: Array = eqx.field(converter=jnp.asarray, default=1.2754)

    def __check_init__(self):
        for name in ("m", "length", "s_ref", "rho0"):
            require("SphericalPendulum", name, getattr(self, name), lambda v: v > 0, "> 0")
        require("SphericalPendulum", "cd", self.cd, lambda v: v >= 0, ">= 0")
        # any finite g: a reversed field (g < 0) is a mechanical system too; a controller designed
        # for the paper's g is warned about by the Γ check of Eq. (21) after the run
        require("SphericalPendulum", "g", self.g, lambda v: np.ones_like(v, bool), "any finite value (m/s²)")

    def mass_matrix(self, q, t):
        return self.m * jnp.eye(3, dtype=q.dtype)  # Eq. (50)

    def inverse_mass_matrix(self, q, t):
        return jnp.eye(3, dtype=q.dtype) / self.m

    def acceleration(self, q, qd, t):
        """Eq. (49) (the same form with actual parameters is Eq. (56))."""
        r2 = q @ q
        v2 = qd @ qd
        speed = jnp.sqrt(jnp.maximum(v2, jnp.finfo(q.dtype).tiny))
        speed = jnp.where(v2 > 0, speed, 0.0)
        gravity = jnp.array([0.0, 0.0, -1.0], dtype=q.dtype) * self.g
        tension = (self.g * q[2] - v2) / r2 * q
        drag = -0.5 * self.cd * self.s_ref / self.m * self.rho0 * speed * qd
        return gravity + tension + drag

    def forces(self, q, qd, t):
        return self.m * self.acceleration(q, qd, t)


class CircularOrbit(eqx.Module):
    """The requirements of Eq. (51): x² + y² = L²/4 and z = −(√3/2) L.

    Residuals e₁ = x² + y² − L²/4 and e₂ = z + (√3/2) L, as plotted in Fig. 3.
    """

    length: Array = eqx.field(converter=jnp.asarray, default=LENGTH)

    def __call__(self, q, t):
        L = self.length
        return jnp.stack([q[0] ** 2 + q[1] ** 2 - L**2 / 4, q[2] + jnp.sqrt(3.0) / 2 * L])


def orbit_constraint(length=LENGTH, alpha=6.0, beta=5.0) -> HolonomicConstraint:
    """Eq. (51) stabilised by Eq. (10) with the paper's α = 6, β = 5 (Eq. (53))."""
    return HolonomicConstraint(phi=CircularOrbit(length), alpha=alpha, beta=beta)


def initial_state(length=LENGTH):
    """Eq. (52): q₀ = (L/√2, L/2, −L/2) m, q̇₀ = (−√2, 2, 0) m/s."""
    L = length
    q0 = jnp.array([L / jnp.sqrt(2.0), L / 2, -L / 2])
    qd0 = jnp.array([-jnp.sqrt(2.0), 2.0, 0.0])
    return q0, qd0


NOMINAL = {"m": 5.0, "g": 9.0, "cd": 0.6}
ACTUAL = {"m": 6.0, "g": 9.81, "cd": 0.47}
