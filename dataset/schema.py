"""The one schema check of every gripforce file reader (docs/FORMAT.md, "Schema and version").

Every file names its format in ``schema`` (e.g. ``"gripforce.recording"``) and its layout in
``schema_version``. A reader lists the versions it reads, and :func:`check_schema` applies the
one rule to what a file holds:

1. ``schema`` must be the reader's name; otherwise the file is not of this kind.
2. ``schema_version`` must be an integer: a Python or numpy integer, not a bool, a float
   (``2.0``, ``2.5``), text (``"2"``, ``"2a"``) or an array. A missing or non-integer version
   means the file is damaged or was not written by gripforce.
3. The version must be one of the reader's versions. A version newer than the newest of them
   was written by a newer gripforce ("update gripforce"); any other (an older layout no
   longer read, a negative number) is not supported.

Each refusal is a :class:`~dataset.errors.FormatError` (exit status 2) in one line that names
the file, says what was found and what to do.
"""

from __future__ import annotations

from collections.abc import Collection
from os import PathLike
from typing import Any

import numpy as np

from dataset.errors import FormatError


def is_schema_version(value: Any) -> bool:
    """True for a value rule 2 accepts as a version: an integer that is not a bool."""
    return isinstance(value, int | np.integer) and not isinstance(value, bool | np.bool_)


def check_schema(
    where: str | PathLike[str],
    found_name: Any,
    found_version: Any,
    *,
    expected_name: str,
    supported_versions: Collection[int],
    what: str,
    hint: str = "",
    key: str = "attribute",
) -> int:
    """Apply the schema rule (module docstring) to one file; returns its version as an int.

    Args:
        where: the file (or what stands for it in messages, e.g. "calibration").
        found_name, found_version: the file's ``schema`` and ``schema_version`` as read (None
            when absent; bytes are decoded).
        expected_name: the reader's schema name.
        supported_versions: the versions the reader reads.
        what: the kind of file in messages ("recording", "split", ...).
        hint: what the user can do instead, appended to every refusal but the newer-version
            one (whose remedy is to update gripforce).
        key: what holds the two fields in messages: "attribute" (HDF5) or "key" (JSON).

    Raises:
        FormatError: the file fails the rule.
    """
    tail = f"; {hint}" if hint else ""
    name = found_name.decode("utf-8", "replace") if isinstance(found_name, bytes) else found_name
    if name != expected_name:
        got = f"schema {name!r}" if name not in (None, "") else f"no 'schema' {key}"
        raise FormatError(
            f"{where} is not a gripforce {what} ({got}, expected {expected_name!r}){tail}"
        )
    if found_version is None:
        raise FormatError(
            f"{where}: no 'schema_version' {key} (a damaged {what}, or not written by "
            f"gripforce){tail}"
        )
    if not is_schema_version(found_version):
        raise FormatError(
            f"{where}: schema_version {found_version!r} is not an integer (a damaged {what}, "
            f"or not written by gripforce){tail}"
        )
    version = int(found_version)
    versions = sorted(int(v) for v in supported_versions)
    reads = ", ".join(map(str, versions))
    if version > versions[-1]:
        raise FormatError(
            f"{where}: {what} schema_version {version} is newer than this gripforce reads "
            f"(it reads {reads}); update gripforce"
        )
    if version not in versions:
        raise FormatError(
            f"{where}: {what} schema_version {version} is not supported (this gripforce reads "
            f"{reads}){tail}"
        )
    return version
