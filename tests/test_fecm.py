"""Oracles for the constraint machinery: autodiff A, b and Eq. (8) against the paper's hand work."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import smcjax as s
from smcjax.model.constraints import ConstraintSet, HolonomicConstraint, NonholonomicConstraint
from smcjax.model.fecm import constrained_acceleration, constraint_force, fecm_cost, symmetric_pinv
from smcjax.systems import spherical_pendulum as sp
from smcjax.systems import triple_pendulum as tp

RNG = np.random.default_rng(0)
L = 3.0


def _random_states(k, n, scale=2.0):
    return [(jnp.asarray(RNG.normal(size=n) * scale), jnp.asarray(RNG.normal(size=n) * scale),
             float(RNG.uniform(0, 10))) for _ in range(k)]


def eq53(q, qd, alpha=6.0, beta=5.0):
    """The paper's hand-derived A, b of Eq. (53)."""
    x, y, z = q
    xd, yd, zd = qd
    A = np.array([[2 * x, 2 * y, 0.0], [0.0, 0.0, 1.0]])
    b1 = -2 * xd**2 - 2 * yd**2 - alpha * (2 * x * xd + 2 * y * yd) - beta * (x**2 + y**2 - L**2 / 4)
    b2 = -alpha * zd - beta * (z + np.sqrt(3) / 2 * L)
    return A, np.array([b1, b2])


def eq54(q, qd, m=5.0):
    """The paper's closed-form Q^c of Eq. (54)."""
    x, y, z = np.asarray(q)
    a = np.asarray(sp.SphericalPendulum().acceleration(q, qd, 0.0))
    _, (b1, b2) = eq53(np.asarray(q), np.asarray(qd))
    r = (b1 - 2 * x * a[0] - 2 * y * a[1]) / (2 * x**2 + 2 * y**2)
    return m * np.array([x * r, y * r, b2 - a[2]])


def test_eq53_autodiff_matches_hand_derivation():
    con = sp.orbit_constraint()
    for q, qd, t in _random_states(20, 3):
        A, b = con.matrices(q, qd, t)
        A_ref, b_ref = eq53(np.asarray(q), np.asarray(qd))
        np.testing.assert_allclose(A, A_ref, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(b, b_ref, rtol=1e-12, atol=1e-10)


def test_eq54_closed_form_equals_general_eq8():
    sys_, con = sp.SphericalPendulum(), sp.orbit_constraint()
    for q, qd, t in _random_states(20, 3):
        Qc = s.reference_control_force(sys_, con, q, qd, t)
        np.testing.assert_allclose(Qc, eq54(q, qd), rtol=1e-9, atol=1e-9)


def test_eq64_autodiff_matches_hand_derivation():
    con = tp.energy_constraint()
    g, L1 = 9.81, 1.0
    for q, qd, t in _random_states(20, 3):
        A, b = con.matrices(q, qd, t)
        th, thd = float(q[0]), float(qd[0])
        A_ref = np.array([[L1**2 * thd, 0.0, 0.0]])
        alpha = 0.1 * np.linalg.norm(A_ref, 2) ** 2
        b_ref = -g * L1 * np.sin(th) * thd - alpha * (0.5 * L1**2 * thd**2 - g * L1 * np.cos(th))
        np.testing.assert_allclose(A, A_ref, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(b, [b_ref], rtol=1e-12, atol=1e-12)


def test_holonomic_time_dependent_constraint():
    """φ = q₀ − sin t: φ̈ = q̈₀ + sin t, so A = [1, 0], b = −sin t − α(q̇₀ − cos t) − β(q₀ − sin t)."""
    con = HolonomicConstraint(phi=lambda q, t: q[0] - jnp.sin(t), alpha=2.0, beta=3.0)
    q, qd, t = jnp.array([0.3, -1.0]), jnp.array([0.7, 2.0]), 1.1
    A, b = con.matrices(q, qd, t)
    np.testing.assert_allclose(A, [[1.0, 0.0]])
    ref = -np.sin(t) - 2.0 * (0.7 - np.cos(t)) - 3.0 * (0.3 - np.sin(t))
    np.testing.assert_allclose(b, [ref], rtol=1e-12)


def test_constraint_set_stacks_mixed_rows():
    hol = sp.orbit_constraint()
    non = NonholonomicConstraint(phi=lambda q, qd, t: qd[0] + qd[1], alpha=1.5)
    both = ConstraintSet([hol, non])
    q, qd = jnp.array([1.0, 0.5, -2.0]), jnp.array([0.2, -0.1, 0.3])
    A, b = both.matrices(q, qd, 0.0)
    A1, b1 = hol.matrices(q, qd, 0.0)
    np.testing.assert_allclose(A, np.vstack([A1, [[1.0, 1.0, 0.0]]]))
    np.testing.assert_allclose(b, np.concatenate([b1, [-1.5 * 0.1]]))
    assert both.is_holonomic == (True, False)


def test_fecm_satisfies_constraint_and_minimises_gauss_cost():
    """Eq. (7) satisfies A q̈ = b and no other solution of Eq. (5) has lower cost Eq. (6)."""
    sys_, con = tp.TriplePendulum(), tp.energy_constraint()
    for q, qd, t in _random_states(5, 3, scale=1.0):
        M = sys_.mass_matrix(q, t)
        M_inv = sys_.inverse_mass_matrix(q, t)
        a = sys_.acceleration(q, qd, t)
        A, b = con.matrices(q, qd, t)
        qdd = constrained_acceleration(M_inv, a, A, b)
        np.testing.assert_allclose(A @ qdd, b, rtol=1e-10, atol=1e-10)
        J0 = fecm_cost(M, qdd, a)
        P = np.eye(3) - np.linalg.pinv(A) @ A
        for _ in range(10):
            other = qdd + P @ RNG.normal(size=3)  # Eq. (5) with another h
            assert fecm_cost(M, other, a) >= J0 - 1e-12


def test_constraint_force_finite_and_differentiable_where_A_loses_rank():
    """Triple pendulum at θ̇₁ = 0: A = 0, so Q^c = 0, with a finite gradient."""
    sys_, con = tp.TriplePendulum(), tp.energy_constraint()
    q, qd = jnp.array([1.0, 0.2, -0.3]), jnp.array([0.0, 0.4, 0.1])
    Qc = s.reference_control_force(sys_, con, q, qd, 0.0)
    np.testing.assert_array_equal(Qc, jnp.zeros(3))
    jac = jax.jacfwd(lambda v: s.reference_control_force(sys_, con, q, v, 0.0))(qd)
    assert np.all(np.isfinite(jac))
    grad = jax.grad(lambda v: jnp.sum(s.reference_control_force(sys_, con, q, v, 0.0)))(qd)
    assert np.all(np.isfinite(grad))
    # a rank-deficient 2×2 case: two copies of the same requirement
    twice = ConstraintSet([sp.orbit_constraint(), sp.orbit_constraint()])
    sph = sp.SphericalPendulum()
    q3, qd3 = jnp.array([1.0, 0.5, -2.0]), jnp.array([0.2, -0.1, 0.3])
    np.testing.assert_allclose(
        s.reference_control_force(sph, twice, q3, qd3, 0.0),
        s.reference_control_force(sph, sp.orbit_constraint(), q3, qd3, 0.0), rtol=1e-8)


@pytest.mark.parametrize("g", [0.0, 2.5, 1e-8])
def test_symmetric_pinv_scalar(g):
    G = jnp.array([[g]])
    expected = 0.0 if g == 0.0 else 1.0 / g
    np.testing.assert_allclose(symmetric_pinv(G), [[expected]])
    assert np.isfinite(jax.grad(lambda x: symmetric_pinv(x.reshape(1, 1))[0, 0])(jnp.asarray(g)))


def test_symmetric_pinv_matches_numpy_on_rank_deficient():
    B = RNG.normal(size=(3, 1))
    G = jnp.asarray(B @ B.T)  # rank 1
    np.testing.assert_allclose(symmetric_pinv(G), np.linalg.pinv(np.asarray(G)), rtol=1e-10, atol=1e-12)


def test_symmetric_pinv_2x2_closed_form_matches_the_eigendecomposition():
    """The 2×2 closed form (no eigh) equals ``jnp.linalg.pinv(hermitian=True)`` on PSD, indefinite,
    rank-1, nearly singular (both sides of the cutoff) and zero matrices; its derivative equals
    the eigendecomposition's on full-rank ones."""
    mats = []
    for _ in range(30):
        A = RNG.normal(size=(2, 3))
        mats.append(A @ np.diag(RNG.uniform(0.2, 5.0, 3)) @ A.T)
        S = RNG.normal(size=(2, 2))
        mats.append(S + S.T)  # indefinite
    v = RNG.normal(size=2)
    mats += [np.outer(v, v), -np.outer(v, v), np.zeros((2, 2)), np.diag([3.0, 0.0]),
             np.array([[1.0, 1.0], [1.0, 1.0 + 1e-15]]), np.array([[1.0, 1.0], [1.0, 1.0 + 1e-12]]),
             np.diag([1.0, 1e-300])]
    for G in mats:  # full rank: both agree to round-off times the condition number
        ref = np.asarray(jnp.linalg.pinv(jnp.asarray(G), hermitian=True))
        out = np.asarray(symmetric_pinv(jnp.asarray(G)))
        cond = np.linalg.cond(G) if np.linalg.matrix_rank(G) == 2 else 1.0
        np.testing.assert_allclose(out, ref, rtol=0, atol=1e-14 * cond * (np.max(np.abs(ref)) + 1.0))
    for G in mats[:10]:
        f = lambda x: jnp.sum(symmetric_pinv(x) * jnp.arange(1.0, 5.0).reshape(2, 2))  # noqa: E731
        g = lambda x: jnp.sum(jnp.linalg.pinv(x, hermitian=True) * jnp.arange(1.0, 5.0).reshape(2, 2))  # noqa: E731
        np.testing.assert_allclose(jax.grad(f)(jnp.asarray(G)), jax.grad(g)(jnp.asarray(G)), rtol=1e-7, atol=1e-9)


def test_constraint_force_is_invariant_to_row_scaling():
    """Eq. (8) with (cA, cb) equals that with (A, b) — why E₁/m₁ may stand for E₁ in Eq. (64)."""
    sys_ = tp.TriplePendulum()
    q, qd = jnp.array([0.4, 0.2, -0.3]), jnp.array([0.7, 0.4, 0.1])
    M_inv, a = sys_.inverse_mass_matrix(q, 0.0), sys_.acceleration(q, qd, 0.0)
    A, b = tp.energy_constraint().matrices(q, qd, 0.0)
    np.testing.assert_allclose(constraint_force(M_inv, a, 3.7 * A, 3.7 * b),
                               constraint_force(M_inv, a, A, b), rtol=1e-12)


def test_lagrangian_autodiff_matches_eqs_60_61():
    """The hand-written triple pendulum (Eqs. (60)-(61)) equals LagrangianSystem by autodiff."""
    p = {"m1": 1.1, "m2": 1.8, "m3": 3.3, "g": 10.3, "l1": 1.0, "l2": 1.5, "l3": 2.0}
    hand = tp.TriplePendulum(**p)
    auto = s.LagrangianSystem(lagrangian=tp.lagrangian, params={k: jnp.asarray(v) for k, v in p.items()})
    for q, qd, t in _random_states(10, 3, scale=1.5):
        np.testing.assert_allclose(auto.mass_matrix(q, t), hand.mass_matrix(q, t), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(auto.forces(q, qd, t), hand.forces(q, qd, t), rtol=1e-10, atol=1e-10)


def test_lagrangian_with_drag_matches_spherical_pendulum_tangent_dynamics():
    """A free particle L = ½ m |v|² − m g z with drag as Q_nc gives M = m I and Q = m(gravity + drag)."""

    def lag(q, qd, t, p):
        return 0.5 * p["m"] * qd @ qd - p["m"] * p["g"] * q[2]

    def drag(q, qd, t, p):
        return -0.5 * p["cd"] * p["s"] * p["rho"] * jnp.linalg.norm(qd) * qd

    p = {"m": 5.0, "g": 9.0, "cd": 0.6, "s": 0.01 * np.pi, "rho": 1.2754}
    sys_ = s.LagrangianSystem(lagrangian=lag, params=p, nonconservative_forces=drag)
    q, qd = jnp.array([1.0, 2.0, -1.0]), jnp.array([0.3, -0.2, 0.5])
    np.testing.assert_allclose(sys_.mass_matrix(q, 0.0), 5.0 * np.eye(3))
    ref = np.array([0, 0, -5.0 * 9.0]) - 0.5 * 0.6 * 0.01 * np.pi * 1.2754 * np.linalg.norm(qd) * np.asarray(qd)
    np.testing.assert_allclose(sys_.forces(q, qd, 0.0), ref, rtol=1e-12)
