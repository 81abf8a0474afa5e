"""Per-draw error-controlled step size: the scaled error norm, the PID step controller, the first step.

Everything here acts on *one* draw (scalars and small vectors); the batched kernel
(:mod:`smcjax.batch.adaptive`) maps it over the draw axis, so every draw has its own step.
The formulas are those of diffrax 0.7's ``PIDController`` and ``diffeqsolve`` (read from
``diffrax/_step_size_controller/pid.py`` and ``diffrax/_integrate.py``), so that the kernel takes
the same steps as ``jax.vmap(simulate)`` at the same tolerances:

* scaled error  ε = RMS_i( err_i / (atol + rtol·max(|y0_i|, |y1_i|)) ) over the *dynamic* states
  only (the quadratures ΔE, ∫e² do not steer the step, as in ``ode_norm``); a NaN candidate y1 is
  replaced by y0 in the scale, a NaN error counts as ∞;
* accept when ε < 1;
* next step  h' = h · clip(safety · ε^(−β₁) · ε_prev^(−β₂) · ε_prev2^(−β₃), f_min, f_max),
  β₁ = (i + p + d)/k, β₂ = −(p + 2d)/k, β₃ = d/k (k: the error order, 5 for a 5(4) pair), with
  f_min = 1, f_max = ``factormax`` after an accepted step and f_min = ``factormin``,
  f_max = ``safety`` after a rejected one (diffrax's defaults: I-control p = d = 0, i = 1,
  safety 0.9, factormin 0.2, factormax 10);
* a step that would end within 100 ulp of t₁ ends at t₁ (after a rejected step: halfway to t₁);
* the first step is Hairer–Nørsett–Wanner's estimate (Sect. II.4) as diffrax codes it.
"""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np

from smcjax.errors import ConfigError


@dataclasses.dataclass(frozen=True)
class StepController:
    """PID step-size control on the scaled error (diffrax's ``PIDController`` conventions).

    ``pcoeff``/``icoeff``/``dcoeff``: the PID coefficients (default: the I-controller
    ``icoeff = 1``; ``pcoeff = 0.4, icoeff = 0.3`` is a damped PI controller with fewer
    rejections on stiff problems).  ``error_order`` is set by the method (5 for DP5/Tsit5/Rodas5P).
    """

    rtol: float
    atol: float
    pcoeff: float = 0.0
    icoeff: float = 1.0
    dcoeff: float = 0.0
    safety: float = 0.9
    factormin: float = 0.2
    factormax: float = 10.0

    def __post_init__(self):
        for name in ("rtol", "atol"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and np.isfinite(v) and v > 0):
                raise ConfigError(f"{name} must be a finite number > 0, got {v!r}")
        if not 0 < self.safety <= 1:
            raise ConfigError(f"safety must lie in (0, 1], got {self.safety!r}")
        if not 0 < self.factormin <= 1 <= self.factormax:
            raise ConfigError(f"need 0 < factormin <= 1 <= factormax, got {self.factormin!r}, "
                              f"{self.factormax!r}")
        if self.icoeff + self.pcoeff + self.dcoeff <= 0:
            raise ConfigError("pcoeff + icoeff + dcoeff must be > 0 (else the step never adapts)")


def rms(x) -> jax.Array:
    """sqrt(mean(x²)) of a vector (``optimistix.rms_norm`` on one array)."""
    return jnp.sqrt(jnp.sum(x * x)) / np.sqrt(max(x.size, 1))


def scaled_error(ctrl: StepController, y0, y1, err, sizes=None) -> jax.Array:
    """ε = RMS(err / (atol + rtol·max(|y0|, |y1|))) over the dynamic-state vector.

    ``sizes``: the lengths of the state's fields (q, q̇, ...) in order; diffrax replaces a NaN
    candidate by y0 field by field, so a NaN in one field leaves the others' scale alone.
    """
    err = jnp.where(jnp.isnan(err), jnp.inf, err)
    if sizes is None:
        sizes = (y0.shape[0],)
    parts, off = [], 0
    for m in sizes:
        a, b = y0[off:off + m], y1[off:off + m]
        b = jnp.where(jnp.any(jnp.isnan(b)), a, b)
        parts.append(jnp.maximum(jnp.abs(a), jnp.abs(b)))
        off += m
    scale = ctrl.atol + ctrl.rtol * jnp.concatenate(parts) if len(parts) > 1 else \
        ctrl.atol + ctrl.rtol * parts[0]
    return rms(err / scale)


def adapt(ctrl: StepController, error_order: float, eps, h, pid_state):
    """(accept, h_next, pid_state') from the scaled error ``eps`` of a step of size ``h``.

    ``pid_state`` = (1/ε_{n−1}, 1/ε_{n−2}) of the last accepted steps (both 1 at the start).
    The factor carries no gradient (as in diffrax: the step sequence is not differentiated).
    """
    prev_inv, prev_prev_inv = pid_state
    accept = eps < 1
    inv = jax.lax.stop_gradient(1.0 / eps)
    c1 = (ctrl.icoeff + ctrl.pcoeff + ctrl.dcoeff) / error_order
    c2 = -(ctrl.pcoeff + 2 * ctrl.dcoeff) / error_order
    c3 = ctrl.dcoeff / error_order
    f = ctrl.safety * inv**c1
    if c2 != 0:
        f = f * prev_inv**c2
    if c3 != 0:
        f = f * prev_prev_inv**c3
    fmin = jnp.where(accept, 1.0, ctrl.factormin)
    fmax = jnp.where(accept, ctrl.factormax, ctrl.safety)
    factor = jax.lax.stop_gradient(jnp.clip(f, fmin, fmax))
    h_next = h * factor
    inv = jnp.where((inv == 0) | jnp.isinf(inv), 1.0, inv)
    new_state = (jnp.where(accept, inv, prev_inv), jnp.where(accept, prev_inv, prev_prev_inv))
    return accept, h_next, new_state


def clip_floor(t1: float, dtype) -> np.ndarray:
    """t₁ minus 100 ulp: a step ending above this ends at t₁ (diffrax's ``t1_clip_floor``)."""
    t = np.asarray(t1, dtype)
    for _ in range(100):
        t = np.nextafter(t, np.asarray(-np.inf, dtype))
    return t


def next_interval(tprev, tnext, h_next, accept, t1, floor):
    """(t_n, t_n + h) of the next attempt after the step [tprev, tnext] (diffrax's bookkeeping)."""
    t0n = jnp.where(accept, tnext, tprev)
    t1n = t0n + h_next
    t0n = jnp.minimum(t0n, t1)
    clipped = jnp.where(accept, t1, t0n + 0.5 * (t1 - t0n))
    return t0n, jnp.where(t1n > floor, clipped, t1n)


def initial_step(ctrl: StepController, error_order: float, fun, t0, y0, f0, *,
                 second_derivative=None):
    """The first step h₀ for y' = f(t, y) from (t₀, y₀) with f₀ = f(t₀, y₀) (one more f call).

    d₀ = ‖y₀/s‖, d₁ = ‖f₀/s‖, s = atol + rtol|y₀|; h = 0.01 d₀/d₁ (1e-6 if either < 1e-5);
    d₂ = ‖(f(t₀+h, y₀+h f₀) − f₀)/s‖/h; h₀ = min(100 h, (0.01/max(d₁, d₂))^(1/k))
    (Hairer, Nørsett & Wanner, *Solving ODEs I*, Sect. II.4).  ``fun(t, y)`` returns the
    dynamic-state derivative only.  ``second_derivative``: y'' = ∂f/∂y f₀ + ∂f/∂t where a
    Jacobian is at hand (the Rosenbrock methods): d₂ = ‖y''/s‖, the limit h → 0 of the finite
    difference, and ``fun`` is not called.
    """
    scale = ctrl.atol + jnp.abs(y0) * ctrl.rtol
    d0 = rms(y0 / scale)
    d1 = rms(f0 / scale)
    small = (d0 < 1e-5) | (d1 < 1e-5)
    h = jnp.where(small, 1e-6, 0.01 * (d0 / jnp.where(small, 1.0, d1)))
    if second_derivative is None:
        f1 = fun(t0 + h, y0 + h * f0)
        d2 = rms((f1 - f0) / scale) / h
    else:
        d2 = rms(second_derivative / scale)
    dmax = jnp.maximum(d1, d2)
    h1 = jnp.where(dmax <= 1e-15, jnp.maximum(1e-6, h * 1e-3),
                   (0.01 / jnp.where(dmax <= 1e-15, 1.0, dmax)) ** (1.0 / error_order))
    return jax.lax.stop_gradient(jnp.minimum(100 * h, h1))


__all__ = ["StepController", "adapt", "clip_floor", "initial_step", "next_interval", "rms",
           "scaled_error"]
