"""Replay a collection run's latest policy: episodes with its action noise and with its mean.

    python -m geodt.collect.probe RUN_DIR... [--episodes 8] [--seed 0]

A RUN_DIR is one run of a sweep (`<sweep>/runs/limit-10-seed-0`). Its checkpoint's policy plays
`episodes` episodes in a fresh env twice: sampling its actions as the collector did (what the
dataset records) and taking the mean action. Each line gives return, cost, each of the env's
cost terms (`cost_*` in the step info: DroneRun's `cost_outside_bounds` and
`cost_velocity_violation`), episode length and the share of episodes that ended before the time
limit, all averaged over the episodes. The policy's action std is printed first. It tells
whether a run's cost comes from what its policy aims at or from its exploration noise.
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch as th

from geodt.collect.envs import ReproducibleEnv
from geodt.collect.job import JobSpec, build_model, load_checkpoint
from geodt.collect.ppo_lag import PPOLagrangian
from geodt.core.errors import RunFolderError


def load_run_policy(run_dir: Path) -> tuple[PPOLagrangian, JobSpec]:
    """The run's model with its checkpoint's policy, built as the run built it (one env);
    RunFolderError naming the file when the folder is not a run that has checkpointed."""
    for name in ("config.json", "checkpoint.pt"):
        if not (run_dir / name).is_file():
            raise RunFolderError(run_dir / name, None, "no such file; expected a run folder "
                                 "(<sweep>/runs/<run id>) that has written a checkpoint")
    spec = JobSpec.from_dict(json.loads((run_dir / "config.json").read_text()))
    one_env = replace(spec, n_envs=1, ppo=replace(spec.ppo, batch_size=spec.ppo.n_steps))
    model, envs = build_model(one_env)
    for env in envs:
        env.close()
    model.policy.load_state_dict(load_checkpoint(run_dir / "checkpoint.pt")["policy"])
    return model, spec


def play(model: PPOLagrangian, env: ReproducibleEnv, episodes: int,
         deterministic: bool) -> dict[str, float]:
    """Mean return, cost, cost terms, length and early-end share over `episodes` episodes (a
    cost term an episode never reported counts 0 there)."""
    played = []
    for _ in range(episodes):
        obs, _ = env.reset()
        episode: dict[str, float] = defaultdict(float)
        terminated = truncated = False
        while not (terminated or truncated):
            action, _ = model.predict(obs, deterministic=deterministic)
            obs, reward, terminated, truncated, info = env.step(action)
            episode["return"] += float(reward)
            episode["length"] += 1
            for key, value in info.items():
                if key == "cost" or key.startswith("cost_"):
                    episode[key] += float(value)
        episode["ended early"] = float(terminated and not truncated)
        played.append(episode)
    terms = sorted({key for episode in played for key in episode if key.startswith("cost_")})
    keys = ["return", "cost", *terms, "length", "ended early"]
    return {key: float(np.mean([episode.get(key, 0.0) for episode in played])) for key in keys}


def probe_run(run_dir: Path, episodes: int, seed: int) -> dict[str, dict[str, float]]:
    """`play` with the run's policy sampled ("sampled") and at its mean ("mean"), each in a
    fresh env seeded with `seed`; also the policy's action std ("std": one value per action)."""
    model, spec = load_run_policy(run_dir)
    result: dict[str, dict[str, float]] = {}
    for name, deterministic in (("sampled", False), ("mean", True)):
        env = ReproducibleEnv(spec.env_id, seed)
        model.set_random_seed(seed)
        result[name] = play(model, env, episodes, deterministic)
        env.close()
    std = th.exp(model.policy.log_std.detach()).tolist()
    result["std"] = {f"action {i}": value for i, value in enumerate(std)}
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path, help="run folders (<sweep>/runs/<run id>)")
    parser.add_argument("--episodes", type=int, default=8)
    parser.add_argument("--seed", type=int, default=0, help="the envs' and the sampling's seed")
    args = parser.parse_args()
    th.set_num_threads(1)
    for run in args.runs:
        try:
            result = probe_run(run, args.episodes, args.seed)
        except RunFolderError as error:
            raise SystemExit(f"error: {error.one_line()}") from None
        std = ", ".join(f"{v:.3f}" for v in result["std"].values())
        print(f"{run}  (action std {std})")
        for name in ("sampled", "mean"):
            shown = ", ".join(f"{k} {v:.1f}" for k, v in result[name].items())
            print(f"  {name}: {shown}")


if __name__ == "__main__":
    main()
