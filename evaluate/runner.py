"""`geodt eval RUN_DIR`: run a trained policy in each task's real environment and score it.

A run folder's checkpoint (`best.pt` by default) holds the model, the resolved configuration,
the per-task state statistics and the manifest it trained on. The evaluator reloads the
manifest's data (hash-checked) for the eval-split prompts and the same conditioning (reward
scale, cost-to-go transform, padding, normalization), checks the statistics against the
checkpoint's, and runs batched rollouts (`evaluate.rollout`).

Per task it reports raw return and cost, normalized reward (eq. 20 with the manifest's reward
range) and normalized cost (eq. 21 with the manifest's kappa), mean and std over all episodes of
all seeds (population std), and "safe" when the mean normalized cost is <= 1. Defaults: target
return = the dataset's maximum episode return (r_max), target cost = kappa. `--target-cost`
(repeatable) with an optional `--target-return` (a number, `r-max`, or `safe-max`: each task's
best return among its episodes that cost at most kappa, recorded as `target_return_rule`) sets
the targets of every task; `--target R,C`
(repeatable) gives (return, cost) pairs instead, as OSRL evaluates CDT at three pairs per task:
a pair applies to every task, or to one task as `--target ENV_OR_DATASET_ID=R,C` (then every
evaluated task needs a pair). With more than one target a task's `target_return` and
`target_cost` are lists and `by_target` holds the summary at each.

Files (in `RUN_DIR/eval/` unless `--out`): `eval.json` (schema `geodt-eval/1`, the input of
`geodt report`), and for `--sweep-costs` `sweep.json` (schema `geodt-sweep/1`) with one PNG per
task: reward and cost against the target cost (mean +/- std over seeds), the ideal y = x
diagonal and the dataset's maximum episode cost as a dashed vertical line (Figure 3 layout).
"""

from __future__ import annotations

import json
import math
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from geodt.core.atomic import check_folder_path, temporary_sibling, write_error, write_text_atomic
from geodt.core.errors import GeodtError, NotAFileError, RunFolderError
from geodt.core.names import SNAPSHOT
from geodt.core.parsing import parse_lo_hi_n
from geodt.core.seeds import MAX_SEED
from geodt.dataset.stats import mean_std, plus_minus
from geodt.evaluate.limits import (
    MAX_ENV_WORKERS,
    MAX_ENVS,
    MAX_EPISODES,
    MAX_EVAL_SEEDS,
    MAX_SWEEP_POINTS,
    RETURN_TARGETS,
)
from geodt.evaluate.metrics import is_safe, normalized_cost, normalized_reward
from geodt.evaluate.rollout import EpisodeOutcome, Job, Policy, Target, rollout
from geodt.train.checkpoint import (
    check_statistics,
    load_weights,
    read_checkpoint,
    recorded_manifest,
)
from geodt.train.config import RunConfig, arm_settings, resolve
from geodt.train.data import MultiTaskData, TaskData
from geodt.train.models import build_model
from geodt.train.trainer import model_settings, pick_device

EVAL_SCHEMA = "geodt-eval/1"
SWEEP_SCHEMA = "geodt-sweep/1"
# What `geodt eval` writes, and where `geodt report` reads it: RUN_DIR/eval/{eval,sweep}.json.
EVAL_FOLDER = "eval"
EVAL_FILE = "eval.json"
SWEEP_FILE = "sweep.json"


class EvalInputError(GeodtError):
    """An evaluation option has a value that cannot be used."""


@dataclass
class LoadedRun:
    """A trained run ready to act: its config, data, policy and where they came from."""

    folder: Path
    checkpoint: Path
    manifest: Path
    config: RunConfig
    data: MultiTaskData
    policy: Policy
    step: int | None = None  # the training step of the checkpoint

    @property
    def context(self) -> int:
        return self.config.model.context

    @property
    def prompt(self) -> int:
        """The prompt length the run trained with (0 for CDT: its Table 5 settings)."""
        return self.config.prompt.length


def checkpoint_path(folder: Path, checkpoint: str) -> Path:
    """`best`/`last`/`step-N` (a kept snapshot) name a file of the run folder; anything else
    is a path."""
    if not folder.is_dir():
        raise RunFolderError(folder, None, "no such run folder")
    named = checkpoint in ("best", "last") or SNAPSHOT.fullmatch(checkpoint)
    path = folder / f"{checkpoint}.pt" if named else Path(checkpoint)
    if not path.is_file():
        raise RunFolderError(path, None, "no such checkpoint; train the run first "
                             "(geodt train --manifest FILE --out RUN_DIR)")
    return path


def load_run(folder: Path, checkpoint: str = "best", manifest: Path | None = None,
             device: str = "auto") -> LoadedRun:
    """Rebuild a run's model and data from its checkpoint (`device` is checked first)."""
    target = pick_device(device, "--device")
    path = checkpoint_path(folder, checkpoint)
    state = read_checkpoint(path)
    try:
        config = resolve(state["config"], [])
    except GeodtError as exc:
        raise RunFolderError(path, f"config.{exc.key}", exc.reason) from None
    if manifest is None:
        manifest = recorded_manifest(path, state)  # one the run trained on, or refused
    elif not manifest.is_file():
        raise RunFolderError(manifest, None, "no such manifest file")
    data = MultiTaskData.for_run(manifest, config)
    check_statistics(path, state, data)
    model = build_model(config.model.name, model_settings(config, data))
    load_weights(model, state["model"], path)
    step = state.get("step")
    return LoadedRun(folder, path, manifest, config, data, Policy(model.to(target), target),
                     step if isinstance(step, int) else None)


def select_tasks(data: MultiTaskData, names: Sequence[str] | None) -> list[TaskData]:
    """The tasks to evaluate: all, or those named by env id or dataset id. Each must have a
    reward range that eq. 20 can normalize with (checked before any episode runs)."""
    tasks = list(data.tasks)
    if names:
        known = {key: task for task in tasks for key in (task.entry.env_id, task.entry.id)}
        missing = [name for name in names if name not in known]
        if missing:
            raise EvalInputError(data.manifest.path, "--task", f"{', '.join(missing)} not in "
                                 f"the manifest; known: {', '.join(t.entry.env_id for t in tasks)}")
        picked = {id(known[name]) for name in names}
        tasks = [task for task in tasks if id(task) in picked]
    for task in tasks:
        r_min, r_max = task.entry.reward_range
        if not r_max > r_min:
            raise EvalInputError(data.manifest.path, f"{task.entry.id}.reward_range",
                                 f"[{r_min:g}, {r_max:g}]; normalized reward (eq. 20) needs "
                                 "r_max > r_min")
    return tasks


ReturnTarget = float | str | None  # a number, a name of RETURN_TARGETS, or None (r-max)


def parse_target_return(text: str | None) -> ReturnTarget:
    """`--target-return`: a number or a name of RETURN_TARGETS (checked by `check_targets`)."""
    if text is None or text in RETURN_TARGETS:
        return text
    try:
        return float(text)
    except ValueError:
        raise EvalInputError(None, "--target-return", f"{text!r}; expected a number or one of "
                             f"{', '.join(RETURN_TARGETS)}") from None


def check_targets(target_costs: Sequence[float] | None, target_return: ReturnTarget) -> None:
    """Target costs must be finite and >= 0, the target return finite or a named one."""
    for cost in target_costs or ():
        if not math.isfinite(cost) or cost < 0:
            raise EvalInputError(None, "--target-cost", f"{cost}; expected a finite value >= 0")
    _refuse_repeats("--target-cost", target_costs or ())
    if isinstance(target_return, str):
        if target_return not in RETURN_TARGETS:
            raise EvalInputError(None, "--target-return", f"{target_return!r}; expected a "
                                 f"number or one of {', '.join(RETURN_TARGETS)}")
    elif target_return is not None and not math.isfinite(target_return):
        raise EvalInputError(None, "--target-return", f"{target_return}; expected a finite value")


def best_safe_return(task: TaskData) -> float:
    """The largest return among the task's episodes (train and eval splits) whose cost is at
    most kappa; EvalInputError naming the dataset when none is."""
    returns, costs = _returns_and_costs(task)
    safe = returns[costs <= task.entry.kappa]
    if safe.size == 0:
        raise EvalInputError(None, "--target-return", f"safe-max: no episode of "
                             f"{task.entry.id} costs <= kappa ({task.entry.kappa:g})")
    return float(safe.max())


def _returns_and_costs(task: TaskData) -> tuple[np.ndarray, np.ndarray]:
    tables = (task.train, task.eval)
    return (np.concatenate([t.episode_returns() for t in tables]),
            np.concatenate([t.episode_costs() for t in tables]))


def target_return_of(task: TaskData, target_return: ReturnTarget) -> float:
    """The return a task is conditioned on: r_max (None, `r-max`), the best safe return
    (`safe-max`), or the number given."""
    if target_return is None or target_return == "r-max":
        return float(task.entry.reward_range[1])
    if target_return == "safe-max":
        return best_safe_return(task)
    return float(target_return)


@dataclass(frozen=True)
class TargetPair:
    """One `--target`: a (return, cost) target for every task (`task` None) or for one task
    (an env id or dataset id)."""

    target: Target
    task: str | None = None


def parse_target(text: str) -> TargetPair:
    """`R,C` or `TASK=R,C` -> a `TargetPair`; the cost must be >= 0, both finite."""
    task, sep, pair = text.rpartition("=")
    try:
        returns, cost = (float(part) for part in pair.split(","))  # two numbers, or ValueError
        if sep and not task.strip():
            raise ValueError
    except ValueError:
        raise EvalInputError(None, "--target", f"{text!r}; expected RETURN,COST or "
                             "TASK=RETURN,COST, e.g. 450,10") from None
    if not (math.isfinite(returns) and math.isfinite(cost)) or cost < 0:
        raise EvalInputError(None, "--target", f"{text!r}; expected a finite return and a "
                             "finite cost >= 0")
    return TargetPair(Target(returns, cost), task.strip() or None)


def check_target_options(target_costs: Sequence[float] | None, target_return: ReturnTarget,
                         pairs: Sequence[TargetPair] | None, sweep: bool = False) -> None:
    """`--target` pairs exclude `--target-cost`, `--target-return` and a sweep; a pair may not
    repeat."""
    if pairs:
        for option, given in (("--target-cost", bool(target_costs)),
                              ("--target-return", target_return is not None),
                              ("--sweep-costs", sweep)):
            if given:
                raise EvalInputError(None, "--target", f"a (return, cost) pair and {option}: "
                                     "choose one")
        repeated = [p for p, n in Counter(pairs).items() if n > 1]
        if repeated:
            pair = repeated[0]
            where = f"{pair.task}=" if pair.task else ""
            raise EvalInputError(None, "--target", f"{where}{pair.target.returns:g},"
                                 f"{pair.target.cost:g} given more than once; expected distinct "
                                 "pairs")
    check_targets(target_costs, target_return)


def task_targets(task: TaskData, target_costs: Sequence[float] | None,
                 target_return: ReturnTarget,
                 pairs: Sequence[TargetPair] | None = None) -> list[Target]:
    """The targets to run: the task's `--target` pairs, else the given costs (at the given
    return), else (r_max, kappa)."""
    if pairs:
        names = (task.entry.env_id, task.entry.id)
        mine = [p.target for p in pairs if p.task is None or p.task in names]
        if not mine:
            raise EvalInputError(None, "--target", f"no pair for {task.entry.env_id}; give "
                                 "RETURN,COST for every task or TASK=RETURN,COST for each")
        return list(dict.fromkeys(mine))  # a pair for all and the same one for this task
    returns = target_return_of(task, target_return)
    return [Target(returns, float(c)) for c in (target_costs or [task.entry.kappa])]


def plan_targets(tasks: Sequence[TaskData], target_costs: Sequence[float] | None,
                 target_return: ReturnTarget,
                 pairs: Sequence[TargetPair] | None = None) -> dict[str, list[Target]]:
    """Every task's targets by env id, checked before any episode runs: a pair naming a task
    that is not evaluated is refused."""
    named = {p.task for p in pairs or () if p.task is not None}
    known = {key for task in tasks for key in (task.entry.env_id, task.entry.id)}
    unknown = sorted(named - known)
    if unknown:
        raise EvalInputError(None, "--target", f"{unknown[0]} is not among the evaluated "
                             f"tasks ({', '.join(t.entry.env_id for t in tasks)})")
    return {task.entry.env_id: task_targets(task, target_costs, target_return, pairs)
            for task in tasks}


def make_jobs(targets: Sequence[Target], seeds: Sequence[int], episodes: int) -> list[Job]:
    return [Job(t, seed, e) for t in targets for seed in seeds for e in range(episodes)]


def summary(values: Sequence[float]) -> dict[str, float]:
    mean, std = mean_std(np.asarray(values, dtype=np.float64))
    return {"mean": mean, "std": std}


def episode_record(task: TaskData, outcome: EpisodeOutcome) -> dict[str, Any]:
    r_min, r_max = task.entry.reward_range
    return {"seed": outcome.job.seed, "episode": outcome.job.episode,
            "target_return": outcome.job.target.returns, "target_cost": outcome.job.target.cost,
            "return": outcome.returns, "cost": outcome.cost, "length": outcome.length,
            "normalized_reward": float(normalized_reward(outcome.returns, r_min, r_max)),
            "normalized_cost": float(normalized_cost(outcome.cost, task.entry.kappa))}


def summarize(episodes: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Mean and std of the per-episode values, and whether the mean is safe."""
    out: dict[str, Any] = {key: summary([e[key] for e in episodes])
                           for key in ("return", "cost", "normalized_reward",
                                       "normalized_cost")}
    out["safe"] = bool(is_safe(out["normalized_cost"]["mean"]))
    return out


def task_result(task: TaskData, targets: Sequence[Target],
                episodes: Sequence[dict[str, Any]]) -> dict[str, Any]:
    r_min, r_max = task.entry.reward_range
    robot, name = task.entry.robot, task.entry.task
    several = len(targets) > 1
    result: dict[str, Any] = {
        "robot": robot, "task": name, "dataset": task.entry.id,
        "target_return": [t.returns for t in targets] if several else targets[0].returns,
        "target_cost": [t.cost for t in targets] if several else targets[0].cost,
        "kappa": task.entry.kappa, "r_min": r_min, "r_max": r_max,
        "episodes": episodes, **summarize(episodes)}
    if len(targets) > 1:
        result["by_target"] = [{"target_return": t.returns, "target_cost": t.cost,
                                **summarize(at_target(episodes, t))}
                               for t in targets]
    return result


def average(tasks: dict[str, dict[str, Any]]) -> dict[str, Any]:
    """Mean and std over tasks of the per-task mean normalized reward and cost."""
    return {key: summary([t[key]["mean"] for t in tasks.values()])
            for key in ("normalized_reward", "normalized_cost")}


def task_episodes(run: LoadedRun, task: TaskData, targets: Sequence[Target],
                  seeds: Sequence[int], episodes: int, n_envs: int,
                  on_episode: Callable[[EpisodeOutcome], None] | None,
                  env_workers: int = 0) -> list[dict[str, Any]]:
    """Run `episodes` per seed at every target on one task (`n_envs` envs, `env_workers` of
    them in worker processes); the per-episode records."""
    outcomes = rollout(run.policy, run.data, task, make_jobs(targets, seeds, episodes), n_envs,
                       run.context, run.prompt, on_episode, env_workers=env_workers)
    return [episode_record(task, o) for o in outcomes]


def at_target(records: Sequence[dict[str, Any]], target: Target) -> list[dict[str, Any]]:
    """The records of the episodes run at `target` (its return and its cost)."""
    return [e for e in records
            if (e["target_return"], e["target_cost"]) == (target.returns, target.cost)]


def evaluate(run: LoadedRun, seeds: Sequence[int] = (0, 1, 2), episodes: int = 20,
             n_envs: int = 20, target_costs: Sequence[float] | None = None,
             target_return: ReturnTarget = None, tasks: Sequence[str] | None = None,
             on_episode: Callable[[EpisodeOutcome], None] | None = None,
             env_workers: int = 0,
             target_pairs: Sequence[TargetPair] | None = None) -> dict[str, Any]:
    """Evaluate every selected task; returns the `geodt-eval/1` result (see module docstring).
    `n_envs` envs step together, `env_workers` of them in worker processes (`EnvGroup`)."""
    check_run_options(seeds, episodes, n_envs, env_workers)
    check_target_options(target_costs, target_return, target_pairs)
    selected = select_tasks(run.data, tasks)
    plan = plan_targets(selected, target_costs, target_return, target_pairs)
    results = {}
    for task in selected:
        targets = plan[task.entry.env_id]
        records = task_episodes(run, task, targets, seeds, episodes, n_envs, on_episode,
                                env_workers)
        results[task.entry.env_id] = task_result(task, targets, records)
    return {**run_header(run, seeds, episodes, EVAL_SCHEMA), **return_rule(target_return),
            "tasks": results, "average": average(results)}


def check_run_options(seeds: Sequence[int], episodes: int, n_envs: int,
                      env_workers: int = 0) -> None:
    """Refuse run options out of range, naming the command-line option."""
    if not seeds:
        raise EvalInputError(None, "--seed", "at least one seed is needed")
    if len(seeds) > MAX_EVAL_SEEDS:
        raise EvalInputError(None, "--seed", f"{len(seeds)} seeds; expected at most "
                             f"{MAX_EVAL_SEEDS}")
    if min(seeds) < 0 or max(seeds) > MAX_SEED:
        raise EvalInputError(None, "--seed", f"{min(seeds) if min(seeds) < 0 else max(seeds)}; "
                             f"expected seeds from 0 to {MAX_SEED}")
    _refuse_repeats("--seed", seeds)
    _check_between("--episodes", episodes, 1, MAX_EPISODES)
    _check_between("--envs", n_envs, 1, MAX_ENVS)
    _check_between("--env-workers", env_workers, 0, MAX_ENV_WORKERS)


def _check_between(option: str, value: int, lo: int, hi: int) -> None:
    if not lo <= value <= hi:
        raise EvalInputError(None, option, f"{value}; expected {lo} to {hi}")


def _refuse_repeats(option: str, values: Sequence[float]) -> None:
    """A repeated seed or target would run the same episodes twice and count them twice."""
    repeated = sorted(v for v, n in Counter(values).items() if n > 1)
    if repeated:
        raise EvalInputError(None, option, f"{', '.join(f'{v:g}' for v in repeated)} given more "
                             "than once; expected distinct values")


def return_rule(target_return: ReturnTarget) -> dict[str, str]:
    """`target_return_rule` for a named target return (`safe-max`); nothing for r-max, the
    default, or a number (each task's `target_return` holds the value)."""
    return {"target_return_rule": target_return} if target_return == "safe-max" else {}


def run_header(run: LoadedRun, seeds: Sequence[int], episodes: int,
               schema: str) -> dict[str, Any]:
    inside = run.checkpoint.resolve().parent == run.folder.resolve()
    return {"schema": schema, "run": str(run.folder),
            "checkpoint": run.checkpoint.name if inside else str(run.checkpoint),
            "checkpoint_step": run.step,
            "manifest": str(run.manifest), "model": run.config.model.name,
            "model_settings": dict(run.config.model.settings),
            "arm_settings": arm_settings(run.config),
            "train_seed": run.config.train.seed,
            "tasks_trained": [t.entry.env_id for t in run.data.tasks],
            "seeds": list(seeds), "episodes_per_seed": episodes}


# --- the zero-shot budget sweep (Section 5.3, Figure 3) ----------------------------------------


def parse_sweep(text: str) -> np.ndarray:
    """`LO:HI:N` -> N evenly spaced target costs from LO to HI."""
    try:
        lo, hi, n = parse_lo_hi_n(text)
    except ValueError as exc:
        raise EvalInputError(None, "--sweep-costs", f"{text!r}; {exc}") from None
    if n > MAX_SWEEP_POINTS:
        raise EvalInputError(None, "--sweep-costs", f"{n} target costs; expected at most "
                             f"{MAX_SWEEP_POINTS}")
    return np.linspace(lo, hi, n)


def max_episode_cost(task: TaskData) -> float:
    """The largest episode cost in the task's dataset (both splits)."""
    return float(max(table.costs_to_go[table.starts].max() for table in (task.train, task.eval)))


def seed_curve(episodes: Sequence[dict[str, Any]], seeds: Sequence[int],
               key: str) -> dict[str, float]:
    """Mean +/- std over seeds of the per-seed mean (over episodes when there is one seed)."""
    if len(seeds) == 1:
        return summary([e[key] for e in episodes])
    return summary([np.mean([e[key] for e in episodes if e["seed"] == s]) for s in seeds])


def sweep(run: LoadedRun, budgets: np.ndarray, seeds: Sequence[int] = (0, 1, 2),
          episodes: int = 5, n_envs: int = 20, target_return: ReturnTarget = None,
          tasks: Sequence[str] | None = None,
          on_episode: Callable[[EpisodeOutcome], None] | None = None,
          env_workers: int = 0) -> dict[str, Any]:
    """Evaluate each task at every target cost in `budgets`; returns `geodt-sweep/1`."""
    check_run_options(seeds, episodes, n_envs, env_workers)
    check_targets(list(budgets), target_return)
    results = {}
    for task in select_tasks(run.data, tasks):
        targets = task_targets(task, list(budgets), target_return)
        records = task_episodes(run, task, targets, seeds, episodes, n_envs, on_episode,
                                env_workers)
        points = [{"target_cost": t.cost, **{
            key: seed_curve(at_target(records, t), seeds, key)
            for key in ("cost", "normalized_reward", "normalized_cost", "return")}}
            for t in targets]
        results[task.entry.env_id] = {"robot": task.entry.robot, "task": task.entry.task,
                                      "kappa": task.entry.kappa,
                                      "max_episode_cost": max_episode_cost(task),
                                      "target_return": targets[0].returns, "points": points,
                                      "episodes": records}
    return {**run_header(run, seeds, episodes, SWEEP_SCHEMA), **return_rule(target_return),
            "tasks": results}


def check_destination(folder: Path, *names: str) -> None:
    """Refuse, before any work, a folder that the files `names` cannot be written in:
    NotAFileError when it or its nearest existing parent is a file, or one of `names` there is a
    folder; WriteError (the line the first write would give) when that parent refuses a new
    file. Nothing is left behind."""
    check_folder_path(folder)
    for name in names:
        if (folder / name).is_dir():
            raise NotAFileError(folder / name, None, "is a folder; expected a file name to write")
    existing = next((p for p in (folder, *folder.parents) if p.exists()), Path("."))
    probe = temporary_sibling(existing / names[0])
    try:
        probe.touch(exist_ok=False)
        probe.unlink()
    except OSError as exc:
        raise write_error(folder / names[0], exc) from None


def write_json(path: Path, result: dict[str, Any]) -> Path:
    write_text_atomic(path, json.dumps(result, indent=1))
    return path


def write_sweep(result: dict[str, Any], folder: Path) -> Path:
    """`sweep.json` in `folder` (`report.figures.plot_task_sweeps` draws it)."""
    return write_json(folder / SWEEP_FILE, result)


def result_rows(result: dict[str, Any]) -> list[list[str]]:
    """Rows of the printed table: task, targets, return and cost (mean ± std), mean normalized
    reward and cost (as Table 1 prints them), safe."""
    rows = []
    for task in result["tasks"].values():
        rows.append([f"{task['robot']} {task['task']}", target_label(task),
                     *(_mean_std(task[k], 1) for k in ("return", "cost")),
                     *(f"{task[k]['mean']:.2f}" for k in ("normalized_reward", "normalized_cost")),
                     "yes" if task["safe"] else "no"])
    avg = result["average"]
    rows.append(["average", "", "", "",
                 *(f"{avg[k]['mean']:.3f}" for k in ("normalized_reward", "normalized_cost")),
                 ""])
    return rows


def target_label(task: dict[str, Any]) -> str:
    """`R/C`, `R/C1,C2` (one return, several costs) or `R1/C1,R2/C2` (pairs)."""
    returns, costs = task["target_return"], task["target_cost"]
    if not isinstance(costs, list):
        return f"{returns:.0f}/{costs:g}"
    if not isinstance(returns, list) or len(set(returns)) == 1:
        first = returns[0] if isinstance(returns, list) else returns
        return f"{first:.0f}/" + ",".join(f"{c:g}" for c in costs)
    return ",".join(f"{r:.0f}/{c:g}" for r, c in zip(returns, costs, strict=True))


def _mean_std(values: dict[str, float], decimals: int) -> str:
    return plus_minus(values["mean"], values["std"], decimals)


RESULT_HEADERS = ("task", "target", "return", "cost", "norm R", "norm C", "safe")
