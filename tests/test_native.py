"""The fixed-step and adaptive kernels' loops as generated C (``backend="c"``, smcjax/batch/_native).

Oracles: the C translation of a scalar jaxpr gives what JAX computes for the same jaxpr (every
translated primitive, NaN/±0 edge cases, ``cond``, a gather with a traced index); the fixed-step
kernel with ``backend="c"`` gives the XLA loop's metrics to round-off on both paper systems; the
adaptive kernel's C loop takes the XLA loop's steps per draw (explicit pair; Rodas5P in the slow
tier), reports a step cap and a NaN draw per draw, and reuses its build for new tolerances.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from smcjax.batch._native import available
from smcjax.batch._native.build import load
from smcjax.batch._native.codegen import BLOCK, Unsupported, c_source
from smcjax.batch._native.vector import vector_source
from smcjax.errors import ConfigError

needs_cc = pytest.mark.skipif(not available()[0], reason="no C compiler: the generated-C loop cannot be built")


def _step(k, p, s0, s1, s2):
    """A made-up step using the primitives the scalarised closed loop holds."""
    x = s0 + p * k.astype(jnp.float64) - 0.5
    y = jnp.maximum(x, s1)  # NaN-propagating
    z = jnp.where(x > 0, jnp.sqrt(jnp.abs(x)), jnp.sin(x)) + jnp.cos(y) * jnp.exp(-jnp.abs(s2))
    idx = (x > s1).astype(jnp.int32)
    w = jnp.stack([z, y])[idx]  # a gather with a traced index
    c = jax.lax.cond(x > 1.0, lambda a: a * 2.0, lambda a: a - 1.0, w)
    v = x**3 + jnp.sign(s2) * jnp.minimum(jnp.atan2(y, 1.0 + z * z), 3.0) + jnp.clip(s2, -1.0, 1.0)
    t = jnp.where(jnp.isfinite(v), v, 7.0) / (1.0 + jnp.abs(p))
    return [c * 0.5, jnp.tanh(t) + jnp.log1p(jnp.abs(w)), (s2 * 0.9 + jnp.floor(x)) % 5.0]


def _closed():
    f64 = jax.ShapeDtypeStruct((), jnp.float64)
    return jax.make_jaxpr(_step)(jax.ShapeDtypeStruct((), jnp.int64), f64, f64, f64, f64)


@needs_cc
@pytest.mark.parametrize("vector", [False, True])
@pytest.mark.parametrize("simd_math", [True, False])
def test_generated_c_computes_what_jax_computes(simd_math, vector):
    """Three steps of the made-up step over 16 lanes (random values, a NaN, ±0, ±inf): the C
    translation equals ``jax.vmap`` of the jaxpr to a few ulp (libmvec's vector sin/cos/exp may
    differ from scalar libm by ≤ 4 ulp), NaN where JAX gives NaN."""
    closed = _closed()
    src = (vector_source(closed, 1, 3, mvec=simd_math) if vector else c_source(closed, 1, 3, simd_math=simd_math))
    fn = load(f"test-{simd_math}-" + src, lambda: (src, c_source(closed, 1, 3, simd_math=False)))
    lanes = 2 * BLOCK
    rng = np.random.default_rng(3)
    P = rng.normal(size=(1, lanes))
    S = rng.normal(size=(3, lanes)) * 2
    S[0, 1], S[1, 2], S[2, 3], S[2, 4], S[0, 5] = np.nan, np.inf, -0.0, 0.0, -np.inf
    out = S.copy()
    fn(lanes, 0, BLOCK, 0, 3, P.ctypes.data, out.ctypes.data)  # two calls on disjoint lane ranges
    fn(lanes, BLOCK, lanes, 0, 3, P.ctypes.data, out.ctypes.data)
    want = [jnp.asarray(S[i]) for i in range(3)]
    for k in range(3):
        want = jax.vmap(lambda p, a, b, c, k=k: _step(jnp.int64(k), p, a, b, c))(jnp.asarray(P[0]), *want)
    want = np.stack([np.asarray(w) for w in want])
    np.testing.assert_array_equal(np.isnan(out), np.isnan(want))
    ok = ~np.isnan(want)
    np.testing.assert_allclose(out[ok], want[ok], rtol=1e-13, atol=1e-14)


def _looped(k, p, s0, s1, s2):
    """A made-up step with loops: a fori_loop over a dynamic row update (float and integer carry),
    a scan with xs and ys run in reverse, nested in an outer scan, and a map over constants."""
    basis = jnp.eye(3)

    def body(i, c):
        rows, n = c
        row = jnp.stack([s0 * i, s1 + i, jnp.sin(s2 * i)])
        return jax.lax.dynamic_update_index_in_dim(rows, row * p, i, 0), n + (s0 > i).astype(jnp.int32)

    rows, n = jax.lax.fori_loop(0, 4, body, (jnp.zeros((4, 3)), jnp.int32(0)))

    def outer(c, x):
        def inner(a, y):
            return a * 0.5 + y * x, a - y
        a, ys = jax.lax.scan(inner, c, rows[:, 1], reverse=True)
        return a + jnp.sum(ys), jnp.cos(a)

    acc, zs = jax.lax.scan(outer, s1, rows[:, 0])
    cols = jax.lax.map(lambda e: jnp.sum(e * rows[1:, :], axis=1), basis)  # (3, 3)
    return [acc + k.astype(jnp.float64), jnp.sum(zs) + n.astype(jnp.float64), jnp.sum(cols * cols.T) + s2]


@needs_cc
@pytest.mark.parametrize("vector", [False, True, "parts"])
def test_generated_loops_compute_what_jax_computes(vector):
    """``lax.scan``/``fori_loop`` kept as loops (the scalar evaluator's ``loops=True``): C loops in
    the vector code (also cut into functions of 7 statements, loop calls and values crossing the
    cuts), unrolled in the scalar code — all equal ``jax.vmap`` of the step."""
    from smcjax.batch._lowering import scalarize

    f64 = jax.ShapeDtypeStruct((), jnp.float64)
    closed = jax.make_jaxpr(scalarize(_looped, loops=True))(jax.ShapeDtypeStruct((), jnp.int64), f64, f64, f64, f64)
    assert "scan" in str(closed.jaxpr)
    src = (vector_source(closed, 1, 3, chunk=7 if vector == "parts" else None) if vector
           else c_source(closed, 1, 3))
    if vector:
        assert "loop0(" in src and "for (int64_t it" in src
    assert ("part3(" in src) == (vector == "parts")
    fn = load("test-loops-" + src, lambda: (src, None))
    lanes = BLOCK
    rng = np.random.default_rng(7)
    P = rng.normal(size=(1, lanes))
    S = rng.normal(size=(3, lanes))
    out = S.copy()
    fn(lanes, 0, lanes, 0, 2, P.ctypes.data, out.ctypes.data)
    want = [jnp.asarray(S[i]) for i in range(3)]
    for k in range(2):
        want = jax.vmap(lambda p, a, b, c, k=k: _looped(jnp.int64(k), p, a, b, c))(jnp.asarray(P[0]), *want)
    np.testing.assert_allclose(out, np.stack([np.asarray(w) for w in want]), rtol=1e-12, atol=1e-13)


def _numpy_gauss_jordan(a):
    """linsolve.gauss_jordan_inverse's steps in NumPy (IEEE operations one at a time)."""
    n = a.shape[0]
    m = np.concatenate([a, np.eye(n)], axis=1)
    rows = np.arange(n)
    with np.errstate(all="ignore"):
        for k in range(n):
            p = np.argmax(np.where(rows >= k, np.abs(m[:, k]), -1.0))
            row_p = np.sum(np.where((rows == p)[:, None], m, 0.0), axis=0)
            m[p] = m[k]
            m[k] = row_p
            pivot = row_p / row_p[k]
            m = m - np.where(rows == k, 0.0, m[:, k])[:, None] * pivot[None, :]
            m[k] = pivot
    return m[:, n:]


@needs_cc
@pytest.mark.parametrize("vector", [False, True])
def test_gauss_jordan_kernel_equals_the_jax_elimination_bit_for_bit(vector):
    """The pivoted inverse as a C kernel (smcjax/batch/_native/kernels.py): per lane (each with its
    own pivot order: random, a row exchange forced at every pivot, a singular matrix, tiny
    entries) the same bits as ``linsolve.gauss_jordan_inverse``'s steps in NumPy — the same
    arithmetic in the same order; through ``jit(vmap)`` the primitive and the scalarised JAX
    version give it to round-off (XLA may turn x / broadcast(y) into x · (1/y))."""
    from smcjax.batch._lowering import scalarize
    from smcjax.batch._native.kernels import gauss_jordan_inverse as kernel_inverse
    from smcjax.batch.linsolve import gauss_jordan_inverse

    n = 5

    def step(k, *s):
        a = jnp.stack(s).reshape(n, n) + jnp.eye(n) * k.astype(jnp.float64)
        return list(kernel_inverse(a).reshape(-1))

    f64 = jax.ShapeDtypeStruct((), jnp.float64)
    closed = jax.make_jaxpr(scalarize(step))(jax.ShapeDtypeStruct((), jnp.int64), *[f64] * (n * n))
    assert "smcjax_gj_inverse" in str(closed.jaxpr)
    src = vector_source(closed, 0, n * n) if vector else c_source(closed, 0, n * n)
    fn = load("test-gj-" + src, lambda: (src, None))
    lanes = BLOCK
    rng = np.random.default_rng(5)
    mats = rng.normal(size=(lanes, n, n))
    mats[1] = np.flipud(np.diag(np.arange(1.0, n + 1)))  # an exchange at every pivot
    mats[2, :, 0] = 0.0  # singular: a zero column
    mats[3] *= 1e-300
    S = np.ascontiguousarray(mats.reshape(lanes, n * n).T)
    out = S.copy()
    fn(lanes, 0, lanes, 0, 1, np.zeros(1).ctypes.data, out.ctypes.data)
    want = np.stack([_numpy_gauss_jordan(m).reshape(-1) for m in mats]).T
    np.testing.assert_array_equal(out, want)
    for f in (kernel_inverse, scalarize(gauss_jordan_inverse)):  # XLA: to round-off
        via_jax = np.asarray(jax.jit(jax.vmap(f))(jnp.asarray(mats))).reshape(lanes, n * n).T
        np.testing.assert_array_equal(np.isnan(via_jax), np.isnan(want))
        ok = np.isfinite(want)
        np.testing.assert_allclose(via_jax[ok], want[ok], rtol=1e-12)


def test_unsupported_primitive_is_named():
    closed = jax.make_jaxpr(lambda k, p, a: [jax.lax.erf_inv(a) * p])(jnp.int64(0), 0.5, 0.5)
    with pytest.raises(Unsupported, match="erf_inv"):
        c_source(closed, 1, 1)


# --- the kernel ------------------------------------------------------------------------------------

def _metrics(system, controller, n, t1, dt, backend, draws_seed=0, change=None):
    from smcjax.batch import example_builder, simulate_batch
    from smcjax.control.controllers import make_controller
    from smcjax.studies.tune import sample_draws
    from smcjax.systems import get_example

    ex = get_example(system)
    p = {k: np.array(v) for k, v in sample_draws(system, n, draws_seed).items()}
    if change:
        for k, (i, v) in change.items():
            p[k][i] = v
    res = simulate_batch(example_builder(ex), {k: jnp.asarray(v) for k, v in p.items()},
                         make_controller(controller, ex.gains[controller]), method="fixed-step", t1=t1, dt=dt,
                         backend=backend)
    return res


_NAMES = ("max_abs_error", "max_abs_error_rate", "control_cost", "max_abs_control", "total_variation",
          "integral_squared_error", "final_abs_error", "max_uncertainty_inf_norm")


def _rel(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


@needs_cc
@pytest.mark.parametrize("system,controller,dt", [("spherical-pendulum", "diag-smc", 1e-4),
                                                   ("triple-pendulum", "matrix-smc", 1e-5)])
def test_c_backend_gives_the_xla_loops_metrics(system, controller, dt):
    """9 draws (not a multiple of the block: padded lanes), 200 steps: every metric equal to the
    XLA loop's to round-off (the small e = q_c − q amplifies it to ~1e-9 of max|e|)."""
    c = _metrics(system, controller, 9, 200 * dt, dt, "c")
    x = _metrics(system, controller, 9, 200 * dt, dt, "xla")
    for q in _NAMES:
        assert _rel(getattr(c.metrics, q), getattr(x.metrics, q)) < 1e-8, q
    np.testing.assert_array_equal(np.asarray(c.diverged), np.asarray(x.diverged))
    np.testing.assert_array_equal(np.asarray(c.num_steps), np.asarray(x.num_steps))


@needs_cc
def test_c_backend_flags_a_diverging_draw_and_spares_the_others():
    """One draw with an absurd actual gravity (g = 1e12) turns non-finite: flagged for that draw
    alone, the other draws' metrics as in a batch without it."""
    bad = _metrics("spherical-pendulum", "diag-smc", 4, 0.02, 1e-4, "c", change={"g": (1, 1e12)})
    good = _metrics("spherical-pendulum", "diag-smc", 4, 0.02, 1e-4, "c")
    div = np.asarray(bad.diverged)
    assert div[1] and not div[[0, 2, 3]].any()
    for q in ("max_abs_error", "control_cost"):
        a, b = np.asarray(getattr(bad.metrics, q)), np.asarray(getattr(good.metrics, q))
        np.testing.assert_array_equal(a[[0, 2, 3]], b[[0, 2, 3]])


def test_backend_errors_name_the_option():
    with pytest.raises(ConfigError, match="backend must be one of"):
        _metrics("spherical-pendulum", "diag-smc", 2, 0.001, 1e-4, "fortran")
    if available()[0]:
        from smcjax.batch import example_builder, simulate_batch
        from smcjax.control.controllers import make_controller
        from smcjax.systems import get_example

        ex = get_example("spherical-pendulum")
        with pytest.raises(ConfigError, match="backend='c' runs the scalarised loop body only"):
            simulate_batch(example_builder(ex), {"m": jnp.array([5.0, 5.1])},
                           make_controller("diag-smc", ex.gains["diag-smc"]), method="fixed-step", t1=0.001,
                           dt=1e-4, backend="c", lower_linalg=False)


def test_forward_only_selection_and_record():
    """A sweep (forward_only) gets backend 'auto' where a compiler exists, not recorded in the
    engine's dict (round-off only); a differentiated run never gets it; a forced backend is recorded."""
    import dataclasses

    from smcjax.batch.engine import select_engine
    from smcjax.systems import get_example

    ex = get_example("spherical-pendulum")
    kw = dict(t1=0.1, dt=1e-4)
    fwd, why = select_engine(kw, ex.problem(), forward_only=True)
    plain, _ = select_engine(kw, ex.problem())
    grad, _ = select_engine(kw, ex.problem(), purpose="gradient", forward_only=True)
    assert plain.backend is None and grad.backend is None
    if available()[0]:
        assert fwd.backend == "auto" and "generated C" in why
    assert "backend" not in fwd.to_dict()
    assert dataclasses.replace(fwd, backend="c").to_dict()["backend"] == "c"


# --- the adaptive kernel's loop as generated C ------------------------------------------------------

def _adaptive(system, controller, n, t1, backend, method="dopri5", change=None, **kw):
    from smcjax.batch import example_builder, simulate_batch
    from smcjax.control.controllers import make_controller
    from smcjax.studies.tune import sample_draws
    from smcjax.systems import get_example

    ex = get_example(system)
    p = {k: np.array(v) for k, v in sample_draws(system, n, 0).items()}
    for k, (i, v) in (change or {}).items():
        p[k][i] = v
    return simulate_batch(example_builder(ex), {k: jnp.asarray(v) for k, v in p.items()},
                          make_controller(controller, ex.gains[controller]), method="adaptive",
                          adaptive_method=method, t1=t1, rtol=kw.pop("rtol", 1e-7), atol=1e-10, backend=backend,
                          stage_loop=False, **kw)


@needs_cc
def test_adaptive_c_backend_takes_the_xla_loops_steps(monkeypatch, tmp_path):
    """Dormand–Prince 5 with per-draw steps, 6 draws (padded to the vector width), the PID loop
    (not chattering: round-off is not amplified): the same accepted/rejected steps per draw as
    XLA's while loop and every metric to round-off; a step cap hit in C is reported per draw as
    in XLA; another tolerance reuses the build (tolerances, t1 and the cap are inputs)."""
    import os

    from smcjax.batch._native.build import cache_dir

    # a build cache of its own: tests in the other worker may add libraries to the shared one
    monkeypatch.setenv("SMCJAX_NATIVE_DIR", str(tmp_path))
    c = _adaptive("spherical-pendulum", "pid", 6, 0.3, "c")
    x = _adaptive("spherical-pendulum", "pid", 6, 0.3, "xla")
    for f in ("num_steps", "num_accepted_steps", "num_rejected_steps", "status"):
        np.testing.assert_array_equal(np.asarray(getattr(c, f)), np.asarray(getattr(x, f)), err_msg=f)
    for q in _NAMES:  # libmvec's vector sin/cos differ from XLA's by a few ulp
        assert _rel(getattr(c.metrics, q), getattr(x.metrics, q)) < 1e-8, q
    builds = set(os.listdir(cache_dir()))
    assert builds  # the first call built into this test's cache
    capped = _adaptive("spherical-pendulum", "pid", 6, 0.4, "c", rtol=1e-9, max_steps=20)
    capped_x = _adaptive("spherical-pendulum", "pid", 6, 0.4, "xla", rtol=1e-9, max_steps=20)
    assert set(os.listdir(cache_dir())) == builds  # no new library for a new rtol, t1 or cap
    np.testing.assert_array_equal(np.asarray(capped.status), np.asarray(capped_x.status))
    np.testing.assert_array_equal(np.asarray(capped.num_steps), 20)
    assert np.asarray(capped.diverged).all()


@needs_cc
def test_adaptive_c_backend_flags_a_diverging_draw_and_spares_the_others():
    """A NaN gravity in one draw: that draw stops at once with status 'nonfinite' and is flagged
    (as in XLA's loop); its vector's other lanes go on to t1 with the numbers of a batch without it."""
    from smcjax.closedloop.simulate import STATUS_NAMES

    bad = _adaptive("spherical-pendulum", "pid", 4, 0.05, "c", change={"g": (1, np.nan)})
    good = _adaptive("spherical-pendulum", "pid", 4, 0.05, "c")
    div = np.asarray(bad.diverged)
    assert div[1] and not div[[0, 2, 3]].any()
    assert STATUS_NAMES[int(bad.status[1])] == "nonfinite"
    for q in ("max_abs_error", "control_cost"):
        a, b = np.asarray(getattr(bad.metrics, q)), np.asarray(getattr(good.metrics, q))
        np.testing.assert_array_equal(a[[0, 2, 3]], b[[0, 2, 3]])


def test_adaptive_backend_rules():
    """Sweeps (forward_only) of an explicit pair get backend 'auto'; Rosenbrock methods only from
    NATIVE_ROSENBROCK_DRAW_SECONDS of work on (their build costs more than XLA's compile), the
    reason saying why either way; a differentiated run drops 'auto' and refuses 'c'; the kernel
    names the option on bad values."""
    from smcjax.batch.engine import NATIVE_ROSENBROCK_DRAW_SECONDS, differentiated, select_engine
    from smcjax.control.controllers import make_controller
    from smcjax.systems import get_example

    ex = get_example("spherical-pendulum")
    ctrl = make_controller("pid", ex.gains["pid"])
    kw = dict(t1=0.1, rtol=1e-7, atol=1e-10)
    fwd, why = select_engine({**kw, "adaptive_method": "dopri5"}, ex.problem(), ctrl, forward_only=True)
    stiff, _ = select_engine({**kw, "adaptive_method": "rodas5p"}, ex.problem(), ctrl, forward_only=True)
    assert stiff.backend is None
    few = int(NATIVE_ROSENBROCK_DRAW_SECONDS / kw["t1"]) - 1
    small, why_small = select_engine({**kw, "adaptive_method": "rodas5p"}, ex.problem(), ctrl, forward_only=True,
                                     draws=few)
    big, why_big = select_engine({**kw, "adaptive_method": "rodas5p"}, ex.problem(), ctrl, forward_only=True,
                                 draws=few + 1)
    assert small.backend is None
    if available()[0]:
        assert fwd.backend == "auto" and "generated C" in why
        assert f"{few} draws" in why_small and "backend='c' forces it" in why_small
        assert "not known" in select_engine({**kw, "adaptive_method": "rodas5p"}, ex.problem(), ctrl,
                                            forward_only=True)[1]
        assert big.backend == "auto" and "generated C" in why_big
        assert differentiated(big)[0].backend is None
    assert "backend" not in fwd.to_dict()
    assert differentiated(fwd)[0].backend is None
    import dataclasses
    with pytest.raises(ConfigError, match="runs forward only"):
        differentiated(dataclasses.replace(fwd, backend="c"))
    with pytest.raises(ConfigError, match="backend must be one of"):
        _adaptive("spherical-pendulum", "pid", 2, 0.01, "fortran")
    if available()[0]:
        with pytest.raises(ConfigError, match="gradients='forward'"):
            _adaptive("spherical-pendulum", "pid", 2, 0.01, "c", gradients="reverse")


@needs_cc
@pytest.mark.slow
def test_adaptive_c_backend_rosenbrock_takes_the_xla_loops_steps():
    """Rodas5P (Jacobian, the Gauss–Jordan kernel, 8 stages; slow: cc builds ~10⁴ statements): the
    same steps as XLA's loop on the spherical pendulum's paper gains, and metrics within 1e-7 or 5×
    the spread between XLA's own two formulations of the kernel (scalarised and vmapped, same
    steps) where that is larger: ΔE = ∫|u| and the total variation amplify round-off (diag-smc's
    D_i switches sign; measured spread 5.8e-8 in ΔE, C vs XLA 1.45e-7)."""
    c = _adaptive("spherical-pendulum", "diag-smc", 5, 0.2, "c", method="rodas5p")
    x = _adaptive("spherical-pendulum", "diag-smc", 5, 0.2, "xla", method="rodas5p")
    v = _adaptive("spherical-pendulum", "diag-smc", 5, 0.2, "xla", method="rodas5p", lower_linalg=False)
    for f in ("num_steps", "num_accepted_steps", "status"):
        np.testing.assert_array_equal(np.asarray(getattr(c, f)), np.asarray(getattr(x, f)), err_msg=f)
        np.testing.assert_array_equal(np.asarray(getattr(v, f)), np.asarray(getattr(x, f)), err_msg=f)
    for q in _NAMES:
        spread = _rel(getattr(v.metrics, q), getattr(x.metrics, q))
        assert _rel(getattr(c.metrics, q), getattr(x.metrics, q)) < max(1e-7, 5 * spread), q
