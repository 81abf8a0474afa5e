"""Writes ``reference/cli.md``: every ``smcjax`` command, from the argparse parsers themselves.

Run by mkdocs-gen-files at build time.  :mod:`smcjax.cli.parsers` imports no JAX, so this takes
milliseconds; nothing on the page is written by hand, so it cannot drift from ``smcjax COMMAND --help``.
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PAGE = "reference/cli.md"


def _parser() -> argparse.ArgumentParser:
    if str(ROOT) not in sys.path:
        sys.path.insert(0, str(ROOT))
    from smcjax.cli.parsers import build_parser

    return build_parser()


def subcommands(parser: argparse.ArgumentParser) -> list[tuple[str, str, argparse.ArgumentParser]]:
    """(name, one-line help, parser) of every subcommand, in the order ``smcjax --help`` lists them."""
    (action,) = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    helps = {a.dest: a.help or "" for a in action._choices_actions}
    return [(name, helps.get(name, ""), sub) for name, sub in action.choices.items()]


def _md(text: str) -> str:
    """Plain argparse text as table-safe Markdown."""
    return " ".join(text.split()).replace("|", "\\|").replace("<", "&lt;").replace(">", "&gt;")


def _options(parser: argparse.ArgumentParser) -> list[str]:
    formatter = parser._get_formatter()
    lines: list[str] = []
    for group in parser._action_groups:
        actions = [a for a in group._group_actions if a.help is not argparse.SUPPRESS]
        if not actions:
            continue
        title = {"positional arguments": "Arguments", "options": "Options",
                 "optional arguments": "Options"}.get(group.title, group.title)
        lines += [f"**{_md(title[:1].upper() + title[1:])}**", ""]
        if group.description:
            lines += [_md(group.description), ""]
        lines += ["| option | description |", "|---|---|"]
        for a in actions:
            invocation = formatter._format_action_invocation(a)
            text = formatter._expand_help(a) if a.help else ""
            if a.choices is not None and not isinstance(a, argparse._SubParsersAction):
                choices = ", ".join(f"`{c}`" for c in a.choices)
                text += f" (one of {choices})" if "{" not in invocation else ""
            lines.append(f"| `{invocation.replace('|', '¦')}` | {_md(text)} |")
        lines.append("")
    return lines


def render() -> str:
    os.environ["COLUMNS"] = "110"  # argparse wraps usage lines at the terminal width: fix it
    parser = _parser()
    subs = subcommands(parser)
    out = [
        "# CLI reference",
        "",
        "Generated at build time from the argparse parsers (`smcjax/cli/parsers.py`, `docs/gen_cli.py`): "
        "the same text as `smcjax COMMAND --help`.  The rules behind the options (systems, controllers, "
        "stepping, exit status) are explained in [Run one simulation](../how-to/run.md).",
        "",
        "```text",
        parser.format_usage().strip(),
        "```",
        "",
        _md(parser.description or ""),
        "",
        "| command | what it does |",
        "|---|---|",
    ]
    out += [f"| [`smcjax {name}`](#smcjax-{name}) | {_md(help_)} |" for name, help_, _ in subs]
    out.append("")
    for name, help_, sub in subs:
        out += [f"## `smcjax {name}` {{#smcjax-{name}}}", "", _md(help_), "", "```text",
                sub.format_usage().strip(), "```", ""]
        if sub.description:
            out += [_md(sub.description), ""]
        out += _options(sub)
    return "\n".join(out) + "\n"


def main() -> None:
    import mkdocs_gen_files

    with mkdocs_gen_files.open(PAGE, "w") as f:
        f.write(render())
    mkdocs_gen_files.set_edit_path(PAGE, "gen_cli.py")


if __name__ in ("__main__", "<run_path>"):
    main()
