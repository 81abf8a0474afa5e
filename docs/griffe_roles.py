"""A griffe extension for the API reference: smcjax's docstrings, written for plain reading, as Markdown.

* Sphinx roles (``:class:`MatrixSMC```, ``:func:`~smcjax.simulate```) become code spans: the
  docstrings use them as names, not links, and mkdocstrings would print the role itself.
* A ``*`` that is not emphasis (``Γ* ≥ …``, ``x * y``, ``**kwargs``) is escaped: Markdown would pair two of
  them into italics.  ``*emphasis*``, ``**bold**``, list bullets, code spans and indented blocks are kept.
* ``#:`` comments above a module attribute (``#: public name -> module``) become its docstring,
  as Sphinx reads them; the sources use them for every documented constant.
"""

from __future__ import annotations

import re
from pathlib import Path

from griffe import Docstring, Extension

ROLE = re.compile(r":(?:py:)?(?:class|func|meth|mod|data|attr|obj|exc|const|ref):`~?([^`]+)`")


def strip_roles(text: str) -> str:
    """``:class:`~a.b.C``` -> ```C```, ``:func:`f``` -> ```f```."""

    def code(match: re.Match) -> str:
        target = match.group(1)
        if match.group(0).split("`", 1)[1].startswith("~"):
            target = target.rsplit(".", 1)[-1]
        return f"`{target}`"

    return ROLE.sub(code, text)


EMPHASIS = re.compile(r"(?<![\w*\\])(\*{1,2})(?=[^\s*])((?:(?!\n[ \t]*\n).)+?)(?<=[^\s*])\1(?![\w*])", re.S)
PROTECT = re.compile(r"(?m)^    .*$|`+[^`]*`+|^[ \t]*\* ")


def escape_stars(text: str) -> str:
    """Escape every ``*`` of a docstring that Markdown would misread (see the module docstring)."""
    if "*" not in text:
        return text
    kept: list[str] = []

    def keep(match: re.Match) -> str:
        kept.append(match.group(0))
        return f"\x00{len(kept) - 1}\x00"

    text = PROTECT.sub(keep, text)  # indented blocks, code spans, list bullets
    text = EMPHASIS.sub(keep, text)  # intended emphasis
    text = text.replace("*", "\\*")
    while "\x00" in text:
        text = re.sub(r"\x00(\d+)\x00", lambda m: kept[int(m.group(1))], text)
    return text


def _comment_above(filepath: Path, lineno: int) -> str | None:
    try:
        lines = filepath.read_text(encoding="utf-8").splitlines()
    except OSError:
        return None
    comment: list[str] = []
    i = lineno - 2
    while i >= 0 and lines[i].lstrip().startswith("#:"):
        comment.insert(0, lines[i].lstrip()[2:].strip())
        i -= 1
    return " ".join(comment) or None


class SphinxRolesAndComments(Extension):
    def on_instance(self, *, obj, **kwargs) -> None:
        if obj.docstring is not None and not obj.is_alias:
            obj.docstring.value = escape_stars(strip_roles(obj.docstring.value))

    def on_attribute_instance(self, *, attr, **kwargs) -> None:
        if attr.docstring is None and attr.lineno and isinstance(attr.filepath, Path):
            text = _comment_above(attr.filepath, attr.lineno)
            if text:
                attr.docstring = Docstring(escape_stars(strip_roles(text)), parent=attr)
