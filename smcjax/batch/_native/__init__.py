"""The fixed-step kernel's scalarised step, and the adaptive kernel's attempt, as generated C
(internal to :mod:`smcjax.batch`).

* :mod:`.codegen`: a scalar jaxpr -> C source of a loop over steps and blocks of lanes;
* :mod:`.vector`: the same as explicit SIMD code (vector extensions, libmvec), the default;
* :mod:`.kernels`: small dense algebra as C loops (the pivoted inverse of the Rosenbrock W);
* :mod:`.build`: the system compiler, the shared-library cache, the host call from JAX.

:func:`native_steps` is what :func:`smcjax.batch.fixed_step.native_loop` calls (``backend="c"`` of
both kernels);
:func:`available` says whether it can run here (a C compiler) and why not.
"""

from __future__ import annotations

import hashlib

import jax.numpy as jnp
import numpy as np

from smcjax.batch._native import codegen, kernels, vector
from smcjax.batch._native.build import BuildError as BuildError
from smcjax.batch._native.build import compiler, load, run_steps
from smcjax.batch._native.codegen import Unsupported as Unsupported
from smcjax.batch._native.codegen import c_source
from smcjax.batch._native.vector import vector_source


def available() -> tuple[bool, str]:
    """(True, "") when a C compiler is found, else (False, the reason)."""
    if compiler() is None:
        return False, "no C compiler (`cc` not on PATH and $CC unset)"
    return True, ""


def _generator_digest() -> str:
    """A digest of the code generators' own source (a changed generator never reuses a build)."""
    h = hashlib.sha256()
    for mod in (codegen, kernels, vector):
        with open(mod.__file__, "rb") as f:
            h.update(f.read())
    return h.hexdigest()


#: part of every cache key
GENERATOR = _generator_digest()


def step_key(closed, n_params: int, n_carry: int, until: int | None = None) -> str:
    """A key of the step a ``closed`` per-draw jaxpr generates (its text and constants, the
    signature, ``until``, :data:`GENERATOR`)."""
    h = hashlib.sha256(str(closed.jaxpr).encode())
    for cst in closed.consts:
        a = np.asarray(cst)
        h.update(repr((a.dtype.str, a.shape)).encode() + a.tobytes())
    h.update(repr((n_params, n_carry, until, GENERATOR, __file__)).encode())
    return h.hexdigest()


def native_steps(key: str, make_step, p_rows, c_rows, k0: int, k1: int, until: int | None = None) -> list:
    """Steps k0 … k1 − 1 of the scalar step jaxpr ``make_step()`` (inputs k, the parameters, the
    carry; outputs the new carry; called only when no library is cached for ``key``) over the
    lanes of the (N,) vectors ``p_rows`` and ``c_rows``; returns the carry rows in their dtypes.
    ``until``: the row of a boolean carry scalar that ends a group of lanes' steps once set in all
    of them.  Raises :class:`Unsupported` or :class:`BuildError`."""
    def sources():  # the vector code with libmvec; else the scalar code with libm only
        step = make_step()
        try:
            first = vector_source(step, len(p_rows), len(c_rows), until=until)
        except Unsupported:  # e.g. float32: the scalar translation
            first = c_source(step, len(p_rows), len(c_rows), until=until)
        return first, c_source(step, len(p_rows), len(c_rows), simd_math=False, until=until)

    fn = load(key, sources)
    dtypes = [r.dtype for r in c_rows]
    params = jnp.stack([jnp.asarray(r, jnp.float64) for r in p_rows]) if p_rows else \
        jnp.zeros((0, c_rows[0].shape[0]), jnp.float64)
    carry = jnp.stack([jnp.asarray(r, jnp.float64) for r in c_rows])
    out = run_steps(fn, params, carry, k0, k1)
    return [out[i].astype(dt) for i, dt in enumerate(dtypes)]


__all__ = ["BuildError", "Unsupported", "available", "native_steps", "step_key"]
