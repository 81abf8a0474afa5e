"""The documentation site (``mkdocs.yml``, ``docs/``) builds in strict mode, complete and without broken links.

Quick tier: the site is built once, **without executing the notebooks** (``SMCJAX_DOCS_EXECUTE=0``), into a
temporary folder; then every public name must be on the API reference pages, every ``smcjax`` command and option
on the CLI reference page, and every internal link and anchor of every built page must resolve.  Skipped, with the
reason, when the ``docs`` extra is not installed (``pip install -e '.[docs]'``).
"""

from __future__ import annotations

import html.parser
import importlib.util
import os
import posixpath
import re
import subprocess
import sys
import time
from pathlib import Path
from urllib.parse import unquote, urlsplit

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS_PACKAGES = ("mkdocs", "material", "mkdocstrings", "mkdocstrings_handlers.python", "mkdocs_jupyter",
                 "mkdocs_gen_files")
BUILD_TIMEOUT_S = 300


def _load(name: str):
    spec = importlib.util.spec_from_file_location(f"smcjax_docs_{name}", ROOT / "docs" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _require_docs_extra() -> None:
    for module in DOCS_PACKAGES:
        try:
            found = importlib.util.find_spec(module) is not None
        except ImportError:
            found = False
        if not found:
            pytest.skip(f"the docs extra is not installed ({module} missing): pip install -e '.[docs]'")


@pytest.fixture(scope="module")
def site(tmp_path_factory) -> Path:
    _require_docs_extra()
    out = tmp_path_factory.mktemp("site")
    env = {**os.environ, "SMCJAX_DOCS_EXECUTE": "0", "NO_MKDOCS_2_WARNING": "1", "DISABLE_MKDOCS_2_WARNING": "true"}
    start = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(out)],
                          cwd=ROOT, env=env, capture_output=True, text=True, timeout=BUILD_TIMEOUT_S)
    log = proc.stdout + proc.stderr
    assert proc.returncode == 0, f"mkdocs build --strict failed ({time.perf_counter() - start:.0f} s):\n{log[-6000:]}"
    assert "execute=False" in log and "execute=True" not in log, "the quick build must not execute the notebooks"
    return out


class _Page(html.parser.HTMLParser):
    """The ids and the link targets (href, src) of one HTML page."""

    def __init__(self):
        super().__init__(convert_charrefs=True)
        self.ids: set[str] = set()
        self.links: list[str] = []
        self.text: list[str] = []

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        if attrs.get("id"):
            self.ids.add(attrs["id"])
        if tag == "a" and attrs.get("name"):
            self.ids.add(attrs["name"])
        for key in ("href", "src"):
            if attrs.get(key) and tag in ("a", "img", "script", "link", "iframe", "source"):
                self.links.append(attrs[key])

    def handle_data(self, data):
        self.text.append(data)


def _parse(path: Path) -> _Page:
    page = _Page()
    page.feed(path.read_text(encoding="utf-8"))
    return page


def _page_text(site: Path, url: str) -> str:
    return "".join(_parse(site / url / "index.html").text)


def test_every_public_name_is_in_the_api_reference(site):
    gen = _load("gen_api")
    ids: set[str] = set()
    for f in (site / gen.API_DIR).rglob("index.html"):
        ids |= _parse(f).ids
    missing_ids, missing_names = [], []
    for page, _, package, _ in gen.PAGES:
        text = _page_text(site, f"{gen.API_DIR}/{page}")
        names = gen.public_names(package)
        assert names or package == "smcjax.errors", f"{package}: no public names found"
        for name in names:
            if gen.canonical(package, name) not in ids:
                missing_ids.append(f"{package}.{name} ({gen.canonical(package, name)})")
            if name.rsplit(".", 1)[-1] not in text:
                missing_names.append(f"{package}.{name} (page {page})")
    assert not missing_ids, f"not rendered in the API reference: {missing_ids}"
    assert not missing_names, f"not named on its package's page: {missing_names}"


def test_the_api_reference_covers_every_public_package():
    """A new public subpackage (one with re-exports or ``__all__``) needs a page in ``docs/gen_api.py``."""
    gen = _load("gen_api")
    listed = {package for _, _, package, _ in gen.PAGES}
    for init in (ROOT / "smcjax").rglob("__init__.py"):
        package = ".".join(init.parent.relative_to(ROOT).parts)
        if any(part.startswith("_") for part in package.split(".")):
            continue  # private (smcjax.batch._lowering)
        if gen.public_names(package):
            assert package in listed, f"{package} has public names but no API page: add it to PAGES in docs/gen_api.py"


def test_every_command_and_option_is_in_the_cli_reference(site):
    gen = _load("gen_cli")
    parser = gen._parser()
    page = _parse(site / "reference" / "cli" / "index.html")
    text = "".join(page.text)
    subs = gen.subcommands(parser)
    assert len(subs) >= 8
    for name, _, sub in subs:
        assert f"smcjax-{name}" in page.ids, f"smcjax {name} has no section on the CLI page"
        for action in sub._actions:
            for option in action.option_strings:
                assert option in text, f"smcjax {name} {option} is not on the CLI page"


def test_every_notebook_is_a_page(site):
    for nb in sorted((ROOT / "notebooks").glob("*.ipynb")):
        page = site / "notebooks" / nb.stem / "index.html"
        assert page.is_file(), f"notebooks/{nb.name} has no page"
        assert "SMCJAX_NB_SCALE" in page.read_text(encoding="utf-8"), f"notebooks/{nb.name}: its code is not shown"


def _target(site: Path, page: Path, link: str) -> tuple[Path, str] | None:
    """The file and fragment a relative link of ``page`` points to; None for external links."""
    parts = urlsplit(link)
    if parts.scheme or parts.netloc or link.startswith(("mailto:", "data:", "javascript:")):
        return None
    if not parts.path:
        return page, unquote(parts.fragment)
    base = page.parent.relative_to(site).as_posix()
    rel = posixpath.normpath(posixpath.join(base, unquote(parts.path)))
    if parts.path.startswith("/") or rel.startswith(".."):
        return site / "OUTSIDE-THE-SITE" / rel.lstrip("/"), ""  # an absolute or escaping link: broken
    target = site / rel
    if target.is_dir() or parts.path.endswith("/"):
        target = target / "index.html"
    return target, unquote(parts.fragment)


def test_every_internal_link_resolves(site):
    # 404.html is served from any depth, so MkDocs writes it with root-absolute links: not checked
    pages = {p: _parse(p) for p in site.rglob("*.html") if p.name != "404.html"}
    broken = []
    for page, parsed in pages.items():
        for link in parsed.links:
            resolved = _target(site, page, link)
            if resolved is None:
                continue
            target, fragment = resolved
            if not target.exists():
                broken.append(f"{page.relative_to(site)}: {link} (no {target.relative_to(site)})")
            elif fragment and target.suffix == ".html":
                ids = pages[target].ids if target in pages else _parse(target).ids
                if fragment not in ids:
                    broken.append(f"{page.relative_to(site)}: {link} (no id {fragment!r})")
    assert not broken, f"{len(broken)} broken internal links:\n" + "\n".join(broken[:50])


def test_readme_links_resolve():
    """The README's relative links (its figure, the docs pages it points to) name files that exist."""
    text = (ROOT / "README.md").read_text(encoding="utf-8")
    links = re.findall(r"\]\(([^)\s]+)\)", text)
    missing = [link for link in links if not urlsplit(link).scheme and not link.startswith("#")
               and not (ROOT / unquote(urlsplit(link).path)).exists()]
    assert not missing, f"README.md links to missing files: {missing}"
