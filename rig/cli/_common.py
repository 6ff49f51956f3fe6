"""Shared bits of the CLI: the stderr console, JSON output, state of global flags."""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from typing import Any

from rich.console import Console

from dataset.jsonutil import json_default


@dataclass
class _State:
    debug: bool = False


STATE = _State()

#: Talk goes to stderr so stdout stays clean for data.
err_console = Console(stderr=True, highlight=False)


def err(message: str) -> None:
    """Print one line of talk to stderr (no markup interpretation)."""
    err_console.print(message, markup=False, soft_wrap=True)


def say(message: str) -> None:
    """Print a progress/status line with rich markup to stderr."""
    err_console.print(message, soft_wrap=True)


def print_json(obj: Any) -> None:
    """Write a JSON document to stdout (data, for scripts)."""
    sys.stdout.write(json.dumps(obj, indent=2, sort_keys=True, default=json_default) + "\n")
    sys.stdout.flush()
