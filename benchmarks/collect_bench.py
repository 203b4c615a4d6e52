"""Collector throughput: env steps/s while training PPO-Lagrangian versus raw random-action
stepping, with the same number of processes and envs, side by side in one run.

    .venv/bin/python benchmarks/collect_bench.py [--steps 40000] [--processes 2] [--envs 4]

Target: collector >= 0.7 x raw. Also prints the time per 1M collected transitions.

Raw stepping is measured just before and just after the collector, and the collector is
compared with their mean: this machine's speed drifts by up to a third within minutes, which
would otherwise move the ratio as much as anything the collector does. Every worker imports
torch, stable-baselines3 and the env package and builds one optimizer before it is timed, on
both sides: a real collection pays those few seconds once per job of 500k-1M steps, a
40k-step measurement would pay them every time. Env construction is still timed on both sides.
"""

from __future__ import annotations

import argparse
import multiprocessing
import shutil
import sys
import tempfile
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

ENVS = ("SafetyBallReach-v0", "SafetyCarGather-v0")
TARGET = 0.7


def raw_steps(env_id: str, n_envs: int, steps: int, seed: int) -> tuple[int, float]:
    """Step `n_envs` envs with random actions for `steps` env steps in total; (steps, seconds)."""
    from collect.envs import ReproducibleEnv

    start = time.perf_counter()  # env construction counts on both sides
    envs = [ReproducibleEnv(env_id, seed + i) for i in range(n_envs)]
    for env in envs:
        env.reset()
    rng = np.random.default_rng(seed)
    done_steps = 0
    while done_steps < steps:
        for env in envs:
            action = rng.uniform(-1, 1, env.action_space.shape).astype(np.float32)
            _, _, terminated, truncated, _ = env.step(action)
            if terminated or truncated:
                env.reset()
        done_steps += n_envs
    return done_steps, time.perf_counter() - start


def collector_steps(env_id: str, n_envs: int, steps: int, folder: str,
                    seed: int) -> tuple[int, float]:
    """Run one PPO-Lagrangian collection job with the collector's default PPO settings;
    (env steps, seconds from start to finish, env construction and shard writes included)."""
    from collect.job import JobSpec, run_job

    spec = JobSpec(run_id=f"bench-{seed}", env_id=env_id, seed=seed, total_steps=steps,
                   run_dir=str(Path(folder) / f"{env_id}-{seed}"), threshold=10.0,
                   n_envs=n_envs)
    start = time.perf_counter()
    result = run_job(spec)
    return result.timesteps, time.perf_counter() - start


def warm_worker() -> None:
    """Pool initializer: the one-off imports of a job (torch, SB3, the envs; torch's first
    optimizer imports its compiler stack) done before anything is timed."""
    import torch as th

    import collect.job  # noqa: F401
    from collect.envs import import_bullet_envs

    import_bullet_envs()
    th.optim.Adam(th.nn.Linear(1, 1).parameters())


def in_processes(fn: Callable[..., tuple[int, float]], processes: int) -> float:
    """Total steps/s of `processes` copies of `fn(seed=...)` run at once (forkserver workers,
    warmed by `warm_worker`)."""
    from collect.workers import collector_environment, environment

    context = multiprocessing.get_context("forkserver")
    # Both sides run in workers set up as the collector sets up its own (BLAS threads capped,
    # MKL left its choice unless MKL_CBWR is set).
    with environment(collector_environment(1)), \
            context.Manager() as manager, \
            ProcessPoolExecutor(max_workers=processes, mp_context=context,
                                initializer=warm_worker) as pool:
        # `processes` tasks that wait for each other: each one on its own worker, all warmed
        barrier = manager.Barrier(processes)
        list(pool.map(_wait_for_all, [barrier] * processes))
        start = time.perf_counter()
        futures = [pool.submit(fn, seed=seed) for seed in range(processes)]
        results = [f.result() for f in futures]
        wall = time.perf_counter() - start
    return sum(r[0] for r in results) / wall


def _wait_for_all(barrier: Any) -> None:
    barrier.wait()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=40_000, help="env steps per process")
    parser.add_argument("--processes", type=int, default=2)
    parser.add_argument("--envs", type=int, default=8, help="envs per process")
    args = parser.parse_args()
    folder = tempfile.mkdtemp(prefix="collect-bench-")
    rows = []
    try:
        for env_id in ENVS:
            raw = partial(raw_steps, env_id, args.envs, args.steps)
            before = in_processes(raw, args.processes)
            ours = in_processes(partial(collector_steps, env_id, args.envs, args.steps,
                                        folder=folder), args.processes)
            after = in_processes(raw, args.processes)
            rows.append((env_id, before, after, ours))
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    print(f"processes {args.processes}, envs per process {args.envs}, "
          f"{args.steps} env steps per process\n")
    print("| env | raw random steps/s (before / after) | collector steps/s (PPO-Lag training) "
          "| ratio to the raw mean | target | time per 1M transitions |")
    print("|---|---|---|---|---|---|")
    for env_id, before, after, ours in rows:
        ratio = ours / ((before + after) / 2)
        verdict = "PASS" if ratio >= TARGET else "FAIL"
        print(f"| {env_id} | {before:.0f} / {after:.0f} | {ours:.0f} | {ratio:.2f} "
              f"| >= {TARGET} {verdict} | {1e6 / ours / 60:.1f} min |")


if __name__ == "__main__":
    main()
