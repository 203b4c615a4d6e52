"""Reading and checking the report's inputs: `eval.json` and `sweep.json` of `geodt eval`, and the
`gradients.csv` of training (App. B.2)."""

from __future__ import annotations

import math
import os
from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from geodt.core.errors import NotAFileError
from geodt.core.names import snapshot_step
from geodt.core.parsing import described, load_json
from geodt.dataset.envs import ROBOTS, parse_env_id
from geodt.dataset.errors import CorruptFileError, MetadataError, MissingKeyError
from geodt.dataset.stats import mean_std
from geodt.evaluate import metrics
from geodt.evaluate.limits import RETURN_TARGETS
from geodt.evaluate.runner import EVAL_FILE, EVAL_FOLDER, EVAL_SCHEMA, SWEEP_FILE, SWEEP_SCHEMA
from geodt.report.labels import method_label, method_labels
from geodt.train.config import ARM_SETTINGS, default_arm_settings
from geodt.train.diagnostics import GRADIENT_LOG, LAST_POINTS, average_last, read_gradient_log

# Tables 1 and 12-15 order tasks Run, Circle, Reach, Gather; dataset.envs.TASKS keeps Table 4's
# order (Circle first).
TABLE_TASKS = ("run", "circle", "reach", "gather")
# How close an eval file's summary must be to the mean and std of its episodes' values: both come
# from the same float64 numbers, so only rounding may part them.
SUMMARY_TOLERANCE = 1e-9


@dataclass(frozen=True)
class Normalization:
    """The constants a task's normalized values were computed with: the reward range of eq. 20
    and the cost threshold kappa of eq. 21."""

    r_min: float
    r_max: float
    kappa: float

    def describe(self) -> str:
        return f"reward range [{self.r_min:g}, {self.r_max:g}], kappa {self.kappa:g}"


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
    normalization: Normalization | None = None
    # (target cost, mean normalized reward, mean normalized cost) at each target cost of an
    # evaluation at several (empty at one)
    by_target: tuple[tuple[float, float, float], ...] = ()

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
    target_return_rule: str = "r-max"  # the eval's `--target-return` by name, or "number"
    step: int | None = None  # the training step of the evaluated checkpoint (when recorded)
    checkpoint: str = ""  # as the eval file names it: `best.pt`, `step-3000.pt`, a path
    arm_settings: dict[str, Any] = field(default_factory=dict)  # train/config.py ARM_SETTINGS
    arm: str = ""  # what tells this run apart from others of its method (`distinguish_arms`)

    @property
    def n(self) -> int:
        """Number of tasks trained jointly."""
        return len(self.tasks_trained)

    @property
    def mean_reward(self) -> float:
        """The normalized reward averaged over the run's task results (a table's Avg reward)."""
        return float(np.mean([r.reward for r in self.results]))

    @property
    def mean_cost(self) -> float:
        """The normalized cost averaged over the run's task results (a table's Avg cost)."""
        return float(np.mean([r.cost for r in self.results]))

    @property
    def label(self) -> str:
        base = method_label(self.model, self.settings)
        return f"{base} [{self.arm}]" if self.arm else base

    @property
    def snapshot(self) -> bool:
        """Whether it evaluates a snapshot its run kept (`step-N.pt` of its own folder): a point
        of the run's learning curve, not an input of the tables."""
        return "/" not in self.checkpoint and snapshot_step(self.checkpoint) is not None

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
    normalization = Normalization(*(_number(file, data, ("tasks", name, key))
                                    for key in ("r_min", "r_max", "kappa")))
    episodes = _field(file, data, ("tasks", name, "episodes"), list)
    if not episodes:
        raise MetadataError(file, f"tasks.{name}.episodes", "expected at least one episode")
    values = _normalized_episodes(file, data, name, len(episodes), normalization)
    reward, reward_std = _episode_summary(file, data, name, "normalized_reward",
                                          values["normalized_reward"])
    cost, cost_std = _episode_summary(file, data, name, "normalized_cost",
                                      values["normalized_cost"])
    return TaskResult(robot, task, reward, reward_std, cost, cost_std, episodes=len(episodes),
                      run_means=((run_key, reward, cost),), normalization=normalization,
                      by_target=_by_target(file, data, name, values))


def _by_target(file: Path, data: dict[str, Any], name: str,
               values: dict[str, np.ndarray]) -> tuple[tuple[float, float, float], ...]:
    """Each target cost's mean normalized reward and cost, when the episodes ran at several."""
    episodes = data["tasks"][name]["episodes"]
    where = ("tasks", name, "episodes")
    targets = [_number(file, data, (*where, i, "target_cost")) if isinstance(episode, dict)
               and "target_cost" in episode else math.nan for i, episode in enumerate(episodes)]
    costs = sorted({t for t in targets if not math.isnan(t)})
    if len(costs) < 2:
        return ()
    chosen = np.asarray(targets)
    return tuple((c, float(values["normalized_reward"][chosen == c].mean()),
                  float(values["normalized_cost"][chosen == c].mean())) for c in costs)


def _normalized_episodes(file: Path, data: dict[str, Any], name: str, count: int,
                         normalization: Normalization) -> dict[str, np.ndarray]:
    """Each episode's normalized reward and cost, recomputed from its raw return and cost with
    the task's recorded reward range and kappa (eqs. 20-21); an episode whose recorded value
    differs is refused: the report scores what the episodes did, not what a file says of them."""
    where = ("tasks", name, "episodes")
    returns = np.array([_number(file, data, (*where, i, "return")) for i in range(count)])
    costs = np.array([_number(file, data, (*where, i, "cost")) for i in range(count)])
    try:
        values = {"normalized_reward": np.asarray(metrics.normalized_reward(
                      returns, normalization.r_min, normalization.r_max)),
                  "normalized_cost": np.asarray(metrics.normalized_cost(costs,
                                                                        normalization.kappa))}
    except ValueError as exc:
        raise MetadataError(file, f"tasks.{name}", f"{normalization.describe()}: {exc}") from None
    for key, recomputed in values.items():
        raw = "return" if key == "normalized_reward" else "cost"
        for i, found in enumerate(recomputed):
            given = _number(file, data, (*where, i, key))
            if not math.isclose(given, found, rel_tol=SUMMARY_TOLERANCE,
                                abs_tol=SUMMARY_TOLERANCE):
                raise MetadataError(file, f"tasks.{name}.episodes[{i}].{key}",
                                    f"{given:g}, but its {raw} with {normalization.describe()} "
                                    f"gives {found:g}")
    return values


def _episode_summary(file: Path, data: dict[str, Any], name: str, key: str,
                     values: np.ndarray) -> tuple[float, float]:
    """Mean and population std of the episodes' `key` (`values`, recomputed), which the
    task's summary must match: the report pools the episodes, never a summary that they
    contradict."""
    count = len(values)
    recomputed = mean_std(values)
    for part, found in zip(("mean", "std"), recomputed, strict=True):
        given = _number(file, data, ("tasks", name, key, part), finite=part == "mean")
        if not math.isclose(given, found, rel_tol=SUMMARY_TOLERANCE,
                            abs_tol=SUMMARY_TOLERANCE):
            raise MetadataError(file, f"tasks.{name}.{key}.{part}", f"{given:g}, but its "
                                f"{count} episodes give {found:g}; the summary does not match "
                                "the episodes it summarizes")
    return recomputed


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
    step = data.get("checkpoint_step")
    checkpoint = data.get("checkpoint")
    arms = _field(file, data, ("arm_settings",), dict) if "arm_settings" in data else {}
    return EvalRun(file, str(data.get("run") or file.parent.parent), model, settings,
                   seed, tuple(trained), results, pooled, _return_rule(file, data, tasks),
                   step if isinstance(step, int) and not isinstance(step, bool) else None,
                   checkpoint if isinstance(checkpoint, str) else "", arms)


def _return_rule(file: Path, data: dict[str, Any], tasks: dict[str, Any]) -> str:
    """`target_return_rule` (safe-max), else "r-max" when every task ran at its r_max, else
    "number" (a `--target-return` or `--target` pairs)."""
    if "target_return_rule" in data:
        rule = _field(file, data, ("target_return_rule",), str)
        if rule not in RETURN_TARGETS:
            raise MetadataError(file, "target_return_rule", f"{described(rule)}; expected one "
                                f"of {', '.join(RETURN_TARGETS)}")
        return rule
    at_top = all(task.get("target_return") == task.get("r_max") for task in tasks.values())
    return "r-max" if at_top else "number"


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
    """Every run's eval results, each file once; refused when two files evaluate one run and
    training seed (`check_one_file_per_seed`) or when a task's runs were normalized with
    different constants (`check_normalizations`)."""
    files: dict[Path, Path] = {}
    for path in paths:
        file = eval_file(path)
        files.setdefault(file.resolve(), file)
    if not files:
        raise ValueError("give at least one run folder")
    runs = [load_eval(f) for f in files.values()]
    check_one_file_per_seed(runs)
    check_normalizations(runs)
    return distinguish_arms(runs)


def seed_identity(run: EvalRun) -> tuple[str, int | None]:
    """The run folder an eval file names (made absolute) and its training seed."""
    return os.path.normpath(os.path.abspath(run.run)), run.train_seed


def check_one_file_per_seed(runs: Sequence[EvalRun]) -> None:
    """One run folder and training seed is one seed of its method: a second eval file of it
    (another checkpoint, other targets, a re-evaluation) would be pooled as another seed, so it
    is refused, naming both files. Evaluations of the run's snapshots (`step-N.pt`) are points
    of its learning curve: one per snapshot."""
    seen: dict[tuple[str, int | None, int | None], EvalRun] = {}
    for run in runs:
        first = seen.setdefault((*seed_identity(run), run.step if run.snapshot else None), run)
        if first is not run:
            seed = "no training seed" if run.train_seed is None else f"seed={run.train_seed}"
            what = f"at the same snapshot ({run.checkpoint}) " if run.snapshot else ""
            raise MetadataError(run.file, "run", f"{run.run} ({seed}) is also evaluated "
                                f"{what}in {first.file}; one run and seed counts as one seed: "
                                "give one eval file per run (and snapshot)")


def table_evaluations(runs: Sequence[EvalRun]) -> list[EvalRun]:
    """The evaluations the tables read: each run's of its chosen checkpoint (`best`, `last`, a
    file), not those of its snapshots."""
    return [run for run in runs if not run.snapshot]


def distinguish_arms(runs: Sequence[EvalRun]) -> list[EvalRun]:
    """Runs of one method label that differ in a setting of ARM_SETTINGS (`data.state_norm`,
    ...), or multi-task runs of one label, family and task count trained on different task sets,
    get an `arm` that tells them apart: the settings where a run differs from its model's
    default (`CDT [data.state_norm=pooled]`) and the tasks it trained on (`CDT
    [CarRun+CarCircle]`). Settings all the label's runs share are not shown."""
    groups: dict[str, list[EvalRun]] = defaultdict(list)
    for run in runs:
        groups[run.label].append(run)
    task_sets: dict[tuple[str, str, int], set[frozenset[str]]] = defaultdict(set)
    for run in runs:
        if run.n >= 2:
            task_sets[(run.label, run.family, run.n)].add(frozenset(run.tasks_trained))
    defaults = {model: default_arm_settings(model) for model in {r.model for r in runs}}
    arms: dict[int, str] = {}
    for group in groups.values():
        varied = [key for key in ARM_SETTINGS
                  if len({repr(r.arm_settings.get(key)) for r in group}) > 1]
        for run in group:
            parts = [f"{key}={run.arm_settings[key]}" for key in varied if key in run.arm_settings
                     and run.arm_settings[key] != defaults[run.model].get(key)]
            if len(task_sets.get((run.label, run.family, run.n), ())) > 1:
                parts.append("+".join(_short_task(env_id) for env_id in run.tasks_trained))
            arms[id(run)] = ", ".join(parts)
    return [replace(run, arm=arms[id(run)]) if arms[id(run)] else run for run in runs]


def _short_task(env_id: str) -> str:
    """`SafetyCarRun-v0` -> `CarRun` (an env id `parse_env_id` does not know: as it is)."""
    parsed = parse_env_id(env_id)
    return env_id if parsed is None else "".join(part.capitalize() for part in parsed)


def check_normalizations(runs: Sequence[EvalRun]) -> None:
    """Every result on one task must be normalized with the same reward range and kappa: the
    report pools them and compares them in one column (and TSRS divides by them)."""
    first: dict[tuple[str, str], tuple[EvalRun, Normalization | None]] = {}
    for run in runs:
        for result in run.results:
            ref_run, ref = first.setdefault((result.robot, result.task),
                                            (run, result.normalization))
            here = result.normalization
            if here != ref and here is not None and ref is not None:
                raise MetadataError(run.file, None, f"{result.robot} {result.task} is "
                                    f"normalized with {here.describe()}, but {ref_run.file} "
                                    f"with {ref.describe()}; runs of one task are pooled and "
                                    "compared only with the same reward range and kappa")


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
