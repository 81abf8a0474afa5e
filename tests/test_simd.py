"""smcjax.batch._lowering (lower_small_linalg, scalarize): the rewritten function equals the original one.

Every test checks two things: the values agree with the unrewritten primitives (up to the
round-off of a different summation order: ~1e-15 relative on well-conditioned inputs), and the
targeted primitive is really gone from the rewritten jaxpr (so a test cannot pass because the
rule silently fell back to the original primitive).  Larger operands must keep the primitive.
"""

import jax
import jax.extend
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import numpy as np
import pytest

from smcjax.batch._lowering import MAX_DOT_CONTRACTION, MAX_FACTOR_SIZE, lower_small_linalg, scalarize
from smcjax.model.fecm import symmetric_pinv

RTOL = 1e-12


def primitives(fun, *args) -> set[str]:
    """Names of every primitive in ``fun``'s jaxpr, nested jaxprs included."""
    names = set()

    def walk(jaxpr):
        for eqn in jaxpr.eqns:
            names.add(eqn.primitive.name)
            for sub in jax.extend.core.jaxprs_in_params(eqn.params):
                walk(sub)

    walk(jax.make_jaxpr(fun)(*args).jaxpr)
    return names


def close(a, b, rtol=RTOL, atol=0.0):
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b), strict=True):
        x, y = np.asarray(x), np.asarray(y)
        assert x.shape == y.shape and x.dtype == y.dtype, (x.shape, y.shape, x.dtype, y.dtype)
        np.testing.assert_allclose(x, y, rtol=rtol, atol=atol)


@pytest.fixture
def rng():
    return np.random.default_rng(0)


# --- dot_general -------------------------------------------------------------------------------

DOTS = {
    "matvec 3x3 @ 3": (lambda a, b: a @ b, (3, 3), (3,)),
    "vecmat 3 @ 3x2": (lambda a, b: a @ b, (3,), (3, 2)),
    "matmul 2x3 @ 3x2": (lambda a, b: a @ b, (2, 3), (3, 2)),
    "A M A^T 2x3": (lambda a, m: a @ m @ a.T, (2, 3), (3, 3)),
    "inner 4": (lambda a, b: a @ b, (4,), (4,)),
    "no contraction 3x2": (lambda a, b: jax.lax.dot_general(a, b, (((), ()), ((), ()))), (3,), (2,)),
    "batched bij,bjk->bik": (lambda a, b: jnp.einsum("bij,bjk->bik", a, b), (2, 2, 3), (2, 3, 2)),
    "two contracted dims ijk,jk->i": (lambda a, b: jnp.einsum("ijk,jk->i", a, b), (2, 2, 3), (2, 3)),
    "transposed contraction ji,jk->ik": (lambda a, b: jnp.einsum("ji,jk->ik", a, b), (3, 2), (3, 4)),
}


@pytest.mark.parametrize("name", list(DOTS))
def test_small_dot_general(name, rng):
    f, sa, sb = DOTS[name]
    a, b = rng.normal(size=sa), rng.normal(size=sb)
    g = lower_small_linalg(f)
    assert "dot_general" in primitives(f, a, b)
    assert "dot_general" not in primitives(g, a, b)
    close(g(a, b), f(a, b))
    # under vmap over a leading draw axis (the fast kernel's use) and under jit
    A, B = rng.normal(size=(5, *sa)), rng.normal(size=(5, *sb))
    close(jax.vmap(g)(A, B), jax.vmap(f)(A, B))
    close(jax.jit(jax.vmap(g))(A, B), jax.vmap(f)(A, B))
    assert "dot_general" not in primitives(jax.vmap(g), A, B)


def test_integer_and_mixed_dtype_dots(rng):
    a = jnp.asarray(rng.integers(-5, 5, size=(3, 3)), jnp.int32)
    b = jnp.asarray(rng.integers(-5, 5, size=(3,)), jnp.int32)
    f = lambda a, b: a @ b  # noqa: E731
    out = lower_small_linalg(f)(a, b)
    assert out.dtype == f(a, b).dtype
    np.testing.assert_array_equal(out, f(a, b))
    x = rng.normal(size=(3,))
    close(lower_small_linalg(f)(a, x), f(a, x))  # int @ float promotes the same way


def test_large_dots_keep_the_primitive(rng):
    n = MAX_DOT_CONTRACTION + 1
    a, b = rng.normal(size=(2, n)), rng.normal(size=(n,))
    g = lower_small_linalg(lambda a, b: a @ b)
    assert "dot_general" in primitives(g, a, b)
    close(g(a, b), a @ b)
    big_out = rng.normal(size=(9, 2)), rng.normal(size=(2, 8))  # 72 > MAX_DOT_OUTPUT outputs
    assert "dot_general" in primitives(g, *big_out)
    close(g(*big_out), big_out[0] @ big_out[1])


# --- eigh and the pseudo-inverse of Eq. (8) ----------------------------------------------------

def _sym2(rng):
    return [
        (lambda x: x + x.T)(rng.normal(size=(2, 2))),
        np.array([[3.0, 0.0], [0.0, 1.0]]),  # diagonal, a > c
        np.array([[1.0, 0.0], [0.0, 3.0]]),  # diagonal, a < c
        np.array([[2.0, 0.0], [0.0, 2.0]]),  # repeated eigenvalue (r = 0)
        np.array([[1.0, 1.0], [1.0, 1.0]]),  # rank 1
        np.array([[0.0, 2.0], [2.0, 0.0]]),  # a = c, b ≠ 0
        np.zeros((2, 2)),
        np.array([[1e8, 1.0], [1.0, 1e-8]]),  # badly scaled
    ]


def _check_eigh(w, v, w_ref, G):
    scale = np.max(np.abs(G)) + 1e-300
    np.testing.assert_allclose(w, w_ref, rtol=0, atol=1e-14 * scale)
    assert np.all(np.diff(w) >= 0)  # ascending, as LAPACK
    np.testing.assert_allclose(v.T @ v, np.eye(2), rtol=0, atol=1e-14)
    np.testing.assert_allclose(v @ np.diag(w) @ v.T, G, rtol=0, atol=1e-14 * scale)


def test_eigh_2x2(rng):
    f = jnp.linalg.eigh
    g = lower_small_linalg(f)
    Gs = _sym2(rng)
    assert "eigh" in primitives(f, Gs[0]) and "eigh" not in primitives(g, Gs[0])
    for G in Gs:
        w, v = g(G)
        w_ref, v_ref = f(G)
        _check_eigh(np.asarray(w), np.asarray(v), np.asarray(w_ref), G)
        if np.ptp(np.asarray(w_ref)) > 1e-6 * (np.max(np.abs(G)) + 1e-300):
            # distinct eigenvalues: the same eigenvectors up to sign
            np.testing.assert_allclose(np.abs(np.asarray(v).T @ np.asarray(v_ref)), np.eye(2),
                                       rtol=0, atol=1e-12)
    batch = jnp.stack([jnp.asarray(G) for G in Gs])
    wb, vb = jax.vmap(g)(batch)
    for i, G in enumerate(Gs):
        _check_eigh(np.asarray(wb[i]), np.asarray(vb[i]), np.asarray(f(G)[0]), G)


@pytest.mark.parametrize("lower", [True, False])
def test_eigh_reads_one_triangle_like_lapack(lower, rng):
    x = rng.normal(size=(2, 2))  # not symmetric: only one triangle may be read
    f = lambda x: jax.lax.linalg.eigh(x, lower=lower, symmetrize_input=False)  # noqa: E731
    v, w = lower_small_linalg(f)(x)
    v_ref, w_ref = f(x)
    sym = np.tril(x) + np.tril(x, -1).T if lower else np.triu(x) + np.triu(x, 1).T
    _check_eigh(np.asarray(w), np.asarray(v), np.asarray(w_ref), sym)


def test_eigh_1x1_and_3x3(rng):
    g = lower_small_linalg(jnp.linalg.eigh)
    x1 = np.array([[2.5]])
    close(g(x1), jnp.linalg.eigh(x1))
    x3 = (lambda x: x + x.T)(rng.normal(size=(3, 3)))
    assert "eigh" in primitives(g, x3)  # no closed form for 3×3: bound unchanged
    close(g(x3), jnp.linalg.eigh(x3))


def test_symmetric_pinv_of_eq8(rng):
    """(A M⁻¹ Aᵀ)⁺ of Eq. (8) for p = 2 (the spherical pendulum), full rank and rank deficient."""
    g = lower_small_linalg(symmetric_pinv)
    assert "eigh" not in primitives(g, np.eye(2)) and "sort" not in primitives(g, np.eye(2))
    Gs = []
    for _ in range(20):
        A = rng.normal(size=(2, 3))
        Gs.append(A @ np.diag(1 / rng.uniform(1, 6, 3)) @ A.T)
    a = rng.normal(size=3)
    Gs += [np.outer(a[:2], a[:2]), np.zeros((2, 2)), np.diag([4.0 * 2.25, 1.0]) / 5.0,
           np.array([[1.0, 1.0], [1.0, 1.0 + 1e-15]])]
    for G in Gs:
        ref = np.linalg.pinv(G, hermitian=True)
        out = np.asarray(g(G))
        close(out, np.asarray(symmetric_pinv(jnp.asarray(G))), rtol=0,
              atol=1e-12 * (np.max(np.abs(ref)) + 1))
    close(jax.vmap(g)(jnp.stack(Gs)), jax.vmap(symmetric_pinv)(jnp.stack(Gs)), rtol=0, atol=1e-12)


# --- cholesky, triangular solves ---------------------------------------------------------------

def _spd(rng, n):
    x = rng.normal(size=(n, n))
    return x @ x.T + n * np.eye(n)


@pytest.mark.parametrize("n", range(1, MAX_FACTOR_SIZE + 1))
def test_cholesky(n, rng):
    f = jnp.linalg.cholesky
    g = lower_small_linalg(f)
    M = _spd(rng, n)
    assert "cholesky" in primitives(f, M) and "cholesky" not in primitives(g, M)
    close(g(M), f(M))
    Ms = np.stack([_spd(rng, n) for _ in range(4)])
    close(jax.vmap(g)(Ms), jax.vmap(f)(Ms))


def test_cholesky_failure_is_nan_like_lapack():
    M = np.array([[1.0, 2.0], [2.0, 1.0]])  # indefinite
    ref = np.asarray(jnp.linalg.cholesky(M))
    out = np.asarray(lower_small_linalg(jnp.linalg.cholesky)(M))
    np.testing.assert_array_equal(np.isnan(out), np.isnan(ref))


def test_cholesky_5x5_keeps_the_primitive(rng):
    M = _spd(rng, MAX_FACTOR_SIZE + 1)
    g = lower_small_linalg(jnp.linalg.cholesky)
    assert "cholesky" in primitives(g, M)
    close(g(M), jnp.linalg.cholesky(M))


@pytest.mark.parametrize("n", range(1, MAX_FACTOR_SIZE + 1))
@pytest.mark.parametrize("lower", [True, False])
@pytest.mark.parametrize("trans", [0, 1])
@pytest.mark.parametrize("unit", [False, True])
def test_solve_triangular(n, lower, trans, unit, rng):
    a = rng.normal(size=(n, n)) + 3 * np.eye(n)  # the other triangle is garbage: must be ignored
    b = rng.normal(size=(n, 2))

    def f(a, b):
        return jsl.solve_triangular(a, b, lower=lower, trans=trans, unit_diagonal=unit)

    g = lower_small_linalg(f)
    assert "triangular_solve" not in primitives(g, a, b)
    close(g(a, b), f(a, b))
    tri = np.tril(a) if lower else np.triu(a)
    if unit:
        tri = tri - np.diag(np.diag(tri)) + np.eye(n)
    op = tri.T if trans else tri
    np.testing.assert_allclose(op @ np.asarray(g(a, b)), b, rtol=0, atol=1e-12)


@pytest.mark.parametrize("lower", [True, False])
@pytest.mark.parametrize("transpose_a", [False, True])
def test_triangular_solve_right_side(lower, transpose_a, rng):
    a = rng.normal(size=(3, 3)) + 3 * np.eye(3)
    b = rng.normal(size=(2, 3))  # X op(A) = B

    def f(a, b):
        return jax.lax.linalg.triangular_solve(a, b, left_side=False, lower=lower,
                                               transpose_a=transpose_a)

    g = lower_small_linalg(f)
    assert "triangular_solve" not in primitives(g, a, b)
    close(g(a, b), f(a, b))


def test_cho_solve_inverse_mass_matrix(rng):
    """The triple pendulum's M⁻¹ = cho_solve(cho_factor(M), I) (smcjax.model.mechanics), batched."""
    def inv(M):
        return jsl.cho_solve(jsl.cho_factor(M), jnp.eye(3))

    g = lower_small_linalg(inv)
    Ms = np.stack([_spd(rng, 3) for _ in range(6)])
    p = primitives(jax.vmap(g), Ms)
    assert not {"cholesky", "triangular_solve"} & p, p
    close(jax.vmap(g)(Ms), jax.vmap(inv)(Ms))
    np.testing.assert_allclose(np.asarray(jax.vmap(g)(Ms)) @ Ms, np.broadcast_to(np.eye(3), Ms.shape),
                               rtol=0, atol=1e-12)


# --- sort ----------------------------------------------------------------------------------------

@pytest.mark.parametrize("x", [[2.0, 1.0], [1.0, 2.0], [1.0, 1.0], [np.nan, 1.0], [1.0, np.nan],
                               [np.nan, np.nan], [-0.0, 0.0], [0.0, -0.0], [np.inf, -np.inf]])
def test_two_element_sorts(x):
    x = jnp.asarray(x)
    for f in (jnp.sort, jnp.argsort, lambda v: jax.lax.sort((v, -v), num_keys=1)):
        g = lower_small_linalg(f)
        assert "sort" not in primitives(g, x)
        for a, b in zip(jax.tree_util.tree_leaves(g(x)), jax.tree_util.tree_leaves(f(x)), strict=True):
            np.testing.assert_array_equal(a, b)  # NaN last, stable on ties, like lax.sort
            assert np.array_equal(np.signbit(a), np.signbit(b))


def test_longer_sorts_keep_the_primitive(rng):
    x = jnp.asarray(rng.normal(size=5))
    g = lower_small_linalg(jnp.sort)
    assert "sort" in primitives(g, x)
    np.testing.assert_array_equal(g(x), jnp.sort(x))


# --- pytrees, static arguments, vmap of a whole function ---------------------------------------

def test_pytrees_and_static_arguments(rng):
    def f(d, power):
        M = d["M"]
        return {"y": M @ d["v"] ** power, "L": jnp.linalg.cholesky(M @ M.T + jnp.eye(3))}

    d = {"M": rng.normal(size=(3, 3)), "v": rng.normal(size=(3,))}
    g = lower_small_linalg(f)
    close(g(d, 2), f(d, 2))
    D = jax.tree_util.tree_map(lambda x: np.stack([x, 2 * x]), d)
    close(jax.vmap(g, in_axes=(0, None))(D, 3), jax.vmap(f, in_axes=(0, None))(D, 3))


# --- the fast kernel: lower_linalg=True and False give the same metrics ------------------------

@pytest.mark.parametrize("system, controller, t1, dt", [
    # 2×2 eigh pseudo-inverse, 3×3 dots; 5 draws, t1 = 0.05 as tests/test_fast.py (shared compile)
    ("spherical-pendulum", "diag-smc", 0.05, 1e-4),
    # 3×3 Cholesky + triangular solves (M⁻¹ by cho_solve); compiling it takes ~20-40 s here
    pytest.param("triple-pendulum", "matrix-smc", 5e-4, 1e-5, marks=pytest.mark.slow),
])
def test_fast_kernel_lower_linalg_gives_the_same_metrics(system, controller, t1, dt):
    from smcjax.batch import example_builder, simulate_batch
    from smcjax.closedloop.metrics import METRIC_INFO
    from smcjax.control.controllers import make_controller
    from smcjax.studies.tune import sample_draws
    from smcjax.systems import get_example

    ex = get_example(system)
    params = sample_draws(system, 5, seed=1)
    ctrl = make_controller(controller, ex.gains[controller])
    build = example_builder(ex)
    kw = dict(method="fixed-step", t1=t1, dt=dt)
    on = simulate_batch(build, params, ctrl, lower_linalg=True, **kw)
    off = simulate_batch(build, params, ctrl, lower_linalg=False, **kw)
    assert not np.any(on.diverged) and not np.any(off.diverged)
    for key in METRIC_INFO:
        a, b = np.asarray(getattr(on.metrics, key)), np.asarray(getattr(off.metrics, key))
        scale = np.max(np.abs(b)) + 1e-300
        assert np.max(np.abs(a - b)) / scale <= 1e-10, key  # round-off of a different sum order
    np.testing.assert_allclose(on.final_state.qc, off.final_state.qc, rtol=0, atol=1e-13)


def _mixed_fun(x, M, k):
    """Slices, concatenation, transposes, reductions, a traced cond, a gather, pinv (eigh)."""
    y = jnp.concatenate([x[1:], x[:1]]) * 2.0 + M.T @ x
    z = jnp.reshape(jnp.outer(x, y), (9,))[::2]
    w = jax.lax.cond(k > 0, lambda a: a + 1.0, lambda a: a * 3.0, jnp.sum(z) + jnp.max(y))
    P = symmetric_pinv(M[:2, :2] @ M[:2, :2].T)
    i = jnp.argmax(jnp.abs(x[:2]))
    return y, w * jnp.eye(3)[0], P, jnp.take(x, i), jnp.sort(x[:2])


def test_scalarize_matches_the_original_under_vmap(rng):
    n = 5
    x = jnp.asarray(rng.normal(size=(n, 3)))
    M = jnp.asarray(rng.normal(size=(n, 3, 3)))
    k = jnp.asarray([1, -1, 2, 0, 3])
    ref = jax.vmap(_mixed_fun)(x, M, k)
    got = jax.jit(jax.vmap(scalarize(_mixed_fun)))(x, M, k)
    for a, b in zip(jax.tree_util.tree_leaves(ref), jax.tree_util.tree_leaves(got), strict=True):
        assert a.shape == b.shape and a.dtype == b.dtype
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-10, atol=1e-12)


def test_scalarize_body_is_elementwise(rng):
    """Inside, every operation acts on one scalar per draw (no slice/concatenate/transpose)."""
    def f(x, M):
        return M @ jnp.concatenate([x[1:], x[:1]]), jnp.sum(x * x)

    x = jnp.asarray(rng.normal(size=(4, 3)))
    M = jnp.asarray(rng.normal(size=(4, 3, 3)))
    jaxpr = jax.make_jaxpr(jax.vmap(scalarize(f)))(x, M).jaxpr
    names = [e.primitive.name for e in jaxpr.eqns]
    body = [e for e in jaxpr.eqns if e.primitive.name in ("mul", "add", "sub")]
    assert body and all(v.aval.shape == (4,) for e in body for v in e.outvars)
    assert "dot_general" not in names and "concatenate" not in names
    assert names.count("slice") == 3 + 9  # only splitting the inputs into their scalars


# --- the fence's reliance on JAX's jaxpr layout (see smcjax/batch/_lowering/README.md) ---------

def _eqns(fun, *args):
    """Every equation of ``fun``'s jaxpr, nested jaxprs included."""
    out = []

    def walk(jaxpr):
        for eqn in jaxpr.eqns:
            out.append(eqn)
            for sub in jax.extend.core.jaxprs_in_params(eqn.params):
                walk(sub)

    walk(jax.make_jaxpr(fun)(*args).jaxpr)
    return out


def _one(fun, name, *args):
    found = [e for e in _eqns(fun, *args) if e.primitive.name == name]
    assert found, f"JAX no longer emits a {name!r} equation here"
    return found[0]


def test_jax_jaxpr_layout_is_the_one_the_lowering_reads(rng):
    """A JAX upgrade that renames a primitive or a parameter the lowering reads fails here, with
    the name of what changed (the rewrite would silently stop applying, or stop working)."""
    from smcjax.batch._lowering.linalg import RULES, linalg_rule
    from smcjax.batch._lowering.trace import INLINED_CALLS, cond_branches, inlined_jaxpr

    x2, x3, v3 = jnp.eye(2), jnp.eye(3) * 2.0, jnp.ones(3)
    small = {
        "dot_general": (lambda a, b: a @ b, x3, v3),
        "eigh": (jnp.linalg.eigh, x2),
        "sort": (jnp.sort, v3[:2]),
        "cholesky": (jnp.linalg.cholesky, x3),
        "triangular_solve": (lambda a, b: jsl.solve_triangular(a, b, lower=True), x3, x3),
    }
    assert set(small) == set(RULES)
    for name, (f, *args) in small.items():
        eqn = _one(f, name, *args)
        rule = RULES[name]
        assert rule.required <= set(eqn.params) <= rule.known, (
            f"JAX changed the parameters of {name}: {sorted(eqn.params)}; the rule in "
            f"smcjax/batch/_lowering/linalg.py knows {sorted(rule.known)}")
        assert linalg_rule(eqn) is rule
    # call-like equations: the inlined body is a ClosedJaxpr under the parameter we read
    cj = jax.custom_jvp(lambda a: a * 2.0)
    cj.defjvp(lambda p, t: (p[0] * 2.0, t[0] * 2.0))
    cv = jax.custom_vjp(lambda a: a * 2.0)
    cv.defvjp(lambda a: (a * 2.0, None), lambda _, g: (g * 2.0,))
    for name, f in (("jit", jax.jit(lambda a: a + 1.0)), ("custom_jvp_call", cj),
                    ("custom_vjp_call", cv)):
        eqn = _one(f, name, v3)
        assert name in INLINED_CALLS
        assert isinstance(inlined_jaxpr(eqn), jax.extend.core.ClosedJaxpr), (name, sorted(eqn.params))
    eqn = _one(lambda a: jax.lax.cond(a[0] > 0, lambda z: z, lambda z: -z, a), "cond", v3)
    assert all(isinstance(b, jax.extend.core.ClosedJaxpr) for b in cond_branches(eqn))
    eqn = _one(lambda a: jax.lax.platform_dependent(a, cpu=lambda z: z, default=lambda z: -z),
               "platform_index", v3)
    assert eqn.params["platforms"] == (("cpu",), None)
    # literals are jax.extend.core.Literal with .val and .aval
    lits = [v for e in _eqns(lambda a: a * 3.0, v3) for v in e.invars
            if isinstance(v, jax.extend.core.Literal)]
    assert lits and float(lits[0].val) == 3.0 and lits[0].aval.shape == ()


def test_an_unknown_parameter_keeps_the_primitive(rng):
    """A parameter the rule does not know (a future JAX option) means: bind unchanged."""
    from smcjax.batch._lowering.linalg import linalg_rule

    eqn = _one(jnp.linalg.eigh, "eigh", jnp.eye(2))
    assert linalg_rule(eqn) is not None
    assert linalg_rule(eqn.replace(params={**eqn.params, "new_option": 1})) is None
    missing = {k: v for k, v in eqn.params.items() if k != "lower"}
    assert linalg_rule(eqn.replace(params=missing)) is None


def test_bind_unchanged_is_eval_jaxpr(rng):
    """Equations bound one at a time (literals, a repeated operand, a loop, a custom_jvp) give
    jax.core.eval_jaxpr's values."""
    import jax.core

    from smcjax.batch._lowering.trace import bind_unchanged, interpret

    def f(x):
        y = jax.lax.fori_loop(0, 3, lambda i, c: c * 1.5 + x, x)
        return jnp.cumsum(y * y + 2.0), jax.nn.relu(y - 1.0)

    x = jnp.asarray(rng.normal(size=4))
    closed = jax.make_jaxpr(f)(x)
    got = interpret(closed.jaxpr, closed.consts, [x], bind_unchanged)
    ref = jax.core.eval_jaxpr(closed.jaxpr, closed.consts, x)
    close(got, ref, rtol=0)


def test_scalarize_gather_out_of_bounds_is_the_fill_value(rng):
    """jnp.take with known indices, one out of bounds: NaN there (the fill value), as jnp.take."""
    def f(x):
        return jnp.take(x, jnp.array([2, 0, 7])), jnp.take(x, jnp.array([1, 9]), fill_value=-4.0)

    X = jnp.asarray(rng.normal(size=(5, 3)))
    ref = jax.vmap(f)(X)
    got = jax.jit(jax.vmap(scalarize(f)))(X)
    for a, b in zip(jax.tree_util.tree_leaves(ref), jax.tree_util.tree_leaves(got), strict=True):
        np.testing.assert_array_equal(np.asarray(b), np.asarray(a))
    assert np.isnan(np.asarray(got[0])[:, 2]).all() and (np.asarray(got[1])[:, 1] == -4.0).all()


def test_scalarize_platform_dependent_takes_this_backends_branch(rng):
    def f(x):
        return (jax.lax.platform_dependent(x, cpu=lambda z: 2.0 * z, default=lambda z: 3.0 * z),
                jax.lax.platform_dependent(x, tpu=lambda z: 4.0 * z, default=lambda z: 5.0 * z))

    X = jnp.asarray(rng.normal(size=(4, 2)))
    got = jax.vmap(scalarize(f))(X)
    ref = jax.vmap(f)(X)
    close(got, ref, rtol=0)
    if jax.default_backend() == "cpu":
        assert "cond" not in primitives(jax.vmap(scalarize(f)), X)  # resolved at trace time


def test_scalarize_binds_other_primitives_unchanged(rng):
    """A loop, a cumulative sum and a callback inside: bound unchanged on the re-assembled
    arrays, and a callback with known operands runs when the function runs, not at trace time."""
    calls = []

    def f(x):
        jax.debug.callback(lambda v: calls.append(float(v)), jnp.float64(1.0))
        y = jax.lax.fori_loop(0, 3, lambda i, c: c * 0.5 + x, x)
        return jnp.cumsum(y), jnp.linalg.norm(y)

    X = jnp.asarray(rng.normal(size=(3, 4)))
    g = jax.jit(jax.vmap(scalarize(f)))
    lowered = g.lower(X)
    assert calls == []
    got = lowered.compile()(X)
    jax.effects_barrier()
    assert calls  # ran with the compiled function
    calls.clear()
    close(got, jax.vmap(f)(X), rtol=1e-13)
