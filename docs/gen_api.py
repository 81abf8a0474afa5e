"""Writes the API reference, ``reference/api/*.md``: every public name, from the packages' own re-exports.

Run by mkdocs-gen-files at build time; ``docs/hooks.py`` imports it for the navigation (:func:`nav`).
The public names of a package are the ones its ``__init__.py`` re-exports (``from m import x as x``,
the PEP 484 explicit re-export), its ``__all__`` and, for ``smcjax`` itself, its lazy table ``_LAZY``;
:func:`public_names` reads them with :mod:`ast` (nothing is imported, so no JAX).  Each object is
rendered once, by mkdocstrings (griffe reads the sources statically), under the path where it is
defined (``smcjax.closedloop.simulate.simulate``); a later page that re-exports it links there.
``tests/test_docs.py`` checks that every name of :func:`public_names` is on the built pages.
"""

from __future__ import annotations

import ast
import functools
import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
API_DIR = "reference/api"

#: (page, title, package or module, what it is); the order is the navigation's and decides where an object
#: re-exported by several packages is rendered (the first page that lists it)
PAGES: tuple[tuple[str, str, str, str], ...] = (
    ("smcjax", "smcjax", "smcjax",
     "The top-level names: what a script imports as `import smcjax as smc`."),
    ("model", "smcjax.model", "smcjax.model",
     "Mechanics M(q, t), Q (Eqs. (1)–(2)), constraints φ → A, b (Eqs. (10)–(12)), FECM Q^c (Eq. (8))."),
    ("control", "smcjax.control", "smcjax.control", "The compensators u(e, ė, ∫e) and their registry."),
    ("closedloop", "smcjax.closedloop", "smcjax.closedloop",
     "One closed loop: signals, `simulate`, metrics, the step-stability guard, solver settings."),
    ("batch", "smcjax.batch", "smcjax.batch", "Many closed loops in one compiled call: the engines."),
    ("systems", "smcjax.systems", "smcjax.systems",
     "The paper's pendulums, MJCF robots, study files, task-space requirements."),
    ("studies", "smcjax.studies", "smcjax.studies", "Studies over many closed loops."),
    ("studies.sweep", "smcjax.studies.sweep", "smcjax.studies.sweep", "Monte-Carlo robustness sweeps."),
    ("studies.worst_case_search", "smcjax.studies.worst_case_search", "smcjax.studies.worst_case_search",
     "Gradient search of the uncertainty box for the worst case."),
    ("studies.tune", "smcjax.studies.tune", "smcjax.studies.tune", "Gain tuning by gradients."),
    ("studies.sample_rate", "smcjax.studies.sample_rate", "smcjax.studies.sample_rate",
     "The largest sample period of a digital implementation."),
    ("studies.reproduce", "smcjax.studies.reproduce", "smcjax.studies.reproduce",
     "The paper's figures, Table 1 and the claims report."),
    ("studies.stats", "smcjax.studies.stats", "smcjax.studies.stats",
     "Statistics of a sweep (module): quantiles, CVaR, Clopper–Pearson and bootstrap intervals."),
    ("studies.uncertainty", "smcjax.studies.uncertainty", "smcjax.studies.uncertainty",
     "Uncertainty sets (module): the draws and the parameter box."),
    ("plots", "smcjax.plots", "smcjax.plots", "Matplotlib figures (modules)."),
    ("cli", "smcjax.cli", "smcjax.cli", "The `smcjax` command's Python entry points (the options: CLI reference)."),
    ("errors", "smcjax.errors", "smcjax.errors", "The exceptions (module)."),
)
#: modules of a package without re-exports, documented whole (their public definitions)
MODULES = {"smcjax.plots": ("smcjax.plots.paper", "smcjax.plots.sweep", "smcjax.plots.tuning",
                            "smcjax.plots.worst_case", "smcjax.plots.sample_rate")}


def _source(module: str) -> Path:
    base = ROOT.joinpath(*module.split("."))
    return base / "__init__.py" if base.is_dir() else base.with_suffix(".py")


@functools.cache
def _tree(module: str) -> ast.Module:
    return ast.parse(_source(module).read_text(encoding="utf-8"))


def _reexports(tree: ast.Module) -> dict[str, tuple[str, str]]:
    """name -> (module, name there) for every ``from m import x as name`` (also under ``if TYPE_CHECKING``)."""
    found: dict[str, tuple[str, str]] = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            for alias in node.names:
                found[alias.asname or alias.name] = (node.module, alias.name)
    return found


def _defined(tree: ast.Module) -> list[str]:
    """Public names a module defines itself (functions, classes, assignments), in source order."""
    names: list[str] = []
    for node in tree.body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            names.append(node.name)
        elif isinstance(node, (ast.Assign, ast.AnnAssign)):
            targets = node.targets if isinstance(node, ast.Assign) else [node.target]
            names += [t.id for t in targets if isinstance(t, ast.Name)]
    return [n for n in names if not n.startswith("_")]


def _strings(node: ast.AST) -> list[str]:
    return [e.value for e in getattr(node, "elts", []) if isinstance(e, ast.Constant) and isinstance(e.value, str)]


def public_names(package: str) -> list[str]:
    """The public names of a package (its explicit re-exports, ``__all__``, ``_LAZY``) or a module's own."""
    tree = _tree(package)
    names: list[str] = []
    if _source(package).name == "__init__.py":
        names += [n for n, (_, orig) in _reexports(tree).items() if n == orig or n in ("__version__",)]
        names = [n for n in names if any(
            isinstance(a, ast.alias) and a.asname == n for node in ast.walk(tree)
            if isinstance(node, ast.ImportFrom) for a in node.names)]
    for node in tree.body:
        if isinstance(node, ast.Assign) and isinstance(node.targets[0], ast.Name):
            if node.targets[0].id == "__all__":
                names += _strings(node.value)
            elif node.targets[0].id == "_LAZY" and isinstance(node.value, ast.Dict) and package == "smcjax":
                names += [k.value for k in node.value.keys if isinstance(k, ast.Constant)]
        elif isinstance(node, ast.AnnAssign) and getattr(node.target, "id", "") == "_LAZY" and package == "smcjax":
            names += [k.value for k in node.value.keys if isinstance(k, ast.Constant)]
    if _source(package).name != "__init__.py":
        names += _defined(tree)
    for module in MODULES.get(package, ()):
        names += [f"{module.rsplit('.', 1)[1]}.{n}" for n in _defined(_tree(module))]
    names = [n for n in names if not n.startswith("_") or n == "__version__"]
    return list(dict.fromkeys(names))


def canonical(package: str, name: str) -> str:
    """The path of the module that defines ``package.name`` (following re-export chains) and the name."""
    if "." in name and package in MODULES:  # a module page's entry: "sweep.plot_x"
        return f"{package}.{name}"
    seen = set()
    module = package
    while (module, name) not in seen:
        seen.add((module, name))
        try:
            tree = _tree(module)
        except FileNotFoundError:
            break
        target = _reexports(tree).get(name)
        if target is None:
            lazy = [n for n in tree.body if isinstance(n, (ast.Assign, ast.AnnAssign))
                    and getattr(n.targets[0] if isinstance(n, ast.Assign) else n.target, "id", "") == "_LAZY"]
            if lazy and isinstance(lazy[0].value, ast.Dict):
                table = {k.value: v.value for k, v in zip(lazy[0].value.keys, lazy[0].value.values, strict=True)
                         if isinstance(k, ast.Constant) and isinstance(v, ast.Constant)}
                if name in table:
                    module = table[name]
                    continue
            break
        module, name = target
    return f"{module}.{name}"


def nav() -> list:
    """The API reference's navigation entries (``docs/hooks.py`` puts them into ``mkdocs.yml``'s nav)."""
    return [{title: f"{API_DIR}/{page}.md"} for page, title, _, _ in PAGES]


_ROLE = re.compile(r":(?:py:)?(?:class|func|meth|mod|data|attr|obj|exc|const|ref):`~?([^`]+)`")


def _roles(text: str) -> str:
    """Sphinx roles and double back-quotes as Markdown code spans (as ``docs/griffe_roles.py`` does)."""
    return _ROLE.sub(lambda m: f"`{m.group(1)}`", text).replace("``", "`")


def _summary(path: str) -> str:
    """The first line of an object's docstring (read with ast), for the top-level page's index."""
    module, name = path.rsplit(".", 1)
    try:
        tree = _tree(module)
    except FileNotFoundError:
        return ""
    for node in tree.body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)) and node.name == name:
            doc = ast.get_docstring(node) or ""
            return _roles(" ".join(doc.split("\n\n")[0].split())).replace("|", "\\|")
    return ""


def render_pages() -> dict[str, str]:
    """page file -> Markdown of every API page (each object rendered once, linked from the others).

    The subpackage pages render their names; the top-level page ``smcjax`` is an index of its names
    with a link to where each is rendered (and renders what no subpackage has).
    """
    rendered: dict[str, str] = {}  # canonical path -> page that renders it
    pages: dict[str, str] = {}
    order = [p for p in PAGES if p[0] != "smcjax"] + [p for p in PAGES if p[0] == "smcjax"]
    for page, title, package, blurb in order:
        lines = [f"# `{title}`", "", blurb, "",
                 f"::: {package}", "    options:", "      members: false", "      show_root_heading: false", ""]
        links = []
        for name in public_names(package):
            path = canonical(package, name)
            where = rendered.get(path)
            if where is not None and where != page:
                summary = _summary(path)
                links.append(f"| [`{package}.{name}`]({where}.md#{path}) | [`{where}`]({where}.md) | {summary} |")
                continue
            rendered[path] = page
            lines += [f"::: {path}", ""]
        if links:
            heading = "## Re-exported names" if page != "smcjax" else "## Index"
            lines += [heading, "", f"Available as `{package}.NAME`, documented where they are defined:", "",
                      "| name | page | summary |", "|---|---|---|", *links, ""]
        pages[f"{API_DIR}/{page}.md"] = "\n".join(lines)
    return pages


def main() -> None:
    import mkdocs_gen_files

    for path, text in render_pages().items():
        with mkdocs_gen_files.open(path, "w") as f:
            f.write(text)


if __name__ in ("__main__", "<run_path>"):
    main()
