"""`make demo`: the main job end to end on the CPU, small enough for a few minutes.

1. Collect small datasets for two Car tasks (Run and Circle) with the PPO-Lagrangian collector,
   two cost thresholds each.
2. Validate them, convert one to Parquet, print their Table 4 statistics, split them.
3. Train a small GeoDT and a small CDT for a few hundred steps on both tasks together, and each
   on every task alone (the single-task references TSRS needs).
4. Evaluate every run in the real environments; run a small zero-shot budget sweep for the
   multi-task GeoDT and CDT.
5. Print the report (Table 1 style comparison, single-task tables, TSRS and ITBS, the budget
   sweeps of both methods on the same axes) and the paths of the plots.

Everything goes under `runs/demo/` (datasets under `runs/demo/data`, the data root of this demo);
a second run reuses every finished step: collected datasets, trained runs and evaluations.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import yaml

from evaluate.runner import EVAL_FILE, EVAL_FOLDER, SWEEP_FILE

DEMO_DIR = Path("runs/demo")
DATA_DIR = DEMO_DIR / "data"
MANIFEST = DEMO_DIR / "car.yaml"
TASKS = ("run", "circle")
THRESHOLDS = "10,40"
COLLECT_STEPS = 24_000
# The training sections of the demo manifest: Table 5's structure at a small width and few steps.
TRAINING = {
    "split": {"eval_fraction": 0.1, "seed": 0},
    "prompt": {"length": 10},
    "train": {"steps": 300, "batch_size": 64, "learning_rate": 5e-4, "warmup_steps": 50,
              "log_every": 50, "eval_every": 100, "checkpoint_every": 100},
}
SMALL_MODEL = ["--set", "model.embed_dim=64", "--set", "model.n_layers=2"]
MODELS = {
    "geodt": ["--set", "model.name=geodt", *SMALL_MODEL, "--set", "model.context=10",
              "--set", "model.n_heads=4"],
    "cdt": ["--set", "model.name=cdt", *SMALL_MODEL, "--set", "model.context=10",
            "--set", "model.n_heads=4"],
}
EVAL_ARGS = ["--episodes", "4", "--seed", "0", "--seed", "1", "--envs", "8"]
SWEEP_ARGS = ["--sweep-costs", "0:40:5", "--episodes", "2", "--seed", "0", "--envs", "10"]


def geodt(*args: str) -> None:
    """Run one `geodt` command as a user would, echoing it first."""
    print(f"\n$ geodt {' '.join(args)}", flush=True)
    subprocess.run([sys.executable, "-m", "cli", *args], check=True)


def dataset_files() -> dict[str, Path]:
    """The collected dataset of each demo task that the manifest records, if any."""
    if not MANIFEST.exists():
        return {}
    raw = yaml.safe_load(MANIFEST.read_text()) or {}
    return {entry["task"]: DATA_DIR / entry["path"] for entry in raw.get("datasets", [])
            if (DATA_DIR / entry["path"]).exists()}


def collect() -> dict[str, Path]:
    """Collect each task unless its dataset is already there."""
    have = dataset_files()
    for task in TASKS:
        if task in have:
            print(f"reusing {have[task]}")
            continue
        folder = DATA_DIR / "collect" / f"car-{task}"
        geodt("collect", "--robot", "car", "--task", task, "--thresholds", THRESHOLDS,
              "--steps", str(COLLECT_STEPS), "--envs", "4", "--jobs", "2",
              "--out", str(folder), "--manifest", str(MANIFEST),
              *(["--resume"] if folder.exists() else []))
    return dataset_files()


def curves(files: dict[str, Path]) -> list[Path]:
    """The collector's training curves of each dataset (cost, return, multiplier)."""
    plots = []
    for task, path in files.items():
        plot = DEMO_DIR / "plots" / f"collect-car-{task}.png"
        if not plot.exists():
            subprocess.run([sys.executable, "-m", "collect.curves", str(path), "--out",
                            str(plot)], check=True)
        plots.append(plot)
    return plots


def add_training_sections() -> None:
    """Give the collected manifest its split, prompt and train sections."""
    raw = yaml.safe_load(MANIFEST.read_text())
    if all(raw.get(key) == value for key, value in TRAINING.items()):
        return
    raw.update(TRAINING)
    tmp = MANIFEST.with_suffix(".tmp")
    tmp.write_text(yaml.safe_dump(raw, sort_keys=False))
    tmp.replace(MANIFEST)


def single_task_manifest(task: str) -> Path:
    """The demo manifest restricted to one task's dataset."""
    raw = yaml.safe_load(MANIFEST.read_text())
    raw["datasets"] = [entry for entry in raw["datasets"] if entry["task"] == task]
    path = DEMO_DIR / f"car-{task}.yaml"
    text = yaml.safe_dump(raw, sort_keys=False)
    if not path.exists() or path.read_text() != text:
        tmp = path.with_suffix(".tmp")
        tmp.write_text(text)
        tmp.replace(path)
    return path


def train(name: str, manifest: Path, label: str) -> Path:
    folder = DEMO_DIR / "train" / label
    resume = ["--resume"] if (folder / "last.pt").exists() else []
    if folder.exists() and not resume:
        shutil.rmtree(folder)  # a run stopped before its first checkpoint: nothing to keep
    geodt("train", "--manifest", str(manifest), *MODELS[name], "--out", str(folder), *resume)
    return folder


def evaluate(run: Path) -> None:
    result = run / EVAL_FOLDER / EVAL_FILE
    if result.exists():
        print(f"reusing {result}")
        return
    geodt("eval", str(run), *EVAL_ARGS)


def sweep(run: Path) -> list[Path]:
    """The budget sweep of a run (beside its eval.json, where `geodt report` finds it)."""
    if not (run / EVAL_FOLDER / SWEEP_FILE).exists():
        geodt("eval", str(run), *SWEEP_ARGS)
    return sorted((run / EVAL_FOLDER).glob("sweep-*.png"))


def main() -> None:
    started = time.perf_counter()
    os.environ["GEODT_DATA"] = str(DATA_DIR)
    files = collect()
    paths = [str(files[task]) for task in TASKS]
    geodt("dataset", "validate", *paths)
    parquet = files["run"].with_suffix(".parquet")
    if not parquet.exists():
        geodt("dataset", "convert", paths[0], str(parquet))
    geodt("dataset", "info", str(parquet))
    geodt("dataset", "stats", "--manifest", str(MANIFEST))
    geodt("dataset", "split", "--manifest", str(MANIFEST))
    add_training_sections()
    runs = [train(name, MANIFEST, name) for name in MODELS]
    for task in TASKS:
        alone = single_task_manifest(task)
        runs += [train(name, alone, f"{name}-{task}") for name in MODELS]
    for run in runs:
        evaluate(run)
    plots = [plot for run in runs[: len(MODELS)] for plot in sweep(run)]
    geodt("report", *map(str, runs), "--out", str(DEMO_DIR / "report"))
    plots += sorted((DEMO_DIR / "report").glob("*.png"))
    plots += curves(files)
    print("\nplots:")
    for plot in plots:
        print(f"  {plot}")
    print(f"\ndemo outputs are under {DEMO_DIR}/ ({time.perf_counter() - started:.0f} s)")


if __name__ == "__main__":
    main()
