"""Train OSRL's own BCQ-L or CPQ on one task's train-split transitions; run in the peer venv.

Usage: `python peer_osrl_parity.py --algo bcql --spec SPEC.json --steps 5000 --batch 256
--seed 0 --episode-len 200 --cost-limit 10 --out policy.pt [--threads 1]`.

SPEC (written by `parity_qlearning.py`, as `train_bench.write_peer_spec` writes it) names the task's
HDF5 file and its train-split episodes as (start, length) rows. Their transitions are OSRL's
`TransitionDataset` columns: raw observations and next observations, actions, rewards times
`--reward-scale` (OSRL's BCQ-L config: 0.1), costs, and `done` = the DSRL `terminals`. Each step
draws `--batch` transitions uniformly with replacement (OSRL's sampler without its density
weights) and calls the trainer's `train_one_step`. The model is built by
`peer_osrl_qlearning.build` (OSRL's defaults, sizes as OSRL's configs give them).

At the end the policy is traced with TorchScript and saved to `--out` (through a temporary
name), so geodt's evaluation can run it without OSRL: for BCQ-L `obs -> actor(obs,
vae.decode(obs, z = 0))`, the latent at 0 being how geodt's BCQ-L acts (OSRL's `act` draws a
clipped latent each step); for CPQ the actor's deterministic action (tanh of its mean), as
OSRL's `act` and geodt's CPQ give it. Both sides are so evaluated the same way. Prints one JSON
line: the seconds of training and the last logged losses.

Nothing from geodt is imported here.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from typing import Any

import h5py
import numpy as np
from peer_osrl_qlearning import build
from peer_timing import setup_torch

COLUMNS = ("observations", "next_observations", "actions", "rewards", "costs", "terminals")


def parse_args(argv: list[str]) -> argparse.Namespace:
    """The command line (module docstring)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--algo", choices=("bcql", "cpq"), default="bcql")
    parser.add_argument("--spec", required=True)
    parser.add_argument("--steps", type=int, default=5000)
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--episode-len", type=int, default=200, help="the task's time limit")
    parser.add_argument("--cost-limit", type=float, default=10.0)
    parser.add_argument("--reward-scale", type=float, default=0.1)
    parser.add_argument("--samples", type=int, default=10, help="sample_action_num")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--out", required=True)
    return parser.parse_args(argv)


def read_transitions(spec_path: str, names: tuple[str, ...] = COLUMNS
                     ) -> tuple[dict[str, np.ndarray], int]:
    """The train-split rows of the spec's single file (the columns `names`), and the state
    dim."""
    with open(spec_path) as handle:
        spec = json.load(handle)
    (source,) = spec["files"]
    with h5py.File(source["path"], "r") as handle:
        columns = {name: handle[name][()] for name in names}
    rows = np.concatenate([np.arange(s, s + n) for s, n in source["episodes"]])
    return {name: column[rows] for name, column in columns.items()}, int(spec["state_dim"])


def model_args(args: argparse.Namespace, state_dim: int, act_dim: int) -> argparse.Namespace:
    """What `peer_osrl_qlearning.build` reads, with OSRL's sizes (the same for both)."""
    return argparse.Namespace(algo=args.algo, state_dim=state_dim, act_dim=act_dim,
                              actor_hidden=[256, 256], critic_hidden=[256, 256], vae_hidden=400,
                              samples=args.samples, cost_limit=args.cost_limit,
                              episode_len=args.episode_len)


def train(torch: Any, trainer: Any, data: dict[str, np.ndarray], args: argparse.Namespace,
          device: str) -> float:
    """`args.steps` calls of `train_one_step` on uniform draws; the seconds they took."""
    rng = np.random.default_rng(args.seed)
    tensors = {k: torch.as_tensor(v, dtype=torch.float32, device=device) for k, v in data.items()}
    tensors["rewards"] = tensors["rewards"] * args.reward_scale
    n = len(data["rewards"])
    start = time.perf_counter()
    for _ in range(args.steps):
        idx = torch.as_tensor(rng.integers(0, n, args.batch), device=device)
        trainer.train_one_step(*(tensors[k][idx] for k in COLUMNS))
    return time.perf_counter() - start


def deterministic_policy(torch: Any, model: Any, algo: str) -> Any:
    """The module `obs -> action` that evaluation runs (module docstring)."""

    class ZeroLatentPolicy(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.actor, self.vae = model.actor, model.vae

        def forward(self, obs: Any) -> Any:
            z = torch.zeros(obs.shape[0], self.vae.latent_dim, dtype=obs.dtype)
            return self.actor(obs, self.vae.decode(obs, z))

    class MeanActionPolicy(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.actor = model.actor

        def forward(self, obs: Any) -> Any:
            return self.actor(obs, True, False)[0]

    return (ZeroLatentPolicy() if algo == "bcql" else MeanActionPolicy()).eval()


def save_policy(torch: Any, model: Any, algo: str, state_dim: int, path: str) -> None:
    """Trace the evaluated policy and save it (a temporary name first)."""
    policy = deterministic_policy(torch, model, algo)
    with torch.no_grad():
        traced = torch.jit.trace(policy, torch.zeros(2, state_dim))
    partial = f"{path}.partial"
    traced.save(partial)
    os.replace(partial, path)


def main(argv: list[str]) -> None:
    """Read, train, save, print the JSON report."""
    args = parse_args(argv)
    from importlib.metadata import version

    torch, device = setup_torch(args)
    np.random.seed(args.seed)
    data, state_dim = read_transitions(args.spec)
    model, trainer = build(model_args(args, state_dim, data["actions"].shape[1]), device)
    model.train()
    seconds = train(torch, trainer, data, args, device)
    model.to("cpu")
    save_policy(torch, model, args.algo, state_dim, args.out)
    print(json.dumps({"seconds": seconds, "steps": args.steps, "batch": args.batch,
                      "transitions": len(data["rewards"]), "seed": args.seed, "algo": args.algo,
                      "torch": torch.__version__, "osrl": version("osrl-lib")}))


if __name__ == "__main__":
    main(sys.argv[1:])
