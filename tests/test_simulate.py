"""Invariants of the coupled simulation: vmap == loop, grad == FD, no recompiles, flags, errors."""

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import smcjax as s

EX = s.get_example("spherical-pendulum")
T1, DT = 0.2, 1e-4
DIAG = EX.gains["diag-smc"]


@pytest.fixture(scope="module")
def problem():
    return EX.problem()


def test_vmap_over_draws_equals_loop_of_single_runs(problem):
    params = {"m": jnp.array([6.0, 5.2, 4.4]), "g": jnp.array([9.81, 9.5, 9.0]),
              "cd": jnp.array([0.47, 0.7, 0.5])}
    ctrl = s.make_controller("diag-smc", DIAG)
    batch = s.simulate_batch(s.example_builder(EX), params, ctrl, t1=T1, dt=DT)
    for i in range(3):
        one = s.simulate(EX.problem(actual={k: float(v[i]) for k, v in params.items()}), ctrl, t1=T1, dt=DT)
        for key, val in one.metrics.to_dict().items():
            # e = q_c − q is a difference of O(1) states, so vmap's different fusion shows up
            # as ~1e-15 absolute (1e-10 relative) differences in error metrics
            np.testing.assert_allclose(np.asarray(getattr(batch.metrics, key))[i], val,
                                       rtol=1e-9, atol=1e-13, err_msg=key)
        assert int(batch.num_steps[i]) == int(one.num_steps) == round(T1 / DT)


def test_vmap_over_gains(problem):
    gammas = jnp.array([1.0, 2.0, 4.0])
    ctrls = eqx.filter_vmap(lambda g: s.DiagonalSMC(**{**DIAG, "gamma": g}))(gammas)
    batch = s.simulate_batch(lambda p: problem, jnp.zeros(3), ctrls, batch_controller=True, t1=T1, dt=DT)
    single = s.simulate(problem, s.DiagonalSMC(**{**DIAG, "gamma": 4.0}), t1=T1, dt=DT)
    np.testing.assert_allclose(batch.metrics.max_abs_error[2], single.metrics.max_abs_error, rtol=1e-9, atol=1e-13)
    # a larger Γ gives smaller errors (Sect. 4.1, Fig. 15)
    assert np.all(np.diff(np.asarray(batch.metrics.max_abs_error), axis=0) < 0)


def _central_fd(f, x, h):
    return (f(x + h) - f(x - h)) / (2 * h)


@pytest.mark.parametrize("name, key, x0", [("pid", "kd", -45.0), ("diag-smc", "gamma", 2.0)])
def test_grad_of_metric_matches_finite_differences(problem, name, key, x0):
    def loss(x):
        gains = {**EX.gains[name], key: x}
        ctrl = s.make_controller(name, gains) if not isinstance(x, jax.core.Tracer) else \
            s.CONTROLLERS[name](**gains)
        m = s.simulate(problem, ctrl, t1=T1, dt=DT).metrics
        return jnp.sum(m.integral_squared_error) * 1e6 + jnp.sum(m.control_cost)

    g = jax.grad(loss)(x0)
    fd = _central_fd(loss, x0, 1e-4 * abs(x0))
    np.testing.assert_allclose(g, fd, rtol=1e-4)


def test_grad_wrt_actual_parameter(problem):
    ctrl = s.make_controller("diag-smc", DIAG)

    def loss(m):
        return jnp.sum(s.simulate(EX.problem(actual={"m": m}), ctrl, t1=T1, dt=DT).metrics.control_cost)

    np.testing.assert_allclose(jax.grad(loss)(6.0), _central_fd(loss, 6.0, 1e-4), rtol=1e-5)


class _CountingDiagonalSMC(s.DiagonalSMC):
    def __call__(self, *args):
        _TRACES.append(1)
        return super().__call__(*args)


_TRACES: list = []


def test_no_recompile_when_only_values_change():
    gains = dict(DIAG)
    s.simulate(EX.problem(), _CountingDiagonalSMC(**gains), t1=0.01, dt=DT)
    traced = len(_TRACES)
    assert traced > 0
    s.simulate(EX.problem(actual={"m": 5.5, "g": 9.7}), _CountingDiagonalSMC(**{**gains, "gamma": 3.0, "eps": 2e-3}),
               t1=0.01, dt=DT)
    assert len(_TRACES) == traced, "new gain/parameter values must not retrace simulate"
    s.simulate(EX.problem(), _CountingDiagonalSMC(**gains), t1=0.02, dt=DT)
    assert len(_TRACES) > traced, "a new horizon is compile-time configuration (sanity check of the counter)"


def test_diverged_draw_is_flagged_and_others_unchanged(problem):
    ctrl = s.make_controller("diag-smc", DIAG)
    good = {"m": jnp.array([6.0, 5.0]), "g": jnp.array([9.81, 9.81]), "cd": jnp.array([0.47, 0.47])}
    bad = {k: v.at[1].set(jnp.nan) if k == "cd" else v for k, v in good.items()}
    r_good = s.simulate_batch(s.example_builder(EX), good, ctrl, t1=0.02, dt=DT)
    r_bad = s.simulate_batch(s.example_builder(EX), bad, ctrl, t1=0.02, dt=DT)
    assert not bool(r_good.diverged.any())
    assert r_bad.diverged.tolist() == [False, True]
    np.testing.assert_array_equal(r_bad.metrics.max_abs_error[0], r_good.metrics.max_abs_error[0])


def test_metrics_agree_with_saved_trajectory(problem):
    ctrl = s.make_controller("diag-smc", DIAG)
    ts = jnp.linspace(0.0, T1, round(T1 / DT) + 1)
    r = s.simulate(problem, ctrl, t1=T1, dt=DT, save_ts=ts)
    tr = r.trajectory
    np.testing.assert_allclose(r.metrics.max_abs_error, np.max(np.abs(tr.e), axis=0), rtol=1e-9)
    np.testing.assert_allclose(r.metrics.max_abs_control, np.max(np.abs(tr.u), axis=0), rtol=1e-9)
    np.testing.assert_allclose(r.metrics.total_variation, np.sum(np.abs(np.diff(tr.u, axis=0)), axis=0), rtol=1e-8)
    np.testing.assert_allclose(r.metrics.max_uncertainty_inf_norm, np.max(np.abs(tr.dqdd)), rtol=1e-9)
    trap = np.sum(0.5 * (np.abs(tr.u[1:]) + np.abs(tr.u[:-1])) * DT, axis=0)
    np.testing.assert_allclose(r.metrics.control_cost, trap, rtol=1e-3)
    np.testing.assert_allclose(tr.Qu, 5.0 * tr.u, rtol=1e-12)  # Q^u = M u with M = m I
    np.testing.assert_allclose(r.metrics.final_constraint_residual, tr.residual[-1], rtol=1e-9)


def test_adaptive_and_fixed_step_agree(problem):
    ctrl = s.make_controller("pid", EX.gains["pid"])
    fixed = s.simulate(problem, ctrl, t1=T1, dt=DT)
    adapt = s.simulate(problem, ctrl, t1=T1, dt=None, rtol=1e-9, atol=1e-12)
    assert adapt.status_name() == "successful"
    # extrema are sampled at accepted-step endpoints, which differ between the two grids
    np.testing.assert_allclose(adapt.metrics.max_abs_error, fixed.metrics.max_abs_error, rtol=2e-4)
    np.testing.assert_allclose(adapt.metrics.control_cost, fixed.metrics.control_cost, rtol=1e-6)


def test_max_steps_reached_is_reported_not_raised(problem):
    r = s.simulate(problem, s.make_controller("pid", EX.gains["pid"]), t1=T1, dt=None, rtol=1e-10,
                   atol=1e-12, max_steps=5)
    assert r.status_name() == "max_steps_reached" and bool(r.diverged)


def test_bad_inputs_fail_early_with_clear_messages(problem):
    ctrl = s.make_controller("pid", EX.gains["pid"])
    with pytest.raises(ValueError, match="positive definite"):
        bad = s.LagrangianSystem(lagrangian=lambda q, qd, t, p: 0.5 * p * qd @ qd, params=jnp.asarray(-1.0))
        s.TrackingProblem(nominal=bad, actual=bad, constraint=problem.constraint,
                          q0=problem.q0, qd0=problem.qd0)
    with pytest.raises(ValueError, match="same length"):
        s.TrackingProblem(nominal=problem.nominal, actual=problem.actual,
                          constraint=problem.constraint, q0=problem.q0, qd0=jnp.zeros(2))
    with pytest.raises(ValueError, match="'m'"):
        s.SphericalPendulum(m=-5.0)
    with pytest.raises(ValueError, match="rtol and atol"):
        s.simulate(problem, ctrl, t1=T1, rtol=1e-6)
    with pytest.raises(ValueError, match="dt > 0"):
        s.simulate(problem, ctrl, t1=T1, dt=None)
    with pytest.raises(ValueError, match="t1 > t0"):
        s.simulate(problem, ctrl, t1=0.0)
    with pytest.raises(ValueError, match="unknown actual parameter"):
        EX.problem(actual={"mass": 6.0})
    with pytest.raises(ValueError, match="unknown system"):
        s.get_example("double-pendulum")


def test_implicit_solver_runs_through_the_monitor_wrapper(problem):
    ctrl = s.make_controller("diag-smc", DIAG)
    r = s.simulate(problem, ctrl, t1=0.02, dt=1e-3, solver=diffrax.Kvaerno5(), rtol=1e-8, atol=1e-10)
    ref = s.simulate(problem, ctrl, t1=0.02, dt=1e-5)
    assert r.status_name() == "successful"
    np.testing.assert_allclose(r.metrics.max_abs_error, ref.metrics.max_abs_error, rtol=1e-3)


def test_imex_solver_is_refused_with_a_clear_error(problem):
    with pytest.raises(ValueError, match="IMEX solver KenCarp4"):
        s.simulate(problem, s.make_controller("diag-smc", DIAG), t1=0.01, rtol=1e-6, atol=1e-9,
                   solver=diffrax.KenCarp4())
