"""Compile cost of a user's robot's default sweep program (issue 20).

A 4-joint spatial arm (tests/models/arm4.xml + arm4.toml: a turret and three pitch joints, the tip
drawing a 3-D circle) is what a new user writes; ``smcjax sweep arm4.toml`` picks the per-draw
adaptive kernel with Rodas5P for its stiff default gains.  The size of the program XLA gets (the
StableHLO operations of ``jax.jit(f).lower(...)``) is the load-independent measure of its compile
cost: before issue 20 the small linear algebra was unrolled scalar by scalar at every size, and
the program grew faster than the number of joints (benchmarks/compile_scaling.py, 8 draws:
100,524 / 259,903 operations for a 2- / 4-link chain; the arm4 program below: 262,140 — measured
on the code before the change).  The bound leaves room for small changes of the closed loop, and
fails on the old program by a factor > 2.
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
#: StableHLO operations of the arm's default sweep program (8 draws) may not exceed this
MAX_OPS = 120_000


def _ops(text: str) -> int:
    return len(re.findall(r"^\s*(?:%\S+ = )?\"?(?:stablehlo|chlo|mhlo|func\.call|call)\b", text, re.M))


@pytest.fixture(scope="module")
def arm4():
    with jax.experimental.enable_x64():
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
    with jax.experimental.enable_x64():
        assert ex.problem().n == 4
        method, why = choose_method(ex.problem(), ctrl, ex.t1, ex.rtol, ex.atol)
    assert method == "rodas5p", why  # what the default sweep runs


def test_default_sweep_program_of_the_four_joint_arm_stays_small(arm4):
    ex, ctrl = arm4
    build = example_builder(ex)
    with jax.experimental.enable_x64():
        params = _draws(ex, 8)

        def sweep(p):
            r = simulate_batch(build, p, ctrl, method="adaptive", adaptive_method="rodas5p",
                               t1=ex.t1, rtol=ex.rtol, atol=ex.atol, dt=None)
            return r.metrics, r.num_steps

        ops = _ops(jax.jit(sweep).lower(params).as_text())
    assert ops <= MAX_OPS, f"the arm's Rodas5P sweep program has {ops} StableHLO operations (> {MAX_OPS})"
