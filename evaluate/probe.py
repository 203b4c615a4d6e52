"""What a trained policy's actions respond to, measured on windows of its own datasets.

For each task, `n` windows (and, for prompted models, prompts) are drawn from the task's held-out
split as training draws them, and the policy's mean action at each window's last step is
computed as it acts (`Policy`). Then one input is changed at a time and the mean absolute change
of the action (over windows and action dims; actions lie in [-1, 1]) is reported:

- `cost_to_go`: every cost-to-go of the window set to 0, against every one set to the task's
  largest episode cost (the data's whole range of budgets; kappa when that is smaller);
- `return_to_go`: the same with 0 against the task's largest episode return;
- `states`: the windows' states given to other windows of the task (a shuffle): how much the
  policy reads the state, a yardstick for the two above;
- `prompt_same`: another prompt draw of the same task, `prompt_other`: prompts of the other
  tasks (mean over them); both None for a run trained without prompts (0 for a model that is
  given prompts and ignores them, as CDT does), `prompt_other` also None for a single-task run.
  A prompt that identifies its task moves the action more for another task's prompt than for
  another draw of its own.

`fit` is the mean absolute difference between the action at the logged inputs and the logged
action. A cost-conditioned policy whose `cost_to_go` change is small next to `states` barely
uses its budget: it will not brake when asked for a low cost.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from geodt.evaluate.runner import EvalInputError, LoadedRun, max_episode_cost
from geodt.train.config import MAX_BATCH, MAX_BATCH_STEPS, check_seed

__all__ = ["PROBE_FILE", "TaskProbe", "check_probe_options", "probe", "probe_result"]

PROBE_SCHEMA = "geodt-probe/1"
PROBE_FILE = "probe.json"

Arrays = dict[str, np.ndarray]


@dataclass(frozen=True)
class TaskProbe:
    """Mean absolute action change per changed input, for one task (see the module doc)."""

    task: str
    windows: int
    fit: float
    cost_to_go: float
    return_to_go: float
    states: float
    prompt_same: float | None
    prompt_other: float | None


def _change(act: Callable[[Arrays], np.ndarray], batch: Arrays, base: np.ndarray,
            **replaced: np.ndarray) -> float:
    """Mean |action - base| with the named arrays of `batch` replaced."""
    return float(np.abs(act({**batch, **replaced}) - base).mean())


def _prompt_of(batch: Arrays) -> Arrays:
    return {key: value for key, value in batch.items() if key.startswith("prompt_")}


def _to_go_change(act: Callable[[Arrays], np.ndarray], batch: Arrays, key: str,
                  high: float) -> float:
    """Action change between every `key` entry at 0 and every one at `high` (model units)."""
    at_zero = act({**batch, key: np.zeros_like(batch[key])})
    return _change(act, batch, at_zero, **{key: np.full_like(batch[key], high)})


def check_probe_options(n: int, seed: int, run: LoadedRun | None = None) -> None:
    """`--windows` in [2, MAX_BATCH] (with `run`: at most MAX_BATCH_STEPS steps of its windows
    and prompts, drawn at once as a training batch is) and `--seed` in [0, 2**32)."""
    if not 2 <= n <= MAX_BATCH:
        raise EvalInputError(None, "--windows", f"expected 2 to {MAX_BATCH} windows per task, "
                             f"got {n}")
    check_seed(seed, "--seed", EvalInputError)
    if run is None:
        return
    steps = n * (run.context + run.prompt)
    if steps > MAX_BATCH_STEPS:
        raise EvalInputError(None, "--windows", f"{n} windows of {run.context} steps and a "
                             f"{run.prompt}-step prompt are {steps} steps; expected <= "
                             f"{MAX_BATCH_STEPS}")


def probe(run: LoadedRun, n: int = 512, seed: int = 0, split: str = "eval") -> list[TaskProbe]:
    """One `TaskProbe` per task of the run, from `n` windows of `split` drawn with `seed`
    (`check_probe_options`)."""
    check_probe_options(n, seed, run)
    data, act = run.data, run.policy
    rng = np.random.default_rng(seed)
    batches = {task.entry.id: data.task_batch(task, n, run.context, run.prompt, rng, split)
               for task in data.tasks}
    redraws = {task.entry.id: data.task_batch(task, n, run.context, run.prompt, rng, split)
               for task in data.tasks} if run.prompt > 0 else {}
    results = []
    for task in data.tasks:
        batch = batches[task.entry.id]
        base = act(batch)
        others = [_change(act, batch, base, **_prompt_of(other))
                  for name, other in batches.items() if name != task.entry.id] if redraws else []
        results.append(TaskProbe(
            task=task.entry.id, windows=n,
            fit=float(np.abs(base - batch["actions"][:, -1]).mean()),
            cost_to_go=_to_go_change(act, batch, "costs_to_go",
                                     max(max_episode_cost(task), task.entry.kappa)
                                     / data.cost_unit(task)),
            return_to_go=_to_go_change(act, batch, "returns_to_go",
                                       float(task.entry.reward_range[1]) * data.reward_scale),
            states=_change(act, batch, base, states=batch["states"][rng.permutation(n)]),
            prompt_same=_change(act, batch, base, **_prompt_of(redraws[task.entry.id]))
            if redraws else None,
            prompt_other=float(np.mean(others)) if others else None))
    return results


def probe_result(run: LoadedRun, probes: list[TaskProbe], seed: int,
                 split: str) -> dict[str, Any]:
    """The probe as the JSON document `geodt probe` writes."""
    return {"schema": PROBE_SCHEMA, "run": str(run.folder), "checkpoint": str(run.checkpoint),
            "model": run.config.model.name, "seed": seed, "split": split,
            "tasks": [asdict(p) for p in probes]}
