"""Worker process of the parallel feature extraction (``estimators.features``).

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
    from estimators.features import _extract_part

    a = json.loads(sys.argv[1])
    _extract_part(a["episode"], a["params"], a["start"], a["stop"], a["colour_start"], a["out"],
                  a["part"], _Lines(), a["warmup"], a.get("table"))


if __name__ == "__main__":
    main()
