"""Shared bits of the CLI: the stderr console, JSON output, state of global flags."""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from typing import Any

import typer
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


# Options shared by the commands that extract features (train, evaluate, predict): declared
# once, so their flags and help read the same everywhere.
NO_CACHE_OPTION = typer.Option(
    False, "--no-cache", help="Do not read/write the feature caches next to the episodes.")
WORKERS_OPTION = typer.Option(
    0, "--workers", help="Feature extraction processes per video (0: the usable cores, at "
    "most 4; 1: one process); with --cluster, parts per video (0: the cluster's threads).",
    min=0,
)
CLUSTER_OPTION = typer.Option(
    None, "--cluster", metavar="ADDRESS",
    help="Extract features on a Dask cluster: the scheduler's address (tcp://host:8786; "
    "default: $GRIPFORCE_CLUSTER; none: local processes). See docs/cluster.md.",
)
SHIP_VIDEOS_OPTION = typer.Option(
    False, "--ship-videos",
    help="With --cluster: send each video (and its episode) to the workers (default: the "
    "workers open them at the same path, on storage they all see).",
)


def connect_cluster(address: str | None, ship_videos: bool) -> Any:
    """The Dask cluster named by --cluster / $GRIPFORCE_CLUSTER (None: extract locally)."""
    from estimators.cluster import connect

    return connect(address, ship_videos=ship_videos)
