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

import re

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
from smcjax.batch._native.kernels import vector_kernels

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
    def tname(self, dtype) -> str:
        return _vt(dtype)

    def lit(self, x, dtype) -> str:
        return x if isinstance(x, str) else _vlit(x, dtype)

    def scan(self, eqn, ins: list[np.ndarray]) -> list[np.ndarray]:
        """A scalarised ``lax.scan`` as a C loop: a function ``loopK(IN, OUT)`` whose body is the
        scan body's code (the constants and the carry's start in ``IN``, then each xs row of L
        values; ``OUT``: the final carry, then each ys row), called by one statement here."""
        prm = eqn.params
        body, nc, ncar, length = prm["jaxpr"], prm["num_consts"], prm["num_carry"], prm["length"]
        consts, carry, xs = ins[:nc], ins[nc:nc + ncar], ins[nc + ncar:]
        if any(o.shape != () for o in consts + carry) or any(o.shape != (length,) for o in xs):
            raise Unsupported("a scan that is not scalarised")
        fid = len(self.functions)
        self.functions.append("")  # reserved: nested loops are appended while the body is emitted
        sub = _VectorEmitter()
        sub.functions = self.functions
        in_avals = [v.aval for v in body.jaxpr.invars]
        types = [_vt(a.dtype) for a in in_avals]
        head = [f"const {t} c{i} = ({t})IN[{i}];" for i, t in enumerate(types[:nc])]
        head += [f"{t} r{i} = ({t})IN[{nc + i}];" for i, t in enumerate(types[nc:nc + ncar])]
        base = nc + ncar
        loads = [f"const {t} x{j} = ({t})IN[{base + j * length} + ix];" for j, t in enumerate(types[base:])]
        args = ([f"c{i}" for i in range(nc)] + [f"r{i}" for i in range(ncar)]
                + [f"x{j}" for j in range(len(xs))])
        outs = sub.jaxpr(body.jaxpr, body.consts, [_scalar(a) for a in args])
        o_types = [v.aval.dtype for v in body.jaxpr.outvars]
        vals = [sub.lit(o[()], dt) for o, dt in zip(outs, o_types, strict=True)]
        stores = [f"OUT[{ncar + j * length} + ix] = (vd){v};" for j, v in enumerate(vals[ncar:])]
        moves = [f"const {_vt(dt)} n{i} = {v};" for i, (v, dt) in enumerate(zip(vals[:ncar], o_types[:ncar],
                                                                               strict=True))]
        moves += [f"r{i} = n{i};" for i in range(ncar)]
        ix = f"{length - 1} - it" if prm["reverse"] else "it"
        lines = "\n        ".join([*loads, *sub.lines, *stores, *moves])
        self.functions[fid] = (
            f"static __attribute__((noinline)) void loop{fid}(const vd *restrict IN, vd *restrict OUT) {{\n    "
            + "\n    ".join(head) + f"\n    for (int64_t it = 0; it < {length}; it++) {{\n        "
            + f"const int64_t ix = {ix};\n        (void)ix;\n        " + lines + "\n    }\n    "
            + "\n    ".join(f"OUT[{i}] = (vd)r{i};" for i in range(ncar)) + "\n}")
        in_dts = [v.aval.dtype for v in eqn.invars]
        in_exprs = [f"(vd){self.lit(o[()], dt)}" for o, dt in zip(consts + carry, in_dts[:base], strict=True)]
        in_exprs += [f"(vd){self.lit(e, dt)}" for x, dt in zip(xs, in_dts[base:], strict=True) for e in x]
        res, defs, k = [], [], 0
        for o in eqn.outvars:
            dt = o.aval.dtype
            arr = np.empty(o.aval.shape, object)
            for pos in np.ndindex(arr.shape):
                self.count += 1
                name = f"v{self.count}"
                defs.append((_vt(dt), name, k))
                arr[pos] = name
                k += 1
            res.append(arr)
        head_c = "/*defs " + " ".join(f"{t}:{n}" for t, n, _ in defs) + "*/ "
        self.lines.append(head_c + f"vd LI{fid}[{max(len(in_exprs), 1)}] = {{{', '.join(in_exprs) or 'VD(0.0)'}}}; "
                          f"vd LO{fid}[{max(k, 1)}]; loop{fid}(LI{fid}, LO{fid}); "
                          + " ".join(f"const {t} {n} = ({t})LO{fid}[{i}];" for t, n, i in defs))
        return res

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
                expr = f"SELD({a}, VD(1.0), VD(0.0))" if _is_float(new) else f"(-{a})"  # a mask: a blend
            elif _is_float(new) == f:
                expr = a
            else:
                expr = f"__builtin_convertvector({a}, {_vt(new)})"
        else:  # copy, copy_p, stop_gradient
            expr = a
        return [self.define(out_dt, expr)]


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
    lines.append(vector_kernels(WIDTH))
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
        return f"SELD({x}, VD(1.0), VD(0.0))"
    return f"__builtin_convertvector({x}, vd)"


#: statements per generated function: a longer body is cut into functions of about this many
#: statements, the values that cross a cut passed through a frame array — gcc's register
#: allocation and value numbering grow faster than linearly with a function's length (the
#: triple pendulum's Rodas5P attempt, 34k statements in one function: 137 s at -O3, 59 % in
#: tree FRE, 30 % in register allocation)
CHUNK_STATEMENTS = 1500
#: a body of at most this many statements stays one function: the cuts cost frame loads and
#: stores (measured on the spherical pendulum's fixed DP5 step, 3.1k statements, 1,024 draws:
#: 2.43–3.0 s one function against 2.85–4.15 s in three parts, four alternating runs each); the
#: build of a longer function grows faster than linearly (see CHUNK_STATEMENTS)
SINGLE_FUNCTION_STATEMENTS = 8000

_DEF = re.compile(r"const (vd|vl) (v\d+) = (.*);$")
_DEFS = re.compile(r"/\*defs ((?:(?:vd|vl):v\d+ ?)*)\*/")
_NAME = re.compile(r"\b(?:v\d+|[ps]\d+|kv)\b")


def _chunks(lines: list[str], outs: list[str], size: int) -> tuple[list[str], str]:
    """The statements ``lines`` (and the output expressions ``outs``) as functions of at most
    ``size`` statements: (function definitions, the calls).  A value used after the function that
    defines it goes through a frame slot (``FD``/``FL`` for vd/vl); the inputs are the arrays
    ``PV``/``SV`` (parameters, carry) and ``kv``; the outputs are written to ``OUT``."""
    stmts = []  # (the (type, name)s a statement defines, its text, its expression)
    for ln in lines:
        m = _DEF.match(ln)
        if m is not None:
            stmts.append(([(m.group(1), m.group(2))], ln, m.group(3)))
            continue
        m = _DEFS.match(ln)  # a kernel or loop call (codegen._Emitter.kernel, _VectorEmitter.scan)
        if m is None:
            raise Unsupported(f"an unexpected generated statement {ln[:60]!r}")
        stmts.append(([tuple(d.split(":")) for d in m.group(1).split()], ln, ln[m.end():]))
    parts = [stmts[i:i + size] for i in range(0, len(stmts), size)] or [[]]
    owner, types = {}, {}
    for c, part in enumerate(parts):
        for tn, _, _ in part:
            for t, name in tn:
                owner[name], types[name] = c, t
    uses = [set() for _ in parts]
    for c, part in enumerate(parts):
        for _, _, expr in part:
            uses[c].update(_NAME.findall(expr))
    out_uses = set()
    for o in outs:
        out_uses.update(_NAME.findall(o))
    last = len(parts) - 1
    uses[last] |= out_uses
    last_use = {}
    for c in range(len(parts)):
        for n in uses[c]:
            if n in owner and owner[n] < c:
                last_use[n] = c
    # frame slots by lifetime (chunk of definition .. chunk of last use): a chunk loads its inputs
    # first and stores its outputs last, so a slot read for the last time in chunk c takes a
    # value defined in c — the frame holds the values live across a cut, not all that ever cross
    slot, count, free = {}, {"vd": 0, "vl": 0}, {"vd": [], "vl": []}
    expiring: dict[int, list[str]] = {}
    for n, c in last_use.items():
        expiring.setdefault(c, []).append(n)
    for c, part in enumerate(parts):
        for n in expiring.get(c, ()):
            free[types[n]].append(slot[n])
        for t, name in (d for tn, _, _ in part for d in tn):
            if name in last_use:
                if free[t]:
                    slot[name] = free[t].pop()
                else:
                    slot[name] = count[t]
                    count[t] += 1
    funcs, calls = [], []
    for c, part in enumerate(parts):
        body = []
        for n in sorted(uses[c], key=lambda n: (n[0], int(n[1:]) if n[1:].isdigit() else -1)):
            if n in owner and owner[n] < c:
                body.append(f"const {types[n]} {n} = {'FD' if types[n] == 'vd' else 'FL'}[{slot[n]}];")
            elif n[0] in "ps" and n not in owner:
                body.append(f"const vd {n} = {'PV' if n[0] == 'p' else 'SV'}[{n[1:]}];")
        body += [text for _, text, _ in part]
        body += [f"{'FD' if types[n] == 'vd' else 'FL'}[{slot[n]}] = {n};"
                 for tn, _, _ in part for _, n in tn if n in slot]
        if c == last:
            body += [f"OUT[{i}] = {o};" for i, o in enumerate(outs)]
        head = (f"static __attribute__((noinline)) void part{c}(const vd *restrict PV, const vd *restrict SV, "
                "vl kv, vd *restrict FD, vl *restrict FL, vd *restrict OUT) {")
        unused = "(void)kv; (void)PV; (void)SV; (void)FD; (void)FL; (void)OUT;"
        funcs.append(head + "\n    " + unused + "\n    " + "\n    ".join(body) + "\n}")
        calls.append(f"part{c}(PV, SV, kv, FD, FL, OUT);")
    frame = f"vd FD[{max(count['vd'], 1)}]; vl FL[{max(count['vl'], 1)}];"
    return funcs, frame + "\n" + "\n".join(calls)


def _until_test(until: int | None, carry: str) -> str:
    """``break`` when every lane's carry scalar ``until`` (a boolean row: 0 or 1) is set."""
    if until is None:
        return ""
    lanes = " && ".join(f"({carry}[{until}][{j}] != 0.0)" for j in range(WIDTH))
    return f"if ({lanes}) break;"


def vector_source(closed, n_params: int, n_carry: int, *, mvec: bool = True, until: int | None = None,
                  chunk: int | None = None) -> str:
    """C source of ``smcjax_run`` (see :func:`~smcjax.batch._native.codegen.c_source`) with the
    step as vector code, :data:`WIDTH` lanes at a time (``lanes`` a multiple of it).  ``mvec``:
    libmvec's vector math under AVX2 (link ``-lmvec``).  ``until``: the index of a boolean carry
    scalar; a group of lanes stops stepping once it is set in all of them (the adaptive kernel's
    ``done``), at the latest after k1 − k0 steps.  ``chunk``: statements per generated function
    (default: one function up to :data:`SINGLE_FUNCTION_STATEMENTS`, else :data:`CHUNK_STATEMENTS`).
    Raises :class:`Unsupported`."""
    jaxpr = closed.jaxpr
    if len(jaxpr.invars) != 1 + n_params + n_carry or len(jaxpr.outvars) != n_carry:
        raise Unsupported(f"step signature: {len(jaxpr.invars)} inputs, {len(jaxpr.outvars)} outputs")
    if until is not None and not (0 <= until < n_carry
                                  and np.dtype(jaxpr.invars[1 + n_params + until].aval.dtype) == np.bool_):
        raise Unsupported(f"until={until} is not a boolean carry scalar")
    em = _VectorEmitter()
    k_dt = jaxpr.invars[0].aval.dtype
    if np.dtype(k_dt).kind not in "iu":
        raise Unsupported(f"a step index of dtype {k_dt}")
    p_vars, c_vars = jaxpr.invars[1:1 + n_params], jaxpr.invars[1 + n_params:]
    args = ["kv"] + [_from_vd(f"p{i}", v.aval.dtype) for i, v in enumerate(p_vars)]
    args += [_from_vd(f"s{i}", v.aval.dtype) for i, v in enumerate(c_vars)]
    outs = [o[()] for o in em.jaxpr(jaxpr, closed.consts, [_scalar(a) for a in args])]
    outs = [_to_vd(em.lit(o, v.aval.dtype), v.aval.dtype) for o, v in zip(outs, jaxpr.outvars, strict=True)]
    np_, ns = max(n_params, 1), max(n_carry, 1)
    if chunk is None:
        chunk = CHUNK_STATEMENTS if len(em.lines) > SINGLE_FUNCTION_STATEMENTS else max(len(em.lines), 1)
    funcs, calls = _chunks(em.lines, outs, chunk)
    protos = [f"static void loop{i}(const vd *restrict IN, vd *restrict OUT);" for i in range(len(em.functions))]
    funcs = protos + em.functions + funcs
    calls = "\n".join(" " * 12 + ln for ln in calls.split("\n"))
    stop = _until_test(until, "SV")
    return f"""/* generated by smcjax.batch._native.vector: one step, {WIDTH} lanes per vector, {len(funcs)} parts */
{_prelude(mvec)}

{chr(10).join(funcs)}

void smcjax_run(int64_t lanes, int64_t b0, int64_t b1, int64_t k0, int64_t k1, const double *P, double *S) {{
    for (int64_t b = b0; b < b1; b += {WIDTH}) {{
        vd PV[{np_}], SV[{ns}], OUT[{ns}];
        for (int i = 0; i < {n_params}; i++) PV[i] = LD(P + i * lanes + b);
        for (int i = 0; i < {n_carry}; i++) SV[i] = LD(S + i * lanes + b);
        for (int64_t k = k0; k < k1; k++) {{
            {stop}
            const vl kv = VL(k);
{calls}
            memcpy(SV, OUT, sizeof SV);
        }}
        for (int i = 0; i < {n_carry}; i++) ST(S + i * lanes + b, SV[i]);
    }}
}}
"""


__all__ = ["CHUNK_STATEMENTS", "SINGLE_FUNCTION_STATEMENTS", "WIDTH", "vector_source"]
