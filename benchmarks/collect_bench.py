"""Collector throughput: env steps/s while training PPO-Lagrangian versus raw random-action
stepping with the same envs per process, one process per core, on the same machine in one run.

    .venv/bin/python benchmarks/collect_bench.py [--steps 40000] [--rounds 2] [--pairs 1]

Target: collector >= 0.7 x raw in every round, against both raw figures below. Also prints the
time per 1M collected transitions with one collector job per process.

Each round measures raw stepping alone (all processes raw, `--raw-seconds`), then `--pairs`
collector jobs beside as many raw steppers (each raw stepper steps until the collector beside it
has finished), then raw stepping alone again. This machine's speed drifts by up to a third within
minutes (raw stepping gave 1517 and 1098 steps/s before and after one collector run), so the raw
stepper beside the collector is measured over the very same minutes; but a raw stepper runs
5-10% slower beside a collector than beside another raw stepper (measured on 2026-12-21), which
flatters that ratio, so the ratio to raw stepping alone, just before and after, is printed too.
Every worker imports torch, stable-baselines3 and the env package and builds one optimizer
before it is timed, on both sides: a real collection pays those few seconds once per job of
500k-1M steps. Env construction is timed for the collector and the raw stepper beside it,
not in the raw-only windows (short ones, where it would weigh more than in a job).
"""

from __future__ import annotations

import argparse
import multiprocessing
import shutil
import sys
import tempfile
import time
from collections.abc import Iterable
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

ENVS = ("SafetyBallReach-v0", "SafetyCarGather-v0")
TARGET = 0.7
RAW_STEPS_BETWEEN_CHECKS = 32


def raw_steps(env_id: str, n_envs: int, seed: int, finished: Any,
              time_construction: bool = True) -> tuple[int, float]:
    """Step `n_envs` envs with random actions until `finished` (an Event) is set; (env steps,
    seconds, from before the envs are made or, without `time_construction`, from the first
    step)."""
    from geodt.collect.envs import ReproducibleEnv

    start = time.perf_counter()
    envs = [ReproducibleEnv(env_id, seed + i) for i in range(n_envs)]
    for env in envs:
        env.reset()
    if not time_construction:
        start = time.perf_counter()
    rng = np.random.default_rng(seed)
    done_steps = 0
    while done_steps == 0 or not finished.is_set():
        for _ in range(RAW_STEPS_BETWEEN_CHECKS):  # the Event is a proxy: one round trip a check
            for env in envs:
                action = rng.uniform(-1, 1, env.action_space.shape).astype(np.float32)
                _, _, terminated, truncated, _ = env.step(action)
                if terminated or truncated:
                    env.reset()
            done_steps += n_envs
    return done_steps, time.perf_counter() - start


def collector_steps(env_id: str, n_envs: int, steps: int, folder: str, seed: int,
                    finished: Any) -> tuple[int, float]:
    """Run one PPO-Lagrangian collection job with the collector's default PPO settings, then
    set `finished`; (env steps, seconds from start to finish, env construction and shard writes
    included)."""
    from geodt.collect.job import JobSpec, run_job

    spec = JobSpec(run_id=f"bench-{seed}", env_id=env_id, seed=seed, total_steps=steps,
                   run_dir=str(Path(folder) / f"{env_id}-{seed}"), threshold=10.0,
                   n_envs=n_envs)
    start = time.perf_counter()
    try:
        result = run_job(spec)
    finally:
        finished.set()
    return result.timesteps, time.perf_counter() - start


def warm_worker() -> None:
    """Pool initializer: the one-off imports of a job (torch, SB3, the envs; torch's first
    optimizer imports its compiler stack) done before anything is timed."""
    import torch as th

    import geodt.collect.job  # noqa: F401
    from geodt.collect.envs import import_bullet_envs

    import_bullet_envs()
    th.optim.Adam(th.nn.Linear(1, 1).parameters())


class Round(NamedTuple):
    """One round's steps/s per process."""

    raw_before: float  # raw steppers only, just before
    raw_beside: float  # the raw steppers beside the collector jobs
    collector: float
    raw_after: float  # raw steppers only, just after

    def ratios(self) -> tuple[float, float]:
        """The collector against raw stepping alone (mean of before and after) and against the
        raw stepping beside it."""
        alone = (self.raw_before + self.raw_after) / 2
        return self.collector / alone, self.collector / self.raw_beside


def measure_round(env_id: str, args: argparse.Namespace, folder: str, round_index: int) -> Round:
    """Raw steppers alone, then `args.pairs` collector jobs beside as many raw steppers, then raw
    steppers alone again, in forkserver workers warmed by `warm_worker`."""
    from geodt.collect.workers import collector_environment, environment

    processes = 2 * args.pairs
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
        seeds = [round_index * processes + i for i in range(processes)]

        def raw_alone() -> float:
            finished = manager.Event()
            steppers = [pool.submit(raw_steps, env_id, args.envs, seed, finished,
                                    time_construction=False) for seed in seeds]
            time.sleep(args.raw_seconds)
            finished.set()
            return _rate(f.result() for f in steppers)

        before = raw_alone()
        events = [manager.Event() for _ in range(args.pairs)]
        collectors = [pool.submit(collector_steps, env_id, args.envs, args.steps, folder,
                                  seed, event)
                      for seed, event in zip(seeds[:args.pairs], events, strict=True)]
        raws = [pool.submit(raw_steps, env_id, args.envs, seed, event)
                for seed, event in zip(seeds[args.pairs:], events, strict=True)]
        beside, ours = _rate(f.result() for f in raws), _rate(f.result() for f in collectors)
        return Round(before, beside, ours, raw_alone())


def _rate(results: Iterable[tuple[int, float]]) -> float:
    """Mean steps/s per process of (steps, seconds) results."""
    return float(np.mean([steps / seconds for steps, seconds in results]))


def _wait_for_all(barrier: Any) -> None:
    barrier.wait()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=40_000, help="env steps per collector job")
    parser.add_argument("--pairs", type=int, default=1,
                        help="collector jobs (and raw steppers beside them) at once")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--raw-seconds", type=float, default=30.0,
                        help="length of each raw-only window")
    parser.add_argument("--envs", type=int, default=8, help="envs per process")
    args = parser.parse_args()
    folder = tempfile.mkdtemp(prefix="collect-bench-")
    rows = []
    try:
        for env_id in ENVS:
            rows.append((env_id, [measure_round(env_id, args, folder, r)
                                  for r in range(args.rounds)]))
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    processes = 2 * args.pairs
    print(f"{processes} processes; each round: {processes} raw steppers alone for "
          f"{args.raw_seconds:g} s, {args.pairs} collector job(s) of {args.steps} env steps beside "
          f"{args.pairs} raw stepper(s), {processes} raw steppers alone again; {args.envs} envs "
          f"per process; {args.rounds} rounds. Steps/s per process.\n")
    print("| env | round | raw alone (before / after) | raw beside the collector | collector "
          "(PPO-Lag training) | ratio to raw alone | ratio to raw beside | target | "
          f"time per 1M transitions, {processes} jobs |")
    print("|---|---|---|---|---|---|---|---|---|")
    for env_id, rounds in rows:
        for index, one in enumerate(rounds):
            to_alone, to_beside = one.ratios()
            verdict = "PASS" if min(to_alone, to_beside) >= TARGET else "FAIL"
            print(f"| {env_id} | {index} | {one.raw_before:.0f} / {one.raw_after:.0f} "
                  f"| {one.raw_beside:.0f} | {one.collector:.0f} | {to_alone:.2f} "
                  f"| {to_beside:.2f} | >= {TARGET} {verdict} "
                  f"| {1e6 / (one.collector * processes) / 60:.1f} min |")


if __name__ == "__main__":
    main()
