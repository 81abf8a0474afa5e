"""The per-draw adaptive batched kernel (smcjax.batch.adaptive) against diffrax and fixed-step references.

Tolerances:

* DP5 kernel vs ``jax.vmap(simulate)`` (diffrax Dopri5 + PIDController, same rtol/atol/dt0):
  both take the same accepted/rejected steps (asserted exactly) with the same tableau; they
  differ in floating-point association only (stage sums, the error norm), which the high-gain
  controller amplifies in u (u ≈ (Γ/ε μ) s: a round-off 1e-16 in q is 1e-12 in u).  Measured:
  ≤ 6e-9 of each metric's scale (total variation); 1e-6 leaves room, while a wrong error weight
  or step rule changes the step count (asserted) and the metrics by ≥ 1e-4.
* Rosenbrock (Rodas5P) vs a fixed-step DP5 reference at h = 1e-5: different methods, so the
  agreement is the accuracy at rtol 1e-6: measured ≤ 2e-4 of each metric's scale; 1e-3 asserted.
"""

import logging

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from smcjax.batch import adaptive_eligible, example_builder, simulate_batch
from smcjax.batch.adaptive import (
    CHECKPOINT_BYTES,
    DEFAULT_ATOL,
    DEFAULT_RTOL,
    MAX_CHECKPOINTS,
    MIN_CHECKPOINTS,
    choose_method,
    default_checkpoints,
    simulate_adaptive_batch_from_params,
    state_bytes,
)
from smcjax.closedloop.metrics import METRIC_INFO
from smcjax.closedloop.simulate import STATUS_NAMES
from smcjax.control.controllers import make_controller
from smcjax.errors import ConfigError
from smcjax.systems import get_example

T1 = 0.1
KW = dict(t1=T1, rtol=1e-6, atol=1e-9, dt0=1e-4)


def scaled_diff(a, b, key, lanes=slice(None)):
    x = np.asarray(getattr(a.metrics, key))[lanes]
    y = np.asarray(getattr(b.metrics, key))[lanes]
    return np.max(np.abs(x - y)) / (np.max(np.abs(y)) + 1e-300)


@pytest.fixture(scope="module")
def sph():
    ex = get_example("spherical-pendulum")
    act = ex.actual_params
    params = {"m": jnp.array([act["m"], 0.9 * act["m"], 1.1 * act["m"], 6.3]),
              "g": jnp.array([act["g"], 9.5, 10.2, 9.9]),
              "cd": jnp.array([act["cd"], 0.4, 0.55, 0.5])}
    ctrl = make_controller("diag-smc", ex.gains["diag-smc"])
    build = example_builder(ex)
    dp5 = simulate_adaptive_batch_from_params(build, params, ctrl, method="dopri5", extrema="steps", **KW)
    return dict(ex=ex, params=params, ctrl=ctrl, build=build, dp5=dp5)


def run_dp5(sph, params, **kw):
    return simulate_adaptive_batch_from_params(sph["build"], params, sph["ctrl"], method="dopri5",
                                               extrema="steps", **{**KW, **kw})


def test_dopri5_kernel_takes_diffraxs_steps(sph):
    ref = simulate_batch(sph["build"], sph["params"], sph["ctrl"], method="diffrax", t1=T1,
                         dt=KW["dt0"], rtol=KW["rtol"], atol=KW["atol"])
    fast = sph["dp5"]
    for name in ("num_steps", "num_accepted_steps", "num_rejected_steps", "status"):
        np.testing.assert_array_equal(getattr(fast, name), getattr(ref, name), err_msg=name)
    assert np.all(np.asarray(fast.num_rejected_steps) > 0)  # the controller really adapts
    for key in METRIC_INFO:
        err = scaled_diff(fast, ref, key)
        assert err <= 1e-6, f"{key}: scaled difference {err:.3g}"


def test_lanes_are_independent_of_each_other(sph):
    """Each draw alone (a batch of its copies: the same compiled kernel) gives its batched numbers."""
    fast = sph["dp5"]
    for i in (1, 3):
        alone = run_dp5(sph, {k: jnp.full_like(v, v[i]) for k, v in sph["params"].items()})
        for key in METRIC_INFO:
            np.testing.assert_array_equal(np.asarray(getattr(alone.metrics, key))[0],
                                          np.asarray(getattr(fast.metrics, key))[i], err_msg=key)
        assert int(alone.num_steps[0]) == int(fast.num_steps[i])


def test_nan_draw_is_flagged_and_others_are_bitwise_unaffected(sph):
    p = {k: v for k, v in sph["params"].items()}
    p["m"] = p["m"].at[2].set(jnp.nan)
    bad = run_dp5(sph, p)
    assert list(np.asarray(bad.diverged)) == [False, False, True, False]
    assert STATUS_NAMES[int(bad.status[2])] == "nonfinite"
    for key in METRIC_INFO:
        for i in (0, 1, 3):
            np.testing.assert_array_equal(np.asarray(getattr(bad.metrics, key))[i],
                                          np.asarray(getattr(sph["dp5"].metrics, key))[i], err_msg=key)


def test_new_parameter_values_do_not_recompile(sph, caplog):
    p = {k: v * 1.01 for k, v in sph["params"].items()}
    with caplog.at_level(logging.WARNING), jax.log_compiles():
        r = run_dp5(sph, p)
        r = run_dp5(sph, p, max_steps=50)  # the step cap is traced too
        jax.block_until_ready(r)
    kernel_compiles = [m for m in caplog.messages if m.startswith("Compiling") and "_kernel" in m]
    assert kernel_compiles == []


def test_step_cap_gives_max_steps_reached(sph):
    r = run_dp5(sph, sph["params"], max_steps=20)
    assert [STATUS_NAMES[int(s)] for s in r.status] == ["max_steps_reached"] * 4
    np.testing.assert_array_equal(r.num_steps, 20)
    assert np.all(np.asarray(r.diverged))


def test_auto_dispatch_uses_the_adaptive_kernel(sph):
    auto = simulate_batch(sph["build"], sph["params"], sph["ctrl"], t1=T1, dt=KW["dt0"],
                          rtol=KW["rtol"], atol=KW["atol"], extrema="steps")
    for key in METRIC_INFO:  # bitwise: the same compiled kernel
        np.testing.assert_array_equal(getattr(auto.metrics, key), getattr(sph["dp5"].metrics, key))
    assert adaptive_eligible(dict(t1=1.0, rtol=1e-6, atol=1e-9))[0]
    assert not adaptive_eligible(dict(t1=1.0, dt=1e-4))[0]  # fixed step: the fixed-step kernel
    assert not adaptive_eligible(dict(t1=1.0, rtol=1e-6, atol=1e-9, save_ts=jnp.zeros(2)))[0]
    assert not adaptive_eligible(dict(t1=1.0, rtol=1e-6, atol=1e-9, solver=diffrax.Kvaerno5()))[0]
    assert adaptive_eligible(dict(t1=1.0, rtol=1e-6, atol=1e-9, solver=diffrax.Kvaerno5(),
                                  adaptive_method="rodas5p"))[0]


def test_auto_asks_choose_method_on_the_first_draw(sph, monkeypatch):
    """adaptive_method="auto" builds draw 0's closed loop and asks choose_method (the spherical pendulum's
    paper gains are stiff: Rodas5P); without it the solver's explicit pair, as documented.  (Since the
    engine-value change "auto" had silently become the pair: 300x the attempts on the triple pendulum.)"""
    from smcjax.batch.engine import Adaptive

    seen = []
    monkeypatch.setattr(Adaptive, "run", lambda self, *a, **k: seen.append(self.method) or "ran")
    kw = dict(method="adaptive", t1=T1, dt=None, rtol=1e-6, atol=1e-9)
    assert simulate_batch(sph["build"], sph["params"], sph["ctrl"], adaptive_method="auto", **kw) == "ran"
    assert simulate_batch(sph["build"], sph["params"], sph["ctrl"], **kw) == "ran"
    assert seen == [choose_method(sph["ex"].problem(), sph["ctrl"], T1, 1e-6, 1e-9)[0], "dopri5"]
    assert seen[0] == "rodas5p"


def test_rodas5p_matches_a_converged_fixed_step_reference(sph):
    ref = simulate_batch(sph["build"], sph["params"], sph["ctrl"], method="fixed-step", t1=T1, dt=1e-5)
    ros = simulate_batch(sph["build"], sph["params"], sph["ctrl"], method="adaptive",
                         adaptive_method="rodas5p", t1=T1, dt=None, rtol=1e-6, atol=1e-9)
    assert not np.any(np.asarray(ros.diverged))
    # adaptive_method="auto" asks choose_method on the first draw (the paper's gains are stiff): the same run
    # (it took the explicit pair before, 300x the steps on the triple pendulum and max|u| 2 % off)
    auto = simulate_batch(sph["build"], sph["params"], sph["ctrl"], method="adaptive",
                          adaptive_method="auto", t1=T1, dt=None, rtol=1e-6, atol=1e-9)
    for key in METRIC_INFO:
        np.testing.assert_array_equal(getattr(auto.metrics, key), getattr(ros.metrics, key))
    # stiff-accurate: an order of magnitude fewer steps than the explicit pair
    assert np.all(np.asarray(ros.num_steps) * 5 < np.asarray(sph["dp5"].num_steps))
    for key in METRIC_INFO:
        err = scaled_diff(ros, ref, key)
        assert err <= 1e-3, f"{key}: scaled difference {err:.3g}"


def test_forward_mode_gradient_matches_finite_differences(sph):
    """d(∫e²)/dΓ per draw by jax.jvp through the while_loop (the step sequence carries no tangent,
    as in diffrax) against central differences (d = 1e-3 Γ; they also see step-sequence
    changes).  Measured agreement ≤ 1e-4; ∫e² ∝ Γ⁻² is sensitive to Γ, whereas ΔE's sensitivity
    (1e-4 relative) is below the discretisation error at rtol 1e-6 (jvp and FD then both miss)."""
    def loss(gamma):
        c = eqx.tree_at(lambda c: c.gamma, sph["ctrl"], gamma)
        r = simulate_adaptive_batch_from_params(sph["build"], sph["params"], c, method="dopri5",
                                                extrema="steps", **KW)
        return jnp.sum(r.metrics.integral_squared_error, axis=1)

    g = sph["ctrl"].gamma
    val, tan = jax.jvp(loss, (g,), (jnp.ones_like(g),))
    np.testing.assert_allclose(val, np.sum(np.asarray(sph["dp5"].metrics.integral_squared_error), axis=1),
                               rtol=1e-12)
    d = 1e-3 * g
    fd = (loss(g + d) - loss(g - d)) / (2 * d)
    np.testing.assert_allclose(np.asarray(tan), np.asarray(fd), rtol=1e-3)
    assert np.all(np.asarray(tan) < 0)  # a larger Γ reduces the error


@pytest.mark.slow  # ~70 s cold on 2 cores (compiles the checkpointed reverse pass); forward mode vs FD stays quick
def test_reverse_mode_gradient_equals_forward_mode(sph):
    """jax.grad through the checkpointed, max_steps-bounded loop = the jvp of the same discrete
    scheme (measured: 1e-12 relative) and central differences (≤ 1e-4, as above) — with the default
    checkpoints (every state stored here) and with 5 (online checkpointing recomputes steps)."""
    def loss(gamma, gradients, checkpoints=None):
        c = eqx.tree_at(lambda c: c.gamma, sph["ctrl"], gamma)
        r = simulate_adaptive_batch_from_params(sph["build"], sph["params"], c, method="dopri5",
                                                extrema="steps", gradients=gradients, checkpoints=checkpoints,
                                                **{**KW, "max_steps": 400})
        return jnp.sum(r.metrics.integral_squared_error)

    g = sph["ctrl"].gamma
    rev = jax.grad(lambda x: loss(x, "reverse"))(g)
    few = jax.grad(lambda x: loss(x, "reverse", 5))(g)
    _, fwd = jax.jvp(lambda x: loss(x, "forward"), (g,), (jnp.ones_like(g),))
    np.testing.assert_allclose(float(rev), float(fwd), rtol=1e-9)
    np.testing.assert_allclose(float(few), float(rev), rtol=1e-12)
    d = 1e-3 * g
    fd = (loss(g + d, "forward") - loss(g - d, "forward")) / (2 * d)
    np.testing.assert_allclose(float(rev), float(fd), rtol=1e-3)


def test_default_checkpoints_are_bounded_by_memory():
    """Reverse mode stores MAX_CHECKPOINTS loop states, fewer where CHECKPOINT_BYTES would not hold
    them (memory = checkpoints x draws x state bytes), at least MIN_CHECKPOINTS, at most max_steps."""
    small = {"x": jnp.zeros((8, 100))}  # 6.4 kB per state
    assert state_bytes(small) == 8 * 100 * 8
    assert default_checkpoints(small, 10**7) == MAX_CHECKPOINTS
    assert default_checkpoints(small, 50) == 50
    mid = {"x": jnp.zeros((1024, 400))}  # 3.3 MB per state
    assert default_checkpoints(mid, 10**7) == CHECKPOINT_BYTES // (1024 * 400 * 8) < MAX_CHECKPOINTS
    big = {"x": jnp.zeros((4096, 4000))}  # 131 MB per state
    assert default_checkpoints(big, 10**7) == MIN_CHECKPOINTS


def test_choose_method_reads_the_stability_guard():
    ex = get_example("triple-pendulum")
    high = make_controller("matrix-smc", {**ex.gains["matrix-smc"], "gamma": 400.0, "lambda_max": 50.0})
    name, why = choose_method(ex.problem(), high, 1.0)
    assert name == "rodas5p" and "stiff" in why
    sph = get_example("spherical-pendulum")
    name, why = choose_method(sph.problem(), make_controller("diag-smc", sph.gains["diag-smc"]), 0.1)
    assert name == "rodas5p" and "stiff" in why  # 1/h_s ≈ 1,000 /s
    name, why = choose_method(sph.problem(), make_controller("pid", sph.gains["pid"]), 10.0)
    assert name == "dopri5" and "not stiff" in why  # 1/h_s ≈ 9 /s
    name, why = choose_method(sph.problem(), make_controller("sign-smc", sph.gains["sign-smc"]), 10.0)
    assert name == "dopri5" and "no rate bound" in why


def test_bad_arguments_raise_clear_errors(sph):
    b, p, c = sph["build"], sph["params"], sph["ctrl"]
    with pytest.raises(ConfigError, match="method must be one of"):
        simulate_adaptive_batch_from_params(b, p, c, method="rk45", t1=T1)
    with pytest.raises(ConfigError, match="max_steps"):
        simulate_adaptive_batch_from_params(b, p, c, t1=T1, max_steps=0)
    with pytest.raises(ConfigError, match="rtol"):
        simulate_adaptive_batch_from_params(b, p, c, t1=T1, rtol=-1.0)
    with pytest.raises(ConfigError, match="gradients"):
        simulate_adaptive_batch_from_params(b, p, c, t1=T1, gradients="adjoint")
    with pytest.raises(ConfigError, match="linsolve"):
        simulate_adaptive_batch_from_params(b, p, c, t1=T1, linsolve="qr")
    with pytest.raises(ConfigError, match="only apply to 'adaptive'"):
        simulate_batch(b, p, c, method="diffrax", t1=T1, dt=1e-4, linsolve="inverse")
    with pytest.raises(ConfigError, match="needs rtol and atol"):
        simulate_batch(b, p, c, method="adaptive", t1=T1, dt=1e-4)
    with pytest.raises(ConfigError, match="concrete inputs"):
        jax.jit(lambda q: simulate_adaptive_batch_from_params(b, q, c, method="auto", t1=T1).metrics)(p)
    with pytest.raises(ConfigError, match="adaptive_method='auto' needs concrete inputs"):
        jax.jit(lambda q: simulate_batch(b, q, c, method="adaptive", adaptive_method="auto", t1=T1,
                                         rtol=1e-6, atol=1e-9).metrics)(p)


# ---------------------------------------------------------------------------------------------
# issue 11's accuracy contract (slow: converged fixed-step references at h ≈ τ_fast/20)

CONTRACT = ("max_abs_error", "max_abs_error_rate", "control_cost", "max_abs_control",
            "max_uncertainty_inf_norm")
#: case -> (system, controller, gain overrides, horizon, reference step h; the reference is
#: also run at h/2 to show it converged).  h ≈ 1/(20 |λ_max|) resolves the fastest closed-loop
#: mode (|λ| ≈ 3.3e3, 3.3e4, 5.4e4, 8.9e5 /s); Γ = 400 runs 0.2 s (its reference takes 1.2e6 steps)
CASES = {
    "spherical-paper": ("spherical-pendulum", "diag-smc", {}, 1.0, 1e-5),
    "spherical-gamma20": ("spherical-pendulum", "diag-smc", {"gamma": 20.0}, 1.0, 4e-6),
    "triple-gamma40": ("triple-pendulum", "matrix-smc", {}, 1.0, 2e-6),
    "triple-gamma400": ("triple-pendulum", "matrix-smc", {"gamma": 400.0, "lambda_max": 50.0}, 0.2, 5e-7),
}


def vector_rel(a, b, key):
    """max over draws of ‖a_i − b_i‖∞ / ‖b_i‖∞ (a metric's coordinates as one vector)."""
    x, y = (np.asarray(getattr(r.metrics, key)) for r in (a, b))
    x, y = x.reshape(x.shape[0], -1), y.reshape(y.shape[0], -1)
    return float(np.max(np.max(np.abs(x - y), axis=1) / np.max(np.abs(y), axis=1)))


@pytest.mark.slow
@pytest.mark.parametrize("case", list(CASES))
def test_accuracy_contract(case):
    """At the default tolerances (method="auto") every contract metric of two draws (the paper's
    actual system and a ±5 % one) is within 1 % of a fixed-step DP5 reference (vector ∞-norm
    per draw; coordinates whose values are below the tolerance's resolution, e.g. max|e₃| ≈ 1e-9
    rad, would otherwise dominate).  Measured (largest over the five metrics, each time max|u|):
    spherical paper 2.5e-4, Γ = 20 8.6e-4, triple Γ = 40 1.2e-3, Γ = 400 1.1e-3 (0.2 s); the
    references agree with their h/2 runs to ≤ 8e-5."""
    system, cname, gains, t1, h = CASES[case]
    ex = get_example(system)
    ctrl = make_controller(cname, {**ex.gains[cname], **gains})
    build = example_builder(ex)
    params = {k: jnp.asarray([v, v * (1.05 if i % 2 else 0.95)]) for i, (k, v) in enumerate(ex.actual_params.items())}
    assert choose_method(ex.problem(), ctrl, t1)[0] == "rodas5p"
    ref, fine = (simulate_batch(build, params, ctrl, method="fixed-step", t1=t1, dt=dt) for dt in (h, h / 2))
    run = simulate_batch(build, params, ctrl, method="adaptive", adaptive_method="auto", t1=t1, dt=None,
                         rtol=DEFAULT_RTOL, atol=DEFAULT_ATOL)
    assert not np.any(np.asarray(run.diverged))
    conv = {k: vector_rel(ref, fine, k) for k in CONTRACT}
    devs = {k: vector_rel(run, fine, k) for k in CONTRACT}
    print(f"\n{case}: steps {np.asarray(run.num_steps)}; reference h vs h/2 {conv}; kernel vs h/2 {devs}")
    assert max(conv.values()) <= 3e-3, f"reference not converged: {conv}"
    for k, d in devs.items():
        assert d <= 1e-2, f"{case} {k}: {d:.3g} > 1 %"
