"""`geodt report`: the paper's result tables and figures from `geodt eval` result files.

Reads `RUN_DIR/eval/eval.json` (schema `geodt-eval/1`) of each run and builds:

- Table 1: multi-task runs (n >= 2 tasks trained) of GeoDT, CDT and PDT, one row per method,
  columns by robot (car, ball, drone, ant) then task (run, circle, reach, gather), normalized
  reward and cost, and their averages over the task columns shown. Per method and robot the runs
  with the most tasks are used.
- Table 2: the GeoDT variants (ablations, Table 2 of the paper): per-robot and overall averages.
- Table 3: the gradient-conflict diagnostic (App. B.2) of the multi-task runs that logged it
  (`RUN_DIR/gradients.csv`, `--set train.gradient_diagnostic=true`): mean pairwise cosine,
  negative-pair ratio and gradient norm, each run the mean of its last 10 logging points, then the
  mean over the runs (training seeds) of a method and robot.
- Tables 12-15: single-task runs (n = 1), one table per robot, mean ± std.
- TSRS(n) and ITBS(n) (eq. 22-24) per method and robot, a lambda sweep (App. E.4) at the largest
  n, and the Figure 2 and Figure 5 style plots.
- Figure 3 style: the zero-shot budget sweeps of the runs that have `eval/sweep.json` (written by
  `geodt eval --sweep-costs`), all methods on the same axes per task.

Runs with the same method label on the same task (several training seeds) are pooled into the
mean and population std of all their episodes (each run weighted by its episode count).
Tasks a run was evaluated on but not trained on are left out.
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
from geodt.core.atomic import atomic_path, write_text_atomic
from geodt.core.parsing import load_json
from geodt.dataset.envs import ROBOTS
from geodt.dataset.errors import CorruptFileError, MetadataError, MissingKeyError, NotAFileError
from geodt.dataset.stats import plus_minus
from geodt.evaluate import metrics
from geodt.evaluate.runner import (
    EVAL_FILE,
    EVAL_FOLDER,
    EVAL_SCHEMA,
    SWEEP_FILE,
    SWEEP_SCHEMA,
    check_destination,
)
from geodt.report import paper
from geodt.train.diagnostics import GRADIENT_LOG, LAST_POINTS, average_last, read_gradient_log
from geodt.train.models.geodt import GeoDTConfig

FORMATS = ("markdown", "latex", "both")
DEFAULT_OUT = Path("runs/report")
MODELS = {"geodt": "GeoDT", "cdt": "CDT", "pdt": "PDT", "bcql": "BCQ-L", "cpq": "CPQ",
          "bc_all": "BC-All", "bc_safe": "BC-Safe"}
# Tables 1 and 12-15 order tasks Run, Circle, Reach, Gather; dataset.envs.TASKS keeps Table 4's
# order (Circle first).
TABLE_TASKS = ("run", "circle", "reach", "gather")
# M of the paper, as GeoDTConfig sets it (the one place it is written down).
DEFAULT_PROTOTYPES = {f.name: f.default for f in fields(GeoDTConfig)}["prototypes"]
# (GeoDTConfig field, ablated when, label part), in the paper's Table 2 order. A missing field
# has GeoDTConfig's default, which is never the ablated value.
ABLATIONS: tuple[tuple[str, Any, str], ...] = (
    ("feasibility_weighting", lambda v: not v, "w/o feasibility weighting"),
    ("prototypes", lambda v: v == 0, "w/o prototype"),
    ("decomposition", lambda v: not v, "w/o decomposition"),
    ("lambda_geo", lambda v: v == 0, "w/o L_geo"),
    ("lambda_bal", lambda v: v > 0, "+ balancing loss"),
)
FIGURE_BUDGET = "budget_sweep.png"
FIGURE_SCALING = "tsrs_itbs_vs_n.png"
FIGURE_SWEEP = "tsrs_itbs_vs_lambda.png"
DASH = "–"


# --- labels -------------------------------------------------------------------------------------


def ablations(model_settings: dict[str, Any]) -> list[str]:
    """The Table 2 label parts of a GeoDT run's settings, e.g. ["w/o prototype"]."""
    return [text for key, ablated, text in ABLATIONS
            if key in model_settings and ablated(model_settings[key])]


def method_label(model: str, model_settings: dict[str, Any] | None = None) -> str:
    """"GeoDT", "CDT", "PDT" (Prompt-DT), "BCQ-L", "CPQ", "BC-All", "BC-Safe", or a GeoDT
    variant such as "GeoDT w/o prototype".

    Several ablations are joined with ", "; a prototype count other than 0 and the default 8
    shows as "GeoDT (M=16)".
    """
    if model not in MODELS:
        raise ValueError(f"unknown model {model!r}; expected one of {', '.join(MODELS)}")
    if model != "geodt":
        return MODELS[model]
    settings = model_settings or {}
    label = MODELS[model]
    prototypes = settings.get("prototypes", DEFAULT_PROTOTYPES)
    if prototypes not in (0, DEFAULT_PROTOTYPES):
        label += f" (M={prototypes})"
    parts = ablations(settings)
    return f"{label} {', '.join(parts)}" if parts else label


def _label_order(label: str) -> tuple:
    base = label.split(" ", 1)[0]
    names = list(MODELS.values())
    parts = tuple(i for i, (_, _, text) in enumerate(ABLATIONS) if text in label)
    return (names.index(base) if base in names else len(names), len(parts), parts, label)


def _family_order(family: str) -> tuple[int, ...]:
    return tuple(ROBOTS.index(r) if r in ROBOTS else len(ROBOTS) for r in family.split("+"))


# --- loading ------------------------------------------------------------------------------------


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
        container = list if isinstance(key, int) else dict
        if not isinstance(value, container):
            raise MetadataError(file, _dotted(keys[:depth]), f"expected "
                                f"{_kind_name((container,))}, got {type(value).__name__}")
        if (key not in value) if container is dict else not 0 <= key < len(value):
            raise MissingKeyError(file, _dotted(keys[:depth + 1]), "missing")
        value = value[key]
    kinds = kind if isinstance(kind, tuple) else (kind,)
    # JSON true/false load as bool, a subclass of int: not a number here.
    if not isinstance(value, kinds) or (isinstance(value, bool) and bool not in kinds):
        raise MetadataError(file, _dotted(keys), f"expected {_kind_name(kinds)}, got {value!r}")
    return value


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
    stats = [_number(file, data, ("tasks", name, key, part), finite=part == "mean")
             for key in ("normalized_reward", "normalized_cost") for part in ("mean", "std")]
    episodes = _field(file, data, ("tasks", name, "episodes"), list)
    if not episodes:
        raise MetadataError(file, f"tasks.{name}.episodes", "expected at least one episode")
    return TaskResult(robot, task, *stats, episodes=len(episodes),
                      run_means=((run_key, stats[0], stats[2]),))


def _checked_header(file: Path, data: Any, schema: str) -> str:
    """Check a result document's object, schema and model; returns the model name."""
    if not isinstance(data, dict):
        raise MetadataError(file, None, f"expected a JSON object, got {type(data).__name__}")
    found = _field(file, data, ("schema",), str)
    if found != schema:
        raise MetadataError(file, "schema", f"{found!r}; expected {schema!r}")
    model = _field(file, data, ("model",), str)
    if model not in MODELS:
        raise MetadataError(file, "model", f"{model!r}; expected one of {', '.join(MODELS)}")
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


# --- pooling ------------------------------------------------------------------------------------

CellKey = tuple[str, str, str]  # (method label, robot, task)


def pool_groups(means: Sequence[float], stds: Sequence[float],
                counts: Sequence[int]) -> tuple[float, float]:
    """Mean and population std of the union of groups, from each group's mean, population std
    and size."""
    weights = np.asarray(counts, np.float64) / np.sum(counts)
    means_array = np.asarray(means, np.float64)
    mean = float(weights @ means_array)
    # total variance = weighted mean of the within-group variances + that of the squared offsets
    variance = weights @ (np.asarray(stds, np.float64) ** 2 + (means_array - mean) ** 2)
    return mean, math.sqrt(float(variance))


def pool(results: Sequence[TaskResult]) -> TaskResult:
    """Results of several runs on one task as one (training seeds pooled, all episodes weighing
    the same)."""
    counts = [r.episodes for r in results]
    reward = pool_groups([r.reward for r in results], [r.reward_std for r in results], counts)
    cost = pool_groups([r.cost for r in results], [r.cost_std for r in results], counts)
    return TaskResult(results[0].robot, results[0].task, *reward, *cost, episodes=sum(counts),
                      run_means=tuple(m for r in results for m in r.run_means))


def cells(runs: Iterable[EvalRun]) -> dict[CellKey, TaskResult]:
    """Pooled results per (method label, robot, task)."""
    groups: dict[CellKey, list[TaskResult]] = defaultdict(list)
    for run in runs:
        for result in run.results:
            groups[(run.label, result.robot, result.task)].append(result)
    return {key: pool(group) for key, group in groups.items()}


def multi_task_cells(runs: Iterable[EvalRun]) -> tuple[dict[CellKey, TaskResult],
                                                      list[EvalRun]]:
    """The cells of the multi-task tables and the runs they pool. Per method label and robot, a
    cell pools runs of one family and one n only: the runs trained on that robot's tasks alone
    when there are any (the paper's protocol), else the first mixed family, and of those the ones
    with the most tasks trained."""
    candidates: dict[tuple[str, str], list[tuple[EvalRun, TaskResult]]] = defaultdict(list)
    for run in runs:
        for result in run.results:
            candidates[(run.label, result.robot)].append((run, result))
    groups: dict[CellKey, list[TaskResult]] = defaultdict(list)
    used: dict[int, EvalRun] = {}
    for (label, robot), pairs in candidates.items():
        families = {run.family for run, _ in pairs}
        family = robot if robot in families else min(families, key=_family_order)
        n = max(run.n for run, _ in pairs if run.family == family)
        for run, result in pairs:
            if (run.family, run.n) == (family, n):
                groups[(label, robot, result.task)].append(result)
                used[id(run)] = run
    return {key: pool(group) for key, group in groups.items()}, list(used.values())


# --- tables -------------------------------------------------------------------------------------


@dataclass
class Cell:
    """A table cell; `mark` is "", "safe", "unsafe" or "best" (best safe reward of a column)."""

    text: str
    mark: str = ""


@dataclass
class Table:
    """Header groups (label, span) above the leaf headers, rows of cells, a note under it."""

    title: str
    headers: list[str]
    rows: list[list[Cell]]
    groups: list[list[tuple[str, int]]] = field(default_factory=list)
    note: str = ""
    marked: bool = False
    text_columns: int = 1


def _fmt(value: float | None, std: float | None = None, digits: int = 2) -> str:
    """A table number: 2 decimals as the paper (3 for averages), optionally `mean ± std`."""
    if value is None:
        return DASH
    return f"{value:.{digits}f}" if std is None else plus_minus(value, std, digits)


def _columns(keys: Iterable[CellKey]) -> list[tuple[str, str]]:
    pairs = {(robot, task) for _, robot, task in keys}
    return sorted(pairs, key=lambda p: (ROBOTS.index(p[0]), TABLE_TASKS.index(p[1])))


def _best_rewards(table_cells: dict[CellKey, TaskResult]) -> dict[tuple[str, str], str]:
    """Per (robot, task) column, the best safe reward as printed (ties all count as best)."""
    best: dict[tuple[str, str], float] = {}
    for (_, robot, task), r in table_cells.items():
        if r.safe:
            best[(robot, task)] = max(best.get((robot, task), -math.inf), r.reward)
    return {column: _fmt(value) for column, value in best.items()}


# What a task cell's ± shows: the std over all pooled episodes, over the training seeds, or none.
EPISODES, SEEDS = "episodes", "seeds"


def _result_cells(result: TaskResult | None, best: str | None, spread: str | None) -> list[Cell]:
    if result is None:
        return [Cell(DASH), Cell(DASH)]
    mark = "safe" if result.safe else "unsafe"
    reward_mark = "best" if result.safe and _fmt(result.reward) == best else mark
    stds = (result.reward_std, result.cost_std) if spread == EPISODES else \
        result.seed_std if spread == SEEDS else None
    reward = _fmt(result.reward, std=stds[0] if stds else None)
    cost = _fmt(result.cost, std=stds[1] if stds else None)
    return [Cell(reward, reward_mark), Cell(cost, mark)]


def _averages(results: Sequence[TaskResult], spread: str | None = None) -> list[Cell]:
    """Mean over the tasks of reward and cost; with `spread` SEEDS, ± the std over the training
    seeds of each seed's own average over the tasks (only when every task holds one run of each
    seed, the same seeds: across robots, seed N's runs of each robot make seed N's average)."""
    if not results:
        return [Cell(DASH), Cell(DASH)]
    stds = seed_spread(_per_seed_averages(results)) if spread == SEEDS else None
    return [Cell(_fmt(float(np.mean([r.reward for r in results])), stds[0] if stds else None,
                      3)),
            Cell(_fmt(float(np.mean([r.cost for r in results])), stds[1] if stds else None, 3))]


def _per_seed_averages(results: Sequence[TaskResult]) -> list[tuple[float, float]]:
    """Per run key, the (reward, cost) average over the tasks; empty unless every task has
    each key exactly once and all have the same keys."""
    by_task = [{key: (reward, cost) for key, reward, cost in r.run_means} for r in results]
    keys = set(by_task[0])
    if any(len(means) != len(r.run_means) or set(means) != keys
           for means, r in zip(by_task, results, strict=True)):
        return []
    return [tuple(float(np.mean([means[key][i] for means in by_task])) for i in (0, 1))
            for key in sorted(keys)]


def seed_spread_shown(table_cells: dict[CellKey, TaskResult]) -> str | None:
    """SEEDS when some cell pools several runs (training seeds), else None."""
    return SEEDS if any(r.seed_std is not None for r in table_cells.values()) else None


def task_table(title: str, table_cells: dict[CellKey, TaskResult], spread: str | None,
               note: str = "") -> Table:
    """Rows = methods; columns = robot, task (Reward, Cost), then the average of the row."""
    labels = sorted({k[0] for k in table_cells}, key=_label_order)
    columns = _columns(table_cells)
    best = _best_rewards(table_cells)
    rows, gaps = [], False
    for label in labels:
        found = [table_cells.get((label, *c)) for c in columns]
        gaps = gaps or None in found
        row = [Cell(label)]
        for column, result in zip(columns, found, strict=True):
            row += _result_cells(result, best.get(column), spread)
        rows.append(row + _averages([r for r in found if r is not None], spread))
    if gaps:
        note = f"{note} {DASH} = no result; a row's average covers the task columns it has."
    robots = list(dict.fromkeys(robot for robot, _ in columns))
    groups = [[("", 1), *((r.capitalize(), 2 * sum(c[0] == r for c in columns)) for r in robots),
               ("Average", 2)],
              [("", 1), *((task.capitalize(), 2) for _, task in columns), ("", 2)]]
    headers = ["Method", *(["Reward", "Cost"] * (len(columns) + 1))]
    return Table(title, headers, rows, groups, note, marked=True)


def _n_note(runs: Sequence[EvalRun]) -> str:
    """The numbers of tasks trained per family, e.g. "car: n = 4; ball: n = 4", naming the
    methods when they differ: "car: n = 4 (GeoDT, CDT), n = 3 (PDT)"."""
    by_family: dict[str, dict[int, set[str]]] = defaultdict(lambda: defaultdict(set))
    for run in runs:
        by_family[run.family][run.n].add(run.label)
    parts = []
    for family, by_n in sorted(by_family.items(), key=lambda item: _family_order(item[0])):
        if len(by_n) == 1:
            parts.append(f"{family}: n = {next(iter(by_n))}")
            continue
        parts.append(f"{family}: " + ", ".join(
            f"n = {n} ({', '.join(sorted(labels, key=_label_order))})"
            for n, labels in sorted(by_n.items(), reverse=True)))
    return "; ".join(parts)


def _table1_cells(runs: Sequence[EvalRun]) -> tuple[dict[CellKey, TaskResult], list[EvalRun]]:
    """Table 1's cells and runs: every model's multi-task runs but GeoDT's ablations."""
    return multi_task_cells(r for r in runs if r.n >= 2 and r.label in MODELS.values())


def table1(runs: Sequence[EvalRun]) -> Table | None:
    """Table 1: every model (GeoDT, the Transformer and step-based baselines) trained on several
    tasks at once, GeoDT's ablations left to Table 2."""
    table_cells, chosen = _table1_cells(runs)
    if not chosen:
        return None
    spread = seed_spread_shown(table_cells)
    note = ("Normalized reward and cost of one policy trained on all the tasks of its robot "
            f"({_n_note(chosen)} tasks trained), averaged over evaluation episodes"
            + (" and training seeds; ± population std over the training seeds (of each seed's "
               "mean)." if spread else "."))
    return task_table("Table 1: multi-task performance", table_cells, spread, note)


def _average_layout(robots: Sequence[str]) -> tuple[list[list[tuple[str, int]]], list[str]]:
    """Table 2's header groups and headers: per robot and overall, reward and cost."""
    groups = [[("", 1), *((f"{r.capitalize()} Avg", 2) for r in robots), ("Overall Avg", 2)]]
    return groups, ["Method", *(["Reward", "Cost"] * (len(robots) + 1))]


def table2(runs: Sequence[EvalRun]) -> Table | None:
    """Table 2: GeoDT and its variants, per-robot and overall averages (only with variants)."""
    table_cells, chosen = multi_task_cells(r for r in runs if r.n >= 2 and r.model == "geodt")
    labels = sorted({k[0] for k in table_cells}, key=_label_order)
    if len(labels) < 2:
        return None
    robots = sorted({k[1] for k in table_cells}, key=ROBOTS.index)
    spread = seed_spread_shown(table_cells)
    rows = []
    for label in labels:
        row = [Cell(label)]
        for robot in robots:
            row += _averages([v for k, v in table_cells.items() if k[:2] == (label, robot)],
                             spread)
        rows.append(row + _averages([v for k, v in table_cells.items() if k[0] == label],
                                    spread))
    groups, headers = _average_layout(robots)
    note = ("Averages of normalized reward and cost over each robot's tasks and over all tasks; "
            f"every variant trained under the same multi-task protocol ({_n_note(chosen)})"
            + ("; ± population std over the training seeds of each seed's average." if spread
               else "."))
    return Table("Table 2: ablations of GeoDT", headers, rows, groups, note)


PAPER_NOTE = "The paper's numbers for the methods and columns above (report/paper.py)."
PAPER_ROBOTS = ("car", "ball")  # the families the paper's Tables 1-3 cover


def paper_table1(runs: Sequence[EvalRun]) -> Table | None:
    """The paper's Table 1 rows for the methods and task columns of our Table 1; its printed
    Average when every one of its columns is shown, else the mean of the columns shown."""
    ours, _ = _table1_cells(runs)
    columns = {key[1:] for key in ours}
    labels = {key[0] for key in ours}
    table_cells = {(label, *column): TaskResult(*column, reward, 0.0, cost, 0.0, episodes=1)
                   for label, row in paper.TABLE1.items() if label in labels
                   for column, (reward, cost) in row.items() if column in columns}
    if not table_cells:
        return None
    table = task_table("Table 1 in the paper", table_cells, None, PAPER_NOTE)
    if columns >= set(paper.TABLE1["GeoDT"]):
        for row in table.rows:
            average = paper.TABLE1_AVERAGE[row[0].text]
            row[-2:] = [Cell(_fmt(value, digits=3)) for value in average]
        table.note += " Average: as the paper prints it."
    else:
        table.note += (" Average: the mean of the columns shown (the paper's covers its "
                       "eight tasks).")
    return table


def paper_table2(runs: Sequence[EvalRun]) -> Table | None:
    """The paper's Table 2 rows for our Table 2's variants and robots; its overall average is
    over the robots shown (the paper's own covers Car and Ball)."""
    ours, _ = multi_task_cells(r for r in runs if r.n >= 2 and r.model == "geodt")
    robots = sorted({k[1] for k in ours}, key=ROBOTS.index)
    labels = sorted({k[0] for k in ours} & set(paper.TABLE2), key=_label_order)
    if len({k[0] for k in ours}) < 2 or not labels:
        return None
    every_robot = set(robots) >= set(PAPER_ROBOTS)
    rows = []
    for label in labels:
        pairs = [paper.TABLE2[label].get(robot) for robot in robots]
        shown = [pair for pair in pairs if pair is not None]
        overall = paper.TABLE2_OVERALL[label] if every_robot else \
            tuple(float(np.mean(v)) for v in zip(*shown, strict=True)) if shown else None
        rows.append([Cell(label), *(Cell(_fmt(pair[i] if pair else None, digits=3))
                                    for pair in (*pairs, overall) for i in (0, 1))])
    groups, headers = _average_layout(robots)
    tasks = {robot: {k[2] for k in ours if k[1] == robot} for robot in robots}
    partial = [r for r in robots if tasks[r] != set(TABLE_TASKS)]
    note = (f"{PAPER_NOTE} Each robot's average is over the paper's four tasks"
            + (f" (ours above: over the tasks we have, for {', '.join(partial)})" if partial
               else "")
            + ("; Overall as the paper prints it." if every_robot
               else "; Overall: over the robots shown."))
    return Table("Table 2 in the paper", headers, rows, groups, note)


# --- Table 3: gradient conflict (App. B.2) -----------------------------------------------------

# (gradients.csv column, header, digits as the paper prints them)
TABLE3_COLUMNS = (("cosine_mean", "Cosine ↑", 4), ("negative_pair_ratio", "Neg. Ratio ↓", 4),
                  ("grad_norm_mean", "Grad Norm ↑", 3))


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


def _gradient_groups(runs: Sequence[GradientRun]) -> dict[tuple[str, str], list[GradientRun]]:
    """Multi-task runs per (method label, family), those with the most tasks trained."""
    groups: dict[tuple[str, str], list[GradientRun]] = defaultdict(list)
    for run in runs:
        if run.n >= 2:
            groups[(run.label, run.family)].append(run)
    return {key: [r for r in group if r.n == max(g.n for g in group)]
            for key, group in groups.items()}


def _table3_layout(families: Sequence[str]) -> tuple[list[tuple[str, int]], list[str]]:
    """Table 3's header group row and headers: the three columns per family."""
    groups_row = [("", 1), *((family.capitalize(), 3) for family in families)]
    return groups_row, ["Method", *([h for _, h, _ in TABLE3_COLUMNS] * len(families))]


def table3(runs: Sequence[GradientRun]) -> Table | None:
    """Table 3: per method and robot family, the mean over runs of each run's diagnostic."""
    groups = _gradient_groups(runs)
    if not groups:
        return None
    families = sorted({family for _, family in groups}, key=_family_order)
    rows = []
    for label in sorted({label for label, _ in groups}, key=_label_order):
        row = [Cell(label)]
        for family in families:
            group = groups.get((label, family), [])
            row += [Cell(_fmt(*_mean_and_spread([r.values[key] for r in group]), digits=digits))
                    for key, _, digits in TABLE3_COLUMNS]
        rows.append(row)
    counts = "; ".join(f"{label} {family}: {len(group)} run(s), n = {group[0].n}"
                       for (label, family), group in sorted(
                           groups.items(), key=lambda kv: (_label_order(kv[0][0]),
                                                           _family_order(kv[0][1]))))
    short = [r for group in groups.values() for r in group if r.points < LAST_POINTS]
    note = ("Task-wise gradients of the training loss (eq. 19) on the shared geometric parameters "
            "(gate and context; a model without them: its state embedding and transformer), "
            "dropout off, one batch per task. Each run: the mean of its last "
            f"{LAST_POINTS} logging points; then the mean (± population std with several) over "
            f"runs ({counts})."
            + (f" {len(short)} run(s) logged fewer than {LAST_POINTS} points." if short else ""))
    groups_row, headers = _table3_layout(families)
    return Table("Table 3: gradient conflict on the shared geometric branch", headers, rows,
                 [groups_row], note)


def paper_table3(runs: Sequence[GradientRun]) -> Table | None:
    """The paper's Table 3 rows for the methods and families of our Table 3."""
    groups = _gradient_groups(runs)
    families = sorted({family for _, family in groups}, key=_family_order)
    labels = sorted({label for label, _ in groups} & set(paper.TABLE3), key=_label_order)
    if not labels:
        return None
    rows = [[Cell(label), *(Cell(_fmt(values[i] if values else None, digits=digits))
                            for values in (paper.TABLE3[label].get(f) for f in families)
                            for i, (_, _, digits) in enumerate(TABLE3_COLUMNS))]
            for label in labels]
    groups_row, headers = _table3_layout(families)
    return Table("Table 3 in the paper", headers, rows, [groups_row], PAPER_NOTE)


def single_task_tables(runs: Sequence[EvalRun]) -> list[Table]:
    """Tables 12-15: one table per robot of the runs trained on one task, mean ± std."""
    table_cells = cells(r for r in runs if r.n == 1)
    tables = []
    for robot in ROBOTS:
        subset = {k: v for k, v in table_cells.items() if k[1] == robot}
        if subset:
            tables.append(task_table(
                f"Single-task performance on {robot.capitalize()} (Tables 12-15 layout)", subset,
                EPISODES, "Mean ± population std over all evaluation episodes (and training "
                "seeds)."))
    return tables


# --- TSRS and ITBS ------------------------------------------------------------------------------


@dataclass(frozen=True)
class RunScore:
    """TSRS (None without references) and ITBS of one multi-task run, and its lambda sweep."""

    run: EvalRun
    tsrs: float | None
    itbs: float
    sweep: tuple[metrics.LambdaPoint, ...]
    missing: tuple[str, ...] = ()
    out_of_range: tuple[str, ...] = ()  # tasks whose dR or dC (eq. 23) is outside [-1, 1]


def _task_name(result: TaskResult) -> str:
    return f"{result.robot}-{result.task}"


def score_run(run: EvalRun, refs: dict[CellKey, TaskResult], lam: float) -> RunScore:
    """TSRS against the single-task references of the run's method label, and ITBS."""
    rewards = [r.reward for r in run.results]
    costs = [r.cost for r in run.results]
    ref = [refs.get((run.label, r.robot, r.task)) for r in run.results]
    missing = tuple(_task_name(r) for r, found in zip(run.results, ref, strict=True)
                    if found is None)
    ref_r = None if missing else [r.reward for r in ref]
    ref_c = None if missing else [r.cost for r in ref]
    score = None if missing else metrics.tsrs(rewards, costs, ref_r, ref_c, lam)
    sweep = tuple(metrics.lambda_sweep(rewards, costs, ref_r, ref_c))
    out_of_range = () if missing else tuple(
        _task_name(r) for r, unbounded in zip(run.results, np.logical_or(
            np.abs(metrics.relative_change(rewards, ref_r)) > 1,
            np.abs(metrics.relative_change(costs, ref_c)) > 1), strict=True) if unbounded)
    return RunScore(run, score, metrics.itbs(rewards, costs, lam), sweep, missing, out_of_range)


def score_runs(runs: Sequence[EvalRun], lam: float) -> list[RunScore]:
    """Scores of the multi-task runs evaluated on all their trained tasks."""
    refs = cells(r for r in runs if r.n == 1)
    return [score_run(r, refs, lam) for r in runs if r.n >= 2 and len(r.results) == r.n]


def _mean_or_none(values: Iterable[float | None]) -> float | None:
    return _mean_and_spread(values)[0]


def _mean_and_spread(values: Iterable[float | None]) -> tuple[float | None, float | None]:
    """Mean of the values given (None when there are none) and their population std (None
    for fewer than two): a cell's `mean ± std` over runs."""
    present = [v for v in values if v is not None]
    if not present:
        return None, None
    return float(np.mean(present)), float(np.std(present)) if len(present) > 1 else None


ScoreKey = tuple[str, str]  # (method label, robot family)


def _score_groups(scores: Sequence[RunScore]) -> dict[ScoreKey, dict[int, list[RunScore]]]:
    """The scored runs per method and family, then per n, in the tables' order."""
    groups: dict[ScoreKey, dict[int, list[RunScore]]] = defaultdict(lambda: defaultdict(list))
    for s in scores:
        groups[(s.run.label, s.run.family)][s.run.n].append(s)
    return {key: dict(sorted(by_n.items()))
            for key, by_n in sorted(groups.items(), key=_score_order)}


def scaling(scores: Sequence[RunScore]) -> dict[ScoreKey, dict[int, tuple[float | None, float]]]:
    """(TSRS, ITBS) per method, family and n, averaged over the runs (TSRS over those with it)."""
    return {key: {n: (_mean_or_none(s.tsrs for s in group),
                      float(np.mean([s.itbs for s in group])))
                  for n, group in by_n.items()}
            for key, by_n in _score_groups(scores).items()}


def scaling_spread(scores: Sequence[RunScore]) -> dict[ScoreKey, dict[int, tuple[
        float | None, float | None]]]:
    """The population std over the runs (training seeds) of TSRS and of ITBS, per method,
    family and n; None where fewer than two runs have the value."""
    return {key: {n: (_mean_and_spread(s.tsrs for s in group)[1],
                      _mean_and_spread(s.itbs for s in group)[1])
                  for n, group in by_n.items()}
            for key, by_n in _score_groups(scores).items()}


def _score_order(item: tuple[ScoreKey, Any]) -> tuple:
    (label, family), _ = item
    return (_family_order(family), _label_order(label))


def lambda_sweeps(scores: Sequence[RunScore]) -> dict[ScoreKey, tuple[int, list[
        metrics.LambdaPoint]]]:
    """Per method and family, the sweep at the family's largest n, averaged over runs."""
    top = {family: max(by_label.values()) for family, by_label in _largest_n(scores).items()}
    groups: dict[ScoreKey, list[RunScore]] = defaultdict(list)
    for s in scores:
        if s.run.n == top[s.run.family]:
            groups[(s.run.label, s.run.family)].append(s)
    return {key: (top[key[1]], _mean_sweep(group))
            for key, group in sorted(groups.items(), key=_score_order)}


def _largest_n(scores: Sequence[RunScore]) -> dict[str, dict[str, int]]:
    """Per robot family and method label, the most tasks of a scored run."""
    by_family: dict[str, dict[str, int]] = defaultdict(dict)
    for s in scores:
        labels = by_family[s.run.family]
        labels[s.run.label] = max(labels.get(s.run.label, 0), s.run.n)
    return by_family


def _sweep_gaps(scores: Sequence[RunScore]) -> list[str]:
    """Notes on the methods that the lambda sweep leaves out: it compares the methods of a
    family at the family's largest n, and they have no run with that many tasks."""
    notes = []
    for family, labels in sorted(_largest_n(scores).items(),
                                 key=lambda item: _family_order(item[0])):
        top = max(labels.values())
        for label in sorted((k for k, n in labels.items() if n < top), key=_label_order):
            notes.append(f"Lambda sweep of {family} (n={top}): {label} has no run with {top} "
                         f"tasks (its largest is n={labels[label]}) and is left out.")
    return notes


def _mean_sweep(group: Sequence[RunScore]) -> list[metrics.LambdaPoint]:
    columns = zip(*(s.sweep for s in group), strict=True)
    return [metrics.LambdaPoint(points[0].lam, _mean_or_none(p.tsrs for p in points),
                                float(np.mean([p.itbs for p in points]))) for points in columns]


def scaling_table(table: dict[ScoreKey, dict[int, tuple[float | None, float]]],
                  lam: float, spread: dict[ScoreKey, dict[int, tuple[
                      float | None, float | None]]] | None = None) -> Table:
    """TSRS(n) and ITBS(n) per method and family (± the std over runs given in `spread`)."""
    ns = sorted({n for by_n in table.values() for n in by_n})
    spread = spread or {}
    rows = []
    for key, by_n in table.items():
        values = [by_n.get(n, (None, None)) for n in ns]
        stds = [spread.get(key, {}).get(n, (None, None)) for n in ns]
        rows.append([Cell(key[0]), Cell(key[1].capitalize()),
                     *(Cell(_fmt(v[0], d[0], 3)) for v, d in zip(values, stds, strict=True)),
                     *(Cell(_fmt(v[1], d[1], 3)) for v, d in zip(values, stds, strict=True))])
    groups = [[("", 2), (f"TSRS ↑ (λ={lam:g})", len(ns)), (f"ITBS ↓ (λ={lam:g})", len(ns))]]
    headers = ["Method", "Family", *[f"n={n}" for n in ns] * 2]
    note = ("TSRS (eq. 22-23) compares each multi-task run with the single-task runs of the same "
            "method on the same tasks; ITBS (eq. 24) is CV(rewards) + λ CV(costs) over the run's "
            "tasks (population std / |mean|). Averaged over runs with the same method, family "
            f"and n (± population std over them, with several); {DASH} = no single-task "
            "references.")
    return Table(f"TSRS and ITBS (λ = {lam:g})", headers, rows, groups, note, text_columns=2)


def sweep_table(sweeps: dict[ScoreKey, tuple[int, list[metrics.LambdaPoint]]]) -> Table:
    """TSRS and ITBS per lambda (App. E.4) at each family's largest n."""
    rows = []
    for (label, family), (n, points) in sweeps.items():
        for metric in ("TSRS", "ITBS"):
            values = [p.tsrs if metric == "TSRS" else p.itbs for p in points]
            rows.append([Cell(label), Cell(family.capitalize()), Cell(str(n)), Cell(metric),
                         *(Cell(_fmt(v, digits=3)) for v in values)])
    headers = ["Method", "Family", "n", "Metric", *(f"λ={lam:g}" for lam in metrics.SWEEP_LAMBDAS)]
    return Table("Safety coefficient sweep (App. E.4)", headers, rows,
                 note="TSRS: higher is better; ITBS: lower is better.", text_columns=4)


# --- notes --------------------------------------------------------------------------------------


def _setting_notes(runs: Sequence[EvalRun]) -> list[str]:
    """Settings that differ between runs pooled under one method label."""
    notes = []
    by_label: dict[str, list[EvalRun]] = defaultdict(list)
    for run in runs:
        by_label[run.label].append(run)
    for label in sorted(by_label, key=_label_order):
        group = by_label[label]
        keys = sorted({k for r in group for k in r.settings})
        for key in keys:
            values = sorted({json.dumps(r.settings.get(key)) for r in group})
            if len(values) > 1:
                notes.append(f"{label}: runs pooled under this label differ in {key} "
                             f"({', '.join(values)}).")
    return notes


def _run_notes(runs: Sequence[EvalRun], scores: Sequence[RunScore]) -> list[str]:
    notes = []
    for s in scores:
        if s.missing:
            notes.append(f"TSRS skipped for {s.run.run} ({s.run.label}, n={s.run.n}): no "
                         f"single-task {s.run.label} reference for {', '.join(s.missing)}.")
        if s.out_of_range:
            notes.append(f"TSRS of {s.run.run} ({s.run.label}, n={s.run.n}) is not a "
                         f"meaningful score: on {', '.join(s.out_of_range)} a negative "
                         "normalized value puts its relative change (eq. 23) outside [-1, 1]; "
                         "eq. 23 assumes values >= 0.")
    notes += _sweep_gaps(scores)
    for run in runs:
        if len(run.results) < run.n:
            notes.append(f"{run.run}: evaluated on {len(run.results)} of its {run.n} trained "
                         "tasks; left out of TSRS and ITBS.")
        if run.pooled_targets:
            notes.append(f"{run.run}: evaluated at several target costs; its results pool them.")
    return notes + _setting_notes(runs)


def runs_table(runs: Sequence[EvalRun]) -> Table:
    """The runs the report read."""
    rows = [[Cell(r.run), Cell(r.label), Cell(str(r.n)), Cell(DASH if r.train_seed is None
                                                              else str(r.train_seed)),
             Cell(str(r.file))] for r in sorted(runs, key=lambda r: (_family_order(r.family),
                                                                      r.n, _label_order(r.label),
                                                                      r.run))]
    return Table("Eval files", ["Run", "Method", "n", "Train seed", "File"], rows,
                 text_columns=5)


# --- the report ---------------------------------------------------------------------------------


@dataclass
class Section:
    """A titled part of the report: tables, then figures, then notes."""

    title: str
    tables: list[Table] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    figures: list[tuple[str, str]] = field(default_factory=list)  # (file name, caption)


@dataclass
class Report:
    """Everything `geodt report` writes, before rendering."""

    lam: float
    sections: list[Section]
    scaling: dict[ScoreKey, dict[int, tuple[float | None, float]]]
    sweeps: dict[ScoreKey, tuple[int, list[metrics.LambdaPoint]]]
    curves: list[SweepCurve] = field(default_factory=list)


def build_report(runs: Sequence[EvalRun], lam: float = metrics.DEFAULT_LAMBDA,
                 curves: Sequence[SweepCurve] = (),
                 gradients: Sequence[GradientRun] = (), with_paper: bool = False) -> Report:
    """The tables, notes and figure data of a set of runs (and of their budget sweeps and
    gradient diagnostics); `with_paper` puts the paper's Tables 1-3 after ours."""
    metrics.check_lambda(lam)
    scores = score_runs(runs, lam)
    scale, sweeps = scaling(scores), lambda_sweeps(scores)
    ours_and_paper = ((table1, paper_table1), (table2, paper_table2))
    performance = [t for make, make_paper in ours_and_paper
                   for t in (make(runs), make_paper(runs) if with_paper else None)
                   if t is not None]
    sections = [Section("Multi-task performance", performance)] if performance else []
    conflict = table3(gradients)
    if conflict:
        tables = [conflict, paper_table3(gradients) if with_paper else None]
        sections.append(Section("Gradient conflict (App. B.2)", [t for t in tables if t]))
    singles = single_task_tables(runs)
    if singles:
        sections.append(Section("Single-task performance", singles))
    if scale:
        sections.append(Section("Scaling robustness", [scaling_table(scale, lam,
                                                                     scaling_spread(scores)),
                                                       sweep_table(sweeps)], figures=[
            (FIGURE_SCALING, "TSRS and ITBS vs the number of tasks n (Figure 2 style)"),
            (FIGURE_SWEEP, "TSRS and ITBS vs λ at the largest n (Figure 5 style)")]))
    if curves:
        methods = ", ".join(dict.fromkeys(c.label for c in curves))
        sections.append(Section("Zero-shot budget sweep", notes=[
            f"From the runs' sweep.json ({methods}): normalized reward and episode cost against "
            "the target cost, mean ± std over seeds; dashed: the dataset's largest episode cost; "
            "black: the ideal y = x."],
            figures=[(FIGURE_BUDGET, "Reward and cost vs target cost (Figure 3 style)")]))
    sections.append(Section("Runs read", [runs_table(runs)], _run_notes(runs, scores)))
    return Report(lam, sections, scale, sweeps, list(curves))


# --- rendering ----------------------------------------------------------------------------------

MARKDOWN_LEGEND = ("Marks: **bold** = safe (normalized cost <= 1, before rounding), plain = "
                   "unsafe, ***bold italic*** = best safe reward of the task column.")
LATEX_LEGEND = (r"Marks: \textbf{bold} = safe (normalized cost $\leq 1$, before rounding), "
                r"\textcolor{gray}{gray} = unsafe, \textcolor{blue}{\textbf{blue bold}} = best "
                "safe reward of the task column.")


def _flat_headers(table: Table) -> list[str]:
    """Leaf headers prefixed by their groups, e.g. "Car Run Reward" (markdown has one row)."""
    names = list(table.headers)
    for level in reversed(table.groups):
        column = 0
        for label, span in level:
            for j in range(column, column + span):
                names[j] = f"{label} {names[j]}" if label else names[j]
            column += span
    return names


def _md_cell(cell: Cell) -> str:
    text = cell.text.replace("±", "+/-").replace("|", "\\|")
    return {"safe": f"**{text}**", "best": f"***{text}***"}.get(cell.mark, text)


def markdown_table(table: Table) -> str:
    """A table as GitHub markdown, its note (and the marking legend) under it."""
    headers = _flat_headers(table)
    lines = [f"### {table.title}", "", "| " + " | ".join(headers) + " |",
             "|" + "---|" * len(headers)]
    lines += ["| " + " | ".join(_md_cell(c) for c in row) + " |" for row in table.rows]
    notes = [n for n in (table.note.replace("±", "+/-"),
                         MARKDOWN_LEGEND if table.marked else "") if n]
    return "\n".join(lines + ([""] + [f"Note: {' '.join(notes)}"] if notes else []))


def render_markdown(report: Report) -> str:
    """The report as markdown (what `geodt report` prints and writes to report.md)."""
    parts = [f"# GeoDT report\n\nNormalized scores from `geodt eval`; TSRS and ITBS with "
             f"λ = {report.lam:g}."]
    for section in report.sections:
        parts.append(f"## {section.title}")
        parts += [markdown_table(t) for t in section.tables]
        parts += [f"![{caption}]({name})" for name, caption in section.figures]
        if section.notes:
            parts.append("\n".join(f"- {n}" for n in section.notes))
    return "\n\n".join(parts) + "\n"


# Shrinks a table to the line width when it is wider, leaves it alone otherwise (graphicx).
_FIT_TO_LINE = r"\resizebox{\ifdim\width>\linewidth\linewidth\else\width\fi}{!}{%"
_TEX_SPECIAL = {"\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#",
                "_": r"\_", "{": r"\{", "}": r"\}", "~": r"\textasciitilde{}",
                "^": r"\textasciicircum{}", "±": r"$\pm$", "≤": r"$\leq$", "λ": r"$\lambda$",
                "↑": r"$\uparrow$", "↓": r"$\downarrow$", DASH: "--", "<": r"$<$", ">": r"$>$",
                "|": r"$|$"}


def tex(text: str) -> str:
    """Text escaped for LaTeX; "L_geo" becomes the paper's script L."""
    text = text.replace("<=", "≤")
    pieces = ["".join(_TEX_SPECIAL.get(ch, ch) for ch in part) for part in text.split("L_geo")]
    return r"$\mathcal{L}_{geo}$".join(pieces)


def _tex_cell(cell: Cell) -> str:
    text = tex(cell.text)
    wrap = {"safe": r"\textbf{%s}", "unsafe": r"\textcolor{gray}{%s}",
            "best": r"\textcolor{blue}{\textbf{%s}}"}.get(cell.mark, "%s")
    return wrap % text


def _tex_group_row(level: list[tuple[str, int]]) -> list[str]:
    cells, rules, column = [], [], 1
    for label, span in level:
        cells.append(rf"\multicolumn{{{span}}}{{c}}{{{tex(label)}}}" if span > 1 or label
                     else "")
        if label:
            rules.append(rf"\cmidrule(lr){{{column}-{column + span - 1}}}")
        column += span
    return [" & ".join(cells) + r" \\", " ".join(rules)]


def latex_table(table: Table) -> str:
    """A table as a LaTeX table (booktabs, xcolor, graphicx, caption, float), note under it.

    Tables stay where they are written ([H]) and their captions are unnumbered: the titles carry
    the paper's own table numbers. A table wider than the line is shrunk to fit it.
    """
    spec = "l" * table.text_columns + "c" * (len(table.headers) - table.text_columns)
    lines = [r"\begin{table}[H]", r"\centering", rf"\caption*{{{tex(table.title)}}}",
             _FIT_TO_LINE, rf"\begin{{tabular}}{{{spec}}}", r"\toprule"]
    for level in table.groups:
        lines += [line for line in _tex_group_row(level) if line]
    lines += [" & ".join(tex(h) for h in table.headers) + r" \\", r"\midrule"]
    lines += [" & ".join(_tex_cell(c) for c in row) + r" \\" for row in table.rows]
    lines += [r"\bottomrule", r"\end{tabular}}"]
    notes = [n for n in (tex(table.note), LATEX_LEGEND if table.marked else "") if n]
    if notes:
        lines.append(r"\par\smallskip{\footnotesize " + " ".join(notes) + "}")
    return "\n".join(lines + [r"\end{table}"])


def render_latex(report: Report) -> str:
    """The report as a standalone LaTeX document; figures are the PNGs next to it."""
    parts = [r"\documentclass{article}", r"\usepackage[margin=2cm]{geometry}",
             r"\usepackage{booktabs,graphicx,xcolor,caption,float}", r"\begin{document}",
             rf"\section*{{GeoDT report}} Normalized scores from \texttt{{geodt eval}}; TSRS and "
             rf"ITBS with $\lambda = {report.lam:g}$."]
    for section in report.sections:
        parts.append(rf"\subsection*{{{tex(section.title)}}}")
        parts += [latex_table(t) for t in section.tables]
        parts += [rf"\begin{{figure}}[H]\centering\includegraphics[width=\linewidth]{{{name}}}"
                  rf"\caption*{{{tex(caption)}}}\end{{figure}}"
                  for name, caption in section.figures]
        if section.notes:
            items = "\n".join(rf"\item {tex(n)}" for n in section.notes)
            parts.append(rf"\begin{{itemize}}{items}\end{{itemize}}")
    return "\n\n".join(parts + [r"\end{document}"]) + "\n"


# --- figures ------------------------------------------------------------------------------------


def _figure(rows: int) -> tuple[Any, Any]:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    figure = Figure(figsize=(10, 3.4 * rows), layout="constrained")
    FigureCanvasAgg(figure)
    return figure, figure.subplots(rows, 2, squeeze=False)


def _save(figure: Any, path: Path) -> Path:
    with atomic_path(path) as tmp:
        figure.savefig(tmp, format="png", dpi=110)
    return path


def _families(keys: Iterable[ScoreKey]) -> list[str]:
    return sorted({family for _, family in keys}, key=_family_order)


def _colors(keys: Iterable[ScoreKey]) -> dict[str, str]:
    """One color per method label, the same in every panel."""
    labels = sorted({label for label, _ in keys}, key=_label_order)
    return {label: f"C{i % 10}" for i, label in enumerate(labels)}


def _line(ax: Any, xs: Sequence[float], ys: Sequence[float | None], label: str,
          color: str) -> None:
    """One method's line; a method without values (no references) is left out."""
    if any(y is not None for y in ys):
        ax.plot(xs, [math.nan if y is None else y for y in ys], marker="o", label=label,
                color=color)


def _finish(ax: Any, title: str, xlabel: str, ticks: Sequence[float]) -> None:
    ax.set(title=title, xlabel=xlabel)
    ax.grid(alpha=0.3)
    if ax.get_lines():
        ax.set_xticks(list(ticks))
        ax.legend(fontsize="small")
    else:
        ax.text(0.5, 0.5, "no single-task references", ha="center", va="center",
                transform=ax.transAxes)


def _ideal_tsrs(ax: Any) -> None:
    """The ideal reference of a TSRS axis that has data: 1, the single-task level."""
    if ax.get_lines():
        ax.axhline(1.0, color="gray", linestyle="--", linewidth=1, label="ideal (TSRS = 1)")


def plot_scaling(table: dict[ScoreKey, dict[int, tuple[float | None, float]]],
                 path: Path) -> Path:
    """Figure 2 style: TSRS and ITBS vs n, one line per method, one row per robot family."""
    families, colors = _families(table), _colors(table)
    figure, axes = _figure(len(families))
    for (tsrs_ax, itbs_ax), family in zip(axes, families, strict=True):
        ticks: set[int] = set()
        for (label, fam), by_n in table.items():
            if fam == family:
                ns = list(by_n)
                ticks.update(ns)
                _line(tsrs_ax, ns, [by_n[n][0] for n in ns], label, colors[label])
                _line(itbs_ax, ns, [by_n[n][1] for n in ns], label, colors[label])
        _ideal_tsrs(tsrs_ax)
        for ax, name in ((tsrs_ax, "TSRS (higher is better)"), (itbs_ax, "ITBS (lower is better)")):
            _finish(ax, f"{family.capitalize()}: {name}", "number of tasks n", sorted(ticks))
    return _save(figure, path)


def plot_sweep(sweeps: dict[ScoreKey, tuple[int, list[metrics.LambdaPoint]]],
               path: Path) -> Path:
    """Figure 5 style: TSRS and ITBS vs lambda at the largest n, one line per method."""
    families, colors = _families(sweeps), _colors(sweeps)
    figure, axes = _figure(len(families))
    for (tsrs_ax, itbs_ax), family in zip(axes, families, strict=True):
        n = 0
        for (label, fam), (n_top, points) in sweeps.items():
            if fam == family:
                n = n_top
                lams = [p.lam for p in points]
                _line(tsrs_ax, lams, [p.tsrs for p in points], label, colors[label])
                _line(itbs_ax, lams, [p.itbs for p in points], label, colors[label])
        _ideal_tsrs(tsrs_ax)
        for ax, name in ((tsrs_ax, "TSRS"), (itbs_ax, "ITBS")):
            _finish(ax, f"{family.capitalize()} (n={n}): {name} vs λ", "λ",
                    metrics.SWEEP_LAMBDAS)
    return _save(figure, path)


def merge_seed_curves(curves: Sequence[SweepCurve]) -> list[SweepCurve]:
    """One curve per method and task: the curves of several runs (training seeds) with the same
    targets become their mean, with the population std over the runs' means as the spread and
    the run count in the label; a curve without such siblings is kept as it is."""
    groups: dict[tuple, list[SweepCurve]] = defaultdict(list)
    for curve in curves:
        groups[(curve.label, curve.robot, curve.task, curve.targets)].append(curve)
    merged = []
    for (label, robot, task, targets), runs in groups.items():
        if len(runs) == 1:
            merged.append(runs[0])
            continue
        merged.append(SweepCurve(f"{label} ({len(runs)} runs)", robot, task, targets,
                                 _over_runs([r.reward for r in runs]),
                                 _over_runs([r.cost for r in runs]),
                                 max(r.max_episode_cost for r in runs)))
    return merged


def _over_runs(points: list[tuple[tuple[float, float], ...]]) -> tuple[tuple[float, float], ...]:
    """Per target: the mean over runs (two or more) of their means, and the population std of
    those means (`_mean_and_spread`)."""
    per_target = zip(*([mean for mean, _ in run] for run in points), strict=True)
    return tuple(_mean_and_spread(means) for means in per_target)


def plot_budget_sweep(curves: Sequence[SweepCurve], path: Path) -> Path:
    """Figure 3 style: per task, normalized reward and episode cost against the target cost,
    one line per method (`merge_seed_curves`: with several runs, their mean and the std over
    them; with one, the std over its seeds or episodes)."""
    curves = merge_seed_curves(curves)
    tasks = sorted({(c.robot, c.task) for c in curves},
                   key=lambda rt: (ROBOTS.index(rt[0]), TABLE_TASKS.index(rt[1])))
    colors = _colors((c.label, c.robot) for c in curves)
    figure, axes = _figure(len(tasks))
    for (reward_ax, cost_ax), (robot, task) in zip(axes, tasks, strict=True):
        mine = [c for c in curves if (c.robot, c.task) == (robot, task)]
        for curve in mine:
            for ax, values in ((reward_ax, curve.reward), (cost_ax, curve.cost)):
                mean, std = (np.array(v) for v in zip(*values, strict=True))
                ax.plot(curve.targets, mean, marker="o", label=curve.label,
                        color=colors[curve.label])
                ax.fill_between(curve.targets, mean - std, mean + std, alpha=0.15,
                                color=colors[curve.label])
        top = max(max(c.targets) for c in mine)
        cost_ax.plot([0, top], [0, top], color="black", linewidth=1, label="ideal (y = x)")
        for ax, name in ((reward_ax, "normalized reward"), (cost_ax, "episode cost")):
            ax.axvline(max(c.max_episode_cost for c in mine), color="gray", linestyle="--",
                       label="dataset max episode cost")
            ax.set(title=f"{robot.capitalize()} {task.capitalize()}: {name}",
                   xlabel="target cost")
            ax.grid(alpha=0.3)
            ax.legend(fontsize="small")
    return _save(figure, path)


# --- the command --------------------------------------------------------------------------------


def plot_task_sweeps(path: Path, result: dict[str, Any]) -> list[Path]:
    """One PNG per task beside the sweep file `path` holding `result`."""
    curves = parse_sweep(path, result)
    return [plot_budget_sweep([curve], path.parent / f"sweep-{env_id}.png")
            for env_id, curve in zip(result["tasks"], curves, strict=True)]


@dataclass
class ReportOutput:
    """What `write_report` produced: the markdown text and the files written."""

    markdown: str
    files: list[Path]


def write_report(run_dirs: Sequence[str | Path], out: str | Path = DEFAULT_OUT,
                 fmt: str = "markdown", lam: float = metrics.DEFAULT_LAMBDA,
                 with_paper: bool = False) -> ReportOutput:
    """Read the runs' eval results; write report.md and/or report.tex and the PNGs to `out`
    (`with_paper`: the paper's Tables 1-3 after ours)."""
    if fmt not in FORMATS:
        raise ValueError(f"--format: {fmt!r}; expected one of {', '.join(FORMATS)}")
    metrics.check_lambda(lam)
    runs = load_runs(run_dirs)
    report = build_report(runs, lam, load_sweeps(run_dirs), load_gradients(runs), with_paper)
    out = Path(out)
    markdown = render_markdown(report)
    check_destination(out, *report_files(report, fmt))  # before any file is written
    files = []
    if fmt in ("markdown", "both"):
        write_text_atomic(out / "report.md", markdown)
        files.append(out / "report.md")
    if fmt in ("latex", "both"):
        write_text_atomic(out / "report.tex", render_latex(report))
        files.append(out / "report.tex")
    if report.scaling:
        files += [plot_scaling(report.scaling, out / FIGURE_SCALING),
                  plot_sweep(report.sweeps, out / FIGURE_SWEEP)]
    if report.curves:
        files.append(plot_budget_sweep(report.curves, out / FIGURE_BUDGET))
    return ReportOutput(markdown, files)


def report_files(report: Report, fmt: str) -> list[str]:
    """The names `write_report` writes into its folder, in the order it writes them."""
    names = [name for name, wanted in (("report.md", fmt in ("markdown", "both")),
                                       ("report.tex", fmt in ("latex", "both"))) if wanted]
    names += [FIGURE_SCALING, FIGURE_SWEEP] if report.scaling else []
    return names + ([FIGURE_BUDGET] if report.curves else [])
