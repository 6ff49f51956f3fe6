"""Help text that rich can wrap: docstring paragraphs joined into one line each.

Typer's rich help joins the lines of a command's first paragraph but keeps the hard line
breaks of the others, so a docstring wrapped at 96 columns prints, at 80, as full lines
followed by stray fragments ("press Enter, the" / "reading settles, next"). ``reflow_app``
walks the whole command tree once, after every command is registered, and rewrites each
help text: the lines of a paragraph are joined; blank-line paragraph breaks stay; lines
that start with ``Example:`` and list items (``- ``) start a line of their own (a line after
them that starts with neither, indented or not, continues them); other indented lines and
``$`` prompts are kept as they are; a paragraph marked ``\\b`` (click's "do not rewrap")
stays as it is.
"""

from __future__ import annotations

import inspect
from typing import Any

import typer

#: lines that are printed as they are, never joined to the line before or after
_VERBATIM_PREFIXES = ("$ ",)
#: lines that start a new line but may continue on the next ones (examples, list items)
_ITEM_PREFIXES = ("Example:", "- ", "* ")


def reflow(text: str) -> str:
    """``text`` with the lines of each paragraph joined (see the module docstring)."""
    out: list[str] = []
    for para in inspect.cleandoc(text).split("\n\n"):
        if para.startswith("\b"):
            out.append(para)
            continue
        lines: list[str] = []
        joinable = False  # may the next line be appended to the last one?
        in_item = False  # is the last line a list item or an example (or their continuation)?
        for line in para.split("\n"):
            stripped = line.strip()
            indented = line.startswith((" ", "\t"))
            verbatim = (indented and not in_item) or stripped.startswith(_VERBATIM_PREFIXES)
            item = stripped.startswith(_ITEM_PREFIXES)
            if lines and joinable and not verbatim and not item and stripped:
                lines[-1] = f"{lines[-1]} {stripped}"
                continue
            lines.append(line.rstrip())
            joinable = not verbatim
            in_item = item
        out.append("\n".join(lines))
    return "\n\n".join(out)


def _reflow_info(info: Any) -> None:
    """Reflow the help of one typer CommandInfo / TyperInfo (its ``help`` or docstring)."""
    if info is None:
        return
    if isinstance(getattr(info, "help", None), str):
        info.help = reflow(info.help)
    callback = getattr(info, "callback", None)
    if callable(callback) and isinstance(getattr(callback, "__doc__", None), str):
        callback.__doc__ = reflow(callback.__doc__)


def reflow_app(app: typer.Typer) -> None:
    """Reflow the help texts of ``app``, its commands and its sub-apps, recursively."""
    _reflow_info(app.info)
    _reflow_info(app.registered_callback)
    for cmd in app.registered_commands:
        _reflow_info(cmd)
    for group in app.registered_groups:
        _reflow_info(group)
        if group.typer_instance is not None:
            reflow_app(group.typer_instance)
