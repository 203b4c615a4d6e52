"""Evaluation throughput: batched parallel rollouts versus one episode at a time.

    .venv/bin/python benchmarks/eval_bench.py [--episodes 20] [--envs 20] [--rounds 2]
        [--model geodt] [--task SafetyCarRun-v0] [--threads 2] [--env-workers W]

The same model (the paper's Table 5 configuration of `--model`, weights as initialized: speed does
not depend on them), the same task, the same 20 jobs, on the same machine in one run:

- batched: `evaluate.rollout.rollout(..., n_envs=20)`: 20 real envs step together and one batched
  forward per step serves all of them;
- one at a time: `n_envs=1`, one env and one batch-1 forward per step (how OSRL evaluates);
- with `--env-workers W > 0`, a third side: batched as above, with W of the envs' blocks stepped
  in worker processes (`evaluate.envgroup.EnvGroup`; the forward stays in this process).

Rounds alternate the sides so that background load hits both alike. Building the envs (~0.15 s
each: 20 for a batched side, 1 for the other) is timed apart from running the episodes (resets
included); both figures are printed. `geodt eval` builds a task's envs once for all its seeds and
targets (60 episodes by default), so the running figure is the one that rules there.

The data (two Car tasks, random-policy episodes, for the
prompts and state statistics) is the training benchmark's cached set. Target: batched >= 5x.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from train_bench import MANIFEST, ensure_data  # noqa: E402  (benchmarks/ is on sys.path)

MIN_SPEEDUP = 5.0
BASELINE = "one at a time"


def parse_args(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=20)
    parser.add_argument("--envs", type=int, default=20)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--model", default="geodt", choices=("geodt", "cdt", "pdt"))
    parser.add_argument("--task", default="SafetyCarRun-v0")
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--env-workers", type=int, default=0)
    return parser.parse_args(argv)


def modes(args: argparse.Namespace) -> list[tuple[str, int, int]]:
    """(label, envs stepped together, env worker processes) of each side."""
    from geodt.evaluate.envgroup import worker_count

    sides = [("batched", args.envs, 0)]
    workers = worker_count(args.envs, args.env_workers)
    if workers > 0:
        sides.append((f"batched, {workers} env workers", args.envs, workers))
    return [*sides, (BASELINE, 1, 0)]


def build(model_name: str):
    """Data, task and policy of the benchmark: Table 5 settings of the model."""
    from geodt.evaluate.rollout import Policy
    from geodt.train.data import MultiTaskData
    from geodt.train.models import build_model
    from geodt.train.trainer import load_config, model_settings, pick_device

    config = load_config(MANIFEST, [f"model.name={model_name}"])
    data = MultiTaskData(MANIFEST)
    model = build_model(model_name, model_settings(config, data))
    device = pick_device("auto")
    return (data, Policy(model.to(device), device), config.model.context, config.prompt.length,
            device)


def timed_rollout(policy, data, task, jobs, n_envs: int, workers: int, context: int,
                  prompt: int) -> tuple[float, float]:
    """(seconds to build the envs, seconds to run the jobs on them)."""
    from geodt.evaluate.rollout import make_envs, rollout

    start = time.perf_counter()
    with make_envs(task.entry.env_id, n_envs, workers) as envs:
        built = time.perf_counter()
        rollout(policy, data, task, jobs, n_envs, context, prompt, envs=envs)
        return built - start, time.perf_counter() - built


def main(argv: list[str]) -> None:
    args = parse_args(argv)
    import torch

    torch.set_num_threads(args.threads)
    print(f"data: {ensure_data()}", file=sys.stderr)
    from geodt.evaluate.rollout import Job, Target

    data, policy, context, prompt, device = build(args.model)
    [task] = [t for t in data.tasks if t.entry.env_id == args.task]
    jobs = [Job(Target(task.entry.reward_range[1], task.entry.kappa), 0, e)
            for e in range(args.episodes)]
    params = sum(p.numel() for p in policy.model.parameters())
    timings: dict[str, list[float]] = {label: [] for label, _, _ in modes(args)}
    building: dict[str, list[float]] = {label: [] for label, _, _ in modes(args)}
    load_before = os.getloadavg()
    for round_index in range(args.rounds):
        for label, n_envs, workers in modes(args):
            build_s, seconds = timed_rollout(policy, data, task, jobs, n_envs, workers, context,
                                             prompt)
            timings[label].append(seconds)
            building[label].append(build_s)
            print(f"round {round_index + 1} {label}: {build_s:.1f} s building envs, "
                  f"{seconds:.1f} s running", file=sys.stderr)
    report(args, timings, building, params, context, prompt, device, load_before)


def report(args: argparse.Namespace, timings: dict[str, list[float]],
           building: dict[str, list[float]], params: int, context: int, prompt: int, device,
           load_before: tuple[float, ...]) -> None:
    import torch

    print(f"- machine: nproc {os.cpu_count()}, {platform.processor() or platform.machine()}; "
          f"Python {platform.python_version()}, torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads, device {device}")
    print(f"- load average before: {load_before[0]:.2f}, after: {os.getloadavg()[0]:.2f}")
    print(f"- model: {args.model} (Table 5: context {context}, prompt {prompt}), "
          f"{params:,} parameters; task {args.task}; {args.episodes} episodes per side, "
          f"{args.rounds} alternating rounds")
    print()
    print("| mode | envs stepped together | env workers | seconds building envs | "
          "seconds running | episodes/s running | episodes/s incl. building |")
    print("|---|---|---|---|---|---|---|")
    rates, with_build = {}, {}
    for label, n_envs, workers in modes(args):
        run, build = timings[label], building[label]
        rates[label] = [args.episodes / s for s in run]
        with_build[label] = [args.episodes / (s + b) for s, b in zip(run, build, strict=True)]
        print(f"| {label} | {n_envs} | {workers} | {_join(build)} | {_join(run)} | "
              f"{statistics.mean(rates[label]):.2f} | "
              f"{statistics.mean(with_build[label]):.2f} |")
    print()
    for label, _, _ in modes(args)[:-1]:
        for name, values in (("running", rates), ("including env building", with_build)):
            speedup = statistics.mean(values[label]) / statistics.mean(values[BASELINE])
            per_round = ", ".join(f"{b / s:.2f}" for b, s in zip(values[label], values[BASELINE],
                                                                  strict=True))
            verdict = "PASS" if speedup >= MIN_SPEEDUP else "FAIL"
            print(f"- {label} / {BASELINE}, {name}: {speedup:.2f}x (per round: {per_round}); "
                  f"target >= {MIN_SPEEDUP:g}x: {verdict}")


def _join(values: list[float]) -> str:
    return ", ".join(f"{v:.1f}" for v in values)


if __name__ == "__main__":
    main(sys.argv[1:])
