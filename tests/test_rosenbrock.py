"""Rosenbrock tableaus, the small linear solves and the step-size rules of the adaptive kernel.

Order check: a non-autonomous linear problem y' = A(y − φ(t)) + φ'(t), y(0) = φ(0), with exact
solution y = φ(t) (Prothero–Robinson form, non-stiff A so that the classical order shows), plus
the quadrature q' = y₁² (exact ∫sin²), integrated with n = 8..64 fixed steps.  The log-log slope
of the error at t = 1 must be the method's order (measured: Rodas5P 4.87–5.00, Rodas4
4.01–4.04, ROS3P 2.89–2.98); without the h d_i ∂f/∂t term it drops to 1–2 (measured), so the
non-autonomous terms are exercised.
"""

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from smcjax.batch import linsolve
from smcjax.batch.adaptive import hermite_absmax, hermite_rate_absmax
from smcjax.batch.rosenbrock import ROSENBROCK, rosenbrock_step
from smcjax.batch.stepping import StepController, adapt, clip_floor, next_interval, scaled_error

A = jnp.array([[-1.0, 2.0], [-2.0, -1.5]])
NS = (8, 16, 32, 64)


def phi(t):
    return jnp.array([jnp.sin(t), jnp.cos(2 * t)])


def fun(t, x):
    dphi = jnp.array([jnp.cos(t), -2 * jnp.sin(2 * t)])
    return A @ (x - phi(t)) + dphi, jnp.array([x[0] ** 2])


def integrate(tab, n, with_ft=True):
    """Error of x and q at t = 1 after n fixed steps (n traced: one compile per method)."""
    h = 1.0 / n

    def step(k, carry):
        x, q, _ = carry
        t = k * h
        jd = jax.jacfwd(lambda z: fun(t, z)[0])(x)
        jq = jax.jacfwd(lambda z: fun(t, z)[1])(x)
        ft, ftq = jax.jacfwd(lambda s: fun(s, x))(t)
        if not with_ft:
            ft, ftq = 0 * ft, 0 * ftq
        x1, q1, err = rosenbrock_step(tab, fun, t, h, x, q, fun(t, x), jd, jq, ft, ftq)
        return x1, q1, err

    x, q, err = jax.lax.fori_loop(0, n, step, (phi(0.0), jnp.zeros(1), jnp.zeros(2)))
    return jnp.max(jnp.abs(x - phi(1.0))), jnp.abs(q[0] - (0.5 - jnp.sin(2.0) / 4))


_integrate = jax.jit(integrate, static_argnums=(0, 2))


def slopes(errs):
    e = np.asarray(errs)
    return np.log2(e[:-1] / e[1:])


@pytest.mark.parametrize("name", list(ROSENBROCK))
def test_convergence_order(name):
    tab = ROSENBROCK[name]
    errs = [_integrate(tab, jnp.asarray(n), True) for n in NS]
    s = slopes([float(e[0]) for e in errs])
    assert np.all(np.abs(s - tab.order) < 0.2), f"{name}: slopes {s} (order {tab.order})"
    sq = slopes([float(e[1]) for e in errs[:3]])  # the explicit quadrature converges too
    assert np.all(sq > tab.order - 0.3), f"{name}: quadrature slopes {sq}"
    s_noft = slopes([float(_integrate(tab, jnp.asarray(n), False)[0]) for n in NS[:3]])
    assert np.all(s_noft < 2.5)  # the ∂f/∂t terms matter (the test can see a wrong d_i)


@pytest.mark.parametrize("name", list(ROSENBROCK))
def test_embedded_error_estimate_has_the_embedded_order(name):
    """One step from t = 0.3: the estimate scales as h^(p̂+1)."""
    tab = ROSENBROCK[name]
    t, x = 0.3, phi(0.3) + jnp.array([1e-3, -2e-3])

    @jax.jit
    def estimate(h):
        jd = jax.jacfwd(lambda z: fun(t, z)[0])(x)
        jq = jax.jacfwd(lambda z: fun(t, z)[1])(x)
        ft, ftq = jax.jacfwd(lambda s: fun(s, x))(t)
        err = rosenbrock_step(tab, fun, t, h, x, jnp.zeros(1), fun(t, x), jd, jq, ft, ftq)[2]
        return jnp.linalg.norm(err)

    s = slopes([float(estimate(jnp.asarray(h))) for h in (0.04, 0.02, 0.01)])
    assert np.all(np.abs(s - (tab.embedded_order + 1)) < 0.35), f"{name}: estimate slopes {s}"


def test_tableaus_are_consistent():
    for tab in ROSENBROCK.values():
        a, C = np.array(tab.a), np.array(tab.C)
        assert np.allclose(np.triu(a), 0) and np.allclose(np.triu(C), 0)
        # c_i = Σ_j α_ij in the original variables; here a = α Γ⁻¹, so check y' = 1 is exact:
        # the stage values of y' = 1 (k_i solves k/(hγ) = h + Σ C_ij k_j / h) give U_i = y + c_i h
        h, g = 1.0, tab.gamma
        k = []
        for i in range(tab.stages):
            k.append(g * h * (1.0 + sum(C[i, j] * k[j] / h for j in range(i))))
            if i:
                assert np.isclose(sum(a[i, j] * k[j] for j in range(i)), tab.c[i] * h), (tab.name, i)
        assert np.isclose(sum(b * kk for b, kk in zip(tab.b, k, strict=True)), h), tab.name


@pytest.mark.parametrize("kind", list(linsolve.SOLVERS))
def test_small_solves_match_numpy(kind):
    rng = np.random.default_rng(1)
    factor, solve = linsolve.SOLVERS[kind]
    a = rng.normal(size=(6, 6))
    a[0, 0] = 0.0  # needs a row exchange
    a[:, 2] *= 1e-3
    b = rng.normal(size=6)
    x = solve(factor(jnp.asarray(a)), jnp.asarray(b))
    np.testing.assert_allclose(np.asarray(x), np.linalg.solve(a, b), rtol=1e-10, atol=1e-12)
    # batched over draws (the kernel's use): each lane its own pivots
    A3 = rng.normal(size=(5, 4, 4))
    B3 = rng.normal(size=(5, 4))
    X3 = jax.vmap(lambda m, r: solve(factor(m), r))(jnp.asarray(A3), jnp.asarray(B3))
    np.testing.assert_allclose(np.asarray(X3), np.linalg.solve(A3, B3[..., None])[..., 0], rtol=1e-10)


def test_hermite_absmax_against_dense_sampling():
    rng = np.random.default_rng(2)
    p0, m0, p1, m1 = (rng.normal(size=200) for _ in range(4))
    h = 0.7
    th = np.linspace(0, 1, 20001)[:, None]
    cubic = ((2 * th**3 - 3 * th**2 + 1) * p0 + (th**3 - 2 * th**2 + th) * h * m0
             + (3 * th**2 - 2 * th**3) * p1 + (th**3 - th**2) * h * m1)
    dense = np.max(np.abs(cubic), axis=0)
    got = np.asarray(hermite_absmax(*(jnp.asarray(v) for v in (p0, m0, p1, m1)), h))
    np.testing.assert_allclose(got, dense, rtol=1e-7)
    assert np.all(got >= dense - 1e-12)
    # straight line: the max is at an end point
    np.testing.assert_allclose(hermite_absmax(1.0, -2.0, -1.0, -2.0, 1.0), 1.0)


def test_hermite_rate_absmax_against_dense_sampling():
    """max |dp/dt| of the same cubic (what the Rosenbrock methods use for max|ė|): the derivative
    sampled densely, and the end-point rates when p is a straight line."""
    rng = np.random.default_rng(3)
    p0, m0, p1, m1 = (rng.normal(size=200) for _ in range(4))
    h = 0.7
    th = np.linspace(0, 1, 20001)[:, None]
    rate = ((6 * th**2 - 6 * th) * p0 + (3 * th**2 - 4 * th + 1) * h * m0
            + (6 * th - 6 * th**2) * p1 + (3 * th**2 - 2 * th) * h * m1) / h
    dense = np.max(np.abs(rate), axis=0)
    got = np.asarray(hermite_rate_absmax(*(jnp.asarray(v) for v in (p0, m0, p1, m1)), h))
    np.testing.assert_allclose(got, dense, rtol=1e-7)
    assert np.all(got >= dense - 1e-12)
    np.testing.assert_allclose(hermite_rate_absmax(1.0, -2.0, -1.0, -2.0, 1.0), 2.0)


@pytest.mark.parametrize("coeffs", [(0.0, 1.0), (0.4, 0.3)])
def test_step_rule_matches_diffrax_pid(coeffs):
    p, i = coeffs
    ours = StepController(rtol=1e-6, atol=1e-9, pcoeff=p, icoeff=i)
    theirs = diffrax.PIDController(rtol=1e-6, atol=1e-9, pcoeff=p, icoeff=i)
    state_d = (jnp.asarray(1.0), jnp.asarray(1.0), False)
    state_o = (jnp.asarray(1.0), jnp.asarray(1.0))
    y0 = jnp.array([1.0, -2.0])
    t0, t1 = 0.0, 1e-3
    for err in (3e-6, 5e-7, 2e-7, 4e-5, 1e-8):
        y1 = y0 + 1e-3
        y_err = jnp.array([err, -err])
        keep, nt0, nt1, _, state_d, _ = theirs.adapt_step_size(t0, t1, y0, y1, None, y_err, 5, state_d)
        eps = scaled_error(ours, y0, y1, y_err)
        acc, h_next, state_o = adapt(ours, 5, eps, t1 - t0, state_o)
        assert bool(acc) == bool(keep)
        t0n, t1n = next_interval(t0, t1, h_next, acc, 10.0, clip_floor(10.0, np.float64))
        np.testing.assert_allclose([float(t0n), float(t1n)], [float(nt0), float(nt1)], rtol=1e-14)
        t0, t1 = float(t0n), float(t1n)
