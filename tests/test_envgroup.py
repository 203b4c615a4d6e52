"""EnvGroup: envs of one task stepped in this process and in worker processes, alike."""

from __future__ import annotations

import numpy as np
import pytest

from train.envgroup import EnvGroup

RUN = "SafetyCarRun-v0"


def drive(group: EnvGroup, steps: int) -> list[tuple[np.ndarray, ...]]:
    """Reset every env with its own seed, then step them all with observation-dependent actions
    (a row mixed up anywhere changes everything after it); every step's results."""
    rows = np.arange(group.n)
    obs = np.stack([group.reset(slot, 100 + slot) for slot in rows])
    seen = [(obs,)]
    for _ in range(steps):
        result = group.step(rows, np.tanh(obs[:, :2] * 3.0).astype(np.float32))
        obs = result.observations
        seen.append((result.observations, result.rewards, result.costs, result.done))
    return seen


def test_workers_step_the_same_envs_the_same_way() -> None:
    with EnvGroup(RUN, 3) as alone:
        expected = drive(alone, 30)
        assert alone.workers == 0 and alone.local == 3
    with EnvGroup(RUN, 3, workers=2) as spread:
        assert spread.workers == 2 and spread.local == 1
        assert [list(b) for b in spread.blocks] == [[1], [2]]
        got = drive(spread, 30)
        # a subset of rows, out of the workers' block order, keeps the caller's order
        rows = np.array([2, 0])
        part = spread.step(rows, np.zeros((2, 2), np.float32))
        assert part.observations.shape == (2, expected[0][0].shape[1])
    for want, have in zip(expected, got, strict=True):
        for a, b in zip(want, have, strict=True):
            np.testing.assert_array_equal(a, b)
    assert expected[-1][0].dtype == np.float32 and expected[-1][3].dtype == bool
    assert not spread.processes and not spread.connections  # closed


def test_more_workers_than_envs_leave_none_idle() -> None:
    with EnvGroup(RUN, 2, workers=5) as group:
        assert (group.local, group.workers) == (1, 1)


def test_a_failing_worker_is_reported_with_its_traceback() -> None:
    with EnvGroup(RUN, 2, workers=1) as group:
        with pytest.raises(RuntimeError, match="(?s)failed:.*ValueError: expected non-negative"):
            group.reset(1, -1)  # a negative seed: numpy refuses it in the worker
        with pytest.raises(RuntimeError, match="exited unexpectedly"):
            group.reset(1, 0)  # the worker ended with its error
        np.testing.assert_array_equal(group.reset(0, 3), group.reset(0, 3))  # ours still run


def test_bad_sizes_are_refused() -> None:
    with pytest.raises(ValueError, match="n >= 1 and workers >= 0"):
        EnvGroup(RUN, 0)
    with pytest.raises(ValueError, match="n >= 1 and workers >= 0"):
        EnvGroup(RUN, 2, workers=-1)
