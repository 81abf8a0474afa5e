"""Controller laws against their PID forms, the Lyapunov conditions, and gain validation."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import smcjax as s
from smcjax.control.controllers import controller_gain_keys

RNG = np.random.default_rng(1)
N = 3


def _errors(scale=1.0):
    return tuple(jnp.asarray(RNG.normal(size=N) * scale) for _ in range(3))


def _spd(n, lo=0.5, hi=4.0):
    Q, _ = np.linalg.qr(RNG.normal(size=(n, n)))
    return jnp.asarray(Q @ np.diag(RNG.uniform(lo, hi, n)) @ Q.T)


DIAG = dict(b=jnp.array([10.0, 8.0, 12.0]), k=jnp.array([5.0, 0.0, 3.0]), gamma=2.0, eps=1e-3,
            mu_min=0.1, mu_max=0.3, eta=0.7)


def test_diagonal_smc_equals_its_pid_form_eq38():
    ctrl = s.DiagonalSMC(**DIAG)
    M = jnp.diag(jnp.array([5.0, 4.0, 6.0]))
    for _ in range(20):
        e, ed, ei = _errors()
        u, _ = ctrl(e, ed, ei, M, jnp.linalg.inv(M), jnp.zeros(0))
        gp, gi, gd = ctrl.pid_gains(e, ed, ei)
        np.testing.assert_allclose(u, (gp * e + gi * ei + gd * ed) / jnp.diagonal(M), rtol=1e-12)


def test_matrix_smc_equals_its_pid_form_eq47():
    ctrl = s.MatrixSMC(b=10.0, k=10.0, gamma=40.0, eps=1e-2, lambda_max=30.0, eta=50.0)
    M = _spd(N)
    for _ in range(10):
        e, ed, ei = _errors(1e-3)
        u, _ = ctrl(e, ed, ei, M, jnp.linalg.inv(M), jnp.zeros(0))
        gp, gi, gd = ctrl.pid_gains(e, ed)
        np.testing.assert_allclose(M @ u, gp * e + gi * ei + gd * ed, rtol=1e-10)
        w = 10.0 * ed + 10.0 * e
        rho = 30.0 * 40.0 / 1e-2 + 30.0 * np.max(np.abs(w)) / 1e-2 + 50.0  # Eq. (48)
        np.testing.assert_allclose(-gd, rho * np.ones(N), rtol=1e-12)


def test_sign_smc_eq30_31_by_hand():
    ctrl = s.SignSMC(b=10.0, k=5.0, gamma=2.0, mu_min=0.1, mu_max=0.3)
    e, ed, ei = jnp.array([1e-3, -2e-3, 0.0]), jnp.array([0.01, 0.02, -0.03]), jnp.array([0.0, 1e-4, 2e-4])
    m = 5.0
    u, _ = ctrl(e, ed, ei, m * jnp.eye(3), jnp.eye(3) / m, jnp.zeros(0))
    w = 10 * np.asarray(ed) + 5 * np.asarray(e)
    sv = np.asarray(ed) + 10 * np.asarray(e) + 5 * np.asarray(ei)
    K = (2 + (1 - np.sqrt(0.1 / 0.3)) * np.abs(w)) / 0.1
    np.testing.assert_allclose(u, -(w / np.sqrt(0.03) + K * np.sign(sv)) / m, rtol=1e-12)


def test_diagonal_smc_makes_vdot_negative_outside_boundary_layer_eq36():
    """For any μ_i with μ_m < 1/μ_i < μ_M and |δq̈_i| < Γ: s_i ṡ_i < 0 when |s_i| > ε (Eq. (36))."""
    ctrl = s.DiagonalSMC(**DIAG)
    checked = 0
    for _ in range(300):
        e, ed, ei = _errors(1e-2)
        sv = s.sliding_surface(e, ed, ei, DIAG["b"], DIAG["k"])
        m = jnp.asarray(RNG.uniform(1, 10, N))
        mu = 1.0 / RNG.uniform(0.1 + 1e-6, 0.3 - 1e-6, N)  # actual masses within the bounds
        dq = RNG.uniform(-2.0, 2.0, N) * 0.999
        u, _ = ctrl(e, ed, ei, jnp.diag(m), jnp.diag(1 / m), jnp.zeros(0))
        sdot = dq + np.asarray(m) / mu * np.asarray(u) + DIAG["b"] * ed + DIAG["k"] * e
        outside = np.abs(sv) > DIAG["eps"]
        assert np.all((np.asarray(sv) * sdot)[outside] < 0)
        checked += outside.sum()
    assert checked > 100


def test_matrix_smc_makes_vdot_negative_outside_boundary_layer_eq43():
    """For SPD M_a with ‖M_a‖₂ < λ_M and ‖δq̈‖∞ < Γ: sᵀṡ < 0 when all |s_i| > ε (Eqs. (43)-(45))."""
    lam, gamma, eps = 30.0, 40.0, 1e-2
    ctrl = s.MatrixSMC(b=10.0, k=10.0, gamma=gamma, eps=eps, lambda_max=lam, eta=50.0)
    checked = 0
    for _ in range(200):
        e, ed, ei = _errors(0.05)
        sv = np.asarray(s.sliding_surface(e, ed, ei, 10.0, 10.0))
        if not np.all(np.abs(sv) > eps):
            continue
        M, Ma = _spd(N), _spd(N, 0.5, lam * 0.999)
        dq = RNG.uniform(-gamma, gamma, N) * 0.999
        u, _ = ctrl(e, ed, ei, M, jnp.linalg.inv(M), jnp.zeros(0))
        sdot = dq + np.linalg.solve(Ma, M @ u) + 10.0 * np.asarray(ed) + 10.0 * np.asarray(e)
        assert sv @ sdot < 0
        checked += 1
    assert checked > 50


def test_pluggable_switching_function():
    e, ed, ei = _errors()
    M = jnp.eye(N) * 2.0
    base = s.DiagonalSMC(**{**DIAG, "eta": 0.0})
    lin = s.DiagonalSMC(**{**DIAG, "eta": 0.0}, switching=s.LinearSwitching(0.7))
    ref = s.DiagonalSMC(**DIAG)
    args = (e, ed, ei, M, jnp.linalg.inv(M), jnp.zeros(0))
    np.testing.assert_allclose(lin(*args)[0], ref(*args)[0], rtol=1e-12)
    cub = s.DiagonalSMC(**{**DIAG, "eta": 0.0}, switching=s.CubicSwitching(3.0))
    sv = s.sliding_surface(e, ed, ei, DIAG["b"], DIAG["k"])
    np.testing.assert_allclose(cub(*args)[0] - base(*args)[0], -3.0 * sv**3 / 2.0, rtol=1e-10)


def test_controllers_are_pure_and_differentiable():
    e, ed, ei = _errors(1e-3)
    M = _spd(N)

    def out(gamma):
        c = s.MatrixSMC(b=10.0, k=10.0, gamma=gamma, eps=1e-2, lambda_max=30.0)
        return jnp.sum(c(e, ed, ei, M, jnp.linalg.inv(M), jnp.zeros(0))[0])

    g = jax.grad(out)(40.0)
    fd = (out(40.0 + 1e-4) - out(40.0 - 1e-4)) / 2e-4
    np.testing.assert_allclose(g, fd, rtol=1e-6)
    batched = jax.vmap(out)(jnp.array([10.0, 20.0, 40.0]))
    np.testing.assert_allclose(batched[2], out(40.0), rtol=1e-12)


def test_super_twisting_has_state():
    c = s.SuperTwistingSMC(b=10.0, k=5.0, gamma=2.0, mu_min=0.1, mu_max=0.3)
    z = c.init_state(N)
    assert z.shape == (N,)
    e, ed, ei = _errors()
    _, zd = c(e, ed, ei, jnp.eye(N), jnp.eye(N), z)
    c1, c2 = c.gains()
    np.testing.assert_allclose(zd, c2 * np.sign(s.sliding_surface(e, ed, ei, 10.0, 5.0)))
    np.testing.assert_allclose(c2, 1.1 * 2.0 / 0.1)


@pytest.mark.parametrize(
    "cls, gains, bad, message",
    [
        (s.DiagonalSMC, DIAG, {"eps": 0.0}, "'eps'"),
        (s.DiagonalSMC, DIAG, {"eps": -1e-3}, "'eps'"),
        (s.DiagonalSMC, DIAG, {"gamma": 0.0}, "'gamma'"),
        (s.DiagonalSMC, DIAG, {"mu_min": 0.3, "mu_max": 0.3}, "mu_min < mu_max"),
        (s.DiagonalSMC, DIAG, {"mu_min": 0.5}, "mu_min < mu_max"),
        (s.DiagonalSMC, DIAG, {"mu_min": -0.1}, "'mu_min'"),
        (s.DiagonalSMC, DIAG, {"b": jnp.array([1.0, 0.0, 1.0])}, "'b'"),
        (s.DiagonalSMC, DIAG, {"k": -1.0}, "'k'"),
        (s.DiagonalSMC, DIAG, {"eta": -0.1}, "'eta'"),
        (s.DiagonalSMC, DIAG, {"eps": float("nan")}, "finite"),
        (s.MatrixSMC, dict(b=1.0, k=1.0, gamma=1.0, eps=1.0, lambda_max=1.0), {"lambda_max": 0.0}, "'lambda_max'"),
        (s.SignSMC, dict(b=1.0, k=1.0, gamma=1.0, mu_min=0.1, mu_max=0.3), {"mu_max": 0.05}, "mu_min < mu_max"),
        (s.BoundaryLayerSMC, dict(b=1.0, k=1.0, gamma=1.0, mu_min=0.1, mu_max=0.3), {"eps": 0.0}, "'eps'"),
        (s.PID, dict(kp=-1.0, ki=-1.0, kd=-1.0), {"kp": 1200.0}, "'kp'"),
    ],
)
def test_invalid_gains_are_rejected_with_the_parameter_name(cls, gains, bad, message):
    with pytest.raises(ValueError, match=message.replace("(", r"\(")):
        cls(**{**gains, **bad})


def test_make_controller_errors_name_the_problem():
    with pytest.raises(ValueError, match="unknown controller 'smc'"):
        s.make_controller("smc", {})
    with pytest.raises(ValueError, match="has no gain"):
        s.make_controller("pid", {"kp": -1.0, "ki": -1.0, "kd": -1.0, "b": 1.0})
    with pytest.raises(ValueError, match="needs gain"):
        s.make_controller("diag-smc", {"b": 1.0})
    assert set(controller_gain_keys("matrix-smc")) == {"b", "k", "gamma", "eps", "lambda_max", "eta"}


def test_gain_shape_mismatch_is_reported():
    c = s.DiagonalSMC(**{**DIAG, "b": jnp.ones(4)})
    with pytest.raises(ValueError, match=r"'b' must be a scalar or have shape \(3,\)"):
        c.check_dimension(3)
