"""Opening a synthetic session's ground truth, ``gripforce.truth`` v1 (docs/formats/truth.md).

``rig simulate session`` writes the file; :func:`open_truth` opens it for reading after the
schema check every gripforce reader applies (:func:`dataset.schema.check_schema`).
"""

from __future__ import annotations

import os
from pathlib import Path

from dataset.errors import FormatError, UsageError
from dataset.schema import check_schema

SCHEMA = "gripforce.truth"
SCHEMA_VERSION = 1
#: Versions :func:`open_truth` reads.
READ_VERSIONS = (1,)

_HINT = "give the truth.h5 rig simulate session wrote"


def open_truth(path: str | os.PathLike[str]):  # -> h5py.File
    """The truth file open read-only (close it, or use it as a context manager).

    Raises:
        UsageError: the path is missing or a folder.
        FormatError: not an HDF5 file, or its schema or version is not one this reads.
    """
    import h5py

    p = Path(path)
    if p.is_dir():
        raise UsageError(f"{p} is a folder, not a truth file; {_HINT}")
    if not p.is_file():
        raise UsageError(f"truth file {p} does not exist; check the path")
    try:
        f = h5py.File(p, "r")
    except OSError as exc:
        raise FormatError(f"{p}: not a readable HDF5 file (truncated or damaged?); {_HINT}"
                          ) from exc
    try:
        check_schema(p, f.attrs.get("schema"), f.attrs.get("schema_version"),
                     expected_name=SCHEMA, supported_versions=READ_VERSIONS, what="truth file",
                     hint=_HINT)
    except BaseException:
        f.close()
        raise
    return f
