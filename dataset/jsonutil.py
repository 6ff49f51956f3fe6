"""JSON helpers shared by every format that stores metadata as JSON text."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from dataset.errors import UsageError


def dataclass_dict(obj: Any) -> dict[str, Any]:
    """A flat parameter dataclass as a JSON-ready dict (tuples become lists)."""
    from dataclasses import asdict

    return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(obj).items()}


def json_default(o: Any) -> Any:
    """``json.dumps(..., default=json_default)``: numpy scalars and arrays as plain JSON."""
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)


def write_new_text(path: str | os.PathLike[str], text: str, *, overwrite: bool = False,
                   hint: str = "choose another name") -> Path:
    """Write ``text`` to a new file; an existing one is kept and refused (UsageError, exit 2)
    unless ``overwrite``. ``hint`` finishes the message (what the user can do instead)."""
    p = Path(path)
    try:
        with open(p, "w" if overwrite else "x", encoding="utf-8") as fh:
            fh.write(text)
    except FileExistsError as exc:
        raise UsageError(f"{p} already exists; {hint}") from exc
    return p
