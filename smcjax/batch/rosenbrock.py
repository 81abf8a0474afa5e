"""Linearly implicit Rosenbrock (Rosenbrock–Wanner) methods with an embedded error estimate.

For y' = f(t, y) with J = ∂f/∂y(t_n, y_n) and f_t = ∂f/∂t(t_n, y_n), one step of size h is
(Hairer & Wanner, *Solving ODEs II*, Sect. IV.7, in the "W-transformed" variables that
OrdinaryDiffEq.jl and DiffEqGPU.jl use):

    W = I/(hγ) − J,
    U_i = y_n + Σ_{j<i} a_ij k_j,
    W k_i = f(t_n + c_i h, U_i) + h d_i f_t + Σ_{j<i} (C_ij / h) k_j,      i = 1..s,
    y_{n+1} = y_n + Σ_j b_j k_j,        err = Σ_j e_j k_j.

One LU of W per step serves all s stages.  The stiffly accurate Rodas methods end with stages
at c = 1 whose updates are the last k's (a_{i+1,·} = a_{i,·} + e_i): y_{n+1} = U_s + k_s and the
error estimate is k_s.  All methods here are L-stable (Rodas5P, Rodas4) or A-stable with
R(∞) ≈ −0.73 (ROS3P), so the step is limited by accuracy, not by the closed loop's fast rate.

Coefficients (every number below is copied from these sources, not re-derived):

* **Rodas5P** (order 5, embedded 4, 8 stages): G. Steinebach, "Construction of Rosenbrock–Wanner
  method Rodas5P and numerical benchmarks within the Julia Differential Equations package",
  BIT Numer. Math. 63, 27 (2023); values as in OrdinaryDiffEq.jl ``Rodas5PTableau``
  (src/tableaus/rosenbrock_tableaus.jl) and DiffEqGPU.jl
  (src/ensemblegpukernel/tableaus/rodas_tableaus.jl; its GPURodas5P ensemble kernel,
  perform_step/gpu_rodas5P_perform_step.jl, is the stage sequence coded here).
* **Rodas4** (order 4, embedded 3, 6 stages): E. Hairer, G. Wanner, *Solving ODEs II* (2nd ed.,
  1996), Sect. VI.4, and their Fortran code RODAS; values as in OrdinaryDiffEq.jl
  ``Rodas4Tableau`` and DiffEqGPU.jl (GPURodas4).
* **ROS3P** (order 3, embedded 2, 3 stages): J. Lang, J. Verwer, "ROS3P — an accurate
  third-order Rosenbrock solver designed for parabolic problems", BIT 41 (2001) 731–738; values
  (γ = 1/2 + √3/6, a, C, b and b − b̂) as in OrdinaryDiffEq.jl ``ROS3PTableau``.

The orders are checked by a convergence test on a non-autonomous linear problem
(tests/test_rosenbrock.py); dropping the h d_i f_t term there drops the order to ~1–2.

**Block-triangular state.**  The closed loop's quadratures (ΔE_i = ∫|u_i| dt of Eq. (58) and
∫e_i²) do not feed back into the dynamics, so J = [[J_dd, 0], [J_qd, 0]] and W is block
lower-triangular: only the dynamic block W_dd = I/(hγ) − J_dd is factorised and the quadrature
stage increments follow explicitly, k_q = hγ (r_q + J_qd k_d).  :func:`rosenbrock_step` takes
``fun(t, x) -> (f_d, f_q)`` and the Jacobians of both parts with respect to x (the dynamic state).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from smcjax.batch import linsolve
from smcjax.errors import ConfigError


@dataclasses.dataclass(frozen=True)
class RosenbrockTableau:
    """γ, a (s×s strictly lower), C (s×s strictly lower), c, d (s), b, e (s); orders (p, p̂)."""

    name: str
    gamma: float
    a: tuple[tuple[float, ...], ...]
    C: tuple[tuple[float, ...], ...]
    c: tuple[float, ...]
    d: tuple[float, ...]
    b: tuple[float, ...]
    e: tuple[float, ...]
    order: int
    embedded_order: int

    @property
    def stages(self) -> int:
        return len(self.c)

    @property
    def error_order(self) -> int:
        """The step controller's exponent denominator (embedded order + 1, as in diffrax)."""
        return self.embedded_order + 1


def _lower(rows: dict[tuple[int, int], float], s: int) -> tuple[tuple[float, ...], ...]:
    """An s×s strictly lower matrix from {(i, j): value} with 1-based (i, j)."""
    m = np.zeros((s, s))
    for (i, j), v in rows.items():
        m[i - 1, j - 1] = v
    return tuple(tuple(float(x) for x in r) for r in m)


def _stiffly_accurate(name, gamma, a, C, c, d, s, order, embedded, tail):
    """A Rodas tableau whose last ``tail`` stages are U_{i+1} = U_i + k_i at c = 1."""
    am = np.array(_lower(a, s))
    first = s - tail  # 0-based index of the first tail stage (U of the tail stages at c = 1)
    for i in range(first + 1, s):
        am[i] = am[i - 1]
        am[i, i - 1] = 1.0
    b = am[s - 1].copy()
    b[s - 1] = 1.0
    e = np.zeros(s)
    e[s - 1] = 1.0
    return RosenbrockTableau(
        name=name, gamma=gamma, a=tuple(tuple(float(x) for x in r) for r in am),
        C=_lower(C, s), c=tuple(float(x) for x in c), d=tuple(float(x) for x in d),
        b=tuple(float(x) for x in b), e=tuple(float(x) for x in e),
        order=order, embedded_order=embedded)


# Rodas5P, Steinebach (2023); OrdinaryDiffEq.jl Rodas5PTableau (see the module docstring)
RODAS5P = _stiffly_accurate(
    "rodas5p", 0.21193756319429014,
    a={(2, 1): 3.0,
       (3, 1): 2.849394379747939, (3, 2): 0.45842242204463923,
       (4, 1): -6.954028509809101, (4, 2): 2.489845061869568, (4, 3): -10.358996098473584,
       (5, 1): 2.8029986275628964, (5, 2): 0.5072464736228206, (5, 3): -0.3988312541770524,
       (5, 4): -0.04721187230404641,
       (6, 1): -7.502846399306121, (6, 2): 2.561846144803919, (6, 3): -11.627539656261098,
       (6, 4): -0.18268767659942256, (6, 5): 0.030198172008377946},
    C={(2, 1): -14.155112264123755,
       (3, 1): -17.97296035885952, (3, 2): -2.859693295451294,
       (4, 1): 147.12150275711716, (4, 2): -1.41221402718213, (4, 3): 71.68940251302358,
       (5, 1): 165.43517024871676, (5, 2): -0.4592823456491126, (5, 3): 42.90938336958603,
       (5, 4): -5.961986721573306,
       (6, 1): 24.854864614690072, (6, 2): -3.0009227002832186, (6, 3): 47.4931110020768,
       (6, 4): 5.5814197821558125, (6, 5): -0.6610691825249471,
       (7, 1): 30.91273214028599, (7, 2): -3.1208243349937974, (7, 3): 77.79954646070892,
       (7, 4): 34.28646028294783, (7, 5): -19.097331116725623, (7, 6): -28.087943162872662,
       (8, 1): 37.80277123390563, (8, 2): -3.2571969029072276, (8, 3): 112.26918849496327,
       (8, 4): 66.9347231244047, (8, 5): -40.06618937091002, (8, 6): -54.66780262877968,
       (8, 7): -9.48861652309627},
    c=(0.0, 0.6358126895828704, 0.4095798393397535, 0.9769306725060716, 0.4288403609558664,
       1.0, 1.0, 1.0),
    d=(0.21193756319429014, -0.42387512638858027, -0.3384627126235924, 1.8046452872882734,
       2.325825639765069, 0.0, 0.0, 0.0),
    s=8, order=5, embedded=4, tail=3)

# Rodas4, Hairer & Wanner (1996) / RODAS; OrdinaryDiffEq.jl Rodas4Tableau
RODAS4 = _stiffly_accurate(
    "rodas4", 0.25,
    a={(2, 1): 1.544,
       (3, 1): 0.9466785280815826, (3, 2): 0.2557011698983284,
       (4, 1): 3.314825187068521, (4, 2): 2.896124015972201, (4, 3): 0.9986419139977817,
       (5, 1): 1.221224509226641, (5, 2): 6.019134481288629, (5, 3): 12.53708332932087,
       (5, 4): -0.6878860361058950},
    C={(2, 1): -5.6688,
       (3, 1): -2.430093356833875, (3, 2): -0.2063599157091915,
       (4, 1): -0.1073529058151375, (4, 2): -9.594562251023355, (4, 3): -20.47028614809616,
       (5, 1): 7.496443313967647, (5, 2): -10.24680431464352, (5, 3): -33.99990352819905,
       (5, 4): 11.7089089320616,
       (6, 1): 8.083246795921522, (6, 2): -7.981132988064893, (6, 3): -31.52159432874371,
       (6, 4): 16.31930543123136, (6, 5): -6.058818238834054},
    c=(0.0, 0.386, 0.21, 0.63, 1.0, 1.0),
    d=(0.25, -0.1043, 0.1035, -0.03620000000000023, 0.0, 0.0),
    s=6, order=4, embedded=3, tail=2)


def _ros3p() -> RosenbrockTableau:
    """ROS3P, Lang & Verwer (2001); the expressions of OrdinaryDiffEq.jl ROS3PTableau."""
    g = 0.5 + math.sqrt(3.0) / 6.0
    ig = 1.0 / g
    tmp = -ig * (2.0 - 0.5 * ig)
    C = _lower({(2, 1): -ig * ig, (3, 1): -ig * (1.0 - tmp), (3, 2): tmp}, 3)
    tmp2 = ig * (2.0 / 3.0 - ig / 6.0)
    b = (ig * (1.0 + tmp2), tmp2, ig / 3.0)
    bhat = (2.113248654051871, 1.0, 0.4226497308103742)
    return RosenbrockTableau(
        name="ros3p", gamma=g, a=_lower({(2, 1): ig, (3, 1): ig}, 3), C=C, c=(0.0, 1.0, 1.0),
        d=(0.7886751345948129, -0.2113248654051871, -1.077350269189626), b=b,
        e=tuple(x - y for x, y in zip(b, bhat, strict=True)), order=3, embedded_order=2)


ROS3P = _ros3p()

#: the Rosenbrock methods by name
ROSENBROCK: dict[str, RosenbrockTableau] = {t.name: t for t in (RODAS5P, RODAS4, ROS3P)}


def rosenbrock_tableau(name: str) -> RosenbrockTableau:
    try:
        return ROSENBROCK[name]
    except KeyError:
        raise ConfigError(f"unknown Rosenbrock method {name!r}; choose one of: "
                          f"{', '.join(ROSENBROCK)}") from None


def _comb(terms):
    """Σ coefficient·vector over the nonzero coefficients (``None`` when there are none)."""
    acc = None
    for c, v in terms:
        if c == 0.0:
            continue
        acc = c * v if acc is None else acc + c * v
    return acc


def _rows_dot(coeffs, K):
    """Σ_j coeffs_j K_j with the rows of K (elementwise multiply and sum, no dot_general)."""
    return jnp.sum(coeffs[:, None] * K, axis=0)


def rosenbrock_step(tab: RosenbrockTableau, fun, t, h, x, q, f0, jac, jac_q, ft, ft_q, *,
                    factor=linsolve.gauss_jordan_inverse, solve=linsolve.apply_inverse,
                    stage_loop: bool = True):
    """One Rosenbrock step of size ``h`` from (t, x, q): ``(x1, q1, err_x)``.

    ``x``: the dynamic state (d,), ``q``: the quadratures (m,) (q' depends on x only);
    ``fun(t, x) -> (f_d, f_q)``; ``f0 = fun(t, x)``; ``jac`` = ∂f_d/∂x (d, d),
    ``jac_q`` = ∂f_q/∂x (m, d); ``ft``, ``ft_q`` = ∂f/∂t of both parts.  ``factor``/``solve``:
    a factorisation of W and its solve (default: W⁻¹ by Gauss–Jordan,
    :mod:`smcjax.batch.linsolve`).  ``stage_loop``: stages 2..s in a ``lax.fori_loop`` (``fun``
    traced once: a fraction of the compile time) instead of unrolled.
    The error estimate covers the dynamic state only.
    """
    s = tab.stages
    hg = h * tab.gamma
    d = x.shape[0]
    lu = factor(jnp.eye(d, dtype=x.dtype) / hg - jac)

    def stage(i, fd, fq, cd, cq, di):
        """k_i from f(U_i) and Σ_j C_ij k_j (cd, cq; None when none)."""
        rd, rq = fd, fq
        if not (isinstance(di, float) and di == 0.0):
            rd, rq = rd + (h * di) * ft, rq + (h * di) * ft_q
        if cd is not None:
            rd, rq = rd + cd / h, rq + cq / h
        ki = solve(lu, rd)
        return ki, hg * (rq + jnp.sum(jac_q * ki[None, :], axis=1))

    k1, k1q = stage(0, f0[0], f0[1], None, None, tab.d[0])
    if stage_loop:
        dtype = x.dtype
        a, C = jnp.asarray(tab.a, dtype), jnp.asarray(tab.C, dtype)
        c, dd = jnp.asarray(tab.c, dtype), jnp.asarray(tab.d, dtype)
        K = jnp.zeros((s, d), dtype).at[0].set(k1)
        Kq = jnp.zeros((s,) + k1q.shape, dtype).at[0].set(k1q)

        def body(i, carry):
            K, Kq = carry
            fd, fq = fun(t + c[i] * h, x + _rows_dot(a[i], K))
            ki, kqi = stage(i, fd, fq, _rows_dot(C[i], K), _rows_dot(C[i], Kq), dd[i])
            return K.at[i].set(ki), Kq.at[i].set(kqi)

        K, Kq = jax.lax.fori_loop(1, s, body, (K, Kq))
        b, e = jnp.asarray(tab.b, dtype), jnp.asarray(tab.e, dtype)
        return x + _rows_dot(b, K), q + _rows_dot(b, Kq), _rows_dot(e, K)
    kx, kq = [k1], [k1q]
    for i in range(1, s):
        dx = _comb(zip(tab.a[i][:i], kx, strict=True))
        fd, fq = fun(t + tab.c[i] * h, x if dx is None else x + dx)
        cd = _comb(zip(tab.C[i][:i], kx, strict=True))
        cq = None if cd is None else _comb(zip(tab.C[i][:i], kq, strict=True))
        ki, kqi = stage(i, fd, fq, cd, cq, tab.d[i])
        kx.append(ki)
        kq.append(kqi)
    x1 = x + _comb(zip(tab.b, kx, strict=True))
    q1 = q + _comb(zip(tab.b, kq, strict=True))
    err = _comb(zip(tab.e, kx, strict=True))
    return x1, q1, err


__all__ = ["RODAS4", "RODAS5P", "ROS3P", "ROSENBROCK", "RosenbrockTableau", "rosenbrock_step",
           "rosenbrock_tableau"]
