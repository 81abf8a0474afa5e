"""Library kernels of the generated C: small dense algebra written once in C, with loops.

The scalarised attempt of a Rosenbrock method spends most of its statements on the pivoted
Gauss–Jordan inverse of W = I/(hγ) − J (``smcjax.batch.linsolve.gauss_jordan_inverse``): with
pivot rows that differ per lane, every row exchange and pivot-row extraction is a select over all
2n² entries of [W | I], per pivot — for the triple pendulum (n = 15) ~34k of the attempt's 59k
scalar statements, straight-line code that the CPU's instruction cache cannot hold.

:func:`gauss_jordan_inverse` is the same algorithm bound as one primitive, :data:`gj_inverse_p`,
on the n² entries of W (inputs and outputs are scalars, so the scalar evaluator passes it through
unchanged).  The code generators emit it as a call of ``smcjax_gj_inverse`` from
:func:`vector_kernels` (four lanes; row exchanges lane by lane, no selects) or
:func:`scalar_kernels`: loops
over the pivots, rows and columns, the same arithmetic in the same order as the JAX version
(compiled with ``-ffp-contract=off``: the same results, tested).  Under JAX (tracing, ``jit``,
``vmap``) the primitive evaluates the JAX version.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.extend.core import Primitive
from jax.interpreters import batching, mlir

from smcjax.batch import linsolve

gj_inverse_p = Primitive("smcjax_gj_inverse")
gj_inverse_p.multiple_results = True


def _impl(*entries, n: int):
    a = jnp.stack(jnp.broadcast_arrays(*entries), axis=-1)
    a = a.reshape(a.shape[:-1] + (n, n))
    inv = jnp.vectorize(linsolve.gauss_jordan_inverse, signature="(n,n)->(n,n)")(a)
    return [inv[..., i, j] for i in range(n) for j in range(n)]


def _abstract(*avals, n: int):
    if len(avals) != n * n:
        raise TypeError(f"smcjax_gj_inverse: {len(avals)} entries for n = {n}")
    shape, dtype = avals[0].shape, avals[0].dtype
    if any(a.shape != shape or a.dtype != dtype for a in avals):
        raise TypeError("smcjax_gj_inverse: entries of one shape and dtype")
    return [jax.core.ShapedArray(shape, dtype) for _ in avals]


def _batch(args, dims, *, n: int):
    size = next(a.shape[d] for a, d in zip(args, dims, strict=True) if d is not None)
    moved = [jnp.moveaxis(a, d, 0) if d is not None else jnp.broadcast_to(a, (size,) + a.shape)
             for a, d in zip(args, dims, strict=True)]
    return gj_inverse_p.bind(*moved, n=n), [0] * len(args)


gj_inverse_p.def_impl(_impl)
gj_inverse_p.def_abstract_eval(_abstract)
mlir.register_lowering(gj_inverse_p, mlir.lower_fun(_impl, multiple_results=True))
batching.primitive_batchers[gj_inverse_p] = _batch


def gauss_jordan_inverse(a):
    """W⁻¹ of one (n, n) matrix, as :func:`smcjax.batch.linsolve.gauss_jordan_inverse` (the same
    arithmetic), bound as :data:`gj_inverse_p` on its entries: a C loop in the generated code."""
    n = a.shape[0]
    flat = a.reshape(-1)
    outs = gj_inverse_p.bind(*[flat[k] for k in range(n * n)], n=n)
    return jnp.stack(outs).reshape(n, n)


#: the primitives the code generators emit as calls of the C kernels (name -> C function)
KERNELS = {gj_inverse_p.name: "smcjax_gj_inverse"}


def _source(t: str, absf: str, lanes: int, take: str, sel_best: str, sel_arg: str, one: str, zero: str,
            neg_one: str, arg_t: str, arg_zero: str, lane_of: str) -> str:
    return f"""
/* W^-1 by Gauss-Jordan elimination with partial pivoting on [W | I], as
   smcjax.batch.linsolve.gauss_jordan_inverse: the first row of largest |pivot| (a NaN counting as
   largest), the pivot row + 0.0 (the JAX version's masked row sum), the same operation order */
static __attribute__((noinline)) void smcjax_gj_inverse(int n, const {t} *restrict A, {t} *restrict OUT) {{
    {t} m[n][2 * n];
    for (int r = 0; r < n; r++)
        for (int c = 0; c < 2 * n; c++)
            m[r][c] = c < n ? A[r * n + c] : (c - n == r ? {one} : {zero});
    for (int k = 0; k < n; k++) {{
        {t} best = k == 0 ? {absf}(m[0][k]) : {neg_one};
        {arg_t} args = {arg_zero};
        for (int r = 1; r < n; r++) {{
            const {t} x = r >= k ? {absf}(m[r][k]) : {neg_one};
            const {take};
            best = {sel_best};
            args = {sel_arg};
        }}
        for (int l = 0; l < {lanes}; l++) {{
            const int p = (int){lane_of.format(v="args")};
            for (int c = 0; c < 2 * n; c++) {{
                const double rp = {lane_of.format(v="m[p][c]")} + 0.0;
                {lane_of.format(v="m[p][c]")} = {lane_of.format(v="m[k][c]")};
                {lane_of.format(v="m[k][c]")} = rp;
            }}
        }}
        const {t} piv = m[k][k];
        for (int c = 0; c < 2 * n; c++) m[k][c] = m[k][c] / piv;
        for (int r = 0; r < n; r++) {{
            if (r == k) continue;
            const {t} f = m[r][k];
            for (int c = 0; c < 2 * n; c++) m[r][c] = m[r][c] - f * m[k][c];
        }}
    }}
    for (int r = 0; r < n; r++)
        for (int c = 0; c < n; c++)
            OUT[r * n + c] = m[r][n + c];
}}
"""


def scalar_kernels() -> str:
    """The kernels' C on doubles (the scalar translation,
    :func:`~smcjax.batch._native.codegen.c_source`)."""
    return _source("double", "fabs", 1, "int take = (x > best) | ((x != x) & (best == best))",
                   "take ? x : best", "take ? (int64_t)r : args", "1.0", "0.0", "-1.0", "int64_t", "0", "{v}")


def vector_kernels(width: int) -> str:
    """The kernels' C on vectors of ``width`` lanes (the vector translation; uses its prelude's
    ``vd``, ``vl``, ``SELD``, ``SELL``, ``VD``, ``VL``, ``v_fabs``)."""
    return _source("vd", "v_fabs", width, "vl take = (x > best) | ((x != x) & (best == best))",
                   "SELD(take, x, best)", "SELL(take, VL(r), args)", "VD(1.0)", "VD(0.0)", "VD(-1.0)", "vl",
                   "VL(0)", "{v}[l]")


__all__ = ["KERNELS", "gauss_jordan_inverse", "gj_inverse_p", "scalar_kernels", "vector_kernels"]
