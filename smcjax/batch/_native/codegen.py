"""A scalar jaxpr as a C function: the fixed-step kernel's loop body, compiled by the system's C compiler.

:func:`c_source` turns the jaxpr of one *scalarised* step (every variable a 0-d value: what
:func:`smcjax.batch._lowering.evaluate_scalar` leaves after it has unrolled a draw's step into
scalar arithmetic) into a C translation unit with one entry point::

    void smcjax_run(int64_t lanes, int64_t b0, int64_t b1, int64_t k0, int64_t k1, const double *P, double *S)

``P`` holds the parameters and ``S`` the loop carry, one row of ``lanes`` doubles per scalar
(struct of arrays, ``lanes`` a multiple of :data:`BLOCK`); the call runs the lanes b0 … b1 − 1
(multiples of :data:`BLOCK`: threads take disjoint ranges).  For each block of :data:`BLOCK`
lanes it runs the steps k = k0 … k1 − 1 with the carry held in a small array, the step's body
inside a ``#pragma omp simd`` loop over the block's lanes — what XLA's ~200 separate loop fusions
per step (one per output vector) do, in one pass that the compiler vectorises across lanes.

Semantics are those of the jaxpr's primitives on scalars: NaN-propagating ``max``/``min`` (as
XLA's), ``select_n``, ``cond`` (every branch evaluated, the index selects: the branches are pure),
integer division and remainder truncating toward zero, ``round`` by its rounding method.  A
primitive outside :data:`SUPPORTED` (or a non-scalar variable) raises :class:`Unsupported`
naming it, so the caller keeps the XLA loop.
"""

from __future__ import annotations

import itertools
import math

import jax
import numpy as np

from smcjax.batch._lowering.movement import MOVEMENT, MULTI_MOVEMENT, join_elements, select_elements
from smcjax.batch._lowering.scalar import scalar_objects
from smcjax.batch._lowering.trace import cond_branches
from smcjax.batch._native.kernels import KERNELS, scalar_kernels

#: lanes per block: the carry of a block lives in a (scalars × BLOCK) array, the step body is
#: vectorised over the block (4 doubles per AVX2 register, two registers)
BLOCK = 8

_UNARY_F = {
    "sqrt": "sqrt", "cbrt": "cbrt", "exp": "exp", "exp2": "exp2", "log": "log", "log1p": "log1p",
    "expm1": "expm1", "sin": "sin", "cos": "cos", "tan": "tan", "asin": "asin", "acos": "acos",
    "atan": "atan", "sinh": "sinh", "cosh": "cosh", "tanh": "tanh", "asinh": "asinh", "acosh": "acosh",
    "atanh": "atanh", "erf": "erf", "erfc": "erfc", "floor": "floor", "ceil": "ceil",
}
_BINARY_F = {"pow": "pow", "atan2": "atan2", "nextafter": "nextafter"}
_INFIX = {"add": "+", "add_any": "+", "sub": "-", "mul": "*"}
_COMPARE = {"eq": "==", "ne": "!=", "lt": "<", "le": "<=", "gt": ">", "ge": ">="}
_STRUCTURAL = {"cond", "pjit", "jit", "closed_call", "core_call", "custom_jvp_call", "custom_vjp_call",
               "custom_vjp_call_jaxpr", "remat", "checkpoint"}
#: the primitives :func:`c_source` translates
SUPPORTED = frozenset({*_UNARY_F, *_BINARY_F, *_INFIX, *_COMPARE, *_STRUCTURAL, *MOVEMENT, *MULTI_MOVEMENT, *KERNELS,
                       "div", "rem", "neg", "abs",
                       "sign", "max", "min", "integer_pow", "rsqrt", "logistic", "square", "round",
                       "is_finite", "and", "or", "not", "xor", "select_n", "clamp", "convert_element_type",
                       "copy", "copy_p", "stop_gradient"})
#: vector versions from glibc's libmvec (``-lmvec``), declared so that the lane loop vectorises
#: through them (glibc only declares them itself under ``-ffast-math``)
SIMD_MATH = ("sin", "cos", "tan", "asin", "acos", "atan", "sinh", "cosh", "tanh", "asinh", "acosh", "atanh",
             "exp", "exp2", "expm1", "log", "log1p", "cbrt", "erf", "erfc", "pow", "atan2")
_SIMD_BINARY = ("pow", "atan2")


class Unsupported(Exception):
    """The jaxpr holds something the C translation does not handle (the message names it)."""


def _ctype(dtype) -> str:
    dt = np.dtype(dtype)
    if dt == np.float64:
        return "double"
    if dt == np.float32:
        return "float"
    if dt == np.bool_:
        return "int"
    if dt.kind in "iu":
        return f"{'u' if dt.kind == 'u' else ''}int{8 * dt.itemsize}_t"
    raise Unsupported(f"dtype {dt}")


def _is_float(dtype) -> bool:
    return np.dtype(dtype).kind == "f"


def _literal(val, dtype) -> str:
    dt = np.dtype(dtype)
    v = np.asarray(val).reshape(())
    if dt == np.bool_:
        return "1" if bool(v) else "0"
    if dt.kind in "iu":
        return f"(({_ctype(dt)}){int(v)}LL)"
    x = float(v)
    if math.isnan(x):
        out = "NAN"
    elif math.isinf(x):
        out = "INFINITY" if x > 0 else "(-INFINITY)"
    else:
        out = repr(x)
        if "e" not in out and "." not in out:
            out += ".0"
    return f"(({_ctype(dt)}){out})"


def _c(x, dtype) -> str:
    """An element of an object array as C: a C expression (str) as it is, a known value as a literal."""
    return x if isinstance(x, str) else _literal(x, dtype)


def _scalar(x: str) -> np.ndarray:
    out = np.empty((), object)
    out[()] = x
    return out


#: the most index combinations a gather or dynamic slice with traced indices is expanded into
MAX_INDEX_COMBINATIONS = 256


class _Emitter:
    """Emits C for a jaxpr whose values are object arrays of C expressions (``str``) or known
    scalars: scalars for arithmetic, small arrays only through data movement."""

    def __init__(self):
        self.lines: list[str] = []
        self.count = 0
        self.functions: list[str] = []  # top-level C functions the lines call (loops)

    def define(self, dtype, expr: str) -> str:
        self.count += 1
        name = f"v{self.count}"
        self.lines.append(f"const {self.tname(dtype)} {name} = {expr};")
        return name

    def kernel(self, eqn, ins: list[np.ndarray]) -> list[np.ndarray]:
        """A library kernel (:mod:`.kernels`) on scalar operands: one statement that fills an
        array of its inputs, calls the C function and names its outputs.  The statement starts
        with ``/*defs T:name ...*/``, the names it defines (read by the vector code's chunking)."""
        name = eqn.primitive.name
        dt = eqn.outvars[0].aval.dtype
        if np.dtype(dt) != np.float64 or any(x.shape != () for x in ins):
            raise Unsupported(f"{name} on non-scalar or non-float64 operands")
        t = self.tname(dt)
        self.count += 1
        tag = self.count
        args = ", ".join(self.lit(x[()], dt) for x in ins)
        outs = [f"v{self.count + 1 + i}" for i in range(len(eqn.outvars))]
        self.count += len(outs)
        head = "/*defs " + " ".join(f"{t}:{o}" for o in outs) + "*/ "
        self.lines.append(head + f"{t} KI{tag}[{len(ins)}] = {{{args}}}; {t} KO{tag}[{len(outs)}]; "
                          f"{KERNELS[name]}({int(eqn.params['n'])}, KI{tag}, KO{tag}); "
                          + " ".join(f"const {t} {o} = KO{tag}[{i}];" for i, o in enumerate(outs)))
        return [_scalar(o) for o in outs]

    def scan(self, eqn, ins: list[np.ndarray]) -> list[np.ndarray]:
        """A scalarised ``lax.scan`` (:func:`smcjax.batch._lowering.scalar._scan`: scalar carry,
        (L,) xs and ys), unrolled here; the vector code emits a loop."""
        prm = eqn.params
        body, nc, ncar, length = prm["jaxpr"], prm["num_consts"], prm["num_carry"], prm["length"]
        consts, carry, xs = ins[:nc], ins[nc:nc + ncar], ins[nc + ncar:]
        if any(o.shape != () for o in consts + carry) or any(o.shape != (length,) for o in xs):
            raise Unsupported("a scan that is not scalarised")
        ys = [np.empty((length,), object) for _ in eqn.outvars[ncar:]]
        order = range(length - 1, -1, -1) if prm["reverse"] else range(length)
        for i in order:
            outs = self.jaxpr(body.jaxpr, body.consts, [*consts, *carry, *[_scalar(x[i]) for x in xs]])
            carry = outs[:ncar]
            for y, o in zip(ys, outs[ncar:], strict=True):
                y[i] = o[()]
        return [*carry, *ys]

    # the hooks the vector emitter (:class:`_VectorEmitter`) overrides
    def tname(self, dtype) -> str:
        """The C type of a value of ``dtype``."""
        return _ctype(dtype)

    def lit(self, x, dtype) -> str:
        return _c(x, dtype)

    def sel(self, test: str, a: str, b: str, dtype) -> str:
        """``a`` where ``test`` holds, else ``b``."""
        return f"({test} ? {a} : {b})"

    def all_equal(self, items) -> str:
        """``v == k`` for every (v, k, dtype) of ``items``."""
        return "(" + " & ".join(f"({v} == {k})" for v, k, _ in items) + ")"

    def index_is(self, index: str, b: int, is_bool: bool, dtype) -> str:
        """The test that a ``cond``/``select_n`` index picks case ≤ ``b`` (a bool index: False)."""
        return f"!{index}" if is_bool and b == 0 else f"({index} <= {b})"

    def clamp_index(self, v: str, r: int, dtype) -> str:
        return self.define(dtype, f"({v} < 0 ? 0 : ({v} > {r} ? {r} : {v}))")

    def jaxpr(self, jaxpr, consts, args: list[np.ndarray]) -> list[np.ndarray]:
        """Emit ``jaxpr`` on the object arrays ``args``; returns its outputs (object arrays)."""
        env: dict = {}

        def read(a):
            if hasattr(a, "val"):  # a Literal
                return scalar_objects(np.asarray(a.val))
            return env[a]

        for v, cst in zip(jaxpr.constvars, consts, strict=True):
            env[v] = scalar_objects(np.asarray(cst))
        for v, a in zip(jaxpr.invars, args, strict=True):
            env[v] = a
        for eqn in jaxpr.eqns:
            ins = [read(a) for a in eqn.invars]
            name = eqn.primitive.name
            if name in MULTI_MOVEMENT:
                outs = join_elements(eqn, ins)
            elif name in MOVEMENT:
                outs = self.movement(eqn, ins)
            elif name in _STRUCTURAL:
                outs = self.structural(eqn, ins)
            elif name in KERNELS:
                outs = self.kernel(eqn, ins)
            elif name == "scan":
                outs = self.scan(eqn, ins)
            else:
                for x, v in zip(ins, eqn.invars, strict=True):
                    if x.shape != ():
                        raise Unsupported(f"{name} on a non-scalar operand {v.aval}")
                scal = [self.lit(x[()], v.aval.dtype) for x, v in zip(ins, eqn.invars, strict=True)]
                outs = [_scalar(o) for o in self.equation(eqn, scal)]
            for o, val in zip(eqn.outvars, outs, strict=True):
                env[o] = val
        return [read(a) for a in jaxpr.outvars]

    def movement(self, eqn, ins: list[np.ndarray]) -> list[np.ndarray]:
        """Slices, reshapes, ... by element numbers; a gather or dynamic slice whose indices are
        traced: every index combination in range, selected by comparisons (indices clamped, as XLA)."""
        rest = ins[1:]
        traced = [(i, idx) for i, o in enumerate(rest) for idx in np.ndindex(o.shape) if isinstance(o[idx], str)]
        if not traced:
            return select_elements(eqn, ins)
        name, src = eqn.primitive.name, ins[0]
        out_dt = eqn.outvars[0].aval.dtype
        fill = None  # FILL_OR_DROP: an index out of range gives the fill value (not clamped)
        if name == "gather" and eqn.params.get("mode") == jax.lax.GatherScatterMode.FILL_OR_DROP:
            fv = eqn.params.get("fill_value")
            if fv is None and not _is_float(out_dt):
                raise Unsupported("an integer gather with traced indices in fill mode")
            fill = self.lit(np.nan if fv is None else fv, out_dt)
        if name == "gather":
            dims, sizes = eqn.params["dimension_numbers"], eqn.params["slice_sizes"]
            ivd = eqn.invars[1].aval.ndim - 1  # jax puts the index vector in the last dimension
            ranges = [src.shape[dims.start_index_map[idx[ivd]]] - sizes[dims.start_index_map[idx[ivd]]]
                      for _, idx in traced]
        elif name == "dynamic_slice":
            sizes = eqn.params["slice_sizes"]
            ranges = [src.shape[i] - sizes[i] for i, _ in traced]
        else:
            raise Unsupported(f"{name} with traced operands")
        combos = list(itertools.product(*[range(r + 1) for r in ranges]))
        if len(combos) > MAX_INDEX_COMBINATIONS:
            raise Unsupported(f"{name} with {len(combos)} index combinations")
        dts = [eqn.invars[1 + i].aval.dtype for i, _ in traced]
        clamped = [rest[i][idx] if fill is not None else self.clamp_index(rest[i][idx], r, dt)
                   for (i, idx), r, dt in zip(traced, ranges, dts, strict=True)]
        picks = []
        for combo in combos:
            known = [o.copy() for o in rest]
            for (i, idx), v in zip(traced, combo, strict=True):
                known[i][idx] = np.asarray(v, eqn.invars[1 + i].aval.dtype)[()]
            picks.append(select_elements(eqn, [src, *known])[0])
        out = np.empty(picks[0].shape, object)
        last = -2 if fill is None else -1  # clamped: the last combination is the default; fill: the fill value
        for pos in np.ndindex(out.shape):
            expr = self.lit(picks[-1][pos], out_dt) if fill is None else fill
            for combo, pick in zip(combos[last::-1], picks[last::-1], strict=True):
                test = self.all_equal([(v, k, dt) for v, k, dt in zip(clamped, combo, dts, strict=True)])
                expr = self.sel(test, self.lit(pick[pos], out_dt), expr, out_dt)
            out[pos] = self.define(out_dt, expr)
        return [out]

    def structural(self, eqn, ins: list[np.ndarray]) -> list[np.ndarray]:
        """``cond`` (every branch emitted, the index selects) and the call-like primitives (inlined)."""
        name = eqn.primitive.name
        if name != "cond":
            inner = next((eqn.params[k] for k in ("jaxpr", "call_jaxpr", "fun_jaxpr") if k in eqn.params), None)
            if inner is None:
                raise Unsupported(f"{name} without a jaxpr parameter")
            jx, consts = (inner.jaxpr, inner.consts) if hasattr(inner, "consts") else (inner, [])
            return self.jaxpr(jx, consts, ins[len(ins) - len(jx.invars):])
        index, ops = ins[0][()], ins[1:]
        outs = [self.jaxpr(b.jaxpr, b.consts, ops) for b in cond_branches(eqn)]
        if not isinstance(index, str):
            return outs[int(np.clip(int(index), 0, len(outs) - 1))]
        idx_is_bool = np.dtype(eqn.invars[0].aval.dtype) == np.bool_
        res = []
        for j, o in enumerate(eqn.outvars):
            dt = o.aval.dtype
            arr = np.empty(outs[0][j].shape, object)
            for pos in np.ndindex(arr.shape):
                expr = self.lit(outs[-1][j][pos], dt)
                for b in range(len(outs) - 2, -1, -1):
                    test = self.index_is(index, b, idx_is_bool, eqn.invars[0].aval.dtype)
                    expr = self.sel(test, self.lit(outs[b][j][pos], dt), expr, dt)
                arr[pos] = self.define(dt, expr)
            res.append(arr)
        return res

    def equation(self, eqn, ins: list[str]) -> list[str]:
        name = eqn.primitive.name
        if name not in SUPPORTED:
            raise Unsupported(f"primitive {name!r}")
        out_dt = eqn.outvars[0].aval.dtype if eqn.outvars else None
        in_dt = [a.aval.dtype for a in eqn.invars]
        f = _is_float(in_dt[0]) if in_dt else False
        suffix = "f" if in_dt and np.dtype(in_dt[0]) == np.float32 else ""
        a = ins[0] if ins else None
        if name in _INFIX:
            expr = f"({ins[0]} {_INFIX[name]} {ins[1]})"
        elif name == "div":
            expr = f"({ins[0]} / {ins[1]})"
        elif name == "rem":
            expr = f"fmod{suffix}({ins[0]}, {ins[1]})" if f else f"({ins[0]} % {ins[1]})"
        elif name == "neg":
            expr = f"(-{a})"
        elif name == "abs":
            expr = f"fabs{suffix}({a})" if f else f"({a} < 0 ? -{a} : {a})"
        elif name == "sign":
            expr = (f"({a} > 0 ? 1.0 : ({a} < 0 ? -1.0 : {a}))" if f else f"(({a} > 0) - ({a} < 0))")
        elif name in ("max", "min"):
            op = ">" if name == "max" else "<"
            pick = f"({ins[0]} {op} {ins[1]} ? {ins[0]} : {ins[1]})"
            expr = (f"((({ins[0]} != {ins[0]}) | ({ins[1]} != {ins[1]})) ? ({ins[0]} + {ins[1]}) : {pick})"
                    if f else pick)
        elif name in _UNARY_F:
            expr = f"{_UNARY_F[name]}{suffix}({a})"
        elif name in _BINARY_F:
            expr = f"{_BINARY_F[name]}{suffix}({ins[0]}, {ins[1]})"
        elif name == "integer_pow":
            expr = self._integer_pow(a, int(eqn.params["y"]), out_dt)
        elif name == "rsqrt":
            expr = f"(1.0{suffix} / sqrt{suffix}({a}))"
        elif name == "logistic":
            expr = f"(1.0{suffix} / (1.0{suffix} + exp{suffix}(-{a})))"
        elif name == "square":
            expr = f"({a} * {a})"
        elif name == "round":
            method = int(getattr(eqn.params.get("rounding_method", 0), "value", eqn.params.get("rounding_method", 0)))
            expr = f"round{suffix}({a})" if method == 0 else f"nearbyint{suffix}({a})"
        elif name == "is_finite":
            expr = f"(isfinite({a}) ? 1 : 0)"
        elif name in _COMPARE:
            expr = f"(({ins[0]} {_COMPARE[name]} {ins[1]}) ? 1 : 0)"
        elif name in ("and", "or", "xor"):
            if np.dtype(in_dt[0]) == np.bool_:
                op = {"and": "&", "or": "|", "xor": "^"}[name]  # 0/1 operands: no short circuit
                expr = f"(({ins[0]} {op} {ins[1]}) ? 1 : 0)"
            else:
                expr = f"({ins[0]} {dict(zip(('and', 'or', 'xor'), '&|^', strict=True))[name]} {ins[1]})"
        elif name == "not":
            expr = f"(!{a})" if np.dtype(in_dt[0]) == np.bool_ else f"(~{a})"
        elif name == "select_n":
            pred, cases = ins[0], ins[1:]
            expr = cases[-1]
            for j in range(len(cases) - 2, -1, -1):
                test = f"!{pred}" if np.dtype(in_dt[0]) == np.bool_ else f"{pred} <= {j}"
                expr = f"({test} ? {cases[j]} : {expr})"
        elif name == "clamp":
            lo, x, hi = ins
            expr = f"({x} < {lo} ? {lo} : ({x} > {hi} ? {hi} : {x}))"
        elif name == "convert_element_type":
            new = eqn.params["new_dtype"]
            if np.dtype(new) == np.bool_:
                expr = f"(({a} != 0) ? 1 : 0)"
            else:
                expr = f"(({_ctype(new)}){a})"
        else:  # copy, copy_p, stop_gradient
            expr = a
        return [self.define(out_dt, expr)]

    def _integer_pow(self, a: str, y: int, dtype) -> str:
        if y == 0:
            return self.lit(1, dtype)
        base, n = a, abs(y)
        acc = None
        while n:  # square-and-multiply, as XLA lowers integer_pow
            if n & 1:
                acc = base if acc is None else self.define(dtype, f"({acc} * {base})")
            n >>= 1
            if n:
                base = self.define(dtype, f"({base} * {base})")
        return f"({self.lit(1.0, np.float64)} / {acc})" if y < 0 else acc


def c_source(closed, n_params: int, n_carry: int, *, simd_math: bool = True, until: int | None = None) -> str:
    """C source of ``smcjax_run`` for the scalar step jaxpr ``closed``: inputs (k, P₀…, S₀…),
    outputs the new carry (S₀…); every variable a scalar.  ``simd_math``: declare libmvec's
    vector :data:`SIMD_MATH` functions (link with ``-lmvec``).  ``until``: the index of a boolean
    carry scalar; a block stops stepping once it is set in all its lanes (at the latest after
    k1 − k0 steps).  Raises :class:`Unsupported`."""
    jaxpr = closed.jaxpr
    if len(jaxpr.invars) != 1 + n_params + n_carry or len(jaxpr.outvars) != n_carry:
        raise Unsupported(f"step signature: {len(jaxpr.invars)} inputs, {len(jaxpr.outvars)} outputs")
    for v in [*jaxpr.invars, *jaxpr.outvars]:
        if getattr(getattr(v, "aval", None), "shape", ()) != ():
            raise Unsupported(f"a non-scalar step input or output {v.aval}")
    if until is not None and not (0 <= until < n_carry
                                  and np.dtype(jaxpr.invars[1 + n_params + until].aval.dtype) == np.bool_):
        raise Unsupported(f"until={until} is not a boolean carry scalar")
    em = _Emitter()
    k_dt = jaxpr.invars[0].aval.dtype
    args = [f"(({_ctype(k_dt)})k)"]
    args += [f"(({_ctype(v.aval.dtype)})p[{i}][j])" for i, v in enumerate(jaxpr.invars[1:1 + n_params])]
    args += [f"(({_ctype(v.aval.dtype)})s[{i}][j])" for i, v in enumerate(jaxpr.invars[1 + n_params:])]
    outs = [o[()] for o in em.jaxpr(jaxpr, closed.consts, [_scalar(a) for a in args])]
    outs = [_c(o, v.aval.dtype) for o, v in zip(outs, jaxpr.outvars, strict=True)]
    body = "\n".join("                " + ln for ln in em.lines)
    stores = "\n".join(f"                n{i} = {o};" for i, o in enumerate(outs))
    temps = " ".join(f"double n{i};" for i in range(n_carry))
    writes = "\n".join(f"                s[{i}][j] = n{i};" for i in range(n_carry))
    simd = "\n".join(
        f"#pragma omp declare simd notinbranch\nextern double {f}(double{', double' if f in _SIMD_BINARY else ''});"
        for f in SIMD_MATH) if simd_math else ""
    np_ = max(n_params, 1)
    stop = ("" if until is None else
            f"{{ int all = 1; for (int j = 0; j < BLOCK; j++) all &= (s[{until}][j] != 0.0); if (all) break; }}")
    return f"""/* generated by smcjax.batch._native.codegen: one fixed step of the scalarised closed loop */
#include <math.h>
#include <stdint.h>
#include <string.h>
{simd}
{scalar_kernels()}

#define NP {np_}
#define NS {n_carry}
#define BLOCK {BLOCK}

void smcjax_run(int64_t lanes, int64_t b0, int64_t b1, int64_t k0, int64_t k1, const double *P, double *S) {{
    for (int64_t b = b0; b < b1; b += BLOCK) {{
        double p[NP][BLOCK], s[NS][BLOCK];
        for (int i = 0; i < {n_params}; i++) memcpy(p[i], P + i * lanes + b, sizeof p[i]);
        for (int i = 0; i < NS; i++) memcpy(s[i], S + i * lanes + b, sizeof s[i]);
        for (int64_t k = k0; k < k1; k++) {{
            {stop}
#pragma omp simd
            for (int j = 0; j < BLOCK; j++) {{
                {temps}
{body}
{stores}
{writes}
            }}
        }}
        for (int i = 0; i < NS; i++) memcpy(S + i * lanes + b, s[i], sizeof s[i]);
    }}
}}
"""


__all__ = ["BLOCK", "SIMD_MATH", "SUPPORTED", "Unsupported", "c_source"]
