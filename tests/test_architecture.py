"""The layer rules of ``smcjax/``, checked on the source (AST) so that they cannot quietly erode.

Layers, low -> high (a module may import its own layer and the layers below, never above)::

    base (errors, _validation, _io, _version) < model < control < closedloop < batch < systems
      < studies < plots < cli

The package facade ``smcjax/__init__.py`` sits between ``systems`` and ``studies``: it re-exports
the core and must not load studies, plots (matplotlib) or the command line on ``import smcjax``.

Rules (each violation is reported as ``path:line: what``):

* no import of a higher layer, at module level or inside a function;
* no import cycle between smcjax modules (strongly connected components of the import graph);
* no function-local import of an smcjax module; a function-local import of anything else only
  with a ``# reason`` comment on its line (or the comment line just above it), for optional
  heavy dependencies (matplotlib, tqdm, numba, mujoco, dask, ...);
* ``argparse`` only in ``smcjax/cli``; ``matplotlib`` only in ``smcjax/plots``;
* no ``jax._src`` anywhere; no private diffrax attribute (``diffrax.X._y``, ``._value``,
  ``._name_to_item``) and no private diffrax module;
* no library function (outside ``smcjax/cli``) longer than 80 lines, docstring excluded, unless
  its docstring has a line starting with ``Long:`` that gives the reason.

The checker is plain Python over ``{module name: (path, source)}``; the self-tests at the bottom
feed it synthetic bad modules and assert that each rule fires.
"""

from __future__ import annotations

import ast
import io
import pathlib
import textwrap
import tokenize

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "smcjax"

#: layer prefixes, low -> high; a module belongs to the longest matching prefix
LAYERS: list[tuple[str, ...]] = [
    ("smcjax.errors", "smcjax._validation", "smcjax._io", "smcjax._version"),
    ("smcjax.model",),
    ("smcjax.control",),
    ("smcjax.closedloop",),
    ("smcjax.batch",),
    ("smcjax.systems",),
    ("smcjax",),  # the facade smcjax/__init__.py only (exact match, see layer_of)
    ("smcjax.studies",),
    ("smcjax.plots",),
    ("smcjax.cli",),
]
FACADE = "smcjax"
MAX_FUNCTION_LINES = 80
#: attribute names that are private diffrax internals wherever they appear
PRIVATE_DIFFRAX_ATTRS = ("_value", "_name_to_item")
#: comments that are tool pragmas, not a reason
PRAGMAS = ("noqa", "type:", "pragma", "fmt:", "pylint", "ruff:")


# --------------------------------------------------------------------------------------------
# the checker
# --------------------------------------------------------------------------------------------


def layer_of(module: str) -> int | None:
    """Rank of ``module`` in :data:`LAYERS` (``None``: in no layer)."""
    if module == FACADE:
        return next(i for i, names in enumerate(LAYERS) if FACADE in names)
    best, rank = "", None
    for i, names in enumerate(LAYERS):
        for prefix in names:
            if prefix == FACADE:
                continue
            if (module == prefix or module.startswith(prefix + ".")) and len(prefix) > len(best):
                best, rank = prefix, i
    return rank


def layer_name(rank: int) -> str:
    names = LAYERS[rank]
    return "base" if len(names) > 1 else ("facade smcjax/__init__" if names[0] == FACADE else names[0])


def _under(module: str, package: str) -> bool:
    return module == package or module.startswith(package + ".")


class _Import:
    """One imported name: the module it resolves to, where, and whether inside a function."""

    def __init__(self, target: str, node: ast.stmt, local: bool):
        self.target, self.node, self.local = target, node, local
        self.line = node.lineno


def _comment_lines(source: str) -> dict[int, tuple[str, bool]]:
    """``{line: (comment text, comment is the whole line)}`` for every ``#`` comment."""
    out: dict[int, tuple[str, bool]] = {}
    lines = source.splitlines()
    try:
        for tok in tokenize.generate_tokens(io.StringIO(source).readline):
            if tok.type == tokenize.COMMENT:
                row, col = tok.start
                whole = lines[row - 1][:col].strip() == ""
                out[row] = (tok.string.lstrip("#").strip(), whole)
    except (tokenize.TokenError, IndentationError):
        pass
    return out


def _is_reason(text: str) -> bool:
    t = text.lower()
    return bool(t) and not any(t.startswith(p) for p in PRAGMAS)


def _has_reason(node: ast.stmt, comments: dict[int, tuple[str, bool]]) -> bool:
    for row in range(node.lineno, (node.end_lineno or node.lineno) + 1):
        if row in comments and _is_reason(comments[row][0]):
            return True
    above = comments.get(node.lineno - 1)
    return bool(above and above[1] and _is_reason(above[0]))


def _resolve_from(module: str, is_package: bool, node: ast.ImportFrom) -> str:
    """The absolute module name of ``from X import ...`` (relative imports included)."""
    if not node.level:
        return node.module or ""
    parts = module.split(".")
    base = parts if is_package else parts[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _imports(module: str, is_package: bool, tree: ast.Module, known: set[str]) -> list[_Import]:
    """Every import of ``tree``, resolved to the most specific known smcjax module (or the name)."""
    out: list[_Import] = []

    def visit(node: ast.AST, local: bool) -> None:
        for child in ast.iter_child_nodes(node):
            inner = local or isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda, ast.ClassDef))
            if isinstance(child, ast.Import):
                out.extend(_Import(alias.name, child, local) for alias in child.names)
            elif isinstance(child, ast.ImportFrom):
                base = _resolve_from(module, is_package, child)
                for alias in child.names:
                    sub = f"{base}.{alias.name}"
                    # ``from pkg import submodule`` imports the submodule; ``from mod import name`` the module
                    out.append(_Import(sub if sub in known or (not base.startswith("smcjax")
                                                               and alias.name.startswith("_"))
                                       else base, child, local))
            visit(child, inner)

    visit(tree, False)
    return out


def _smcjax_target(target: str, known: set[str]) -> str | None:
    """The smcjax module that ``target`` names (longest known prefix), else ``None``."""
    if not _under(target, FACADE):
        return None
    parts = target.split(".")
    for k in range(len(parts), 0, -1):
        name = ".".join(parts[:k])
        if name in known:
            return name
    return target  # an smcjax module that does not exist: still a dependency on smcjax


def _attribute_chain(node: ast.Attribute) -> list[str]:
    chain: list[str] = []
    cur: ast.AST = node
    while isinstance(cur, ast.Attribute):
        chain.append(cur.attr)
        cur = cur.value
    if isinstance(cur, ast.Name):
        chain.append(cur.id)
    return chain[::-1]


def _aliases(tree: ast.Module, package: str) -> set[str]:
    """Local names bound to ``package`` by ``import package [as x]``."""
    names = {package}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name == package:
                    names.add(alias.asname or package)
    return names


def _private_attribute_violations(path: str, tree: ast.Module) -> list[str]:
    out = []
    jax_names, dfx_names = _aliases(tree, "jax"), _aliases(tree, "diffrax")
    for node in ast.walk(tree):
        if not isinstance(node, ast.Attribute):
            continue
        chain = _attribute_chain(node)
        if node.attr == "_src" and len(chain) == 2 and chain[0] in jax_names:
            out.append(f"{path}:{node.lineno}: uses jax._src (private JAX; use a public API such as jax.extend)")
        elif node.attr in PRIVATE_DIFFRAX_ATTRS:
            out.append(f"{path}:{node.lineno}: private diffrax attribute .{node.attr}")
        elif (len(chain) >= 2 and chain[0] in dfx_names and chain[-1].startswith("_")
              and not chain[-1].startswith("__")):
            out.append(f"{path}:{node.lineno}: private diffrax attribute {'.'.join(chain)}")
    return out


def _docstring_lines(fn: ast.FunctionDef | ast.AsyncFunctionDef) -> tuple[str, int]:
    body = fn.body
    if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant) \
            and isinstance(body[0].value.value, str):
        node = body[0]
        return node.value.value, (node.end_lineno or node.lineno) - node.lineno + 1
    return "", 0


def _long_functions(path: str, tree: ast.Module) -> list[str]:
    out = []
    for node in ast.walk(tree):
        if not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            continue
        doc, doc_lines = _docstring_lines(node)
        length = (node.end_lineno or node.lineno) - node.lineno + 1 - doc_lines
        if length > MAX_FUNCTION_LINES and not any(line.strip().startswith("Long:") for line in doc.splitlines()):
            out.append(f"{path}:{node.lineno}: function {node.name} has {length} lines (> {MAX_FUNCTION_LINES}; "
                       f"split it or give the reason in a docstring line starting with 'Long:')")
    return out


def _import_violations(module: str, path: str, imports: list[_Import], known: set[str],
                       comments: dict[int, tuple[str, bool]]) -> list[str]:
    out = []
    rank = layer_of(module)
    for imp in imports:
        where = f"{path}:{imp.line}"
        top = imp.target.split(".")[0]
        target = _smcjax_target(imp.target, known)
        if target is not None:
            trank = layer_of(target)
            if imp.local:
                out.append(f"{where}: function-local import of smcjax module {target} (import it at module level)")
            if trank is None:
                out.append(f"{where}: {target} is in no layer (add it to LAYERS in tests/test_architecture.py)")
            elif rank is not None and trank > rank:
                out.append(f"{where}: {module} ({layer_name(rank)}) imports the higher layer "
                           f"{target} ({layer_name(trank)})")
        elif imp.local and not _has_reason(imp.node, comments):
            out.append(f"{where}: function-local import of {imp.target} without a '# reason' comment")
        if top == "argparse" and not _under(module, "smcjax.cli"):
            out.append(f"{where}: argparse imported outside smcjax/cli")
        if top == "matplotlib" and not _under(module, "smcjax.plots"):
            out.append(f"{where}: matplotlib imported outside smcjax/plots")
        if _under(imp.target, "jax._src"):
            out.append(f"{where}: imports {imp.target} (private JAX; use a public API such as jax.extend)")
        if top == "diffrax" and any(p.startswith("_") and not p.startswith("__") for p in imp.target.split(".")[1:]):
            out.append(f"{where}: imports private diffrax module/name {imp.target}")
    return out


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (or a self-import), Tarjan's algorithm."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []
    counter = [0]

    def strongconnect(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                strongconnect(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1 or v in graph.get(v, ()):
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            strongconnect(v)
    return out


def check_sources(sources: dict[str, tuple[str, str]], *, library_excludes: tuple[str, ...] = ("smcjax.cli",)
                  ) -> list[str]:
    """All rule violations of ``{module: (path, source)}`` (``path`` ending in ``__init__.py`` = package)."""
    known = set(sources)
    out: list[str] = []
    graph: dict[str, set[str]] = {m: set() for m in sources}
    for module, (path, source) in sorted(sources.items()):
        tree = ast.parse(source, filename=path)
        is_package = path.endswith("__init__.py")
        if layer_of(module) is None:
            out.append(f"{path}:1: module {module} is in no layer (add it to LAYERS in tests/test_architecture.py)")
        imports = _imports(module, is_package, tree, known)
        out += _import_violations(module, path, imports, known, _comment_lines(source))
        out += _private_attribute_violations(path, tree)
        if not any(_under(module, ex) for ex in library_excludes):
            out += _long_functions(path, tree)
        for imp in imports:
            target = _smcjax_target(imp.target, known)
            if target in known and target != module:
                graph[module].add(target)
    for comp in _cycles(graph):
        out.append(f"{sources[comp[0]][0]}:1: import cycle between {', '.join(comp)}")
    return out


def package_sources(root: pathlib.Path = PACKAGE) -> dict[str, tuple[str, str]]:
    """``{module: (path relative to the repository, source)}`` for every ``.py`` file of the package."""
    out = {}
    for file in sorted(root.rglob("*.py")):
        rel = file.relative_to(root.parent)
        parts = list(rel.with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = (str(rel), file.read_text(encoding="utf-8"))
    return out


# --------------------------------------------------------------------------------------------
# the rules on smcjax/
# --------------------------------------------------------------------------------------------


def test_the_package_was_found():
    sources = package_sources()
    assert {"smcjax", "smcjax.errors", "smcjax.model", "smcjax.cli.main"} <= set(sources)
    assert all(layer_of(m) is not None for m in sources), [m for m in sources if layer_of(m) is None]


def test_smcjax_follows_the_layer_rules():
    violations = check_sources(package_sources())
    assert not violations, "\n" + "\n".join(violations)


# --------------------------------------------------------------------------------------------
# self-tests: the checker reports each kind of violation (and passes clean code)
# --------------------------------------------------------------------------------------------


def _check(**modules: str) -> list[str]:
    """Check synthetic modules given as ``smcjax__model__bad="source"`` (``__`` = ``.``)."""
    sources = {}
    for key, src in modules.items():
        name = key.replace("__", ".")
        path = name.replace(".", "/") + ".py"
        if name in ("smcjax", "smcjax.model", "smcjax.closedloop"):
            path = name.replace(".", "/") + "/__init__.py"
        sources[name] = (path, textwrap.dedent(src))
    return check_sources(sources)


CLEAN = '''
    """A clean closed-loop module."""
    import math

    import diffrax

    from smcjax.errors import ConfigError
    from smcjax.model import TrackingProblem


    def f(x):
        """Doc."""
        import tqdm  # optional progress bar
        return math.sqrt(x), diffrax.RESULTS.successful, ConfigError, TrackingProblem, tqdm
'''


def test_checker_passes_clean_code():
    assert _check(smcjax__errors='"""Errors."""\n', smcjax__model='"""Model."""\n',
                  smcjax__closedloop__ok=CLEAN) == []


@pytest.mark.parametrize(
    "module, source, expected",
    [
        ("smcjax.model.bad", "from smcjax.control.controllers import PID\n", "imports the higher layer"),
        ("smcjax.model.bad", "import smcjax.cli.main\n", "imports the higher layer"),
        ("smcjax.closedloop.bad", "from smcjax import simulate\n", "imports the higher layer"),
        ("smcjax.closedloop.bad", "def f():\n    from smcjax.errors import ConfigError\n",
         "function-local import of smcjax module"),
        ("smcjax.model.bad", "def f():\n    from smcjax.studies import sweep\n", "imports the higher layer"),
        ("smcjax.closedloop.bad", "def f():\n    from . import signals\n", "function-local import of smcjax"),
        ("smcjax.studies.bad", "def f():\n    import tqdm\n", "without a '# reason' comment"),
        ("smcjax.studies.bad", "def f():\n    import tqdm  # noqa: PLC0415\n", "without a '# reason' comment"),
        ("smcjax.closedloop.bad", "import argparse\n", "argparse imported outside smcjax/cli"),
        ("smcjax.studies.bad", "import matplotlib.pyplot as plt\n", "matplotlib imported outside smcjax/plots"),
        ("smcjax.batch.bad", "from jax._src import core\n", "jax._src"),
        ("smcjax.batch.bad", "import jax._src.core\n", "jax._src"),
        ("smcjax.batch.bad", "from jax import _src\n", "jax._src"),
        ("smcjax.batch.bad", "import jax\nT = jax._src.core.Tracer\n", "jax._src"),
        ("smcjax.closedloop.bad", "import diffrax\nx = diffrax.RESULTS._name_to_item\n", "private diffrax"),
        ("smcjax.closedloop.bad", "def f(r):\n    return r._value\n", "private diffrax attribute ._value"),
        ("smcjax.closedloop.bad", "import diffrax as dfx\nx = dfx._integrate\n", "private diffrax"),
        ("smcjax.closedloop.bad", "from diffrax._solution import RESULTS\n", "private diffrax"),
        ("smcjax.closedloop.bad", "from diffrax import _misc\n", "private diffrax"),
        ("smcjax.newthing", '"""New."""\n', "is in no layer"),
    ],
)
def test_checker_reports_each_rule(module, source, expected):
    out = _check(**{module.replace(".", "__"): source})
    assert any(expected in v for v in out), out


def test_checker_reports_an_import_cycle():
    out = _check(smcjax__closedloop__a="from smcjax.closedloop import b\n",
                 smcjax__closedloop__b="from smcjax.closedloop.c import x\n",
                 smcjax__closedloop__c="import smcjax.closedloop.a\n")
    assert any("import cycle between smcjax.closedloop.a, smcjax.closedloop.b, smcjax.closedloop.c" in v
               for v in out), out
    # a package __init__ re-exporting a submodule that imports the package back is a cycle too
    out = _check(smcjax__closedloop="from smcjax.closedloop.a import x as x\n",
                 smcjax__closedloop__a="from smcjax.closedloop import y\n")
    assert any("import cycle" in v for v in out), out


def test_checker_reports_long_functions():
    body = "".join(f"    x{i} = {i}\n" for i in range(MAX_FUNCTION_LINES))
    long_fn = f'def f():\n    """Doc."""\n{body}'
    out = _check(smcjax__studies__bad=long_fn)
    assert any("function f has 81 lines" in v for v in out), out
    assert _check(smcjax__studies__ok=long_fn.replace('"""Doc."""', '"""Doc.\n\n    Long: a table.\n    """')) == []
    assert _check(smcjax__cli__ok=long_fn) == []  # the command line is not library code
    short = f'def f():\n    """Doc."""\n{body[: body.rindex("    x")]}'
    assert _check(smcjax__studies__ok=short) == []  # 80 lines is allowed
