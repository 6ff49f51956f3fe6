"""Feature extraction on a Dask cluster (``--cluster ADDRESS`` or ``GRIPFORCE_CLUSTER``).

A lab's archive is many hours of video; feature extraction is what every later step pays
for. With a ``dask.distributed`` scheduler named, every part of every episode
(``estimators.parts.PartJob``) is one task: the workers decode and extract, the client gets
each part's rows back and writes the feature caches next to the episodes, under a temporary
name renamed when complete, as the local path does. Both paths run the same per-part code, so
their caches are the same to the bit. A worker lost mid-run is the scheduler's to handle: its
tasks run again on another worker (a task is pure: its rows depend on the job alone).

Where the videos are: by default every worker opens the episode (and its video) at the path
the client gives, so the files must be on storage every worker sees at the same path (a
shared or network file system). With ``ship_videos`` the client sends each episode file and
its video to the workers instead; they keep them in a temporary folder for the run.

Without a cluster named, nothing here is imported and no Dask process is started.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

from dataset.errors import UsageError

#: the environment variable naming the default scheduler
ENV = "GRIPFORCE_CLUSTER"
INSTALL_HINT = "install Dask with: pip install 'gripforce[cluster]'"


def resolve_address(option: str | None) -> str | None:
    """The scheduler address: the command-line option, else ``GRIPFORCE_CLUSTER``, else
    None (extract locally)."""
    addr = option if option else os.environ.get(ENV, "").strip()
    return addr or None


class Cluster:
    """A connection to a Dask scheduler that extracts features (``extract``)."""

    def __init__(self, address: str, *, ship_videos: bool = False, timeout_s: float = 10.0):
        try:
            from distributed import Client
        except ImportError as exc:
            raise UsageError(f"--cluster needs dask.distributed, which is not installed; "
                             f"{INSTALL_HINT}") from exc
        try:
            self.client = Client(address, timeout=f"{timeout_s}s", set_as_default=False)
        except (OSError, TimeoutError, ValueError) as exc:
            raise UsageError(
                f"cannot reach the Dask scheduler at {address!r} ({type(exc).__name__}: {exc}); "
                "check the address (tcp://host:8786) and that `dask scheduler` runs there"
            ) from exc
        self.address = address
        self.ship_videos = ship_videos

    def __enter__(self) -> Cluster:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        self.client.close()

    def n_threads(self) -> int:
        """Worker threads the cluster has now (at least 1): the default number of parts."""
        return max(1, sum(self.client.nthreads().values()))

    def extract(
        self,
        episodes: list[Any],
        params: Any,
        n_parts: int,
        progress: list[Callable[[int, int | None], None] | None],
    ) -> list[list[Any]]:
        """Every episode's parts as tasks; per episode the list of its parts' rows
        (``RawFeatures``), in frame order. ``progress[k](rows_done, n_frames)`` follows the
        tasks of episode ``k`` as they finish."""
        from distributed import as_completed

        from estimators import parts as P

        futures: dict[Any, tuple[int, int]] = {}
        plans: list[list[Any]] = []
        for k, ep in enumerate(episodes):
            where = str(Path(ep.path).resolve())
            shipped = None
            if self.ship_videos:
                # one future for the whole dict (a dict given to scatter would be scattered
                # under its own keys, the same for every episode)
                shipped = self.client.scatter([_episode_files(ep)], hash=False)[0]
            jobs = P.plan_parts(ep, params, n_parts, path=where) if n_parts > 1 else None
            if jobs is None:  # one part (a short video, or no colour start before the cut)
                jobs = P.plan_parts(ep, params, 1, path=where)
            plans.append(jobs)
            for j, job in enumerate(jobs):
                fut = self.client.submit(_run_job, job, shipped, pure=False,
                                         key=f"gripforce-part-{_token()}-{k}-{j}")
                futures[fut] = (k, j)
        rows: list[list[Any]] = [[None] * len(jobs) for jobs in plans]
        done = [0] * len(episodes)
        try:
            for fut in as_completed(list(futures), loop=self.client.loop):
                k, j = futures[fut]
                try:
                    rows[k][j] = fut.result()
                except Exception as exc:
                    job = plans[k][j]
                    raise UsageError(
                        f"feature extraction failed on the cluster in frames "
                        f"{(job.start, job.stop)} of {episodes[k].path}: "
                        f"{type(exc).__name__}: {exc}"
                    ) from exc
                done[k] += plans[k][j].n_rows
                if progress[k] is not None:
                    progress[k](done[k], len(episodes[k]))
        finally:
            for fut in futures:
                fut.release()
        return rows


def _token() -> str:
    return os.urandom(4).hex()


def _episode_files(ep: Any) -> dict[str, Any]:
    """What a worker needs to open ``ep`` without the client's file system: the episode file
    and its video, with the relative path between them."""
    return {"episode": Path(ep.path).read_bytes(), "video": Path(ep.video_path).read_bytes(),
            "video_relpath": str(ep.attrs["video_relpath"]), "name": Path(ep.path).name}


def _run_job(job: Any, shipped: dict[str, Any] | None) -> Any:
    """A cluster task: one part's rows (on the worker). A shipped episode and its video are
    written to a temporary folder of this task's own, removed when the part is done."""
    from dataclasses import replace

    from estimators.parts import run_part

    if shipped is None:
        return run_part(job)
    with tempfile.TemporaryDirectory(prefix="gripforce-shipped-") as td:
        return run_part(replace(job, episode=_materialise(shipped, Path(td))))


def _materialise(files: dict[str, Any], root: Path) -> str:
    """Write a shipped episode and its video under ``root``, at their relative place, and
    return the episode's path there."""
    rel = Path(files["video_relpath"])
    ups = sum(1 for part in rel.parts if part == "..")
    ep_dir = root.joinpath(*(["e"] * ups))
    video = (ep_dir / rel).resolve()
    if not str(video).startswith(str(root.resolve())):
        raise UsageError(f"shipped video path {rel} leaves its folder")
    video.parent.mkdir(parents=True, exist_ok=True)
    ep_dir.mkdir(parents=True, exist_ok=True)
    video.write_bytes(files["video"])
    ep_path = ep_dir / files["name"]
    ep_path.write_bytes(files["episode"])
    return str(ep_path)


def connect(address_option: str | None, *, ship_videos: bool = False) -> Cluster | None:
    """The cluster named by ``--cluster`` or ``GRIPFORCE_CLUSTER``, connected; None when
    neither names one (``--ship-videos`` without a cluster is refused)."""
    addr = resolve_address(address_option)
    if addr is None:
        if ship_videos:
            raise UsageError(f"--ship-videos needs --cluster ADDRESS (or {ENV})")
        return None
    return Cluster(addr, ship_videos=ship_videos)
