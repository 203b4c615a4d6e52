"""Parity of our FISOR with the authors' code (ZhengYinan-AIR/FISOR, JAX/Flax): one task, the
same steps, batch, seeds and evaluation.

Usage (the data root holds the dataset; docs/datasets.md makes it):

    GEODT_DATA=/path/to/data python benchmarks/parity_fisor.py --dataset car-run \\
        --steps 2000 --batch 256 --seeds 0 1 2 --episodes 5 --eval-seeds 0 1 2 --jobs 2

1. A manifest of the one dataset (`--manifest`'s entry `--dataset`, the default split) is
   written to `--out` (`parity_qlearning.write_manifest`).
2. Ours: `geodt train --set model.name=fisor` with `train_bench.FISOR_OVERRIDES` (dropout 0:
   the authors' critics and values have none; their actor has 0.1, ours then none), `--steps` at
   `--batch`, for each seed; `--set` adds overrides to ours alone (`model.dropout=0.1` gives
   every part of ours the actor's 0.1).
3. Theirs: `peer_fisor.py train` in the FISOR peer venv (`train_bench.ensure_fisor_peer`) on the
   same train-split transitions (raw states; FISOR's own `DSRLDataset` and `normalize_returns`
   with the task's reward range and time limit; h = +25 / -1), the same steps, batch and seeds.
   Its `update` takes two actor steps on the halves of the batch and gives its value networks
   the first 256 rows: at batch 256 those are the whole batch, as ours.
4. Both policies run in geodt's batched rollout (`evaluate.rollout`) on the same episode seeds
   at (r_max, kappa). Ours acts as geodt's FISOR does (16 candidates from a seeded generator,
   the least Qh); theirs through a `peer_fisor.py serve` process (FISOR's `eval_actions` per
   row, fresh noise at each call, its key seeded with the training seed), fed the raw
   observation (the rollout's normalized state, unscaled again).
5. Per seed: normalized reward and cost, averaged over the episodes; then mean and std over the
   training seeds. Parity holds for a metric when the two means differ by at most the larger of
   the two seed stds (a markdown table on stdout; everything in `--out`/parity.json).

Each training run is kept in `--out` (ours a run folder, theirs `fisor/seed=N/params.pickle`): a
rerun skips what is there, so an interrupted parity run resumes; `--out` records the training
settings (`settings.json`) and refuses a rerun with others.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import numpy as np  # noqa: E402
import parity_qlearning as parity  # noqa: E402
import train_bench  # noqa: E402
from peer_frames import read_array, write_array  # noqa: E402

PEER_SCRIPT = train_bench.PEER_FISOR_SCRIPT
SIDE = "fisor"  # the peer's key in the results and its folder in `--out`
TRAINING_SETTINGS = ("manifest", "dataset", "steps", "batch", "threads", "set")


def parse_args(argv: list[str]) -> argparse.Namespace:
    """The command line (module docstring)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=ROOT / "runs" / "parity-fisor")
    return parity.parse_common(parser, argv, steps=2000, episodes=5)


def our_overrides(args: argparse.Namespace, seed: int) -> list[str]:
    """Our run's settings: FISOR with `FISOR_OVERRIDES` and `--set`, the parity's steps."""
    return ["model.name=fisor", *train_bench.FISOR_OVERRIDES, *args.set,
            *parity.train_overrides(args, seed)]


def params_path(args: argparse.Namespace, seed: int) -> Path:
    return args.out / SIDE / f"seed={seed}" / "params.pickle"


def peer_command(args: argparse.Namespace, python: Path, spec: Path, task: Any,
                 seed: int) -> list[str] | None:
    """The authors' training for one seed, or None when its params are there."""
    out = params_path(args, seed)
    if out.is_file():
        return None
    r_min, r_max = task.entry.reward_range
    return [str(python), str(PEER_SCRIPT), "train", "--fisor", str(train_bench.FISOR_WORK),
            "--spec", str(spec), "--steps", str(args.steps), "--batch", str(args.batch),
            "--seed", str(seed), "--threads", str(args.threads), "--episode-len",
            str(task.horizon), "--reward-range", repr(float(r_min)), repr(float(r_max)),
            "--out", str(out)]


def train_all(args: argparse.Namespace, manifest: Path, python: Path, spec: Path,
              task: Any) -> None:
    """Every missing training run, `args.jobs` at a time, ours and the authors' interleaved."""
    work: list[parity.Work] = []
    for seed in args.seeds:
        ours = parity.our_command(args, manifest, seed, our_overrides(args, seed))
        work += parity.our_work(args, ours, seed)
        peer = peer_command(args, python, spec, task, seed)
        if peer is not None:
            work.append((peer, args.out / SIDE / f"seed={seed}.log", None))
    parity.run_work(args, work)


def served_policy(args: argparse.Namespace, python: Path):
    """(seed, task) -> a context holding the authors' policy of that seed as a rollout policy,
    served by a `peer_fisor.py serve` process (its stderr in `fisor/seed=N.serve.log`)."""

    @contextmanager
    def serve(seed: int, task: Any) -> Iterator[Any]:
        log_path = args.out / SIDE / f"seed={seed}.serve.log"
        command = [str(python), str(PEER_SCRIPT), "serve", "--fisor", str(train_bench.FISOR_WORK),
                   "--params", str(params_path(args, seed)), "--seed", str(seed),
                   "--threads", str(args.threads)]
        with log_path.open("w") as log:
            proc = subprocess.Popen(command, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                    stderr=log, env=train_bench.peer_env(args.threads), cwd=ROOT)

            def act(arrays: dict[str, np.ndarray]) -> np.ndarray:
                assert proc.stdin is not None and proc.stdout is not None
                write_array(proc.stdin, parity.raw_observations(arrays, task))
                actions = read_array(proc.stdout)
                if actions is None:
                    raise RuntimeError(f"the FISOR server ended (exit {proc.poll()}; see "
                                       f"{log_path})")
                return actions

            try:
                yield act
            finally:
                stop(proc)

    return serve


def stop(proc: subprocess.Popen) -> None:
    """End a server: close its stdin (its loop ends), wait, kill it if it hangs."""
    if proc.stdin is not None:
        proc.stdin.close()
    try:
        proc.wait(timeout=60)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def main(argv: list[str]) -> None:
    """Write the manifest and the peer spec, train what is missing, evaluate, report."""
    args = parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    parity.check_settings(args, TRAINING_SETTINGS)
    python, why = train_bench.ensure_fisor_peer()
    if python is None:
        raise SystemExit(f"the FISOR peer is not usable: {why}")
    manifest = parity.write_manifest(args)
    from geodt.dataset.manifest import load_manifest
    from geodt.train.config import resolve
    from geodt.train.data import MultiTaskData

    config = resolve(load_manifest(manifest).sections, our_overrides(args, args.seeds[0]))
    data = MultiTaskData.for_run(manifest, config)
    spec = train_bench.write_peer_spec(data, args.out / "peer_data.json")
    (args.out / SIDE).mkdir(exist_ok=True)
    train_all(args, manifest, python, spec, data.tasks[0])
    results = parity.evaluate_all(args, SIDE, served_policy(args, python))
    parity.report(args, results, {"ours": "geodt FISOR", SIDE: "FISOR (authors' code)"})


if __name__ == "__main__":
    os.environ.setdefault("WANDB_MODE", "disabled")
    main(sys.argv[1:])
