"""Layer 1 — the mechanics: M(q, t), Q(q, q̇, t), requirements φ → (A, b), the FECM force Q^c.

Imports nothing of smcjax above it (only :mod:`smcjax.errors` and :mod:`smcjax._validation`).
"""

from smcjax.model.constraints import Constraint as Constraint
from smcjax.model.constraints import ConstraintSet as ConstraintSet
from smcjax.model.constraints import HolonomicConstraint as HolonomicConstraint
from smcjax.model.constraints import NonholonomicConstraint as NonholonomicConstraint
from smcjax.model.fecm import constrained_acceleration as constrained_acceleration
from smcjax.model.fecm import constraint_force as constraint_force
from smcjax.model.fecm import reference_control_force as reference_control_force
from smcjax.model.mechanics import LagrangianSystem as LagrangianSystem
from smcjax.model.mechanics import MechanicalSystem as MechanicalSystem
from smcjax.model.problem import TrackingProblem as TrackingProblem
