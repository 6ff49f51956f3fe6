"""Grip protocols: the target force a participant is asked to follow during a session.

A protocol is a target trace (true time since the LED came on -> target force in newtons, the
mean of the two sensors) cut into named phases ("rest", "hold 8 N", "slow cycles", ...). It is
what an experimenter gives a participant so that a session covers its force range evenly: the
built-in protocol visits a fixed set of levels in every third of the session, so any 25 s
test block's range is also reached by the rest of the session (the frames a model trains on).

The same protocol serves both sides:

- ``rig record --protocol NAME|FILE.csv`` shows the target in the live view beside the
  participant's force and stores targets and phase changes as events;
- the virtual rig plays a participant who follows it (``rig simulate --protocol``, and the
  built-in synthetic sessions: :func:`rig.sim.profiles.protocol_profile`).

File format (CSV, header ``t_s,target_N,phase``): rows at increasing times; the target is
linearly interpolated between rows; a row's ``phase`` names the phase that starts there (an
empty cell continues the phase before). Write one with :meth:`GripProtocol.to_csv`.
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from dataset.errors import FormatError, UsageError

#: The built-in protocol's hold levels, newtons (rest is 0 N).
LEVELS_N: tuple[float, ...] = (2.0, 5.0, 8.0, 11.0, 14.0)
#: The built-in protocol's slow ramps sweep up to this force, a little above the top level, so
#: that the session's strongest grips are brief peaks reached in every third, not one hold.
SWEEP_N = 15.0
#: Names accepted by :func:`load_protocol` besides a CSV path.
BUILTIN_NAMES: tuple[str, ...] = ("builtin",)
#: Rate at which the built-in protocol's target is tabulated, Hz.
TABLE_RATE_HZ = 100.0
CSV_HEADER = ("t_s", "target_N", "phase")


@dataclass(frozen=True)
class Phase:
    """One named stretch of a protocol, ``[start_s, end_s)`` on the session clock."""

    name: str
    start_s: float
    end_s: float


class GripProtocol:
    """A target force trace with named phases (see the module docstring)."""

    def __init__(self, t_s: np.ndarray, target_N: np.ndarray, phases: list[Phase], *,
                 name: str = "custom") -> None:
        t = np.asarray(t_s, dtype=np.float64).ravel()
        f = np.asarray(target_N, dtype=np.float64).ravel()
        if t.size < 2 or f.shape != t.shape:
            raise ValueError("a protocol needs at least 2 (t_s, target_N) rows of equal length")
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(f))):
            raise ValueError("t_s and target_N must be finite")
        if not np.all(np.diff(t) > 0):
            raise ValueError("t_s must be strictly increasing")
        if np.any(f < 0):
            raise ValueError("target forces must be >= 0 N")
        if not phases:
            raise ValueError("a protocol needs at least one phase")
        self.t_s = t
        self.target_N = f
        self.phases = list(phases)
        self.name = name
        self._starts = np.array([p.start_s for p in self.phases])

    @property
    def duration_s(self) -> float:
        """Time of the last row, seconds."""
        return float(self.t_s[-1])

    @property
    def max_N(self) -> float:
        return float(self.target_N.max())

    def target(self, t_s: np.ndarray | float) -> np.ndarray:
        """Target force (N) at times ``t_s`` (held at the end values outside the table)."""
        return np.interp(np.asarray(t_s, dtype=np.float64), self.t_s, self.target_N)

    def phase_index(self, t_s: float) -> int:
        """Index of the phase running at ``t_s`` (the first before it starts, the last after)."""
        return max(0, int(np.searchsorted(self._starts, float(t_s), side="right")) - 1)

    def phase_at(self, t_s: float) -> Phase:
        return self.phases[self.phase_index(t_s)]

    def to_csv(self, path: str | Path) -> Path:
        """Write the protocol as CSV (``t_s,target_N,phase``); refuses to overwrite."""
        p = Path(path)
        if p.exists():
            raise UsageError(f"{p} already exists; choose another name or delete it")
        rows: list[tuple[str, str, str]] = []
        starts = {round(ph.start_s, 6): ph.name for ph in self.phases}
        # make sure every phase start is a row of its own
        t_all = np.unique(np.round(np.union1d(self.t_s, np.array(sorted(starts))), 6))
        f_all = self.target(t_all)
        for t, f in zip(t_all, f_all, strict=True):
            rows.append((f"{t:.6f}", f"{f:.4f}", starts.get(round(float(t), 6), "")))
        with p.open("x", newline="", encoding="utf-8") as fh:
            w = csv.writer(fh)
            w.writerow(CSV_HEADER)
            w.writerows(rows)
        return p

    @classmethod
    def from_csv(cls, path: str | Path) -> GripProtocol:
        """Read a protocol CSV; FormatError (one line, naming the file) if it is not one."""
        p = Path(path)
        if not p.is_file():
            raise UsageError(f"no such protocol file '{p}'. Give a CSV with the columns "
                             f"{','.join(CSV_HEADER)} or the name of a built-in protocol "
                             f"({', '.join(BUILTIN_NAMES)})")
        with p.open(newline="", encoding="utf-8") as fh:
            rows = [r for r in csv.reader(fh) if r]
        if not rows or [c.strip() for c in rows[0]][:3] != list(CSV_HEADER):
            got = ",".join(rows[0]) if rows else ""
            raise FormatError(f"'{p}' is not a grip protocol: the first line must be "
                              f"'{','.join(CSV_HEADER)}', got {got!r}")
        t, f, phases = [], [], []
        for i, r in enumerate(rows[1:], start=2):
            try:
                t.append(float(r[0]))
                f.append(float(r[1]))
            except (ValueError, IndexError) as e:
                raise FormatError(f"'{p}' line {i}: t_s and target_N must be numbers ({e})"
                                  ) from e
            name = r[2].strip() if len(r) > 2 else ""
            if name or not phases:
                phases.append([name or "protocol", t[-1]])
        if len(t) < 2:
            raise FormatError(f"'{p}': a protocol needs at least 2 rows after the header")
        ph = [Phase(n, s, phases[k + 1][1] if k + 1 < len(phases) else t[-1])
              for k, (n, s) in enumerate(phases)]
        try:
            return cls(np.array(t), np.array(f), ph, name=p.stem)
        except ValueError as e:
            raise FormatError(f"'{p}': {e}") from e


def _ramp(n: int) -> np.ndarray:
    """n points rising smoothly 0 -> 1 (raised cosine)."""
    return 0.5 - 0.5 * np.cos(np.linspace(0.0, math.pi, max(n, 2)))[:n]


def builtin_protocol(seed: int = 0, duration_s: float = 100.0, *,
                     levels_N: tuple[float, ...] = LEVELS_N,
                     sweep_N: float = SWEEP_N) -> GripProtocol:
    """The built-in protocol: in each third of the session, in a seeded order with seeded
    timing, a hold at every level of ``levels_N`` (ramp in, hold, ramp out, short rest), slow
    clench cycles (~0.5 Hz) and fast ones (~2 Hz) to several depths (the top level among them),
    a slow ramp up to ``sweep_N`` and back, and a rest. The session starts and ends at rest.

    Every third reaches every level, so a test block shorter than a third (25 s + guards in a
    100 s session) leaves at least one whole third, with all levels, to train on.
    """
    if not duration_s > 0:
        raise UsageError(f"duration_s must be > 0, got {duration_s!r}")
    levels = tuple(float(v) for v in levels_N)
    if not levels or min(levels) <= 0:
        raise UsageError(f"levels must be > 0 N, got {levels_N!r}")
    rng = np.random.default_rng([int(seed), 0x475250])
    top = max(levels)
    if not sweep_N >= top:
        raise UsageError(f"sweep_N must be >= the top level {top:g} N, got {sweep_N!r}")
    lead_s = min(1.0, duration_s / 20)
    tail_s = min(1.0, duration_s / 20)
    third_s = (duration_s - lead_s - tail_s) / 3.0
    # one third's items: (phase name, [(duration_s, shape fn of (n,) -> force)])
    pieces: list[tuple[str, np.ndarray]] = [("rest", np.zeros(int(lead_s * TABLE_RATE_HZ)))]
    for _ in range(3):
        items: list[list[tuple[str, float, object]]] = []
        for lv in levels:
            items.append([(f"ramp to {lv:g} N", rng.uniform(0.6, 1.0), ("up", lv)),
                          (f"hold {lv:g} N", rng.uniform(2.0, 2.8), ("flat", lv)),
                          (f"release from {lv:g} N", rng.uniform(0.6, 1.0), ("down", lv)),
                          ("rest", rng.uniform(0.4, 0.9), ("flat", 0.0))])
        slow_depths = rng.permutation([top, rng.choice([v for v in levels if v != top] or
                                                       [top])])
        items.append([("slow cycles", 2.0 / rng.uniform(0.4, 0.6),
                       ("cycles", tuple(float(d) for d in slow_depths)))])
        fast_depths = rng.permutation([top, *rng.choice(levels, size=3, replace=True)])
        items.append([("fast cycles", 4.0 / rng.uniform(1.6, 2.4),
                       ("cycles", tuple(float(d) for d in fast_depths)))])
        items.append([(f"ramp up to {sweep_N:g} N", rng.uniform(3.0, 4.0), ("up", sweep_N)),
                      (f"ramp down from {sweep_N:g} N", rng.uniform(3.0, 4.0),
                       ("down", sweep_N))])
        items.append([("rest", rng.uniform(1.5, 2.5), ("flat", 0.0))])
        order = rng.permutation(len(items))
        flat = [step for k in order for step in items[k]]
        scale = third_s / sum(d for _, d, _ in flat)
        for name, d, (kind, arg) in flat:
            n = max(int(round(d * scale * TABLE_RATE_HZ)), 2)
            if kind == "up":
                seg = arg * _ramp(n)
            elif kind == "down":
                seg = arg * _ramp(n)[::-1]
            elif kind == "flat":
                seg = np.full(n, float(arg))
            else:  # cycles: one raised-cosine clench per depth
                depths = arg
                edges = np.linspace(0, n, len(depths) + 1).astype(int)
                seg = np.zeros(n)
                for d_N, a, b in zip(depths, edges[:-1], edges[1:], strict=True):
                    ph = np.linspace(0.0, 2 * math.pi, b - a, endpoint=False)
                    seg[a:b] = d_N * (0.5 - 0.5 * np.cos(ph))
            pieces.append((name, seg))
    pieces.append(("rest", np.zeros(max(int(tail_s * TABLE_RATE_HZ), 2))))
    target = np.concatenate([s for _, s in pieces])
    t = np.arange(target.size) / TABLE_RATE_HZ
    t *= duration_s / t[-1]
    t[-1] = duration_s  # exactly
    phases: list[Phase] = []
    i = 0
    for name, seg in pieces:
        start = float(t[i])
        if phases and phases[-1].name == name == "rest":  # one rest, however long
            i += seg.size
            continue
        phases.append(Phase(name, start, 0.0))
        i += seg.size
    phases = [Phase(p.name, p.start_s, phases[k + 1].start_s if k + 1 < len(phases)
                    else duration_s) for k, p in enumerate(phases)]
    return GripProtocol(t, target, phases, name="builtin")


def load_protocol(spec: str, *, seed: int = 0, duration_s: float = 100.0) -> GripProtocol:
    """A protocol by name (``builtin``: :func:`builtin_protocol` for ``seed``/``duration_s``)
    or from a CSV file (see the module docstring)."""
    if spec in BUILTIN_NAMES:
        return builtin_protocol(seed, duration_s)
    if not spec.lower().endswith(".csv") and not Path(spec).exists():
        raise UsageError(f"unknown protocol {spec!r}: give a built-in name "
                         f"({', '.join(BUILTIN_NAMES)}) or a CSV file (t_s,target_N,phase)")
    return GripProtocol.from_csv(spec)


#: Interval of the ``protocol_target`` events a guided recording stores, seconds (MCU clock).
TARGET_EVENT_S = 0.1


class ProtocolGuide:
    """Follows a guided recording's MCU clock through a protocol (``rig record --protocol``).

    Time 0 is the first sample (the LED lights with it). :meth:`events` returns the events
    for the recording up to a time: ``protocol_phase`` at each phase start (its name, index,
    start, end and target) and ``protocol_target`` every :data:`TARGET_EVENT_S` (the target
    force), each with its MCU time; :meth:`status` what the live view shows."""

    def __init__(self, protocol: GripProtocol) -> None:
        self.protocol = protocol
        self._next_tick = 0
        self._next_phase = 0

    def header(self) -> dict:
        """The ``protocol`` event's detail: the protocol's name, length and phases."""
        p = self.protocol
        return {"name": p.name, "duration_s": round(p.duration_s, 6),
                "target_event_s": TARGET_EVENT_S,
                "phases": [[ph.name, round(ph.start_s, 6), round(ph.end_s, 6)]
                           for ph in p.phases]}

    def events(self, t_s: float) -> list[tuple[str, float, dict]]:
        """(kind, protocol time s, detail) of the events due up to ``t_s``, in time order."""
        out: list[tuple[str, float, dict]] = []
        p = self.protocol
        end = min(float(t_s), p.duration_s)
        while self._next_phase < len(p.phases) and p.phases[self._next_phase].start_s <= end:
            ph = p.phases[self._next_phase]
            out.append(("protocol_phase", ph.start_s, {
                "phase": ph.name, "index": self._next_phase, "start_s": round(ph.start_s, 6),
                "end_s": round(ph.end_s, 6),
                "target_N": round(float(p.target(ph.start_s)), 4)}))
            self._next_phase += 1
        while self._next_tick * TARGET_EVENT_S <= end + 1e-9:
            ts = self._next_tick * TARGET_EVENT_S
            out.append(("protocol_target", ts, {"target_N": round(float(p.target(ts)), 4)}))
            self._next_tick += 1
        out.sort(key=lambda e: e[1])
        return out

    def status(self, t_s: float) -> dict:
        """Target, phase, time left in it and the next phase's name at ``t_s`` (live view)."""
        p = self.protocol
        i = p.phase_index(t_s)
        ph = p.phases[i]
        done = t_s >= p.duration_s
        return {
            "target_N": float(p.target(t_s)),
            "phase": "done" if done else ph.name,
            "phase_left_s": max(0.0, ph.end_s - t_s),
            "next_phase": p.phases[i + 1].name if i + 1 < len(p.phases) and not done else None,
            "protocol_left_s": max(0.0, p.duration_s - t_s),
        }
