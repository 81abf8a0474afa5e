"""One validated description of how a closed loop is integrated: horizon, step or tolerances, solver.

:class:`SolverSettings` is built and checked in one place and used by ``smcjax run``, ``sweep``,
``tune``, ``reproduce`` and the Python API (``simulate(problem, controller,
**settings.simulate_kwargs())``).  The rules:

* **fixed step**: ``dt`` without tolerances (the paper's Sect. 4.1 set-up, DP5 with h = 1e-4);
* **adaptive**: ``rtol`` *and* ``atol`` (the paper's Sect. 4.2 uses 1e-8 / 1e-12); a ``dt`` given
  with them is the *initial* step of the adaptive controller;
* only one of ``rtol``/``atol`` is an error naming the missing one; zero, negative or non-finite
  values are errors naming the option; nothing is silently replaced by a default;
* an implicit solver (Kvaerno) needs ``rtol``/``atol`` (its Newton tolerances), even with ``dt``;
* a fixed-step run of more than :data:`MAX_FIXED_STEPS` steps (``t1/dt``) is an error naming
  ``t1`` and ``dt`` (the ``smcjax`` command refuses far fewer, 1e9, unless ``--force``);
* :meth:`SolverSettings.resolve` fills what the user left out from a paper example's set-up, and
  only when the user gave *no* stepping option at all (``dt``, ``rtol``, ``atol``).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import diffrax

from smcjax.closedloop.tableau import fixed_grid_steps
from smcjax.errors import ConfigError

#: solver names accepted everywhere (lower case) -> diffrax class name
SOLVERS: dict[str, str] = {
    "dopri5": "Dopri5", "tsit5": "Tsit5", "dopri8": "Dopri8", "bosh3": "Bosh3", "heun": "Heun",
    "euler": "Euler", "kvaerno3": "Kvaerno3", "kvaerno5": "Kvaerno5",
}


#: the implicit ones (they need rtol/atol for their Newton iterations)
IMPLICIT_SOLVERS: frozenset[str] = frozenset({"kvaerno3", "kvaerno5"})
#: the most fixed steps t1/dt accepted anywhere (counters and t0 + k·dt stay exact in float64)
MAX_FIXED_STEPS: int = 10**15


def make_solver(name: str) -> diffrax.AbstractSolver:
    """A diffrax solver from its lower-case name (a clear error for an unknown one)."""
    key = str(name).lower()
    if key not in SOLVERS:
        raise ConfigError(f"unknown solver {name!r}; choose one of: {', '.join(SOLVERS)}")
    return getattr(diffrax, SOLVERS[key])()


def solver_name(solver: Any) -> str:
    """The lower-case name of a solver given by name or as a diffrax solver instance."""
    if isinstance(solver, str):
        make_solver(solver)  # validates
        return solver.lower()
    for key, cls in SOLVERS.items():
        if type(solver).__name__ == cls:
            return key
    raise ConfigError(f"solver: {type(solver).__name__} is not one of {', '.join(SOLVERS)}; pass it "
                      "to simulate(..., solver=...) directly for other diffrax solvers")


def _positive_finite(option: str, value) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ConfigError(f"{option} must be a number, got {value!r}") from None
    if not math.isfinite(v) or v <= 0:
        raise ConfigError(f"{option} must be finite and > 0, got {value!r}")
    return v


@dataclasses.dataclass(frozen=True)
class SolverSettings:
    """How to integrate: ``t1`` (s), fixed ``dt`` or adaptive ``rtol``/``atol``, solver, step cap.

    Validated on construction (every check names the option).  ``dt`` is the fixed step when no
    tolerances are given, else the adaptive controller's initial step (``None``: diffrax picks).
    """

    t1: float
    dt: float | None = None
    rtol: float | None = None
    atol: float | None = None
    solver: str = "dopri5"
    max_steps: int | None = None

    def __post_init__(self):
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731 (frozen dataclass)
        set_("t1", _positive_finite("t1", self.t1))
        if self.dt is not None:
            set_("dt", _positive_finite("dt", self.dt))
        if (self.rtol is None) != (self.atol is None):
            given, missing = ("rtol", "atol") if self.atol is None else ("atol", "rtol")
            raise ConfigError(f"{given} was given without {missing}: adaptive stepping needs both "
                              f"(or give neither and a fixed step dt)")
        if self.rtol is not None:
            set_("rtol", _positive_finite("rtol", self.rtol))
            set_("atol", _positive_finite("atol", self.atol))
        elif self.dt is None:
            raise ConfigError("give a fixed step dt, or rtol and atol for adaptive stepping")
        elif not self.t1 / self.dt <= MAX_FIXED_STEPS:  # t1/dt may overflow to inf
            raise ConfigError(f"t1/dt = {self.t1:g}/{self.dt:g} = {self.t1 / self.dt:.3g} fixed steps; at most "
                              f"{MAX_FIXED_STEPS:.0e} are supported: give a shorter t1 or a larger dt")
        set_("solver", solver_name(self.solver))
        if not self.adaptive and self.solver in IMPLICIT_SOLVERS:
            raise ConfigError(f"solver {self.solver} is implicit: its Newton iterations take their tolerances from "
                              "rtol and atol, so give both (dt then is the initial step) or choose an explicit "
                              "solver for a fixed dt")
        if self.max_steps is not None:
            if isinstance(self.max_steps, bool) or int(self.max_steps) != self.max_steps or self.max_steps < 1:
                raise ConfigError(f"max_steps must be a positive integer, got {self.max_steps!r}")
            set_("max_steps", int(self.max_steps))

    @property
    def adaptive(self) -> bool:
        """True for error-controlled steps (``rtol``/``atol`` given)."""
        return self.rtol is not None

    @property
    def fixed_steps(self) -> int | None:
        """Number of steps of a fixed-step run from t = 0 (``None`` when adaptive)."""
        return None if self.adaptive else fixed_grid_steps(0.0, self.t1, self.dt)

    def diffrax_solver(self) -> diffrax.AbstractSolver:
        return make_solver(self.solver)

    def simulate_kwargs(self) -> dict:
        """Keyword arguments of :func:`smcjax.closedloop.simulate.simulate` (and ``simulate_batch``)."""
        kw: dict[str, Any] = dict(t1=self.t1, dt=self.dt, solver=self.diffrax_solver())
        if self.adaptive:
            kw.update(rtol=self.rtol, atol=self.atol)
        if self.max_steps is not None:
            kw["max_steps"] = self.max_steps
        return kw

    def describe(self) -> str:
        """``"dopri5 dt=0.0001"`` or ``"dopri5 rtol=1e-08 atol=1e-12"``."""
        if self.adaptive:
            init = "" if self.dt is None else f" dt0={self.dt:g}"
            return f"{self.solver} rtol={self.rtol:g} atol={self.atol:g}{init}"
        return f"{self.solver} dt={self.dt:g}"

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def resolve(cls, example=None, *, t1=None, dt=None, rtol=None, atol=None, solver=None,
                max_steps=None) -> SolverSettings:
        """Settings from user options, the rest from ``example``'s set-up (``t1``, ``dt`` or tolerances).

        The example's stepping is used only when none of ``dt``/``rtol``/``atol`` is given, so a
        user's ``dt`` never inherits the example's tolerances and vice versa.
        """
        if t1 is None:
            if example is None:
                raise ConfigError("t1 is required (no example to take it from)")
            t1 = example.t1
        if dt is None and rtol is None and atol is None and example is not None:
            dt, rtol, atol = example.dt, example.rtol, example.atol
        return cls(t1=t1, dt=dt, rtol=rtol, atol=atol,
                   solver="dopri5" if solver is None else solver, max_steps=max_steps)


__all__ = ["IMPLICIT_SOLVERS", "MAX_FIXED_STEPS", "SOLVERS", "SolverSettings", "make_solver", "solver_name"]
