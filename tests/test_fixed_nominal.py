"""``fixed_nominal``: the adaptive kernel holds the nominal motion (Eq. (13)) out of the derivative.

Tuning differentiates the gains and the worst-case search the actual parameters; neither enters
the nominal system of Eq. (13), so d(q, q̇)/dθ ≡ 0 and ``jax.lax.stop_gradient`` on the nominal
states is exact.  Without it the Rosenbrock step's dense solve with W mixes the nominal rows with
the controlled ones, and the differentiated program carries a (numerically zero) derivative of the
whole nominal FECM side: on the 4-joint arm's training step 62,391 StableHLO operations against
40,504 with the nominal held out (benchmarks/fixed_nominal.py).  Oracle: the same jvp with and
without it (the values bitwise, the tangents to round-off), and central differences.
"""

import re

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from smcjax.batch import example_builder
from smcjax.batch.adaptive import simulate_adaptive_batch_from_params
from smcjax.batch.engine import Adaptive, differentiated
from smcjax.control.controllers import make_controller
from smcjax.errors import ConfigError
from smcjax.systems import get_example

KW = dict(t1=0.05, rtol=1e-6, atol=1e-9)


def _ops(text: str) -> int:
    return len(re.findall(r"^\s*(?:%\S+ = )?\"?(?:stablehlo|chlo|mhlo|func\.call|call)\b", text, re.M))


@pytest.fixture(scope="module")
def case():
    ex = get_example("spherical-pendulum")
    act = ex.actual_params
    params = {"m": jnp.array([act["m"], 6.3]), "g": jnp.array([act["g"], 9.9]),
              "cd": jnp.array([act["cd"], 0.5])}
    ctrl = make_controller("diag-smc", ex.gains["diag-smc"])
    build = example_builder(ex)

    def loss(gamma, m, fixed, method):  # a tuning loss's terms: ∫e² and ΔE (Eq. (58))
        c = eqx.tree_at(lambda c: c.gamma, ctrl, gamma)
        r = simulate_adaptive_batch_from_params(build, {**params, "m": m}, c, fixed_nominal=fixed, method=method,
                                                **KW)
        return jnp.stack([jnp.sum(r.metrics.integral_squared_error), jnp.sum(r.metrics.control_cost)])

    def jvp(fixed, method):  # the tangent along (Γ, m): a gain and an actual parameter at once
        return jax.jit(lambda g, m: jax.jvp(lambda a, b: loss(a, b, fixed, method), (g, m),
                                            (jnp.ones_like(g), jnp.ones_like(m))))

    return dict(ctrl=ctrl, params=params, jvp=jvp)


def test_fixed_nominal_makes_the_rosenbrock_gradient_program_smaller(case):
    """Rodas5P (the dense solve with W): lowered only; its numbers are checked against central
    differences by tests/test_worst_case.py (the search's gradient program sets fixed_nominal)."""
    g, m = case["ctrl"].gamma, case["params"]["m"]
    ops = {fixed: _ops(case["jvp"](fixed, "rodas5p").lower(g, m).as_text()) for fixed in (False, True)}
    assert ops[True] < 0.9 * ops[False], ops  # measured: 10,765 against 13,986


def test_fixed_nominal_gives_the_same_derivative(case):
    """Dormand–Prince 5 (its stages combine the flat state too): 7,608 against 8,591 operations."""
    g, m = case["ctrl"].gamma, case["params"]["m"]
    progs = {fixed: case["jvp"](fixed, "dopri5").lower(g, m) for fixed in (False, True)}
    assert _ops(progs[True].as_text()) < _ops(progs[False].as_text())
    plain, fixed = progs[False].compile(), progs[True].compile()
    (v0, t0), (v1, t1) = plain(g, m), fixed(g, m)
    np.testing.assert_allclose(v1, v0, rtol=1e-12)  # the same primal (XLA may fuse it differently)
    np.testing.assert_allclose(t1, t0, rtol=1e-9)  # ∫e² and ΔE
    # d∫e²/ds along (1, 1) against central differences of L(Γ + s, m + s) (the compiled primal); ΔE's
    # sensitivity is below its discretisation error at rtol 1e-6 (tests/test_adaptive.py), so not ΔE
    h = 1e-4
    fd = (float(fixed(g + h, m + h)[0][0]) - float(fixed(g - h, m - h)[0][0])) / (2 * h)
    np.testing.assert_allclose(float(t1[0]), fd, rtol=1e-3)


def test_differentiated_sets_it_only_when_asked():
    eng = Adaptive(t1=0.1, rtol=1e-6, atol=1e-9, method="rodas5p")
    plain, why = differentiated(eng, inputs=2)
    fixed, why_fixed = differentiated(eng, inputs=2, fixed_nominal=True)
    assert "fixed_nominal" not in dict(plain.options)
    assert dict(fixed.options)["fixed_nominal"] is True and "Eq. (13)" in why_fixed
    assert fixed.to_dict()["fixed_nominal"] is True  # recorded in tuning.json / worst_case.json


def test_bad_fixed_nominal_is_refused(case):
    with pytest.raises(ConfigError, match="fixed_nominal must be True or False"):
        simulate_adaptive_batch_from_params(example_builder(get_example("spherical-pendulum")),
                                            case["params"], case["ctrl"], fixed_nominal="yes", **KW)


@pytest.mark.slow  # two checkpointed reverse-mode programs (~1 min each cold on 2 cores)
def test_reverse_mode_gradient_is_the_same_with_a_fixed_nominal(case):
    """Reverse mode (the worst-case search over > 8 parameters, tuning per-coordinate gains): jax.grad
    through the checkpointed loop with and without the option."""
    g, m = case["ctrl"].gamma, case["params"]["m"]
    params, ctrl = case["params"], case["ctrl"]
    build = example_builder(get_example("spherical-pendulum"))

    def loss(gamma, mass, fixed):
        c = eqx.tree_at(lambda c: c.gamma, ctrl, gamma)
        r = simulate_adaptive_batch_from_params(build, {**params, "m": mass}, c, fixed_nominal=fixed,
                                                method="dopri5", gradients="reverse", max_steps=400, **KW)
        return jnp.sum(r.metrics.integral_squared_error)

    plain = jax.jit(jax.grad(lambda a, b: loss(a, b, False), argnums=(0, 1)))(g, m)
    fixed = jax.jit(jax.grad(lambda a, b: loss(a, b, True), argnums=(0, 1)))(g, m)
    for p, f in zip(plain, fixed, strict=True):
        np.testing.assert_allclose(np.asarray(f), np.asarray(p), rtol=1e-9)
