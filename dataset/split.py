"""Train/test splits: contiguous test blocks, never random frames (schema "gripforce.split" v2).

Neighbouring frames are near-duplicates, so a random frame split leaks. Two ways to split:

- ``by="block"`` (default, the paper): in each episode one contiguous test block of
  ``test_seconds`` (1499 frames for 25 s at 59.94 fps) placed uniformly at random (seeded)
  within the episode's valid span (first to last valid frame), and a guard gap of
  ``guard_seconds`` on both sides that belongs to neither set, so filters and neighbouring
  frames cannot carry information across. Train = the rest.
- ``by="episode"``: whole episodes held out (``test_episodes`` of them, chosen at random).

Coverage: a test block whose labels lie outside the range of the training labels asks a model
to extrapolate (a participant who squeezes hardest once, late, makes such a block). Each split
records, per test block, the share of its valid frames whose mean-force label lies outside
the training labels' range (all episodes' train frames pooled, as `rig train` pools them) and,
per sensor, the share above that sensor's training maximum (:func:`coverage`). Block placement
is seeded (``place="seeded"``, the default) or chosen to minimise the uncovered share
(``place="coverage"``, :func:`place_for_coverage`).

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
from dataclasses import dataclass, field, replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from dataset.errors import FormatError, UsageError
from dataset.jsonutil import read_json_file, write_new_text
from dataset.schema import check_schema

SCHEMA = "gripforce.split"
SCHEMA_VERSION = 2
#: Versions :meth:`Split.load` reads (v1 has no coverage; v2 adds it, nothing else changed).
READ_VERSIONS = (1, 2)
BY_CHOICES = ("block", "episode")
PLACE_CHOICES = ("seeded", "coverage")
#: `rig dataset split` warns when a test block has more than this share of uncovered frames.
COVERAGE_WARN_SHARE = 0.02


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
    #: Block placement with by="block": "seeded" (uniform, the default) or "coverage".
    place: str = "seeded"

    def __post_init__(self) -> None:
        if not self.test_seconds > 0:
            raise UsageError(f"--test-seconds must be > 0, got {self.test_seconds}")
        if not self.guard_seconds >= 0:
            raise UsageError(f"--guard-seconds must be >= 0, got {self.guard_seconds}")
        if self.by not in BY_CHOICES:
            raise UsageError(f"--by must be one of {', '.join(BY_CHOICES)}, got {self.by!r}")
        if self.place not in PLACE_CHOICES:
            raise UsageError(f"--place must be one of {', '.join(PLACE_CHOICES)}, got "
                             f"{self.place!r}")
        if self.place == "coverage" and self.by != "block":
            raise UsageError("--place coverage places test blocks: use it with --by block")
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
    #: Per test block (same order as ``test``): see :func:`coverage` (empty in v1 files).
    coverage: list[dict[str, Any]] = field(default_factory=list)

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
                    "coverage": e.coverage,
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
        if not isinstance(d, dict):
            raise FormatError(f"{p}: not a gripforce split; {hint}")
        check_schema(p, d.get("schema"), d.get("schema_version"), expected_name=SCHEMA,
                     supported_versions=READ_VERSIONS, what="split", key="key", hint=hint)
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
                    coverage=[dict(c) for c in e.get("coverage", [])],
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
    train, test, g, _ = _fixed_block(n_frames, block, guard, s)
    return train, test, g, n_pos


@dataclass(frozen=True)
class Labels:
    """The labels coverage looks at, of one episode: valid frames only (NaN elsewhere)."""

    mean: np.ndarray  # (F,) mean of both sensors
    sensors: np.ndarray  # (F, 2) left, right

    @classmethod
    def of(cls, ep: Any) -> Labels:
        ok = np.asarray(ep.valid, bool) & np.isfinite(ep.force_mean_N)
        mean = np.where(ok, ep.force_mean_N, np.nan)
        sensors = np.where(ok[:, None], ep.force_N, np.nan)
        return cls(mean=np.asarray(mean, float), sensors=np.asarray(sensors, float))


def _in_ranges(x: np.ndarray, ranges: list[tuple[int, int]]) -> np.ndarray:
    if not ranges:
        return x[:0]
    return np.concatenate([x[a:b] for a, b in ranges])


def training_extent(labels: list[Labels], trains: list[list[tuple[int, int]]]
                    ) -> tuple[float, float, np.ndarray]:
    """(min, max) of the pooled training mean-force labels and the per-sensor maxima (2,)."""
    m = np.concatenate([_in_ranges(lb.mean, tr) for lb, tr in zip(labels, trains, strict=True)])
    s = np.concatenate([_in_ranges(lb.sensors, tr).reshape(-1, 2)
                        for lb, tr in zip(labels, trains, strict=True)])
    m = m[np.isfinite(m)]
    if m.size == 0:
        return math.nan, math.nan, np.full(2, np.nan)
    with np.errstate(all="ignore"):
        smax = np.nanmax(s, axis=0) if s.size else np.full(2, np.nan)
    return float(m.min()), float(m.max()), np.asarray(smax, float)


def block_coverage(labels: Labels, block: tuple[int, int], lo: float, hi: float,
                   sensor_max: np.ndarray) -> dict[str, Any]:
    """Coverage of one test block against a training extent (pure).

    ``outside_share``: the share of the block's valid frames whose mean-force label lies
    outside ``[lo, hi]``; ``above_max_share``: per sensor (left, right), the share above that
    sensor's training maximum. Shares are of valid frames (0 when the block has none)."""
    a, b = block
    m = labels.mean[a:b]
    ok = np.isfinite(m)
    n = int(ok.sum())
    mv = m[ok]
    sv = labels.sensors[a:b][ok]
    if n == 0 or not math.isfinite(lo):
        outside = 0.0 if n == 0 else 1.0
        above = [0.0 if n == 0 else 1.0] * 2
    else:
        outside = float(np.mean((mv < lo) | (mv > hi)))
        above = [float(np.mean(sv[:, i] > sensor_max[i])) if np.isfinite(sensor_max[i])
                 else 1.0 for i in range(2)]
    return {
        "block": [int(a), int(b)],
        "n_valid": n,
        "outside_share": outside,
        "above_max_share": above,
        "train_range": [lo, hi],
        "train_sensor_max": [float(v) for v in sensor_max],
        "test_range": [float(mv.min()), float(mv.max())] if n else [None, None],
    }


def coverage(labels: list[Labels], trains: list[list[tuple[int, int]]],
             tests: list[list[tuple[int, int]]]) -> list[list[dict[str, Any]]]:
    """Per episode, per test block: :func:`block_coverage` against the pooled training labels
    of all episodes (the training set `rig train` fits on)."""
    lo, hi, smax = training_extent(labels, trains)
    return [[block_coverage(lb, blk, lo, hi, smax) for blk in te]
            for lb, te in zip(labels, tests, strict=True)]


def _block_score(labels: list[Labels], trains, tests) -> tuple[float, float]:
    cov = coverage(labels, trains, tests)
    shares = [c["outside_share"] for per in cov for c in per]
    return (max(shares, default=0.0), float(sum(shares)))


def place_for_coverage(labels: list[Labels], n_frames: list[int], spans: list[tuple[int, int]],
                       blocks: list[int], guards: list[int], starts: list[int],
                       step: int) -> list[int]:
    """Block starts that minimise the uncovered share (the worst block's, then the sum).

    Coordinate descent from the seeded ``starts``: each episode's block in turn is moved to
    the best of its positions (every ``step`` frames inside its span, plus its current one),
    the others held; ties keep the position nearest the seeded start. Stops when a sweep
    changes nothing (at most 5 sweeps). Uses labels only, never features."""
    cur = list(starts)

    def ranges(i: int, s: int):
        tr, te, _, _ = _fixed_block(n_frames[i], blocks[i], guards[i], s)
        return tr, te

    for _ in range(5):
        changed = False
        for i in range(len(cur)):
            lo, hi = spans[i]
            cands = sorted(set(range(lo, hi - blocks[i] + 1, max(step, 1))) | {cur[i]})
            best = None
            for s in cands:
                trs, tes = [], []
                for j in range(len(cur)):
                    tr, te = ranges(j, s if j == i else cur[j])
                    trs.append(tr)
                    tes.append(te)
                key = (*_block_score(labels, trs, tes), abs(s - starts[i]))
                if best is None or key < best[0]:
                    best = (key, s)
            if best[1] != cur[i]:
                cur[i] = best[1]
                changed = True
        if not changed:
            break
    return cur


def _fixed_block(n_frames: int, block: int, guard: int, s: int):
    """Train, test, guard ranges of a block starting at frame ``s`` (pure)."""
    test = [(s, s + block)]
    g = [r for r in ((max(0, s - guard), s), (s + block, min(n_frames, s + block + guard)))
         if r[1] > r[0]]
    train = [r for r in ((0, max(0, s - guard)), (min(n_frames, s + block + guard), n_frames))
             if r[1] > r[0]]
    return train, test, g, 1


def coverage_warnings(split: Split, warn_share: float = COVERAGE_WARN_SHARE) -> list[str]:
    """One line per test block whose uncovered share exceeds ``warn_share``."""
    out = []
    for e in split.episodes:
        for c in e.coverage:
            if c["outside_share"] > warn_share:
                a, b = c["block"]
                hi = c["train_range"][1]
                top = c["test_range"][1]
                out.append(
                    f"{e.path.name}: test block [{a}, {b}) has {100 * c['outside_share']:.1f} % of "
                    f"its frames outside the training labels' range "
                    f"{c['train_range'][0]:.2f}..{hi:.2f} (its own reaches {top:.2f}); models "
                    "must extrapolate there. Record a session that covers its range (rig record "
                    "--protocol builtin) or place the blocks with --place coverage")
    return out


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
    labels = [Labels.of(ep) for ep in eps]
    if config.by == "block":
        params["place"] = config.place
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
        if config.place == "coverage":
            out = _replace_for_coverage(out, eps, labels, config)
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
    cov = coverage(labels, [e.train for e in out], [e.test for e in out])
    out = [replace(e, coverage=c) for e, c in zip(out, cov, strict=True)]
    return Split(episodes=out, parameters=params,
                 created_utc=datetime.now(UTC).isoformat(timespec="seconds"))


def _replace_for_coverage(out: list[EpisodeSplit], eps: list[Any], labels: list[Labels],
                          config: SplitConfig) -> list[EpisodeSplit]:
    """Move the seeded blocks to the placement :func:`place_for_coverage` finds."""
    blocks = [e.test[0][1] - e.test[0][0] for e in out]
    guards = [int(math.ceil(config.guard_seconds * e.fps)) for e in out]
    spans = [_valid_span(ep.valid) for ep in eps]
    seeded = [e.test[0][0] for e in out]
    step = max(1, int(round(min(e.fps for e in out) / 4)))  # a quarter second
    new = place_for_coverage(labels, [e.n_frames for e in out], spans, blocks, guards,
                             seeded, step)
    res = []
    for e, s0, s, block, guard, span in zip(out, seeded, new, blocks, guards, spans,
                                            strict=True):
        train, test, g, _ = _fixed_block(e.n_frames, block, guard, s)
        reason = (
            f"one contiguous test block of {block} frames ({config.test_seconds:g} s at "
            f"{e.fps:.3f} fps) starting at frame {s}, placed to minimise the share of test "
            f"labels outside the training labels' range (--place coverage: every "
            f"{step}-frame position inside the valid span [{span[0]}, {span[1]}), ties nearest "
            f"the seeded start {s0}, seed {config.seed}); {guard} guard frames "
            f"({config.guard_seconds:g} s) on each side belong to neither set; train is the rest"
        )
        res.append(replace(e, train=train, test=test, guard=g, reason=reason))
    return res
