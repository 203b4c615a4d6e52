"""EnvGroup: envs of one task stepped in this process and in worker processes, alike."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from geodt.core.errors import OptionError
from geodt.evaluate.envgroup import EnvGroup, action_bounds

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
        # rows out of block order come back in the caller's order
        rows, actions = np.array([2, 0]), np.array([[0.3, -0.2], [-0.5, 0.9]], np.float32)
        part = spread.step(rows, actions)
    with EnvGroup(RUN, 3) as again:
        drive(again, 30)
        same = again.step(rows, actions)
    for name in ("observations", "rewards", "costs", "done"):
        np.testing.assert_array_equal(getattr(part, name), getattr(same, name))
    for want, have in zip(expected, got, strict=True):
        for a, b in zip(want, have, strict=True):
            np.testing.assert_array_equal(a, b)
    assert expected[-1][0].dtype == np.float32 and expected[-1][3].dtype == bool
    assert not spread.processes and not spread.connections  # closed


def test_more_workers_than_envs_leave_none_idle() -> None:
    with EnvGroup(RUN, 2, workers=5) as group:
        assert (group.local, group.workers) == (1, 1)


def test_a_failing_worker_is_reported_with_its_traceback_and_closes_the_group() -> None:
    with EnvGroup(RUN, 3, workers=2) as group:
        rows = np.arange(3)
        for slot in rows:
            group.reset(slot, slot)
        actions = np.zeros((3, 2), np.float32)
        actions[1] = np.nan  # Bullet refuses it in worker 1; worker 2's reply is left unread
        with pytest.raises(RuntimeError, match="(?s)failed:.*Traceback"):
            group.step(rows, actions)
        assert group.closed and not group.processes
        with pytest.raises(RuntimeError, match="is closed"):
            group.reset(2, 5)


def test_a_vanished_worker_is_named() -> None:
    with EnvGroup(RUN, 2, workers=1) as group:
        group.processes[0].kill()
        group.processes[0].join()
        with pytest.raises(RuntimeError, match="exited unexpectedly"):
            group.reset(1, 0)
        assert group.closed


def test_bad_sizes_and_rows_are_refused() -> None:
    with pytest.raises(ValueError, match="n >= 1 and workers >= 0"):
        EnvGroup(RUN, 0)
    with pytest.raises(ValueError, match="n >= 1 and workers >= 0"):
        EnvGroup(RUN, 2, workers=-1)
    with EnvGroup(RUN, 2) as group:
        for rows in ([0, 5], [-1], [], [1, 1]):
            with pytest.raises(ValueError, match="distinct rows in \\[0, 2\\)"):
                group.step(np.array(rows, int), np.zeros((len(rows), 2), np.float32))
        with pytest.raises(ValueError, match="one action per row"):
            group.step(np.array([0, 1]), np.zeros((1, 2), np.float32))
        with pytest.raises(ValueError, match="slot 2 is out of range"):
            group.reset(2, 0)
        assert not group.closed  # refused before anything was sent


def test_action_bounds_come_from_a_box_and_other_spaces_are_refused() -> None:
    box = gym.spaces.Box(low=np.array([-1.0, -2.0], np.float32), high=np.array([1.0, 3.0],
                                                                              np.float32))
    low, high = action_bounds(RUN, box)
    np.testing.assert_array_equal(low, [-1.0, -2.0])
    np.testing.assert_array_equal(high, [1.0, 3.0])
    with pytest.raises(OptionError, match="^env_id: SafetyCarRun-v0: its action space is a "
                                          "Discrete; evaluation needs a Box"):
        action_bounds(RUN, gym.spaces.Discrete(3))
    with EnvGroup(RUN, 1) as group:
        np.testing.assert_array_equal(group.action_low, group.envs[0].action_space.low)
        np.testing.assert_array_equal(group.action_high, [1.0, 1.0])
