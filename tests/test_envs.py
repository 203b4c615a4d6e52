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


def test_the_env_clock_is_each_episode_s_simulated_time() -> None:
    """Reach moves an obstacle by the env module's clock: during each step it reads the
    simulated time before that step (steps x dt), back to 0 at every reset."""
    import bullet_safety_gym.envs.bases as bases

    from geodt.collect.envs import CLOCK, ReproducibleEnv

    env = ReproducibleEnv("SafetyBallReach-v0", seed=0)
    try:
        assert bases.time is CLOCK
        for _ in range(2):
            env.reset()
            assert CLOCK.time() == 0.0 and env.sim_time == 0.0
            for step in range(3):
                env.step(np.zeros(env.action_space.shape, dtype=np.float32))
                assert CLOCK.time() == pytest.approx(step * env.dt)
            assert env.sim_time == pytest.approx(3 * env.dt) and env.dt > 0
    finally:
        env.close()


def test_an_env_is_its_seed_whatever_the_global_random_state_before_it() -> None:
    """Reach draws from the global `random` and `np.random` as it is built: the seed is put
    there before `gym.make`, so the state left by earlier work changes nothing."""
    import random

    from geodt.collect.envs import ReproducibleEnv

    episodes = []
    for earlier in (1, 2):
        random.seed(earlier)
        np.random.seed(earlier)
        env = ReproducibleEnv("SafetyBallReach-v0", seed=0)
        try:
            seen = []
            for _ in range(2):
                seen.append(env.reset()[0])
                seen += [env.step(np.zeros(env.action_space.shape, dtype=np.float32))[0]
                         for _ in range(10)]
        finally:
            env.close()
        episodes.append(np.array(seen))
    assert np.array_equal(episodes[0], episodes[1])


def test_a_reseeded_env_draws_its_episode_seeds_from_that_seed_alone() -> None:
    from geodt.collect.envs import SEED_BOUND, ReproducibleEnv

    env = ReproducibleEnv("SafetyBallRun-v0", seed=0)
    try:
        env.reset()
        env.reseed(5)
        draws = np.random.default_rng(5)
        for _ in range(2):
            assert env.reset()[1]["episode_seed"] == int(draws.integers(SEED_BOUND))
    finally:
        env.close()
