"""Short datasets from real Bullet envs driven by uniformly random actions.

Used by `make demo` and by the tests, which need real episodes without training a policy.
"""

from __future__ import annotations

import numpy as np

from geodt.collect.envs import ReproducibleEnv
from geodt.dataset.model import DatasetMeta, Trajectories


def record_random_episodes(env_id: str, n_episodes: int, seed: int = 0,
                           constant_action: np.ndarray | None = None) -> Trajectories:
    """Run `n_episodes` complete episodes with uniform random actions and record every step.

    With `constant_action` the env is driven by that action instead (the zero action is the
    trivial safe policy the collector's returns are compared with)."""
    env = ReproducibleEnv(env_id, seed)
    low, high = env.action_box.low, env.action_box.high
    steps: dict[str, list] = {k: [] for k in ("obs", "next", "act", "rew", "cost", "term", "trunc")}
    reset_seeds = []
    try:
        for _ in range(n_episodes):
            obs, _ = env.reset()
            reset_seeds.append(env.episode_seed)
            done = False
            while not done:
                action = (env.rng.uniform(low, high) if constant_action is None
                          else constant_action).astype(np.float32)
                next_obs, reward, terminated, truncated, info = env.step(action)
                for key, value in zip(steps, (obs, next_obs, action, reward, info["cost"],
                                              terminated, truncated), strict=True):
                    steps[key].append(value)
                obs, done = next_obs, terminated or truncated
    finally:
        env.close()
    policy = "random" if constant_action is None else "constant"
    return _as_trajectories(env_id, steps, reset_seeds, seed, policy)


def _as_trajectories(env_id: str, steps: dict[str, list], reset_seeds: list[int],
                     seed: int, policy: str) -> Trajectories:
    columns = {
        "observations": np.asarray(steps["obs"], dtype=np.float32),
        "next_observations": np.asarray(steps["next"], dtype=np.float32),
        "actions": np.asarray(steps["act"], dtype=np.float32),
        "rewards": np.asarray(steps["rew"], dtype=np.float32),
        "costs": np.asarray(steps["cost"], dtype=np.float32),
        "terminals": np.asarray(steps["term"], dtype=bool),
        "timeouts": np.asarray(steps["trunc"], dtype=bool) & ~np.asarray(steps["term"], bool),
    }
    meta = DatasetMeta.for_env(env_id, columns["observations"].shape[1],
                               columns["actions"].shape[1], source="random-policy",
                               extra={"seed": seed})
    episode_meta = {
        "episode_index": np.arange(len(reset_seeds), dtype=np.int64),
        "env_seed": np.asarray(reset_seeds, dtype=np.int64),
        "policy": np.array([policy] * len(reset_seeds), dtype=object),
    }
    return Trajectories(columns, meta, episode_meta)
