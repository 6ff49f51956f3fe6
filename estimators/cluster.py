"""Feature extraction on a Dask cluster (``--cluster ADDRESS`` or ``GRIPFORCE_CLUSTER``).

A lab's archive is many hours of video; feature extraction is what every later step pays
for. With a ``dask.distributed`` scheduler named, every part of every episode, or of every
plain video of ``rig predict`` (``estimators.parts.PartJob``), is one task: the workers
decode and extract, the client gets each part's rows back and writes the feature caches next
to the episodes, under a temporary name renamed when complete, as the local path does (a
plain video's rows go to its prediction, not to a cache). Both paths run the same per-part
code, so their rows are the same to the bit. A worker lost mid-run is the scheduler's to
handle: its tasks run again on another worker (a task is pure: its rows depend on the job
alone).

Where the videos are: by default every worker opens the episode (and its video) at the path
the client gives, so the files must be on storage every worker sees at the same path (a
shared or network file system). With ``ship_videos`` the client sends each episode file and
its video (or the plain video) to the workers instead; each task writes them to a temporary
folder of its own.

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
        sources: list[Any],
        params: Any,
        n_parts: int,
        progress: list[Callable[[int, int | None], None] | None],
        *,
        on_done: Callable[[int, list[Any]], None] | None = None,
        window: int | None = None,
    ) -> list[list[Any] | None]:
        """Every source's parts as tasks (a source: an episode, or a plain video as
        ``estimators.parts.VideoFrames``); per source the list of its parts' rows
        (``RawFeatures``), in frame order. ``progress[k](rows_done, n_frames)`` follows the
        tasks of source ``k`` as they finish. With ``on_done``, ``on_done(k, rows)`` is called
        as soon as source ``k``'s parts are all back and its rows are not kept (None in the
        list). Sources are planned and submitted in order, at most ``window`` of them in
        flight (default: enough to keep every worker thread busy, and one more), so the
        client and the workers hold the rows and the shipped videos of a few at a time."""
        from distributed import as_completed

        n = len(sources)
        if window is None:
            window = self.n_threads() // max(1, n_parts) + 2
        plans: list[list[Any]] = [[] for _ in sources]
        rows: list[list[Any] | None] = [None] * n
        left, done = [0] * n, [0] * n
        shipped: dict[int, Any] = {}
        retries: dict[tuple[int, int], int] = {}
        futures: dict[Any, tuple[int, int]] = {}
        pending = as_completed([], loop=self.client.loop)
        queued = iter(range(n))

        def submit(k: int, j: int) -> None:
            fut = self.client.submit(_run_job, plans[k][j], shipped.get(k), pure=False,
                                     key=f"gripforce-part-{_token()}-{k}-{j}")
            futures[fut] = (k, j)
            pending.add(fut)

        def submit_next() -> None:
            k = next(queued, None)
            if k is None:
                return
            plans[k] = _plan(sources[k], params, n_parts)
            rows[k], left[k] = [None] * len(plans[k]), len(plans[k])
            if self.ship_videos:
                shipped[k] = self._ship(sources[k])
            for j in range(len(plans[k])):
                submit(k, j)

        try:
            for _ in range(max(1, window)):
                submit_next()
            for fut in pending:
                k, j = futures[fut]
                if k in shipped and fut.status == "cancelled" and retries.get((k, j), 0) < 3:
                    # the shipped files were lost with the only worker that held them (the
                    # scheduler cannot recompute data it was given): send them again
                    retries[(k, j)] = retries.get((k, j), 0) + 1
                    if shipped[k].status != "finished":
                        shipped[k] = self._ship(sources[k])
                    submit(k, j)
                    continue
                part = _result(fut, plans[k][j], sources[k])
                fut.release()  # the worker may drop it now
                rows[k][j] = part  # type: ignore[index]
                done[k] += len(part)
                if progress[k] is not None:
                    progress[k](done[k], len(sources[k]))
                left[k] -= 1
                if left[k] == 0:
                    if k in shipped:
                        shipped.pop(k).release()
                    if on_done is not None:
                        on_done(k, rows[k])  # type: ignore[arg-type]
                        rows[k] = None
                    submit_next()
        finally:
            for fut in [*futures, *shipped.values()]:
                fut.release()
        return rows

    def _ship(self, source: Any) -> Any:
        """The source's files, scattered to the cluster (one future for the whole dict: a
        dict given to scatter would be scattered under its own keys, the same for every
        source)."""
        return self.client.scatter([_source_files(source)], hash=False)[0]


def _plan(source: Any, params: Any, n_parts: int) -> list[Any]:
    """The part jobs of a source, with its path as the workers see it (absolute)."""
    from estimators import parts as P

    where = str(Path(source.path).resolve())
    jobs = P.plan_parts(source, params, n_parts, path=where) if n_parts > 1 else None
    if jobs is None:  # one part (a short video, or no colour start before the cut)
        jobs = P.plan_parts(source, params, 1, path=where)
    return jobs


def _result(fut: Any, job: Any, source: Any) -> Any:
    """A finished task's rows, or a one-line error naming its frames and its source."""
    try:
        return fut.result()
    except Exception as exc:
        raise UsageError(
            f"feature extraction failed on the cluster in frames {(job.start, job.stop)} of "
            f"{source.path}: {type(exc).__name__}: {exc}"
        ) from exc


def _token() -> str:
    return os.urandom(4).hex()


def _source_files(src: Any) -> dict[str, Any]:
    """What a worker needs to open ``src`` without the client's file system: an episode file
    and its video, with the relative path between them; or a plain video alone."""
    if getattr(src, "grid", None) is not None:  # estimators.parts.VideoFrames
        return {"video": Path(src.path).read_bytes(), "name": Path(src.path).name}
    return {"episode": Path(src.path).read_bytes(), "video": Path(src.video_path).read_bytes(),
            "video_relpath": str(src.attrs["video_relpath"]), "name": Path(src.path).name}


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
    return the episode's path there (a plain video: the video's path)."""
    if "episode" not in files:
        video = root / Path(files["name"]).name
        video.write_bytes(files["video"])
        return str(video)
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
