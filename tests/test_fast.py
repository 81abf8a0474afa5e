"""The fixed-step batched kernel (smcjax.batch.fixed_step) against the diffrax path (jax.vmap of simulate).

Tolerance: both paths apply the same Butcher tableau on the same grid; they differ only in
floating-point association (stage sums, the same t_k = t₀ + (t₁ − t₀)k/n), i.e. a few
ε·|q| ≈ 1e-15 per step on states of size |q| ≈ 3, and the closed loop is contracting so the
round-off does not grow.  Measured differences are ≤ 1e-9 of each metric's scale (max|e| ≈ 2e-5
is itself a difference q_c − q of O(1) numbers, hence the scale-relative test).  A real bug —
a wrong coefficient, a missing stage, one step too few (ΔE changes by h|u| ≈ 2e-3 relative) —
is orders of magnitude above 1e-8.
"""

import diffrax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from smcjax.batch import example_builder, fixed_step_eligible, simulate_batch
from smcjax.batch.fixed_step import (
    fixed_grid_steps,
    lane_rhs,
    simulate_fixed_step_batch_from_params,
    tableau_of,
)
from smcjax.closedloop.metrics import METRIC_INFO
from smcjax.closedloop.signals import DYNAMIC_FIELDS, closed_loop_signals, initial_state, vector_field
from smcjax.control.controllers import make_controller
from smcjax.systems import get_example

RTOL = 1e-8  # of each metric's largest magnitude over the batch (see module docstring)


def assert_metrics_close(fast, ref, lanes, rtol=RTOL):
    for key in METRIC_INFO:
        a = np.asarray(getattr(fast.metrics, key))[lanes]
        b = np.asarray(getattr(ref.metrics, key))[lanes]
        scale = np.max(np.abs(b)) + 1e-300
        err = np.max(np.abs(a - b)) / scale
        assert err <= rtol, f"{key}: scaled difference {err:.3g} > {rtol:g}\nfast={a}\nref={b}"


@pytest.fixture(scope="module")
def spherical():
    ex = get_example("spherical-pendulum")
    act = ex.actual_params
    # lanes: paper actual, two perturbed draws, a NaN mass, and a tiny actual mass (drag rate
    # ~ C_D S ρ|v|/(2m) ≈ 2e4 /s: DP5 with h = 1e-4 is unstable there, the lane blows up)
    m = jnp.array([act["m"], 0.9 * act["m"], 1.1 * act["m"], jnp.nan, 1e-6])
    params = {
        "m": m,
        "g": jnp.array([act["g"], 9.5, 10.2, act["g"], act["g"]]),
        "cd": jnp.array([act["cd"], 0.4, 0.55, act["cd"], act["cd"]]),
    }
    ctrl = make_controller("diag-smc", ex.gains["diag-smc"])
    build = example_builder(ex)
    kw = dict(t1=0.05, dt=1e-4)
    fast = simulate_batch(build, params, ctrl, method="fixed-step", **kw)
    ref = simulate_batch(build, params, ctrl, method="diffrax", **kw)
    return dict(ex=ex, params=params, ctrl=ctrl, build=build, kw=kw, fast=fast, ref=ref)


def test_spherical_dopri5_matches_diffrax(spherical):
    fast, ref = spherical["fast"], spherical["ref"]
    assert_metrics_close(fast, ref, lanes=[0, 1, 2])
    np.testing.assert_array_equal(fast.num_steps, ref.num_steps)
    np.testing.assert_array_equal(fast.num_steps, 500)
    np.testing.assert_array_equal(fast.status[:3], ref.status[:3])
    np.testing.assert_allclose(fast.final_state.qc[:3], ref.final_state.qc[:3], rtol=0, atol=1e-12)


def test_nan_and_diverging_draws_are_flagged_and_isolated(spherical):
    fast, ref = spherical["fast"], spherical["ref"]
    assert list(np.asarray(fast.diverged)) == [False, False, False, True, True]
    np.testing.assert_array_equal(fast.diverged, ref.diverged)
    # the same draws without the bad lanes give the same numbers on lanes 0..2
    p = {k: v.at[3:].set(v[0]) for k, v in spherical["params"].items()}
    clean = simulate_batch(spherical["build"], p, spherical["ctrl"], method="fixed-step",
                           **spherical["kw"])
    assert not np.any(clean.diverged)
    assert_metrics_close(fast, clean, lanes=[0, 1, 2], rtol=1e-13)


def test_auto_picks_the_kernel_for_fixed_step(spherical):
    auto = simulate_batch(spherical["build"], spherical["params"], spherical["ctrl"],
                          **spherical["kw"])
    for key in METRIC_INFO:  # bitwise: the same compiled kernel
        np.testing.assert_array_equal(
            getattr(auto.metrics, key), getattr(spherical["fast"].metrics, key)
        )
    assert fixed_step_eligible(dict(t1=1.0, dt=1e-4))[0]
    assert fixed_step_eligible(dict(t1=1.0, dt=1e-4, solver=diffrax.Tsit5()))[0]
    assert not fixed_step_eligible(dict(t1=1.0, dt=None, rtol=1e-6, atol=1e-9))[0]
    assert not fixed_step_eligible(dict(t1=1.0, dt=1e-4, save_ts=jnp.linspace(0, 1, 3)))[0]
    assert not fixed_step_eligible(dict(t1=1.0, dt=1e-4, solver=diffrax.Kvaerno5()))[0]
    assert not fixed_step_eligible(dict(t1=1.0, dt=1e-4, max_steps=10))[0]


def test_chunks_give_the_same_result(spherical):
    chunked = simulate_fixed_step_batch_from_params(
        spherical["build"], spherical["params"], spherical["ctrl"], chunk_size=2, **spherical["kw"]
    )
    assert chunked.num_steps.shape == (5,)
    assert_metrics_close(chunked, spherical["fast"], lanes=[0, 1, 2], rtol=1e-13)
    np.testing.assert_array_equal(chunked.diverged, spherical["fast"].diverged)


def test_triple_pendulum_matrix_smc_matches_diffrax():
    ex = get_example("triple-pendulum")
    act = ex.actual_params
    params = {k: jnp.array([v, 0.95 * v]) for k, v in act.items()}
    ctrl = make_controller("matrix-smc", ex.gains["matrix-smc"])
    kw = dict(t1=0.004, dt=1e-5)  # explicit steps must be ~1e-5 here (ρ ≈ 1.2e5)
    build = example_builder(ex)
    fast = simulate_batch(build, params, ctrl, method="fixed-step", **kw)
    ref = simulate_batch(build, params, ctrl, method="diffrax", **kw)
    assert not np.any(fast.diverged)
    assert_metrics_close(fast, ref, lanes=[0, 1])
    np.testing.assert_array_equal(fast.num_steps, ref.num_steps)


def test_non_fsal_tableau_clipped_last_step_and_batched_controller():
    """Heun (not FSAL), a dt that does not divide t1 (293 uniform steps), super-twisting's own state.

    Super-twisting's sgn(s) is discontinuous: where s crosses 0 a round-off difference can flip
    one sign for one stage, which moves the metrics by up to ~1e-7 of their scale (measured
    6.5e-8 on max|ė|; 1e-6 at h = 3e-4), hence rtol = 1e-6 here instead of 1e-8 — still far
    below the ~1e-3 a missing or wrong stage gives.
    """
    ex = get_example("spherical-pendulum")
    g = ex.gains["super-twisting"]
    ctrl = jax.tree_util.tree_map(
        lambda *x: jnp.stack(x),
        make_controller("super-twisting", g),
        make_controller("super-twisting", {**g, "gamma": 3.0}),
    )
    params = {"m": jnp.array([6.0, 5.5])}
    kw = dict(t1=0.0205, dt=7e-5, solver=diffrax.Heun())
    build = example_builder(ex)
    fast = simulate_batch(build, params, ctrl, batch_controller=True, method="fixed-step", **kw)
    ref = simulate_batch(build, params, ctrl, batch_controller=True, method="diffrax", **kw)
    assert fixed_grid_steps(0.0, 0.0205, 7e-5) == 293  # 293 steps of 0.0205/293 < dt
    np.testing.assert_array_equal(fast.num_steps, ref.num_steps)
    assert_metrics_close(fast, ref, lanes=[0, 1], rtol=1e-6)
    assert fast.final_state.ctrl.shape == (2, 3)
    assert not np.allclose(fast.metrics.control_cost[0], fast.metrics.control_cost[1])


def test_tableaus_are_consistent():
    for solver in (diffrax.Dopri5(), diffrax.Tsit5(), diffrax.Bosh3(), diffrax.Heun(),
                   diffrax.Midpoint(), diffrax.Ralston(), diffrax.Dopri8(), diffrax.Euler()):
        tab = tableau_of(solver)
        assert np.isclose(sum(tab.b), 1.0)
        for c, row in zip(tab.c, tab.a, strict=True):
            assert np.isclose(c, sum(row))
    assert tableau_of(diffrax.Dopri5()).fsal
    assert not tableau_of(diffrax.Heun()).fsal
    assert tableau_of(diffrax.Kvaerno5()) is None


def test_bad_arguments_raise_clear_errors(spherical):
    b, p, c = spherical["build"], spherical["params"], spherical["ctrl"]
    with pytest.raises(ValueError, match="method must be one of"):
        simulate_batch(b, p, c, method="rk4", t1=0.01)
    with pytest.raises(ValueError, match="Kvaerno5"):
        simulate_batch(b, p, c, method="fixed-step", t1=0.01, solver=diffrax.Kvaerno5())
    with pytest.raises(ValueError, match="chunk_size"):
        simulate_batch(b, p, c, method="fixed-step", t1=0.01, chunk_size=0)
    with pytest.raises(ValueError, match="dt > 0"):
        simulate_batch(b, p, c, method="fixed-step", t1=0.01, dt=-1e-3)
    with pytest.raises(ValueError, match="only apply to 'fixed-step'"):
        simulate_batch(b, p, c, method="diffrax", t1=0.01, unroll=2)


def test_lane_rhs_is_the_closed_loop_vector_field():
    """lane_rhs (shared by the batched kernels) = the diffrax path's vector field, and its
    signals are closed_loop_signals at the same point."""
    ex = get_example("spherical-pendulum")
    problem = ex.problem()
    ctrl = make_controller("super-twisting", ex.gains["super-twisting"])
    y = initial_state(problem, ctrl)
    y = jax.tree_util.tree_map(lambda x: x + 0.01 * jnp.arange(x.size).reshape(x.shape), y)
    t = 0.3
    d, sig = lane_rhs(problem, ctrl, t, tuple(getattr(y, f) for f in DYNAMIC_FIELDS))
    ref = vector_field(t, y, (problem, ctrl))
    assert len(d) == len(DYNAMIC_FIELDS)
    for f, x in zip(DYNAMIC_FIELDS, d, strict=True):
        np.testing.assert_array_equal(x, getattr(ref, f), err_msg=f)
    for a, b in zip(sig, closed_loop_signals(problem, ctrl, t, y), strict=True):
        np.testing.assert_array_equal(a, b)


def test_checkpointed_reverse_mode_equals_plain():
    """checkpoint_every (blocks of B steps, remainder outside) gives the same gradient as no checkpoints."""
    ex = get_example("spherical-pendulum")
    p = {"m": jnp.array([6.0, 6.2]), "g": jnp.array([9.81, 9.8]), "cd": jnp.array([0.47, 0.5])}

    def loss(gamma, every):
        c = make_controller("diag-smc", {**ex.gains["diag-smc"], "gamma": gamma})
        r = simulate_batch(example_builder(ex), p, c, t1=0.01, dt=1e-4, method="fixed-step",
                           checkpoint_every=every, lower_linalg=False)
        return r.metrics.control_cost.sum()

    g_plain = jax.grad(loss)(2.0, None)
    g_ckpt = jax.grad(loss)(2.0, 7)  # 100 steps = 14 blocks of 7 + 2
    assert np.isfinite(g_plain) and g_plain != 0
    np.testing.assert_allclose(g_ckpt, g_plain, rtol=1e-12)


def test_grid_is_uniform_and_shared_when_dt_does_not_divide_t1():
    """t₁ = 2.5 dt: both paths take n = 3 steps of h = t₁/3 (not dt, dt, dt/2, and not diffrax 0.7's
    own dt0-then-(t₁/3) grid).  Euler makes the grid visible: a different grid moves the final
    state by O(h² q̈) ≈ 1e-5, far above the 1e-13 round-off allowed here."""
    ex = get_example("spherical-pendulum")
    params = {"m": jnp.array([6.0, 5.5])}
    ctrl = make_controller("diag-smc", ex.gains["diag-smc"])
    kw = dict(t1=2.5e-3, dt=1e-3, solver=diffrax.Euler())
    build = example_builder(ex)
    fast = simulate_batch(build, params, ctrl, method="fixed-step", **kw)
    ref = simulate_batch(build, params, ctrl, method="diffrax", **kw)
    np.testing.assert_array_equal(fast.num_steps, [3, 3])
    np.testing.assert_array_equal(ref.num_steps, [3, 3])
    np.testing.assert_allclose(fast.final_state.q, ref.final_state.q, rtol=0, atol=1e-13)
    np.testing.assert_allclose(fast.final_state.qd, ref.final_state.qd, rtol=0, atol=1e-12)
    # and the grid is the uniform one: three Euler steps of h = t₁/3 by hand (draw 0)
    problem = build({"m": params["m"][0]})
    y, h = initial_state(problem, ctrl), 2.5e-3 / 3
    for k in range(3):
        dy = vector_field(k * h, y, (problem, ctrl))
        y = jax.tree_util.tree_map(lambda a, b: a + h * b, y, dy)
    for field in ("q", "qd", "qc", "qcd"):
        np.testing.assert_allclose(getattr(fast.final_state, field)[0], getattr(y, field), rtol=0, atol=1e-12)
