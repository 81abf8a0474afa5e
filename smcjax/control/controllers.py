"""Compensators u for the uncertain actual system (Sect. 3): Q^u = M u, Eq. (16).

Every controller is an :class:`equinox.Module` whose array fields are its gains, and is called as

    u, z_dot = controller(e, e_dot, e_int, M, M_inv, z)

with the tracking error e = q_c − q (Eq. (17)), its rate, its integral, the *nominal* mass matrix
M(q, t) and its inverse, and an internal controller state z (empty except for super-twisting and
the adaptive SMCs, whose z = (θ,) carries the adapted gain Γ̂ = clip(θ, Γ_min, Γ_max)).
``u`` is an acceleration (m/s² or rad/s²): the applied force is Q^u = M u.

Gains may be scalars or length-n vectors (the diagonals of B, K of Eq. (23)).  They are checked
when the controller is built with concrete values; inside jit/vmap/grad they are not re-checked.
"""

from __future__ import annotations

import abc
import dataclasses
from collections.abc import Callable

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from smcjax._validation import is_concrete, require, require_less, require_shape
from smcjax.errors import ConfigError

Vector = Float[Array, " n"]


def _gain(default=None):
    if default is None:
        return eqx.field(converter=jnp.asarray)
    return eqx.field(converter=jnp.asarray, default=default)


def sliding_surface(e: Vector, e_dot: Vector, e_int: Vector, b: ArrayLike, k: ArrayLike) -> Vector:
    """s = ė + B e + K ∫e dt  (Eqs. (22), (24)) with diagonal B = diag(b), K = diag(k)."""
    return e_dot + b * e + k * e_int


def _positive(a):
    return a > 0


def _nonnegative(a):
    return a >= 0


def _nonpositive(a):
    return a <= 0


class Controller(eqx.Module):
    """Abstract compensator: ``(u, ż) = controller(e, ė, ∫e, M, M⁻¹, z)``."""

    def init_state(self, n: int) -> Array:
        """Initial internal state z(0); empty unless the controller has dynamics."""
        return jnp.zeros((0,))

    @abc.abstractmethod
    def __call__(self, e, e_dot, e_int, M, M_inv, z) -> tuple[Vector, Array]:
        """Additional acceleration u and the internal-state derivative ż."""

    def gain_names(self) -> tuple[str, ...]:
        """The names of the gains (the CLI's ``--gain KEY=VALUE`` keys)."""
        return _gain_fields(type(self))

    def adapted_gain(self, z) -> Array:
        """The gain that multiplies s, as reported in the metrics (``adapted_gain_max``/``_final``):
        Γ̂(t) for the adaptive SMCs, the fixed bound (Γ, or λ_M Γ for :class:`MatrixSMC`; the
        smallest entry of a vector gain) for the fixed laws, 0 for controllers without one."""
        gamma = getattr(self, "gamma", None)
        return jnp.zeros(()) if gamma is None else jnp.min(gamma).astype(float)

    def linearisation_state(self, n: int) -> Array:
        """The internal state at which the step-stability guard linearises u: z(0) unless the
        controller's feedback gain can grow (the adaptive SMCs: their largest gain Γ_max)."""
        return self.init_state(n)

    def check_dimension(self, n: int) -> None:
        """Raise unless every gain is a scalar or a length-n vector."""
        for name in self.gain_names():
            require_shape(type(self).__name__, name, getattr(self, name), n)


class NoControl(Controller):
    """u = 0: the actual system driven by Q^c alone (the paper's Fig. 4)."""

    def __call__(self, e, e_dot, e_int, M, M_inv, z):
        return jnp.zeros_like(e), jnp.zeros_like(z)


class PID(Controller):
    """u = K_P e + K_I ∫e dt + K_D ė  (Eq. (57)).

    With e = q_c − q, stabilising gains are ≤ 0; the paper tunes K_P = −1200, K_I = −3000,
    K_D = −45 for the spherical pendulum.
    """

    kp: Array = _gain()
    ki: Array = _gain()
    kd: Array = _gain()

    def __check_init__(self):
        for name in ("kp", "ki", "kd"):
            require(
                "PID", name, getattr(self, name), _nonpositive,
                "<= 0 (Eq. (57) acts on e = q_c - q, so stabilising gains are negative, "
                "e.g. the paper's kp=-1200, ki=-3000, kd=-45)",
            )

    def __call__(self, e, e_dot, e_int, M, M_inv, z):
        return self.kp * e + self.ki * e_int + self.kd * e_dot, jnp.zeros_like(z)


class _DiagonalBoundsMixin(eqx.Module):
    """Shared checks of B, K, Γ and the mass-uncertainty bounds μ_m < 1/μ_i < μ_M (Eq. (29))."""

    def _check_common(self):
        owner = type(self).__name__
        require(owner, "b", self.b, _positive, "> 0 (Eq. (23): B positive definite)")
        require(owner, "k", self.k, _nonnegative, ">= 0 (Eq. (23): K positive semi-definite)")
        require(owner, "gamma", self.gamma, _positive, "> 0 (Eq. (21): ||δq̈||∞ < Γ)")
        require(owner, "mu_min", self.mu_min, _positive, "> 0 (Eq. (28))")
        require(owner, "mu_max", self.mu_max, _positive, "> 0 (Eq. (28))")
        require_less(owner, "mu_min", self.mu_min, "mu_max", self.mu_max)


def switching_gain(gamma, mu_min, mu_max, w) -> Array:
    """K_i = [Γ + (1 − √(μ_m/μ_M)) |b_i ė_i + k_i e_i|] / μ_m  (Eq. (31)); ``w = B ė + K e``."""
    return (gamma + (1.0 - jnp.sqrt(mu_min / mu_max)) * jnp.abs(w)) / mu_min


class SignSMC(_DiagonalBoundsMixin, Controller):
    """Conventional sliding-mode control with sgn(s) (Eqs. (30)-(31)); chatters by design.

    u_i = −(1/m_i) [ (b_i ė_i + k_i e_i)/√(μ_m μ_M) + K_i sgn(s_i) ]
    """

    b: Array = _gain()
    k: Array = _gain()
    gamma: Array = _gain()
    mu_min: Array = _gain()
    mu_max: Array = _gain()

    def __check_init__(self):
        self._check_common()

    def switching(self, s):
        return jnp.sign(s)

    def __call__(self, e, e_dot, e_int, M, M_inv, z):
        m = jnp.diagonal(M)
        w = self.b * e_dot + self.k * e
        s = sliding_surface(e, e_dot, e_int, self.b, self.k)
        K = switching_gain(self.gamma, self.mu_min, self.mu_max, w)
        u = -(w / jnp.sqrt(self.mu_min * self.mu_max) + K * self.switching(s)) / m
        return u, jnp.zeros_like(z)

    def gain_names(self):
        return ("b", "k", "gamma", "mu_min", "mu_max")


class BoundaryLayerSMC(SignSMC):
    """Eq. (30) with sgn(s) replaced by the saturation sat(s/ε) (boundary layer of width ε)."""

    eps: Array = _gain(1e-3)

    def __check_init__(self):  # B, K, Γ, μ bounds are checked by SignSMC's __check_init__
        require("BoundaryLayerSMC", "eps", self.eps, _positive, "> 0 (boundary-layer width)")

    def switching(self, s):
        return jnp.clip(s / self.eps, -1.0, 1.0)

    def gain_names(self):
        return ("b", "k", "gamma", "mu_min", "mu_max", "eps")


class DiagonalSMC(_DiagonalBoundsMixin, Controller):
    """Continuous SMC for diagonal mass matrices (Eqs. (34)-(35)), PID form with f = η s (Eq. (38)).

    u_i = −(1/m_i) [ Γ/(ε μ_m) s_i + (b_i ė_i + k_i e_i)/D_i + f_i(s_i) ]          (Eq. (34))
    D_i = μ_m if s_i (b_i ė_i + k_i e_i) ≥ 0 else μ_M                                (Eq. (35))

    ``switching`` is the pluggable f(s) (any function with s f(s) ≥ 0 keeps V̇ < 0); the default
    is f(s) = η s (Eq. (37)).  On a non-diagonal M the diagonal of M is used (no guarantee: use
    :class:`MatrixSMC`).
    """

    b: Array = _gain()
    k: Array = _gain()
    gamma: Array = _gain()
    eps: Array = _gain()
    mu_min: Array = _gain()
    mu_max: Array = _gain()
    eta: Array = _gain(0.0)
    switching: Callable[[Array], Array] | None = None

    def __check_init__(self):
        self._check_common()
        require("DiagonalSMC", "eps", self.eps, _positive, "> 0 (boundary |s_i| <= ε, Eq. (32))")
        require("DiagonalSMC", "eta", self.eta, _nonnegative, ">= 0 (Eq. (37))")

    def f(self, s):
        """f(s) of Eq. (34): η s (Eq. (37)) unless ``switching`` is given."""
        return self.eta * s if self.switching is None else self.switching(s)

    def switch_gain(self, e, e_dot, e_int) -> Array:
        """D_i of Eq. (35)."""
        w = self.b * e_dot + self.k * e
        s = sliding_surface(e, e_dot, e_int, self.b, self.k)
        return jnp.where(s * w >= 0, self.mu_min, self.mu_max)

    def __call__(self, e, e_dot, e_int, M, M_inv, z):
        m = jnp.diagonal(M)
        w = self.b * e_dot + self.k * e
        s = sliding_surface(e, e_dot, e_int, self.b, self.k)
        D = jnp.where(s * w >= 0, self.mu_min, self.mu_max)
        u = -(self.gamma / (self.eps * self.mu_min) * s + w / D + self.f(s)) / m
        return u, jnp.zeros_like(z)

    def pid_gains(self, e, e_dot, e_int) -> tuple[Array, Array, Array]:
        """(G_P, G_I, G_D) of Eq. (39) at the current D_i, so that m_i u_i = G_P e + G_I ∫e + G_D ė."""
        D = self.switch_gain(e, e_dot, e_int)
        c = self.gamma / (self.eps * self.mu_min) + self.eta
        gp = -(self.k / D + self.b * c)
        gi = -self.k * c
        gd = -(self.b / D + c)
        return gp, gi, gd


class MatrixSMC(Controller):
    """Continuous SMC for positive-definite (non-diagonal) mass matrices (Eqs. (42), (46)-(48)).

    u = −M⁻¹ [ (λ_M Γ/ε + λ_M ‖B ė + K e‖∞ / ε) s + f(s) ]                           (Eq. (42))

    with f(s) = η s (Eq. (46)) by default, i.e. u = −ρ M⁻¹ s, ρ = λ_M Γ/ε + λ_M‖Bė+Ke‖∞/ε + η
    (Eqs. (47)-(48)); λ_M bounds ‖M_a‖₂ (Eq. (41)).
    """

    b: Array = _gain()
    k: Array = _gain()
    gamma: Array = _gain()
    eps: Array = _gain()
    lambda_max: Array = _gain()
    eta: Array = _gain(0.0)
    switching: Callable[[Array], Array] | None = None

    def __check_init__(self):
        require("MatrixSMC", "b", self.b, _positive, "> 0 (Eq. (23))")
        require("MatrixSMC", "k", self.k, _nonnegative, ">= 0 (Eq. (23))")
        require("MatrixSMC", "gamma", self.gamma, _positive, "> 0 (Eq. (21))")
        require("MatrixSMC", "eps", self.eps, _positive, "> 0")
        require("MatrixSMC", "lambda_max", self.lambda_max, _positive, "> 0 (Eq. (41): ||M_a||_2 < λ_M)")
        require("MatrixSMC", "eta", self.eta, _nonnegative, ">= 0 (Eq. (46))")

    def rho(self, e, e_dot) -> Array:
        """ρ of Eq. (48) without η when a custom ``switching`` replaces η s."""
        w = self.b * e_dot + self.k * e
        base = self.lambda_max * (self.gamma + jnp.max(jnp.abs(w))) / self.eps
        return base + (self.eta if self.switching is None else 0.0)

    def __call__(self, e, e_dot, e_int, M, M_inv, z):
        s = sliding_surface(e, e_dot, e_int, self.b, self.k)
        rho = self.rho(e, e_dot)
        extra = 0.0 if self.switching is None else self.switching(s)
        return -(M_inv @ (rho * s + extra)), jnp.zeros_like(z)

    def adapted_gain(self, z) -> Array:
        """λ_M Γ: the fixed counterpart of :class:`AdaptiveMatrixSMC`'s Γ̂ (Eq. (47))."""
        return jnp.min(self.lambda_max * self.gamma).astype(float)

    def pid_gains(self, e, e_dot) -> tuple[Array, Array, Array]:
        """(G_P, G_I, G_D) = (−ρB, −ρK, −ρI) of Eq. (48) (diagonals), so M u = G_P e + G_I ∫e + G_D ė."""
        rho = self.rho(e, e_dot)
        n = e.shape[-1]
        ones = jnp.ones(n)
        return -rho * self.b * ones, -rho * self.k * ones, -rho * ones


class SuperTwistingSMC(_DiagonalBoundsMixin, Controller):
    """Super-twisting (second-order) SMC on the surface of Eq. (22); a continuous-control baseline.

    u_i = −(1/m_i) [ (b_i ė_i + k_i e_i)/√(μ_m μ_M) + c₁ √|s_i| sgn(s_i) + v_i ],  v̇_i = c₂ sgn(s_i)

    Default gains follow Levant's rule c₁ = 1.5√L, c₂ = 1.1 L with L = Γ/μ_m (the perturbation
    bound of Eq. (21) divided by the worst control effectiveness of Eq. (29)); this is a heuristic,
    since the super-twisting proof needs a bound on the perturbation's *derivative*.
    """

    b: Array = _gain()
    k: Array = _gain()
    gamma: Array = _gain()
    mu_min: Array = _gain()
    mu_max: Array = _gain()
    c1: Array | None = eqx.field(default=None, converter=lambda x: x if x is None else jnp.asarray(x))
    c2: Array | None = eqx.field(default=None, converter=lambda x: x if x is None else jnp.asarray(x))

    def __check_init__(self):
        self._check_common()
        require("SuperTwistingSMC", "c1", self.c1, _positive, "> 0")
        require("SuperTwistingSMC", "c2", self.c2, _positive, "> 0")

    def gains(self) -> tuple[Array, Array]:
        L = self.gamma / self.mu_min
        c1 = 1.5 * jnp.sqrt(L) if self.c1 is None else self.c1
        c2 = 1.1 * L if self.c2 is None else self.c2
        return c1, c2

    def init_state(self, n):
        return jnp.zeros((n,))

    def __call__(self, e, e_dot, e_int, M, M_inv, z):
        m = jnp.diagonal(M)
        w = self.b * e_dot + self.k * e
        s = sliding_surface(e, e_dot, e_int, self.b, self.k)
        c1, c2 = self.gains()
        sgn = jnp.sign(s)
        u = -(w / jnp.sqrt(self.mu_min * self.mu_max) + c1 * jnp.sqrt(jnp.abs(s)) * sgn + z) / m
        return u, c2 * sgn

    def gain_names(self):
        return ("b", "k", "gamma", "mu_min", "mu_max", "c1", "c2")


# --- adaptive bounds (issue 23): Γ, or λ_M Γ, replaced by an adapted gain Γ̂(t) ----------------------

#: the gains of the adaptation law shared by :class:`AdaptiveDiagonalSMC` and :class:`AdaptiveMatrixSMC`
ADAPTATION_GAINS = ("gamma0", "adapt_rate", "gamma_min", "gamma_max", "band", "leak")


def adaptation_rate(theta, s, eps, adapt_rate, band, gamma_min, gamma_max, leak) -> Array:
    """dθ/dt of the adapted gain Γ̂ = clip(θ, Γ_min, Γ_max); ``theta`` a scalar, ``s`` of Eq. (24).

    The gain law of Plestan, Shtessel, Brégeault & Poznyak (2010), "New methodologies for adaptive
    sliding mode control", Int. J. Control 83(9), 1907–1919 (their first methodology,
    K̇ = K̄ |σ| sgn(|σ| − ε): grow outside a band around σ = 0, shrink inside it), applied to the
    scalar σ = ‖s‖∞ with band δ = ``band``·ε, its sgn replaced by the saturation sat(x/δ) (so the
    right-hand side is Lipschitz and the closed loop differentiable), plus an optional σ-modification
    (leakage, Ioannou & Kokotović 1983) and parameter projection onto [Γ_min, Γ_max] (Ioannou & Sun,
    *Robust Adaptive Control*, 1996, Sect. 4.11.3):

        r  = κ ‖s‖∞ sat((‖s‖∞ − δ)/δ) − σ_l (Γ̂ − Γ_min),     κ = ``adapt_rate``, σ_l = ``leak``
        θ̇ = 0 if (θ ≥ Γ_max and r > 0) or (θ ≤ Γ_min and r < 0), else r

    so Γ̂ grows at κ‖s‖∞ while ‖s‖∞ ≥ 2δ, decays while 0 < ‖s‖∞ < δ, and never leaves [Γ_min, Γ_max]
    (Γ̂ is θ clipped: a step that overshoots a bound is not seen by u, and the projection stops θ
    there).  Under measurement noise ‖s‖∞ has a floor; if it exceeds δ, Γ̂ climbs to Γ_max but no
    further (projection) — or to the equilibrium κ‖s‖∞/σ_l with leakage: bounded either way.
    """
    sn = jnp.max(jnp.abs(s))
    delta = band * eps
    gain = jnp.clip(theta, gamma_min, gamma_max)
    r = adapt_rate * sn * jnp.clip((sn - delta) / delta, -1.0, 1.0) - leak * (gain - gamma_min)
    stop = ((theta >= gamma_max) & (r > 0)) | ((theta <= gamma_min) & (r < 0))
    return jnp.where(stop, 0.0, r)


class _AdaptationMixin(eqx.Module):
    """State z = (θ,), Γ̂ = clip(θ, Γ_min, Γ_max); checks of the adaptation gains."""

    def init_state(self, n):
        return jnp.reshape(self.gamma0, (1,)).astype(float)

    def linearisation_state(self, n):
        return jnp.reshape(self.gamma_max, (1,)).astype(float)

    def adapted_gain(self, z) -> Array:
        """Γ̂ = clip(θ, Γ_min, Γ_max) of :func:`adaptation_rate`."""
        return jnp.clip(z[0], self.gamma_min, self.gamma_max)

    def _theta_dot(self, z, s):
        return jnp.reshape(adaptation_rate(z[0], s, jnp.min(self.eps), self.adapt_rate, self.band, self.gamma_min,
                                           self.gamma_max, self.leak), (1,))

    def _check_adaptation(self):
        owner = type(self).__name__
        require(owner, "adapt_rate", self.adapt_rate, _nonnegative,
                ">= 0 (κ of the gain law, 1/s²; 0 keeps Γ̂ = gamma0: the fixed law)")
        require(owner, "gamma_min", self.gamma_min, _nonnegative, ">= 0 (lower projection bound of Γ̂)")
        require(owner, "gamma_max", self.gamma_max, _positive,
                "> 0 (upper projection bound of Γ̂; it also sets the step-stability guard's worst case)")
        require_less(owner, "gamma_min", self.gamma_min, "gamma_max", self.gamma_max)
        if is_concrete(self.gamma0) and is_concrete(self.gamma_min) and is_concrete(self.gamma_max):
            g0, lo, hi = (np.asarray(x, float) for x in (self.gamma0, self.gamma_min, self.gamma_max))
            if not (np.all(np.isfinite(g0)) and np.all(lo <= g0) and np.all(g0 <= hi)):
                raise ConfigError(f"{owner}: 'gamma0' = {g0.tolist()} is out of range; allowed: "
                                  f"gamma_min <= gamma0 <= gamma_max (= {lo.tolist()}, {hi.tolist()})")
        require(owner, "band", self.band, lambda b: (b > 0) & (b <= 1),
                "in (0, 1] (the band ‖s‖∞ < band·ε inside which Γ̂ decays; ≤ 1 keeps it inside the "
                "paper's layer |s_i| ≤ ε, Eq. (32))")
        require(owner, "leak", self.leak, _nonnegative, ">= 0 (σ-modification rate, 1/s)")

    def check_dimension(self, n: int) -> None:
        super().check_dimension(n)
        for name in ADAPTATION_GAINS:  # Γ̂ is one scalar (it bounds ‖δq̈‖∞, Eq. (21))
            if np.shape(getattr(self, name)) != ():
                raise ConfigError(f"{type(self).__name__}: '{name}' must be a scalar (Γ̂ is one scalar gain), "
                                  f"got shape {np.shape(getattr(self, name))}")


class AdaptiveDiagonalSMC(_AdaptationMixin, Controller):
    """Eq. (38) with the bound Γ replaced by the adapted gain Γ̂(t) (issue 23; the paper's Sect. 5 outlook).

    u_i = −(1/m_i) [ Γ̂/(ε μ_m) s_i + (b_i ė_i + k_i e_i)/D_i + η s_i ],  D_i of Eq. (35)
    θ̇ of :func:`adaptation_rate` (Plestan et al. 2010 with a saturated switch, projection onto
    [Γ_min, Γ_max], optional leakage), Γ̂ = clip(θ, Γ_min, Γ_max); z = (θ,) in the closed-loop state.

    Assumptions: M, M_a diagonal (Eq. (27)) with μ_m < 1/μ_i < μ_M known (Eq. (29)), and some
    unknown Γ* ≥ sup_t ‖δq̈‖∞ (Eq. (21)) with Γ* ≤ Γ_max.  Lyapunov argument: for |s_i| > ε,
    Eq. (36) holds with Γ̂ in place of Γ wherever Γ̂ ≥ Γ*, so V = ½sᵀs (Eq. (25)) decreases outside
    the layer; while ‖s‖∞ ≥ 2δ (δ = band·ε ≤ ε) Γ̂ grows at least at 2κδ, so in finite time either
    Γ̂ ≥ Γ* (and then V̇ < 0 outside the layer) or ‖s‖∞ < 2δ — the reaching argument of Plestan et al.
    (2010, Theorem 1, with V augmented by (Γ̂ − Γ*)²/(2κ)), whose conclusion is ultimate
    boundedness of s near the band (real sliding), not convergence to s = 0.  Γ̂ never
    over-estimates by more than the margin the band needs, since it decays inside the band.
    """

    b: Array = _gain()
    k: Array = _gain()
    eps: Array = _gain()
    mu_min: Array = _gain()
    mu_max: Array = _gain()
    gamma0: Array = _gain()
    adapt_rate: Array = _gain()
    gamma_max: Array = _gain()
    gamma_min: Array = _gain(0.0)
    band: Array = _gain(0.5)
    leak: Array = _gain(0.0)
    eta: Array = _gain(0.0)

    def __check_init__(self):
        owner = "AdaptiveDiagonalSMC"
        require(owner, "b", self.b, _positive, "> 0 (Eq. (23): B positive definite)")
        require(owner, "k", self.k, _nonnegative, ">= 0 (Eq. (23): K positive semi-definite)")
        require(owner, "eps", self.eps, _positive, "> 0 (boundary |s_i| <= ε, Eq. (32))")
        require(owner, "mu_min", self.mu_min, _positive, "> 0 (Eq. (28))")
        require(owner, "mu_max", self.mu_max, _positive, "> 0 (Eq. (28))")
        require_less(owner, "mu_min", self.mu_min, "mu_max", self.mu_max)
        require(owner, "eta", self.eta, _nonnegative, ">= 0 (Eq. (37))")
        self._check_adaptation()

    def terms(self, e, e_dot, e_int, M, z) -> tuple[Array, Array, Array]:
        """The three terms of m_i u_i (Eq. (38)): (−Γ̂ s_i/(ε μ_m), −w_i/D_i, −η s_i)."""
        w = self.b * e_dot + self.k * e
        s = sliding_surface(e, e_dot, e_int, self.b, self.k)
        D = jnp.where(s * w >= 0, self.mu_min, self.mu_max)
        return -self.adapted_gain(z) / (self.eps * self.mu_min) * s, -w / D, -self.eta * s

    def __call__(self, e, e_dot, e_int, M, M_inv, z):
        s = sliding_surface(e, e_dot, e_int, self.b, self.k)
        g_term, w_term, f_term = self.terms(e, e_dot, e_int, M, z)
        return (g_term + w_term + f_term) / jnp.diagonal(M), self._theta_dot(z, s)


class AdaptiveMatrixSMC(_AdaptationMixin, Controller):
    """Eq. (47) with λ_M Γ + λ_M ‖Bė + Ke‖∞ replaced by one adapted gain Γ̂(t) (issue 23).

    u = −M⁻¹ (Γ̂/ε + η) s,  θ̇ of :func:`adaptation_rate`, Γ̂ = clip(θ, Γ_min, Γ_max)

    Needs neither Γ (Eq. (21)) nor λ_M (Eq. (41)).  Assumptions: M, M_a positive definite and
    some unknown bound Γ* ≥ sup_t λ_M (‖δq̈‖∞ + ‖Bė + Ke‖∞) along the motion with Γ* ≤ Γ_max.
    Lyapunov argument: Eq. (40) with M u = −(Γ̂/ε + η) s and Eq. (44) gives, for |s_i| > ε,
    V̇ < (Γ/ε)sᵀs + ‖Bė+Ke‖∞ sᵀs/ε − (Γ̂/(λ_M ε)) sᵀs − η sᵀM_a⁻¹s (the last step of Eq. (45)),
    negative once Γ̂ ≥ λ_M (Γ + ‖Bė+Ke‖∞); the adaptation's reaching argument is that of
    :class:`AdaptiveDiagonalSMC` (Plestan et al. 2010, Theorem 1): ultimate boundedness of s near the
    band, Γ̂ ∈ [Γ_min, Γ_max].  Γ̂ has the unit of λ_M Γ (mass × acceleration, i.e. force).
    """

    b: Array = _gain()
    k: Array = _gain()
    eps: Array = _gain()
    gamma0: Array = _gain()
    adapt_rate: Array = _gain()
    gamma_max: Array = _gain()
    gamma_min: Array = _gain(0.0)
    band: Array = _gain(0.5)
    leak: Array = _gain(0.0)
    eta: Array = _gain(0.0)

    def __check_init__(self):
        owner = "AdaptiveMatrixSMC"
        require(owner, "b", self.b, _positive, "> 0 (Eq. (23))")
        require(owner, "k", self.k, _nonnegative, ">= 0 (Eq. (23))")
        require(owner, "eps", self.eps, _positive, "> 0")
        require(owner, "eta", self.eta, _nonnegative, ">= 0 (Eq. (46))")
        self._check_adaptation()

    def rho(self, z) -> Array:
        """ρ̂ = Γ̂/ε + η, the adaptive counterpart of ρ in Eq. (48)."""
        return self.adapted_gain(z) / self.eps + self.eta

    def __call__(self, e, e_dot, e_int, M, M_inv, z):
        s = sliding_surface(e, e_dot, e_int, self.b, self.k)
        return -(M_inv @ (self.rho(z) * s)), self._theta_dot(z, s)


class LinearSwitching(eqx.Module):
    """f(s) = η s  (Eqs. (37), (46))."""

    eta: Array = _gain()

    def __call__(self, s):
        return self.eta * s


class CubicSwitching(eqx.Module):
    """f(s) = η s³, the choice of Refs. [12], [32] (s f(s) ≥ 0)."""

    eta: Array = _gain()

    def __call__(self, s):
        return self.eta * s**3


class TanhSwitching(eqx.Module):
    """f(s) = η tanh(s/δ): a smooth sign function (s f(s) ≥ 0)."""

    eta: Array = _gain()
    width: Array = _gain(1e-3)

    def __call__(self, s):
        return self.eta * jnp.tanh(s / self.width)


#: CLI names of the controllers (a contract: ``smcjax run --controller NAME``).
CONTROLLERS: dict[str, type[Controller]] = {
    "none": NoControl,
    "pid": PID,
    "sign-smc": SignSMC,
    "diag-smc": DiagonalSMC,
    "matrix-smc": MatrixSMC,
    "boundary-layer-smc": BoundaryLayerSMC,
    "super-twisting": SuperTwistingSMC,
    "adaptive-diag-smc": AdaptiveDiagonalSMC,
    "adaptive-matrix-smc": AdaptiveMatrixSMC,
}


def controller_gain_keys(name: str) -> tuple[str, ...]:
    """The ``--gain`` keys a controller accepts."""
    return _gain_fields(_controller_class(name))


def _gain_fields(cls: type[Controller]) -> tuple[str, ...]:
    """The gain fields of a controller class (its switching function ``f(s)`` is not a gain)."""
    return tuple(f for f in cls.__dataclass_fields__ if not f.startswith("_") and f != "switching")


def _controller_class(name: str) -> type[Controller]:
    try:
        return CONTROLLERS[name]
    except KeyError:
        raise ConfigError(
            f"unknown controller {name!r}; choose one of: {', '.join(CONTROLLERS)}"
        ) from None


def make_controller(name: str, gains: dict | None = None) -> Controller:
    """Build a controller from its CLI name and a dict of gains (unknown keys are an error)."""
    cls = _controller_class(name)
    gains = dict(gains or {})
    allowed = controller_gain_keys(name)
    unknown = sorted(set(gains) - set(allowed))
    if unknown:
        raise ConfigError(
            f"controller {name!r} has no gain(s) {', '.join(unknown)}; "
            f"its gains are: {', '.join(allowed) or '(none)'}"
        )
    required = [
        f for f, fld in cls.__dataclass_fields__.items()
        if f in allowed and fld.default is dataclasses.MISSING and fld.default_factory is dataclasses.MISSING
    ]
    missing = [f for f in required if f not in gains]
    if missing:
        raise ConfigError(f"controller {name!r} needs gain(s): {', '.join(missing)}")
    return cls(**gains)
