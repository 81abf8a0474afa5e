"""smcjax.batch.tangents: seeded loop carries keep their values and close JAX's loop fixpoints in one pass."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax._src.interpreters import batching

from smcjax.batch import tangents


def test_seeded_leaves_are_the_same_bits_and_ints_untouched():
    x = jnp.asarray([-0.0, 0.0, np.nan, np.inf, -np.inf, 1.5, -2.25e-300])
    tree = {"x": x, "n": jnp.asarray(3, jnp.int32), "ok": jnp.asarray([True, False])}
    out = jax.jit(lambda t, a: tangents.seeded(t, tangents.anchor(a)))(tree, {"g": jnp.asarray(np.nan)})
    np.testing.assert_array_equal(np.signbit(out["x"]), np.signbit(x))
    np.testing.assert_array_equal(np.asarray(out["x"]), np.asarray(x))  # NaN == NaN for assert_array_equal
    assert out["n"].dtype == jnp.int32 and int(out["n"]) == 3
    assert out["ok"].dtype == jnp.bool_


def test_seeded_tangent_is_the_leaf_tangent_and_carries_the_anchor_batch_axis():
    def f(g, x):
        a = tangents.anchor({"gain": g})
        return tangents.seeded({"x0": jnp.ones(3), "x": x}, a)

    g, x = jnp.asarray(2.0), jnp.arange(3.0)
    _, t = jax.jvp(f, (g, x), (jnp.asarray(np.nan), jnp.ones(3)))  # a NaN tangent of the anchor is never taken
    np.testing.assert_array_equal(t["x0"], np.zeros(3))
    np.testing.assert_array_equal(t["x"], np.ones(3))
    jac = jax.jacfwd(lambda g: f(g, x)["x0"])(g)  # a real (zero) derivative, not a symbolic zero
    np.testing.assert_array_equal(jac, np.zeros(3))
    # per-draw anchors: one per entry of the leading axis
    a = jax.vmap(tangents.anchor)(jnp.arange(4.0))
    out = tangents.seeded(jnp.ones((4, 2)), a)
    np.testing.assert_array_equal(out, np.ones((4, 2)))


def _loop(g, seed):
    """A toy closed loop: x0 does not depend on the gain g; x reaches it after one step, y after two."""
    carry = (jnp.zeros(2), jnp.zeros(2), jnp.asarray(0))
    if seed:
        zero = tangents.anchor(g)
        carry = (tangents.seeded(carry[0], zero), tangents.seeded(carry[1], zero), carry[2])

    def body(c):
        x, y, i = c
        return (x + g * jnp.sin(x + 1.0), y + jnp.cos(x), i + 1)

    x, y, _ = jax.lax.while_loop(lambda c: c[2] < 5, body, carry)
    return jnp.sum(x) + jnp.sum(y)


def test_seeded_carries_close_the_while_fixpoints_in_fewer_passes(monkeypatch):
    if not hasattr(batching, "batch_jaxpr"):
        pytest.skip("jax moved batching.batch_jaxpr (an internal): the pass count cannot be observed")
    real, calls = batching.batch_jaxpr, []

    def counted(*args, **kwargs):
        calls.append(1)
        return real(*args, **kwargs)

    monkeypatch.setattr(batching, "batch_jaxpr", counted)
    passes = {}
    for seed in (False, True):
        calls.clear()
        jax.jit(jax.jacfwd(lambda g, s=seed: _loop(g, s))).lower(jnp.asarray(1.0))
        passes[seed] = len(calls)
    assert passes[True] < passes[False], passes
    # and the same derivative
    g = jnp.asarray(0.7)
    np.testing.assert_array_equal(jax.jacfwd(lambda g: _loop(g, True))(g), jax.jacfwd(lambda g: _loop(g, False))(g))
