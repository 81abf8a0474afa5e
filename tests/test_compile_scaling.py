"""Compile cost of a user's robot's default sweep program (issue 20).

A 4-joint spatial arm (tests/models/arm4.xml + arm4.toml: a turret and three pitch joints, the tip
drawing a 3-D circle) is what a new user writes; ``smcjax sweep arm4.toml`` picks the per-draw
adaptive kernel with Rodas5P for its stiff default gains.  The size of the program XLA gets (the
StableHLO operations of ``jax.jit(f).lower(...)``) is the load-independent measure of its compile
cost: before issue 20 the small linear algebra was unrolled scalar by scalar at every size, and
the program grew faster than the number of joints (benchmarks/compile_scaling.py, 8 draws:
100,524 / 259,903 operations for a 2- / 4-link chain; this arm's program, 2 draws: 259,903, XLA
compile 473 s at load 7; after: 54,630 operations, 129 s at load 6 — measured on commit bd097f2
and on this change).  The bound leaves room for small changes of the closed loop and fails on the
old program by a factor > 2.
"""

from __future__ import annotations

import os
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

pytest.importorskip("mujoco", reason="the [mjx] extra (mujoco, mujoco-mjx) is not installed")
pytest.importorskip("mujoco.mjx", reason="the [mjx] extra (mujoco-mjx) is not installed")

from smcjax.batch.adaptive import choose_method  # noqa: E402
from smcjax.batch.dispatch import example_builder, simulate_batch  # noqa: E402
from smcjax.control.controllers import make_controller  # noqa: E402
from smcjax.systems.loader import resolve_system  # noqa: E402

ARM4 = os.path.join(os.path.dirname(__file__), "models", "arm4.toml")
#: StableHLO operations of the arm's default sweep program (2 draws) may not exceed this
MAX_OPS = 120_000


def _ops(text: str) -> int:
    return len(re.findall(r"^\s*(?:%\S+ = )?\"?(?:stablehlo|chlo|mhlo|func\.call|call)\b", text, re.M))


@pytest.fixture(scope="module")
def arm4():
    ex = resolve_system(ARM4)
    name = ex.default_controller
    ctrl = make_controller(name, ex.gains[name])
    yield ex, ctrl


def _draws(ex, n, seed=0):
    rng = np.random.default_rng(seed)
    out = {}
    for k, v in ex.actual_params.items():
        f = 0.2 if k.startswith(("mass:", "damping:")) else 0.0
        out[k] = jnp.asarray(v * (1 + f * rng.uniform(-1, 1, n)))
    return out


def test_the_arm_is_a_four_joint_stiff_system(arm4):
    ex, ctrl = arm4
    assert ex.problem().n == 4
    method, why = choose_method(ex.problem(), ctrl, ex.t1, ex.rtol, ex.atol)
    assert method == "rodas5p", why  # what the default sweep runs


def test_default_sweep_program_of_the_four_joint_arm_stays_small(arm4):
    ex, ctrl = arm4
    build = example_builder(ex)
    params = _draws(ex, 2)

    def sweep(p):
        r = simulate_batch(build, p, ctrl, method="adaptive", adaptive_method="rodas5p",
                           t1=ex.t1, rtol=ex.rtol, atol=ex.atol, dt=None)
        return r.metrics, r.num_steps

    ops = _ops(jax.jit(sweep).lower(params).as_text())
    assert ops <= MAX_OPS, f"the arm's Rodas5P sweep program has {ops} StableHLO operations (> {MAX_OPS})"


def test_vector_lowering_gives_the_plain_right_hand_side_and_jacobian(arm4):
    """The whole-vector formulas (n >= 4 joints) against the unrewritten closed loop: f, ∂f/∂x, ∂f/∂t."""
    from smcjax.batch._lowering import lower_small_linalg
    from smcjax.batch.adaptive import _linearise, flat_rhs
    from smcjax.closedloop.signals import initial_state

    ex, ctrl = arm4
    p = ex.problem()
    y0 = initial_state(p, ctrl)
    x = jnp.concatenate([y0.q, y0.qd + 0.3, y0.qc + 0.01, y0.qcd - 0.2, y0.e_int, y0.ctrl])
    outs = [jax.jit(lambda x, rhs=rhs: _linearise(rhs, p, ctrl, 0.1, x)[:5])(x)
            for rhs in (flat_rhs, lower_small_linalg(flat_rhs, vector=True))]
    for a, b in zip(jax.tree_util.tree_leaves(outs[0]), jax.tree_util.tree_leaves(outs[1]), strict=True):
        np.testing.assert_allclose(b, a, rtol=1e-10, atol=1e-12 * float(jnp.max(jnp.abs(a))))


#: the arm's metrics on the code before issue 20's change (commit bd097f2, benchmarks/compile_scaling.py
#: --systems arm4 --engines rodas5p --draws 2 --t1 0.05 --run): max|e_i|, ΔE_i, max|u_i|, the steps
BEFORE = {
    "max_abs_error": [0.0002206074974524519, 0.00041971481129027266, 0.0001238901838855888, 1.147167642767677e-06,
                      0.00025538088160467765, 0.0004823165343747493, 0.00014380245080314324, 3.3477080426669303e-06],
    "control_cost": [0.10445937359672325, 0.16914854449746036, 0.06442842395502044, 0.039360964106920894,
                     0.12098733300328497, 0.19347939291827376, 0.07773908928360766, 0.030072778663551333],
    "max_abs_control": [2.713864612942209, 3.669681365275034, 1.3945930638086095, 0.8900821019302104,
                        3.116609137474178, 4.210343430079911, 1.7038213494801135, 0.7798433856551409],
    "num_steps": [16, 17],
}


@pytest.mark.slow
def test_the_arms_sweep_numbers_are_those_before_the_change(arm4):
    ex, ctrl = arm4
    r = simulate_batch(example_builder(ex), _draws(ex, 2), ctrl, method="adaptive", adaptive_method="rodas5p",
                       t1=0.05, rtol=ex.rtol, atol=ex.atol, dt=None)
    for k in ("max_abs_error", "control_cost", "max_abs_control"):
        np.testing.assert_allclose(np.asarray(getattr(r.metrics, k)).reshape(-1), BEFORE[k], rtol=1e-7)
    assert np.asarray(r.num_steps).tolist() == BEFORE["num_steps"]
