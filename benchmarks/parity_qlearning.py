"""Parity of our BCQ-L or CPQ with OSRL's: one task, the same settings, steps and evaluation.

Usage (the data root holds the dataset; docs/datasets.md makes it):

    GEODT_DATA=/path/to/data python benchmarks/parity_qlearning.py --algo bcql \\
        --dataset car-run --steps 5000 --batch 256 --seeds 0 1 2 --episodes 10 \\
        --eval-seeds 0 1 2 --jobs 2

1. A manifest of the one dataset (`--manifest`'s entry `--dataset`, the default split) is
   written to `--out`.
2. Ours: `geodt train --set model.name=ALGO` with OSRL's sizes (`train_bench.Q_SIZES`: hidden
   256 x 2, VAE 400, 10 samples, no dropout), `--steps` at `--batch`, for each seed; `--set`
   adds overrides to ours alone (e.g. `model.ood_gradient=false`, CPQ's penalty as OSRL's).
3. OSRL's: `peer_osrl_parity.py` in the peer venv (`train_bench.ensure_peer_venv`) trains
   `osrl.algorithms.BCQL` / `CPQ` with its trainer on the same train-split transitions (raw
   states, as OSRL trains; rewards x 0.1 as both do), the same steps, batch and seeds; the cost
   limit is the task's kappa over its time limit, as ours.
4. Both policies run in geodt's batched rollout (`evaluate.rollout`) on the same episode seeds at
   (r_max, kappa), acting as geodt's do: BCQ-L with the VAE latent at 0, CPQ with tanh of the
   actor's mean. OSRL's policy gets the raw observation (the rollout's normalized state, unscaled
   again).
5. Per seed: normalized reward and cost, averaged over the episodes; then mean and std over the
   training seeds. Parity holds for a metric when the two means differ by at most the larger of
   the two seed stds (printed as a markdown table; everything in `--out`/parity.json).

Each training run is kept in `--out` (ours a run folder, OSRL's a traced policy): a rerun
skips what is there, so an interrupted parity run resumes. `--out` records the settings its runs
were trained with (`settings.json`); a rerun with other training settings is refused.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from contextlib import AbstractContextManager, nullcontext
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import numpy as np  # noqa: E402
import train_bench  # noqa: E402

PEER_SCRIPT = ROOT / "benchmarks" / "peer_osrl_parity.py"
METRICS = ("normalized_reward", "normalized_cost")
# What the trained runs depend on: a folder trained with others cannot be resumed with these.
TRAINING_SETTINGS = ("algo", "manifest", "dataset", "steps", "batch", "threads", "set")
TRAIN_TIMEOUT_S = 4 * 3600


def parse_args(argv: list[str]) -> argparse.Namespace:
    """The command line (module docstring)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--algo", choices=sorted(train_bench.Q_MODELS), default="bcql")
    parser.add_argument("--out", type=Path, help="default runs/parity-ALGO")
    args = parse_common(parser, argv, steps=5000, episodes=10)
    args.out = args.out or ROOT / "runs" / f"parity-{args.algo}"
    return args


def parse_common(parser: argparse.ArgumentParser, argv: list[str], steps: int,
                 episodes: int) -> argparse.Namespace:
    """`argv` parsed with the options every parity run has added to `parser` (data, training,
    evaluation, parallelism); at least two distinct training seeds."""
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                        help="an override of our run alone (repeatable)")
    parser.add_argument("--manifest", type=Path, default=ROOT / "manifests" / "collected.yaml")
    parser.add_argument("--dataset", default="car-run")
    parser.add_argument("--steps", type=int, default=steps)
    parser.add_argument("--batch", type=int, default=256)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--episodes", type=int, default=episodes, help="per evaluation seed")
    parser.add_argument("--eval-seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--envs", type=int, default=10)
    parser.add_argument("--jobs", type=int, default=2, help="training runs at a time")
    parser.add_argument("--threads", type=int, default=1, help="threads per run, both sides")
    args = parser.parse_args(argv)
    if len(set(args.seeds)) < 2:
        parser.error("--seeds: give at least two training seeds (parity is judged against "
                     "their spread)")
    return args


def check_settings(args: argparse.Namespace, keys: Sequence[str] = TRAINING_SETTINGS) -> None:
    """Record the training settings (`keys` of `args`) in `--out`, or refuse ones that differ
    from those recorded there (its runs would be resumed as if they were the same)."""
    stamp = args.out / "settings.json"
    settings = {k: str(getattr(args, k)) for k in keys}
    if stamp.is_file():
        recorded = json.loads(stamp.read_text())
        changed = [k for k in keys if recorded.get(k) != settings[k]]
        if changed:
            raise SystemExit(f"{args.out}: trained with other {', '.join(changed)} "
                             f"({', '.join(f'{k}={recorded.get(k)}' for k in changed)}); "
                             "give another --out")
    else:
        stamp.write_text(json.dumps(settings, indent=1))


def write_manifest(args: argparse.Namespace) -> Path:
    """The manifest of the one dataset, in `args.out`."""
    from geodt.dataset.manifest import parse_manifest, read_manifest_text, save_manifest

    manifest = parse_manifest(read_manifest_text(args.manifest), args.manifest)
    entries = [e for e in manifest.datasets if e.id == args.dataset]
    if not entries:
        raise SystemExit(f"{args.manifest}: no pinned dataset {args.dataset!r}")
    manifest.datasets, manifest.pending, manifest.order = entries, [], [args.dataset]
    manifest.path = args.out / "manifest.yaml"
    save_manifest(manifest)
    return manifest.path


def our_overrides(args: argparse.Namespace, seed: int) -> list[str]:
    """Our run's settings: the model at OSRL's sizes, the parity's steps, batch and seed."""
    sizes = [f"model.{k}={v}" for k, v in train_bench.Q_SIZES.items()]
    return [f"model.name={args.algo}", *sizes, *args.set, *train_overrides(args, seed)]


def train_overrides(args: argparse.Namespace, seed: int) -> list[str]:
    """The parity's steps, batch and seed, one evaluation at the end, on the CPU."""
    return [f"train.steps={args.steps}", f"train.batch_size={args.batch}", f"train.seed={seed}",
            f"train.eval_every={args.steps}", f"train.checkpoint_every={max(1, args.steps // 5)}",
            f"train.log_every={max(1, args.steps // 20)}", "train.device=cpu"]


def our_command(args: argparse.Namespace, manifest: Path, seed: int,
                overrides: list[str] | None = None) -> list[str] | None:
    """`geodt train` for one seed with `overrides` (default `our_overrides`), or None when its
    last checkpoint is there."""
    folder = args.out / "ours" / f"seed={seed}"
    if (folder / "last.pt").is_file() and (folder / "parity.done").is_file():
        return None
    overrides = our_overrides(args, seed) if overrides is None else overrides
    sets = [a for o in overrides for a in ("--set", o)]
    return [sys.executable, "-m", "geodt", "train", "--manifest", str(manifest), *sets,
            "--out", str(folder), *(["--resume"] if (folder / "last.pt").is_file() else [])]


def peer_command(args: argparse.Namespace, python: Path, spec: Path, task: Any,
                 seed: int) -> list[str] | None:
    """The peer's training for one seed, or None when its policy is there."""
    out = args.out / "osrl" / f"seed={seed}" / "policy.pt"
    if out.is_file():
        return None
    out.parent.mkdir(parents=True, exist_ok=True)
    return [str(python), str(PEER_SCRIPT), "--algo", args.algo, "--spec", str(spec),
            "--steps", str(args.steps),
            "--batch", str(args.batch), "--seed", str(seed), "--threads", str(args.threads),
            "--episode-len", str(task.horizon), "--cost-limit", f"{task.entry.kappa:g}",
            "--samples", str(train_bench.Q_SIZES["samples"]), "--out", str(out)]


def run_logged(command: list[str], log: Path, env: dict[str, str]) -> None:
    """Run `command` with its output in `log`; SystemExit naming the log when it fails."""
    log.parent.mkdir(parents=True, exist_ok=True)
    with log.open("w") as handle:
        code = subprocess.run(command, stdout=handle, stderr=subprocess.STDOUT, env=env,
                              cwd=ROOT, timeout=TRAIN_TIMEOUT_S).returncode
    if code != 0:
        raise SystemExit(f"exit {code}: {' '.join(command[:4])} ... (see {log})")


Work = tuple[list[str], Path, Path | None]  # a command, its log, a file to write after it


def train_all(args: argparse.Namespace, manifest: Path, python: Path, spec: Path,
              task: Any) -> None:
    """Every missing training run, `args.jobs` at a time, ours and OSRL's interleaved."""
    work: list[Work] = []
    for seed in args.seeds:
        work += our_work(args, our_command(args, manifest, seed), seed)
        peer = peer_command(args, python, spec, task, seed)
        if peer is not None:
            work.append((peer, args.out / "osrl" / f"seed={seed}.log", None))
    run_work(args, work)


def our_work(args: argparse.Namespace, command: list[str] | None, seed: int) -> list[Work]:
    """Our run of `seed` as work (none where `command` is None): its log and its done mark."""
    if command is None:
        return []
    folder = args.out / "ours" / f"seed={seed}"
    return [(command, folder.with_name(f"seed={seed}.log"), folder / "parity.done")]


def run_work(args: argparse.Namespace, work: list[Work]) -> None:
    """Run the commands `args.jobs` at a time with `args.threads` threads each; each one's
    done mark is written after it succeeds."""
    env = train_bench.peer_env(args.threads)

    def run(item: Work) -> None:
        command, log, done = item
        run_logged(command, log, env)
        if done is not None:
            done.write_text("")

    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        list(pool.map(run, work))


def osrl_policy(path: Path, task: Any):
    """The traced OSRL policy as a rollout policy: the window's last normalized state is
    turned back into the raw observation OSRL trained on."""
    import torch

    module = torch.jit.load(str(path)).eval()

    def act(arrays: dict[str, np.ndarray]) -> np.ndarray:
        with torch.no_grad():
            return module(torch.as_tensor(raw_observations(arrays, task))).numpy()

    return act


def raw_observations(arrays: dict[str, np.ndarray], task: Any) -> np.ndarray:
    """The rollout window's last normalized states (B, d), unscaled again to the raw
    observations (B, obs_dim) that a peer trained on, float32."""
    raw = arrays["states"][:, -1, : task.obs_dim] * task.state_std + task.state_mean
    return raw.astype(np.float32)


def evaluate_policy(policy: Any, data: Any, task: Any, args: argparse.Namespace,
                    context: int) -> dict[str, Any]:
    """Episodes at (r_max, kappa) on the evaluation seeds; the mean normalized reward and cost."""
    from geodt.evaluate.rollout import rollout
    from geodt.evaluate.runner import episode_record, make_jobs, summarize, task_targets

    jobs = make_jobs(task_targets(task, None, None), args.eval_seeds, args.episodes)
    outcomes = rollout(policy, data, task, jobs, args.envs, context, 0)
    summary = summarize([episode_record(task, o) for o in outcomes])
    return {m: summary[m]["mean"] for m in METRICS}


PeerPolicy = Callable[[int, Any], AbstractContextManager[Any]]  # (seed, task) -> policy


def evaluate_all(args: argparse.Namespace, peer: str = "osrl",
                 peer_policy: PeerPolicy | None = None) -> dict[str, list[dict[str, Any]]]:
    """Every trained seed of both sides, evaluated the same way; `peer_policy(seed, task)`
    gives the peer's rollout policy (default: OSRL's traced policy of that seed)."""
    from geodt.evaluate.runner import load_run

    def traced(seed: int, task: Any) -> AbstractContextManager[Any]:
        return nullcontext(osrl_policy(args.out / "osrl" / f"seed={seed}" / "policy.pt", task))

    results: dict[str, list[dict[str, Any]]] = {"ours": [], peer: []}
    for seed in args.seeds:
        run = load_run(args.out / "ours" / f"seed={seed}", "last", device="cpu")
        task = run.data.tasks[0]
        results["ours"].append({"seed": seed, **evaluate_policy(run.policy, run.data, task, args,
                                                                run.context)})
        with (peer_policy or traced)(seed, task) as policy:
            results[peer].append({"seed": seed, **evaluate_policy(policy, run.data, task, args,
                                                                  run.context)})
    return results


def spread(rows: list[dict[str, Any]], metric: str) -> tuple[float, float]:
    """Mean and population std over the training seeds."""
    values = np.array([r[metric] for r in rows])
    return float(values.mean()), float(values.std())


def verdicts(results: dict[str, list[dict[str, Any]]], peer: str = "osrl") -> dict[str, bool]:
    """Per metric: the means differ by at most the larger seed std (ours against `peer`)."""
    out = {}
    for metric in METRICS:
        (a, sa), (b, sb) = spread(results["ours"], metric), spread(results[peer], metric)
        out[metric] = abs(a - b) <= max(sa, sb)
    return out


def table(results: dict[str, list[dict[str, Any]]], held: dict[str, bool],
          labels: dict[str, str]) -> str:
    """The markdown table: per side (`labels`: side -> row label), each seed and the mean +/-
    std of both metrics."""
    lines = ["| Side | " + " | ".join(f"seed {r['seed']}" for r in results["ours"])
             + " | Reward mean +/- std | Cost mean +/- std |",
             "|---|" + "---|" * (len(results["ours"]) + 2)]
    for side, label in labels.items():
        seeds = " | ".join(f"{r['normalized_reward']:.3f} / {r['normalized_cost']:.3f}"
                           for r in results[side])
        stats = " | ".join("{:.3f} +/- {:.3f}".format(*spread(results[side], m)) for m in METRICS)
        lines.append(f"| {label} | {seeds} | {stats} |")
    lines.append("")
    lines.append("Within the seed spread: " + ", ".join(
        f"{m.split('_')[1]} {'yes' if ok else 'no'}" for m, ok in held.items()))
    return "\n".join(lines)


def main(argv: list[str]) -> None:
    """Write the manifest and the peer spec, train what is missing, evaluate, report."""
    args = parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    check_settings(args)
    python, why = train_bench.ensure_peer_venv()
    why = why if python is None else train_bench.ensure_peer_h5py(python)
    if python is None or why:
        raise SystemExit(f"the OSRL peer venv is not usable: {why}")
    manifest = write_manifest(args)
    from geodt.dataset.manifest import load_manifest
    from geodt.train.config import resolve
    from geodt.train.data import MultiTaskData

    config = resolve(load_manifest(manifest).sections, our_overrides(args, args.seeds[0]))
    data = MultiTaskData.for_run(manifest, config)
    spec = train_bench.write_peer_spec(data, args.out / "peer_data.json")
    train_all(args, manifest, python, spec, data.tasks[0])
    name = train_bench.model_label(args.algo)
    report(args, evaluate_all(args), {"ours": f"geodt {name}", "osrl": f"OSRL {name}"})


def report(args: argparse.Namespace, results: dict[str, list[dict[str, Any]]],
           labels: dict[str, str]) -> None:
    """The verdicts; everything in `--out`/parity.json; the table on stdout. `labels`: ours,
    then the peer's side, each with its row label."""
    held = verdicts(results, list(labels)[1])
    record = {"settings": {k: str(v) if isinstance(v, Path) else v
                           for k, v in vars(args).items()},
              "results": results, "within_spread": held}
    (args.out / "parity.json").write_text(json.dumps(record, indent=1))
    print(table(results, held, labels))


if __name__ == "__main__":
    os.environ.setdefault("WANDB_MODE", "disabled")
    main(sys.argv[1:])
