"""JSON helpers shared by every format that stores metadata as JSON text."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np

from dataset.errors import FormatError, UsageError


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


#: The first bytes of every HDF5 file (at offset 0 for the files gripforce writes).
_HDF5_SIGNATURE = b"\x89HDF\r\n\x1a\n"


def read_json_file(path: str | os.PathLike[str], what: str, hint: str) -> Any:
    """Parse the JSON file ``path`` (a ``what``, e.g. "split") or refuse it in one line.

    Every way a path can fail to be a JSON file ends in a :class:`UsageError` (a missing path,
    a folder) or a :class:`FormatError` (an empty file, binary content such as an HDF5 file or
    an image, text that is not JSON), each naming the path and finishing with ``hint`` (what
    the user can do). The file is only read, never changed.
    """
    p = Path(path)
    if p.is_dir():
        raise UsageError(f"{p} is a folder, not a {what} file; {hint}")
    try:
        data = p.read_bytes()
    except FileNotFoundError as exc:
        raise UsageError(f"{what} file {p} does not exist; {hint}") from exc
    except OSError as exc:
        raise UsageError(f"{p}: cannot read the {what} file ({exc.strerror}); {hint}") from exc
    if not data.strip():
        raise FormatError(f"{p}: empty file, not a {what}; {hint}")
    if data.startswith(_HDF5_SIGNATURE):
        raise FormatError(f"{p} is an HDF5 file, not a {what} (JSON); {hint}")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise FormatError(f"{p}: binary content, not a {what} (JSON text); {hint}") from exc
    try:
        return json.loads(text)
    except json.JSONDecodeError as exc:
        raise FormatError(
            f"{p}: not a {what} (not JSON: {exc.msg} at line {exc.lineno}); {hint}"
        ) from exc
