"""Compile cost of a user's robot's default sweep program (issue 20).

A 4-joint spatial arm (tests/models/arm4.xml + arm4.toml: a turret and three pitch joints, the tip
drawing a 3-D circle) is what a new user writes; ``smcjax sweep arm4.toml`` picks the per-draw
adaptive kernel with Rodas5P for its stiff default gains.  The size of the program XLA gets (the
StableHLO operations of ``jax.jit(f).lower(...)``) is the load-independent measure of its compile
cost: before issue 20 the small linear algebra was unrolled scalar by scalar at every size, and
the program grew faster than the number of joints (benchmarks/compile_scaling.py, 8 draws:
100,524 / 259,903 operations for a 2- / 4-link chain; this arm's program, 2 draws: 259,903, XLA
compile 473 s at load 7).  The whole-vector lowering brought it to 54,630 operations (commit
55b4f81: compile 112.8 CPU s for 8 draws), and tracing the Jacobian once (a draw's first loop
iteration linearises at t0 instead of a second copy before the loop) to 28,802.  The bound fails
on both earlier programs.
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
MAX_OPS = 40_000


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


@pytest.mark.slow
def test_the_lowered_sweep_program_gives_the_plain_programs_numbers(arm4):
    """The arm's default sweep program (whole-vector lowering of the small linear algebra) against the
    same kernel on the unrewritten closed loop (``lower_linalg=False``: batched LAPACK): same steps,
    metrics to round-off."""
    ex, ctrl = arm4
    outs = [simulate_batch(example_builder(ex), _draws(ex, 2), ctrl, method="adaptive", adaptive_method="rodas5p",
                           t1=0.05, rtol=ex.rtol, atol=ex.atol, dt=None, lower_linalg=low) for low in (True, False)]
    for k in ("max_abs_error", "control_cost", "max_abs_control"):
        np.testing.assert_allclose(getattr(outs[0].metrics, k), getattr(outs[1].metrics, k), rtol=1e-8)
    assert np.asarray(outs[0].num_steps).tolist() == np.asarray(outs[1].num_steps).tolist()
