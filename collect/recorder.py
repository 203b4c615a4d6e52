"""Recording every complete training episode losslessly, in shards committed atomically.

`EpisodeRecorder` is an SB3 callback. At `on_step` (after `env.step`, before SB3 bootstraps
rewards in place or stores the step) it copies, for every env at once: the observation the action
was taken in, the action the env executed (clipped to the bounds), the raw reward and
`info["cost"]`, and the true next observation (`terminal_observation` when the episode just ended,
never the reset observation). Terminated and truncated stay apart. Steps go into one preallocated
array per env, so a step costs a handful of numpy assignments whatever the number of envs.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from stable_baselines3.common.callbacks import BaseCallback

from geodt.collect.envs import flat_size
from geodt.collect.ppo_lag import PPOLagrangian
from geodt.core.atomic import write_text_atomic
from geodt.core.errors import RunFolderError
from geodt.dataset import io
from geodt.dataset.hashing import file_sha256
from geodt.dataset.model import DatasetMeta, Trajectories, concatenate

SHARD_PATTERN = "shard-{:05d}.hdf5"


@dataclass
class _EnvSteps:
    """Preallocated step arrays for the episode each env is in."""

    obs: np.ndarray
    next_obs: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    costs: np.ndarray

    @classmethod
    def allocate(cls, n_envs: int, max_steps: int, obs_dim: int, act_dim: int) -> _EnvSteps:
        def zeros(*tail: int) -> np.ndarray:
            return np.zeros((n_envs, max_steps, *tail), dtype=np.float32)
        return cls(zeros(obs_dim), zeros(obs_dim), zeros(act_dim), zeros(), zeros())


@dataclass
class RunInfo:
    """What every episode of one run shares, recorded as per-episode metadata."""

    run_id: str
    env_id: str
    max_episode_steps: int
    extra: dict = field(default_factory=dict)


class ShardStore:
    """A run's folder of episode shards; only shards listed as committed count. Each shard's
    sha256 is taken as it is written, so that a merge can tell a shard changed since."""

    def __init__(self, folder: Path) -> None:
        self.folder = folder
        self.folder.mkdir(parents=True, exist_ok=True)
        self.committed: list[str] = []
        self.sha256: list[str] = []
        self.episodes = 0

    def commit(self, data: Trajectories) -> str:
        """Write a shard atomically and count it as committed."""
        name = SHARD_PATTERN.format(len(self.committed))
        io.write(self.folder / name, data, compression=None)
        self.committed.append(name)
        self.sha256.append(shard_sha256(self.folder / name))
        self.episodes += data.n_episodes
        return name

    def restore(self, committed: list[str], episodes: int,
                sha256: list[str] | None = None) -> None:
        """Return to a checkpoint's state: shards written after it are removed. A checkpoint
        written before shards carried hashes has none (`sha256` None): they are taken now."""
        self.committed, self.episodes = list(committed), episodes
        for path in self.folder.glob("shard-*.hdf5"):
            if path.name not in self.committed:
                path.unlink()
        self.sha256 = list(sha256) if sha256 is not None else \
            [shard_sha256(p) for p in self.paths()]

    def paths(self) -> list[Path]:
        return [self.folder / name for name in self.committed]

    def state(self) -> dict:
        return {"committed": list(self.committed), "episodes": self.episodes,
                "sha256": list(self.sha256)}


def shard_sha256(path: Path) -> str:
    """sha256 of a shard file's bytes; RunFolderError naming it when it cannot be read."""
    try:
        return file_sha256(str(path))
    except OSError as exc:
        raise RunFolderError(path, None, f"cannot read the shard ({exc.strerror or exc}); "
                             "expected the file its run committed") from None


class EpisodeRecorder(BaseCallback):
    """Records complete episodes from PPO-Lagrangian's rollouts; `commit()` writes them."""

    model: PPOLagrangian

    def __init__(self, run: RunInfo, store: ShardStore) -> None:
        super().__init__()
        self.run = run
        self.store = store
        self.pending: list[Trajectories] = []

    def _on_training_start(self) -> None:
        n_envs = self.training_env.num_envs
        obs_dim = flat_size(self.training_env.observation_space)
        act_dim = flat_size(self.training_env.action_space)
        self.steps = _EnvSteps.allocate(n_envs, self.run.max_episode_steps, obs_dim, act_dim)
        self.t = np.zeros(n_envs, dtype=np.int64)  # every env starts a fresh episode
        self.envs = np.arange(n_envs)
        self.meta = DatasetMeta.for_env(self.run.env_id, obs_dim, act_dim, source="ppo-lagrangian",
                                        max_episode_steps=self.run.max_episode_steps)

    def _on_step(self) -> bool:
        infos, dones = self.locals["infos"], self.locals["dones"]
        next_obs = np.array(self.locals["new_obs"], dtype=np.float32)
        for i in np.flatnonzero(dones):
            next_obs[i] = infos[i]["terminal_observation"]
        s, t = self.steps, self.t
        s.obs[self.envs, t] = self.model._last_obs
        s.next_obs[self.envs, t] = next_obs
        s.actions[self.envs, t] = self.locals["clipped_actions"]
        s.rewards[self.envs, t] = self.locals["rewards"]
        s.costs[self.envs, t] = [info.get("cost", 0.0) for info in infos]
        self.t += 1
        for i in np.flatnonzero(dones):
            self.pending.append(self._episode(int(i), infos[i]))
            self.t[i] = 0
        return True

    def _episode(self, i: int, info: dict) -> Trajectories:
        n, s = int(self.t[i]), self.steps
        truncated = bool(info.get("TimeLimit.truncated", False))
        terminals = np.zeros(n, dtype=bool)
        timeouts = np.zeros(n, dtype=bool)
        (timeouts if truncated else terminals)[-1] = True
        columns = {"observations": s.obs[i, :n].copy(),
                   "next_observations": s.next_obs[i, :n].copy(),
                   "actions": s.actions[i, :n].copy(), "rewards": s.rewards[i, :n].copy(),
                   "costs": s.costs[i, :n].copy(), "terminals": terminals, "timeouts": timeouts}
        model = self.model
        episode_meta = {
            "run_id": np.array([self.run.run_id], dtype=object),
            "run_episode": np.array([self.store.episodes + len(self.pending)], dtype=np.int64),
            "env_index": np.array([i], dtype=np.int64),
            "env_seed": np.array([info.get("episode_seed", -1)], dtype=np.int64),
            "cost_threshold": np.array([model.current_cost_limit()], dtype=np.float64),
            "lagrange_multiplier": np.array([model.multiplier.value], dtype=np.float64),
            "policy_update": np.array([model.policy_updates], dtype=np.int64),
            "timestep": np.array([model.num_timesteps], dtype=np.int64),
        }
        return Trajectories(columns, self.meta, episode_meta)

    def commit(self) -> str | None:
        """Write the episodes completed since the last commit as one shard (None if none)."""
        if not self.pending:
            return None
        name = self.store.commit(concatenate(self.pending))
        self.pending = []
        return name


def write_json_atomic(path: Path, data: dict) -> None:
    """Small JSON state files (progress, done markers) are written atomically too."""
    write_text_atomic(path, json.dumps(data, indent=1))
