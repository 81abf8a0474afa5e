"""The batched kernels' jaxpr rewriting (internal to smcjax; see README.md beside this file).

Nothing outside :mod:`smcjax.batch` (and its tests and benchmarks) should import it; inside,
import the names below from this package, never from its modules.

* :func:`lower_small_linalg` (:mod:`.linalg`): a per-draw function with its small ``dot_general``,
  ``eigh``, ``cholesky``, ``triangular_solve`` and ``sort`` unrolled into elementwise arithmetic.
* :func:`scalarize`, :func:`evaluate_scalar` (:mod:`.scalar`): a per-draw function / jaxpr
  evaluated scalar by scalar on object arrays of scalars (:func:`scalar_objects`,
  :func:`pack_scalars`), the struct-of-arrays loop body of :mod:`smcjax.batch.fixed_step`.
"""

from smcjax.batch._lowering.linalg import MAX_DOT_CONTRACTION as MAX_DOT_CONTRACTION
from smcjax.batch._lowering.linalg import MAX_DOT_OUTPUT as MAX_DOT_OUTPUT
from smcjax.batch._lowering.linalg import MAX_FACTOR_SIZE as MAX_FACTOR_SIZE
from smcjax.batch._lowering.linalg import lower_small_linalg as lower_small_linalg
from smcjax.batch._lowering.scalar import evaluate_scalar as evaluate_scalar
from smcjax.batch._lowering.scalar import pack_scalars as pack_scalars
from smcjax.batch._lowering.scalar import scalar_objects as scalar_objects
from smcjax.batch._lowering.scalar import scalarize as scalarize
