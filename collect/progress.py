"""Rich progress for a sweep: one bar per run with live reward, cost and lambda, and one overall."""

from __future__ import annotations

import time
from types import TracebackType

from rich.console import Console
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    ProgressColumn,
    Task,
    TaskID,
    TextColumn,
)
from rich.text import Text


def _describe(state: dict) -> str:
    parts = [state.get("label", state["run_id"])]
    for key, name in (("ep_reward_mean", "R"), ("ep_cost_mean", "C"),
                      ("lagrange_multiplier", "λ")):
        value = state.get(key)
        if value is not None:
            parts.append(f"{name} {value:.2f}")
    return "  ".join(parts)


def eta_seconds(done: int, total: int, done_at_start: int, elapsed: float) -> float | None:
    """Seconds left at the average rate since this command started (None before any step):
    steps a resumed run had already done do not count as speed."""
    gained = done - done_at_start
    if gained <= 0 or elapsed <= 0:
        return None
    return max(0, total - done) * elapsed / gained


class EtaColumn(ProgressColumn):
    """Time left from the average rate since the start. Rich's own estimate uses the last 30 s,
    which can hold a single update when rollouts are slow, and then shows no time at all."""

    def render(self, task: Task) -> Text:
        if task.total is not None and task.completed >= task.total:
            return Text("done", style="progress.remaining")
        seconds = eta_seconds(int(task.completed), int(task.total or 0),
                              task.fields.get("done_at_start", 0),
                              time.monotonic() - task.fields.get("started", time.monotonic()))
        if seconds is None:
            return Text("ETA -:--:--", style="progress.remaining")
        minutes, secs = divmod(int(seconds), 60)
        hours, minutes = divmod(minutes, 60)
        return Text(f"ETA {hours}:{minutes:02d}:{secs:02d}", style="progress.remaining")


def _steps_done(state: dict) -> int:
    return min(state["timesteps"], state["total"])


# Sweeps of more runs show a bar only for each run in progress: rich draws every visible bar ten
# times a second while holding the lock `update` needs, so a thousand bars (0.6 s a frame) held
# the collector's loop, and with it its response to Ctrl-C, for minutes at a time.
MAX_BARS = 20


def _in_progress(state: dict) -> bool:
    return 0 < state["timesteps"] < state["total"]


class SweepProgress:
    """Context manager whose `update(states)` takes the runs' progress records: a bar for the
    sweep and one per run (past `MAX_BARS` runs, one per run in progress)."""

    def __init__(self, console: Console) -> None:
        self.progress = Progress(TextColumn("{task.description}"), BarColumn(),
                                 MofNCompleteColumn(), EtaColumn(), console=console)
        self.tasks: dict[str, TaskID] = {}
        self.total: TaskID | None = None

    def __enter__(self) -> SweepProgress:
        self.progress.__enter__()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 traceback: TracebackType | None) -> None:
        self.progress.__exit__(exc_type, exc, traceback)

    def update(self, states: list[dict]) -> None:
        done = sum(_steps_done(s) for s in states)
        if self.total is None:
            self.total = self._add("sweep", sum(s["total"] for s in states), done)
        every_run = len(states) <= MAX_BARS
        for state in states:
            shown = every_run or _in_progress(state)
            task = self.tasks.get(state["run_id"])
            if task is None:
                if not shown:
                    continue
                task = self.tasks[state["run_id"]] = self._add("", state["total"],
                                                               _steps_done(state))
            self.progress.update(task, completed=_steps_done(state),
                                 description=_describe(state), visible=shown)
        self.progress.update(self.total, completed=done)

    def _add(self, description: str, total: int, done: int) -> TaskID:
        return self.progress.add_task(description, total=total, completed=done,
                                      done_at_start=done, started=time.monotonic())
