"""Registry of the paper's examples: parameters, initial states, solver set-ups and gains."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping

from smcjax.errors import ConfigError
from smcjax.model.problem import TrackingProblem
from smcjax.systems import spherical_pendulum as sp
from smcjax.systems import triple_pendulum as tp


@dataclasses.dataclass(frozen=True)
class PaperExample:
    """One of the paper's examples (a CLI ``SYSTEM``)."""

    name: str
    section: str
    coordinates: tuple[str, ...]
    unit: str  # of the generalised coordinates
    nominal_params: Mapping[str, float]
    actual_params: Mapping[str, float]  # the paper's single "actual" draw
    default_controller: str
    gains: Mapping[str, Mapping[str, float]]  # controller name -> gains
    gains_source: Mapping[str, str]  # controller name -> where the gains come from
    t1: float
    dt: float | None  # fixed step; None = adaptive
    rtol: float | None
    atol: float | None
    _build: Callable[[Mapping[str, float], Mapping[str, float]], TrackingProblem]

    @property
    def actual_keys(self) -> tuple[str, ...]:
        return tuple(self.actual_params)

    def problem(self, actual: Mapping[str, float] | None = None,
                nominal: Mapping[str, float] | None = None) -> TrackingProblem:
        """The tracking problem with the paper's actual parameters, overridden by ``actual``."""
        for label, given in (("actual", actual), ("nominal", nominal)):
            unknown = sorted(set(given or {}) - set(self.actual_keys))
            if unknown:
                raise ConfigError(
                    f"{self.name}: unknown {label} parameter(s) {', '.join(unknown)}; "
                    f"allowed: {', '.join(self.actual_keys)}"
                )
        act = {**self.actual_params, **(actual or {})}
        nom = {**self.nominal_params, **(nominal or {})}
        return self._build(nom, act)


def _build_spherical(nom, act) -> TrackingProblem:
    q0, qd0 = sp.initial_state()
    return TrackingProblem(
        nominal=sp.SphericalPendulum(**nom),
        actual=sp.SphericalPendulum(**act),
        constraint=sp.orbit_constraint(),
        q0=q0,
        qd0=qd0,
        size=sp.LENGTH,  # Cartesian coordinates of a bob on a rod of length L (divergence bound)
    )


def _build_triple(nom, act) -> TrackingProblem:
    q0, qd0 = tp.initial_state()
    return TrackingProblem(
        nominal=tp.TriplePendulum(**nom),
        actual=tp.TriplePendulum(**act),
        constraint=tp.energy_constraint(g=nom["g"]),
        q0=q0,
        qd0=qd0,
        size=math.pi,  # angles (divergence bound)
    )


_SPH_SMC = {"b": 10.0, "k": 5.0, "gamma": 2.0, "mu_min": 0.1, "mu_max": 0.3}
_TRI_SMC = {"b": 10.0, "k": 10.0, "gamma": 40.0, "mu_min": 0.05, "mu_max": 0.3}

SPHERICAL = PaperExample(
    name="spherical-pendulum",
    section="4.1",
    coordinates=("x", "y", "z"),
    unit="m",
    nominal_params=sp.NOMINAL,
    actual_params=sp.ACTUAL,
    default_controller="diag-smc",
    gains={
        "none": {},
        "pid": {"kp": -1200.0, "ki": -3000.0, "kd": -45.0},
        "sign-smc": dict(_SPH_SMC),
        "diag-smc": {**_SPH_SMC, "eps": 1e-3, "eta": 0.0},
        "matrix-smc": {"b": 10.0, "k": 5.0, "gamma": 2.0, "eps": 1e-3, "lambda_max": 10.0, "eta": 0.0},
        "boundary-layer-smc": {**_SPH_SMC, "eps": 1e-3},
        "super-twisting": dict(_SPH_SMC),
        # issue 23: started ten times below the paper's Γ = 2 (λ_M Γ = 20); Γ_max keeps DP5 stable at h = 1e-4
        "adaptive-diag-smc": {"b": 10.0, "k": 5.0, "eps": 1e-3, "mu_min": 0.1, "mu_max": 0.3, "eta": 0.0,
                              "gamma0": 0.2, "adapt_rate": 1e4, "gamma_max": 10.0},
        "adaptive-matrix-smc": {"b": 10.0, "k": 5.0, "eps": 1e-3, "eta": 0.0,
                                "gamma0": 2.0, "adapt_rate": 1e5, "gamma_max": 100.0},
    },
    gains_source={
        "adaptive-diag-smc": "smcjax choice (paper's B, K, ε, μ bounds; Γ̂(0) = Γ/10)",
        "adaptive-matrix-smc": "smcjax choice (paper's B, K, ε; Γ̂(0) = λ_M Γ/10 of matrix-smc)",
        "pid": "paper (Sect. 4.1)", "sign-smc": "paper (Sect. 4.1)", "diag-smc": "paper (Sect. 4.1)",
        "matrix-smc": "smcjax choice (λ_M = 10 > ‖M_a‖₂ = 6)",
        "boundary-layer-smc": "smcjax choice (sign-smc gains, ε = 1e-3)",
        "super-twisting": "smcjax choice (sign-smc bounds, Levant gains)",
    },
    t1=10.0,
    dt=1e-4,
    rtol=None,
    atol=None,
    _build=_build_spherical,
)

TRIPLE = PaperExample(
    name="triple-pendulum",
    section="4.2",
    coordinates=("theta1", "theta2", "theta3"),
    unit="rad",
    nominal_params=tp.NOMINAL,
    actual_params=tp.ACTUAL,
    default_controller="matrix-smc",
    gains={
        "none": {},
        "pid": {"kp": -1200.0, "ki": -3000.0, "kd": -45.0},
        "sign-smc": dict(_TRI_SMC),
        "diag-smc": {**_TRI_SMC, "eps": 1e-2, "eta": 50.0},
        "matrix-smc": {"b": 10.0, "k": 10.0, "gamma": 40.0, "eps": 1e-2, "lambda_max": 30.0, "eta": 50.0},
        "boundary-layer-smc": {**_TRI_SMC, "eps": 1e-2},
        "super-twisting": dict(_TRI_SMC),
        "adaptive-diag-smc": {"b": 10.0, "k": 10.0, "eps": 1e-2, "mu_min": 0.05, "mu_max": 0.3, "eta": 50.0,
                              "gamma0": 4.0, "adapt_rate": 1e4, "gamma_max": 400.0},
        # band 0.005: the paper's ε = 1e-2 is wide for this loop (‖s‖∞ ≤ 5e-4 = 0.05 ε at λ_M Γ = 120), so the
        # class default band 0.5 never lets Γ̂ grow; 64 draws × 1 s: q99 max|e| 1.18e-5 against 5.26e-5 of
        # matrix-smc at Γ = 4 (band 0.5: 6.34e-5, Γ̂ only decays), the same ΔE and total variation
        "adaptive-matrix-smc": {"b": 10.0, "k": 10.0, "eps": 1e-2, "eta": 50.0,
                                "gamma0": 120.0, "adapt_rate": 1e7, "gamma_max": 12000.0, "band": 0.005},
    },
    gains_source={
        "adaptive-diag-smc": "smcjax choice (diag-smc's B, K, ε, μ, η; Γ̂(0) = Γ/10)",
        "adaptive-matrix-smc": "smcjax choice (paper's B, K, ε, η; Γ̂(0) = λ_M Γ/10; band 0.005 ε, κ = 1e7)",
        "matrix-smc": "paper (Sect. 4.2)",
        "pid": "smcjax choice (spherical-pendulum PID gains)",
        "sign-smc": "smcjax choice (paper's Γ, B, K; μ bounds bracket 1/diag(M_a))",
        "diag-smc": "smcjax choice (applies Eq. (34) to diag(M); no guarantee for a full M)",
        "boundary-layer-smc": "smcjax choice",
        "super-twisting": "smcjax choice",
    },
    t1=10.0,
    dt=None,
    rtol=1e-8,
    atol=1e-12,
    _build=_build_triple,
)

PAPER_EXAMPLES: dict[str, PaperExample] = {ex.name: ex for ex in (SPHERICAL, TRIPLE)}


def get_example(name: str) -> PaperExample:
    """Look up a paper example by its CLI name."""
    try:
        return PAPER_EXAMPLES[name]
    except KeyError:
        raise ConfigError(
            f"unknown system {name!r}; choose one of: {', '.join(PAPER_EXAMPLES)}"
        ) from None
