"""Every `rig ...` command line in the docs names a command that exists and only its flags.

Reads README.md, docs/**/*.md and firmware/README.md as they are: command lines in code
blocks (fenced or indented, ``$`` prompts and ``\\`` continuations allowed) and in inline
code spans (which may run over a line break), parses each with shlex and walks the `rig`
command tree (``typer.main.get_command(rig.cli.app)``): every word before the first option
that names a subcommand descends; every ``--flag`` (and ``-x``) must be an option of the
command reached, ``--help`` or the root's ``--debug``. Placeholders are skipped: ``rig ...``,
``rig <cmd>``, words in angle brackets.
"""

from __future__ import annotations

import re
import shlex
from pathlib import Path
from typing import Any

import pytest
import typer

import rig.cli

ROOT = Path(__file__).resolve().parent.parent
DOC_FILES = sorted(
    [ROOT / "README.md", ROOT / "firmware" / "README.md", *(ROOT / "docs").rglob("*.md")]
)
#: how a command line starts in a code block: optional prompt, optional venv path
_CMD_START = re.compile(r"^\s*(?:\$\s+)?(?:\.venv/bin/)?rig(?:\s|$)")


def _code_block_lines(text: str) -> tuple[list[str], str]:
    """Command lines of the fenced and indented code blocks, and the text without them."""
    commands: list[str] = []
    prose: list[str] = []
    lines = text.splitlines()
    i = 0
    in_fence = False
    while i < len(lines):
        line = lines[i]
        if line.lstrip().startswith("```"):
            in_fence = not in_fence
            prose.append("")
            i += 1
            continue
        indented = line.startswith("    ") and not line.lstrip().startswith(("-", "*", "|"))
        if in_fence or indented:
            prose.append("")
            if _CMD_START.match(line):
                cmd = line
                while cmd.rstrip().endswith("\\") and i + 1 < len(lines):
                    i += 1
                    cmd = cmd.rstrip()[:-1] + " " + lines[i].strip()
                    prose.append("")
                commands.append(cmd)
        else:
            prose.append(line)
        i += 1
    return commands, "\n".join(prose)


def _inline_commands(prose: str) -> list[str]:
    """Inline code spans that are `rig` command lines (a span may run over a line break)."""
    spans = re.findall(r"(?<!`)`([^`]+)`(?!`)", prose)
    return [" ".join(s.split()) for s in spans if _CMD_START.match(" ".join(s.split()))]


def doc_commands() -> list[tuple[str, str]]:
    """(file, command line) for every `rig` command line in the docs."""
    out: list[tuple[str, str]] = []
    for path in DOC_FILES:
        block, prose = _code_block_lines(path.read_text(encoding="utf-8"))
        for cmd in block + _inline_commands(prose):
            out.append((str(path.relative_to(ROOT)), cmd.strip()))
    return out


def _is_group(cmd: Any) -> bool:
    return isinstance(getattr(cmd, "commands", None), dict)


def _options(cmd: Any) -> set[str]:
    names = {"--help"}
    for p in cmd.params:
        if getattr(p, "param_type_name", "") == "option":
            names.update(p.opts)
            names.update(p.secondary_opts)
    return names


def check_command_line(line: str) -> list[str]:
    """The problems of one `rig ...` command line ([] if it is right, or a placeholder)."""
    line = re.sub(r"^\s*(?:\$\s+)?(?:\.venv/bin/)?", "", line)
    try:
        words = shlex.split(line, comments=True)
    except ValueError as exc:
        return [f"cannot parse {line!r}: {exc}"]
    words = words[1:]  # "rig"
    if not words or words[0] in ("...", "…") or "<" in words[0]:
        return []
    root = typer.main.get_command(rig.cli.app)
    root_opts = _options(root)
    cmd: Any = root
    path = ["rig"]
    rest = list(words)
    while rest and _is_group(cmd) and not rest[0].startswith("-"):
        word = rest[0]
        if word in cmd.commands:
            cmd = cmd.commands[word]
            path.append(word)
            rest.pop(0)
        elif cmd.invoke_without_command or cmd is not root and word in ("...", "…"):
            break
        else:
            return [f"{' '.join(path)}: no command {word!r} in {line!r}"]
    # a group's options may come before its subcommand: rig --debug train ...
    problems = []
    for word in rest:
        word = word.strip("[]()")
        if "<" in word or word in ("...", "…"):
            continue
        if _is_group(cmd) and word in cmd.commands:
            cmd = cmd.commands[word]
            path.append(word)
            continue
        flag = word.split("=", 1)[0]
        is_flag = re.fullmatch(r"--[A-Za-z][\w-]*|-[A-Za-z]", flag)
        if is_flag and flag not in _options(cmd) | root_opts:
            problems.append(f"{' '.join(path)}: no option {flag} in {line!r}")
    return problems


def test_the_docs_hold_rig_command_lines() -> None:
    cmds = doc_commands()
    assert len(cmds) > 40
    assert any("rig train split.json -o model/" in c for _, c in cmds)
    # an inline span over a line break (README, step 5)
    assert any(c.startswith("rig dataset build --recording") and "-o ep01.h5" in c for _, c in cmds)


@pytest.mark.parametrize(("where", "line"), doc_commands())
def test_a_documented_command_line_names_real_commands_and_flags(where: str, line: str) -> None:
    assert check_command_line(line) == [], where


def test_a_made_up_flag_or_command_fails() -> None:
    assert check_command_line("rig train split.json -o model/ --models ridge") == []
    assert check_command_line("rig --debug train split.json -o model/") == []
    assert check_command_line("rig calibrate fit steps.h5 --loads loads.csv -o cal.json") == []
    assert check_command_line("rig simulate --seed 3 --ppm 300") == []
    assert check_command_line("rig train split.json -o model/ --made-up-flag 3") != []
    assert check_command_line("rig train split.json --spatial-lead=3 --no-such=1") != []
    assert check_command_line("rig trian split.json -o model/") != []
    assert check_command_line("rig dataset splt ep01.h5 -o split.json") != []
    assert check_command_line("rig evaluate model/ split.json -o report/ --debug") == []
    assert check_command_line("rig predict model/ --video v.mov -q") != []
    # placeholders are not checked
    assert check_command_line("rig ...") == []
    assert check_command_line("rig <cmd> --help") == []


def _help_examples() -> list[tuple[str, str]]:
    """(command, example line) for every ``Example:`` line of every command's help."""
    out: list[tuple[str, str]] = []

    def walk(cmd: Any, path: list[str]) -> None:
        for line in (cmd.help or "").splitlines():
            m = re.match(r"\s*Example:\s*(rig\b.*)", line)
            if m:
                out.append((" ".join(path), re.sub(r"\s{2,}\(.*\)$", "", m.group(1))))
        for name, sub in (getattr(cmd, "commands", None) or {}).items():
            walk(sub, [*path, name])

    walk(typer.main.get_command(rig.cli.app), ["rig"])
    return out


@pytest.mark.parametrize(("where", "line"), _help_examples())
def test_a_help_example_names_real_commands_and_flags(where: str, line: str) -> None:
    assert check_command_line(line) == [], where


def _slug(heading: str) -> str:
    """GitHub's anchor of a Markdown heading."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def test_relative_links_and_anchors_of_the_docs_resolve() -> None:
    problems = []
    for path in DOC_FILES:
        text = path.read_text(encoding="utf-8")
        for target, anchor in re.findall(r"\]\(([^)#\s:]*)(?:#([^)\s]+))?\)", text):
            if not target and not anchor:
                continue
            dest = (path.parent / target).resolve() if target else path
            if not dest.exists():
                problems.append(f"{path.relative_to(ROOT)}: {target} does not exist")
                continue
            if anchor and dest.suffix == ".md":
                heads = {
                    _slug(line.lstrip("#"))
                    for line in dest.read_text(encoding="utf-8").splitlines()
                    if line.startswith("#")
                }
                if anchor not in heads:
                    problems.append(f"{path.relative_to(ROOT)}: no heading for #{anchor}")
    assert problems == []
