"""The env facts table matches the real environments, and recording is reproducible."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

from geodt.collect.envs import import_bullet_envs, real_std_streams
from geodt.collect.random_policy import record_random_episodes
from geodt.dataset.envs import TASK_FACTS, default_kappa, parse_env_id, task_facts


@pytest.mark.parametrize("facts", list(TASK_FACTS.values()), ids=lambda f: f.env_id)
def test_facts_match_real_env(facts) -> None:
    import_bullet_envs()
    with real_std_streams():
        env = gym.make(facts.env_id)
    try:
        assert env.observation_space.shape == (facts.obs_dim,)
        assert env.action_space.shape == (facts.act_dim,)
        assert env.spec.max_episode_steps == facts.max_episode_steps
    finally:
        env.close()


def test_parse_env_ids() -> None:
    assert parse_env_id("SafetyCarRun-v0") == ("car", "run")
    assert parse_env_id("OfflineBallGather-v0") == ("ball", "gather")
    assert parse_env_id("HalfCheetah-v4") is None
    assert task_facts("OfflineAntReach-v0").max_episode_steps == 1000
    assert (default_kappa("gather"), default_kappa("run")) == (1.0, 10.0)


def test_same_seed_gives_identical_episodes(ball_run) -> None:
    again = record_random_episodes("SafetyBallRun-v0", 3, seed=7)
    for name, column in ball_run.columns.items():
        assert np.array_equal(column, again.columns[name]), name
    other = record_random_episodes("SafetyBallRun-v0", 1, seed=8)
    assert not np.array_equal(other.columns["observations"][:100],
                              ball_run.columns["observations"][:100])


def test_recording_keeps_true_final_observation(ball_run) -> None:
    cols = ball_run.columns
    assert ball_run.n_episodes == 3 and list(ball_run.lengths) == [100, 100, 100]
    assert cols["timeouts"][[99, 199, 299]].all() and not cols["terminals"].any()
    # Inside an episode the next observation is the next step's; across the boundary it is not
    # the reset observation.
    assert np.array_equal(cols["next_observations"][:99], cols["observations"][1:100])
    assert not np.array_equal(cols["next_observations"][99], cols["observations"][100])
