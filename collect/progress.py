"""Rich progress for a sweep: one bar per run with live reward, cost and lambda, and one overall."""

from __future__ import annotations

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TaskID,
    TextColumn,
    TimeRemainingColumn,
)


def _describe(state: dict) -> str:
    parts = [state.get("label", state["run_id"])]
    for key, name in (("ep_reward_mean", "R"), ("ep_cost_mean", "C"),
                      ("lagrange_multiplier", "λ")):
        value = state.get(key)
        if value is not None:
            parts.append(f"{name} {value:.2f}")
    return "  ".join(parts)


class SweepProgress:
    """Context manager whose `update(states)` takes the runs' progress records."""

    def __init__(self, console: Console) -> None:
        self.progress = Progress(TextColumn("{task.description}"), BarColumn(),
                                 MofNCompleteColumn(), TimeRemainingColumn(), console=console)
        self.tasks: dict[str, TaskID] = {}
        self.total: TaskID | None = None

    def __enter__(self) -> SweepProgress:
        self.progress.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        self.progress.__exit__(*exc)

    def update(self, states: list[dict]) -> None:
        if self.total is None:
            self.total = self.progress.add_task("sweep", total=sum(s["total"] for s in states))
        for state in states:
            task = self.tasks.get(state["run_id"])
            if task is None:
                task = self.tasks[state["run_id"]] = self.progress.add_task(
                    "", total=state["total"])
            self.progress.update(task, completed=min(state["timesteps"], state["total"]),
                                 description=_describe(state))
        done = sum(min(s["timesteps"], s["total"]) for s in states)
        self.progress.update(self.total, completed=done)
