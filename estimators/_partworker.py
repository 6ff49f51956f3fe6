"""Worker process of the parallel feature extraction (``estimators.parts``).

Run as ``python -m estimators._partworker '<json arguments>'``: a fresh interpreter per
worker (no fork of a threaded parent, no re-import of the caller's main script). Progress
and the result go to stdout as one JSON line each: ``["progress", part, rows]``,
``["done", part, rows]`` or ``["error", part, "message"]``.
"""

from __future__ import annotations

import json
import sys


class _Lines:
    def put(self, msg: tuple) -> None:
        sys.stdout.write(json.dumps(list(msg)) + "\n")
        sys.stdout.flush()


def main() -> None:
    from estimators.parts import _extract_part, job_from_json

    a = json.loads(sys.argv[1])
    _extract_part(job_from_json(a["job"]), a["out"], _Lines())


if __name__ == "__main__":
    main()
