"""Subprocess clean-up for the tests that start the CLI (or ffmpeg) in the background."""

from __future__ import annotations

import subprocess


def kill_running(*procs: subprocess.Popen | None) -> None:
    """Kill each process that is still running and reap it (None: never started)."""
    for p in procs:
        if p is not None and p.poll() is None:
            p.kill()
            p.communicate()
