"""The step as explicit SIMD code: GCC/Clang vector extensions, four lanes per value.

:func:`vector_source` emits the same ``smcjax_run`` as :func:`~smcjax.batch._native.codegen.c_source`
with every scalar of the step held as a vector of :data:`WIDTH` doubles (``vd``; integers and
booleans as 64-bit integer vectors ``vl``, booleans as all-ones/zero masks) — what a compiler's
auto-vectoriser does not do for a body this long (gcc 12 leaves the generated scalar loop
unvectorised).  Selections are bitwise blends of masks (no branches), math functions come from
glibc's libmvec (``_ZGVdN4v_sin`` ...) under AVX2 and a lane loop otherwise, and the carry of a
block of four lanes stays in registers (or the stack) across the steps.  Semantics as the scalar
translation: IEEE arithmetic, NaN-propagating max/min, integer division and conversions
truncating toward zero; integer widths are widened to 64 bits (an int32 overflow would differ).
"""

from __future__ import annotations

import numpy as np

from smcjax.batch._native.codegen import (
    _BINARY_F,
    _COMPARE,
    _INFIX,
    _UNARY_F,
    SUPPORTED,
    Unsupported,
    _Emitter,
    _is_float,
    _scalar,
)

#: lanes per vector (four doubles: one AVX2 register)
WIDTH = 4
#: the libmvec AVX2 functions used where available (others: a loop over the lanes)
_MVEC1 = ("sin", "cos", "tan", "asin", "acos", "atan", "sinh", "cosh", "tanh", "asinh", "acosh", "atanh",
          "exp", "exp2", "expm1", "log", "log1p", "cbrt", "erf", "erfc")
_MVEC2 = ("pow", "atan2")


def _vt(dtype) -> str:
    dt = np.dtype(dtype)
    if dt == np.float64:
        return "vd"
    if dt == np.bool_ or dt.kind in "iu":
        return "vl"
    raise Unsupported(f"dtype {dt} in the vector translation")


def _vlit(x, dtype) -> str:
    dt = np.dtype(dtype)
    if dt == np.bool_:
        return "VL(-1)" if bool(np.asarray(x)) else "VL(0)"
    if dt.kind in "iu":
        return f"VL({int(np.asarray(x))}LL)"
    v = float(np.asarray(x))
    if np.isnan(v):
        s = "NAN"
    elif np.isinf(v):
        s = "INFINITY" if v > 0 else "(-INFINITY)"
    else:
        s = repr(v)
        if "e" not in s and "." not in s:
            s += ".0"
    return f"VD({s})"


class _VectorEmitter(_Emitter):
    def define(self, dtype, expr: str) -> str:
        self.count += 1
        name = f"v{self.count}"
        self.lines.append(f"const {_vt(dtype)} {name} = {expr};")
        return name

    def lit(self, x, dtype) -> str:
        return x if isinstance(x, str) else _vlit(x, dtype)

    def sel(self, test: str, a: str, b: str, dtype) -> str:
        return f"{'SELD' if _is_float(dtype) else 'SELL'}({test}, {a}, {b})"

    def all_equal(self, items) -> str:
        return "(" + " & ".join(f"({v} == {_vlit(k, dt)})" for v, k, dt in items) + ")"

    def index_is(self, index: str, b: int, is_bool: bool, dtype) -> str:
        return f"(~{index})" if is_bool and b == 0 else f"({index} <= {_vlit(b, dtype)})"

    def clamp_index(self, v: str, r: int, dtype) -> str:
        lo, hi = _vlit(0, dtype), _vlit(r, dtype)
        return self.define(dtype, f"SELL({v} < {lo}, {lo}, SELL({v} > {hi}, {hi}, {v}))")

    def equation(self, eqn, ins: list[str]) -> list[str]:
        name = eqn.primitive.name
        if name not in SUPPORTED:
            raise Unsupported(f"primitive {name!r}")
        out_dt = eqn.outvars[0].aval.dtype
        in_dt = [a.aval.dtype for a in eqn.invars]
        f = _is_float(in_dt[0]) if in_dt else False
        a = ins[0] if ins else None
        bool_in = bool(in_dt) and np.dtype(in_dt[0]) == np.bool_
        if name in _INFIX:
            expr = f"({ins[0]} {_INFIX[name]} {ins[1]})"
        elif name == "div":
            expr = f"({ins[0]} / {ins[1]})"
        elif name == "rem":
            expr = f"v_fmod({ins[0]}, {ins[1]})" if f else f"({ins[0]} % {ins[1]})"
        elif name == "neg":
            expr = f"(-{a})"
        elif name == "abs":
            expr = f"v_fabs({a})" if f else f"SELL({a} < VL(0), -{a}, {a})"
        elif name == "sign":
            expr = (f"SELD({a} > VD(0.0), VD(1.0), SELD({a} < VD(0.0), VD(-1.0), {a}))" if f
                    else f"SELL({a} > VL(0), VL(1), SELL({a} < VL(0), VL(-1), VL(0)))")
        elif name in ("max", "min"):
            op = ">" if name == "max" else "<"
            x, y = ins
            expr = (f"SELD(({x} != {x}) | ({y} != {y}), {x} + {y}, SELD({x} {op} {y}, {x}, {y}))" if f
                    else f"SELL({x} {op} {y}, {x}, {y})")
        elif name in _UNARY_F:
            expr = f"v_{_UNARY_F[name]}({a})"
        elif name in _BINARY_F:
            expr = f"v_{_BINARY_F[name]}({ins[0]}, {ins[1]})"
        elif name == "integer_pow":
            expr = self._integer_pow(a, int(eqn.params["y"]), out_dt)
        elif name == "rsqrt":
            expr = f"(VD(1.0) / v_sqrt({a}))"
        elif name == "logistic":
            expr = f"(VD(1.0) / (VD(1.0) + v_exp(-{a})))"
        elif name == "square":
            expr = f"({a} * {a})"
        elif name == "round":
            rm = eqn.params.get("rounding_method", 0)
            expr = f"v_round({a})" if int(getattr(rm, "value", rm)) == 0 else f"v_nearbyint({a})"
        elif name == "is_finite":
            expr = f"(({a} - {a}) == ({a} - {a}))"
        elif name in _COMPARE:
            expr = f"({ins[0]} {_COMPARE[name]} {ins[1]})"
        elif name in ("and", "or", "xor"):
            expr = f"({ins[0]} {dict(zip(('and', 'or', 'xor'), '&|^', strict=True))[name]} {ins[1]})"
        elif name == "not":
            expr = f"(~{a})"
        elif name == "select_n":
            pred, cases = ins[0], ins[1:]
            expr = cases[-1]
            for j in range(len(cases) - 2, -1, -1):
                expr = self.sel(self.index_is(pred, j, bool_in, in_dt[0]), cases[j], expr, out_dt)
        elif name == "clamp":
            lo, x, hi = ins
            expr = self.sel(f"({x} < {lo})", lo, self.sel(f"({x} > {hi})", hi, x, out_dt), out_dt)
        elif name == "convert_element_type":
            new = np.dtype(eqn.params["new_dtype"])
            if new == np.bool_:
                expr = f"({a} != {_vlit(0, in_dt[0])})"
            elif bool_in:
                expr = f"__builtin_convertvector(-{a}, vd)" if _is_float(new) else f"(-{a})"
            elif _is_float(new) == f:
                expr = a
            else:
                expr = f"__builtin_convertvector({a}, {_vt(new)})"
        else:  # copy, copy_p, stop_gradient
            expr = a
        return [self.define(out_dt, expr)]

    def _integer_pow(self, a: str, y: int, dtype) -> str:
        if y == 0:
            return _vlit(1, dtype)
        base, n, acc = a, abs(y), None
        while n:
            if n & 1:
                acc = base if acc is None else self.define(dtype, f"({acc} * {base})")
            n >>= 1
            if n:
                base = self.define(dtype, f"({base} * {base})")
        return f"(VD(1.0) / {acc})" if y < 0 else acc


def _prelude(mvec: bool) -> str:
    lines = [
        "#include <math.h>", "#include <stdint.h>", "#include <string.h>",
        f"typedef double vd __attribute__((vector_size({8 * WIDTH})));",
        f"typedef long long vl __attribute__((vector_size({8 * WIDTH})));",
        "#define VD(c) ((vd){" + ", ".join(["(double)(c)"] * WIDTH) + "})",
        "#define VL(c) ((vl){" + ", ".join(["(long long)(c)"] * WIDTH) + "})",
        "static inline vd SELD(vl m, vd a, vd b) { return (vd)((m & (vl)a) | (~m & (vl)b)); }",
        "static inline vl SELL(vl m, vl a, vl b) { return (m & a) | (~m & b); }",
        "static inline vd v_fabs(vd a) { return (vd)((vl)a & VL(0x7fffffffffffffffLL)); }",
    ]
    use_mvec = f"{int(mvec)} && defined(__AVX2__)"
    for fn in _MVEC1:
        lines += [f"#if {use_mvec}", f"extern vd _ZGVdN4v_{fn}(vd);",
                  f"static inline vd v_{fn}(vd a) {{ return _ZGVdN4v_{fn}(a); }}", "#else",
                  f"static inline vd v_{fn}(vd a) {{ vd r; for (int l = 0; l < {WIDTH}; l++) r[l] = {fn}(a[l]); "
                  "return r; }", "#endif"]
    for fn in _MVEC2:
        lines += [f"#if {use_mvec}", f"extern vd _ZGVdN4vv_{fn}(vd, vd);",
                  f"static inline vd v_{fn}(vd a, vd b) {{ return _ZGVdN4vv_{fn}(a, b); }}", "#else",
                  f"static inline vd v_{fn}(vd a, vd b) {{ vd r; for (int l = 0; l < {WIDTH}; l++) "
                  f"r[l] = {fn}(a[l], b[l]); return r; }}", "#endif"]
    for fn in ("sqrt", "floor", "ceil", "round", "nearbyint"):
        lines.append(f"static inline vd v_{fn}(vd a) {{ vd r; for (int l = 0; l < {WIDTH}; l++) "
                     f"r[l] = {fn}(a[l]); return r; }}")
    for fn in ("fmod", "nextafter"):
        lines.append(f"static inline vd v_{fn}(vd a, vd b) {{ vd r; for (int l = 0; l < {WIDTH}; l++) "
                     f"r[l] = {fn}(a[l], b[l]); return r; }}")
    lines.append("static inline vd LD(const double *p) { vd v; memcpy(&v, p, sizeof v); return v; }")
    lines.append("static inline void ST(double *p, vd v) { memcpy(p, &v, sizeof v); }")
    return "\n".join(lines)


def _from_vd(x: str, dtype) -> str:
    """A carry/parameter row (doubles) as the jaxpr variable's type."""
    dt = np.dtype(dtype)
    if dt == np.float64:
        return x
    if dt == np.bool_:
        return f"({x} != VD(0.0))"
    return f"__builtin_convertvector({x}, vl)"


def _to_vd(x: str, dtype) -> str:
    dt = np.dtype(dtype)
    if dt == np.float64:
        return x
    if dt == np.bool_:
        return f"__builtin_convertvector(-{x}, vd)"
    return f"__builtin_convertvector({x}, vd)"


def vector_source(closed, n_params: int, n_carry: int, *, mvec: bool = True) -> str:
    """C source of ``smcjax_run`` (see :func:`~smcjax.batch._native.codegen.c_source`) with the
    step as vector code, :data:`WIDTH` lanes at a time (``lanes`` a multiple of it).  ``mvec``:
    libmvec's vector math under AVX2 (link ``-lmvec``).  Raises :class:`Unsupported`."""
    jaxpr = closed.jaxpr
    if len(jaxpr.invars) != 1 + n_params + n_carry or len(jaxpr.outvars) != n_carry:
        raise Unsupported(f"step signature: {len(jaxpr.invars)} inputs, {len(jaxpr.outvars)} outputs")
    em = _VectorEmitter()
    k_dt = jaxpr.invars[0].aval.dtype
    if np.dtype(k_dt).kind not in "iu":
        raise Unsupported(f"a step index of dtype {k_dt}")
    p_vars, c_vars = jaxpr.invars[1:1 + n_params], jaxpr.invars[1 + n_params:]
    args = ["kv"] + [_from_vd(f"p{i}", v.aval.dtype) for i, v in enumerate(p_vars)]
    args += [_from_vd(f"s{i}", v.aval.dtype) for i, v in enumerate(c_vars)]
    outs = [o[()] for o in em.jaxpr(jaxpr, closed.consts, [_scalar(a) for a in args])]
    outs = [_to_vd(em.lit(o, v.aval.dtype), v.aval.dtype) for o, v in zip(outs, jaxpr.outvars, strict=True)]
    ind = " " * 12
    loads = "\n".join(f"        const vd p{i} = LD(P + {i} * lanes + b);" for i in range(n_params))
    loads += "\n" + "\n".join(f"        vd s{i} = LD(S + {i} * lanes + b);" for i in range(n_carry))
    body = "\n".join(ind + ln for ln in em.lines)
    temps = "\n".join(f"{ind}const vd t{i} = {o};" for i, o in enumerate(outs))
    assign = "\n".join(f"{ind}s{i} = t{i};" for i in range(n_carry))
    stores = "\n".join(f"        ST(S + {i} * lanes + b, s{i});" for i in range(n_carry))
    return f"""/* generated by smcjax.batch._native.vector: one fixed step, {WIDTH} lanes per vector */
{_prelude(mvec)}

void smcjax_run(int64_t lanes, int64_t b0, int64_t b1, int64_t k0, int64_t k1, const double *P, double *S) {{
    for (int64_t b = b0; b < b1; b += {WIDTH}) {{
{loads}
        for (int64_t k = k0; k < k1; k++) {{
            const vl kv = VL(k);
{body}
{temps}
{assign}
        }}
{stores}
    }}
}}
"""


__all__ = ["WIDTH", "vector_source"]
