"""The default session profile (a participant following the built-in grip protocol) covers
its range: any 25 s test block's forces are reached by the rest of the session."""

from __future__ import annotations

import numpy as np
import pytest

from dataset.errors import UsageError
from rig.sim.profiles import (
    FollowerProfile,
    builtin_profile,
    named_profile,
    protocol_profile,
    random_profile,
)

FPS = 60000 / 1001


def worst_uncovered_share(mean_N: np.ndarray, block: int, guard: int, step: int = 15) -> float:
    """The largest share, over every block position, of a block's frames outside the range of
    the frames beyond its guards."""
    worst = 0.0
    for s in range(0, mean_N.size - block + 1, step):
        test = mean_N[s:s + block]
        rest = np.r_[mean_N[:max(0, s - guard)], mean_N[s + block + guard:]]
        out = (test > rest.max() + 1e-9) | (test < rest.min() - 1e-9)
        worst = max(worst, float(out.mean()))
    return worst


@pytest.mark.parametrize("seed", [1, 2, 3, 4])
def test_any_25s_block_is_covered_by_the_rest(seed: int) -> None:
    t = np.arange(0, 100, 1 / FPS)
    m = protocol_profile(seed, 100.0)(t).mean(axis=1)
    assert 13.5 < m.max() < 15.5 and m.min() == 0.0
    assert worst_uncovered_share(m, int(25 * FPS), 60) <= 0.02


def test_the_old_random_profile_is_kept_by_name() -> None:
    t = np.arange(0, 100, 0.01)
    np.testing.assert_array_equal(named_profile("random", 3)(t), random_profile(3)(t))
    np.testing.assert_array_equal(named_profile("protocol", 3)(t), builtin_profile(3)(t))
    with pytest.raises(UsageError, match="unknown profile"):
        named_profile("gentle")


def test_follower_lags_and_errs() -> None:
    from rig.grip_protocol import builtin_protocol

    p = builtin_protocol(0, 100.0)
    f = FollowerProfile(p, 0, lag_s=0.25, gain=0.9, wobble=0.0, tremor=0.0)
    t = np.arange(0, 100, 0.001)
    m = f(t).mean(axis=1)
    tgt = p.target(t)
    lags = np.arange(0, 600, 10)
    err = [np.mean((m[k:] - 0.9 * tgt[: t.size - k]) ** 2) for k in lags]
    assert 200 <= lags[int(np.argmin(err))] <= 400  # 0.25 s + the 0.08 s response
    hold = [ph for ph in p.phases if ph.name == "hold 14 N"][0]
    mid = (hold.start_s + hold.end_s) / 2
    assert m[int(mid * 1000)] == pytest.approx(0.9 * 14.0, rel=0.01)
