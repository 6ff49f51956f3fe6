"""Train/test splits: contiguous test blocks, never random frames (schema "gripforce.split" v1).

Neighbouring frames are near-duplicates, so a random frame split leaks. Two ways to split:

- ``by="block"`` (default, the paper): in each episode one contiguous test block of
  ``test_seconds`` (1499 frames for 25 s at 59.94 fps) placed uniformly at random (seeded)
  within the episode's valid span (first to last valid frame), and a guard gap of
  ``guard_seconds`` on both sides that belongs to neither set, so filters and neighbouring
  frames cannot carry information across. Train = the rest.
- ``by="episode"``: whole episodes held out (``test_episodes`` of them, chosen at random).

The JSON records, per episode, its path (relative to the split file), ``content_sha256`` (see
dataset.episode), the frame ranges ``[start, stop)`` of train, test and guard, and the reason.
:meth:`Split.load` refuses ranges that cannot be right (outside the episode, train and test
overlapping or closer than the guard gap: :func:`check_ranges`) and, with ``verify=True``, a
split whose episodes changed.
Ranges are frame ranges only: consumers still apply each episode's ``valid`` mask.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from dataset.errors import FormatError, UsageError
from dataset.jsonutil import read_json_file, write_new_text

SCHEMA = "gripforce.split"
SCHEMA_VERSION = 1
BY_CHOICES = ("block", "episode")


@dataclass(frozen=True, kw_only=True)
class SplitConfig:
    """How to split."""

    #: Length of the test block per episode (s).
    test_seconds: float = 25.0
    #: Frames excluded from both sets on each side of a test block (s).
    guard_seconds: float = 1.0
    #: Seed for the block placement / episode choice.
    seed: int = 0
    #: "block" (a test block per episode) or "episode" (hold out whole episodes).
    by: str = "block"
    #: Episodes held out with by="episode" (None: a quarter, at least one).
    test_episodes: int | None = None

    def __post_init__(self) -> None:
        if not self.test_seconds > 0:
            raise UsageError(f"--test-seconds must be > 0, got {self.test_seconds}")
        if not self.guard_seconds >= 0:
            raise UsageError(f"--guard-seconds must be >= 0, got {self.guard_seconds}")
        if self.by not in BY_CHOICES:
            raise UsageError(f"--by must be one of {', '.join(BY_CHOICES)}, got {self.by!r}")
        if self.test_episodes is not None and self.test_episodes < 1:
            raise UsageError(f"--test-episodes must be >= 1, got {self.test_episodes}")


@dataclass(frozen=True, kw_only=True)
class EpisodeSplit:
    """One episode's part of a split."""

    path: Path  # absolute
    content_sha256: str
    n_frames: int
    fps: float
    train: list[tuple[int, int]]
    test: list[tuple[int, int]]
    guard: list[tuple[int, int]]
    reason: str

    def mask(self, which: str) -> np.ndarray:
        """(n_frames,) bool mask of the "train", "test" or "guard" ranges."""
        m = np.zeros(self.n_frames, bool)
        for a, b in getattr(self, which):
            m[a:b] = True
        return m


@dataclass(frozen=True, kw_only=True)
class Split:
    """A split file's content."""

    episodes: list[EpisodeSplit]
    parameters: dict[str, Any]
    created_utc: str = ""
    path: Path | None = None
    notes: list[str] = field(default_factory=list)

    def to_dict(self, base: Path) -> dict[str, Any]:
        return {
            "schema": SCHEMA,
            "schema_version": SCHEMA_VERSION,
            "created_utc": self.created_utc,
            "parameters": self.parameters,
            "notes": self.notes,
            "episodes": [
                {
                    "path": os.path.relpath(e.path, base),
                    "content_sha256": e.content_sha256,
                    "n_frames": e.n_frames,
                    "fps": e.fps,
                    "train": [list(r) for r in e.train],
                    "test": [list(r) for r in e.test],
                    "guard": [list(r) for r in e.guard],
                    "reason": e.reason,
                }
                for e in self.episodes
            ],
        }

    def save(self, path: str | os.PathLike[str], *, overwrite: bool = False) -> Path:
        p = Path(path)
        text = json.dumps(self.to_dict(p.resolve().parent), indent=2) + "\n"
        return write_new_text(p, text, overwrite=overwrite, hint="choose another name or delete it")

    @classmethod
    def load(cls, path: str | os.PathLike[str], verify: bool = True) -> Split:
        """Read a split; with ``verify`` each episode is opened and its content hash checked."""
        p = Path(path)
        hint = "give the split JSON made by rig dataset split"
        d = read_json_file(p, "split", hint)
        if not isinstance(d, dict) or d.get("schema") != SCHEMA:
            raise FormatError(f"{p}: not a gripforce split (schema {d.get('schema')!r}); {hint}"
                              if isinstance(d, dict) else f"{p}: not a gripforce split; {hint}")
        if d.get("schema_version") != SCHEMA_VERSION:
            raise FormatError(f"{p}: split schema_version {d.get('schema_version')!r} is not "
                              f"supported (this gripforce reads {SCHEMA_VERSION}); make a new "
                              "split with rig dataset split or update gripforce")
        base = p.resolve().parent
        eps = []
        try:
            for e in d["episodes"]:
                eps.append(EpisodeSplit(
                    path=(base / e["path"]).resolve(),
                    content_sha256=str(e["content_sha256"]),
                    n_frames=int(e["n_frames"]),
                    fps=float(e["fps"]),
                    train=[(int(a), int(b)) for a, b in e["train"]],
                    test=[(int(a), int(b)) for a, b in e["test"]],
                    guard=[(int(a), int(b)) for a, b in e.get("guard", [])],
                    reason=str(e.get("reason", "")),
                ))
        except (KeyError, TypeError, ValueError) as exc:
            raise FormatError(
                f"{p}: damaged split ({type(exc).__name__}: {exc}); make a new split with rig "
                "dataset split"
            ) from exc
        split = cls(episodes=eps, parameters=dict(d.get("parameters", {})),
                    created_utc=str(d.get("created_utc", "")), path=p,
                    notes=list(d.get("notes", [])))
        check_ranges(split)
        if verify:
            split.verify()
        return split

    def verify(self) -> None:
        """FormatError if an episode is missing or its content changed since the split."""
        from dataset.episode import Episode

        for e in self.episodes:
            if not e.path.is_file():
                raise FormatError(f"split episode {e.path} is missing; rebuild the split")
            ep = Episode.open(e.path)
            if ep.content_sha256 != e.content_sha256 or len(ep) != e.n_frames:
                raise FormatError(
                    f"episode {e.path} changed since the split was made (content sha256 "
                    f"{ep.content_sha256[:12]} != {e.content_sha256[:12]}); make a new split"
                )
            ep.verify_content()


def _ranges_gap(a: list[tuple[int, int]], b: list[tuple[int, int]]) -> int | None:
    """The fewest frames between a range of ``a`` and one of ``b`` (0 when they touch,
    negative when they overlap), None when either list is empty."""
    gaps = [max(b0 - a1, a0 - b1) for a0, a1 in a for b0, b1 in b]
    return min(gaps) if gaps else None


def check_ranges(split: Split) -> None:
    """FormatError unless every episode's ranges are possible: inside ``[0, n_frames)``,
    ``start < stop``, train and test disjoint, the guard ranges touching neither, and train
    and test at least the guard gap of the split's ``guard_seconds`` apart (what
    :func:`make_split` wrote; an edited split could otherwise train on its test frames)."""
    where = split.path if split.path is not None else "split"
    hint = "make a new split with rig dataset split"
    guard_s = split.parameters.get("guard_seconds", 0.0)
    guard_s = float(guard_s) if isinstance(guard_s, int | float) else 0.0
    for e in split.episodes:
        name = e.path.name
        for which in ("train", "test", "guard"):
            for a, b in getattr(e, which):
                if not 0 <= a < b <= e.n_frames:
                    raise FormatError(
                        f"{where}: {name}: {which} range [{a}, {b}) is not inside the episode's "
                        f"{e.n_frames} frames; {hint}"
                    )
        for x, y in (("train", "test"), ("guard", "train"), ("guard", "test")):
            gap = _ranges_gap(getattr(e, x), getattr(e, y))
            if gap is not None and gap < 0:
                n = int((e.mask(x) & e.mask(y)).sum())
                raise FormatError(
                    f"{where}: {name}: {n} frames are in both the {x} and the {y} ranges; {hint}"
                )
        need = int(math.ceil(guard_s * e.fps)) if e.fps > 0 else 0
        gap = _ranges_gap(e.train, e.test)
        if gap is not None and gap < need:
            raise FormatError(
                f"{where}: {name}: train and test ranges are {gap} frames apart, fewer than "
                f"the {need} guard frames of guard_seconds {guard_s:g}; {hint}"
            )


def _valid_span(valid: np.ndarray) -> tuple[int, int]:
    idx = np.flatnonzero(valid)
    if idx.size == 0:
        return 0, 0
    return int(idx[0]), int(idx[-1]) + 1


def block_ranges(
    n_frames: int, span: tuple[int, int], block: int, guard: int, rng: np.random.Generator
) -> tuple[list[tuple[int, int]], list[tuple[int, int]], list[tuple[int, int]], int]:
    """Place one test block of ``block`` frames uniformly inside ``span`` (pure).

    Returns (train, test, guard ranges, number of possible start positions).
    """
    lo, hi = span
    n_pos = hi - lo - block + 1
    if n_pos < 1:
        raise UsageError(
            f"the valid span has {hi - lo} frames, fewer than a test block of {block}: "
            "use a shorter --test-seconds or --by episode"
        )
    s = lo + int(rng.integers(0, n_pos))
    test = [(s, s + block)]
    g = [r for r in ((max(0, s - guard), s), (s + block, min(n_frames, s + block + guard)))
         if r[1] > r[0]]
    train = [r for r in ((0, max(0, s - guard)), (min(n_frames, s + block + guard), n_frames))
             if r[1] > r[0]]
    return train, test, g, n_pos


def make_split(episodes: list[str | os.PathLike[str]], config: SplitConfig) -> Split:
    """Choose the split for these episode files (see the module docstring)."""
    from dataset.episode import Episode

    if not episodes:
        raise UsageError("give at least one episode file")
    paths = [Path(p).resolve() for p in episodes]
    if len(set(paths)) != len(paths):
        raise UsageError("an episode file is listed twice")
    eps = [Episode.open(p) for p in paths]
    shas = [e.content_sha256 for e in eps]
    if len(set(shas)) != len(shas):
        raise UsageError("two of the episode files have identical content (copies?)")
    out: list[EpisodeSplit] = []
    params = {
        "test_seconds": config.test_seconds,
        "guard_seconds": config.guard_seconds,
        "seed": config.seed,
        "by": config.by,
    }
    if config.by == "block":
        for i, (p, ep) in enumerate(zip(paths, eps, strict=True)):
            rng = np.random.default_rng([config.seed, i])
            block = int(round(config.test_seconds * ep.fps))
            guard = int(math.ceil(config.guard_seconds * ep.fps))
            span = _valid_span(ep.valid)
            train, test, g, n_pos = block_ranges(len(ep), span, block, guard, rng)
            reason = (
                f"one contiguous test block of {block} frames ({config.test_seconds:g} s at "
                f"{ep.fps:.3f} fps) starting at frame {test[0][0]}, drawn uniformly (seed "
                f"{config.seed}, episode {i}) from {n_pos} positions inside the valid span "
                f"[{span[0]}, {span[1]}); {guard} guard frames ({config.guard_seconds:g} s) on "
                "each side belong to neither set; train is the rest"
            )
            out.append(EpisodeSplit(path=p, content_sha256=ep.content_sha256, n_frames=len(ep),
                                    fps=ep.fps, train=train, test=test, guard=g, reason=reason))
    else:
        n = len(eps)
        if n < 2:
            raise UsageError("--by episode needs at least two episodes (one to train on)")
        k = config.test_episodes if config.test_episodes is not None else max(1, round(n / 4))
        if k >= n:
            raise UsageError(f"--test-episodes {k} leaves no episode to train on ({n} given)")
        params["test_episodes"] = k
        rng = np.random.default_rng(config.seed)
        held = set(rng.choice(n, size=k, replace=False).tolist())
        for i, (p, ep) in enumerate(zip(paths, eps, strict=True)):
            whole = [(0, len(ep))]
            is_test = i in held
            reason = (
                f"whole episode {'held out for test' if is_test else 'used for training'}: "
                f"{k} of {n} episodes drawn at random (seed {config.seed})"
            )
            out.append(EpisodeSplit(
                path=p, content_sha256=ep.content_sha256, n_frames=len(ep), fps=ep.fps,
                train=[] if is_test else whole, test=whole if is_test else [], guard=[],
                reason=reason,
            ))
    return Split(episodes=out, parameters=params,
                 created_utc=datetime.now(UTC).isoformat(timespec="seconds"))
