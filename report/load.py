"""Reading and checking the report's inputs: `eval.json` and `sweep.json` of `geodt eval`, and the
`gradients.csv` of training (App. B.2)."""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from geodt.core.errors import NotAFileError
from geodt.core.parsing import load_json
from geodt.dataset.envs import ROBOTS
from geodt.dataset.errors import CorruptFileError, MetadataError, MissingKeyError
from geodt.evaluate import metrics
from geodt.evaluate.runner import EVAL_FILE, EVAL_FOLDER, EVAL_SCHEMA, SWEEP_FILE, SWEEP_SCHEMA
from geodt.report.labels import method_label, method_labels
from geodt.train.diagnostics import GRADIENT_LOG, LAST_POINTS, average_last, read_gradient_log

# Tables 1 and 12-15 order tasks Run, Circle, Reach, Gather; dataset.envs.TASKS keeps Table 4's
# order (Circle first).
TABLE_TASKS = ("run", "circle", "reach", "gather")


@dataclass(frozen=True)
class TaskResult:
    """Normalized reward and cost (mean, population std over `episodes` episodes) on one task."""

    robot: str
    task: str
    reward: float
    reward_std: float
    cost: float
    cost_std: float
    episodes: int
    # (run key, reward mean, cost mean) of each run pooled here; the key is the run's training
    # seed ("seed=N"), or its eval file when it names none
    run_means: tuple[tuple[str, float, float], ...] = ()

    @property
    def safe(self) -> bool:
        return metrics.is_safe(self.cost)

    @property
    def seed_std(self) -> tuple[float, float] | None:
        """Population std over the pooled runs (training seeds) of their mean reward and cost;
        None for a single run."""
        return seed_spread([(reward, cost) for _, reward, cost in self.run_means])


def seed_spread(means: Sequence[tuple[float, float]]) -> tuple[float, float] | None:
    """Population std of per-run (reward, cost) means; None for fewer than two runs."""
    if len(means) < 2:
        return None
    reward, cost = np.asarray(means, np.float64).std(axis=0)
    return float(reward), float(cost)


@dataclass(frozen=True, eq=False)
class EvalRun:
    """One `eval.json`: the run's method and its results on the tasks it was trained on."""

    file: Path
    run: str
    model: str
    settings: dict[str, Any]
    train_seed: int | None
    tasks_trained: tuple[str, ...]
    results: tuple[TaskResult, ...]
    pooled_targets: bool = False

    @property
    def n(self) -> int:
        """Number of tasks trained jointly."""
        return len(self.tasks_trained)

    @property
    def label(self) -> str:
        return method_label(self.model, self.settings)

    @property
    def family(self) -> str:
        """The robot(s) of the run's tasks, e.g. "car" (or "car+ball" for a mixed run)."""
        robots = {t.robot for t in self.results}
        return "+".join(sorted(robots, key=ROBOTS.index)) or "?"


def eval_file(path: str | Path) -> Path:
    """`RUN_DIR/eval/eval.json`, or `path` itself when it names a .json file."""
    path = Path(path)
    return path if path.suffix == ".json" else path / EVAL_FOLDER / EVAL_FILE


Key = str | int  # an object key, or a list index


def _dotted(keys: Sequence[Key]) -> str | None:
    return ".".join(map(str, keys)) or None


def _field(file: Path, data: Any, keys: Sequence[Key], kind: type | tuple[type, ...]) -> Any:
    """The value at `keys` in `data`, of type `kind`; errors name the file and dotted key."""
    value = data
    for depth, key in enumerate(keys):
        _check_container(file, value, keys[:depth + 1])
        present = 0 <= key < len(value) if isinstance(key, int) else key in value
        if not present:
            raise MissingKeyError(file, _dotted(keys[:depth + 1]), "missing")
        value = value[key]
    kinds = kind if isinstance(kind, tuple) else (kind,)
    # JSON true/false load as bool, a subclass of int: not a number here.
    if not isinstance(value, kinds) or (isinstance(value, bool) and bool not in kinds):
        raise MetadataError(file, _dotted(keys), f"expected {_kind_name(kinds)}, got {value!r}")
    return value


def _check_container(file: Path, value: Any, keys: Sequence[Key]) -> None:
    """Refuse a `value` (at `keys[:-1]`) that cannot hold `keys[-1]`: an index needs a list, a
    key an object."""
    container = list if isinstance(keys[-1], int) else dict
    if not isinstance(value, container):
        raise MetadataError(file, _dotted(keys[:-1]), f"expected "
                            f"{_kind_name((container,))}, got {type(value).__name__}")


def _kind_name(kinds: tuple[type, ...]) -> str:
    names = {str: "a string", list: "a list", dict: "an object", int: "a number",
             float: "a number", bool: "true or false"}
    return " or ".join(dict.fromkeys(names.get(k, k.__name__) for k in kinds))


def _number(file: Path, data: Any, keys: Sequence[Key], finite: bool = True) -> float:
    value = float(_field(file, data, keys, (int, float)))
    if finite and not math.isfinite(value):
        raise MetadataError(file, _dotted(keys), f"expected a finite number, got {value}")
    return value


def _task_result(file: Path, data: dict[str, Any], name: str, run_key: str) -> TaskResult:
    robot = _field(file, data, ("tasks", name, "robot"), str)
    task = _field(file, data, ("tasks", name, "task"), str)
    if robot not in ROBOTS or task not in TABLE_TASKS:
        raise MetadataError(file, f"tasks.{name}", f"robot {robot!r} / task {task!r}; expected "
                            f"one of {', '.join(ROBOTS)} / {', '.join(TABLE_TASKS)}")
    reward, reward_std, cost, cost_std = (
        _number(file, data, ("tasks", name, key, part), finite=part == "mean")
        for key in ("normalized_reward", "normalized_cost") for part in ("mean", "std"))
    episodes = _field(file, data, ("tasks", name, "episodes"), list)
    if not episodes:
        raise MetadataError(file, f"tasks.{name}.episodes", "expected at least one episode")
    return TaskResult(robot, task, reward, reward_std, cost, cost_std, episodes=len(episodes),
                      run_means=((run_key, reward, cost),))


def _checked_header(file: Path, data: Any, schema: str) -> str:
    """Check a result document's object, schema and model; returns the model name."""
    if not isinstance(data, dict):
        raise MetadataError(file, None, f"expected a JSON object, got {type(data).__name__}")
    found = _field(file, data, ("schema",), str)
    if found != schema:
        raise MetadataError(file, "schema", f"{found!r}; expected {schema!r}")
    model = _field(file, data, ("model",), str)
    known = method_labels()
    if model not in known:
        raise MetadataError(file, "model", f"{model!r}; expected one of {', '.join(known)}")
    return model


def parse_eval(file: Path, data: Any) -> EvalRun:
    """Check a decoded `geodt-eval/1` document and keep what the report needs."""
    model = _checked_header(file, data, EVAL_SCHEMA)
    settings = _field(file, data, ("model_settings",), dict) if "model_settings" in data else {}
    trained = _field(file, data, ("tasks_trained",), list)
    if not trained or not all(isinstance(t, str) for t in trained):
        raise MetadataError(file, "tasks_trained", "expected a non-empty list of env ids")
    tasks = _field(file, data, ("tasks",), dict)
    seed = data.get("train_seed")
    seed = seed if isinstance(seed, int) and not isinstance(seed, bool) else None
    run_key = str(file) if seed is None else f"seed={seed}"
    results = tuple(_task_result(file, data, name, run_key) for name in trained if name in tasks)
    if not results:
        raise MetadataError(file, "tasks", "no results for any trained task "
                            f"({', '.join(trained)})")
    pooled = any(isinstance(tasks[n].get("target_cost"), list) for n in trained if n in tasks)
    return EvalRun(file, str(data.get("run") or file.parent.parent), model, settings,
                   seed, tuple(trained), results, pooled)


def _read_json(file: Path) -> Any:
    """A result file's JSON, parsed with the dataset layer's bounds (nesting depth)."""
    try:
        text = file.read_bytes()
    except OSError as exc:
        raise CorruptFileError(file, None, f"cannot read ({exc.strerror or exc})") from None
    return load_json(text, file, None, CorruptFileError)


def load_eval(path: str | Path) -> EvalRun:
    """Read one run's eval results; `path` is the run folder or the eval.json file."""
    file = eval_file(path)
    if not file.is_file():
        raise NotAFileError(file, None, "no eval results (run `geodt eval RUN_DIR` first)")
    return parse_eval(file, _read_json(file))


@dataclass(frozen=True)
class SweepCurve:
    """One run's zero-shot budget sweep on one task (Figure 3): per target cost, the mean and
    std over seeds of normalized reward and of raw episode cost."""

    label: str
    robot: str
    task: str
    targets: tuple[float, ...]
    reward: tuple[tuple[float, float], ...]
    cost: tuple[tuple[float, float], ...]
    max_episode_cost: float


def parse_sweep(file: Path, data: Any) -> list[SweepCurve]:
    """Check a decoded `geodt-sweep/1` document and keep its curves."""
    model = _checked_header(file, data, SWEEP_SCHEMA)
    label = method_label(model, data.get("model_settings") or {})
    curves = []
    for name in _field(file, data, ("tasks",), dict):
        points = _field(file, data, ("tasks", name, "points"), list)
        if not points:
            raise MetadataError(file, _dotted(("tasks", name, "points")),
                                "empty; a sweep has one point per target cost")
        keys = [("tasks", name, "points", i) for i in range(len(points))]
        curves.append(SweepCurve(
            label, _field(file, data, ("tasks", name, "robot"), str),
            _field(file, data, ("tasks", name, "task"), str),
            tuple(_number(file, data, (*k, "target_cost")) for k in keys),
            tuple((_number(file, data, (*k, "normalized_reward", "mean")),
                   _number(file, data, (*k, "normalized_reward", "std"))) for k in keys),
            tuple((_number(file, data, (*k, "cost", "mean")),
                   _number(file, data, (*k, "cost", "std"))) for k in keys),
            _number(file, data, ("tasks", name, "max_episode_cost"))))
    return curves


def load_sweeps(paths: Iterable[str | Path]) -> list[SweepCurve]:
    """The budget-sweep curves of the runs that have a sweep.json beside their eval.json."""
    files = dict.fromkeys(eval_file(p).parent / SWEEP_FILE for p in paths)
    return [curve for file in files if file.is_file()
            for curve in parse_sweep(file, _read_json(file))]


def load_runs(paths: Iterable[str | Path]) -> list[EvalRun]:
    """Every run's eval results, each file once."""
    files: dict[Path, Path] = {}
    for path in paths:
        file = eval_file(path)
        files.setdefault(file.resolve(), file)
    if not files:
        raise ValueError("give at least one run folder")
    return [load_eval(f) for f in files.values()]


# --- gradient diagnostics (App. B.2) ------------------------------------------------------------


@dataclass(frozen=True)
class GradientRun:
    """One run's diagnostic: the mean of its last `points` logging points."""

    label: str
    family: str
    n: int
    values: dict[str, float]
    points: int


def gradient_log(run: EvalRun) -> Path | None:
    """The run's gradients.csv: in the folder above its eval/, else in the folder it names."""
    for folder in (run.file.parent.parent, Path(run.run)):
        if (folder / GRADIENT_LOG).is_file():
            return folder / GRADIENT_LOG
    return None


def load_gradients(runs: Iterable[EvalRun]) -> list[GradientRun]:
    """The diagnostic of every run that logged it (App. B.2 averaging, `average_last`)."""
    found = []
    for run in runs:
        path = gradient_log(run)
        rows = read_gradient_log(path) if path else []
        if rows:
            found.append(GradientRun(run.label, run.family, run.n, average_last(rows),
                                     min(len(rows), LAST_POINTS)))
    return found
