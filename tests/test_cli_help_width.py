"""`rig <cmd> --help` at 80 columns: paragraphs are wrapped by rich, not by the docstring.

A help line that is broken although the next line's first word would still have fitted on it
is a docstring's hard line break surviving rich's wrapping ("press Enter, the" / "reading
settles, next"). Every command's description (the text above the option panels) is rendered
at 80 columns through typer's CliRunner and checked for such breaks.
"""

from __future__ import annotations

from typing import Any

import pytest
import typer
from typer.testing import CliRunner

import rig.cli
from rig.cli._help import reflow

WIDTH = 80


def _commands() -> list[list[str]]:
    out: list[list[str]] = []

    def walk(cmd: Any, path: list[str]) -> None:
        out.append(path)
        for name, sub in (getattr(cmd, "commands", None) or {}).items():
            walk(sub, [*path, name])

    walk(typer.main.get_command(rig.cli.app), [])
    return out


def _description(args: list[str]) -> list[str]:
    """The help text's lines above the first panel, right-stripped, at WIDTH columns."""
    res = CliRunner().invoke(
        rig.cli.app, [*args, "--help"], env={"COLUMNS": str(WIDTH), "TERMINAL_WIDTH": None}
    )
    assert res.exit_code == 0, res.output
    lines = res.output.splitlines()
    top = next((i for i, ln in enumerate(lines) if ln.lstrip().startswith("╭")), len(lines))
    return [ln.rstrip() for ln in lines[:top]]


def _premature_breaks(lines: list[str]) -> list[str]:
    """Consecutive prose lines where the next line's first word would have fitted."""
    bad = []
    for a, b in zip(lines, lines[1:], strict=False):
        if not a.strip() or not b.strip() or a.lstrip().startswith("Usage:"):
            continue
        nxt = b.strip()
        if nxt.startswith(("Example:", "- ", "* ", "$ ")) or b.startswith("  "):
            continue  # a line of its own by design
        word = nxt.split()[0]
        # rich pads one column either side; allow one more for rounding
        if len(a) + 1 + len(word) <= WIDTH - 3:
            bad.append(f"{a.strip()!r} / {nxt!r}")
    return bad


def test_calibrate_help_keeps_its_sentence_on_one_wrapped_paragraph() -> None:
    text = " ".join(" ".join(_description(["calibrate"])).split())
    assert "Place each load, press Enter, the reading settles, next; up through the loads" in text
    assert _premature_breaks(_description(["calibrate"])) == []


@pytest.mark.parametrize("args", _commands(), ids=lambda a: " ".join(["rig", *a]))
def test_no_help_line_is_a_fragment_of_the_next(args: list[str]) -> None:
    assert _premature_breaks(_description(args)) == []


def test_reflow_joins_paragraph_lines_and_keeps_examples_and_code() -> None:
    doc = """First line
    goes on.

    Second paragraph,
    broken here.

    Example: rig train split.json
    -o model/
    Example: rig demo

        indented code
        stays

    - an item
      continued
    - another
    """
    assert reflow(doc) == (
        "First line goes on.\n\nSecond paragraph, broken here.\n\n"
        "Example: rig train split.json -o model/\nExample: rig demo\n\n"
        "    indented code\n    stays\n\n- an item continued\n- another"
    )
    assert reflow(reflow(doc)) == reflow(doc)
