"""Explicit Runge–Kutta tableaus of diffrax solvers and diffrax's fixed step grid.

Shared by the step-stability guard (:mod:`smcjax.closedloop.stability`, which needs the
stability polynomial of the tableau) and the batched kernels (:mod:`smcjax.batch`).
"""

from __future__ import annotations

import dataclasses
import math

import diffrax
import numpy as np

from smcjax.errors import ConfigError


@dataclasses.dataclass(frozen=True)
class Tableau:
    """An explicit Butcher tableau (c, A strictly lower, b); ``fsal`` when A's last row is b."""

    name: str
    c: tuple[float, ...]  # nodes of stages 2..s
    a: tuple[tuple[float, ...], ...]  # rows of stages 2..s
    b: tuple[float, ...]
    fsal: bool

    @property
    def stages(self) -> int:
        return len(self.b)


def tableau_of(solver) -> Tableau | None:
    """The Butcher tableau of an explicit diffrax solver (``None`` if it has none).

    Supports every :class:`diffrax.AbstractERK` (Dopri5, Tsit5, Bosh3, Heun, Midpoint, Ralston,
    Dopri8, ...) and :class:`diffrax.Euler`.  Implicit or IMEX solvers return ``None``.
    """
    if solver is None:
        solver = diffrax.Dopri5()
    if type(solver) is diffrax.Euler:
        return Tableau("Euler", (), (), (1.0,), False)
    if not isinstance(solver, diffrax.AbstractERK):
        return None
    tab = solver.tableau
    if not isinstance(tab, diffrax.ButcherTableau):  # e.g. multi-tableau (IMEX) solvers
        return None
    if getattr(tab, "c1", 0.0) != 0.0:
        return None
    a = tuple(tuple(float(x) for x in row) for row in tab.a_lower)
    b = tuple(float(x) for x in tab.b_sol)
    fsal = bool(tab.fsal) and len(a) > 0 and np.allclose(a[-1], b[:-1], rtol=0, atol=0) \
        and b[-1] == 0.0
    return Tableau(type(solver).__name__, tuple(float(x) for x in tab.c), a, b, fsal)


def fixed_grid_steps(t0: float, t1: float, dt: float) -> int:
    """Number n = ⌊(t₁ − t₀ − 1e-10)/dt⌋ + 1 of steps of the fixed-step grid.

    The grid is uniform, t_k = t₀ + (t₁ − t₀)k/n with h = (t₁ − t₀)/n ≤ dt, in both the
    fixed-step kernel and :func:`~smcjax.closedloop.simulate.simulate` (which passes diffrax
    ``dt0 = h``); h = dt when dt divides t₁ − t₀ (up to the 1e-10 tolerance).
    """
    if not dt > 0:
        raise ConfigError(f"fixed-step integration needs dt > 0, got dt = {dt}")
    if not t1 > t0:
        raise ConfigError(f"need t1 > t0 = {t0}, got t1 = {t1}")
    return int(math.floor((t1 - t0 - 1e-10) / dt)) + 1


__all__ = ["Tableau", "fixed_grid_steps", "tableau_of"]
