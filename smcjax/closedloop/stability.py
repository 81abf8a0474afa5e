"""Step-stability guard: the fastest closed-loop rate against the solver's stability region.

The continuous sliding-mode controllers are PID controllers with very high gains (Eqs. (38)-(39)
and (47)-(48)), so the closed loop is stiff.  Linearising the error dynamics of Eq. (19),

    ë = δq̈ + M_a⁻¹ M u,      u ≈ N_P e + N_I ∫e + N_D ė   (the controller's Jacobian at e = 0),

and treating δq̈ (Eq. (20)) as a slow disturbance, the error state x = (∫e, e, ė) obeys
ẋ = A x with

    A = [[0, I, 0], [0, 0, I], [F_I, F_P, F_D]],   F_X = M_a⁻¹(q_c) M(q) N_X.

For the diagonal SMC of Eq. (38) (M = diag(m_i), M_a = diag(μ_i)) this is, per coordinate,
ë_i = (1/μ_i)(G_Pi e_i + G_Ii ∫e_i + G_Di ė_i) with the gains of Eq. (39); its characteristic
polynomial λ³ − (G_D/μ_i) λ² − (G_P/μ_i) λ − G_I/μ_i has one fast root

    λ_fast ≈ G_Di/μ_i = −(Γ/(ε μ_m) + η + b_i/D_i)/μ_i      (≈ ṡ_i = −(Γ/(ε μ_m μ_i)) s_i)

and two slow roots near those of λ² + b_i λ + k_i (the sliding surface, Eq. (24)).  With the
paper's spherical pendulum (μ_i = m_a = 6 kg, b = 10, ε = 1e-3, μ_m = 0.1, D = μ_m) that is
≈ −3.35e3 /s for Γ = 2 and ≈ −3.34e4 /s for Γ = 20 (or μ_m = 0.01): h λ ≈ −3.3 at h = 1e-4,
Dormand–Prince's real-axis edge.  For the matrix SMC of Eq. (47), F_D = −ρ M_a⁻¹ with
ρ = λ_M Γ/ε + η at s = 0 (Eq. (48)), so the fast rates are ρ times the eigenvalues of M_a⁻¹.

The worst case is taken over the corners of a box of actual parameters (``bounds``) and over a
set of configurations (default: the initial one); D_i of Eq. (35) is taken as μ_m (its value
at s = 0, the larger gain).  Controllers with a discontinuous or non-Lipschitz switching term
(sign SMC Eq. (30), super-twisting) have no linear rate: their report says so and is neither
stable nor unstable (``stable is None``).

An explicit Runge–Kutta method with Butcher tableau (A, b) applied to y' = λ y multiplies y by
R(hλ) = 1 + Σ_k (hλ)^k bᵀ A^{k−1} 1 per step; a step is stable when |R(hλ_j)| ≤ 1 for every
eigenvalue λ_j.  Dormand–Prince 5 has R(z) = Σ_{k≤5} z^k/k! + z⁶/600 with real-axis limit
≈ −3.307; classical RK4 has ≈ −2.785.  Implicit solvers (Kvaerno, KenCarp) are A-stable and are
not checked.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import warnings
from collections.abc import Mapping

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from smcjax._validation import is_concrete
from smcjax.closedloop.tableau import tableau_of
from smcjax.control.controllers import CONTROLLERS, BoundaryLayerSMC, SignSMC, SuperTwistingSMC
from smcjax.errors import ConfigError

#: a suggested step is this fraction of the largest stable one
SAFETY = 0.8
#: |R(hλ)| may exceed 1 by this much (round-off on the boundary) and still count as stable
_TOL = 1e-9


class StepStabilityWarning(UserWarning):
    """A fixed explicit step lies outside the solver's stability region for the closed loop."""


# ---------------------------------------------------------------------------------------------
# the solver side: the stability polynomial of an explicit Runge-Kutta tableau


def _full_matrix(tab) -> tuple[np.ndarray, np.ndarray]:
    s = tab.stages
    A = np.zeros((s, s))
    for i, row in enumerate(tab.a, start=1):
        A[i, : len(row)] = row
    return A, np.asarray(tab.b, dtype=float)


def _tableau(solver):
    if solver is not None and hasattr(solver, "stages") and hasattr(solver, "a"):
        return solver  # already a smcjax.closedloop.tableau.Tableau
    return tableau_of(solver)


def stability_polynomial(solver=None) -> np.ndarray:
    """Coefficients (ascending powers) of R(z) = 1 + Σ_{k=1}^{s} z^k bᵀA^{k−1}1 of an explicit RK.

    ``solver``: an explicit diffrax solver (default Dopri5) or a :class:`smcjax.closedloop.tableau.Tableau`.
    Raises ``ValueError`` for a solver without an explicit Butcher tableau (implicit, IMEX).
    """
    tab = _tableau(solver)
    if tab is None:
        raise ConfigError(
            f"stability_polynomial: {type(solver).__name__} has no explicit Butcher tableau "
            "(implicit and IMEX solvers are A-stable in their implicit part)"
        )
    A, b = _full_matrix(tab)
    coeffs = [1.0]
    v = np.ones(tab.stages)
    for _ in range(tab.stages):
        coeffs.append(float(b @ v))
        v = A @ v
    c = np.asarray(coeffs)
    nz = np.nonzero(np.abs(c) > 1e-14)[0]
    return c[: nz[-1] + 1]


def amplification(coeffs: np.ndarray, z) -> np.ndarray:
    """|R(z)| for the polynomial ``coeffs`` (ascending powers) at complex z."""
    return np.abs(np.polynomial.polynomial.polyval(np.asarray(z, dtype=complex), coeffs))


def _first_exit(f, hi: float, n: int = 4000) -> float:
    """The smallest x in (0, hi] where f(x) > 1 + tol (bisected), or ``inf`` if none."""
    xs = np.linspace(0.0, hi, n + 1)[1:]
    vals = f(xs)
    bad = np.nonzero(vals > 1.0 + _TOL)[0]
    if bad.size == 0:
        return math.inf
    i = bad[0]
    lo, up = (xs[i - 1] if i > 0 else 0.0), xs[i]
    for _ in range(80):
        mid = 0.5 * (lo + up)
        if f(np.array([mid]))[0] > 1.0 + _TOL:
            up = mid
        else:
            lo = mid
    return lo


def real_stability_limit(solver=None) -> float:
    """The negative real z where the interval [z, 0] leaves |R(z)| ≤ 1 (DP5 ≈ −3.307, RK4 ≈ −2.785)."""
    c = stability_polynomial(solver)
    s = len(c) - 1
    x = _first_exit(lambda xs: amplification(c, -xs), 2.0 * s * s + 2.0)
    if not math.isfinite(x):
        raise ConfigError("real_stability_limit: |R(z)| <= 1 on the whole scanned negative axis")
    return -x


def dp5_real_stability_limit() -> float:
    """The negative real z where |R(z)| = 1 for Dormand–Prince 5 (≈ −3.307)."""
    return real_stability_limit(diffrax.Dopri5())


def max_stable_step(eigenvalues, solver=None) -> float:
    """The largest h with |R(h' λ_j)| ≤ 1 for all h' ∈ (0, h] and every eigenvalue λ_j (``inf`` if none binds)."""
    c = stability_polynomial(solver)
    lam = np.asarray(eigenvalues, dtype=complex).ravel()
    lam = lam[np.abs(lam) > 0]
    if lam.size == 0:
        return math.inf
    if np.any(lam.real > 0):
        # growing modes are unstable for the ODE itself; only the decaying ones constrain h
        lam = lam[lam.real <= 0]
        if lam.size == 0:
            return math.inf
    # along one ray from the origin the largest |λ| leaves the region first: keep one per ray
    ang = np.round(np.angle(lam), 6)
    keep = {}
    for a, v in zip(ang.tolist(), lam.tolist(), strict=True):
        if a not in keep or abs(v) > abs(keep[a]):
            keep[a] = v
    lam = np.asarray(list(keep.values()), dtype=complex)
    scale = float(np.max(np.abs(lam)))
    s = len(c) - 1

    def f(hs):
        return np.max(amplification(c, np.outer(hs / scale, lam)), axis=1)

    x = _first_exit(f, 2.0 * s * s + 2.0)
    return x / scale if math.isfinite(x) else math.inf


# ---------------------------------------------------------------------------------------------
# the closed-loop side: linearised error dynamics of Eq. (19) under each controller


def _no_linear_rate(controller) -> str | None:
    if isinstance(controller, SignSMC) and not isinstance(controller, BoundaryLayerSMC):
        return ("sign-smc (Eq. (30)) switches with sgn(s): no linear rate exists, a fixed step "
                "gives chattering of amplitude ~ h K_i (Eq. (31)) at any step size")
    if isinstance(controller, SuperTwistingSMC):
        return ("super-twisting uses sqrt|s| sgn(s) (infinite slope at s = 0): no linear rate "
                "bound exists")
    return None


def _feedback_jacobians(controller, M, M_inv):
    """(N_P, N_I, N_D) = ∂u/∂(e, ∫e, ė) at e = ė = ∫e = 0 for one (n, n) mass matrix (JAX arrays)."""
    n = M.shape[-1]
    z = controller.linearisation_state(n).astype(M.dtype)  # adaptive SMCs: at Γ̂ = Γ_max, the stiffest
    zero = jnp.zeros(n, M.dtype)

    def u_of(e, ie, ed):
        return controller(e, ed, ie, M, M_inv, z)[0]

    return jax.jacfwd(u_of, argnums=(0, 1, 2))(zero, zero, zero)


def acceleration_gains(controller, M, M_inv) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N_P, N_I, N_D) = ∂u/∂(e, ∫e, ė) at e = ė = ∫e = 0 (so u ≈ N_P e + N_I ∫e + N_D ė).

    For Eq. (38) these are diag(G_P/m), diag(G_I/m), diag(G_D/m) with the gains of Eq. (39)
    (D_i = μ_m at s = 0); for Eq. (47) they are M⁻¹ G_P, M⁻¹ G_I, M⁻¹ G_D with Eq. (48).
    ``M``, ``M_inv`` may carry leading batch axes (one set of gains per configuration).
    """
    M = jnp.asarray(M)
    M_inv = jnp.asarray(M_inv)

    def f(Mi, Mi_inv):
        return _feedback_jacobians(controller, Mi, Mi_inv)

    for _ in range(M.ndim - 2):
        f = jax.vmap(f)
    jp, ji, jd = f(M, M_inv)
    return np.asarray(jp), np.asarray(ji), np.asarray(jd)


def error_dynamics_matrix(controller, M, M_inv, Ma_inv) -> np.ndarray:
    """A of ẋ = A x, x = (∫e, e, ė): the linearisation of Eq. (19) with δq̈ frozen.

    Leading batch axes of ``M``/``M_inv``/``Ma_inv`` broadcast (one A per configuration).
    """
    NP, NI, ND = acceleration_gains(controller, M, M_inv)
    G = np.asarray(Ma_inv) @ np.asarray(M)
    n = G.shape[-1]
    batch = np.broadcast_shapes(G.shape[:-2], NP.shape[:-2])
    Z = np.zeros(batch + (n, n))
    I = np.broadcast_to(np.eye(n), batch + (n, n))
    rows = [np.concatenate([Z, I, Z], -1), np.concatenate([Z, Z, I], -1),
            np.concatenate([np.broadcast_to(G @ X, batch + (n, n)) for X in (NI, NP, ND)], -1)]
    return np.concatenate(rows, -2)


#: ``configurations="angles"`` samples this many configurations uniformly on [−π, π)ⁿ
N_ANGLE_SAMPLES = 256


def _corners(bounds: Mapping[str, tuple[float, float]] | None) -> list[dict[str, float]]:
    if not bounds:
        return [{}]
    names = list(bounds)
    for k in names:
        lo, hi = bounds[k]
        if not (np.isfinite(lo) and np.isfinite(hi) and lo <= hi):
            raise ConfigError(f"bounds[{k!r}] must be a finite (low, high) pair with low <= high, "
                             f"got {bounds[k]!r}")
    vals = [sorted({float(bounds[k][0]), float(bounds[k][1])}) for k in names]
    return [dict(zip(names, combo, strict=True)) for combo in itertools.product(*vals)]


def _with_params(system, params: Mapping[str, float]):
    """``system`` with ``params`` replaced: through its own ``with_parameters`` (MJCF robots, whose
    parameters are named ``mass:BODY``, ...) or as attributes (the paper's pendulums)."""
    if params and hasattr(system, "with_parameters"):
        return system.with_parameters(dict(params))
    for k, v in params.items():
        if not hasattr(system, k):
            raise ConfigError(f"bounds: the actual system {type(system).__name__} has no parameter {k!r}")
        old = getattr(system, k)
        system = eqx.tree_at(lambda s, k=k: getattr(s, k), system, jnp.asarray(v, jnp.result_type(old)))
    return system


def _linear_data_impl(nominal, actuals, controller, qs, qcs, t):
    """M_a⁻¹(q_c) M(q) per corner and configuration, and the controller's (N_P, N_I, N_D)."""
    M = jax.vmap(lambda q: nominal.mass_matrix(q, t))(qs)
    M_inv = jax.vmap(lambda q: nominal.inverse_mass_matrix(q, t))(qs)
    NP, NI, ND = jax.vmap(lambda Mi, Mi_inv: _feedback_jacobians(controller, Mi, Mi_inv))(M, M_inv)
    G = jnp.stack([jax.vmap(lambda qc, a=a: a.inverse_mass_matrix(qc, t))(qcs) @ M for a in actuals])
    return G, NP, NI, ND


#: compiled once per process (equinox caches the compilation by argument structure)
_linear_data = eqx.filter_jit(_linear_data_impl)


def closed_loop_eigenvalues(problem, controller, *, bounds=None, configurations=None):
    """Eigenvalues of the linearised error dynamics over parameter corners × configurations.

    ``configurations``: extra configurations q = q_c (shape (k, n)) besides the initial one, or
    ``"angles"`` for :data:`N_ANGLE_SAMPLES` fixed-seed samples of the torus [−π, π)ⁿ (angle
    coordinates, e.g. the triple pendulum, whose M_a⁻¹ is largest near the aligned links).
    Returns ``(eigs, worst)``: an array (cases, 3n) of eigenvalues and the case with the fastest
    mode (``{"params": ..., "configuration": ..., "eigenvalue": ...}``).
    """
    q0 = np.asarray(problem.q0, dtype=float)
    qc0 = np.asarray(problem.actual_initial_state()[0], dtype=float)
    n = q0.shape[0]
    if isinstance(configurations, str):
        if configurations != "angles":
            raise ConfigError(f"configurations must be an array or 'angles', got {configurations!r}")
        configurations = np.random.default_rng(0).uniform(-np.pi, np.pi, (N_ANGLE_SAMPLES, n))
    qs, qcs = [q0], [qc0]
    if configurations is not None:
        arr = np.atleast_2d(np.asarray(configurations, dtype=float))
        if arr.ndim != 2 or arr.shape[-1] != n:
            raise ConfigError(f"configurations must have shape (k, {n}), got {arr.shape}")
        qs += list(arr)
        qcs += list(arr)
    qs, qcs = jnp.asarray(np.stack(qs)), jnp.asarray(np.stack(qcs))
    corners = _corners(bounds)
    actuals = [_with_params(problem.actual, corner) for corner in corners]
    G, NP, NI, ND = (np.asarray(x) for x in _linear_data(problem.nominal, actuals, controller,
                                                          qs, qcs, problem.t0))
    eigs = []
    for Gc in G:  # one corner: (configs, n, n)
        Z = np.zeros_like(Gc)
        I = np.broadcast_to(np.eye(n), Gc.shape)
        A = np.concatenate([np.concatenate([Z, I, Z], -1), np.concatenate([Z, Z, I], -1),
                            np.concatenate([Gc @ NI, Gc @ NP, Gc @ ND], -1)], -2)
        finite = np.all(np.isfinite(A), axis=(-2, -1))  # eigvals raises on inf/NaN entries
        ev = np.full(A.shape[:-1], np.nan, dtype=complex)
        if finite.any():
            ev[finite] = np.linalg.eigvals(A[finite])
        eigs.append(ev)
    eigs = np.stack(eigs)  # (corners, configs, 3n)
    c, k, j = np.unravel_index(int(np.argmax(np.abs(eigs))), eigs.shape)
    worst = {"params": corners[c], "configuration": np.asarray(qcs[k]).tolist(),
             "eigenvalue": complex(eigs[c, k, j])}
    return eigs.reshape(-1, eigs.shape[-1]), worst


def spherical_relaxation_rate(gains: Mapping[str, float], m_actual: float) -> float:
    """λ ≈ (Γ/(ε μ_m) + η)/m_a: the fast rate of ṡ under Eq. (38) (from ë = δq̈ + (m/m_a) u, Eq. (19)).

    The leading term of the fast root of the diagonal SMC's error dynamics (module docstring);
    :func:`check_step` also includes the b_i/D_i term and the parameter bounds.
    """
    c = gains["gamma"] / (gains["eps"] * gains["mu_min"]) + gains.get("eta", 0.0)
    return c / m_actual


# ---------------------------------------------------------------------------------------------
# the report


@dataclasses.dataclass(frozen=True)
class StabilityReport:
    """The fastest closed-loop rate against a fixed explicit step (see the module docstring).

    ``stable`` is ``True``/``False`` when it could be assessed and ``None`` otherwise (adaptive
    or implicit solver, or a controller without a linear rate; ``note`` says why).
    """

    controller: str
    solver: str
    dt: float | None
    explicit: bool
    real_limit: float | None
    rate: float | None
    eigenvalue: complex | None
    h_lambda: complex | None
    amplification: float | None
    max_stable_dt: float | None
    suggested_dt: float | None
    stable: bool | None
    worst_case: dict | None
    note: str = ""

    def message(self) -> str:
        """A one-paragraph explanation with a suggested step or solver."""
        if self.stable is None:
            return f"step-stability guard: not assessed ({self.note})"
        hl = self.h_lambda
        hl_s = f"{hl.real:.3g}" if abs(hl.imag) < 1e-9 * abs(hl) else f"{hl:.3g}"
        head = (f"{self.controller} closed loop: fastest rate |λ| ≈ {self.rate:.3g} /s, so "
                f"h·λ = {hl_s} at h = {self.dt:g} with {self.solver} "
                f"(real-axis limit {self.real_limit:.3f}, |R(hλ)| = {self.amplification:.3g})")
        if self.stable:
            return head + ": inside the stability region."
        return (head + f": OUTSIDE the stability region, the fixed-step run will diverge. "
                f"Use a step <= {self.suggested_dt:.3g} s (largest stable {self.max_stable_dt:.3g} s), "
                "an adaptive step (--rtol/--atol), or an implicit solver (--solver kvaerno5 --rtol ... --atol ...).")

    def to_dict(self) -> dict:
        d = dataclasses.asdict(self)
        for k in ("eigenvalue", "h_lambda"):
            v = d[k]
            d[k] = None if v is None else ([v.real, v.imag] if v.imag else v.real)
        return d


def _controller_name(controller) -> str:
    for name, cls in CONTROLLERS.items():
        if type(controller) is cls:
            return name
    return type(controller).__name__


def check_step(target, controller, dt: float | None, solver=None, *, bounds=None,
               configurations=None, safety: float = SAFETY) -> StabilityReport:
    """Compare the fastest closed-loop rate with ``solver``'s stability region at step ``dt``.

    * ``target``: a :class:`~smcjax.model.problem.TrackingProblem` or a paper example
      (:class:`~smcjax.systems.registry.PaperExample`, its paper actual system).
    * ``bounds``: ``{parameter: (low, high)}`` of the actual system (e.g. the masses of an
      uncertainty set, :meth:`smcjax.studies.uncertainty.UncertaintySet.bounds`); every corner of the box
      is evaluated.  ``configurations``: extra configurations q (shape (k, n)) besides q₀.
    * ``solver``: a diffrax solver (default Dopri5).  ``dt``: the fixed step (``None`` = adaptive,
      not assessed).
    """
    if not 0 < safety <= 1:
        raise ConfigError(f"check_step: safety must lie in (0, 1], got {safety}")
    if dt is not None and not dt > 0:
        raise ConfigError(f"check_step: dt must be > 0, got {dt}")
    solver = diffrax.Dopri5() if solver is None else solver
    problem = target.problem() if hasattr(target, "problem") and callable(target.problem) else target
    cname = _controller_name(controller)
    sname = type(solver).__name__
    tab = _tableau(solver)
    base = dict(controller=cname, solver=sname, dt=dt, explicit=tab is not None)
    none = dict(real_limit=None, rate=None, eigenvalue=None, h_lambda=None, amplification=None,
                max_stable_dt=None, suggested_dt=None, stable=None, worst_case=None)
    if tab is None:
        return StabilityReport(**base, **none, note=f"{sname} is implicit/IMEX (A-stable part)")
    limit = real_stability_limit(tab)
    none["real_limit"] = limit
    why = _no_linear_rate(controller)
    if why is not None:
        return StabilityReport(**base, **none, note=why)
    eigs, worst = closed_loop_eigenvalues(problem, controller, bounds=bounds,
                                          configurations=configurations)
    lam_all = eigs.ravel()
    if not np.all(np.isfinite(lam_all)):
        return StabilityReport(**base, **none, note="the controller's linearisation is not finite")
    lam = worst["eigenvalue"]
    h_max = max_stable_step(lam_all, tab)
    rate = abs(lam)
    fields = dict(real_limit=limit, rate=rate, eigenvalue=lam, worst_case=worst,
                  max_stable_dt=None if math.isinf(h_max) else h_max,
                  suggested_dt=None if math.isinf(h_max) else safety * h_max)
    if dt is None:
        return StabilityReport(**base, **fields, h_lambda=None, amplification=None, stable=None,
                               note="adaptive step: not assessed")
    coeffs = stability_polynomial(tab)
    decaying = lam_all[lam_all.real <= 0]
    amp = float(np.max(amplification(coeffs, dt * decaying))) if decaying.size else 0.0
    stable = bool(dt <= h_max * (1 + 1e-12))
    return StabilityReport(**base, **fields, h_lambda=complex(dt * lam), amplification=amp,
                           stable=stable)


def _is_concrete_tree(*trees) -> bool:
    return all(is_concrete(x) for t in trees for x in jax.tree_util.tree_leaves(t))


def warn_if_unstable(problem, controller, dt, solver, *, stacklevel: int = 3) -> StabilityReport | None:
    """Issue a :class:`StepStabilityWarning` when a fixed explicit step is outside the region.

    Does nothing (returns ``None``) for traced inputs (inside jit/vmap/grad) or implicit solvers.
    """
    if dt is None or _tableau(solver) is None or not _is_concrete_tree(problem, controller):
        return None
    try:
        report = check_step(problem, controller, dt, solver)
    except ConfigError:
        return None
    if report.stable is False:
        warnings.warn(report.message(), StepStabilityWarning, stacklevel=stacklevel)
    return report


__all__ = [
    "SAFETY",
    "StabilityReport",
    "StepStabilityWarning",
    "acceleration_gains",
    "amplification",
    "check_step",
    "closed_loop_eigenvalues",
    "dp5_real_stability_limit",
    "error_dynamics_matrix",
    "max_stable_step",
    "real_stability_limit",
    "spherical_relaxation_rate",
    "stability_polynomial",
    "warn_if_unstable",
]
