"""One typed configuration of a collection: every `geodt collect` option, by its field name.

`CollectConfig` is what one `geodt collect` invocation asks for: the dataset (`robot`, `task`),
where it is written (`out`, `manifest`), `resume`, and the `CollectSettings`, which hold every
other option under the option's name with `_` for `-` (`--cost-window` is `cost_window`). The
command line builds it from its options, a study embeds the settings (`datasets.F.collect`), and
both are refused by the same `checks`, with the command line's messages.

`recorded_settings` is the one serializer: what defines the collected data, by field name. A
study piece hashes it, and `command_args` writes the same settings as the `geodt collect`
arguments, so the hash and the command cannot say different things. This module imports no
torch or NumPy: a study reads it to plan.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from geodt.collect.defaults import (
    COST_MEASURES,
    DEFAULT_ENVS,
    DEFAULT_GAMMA,
    DEFAULT_LEARNING_RATE,
    DEFAULT_N_STEPS,
    DEFAULT_STEPS,
    DEFAULT_WARMUP,
    LAGRANGIANS,
)
from geodt.core.seeds import MAX_SEED
from geodt.dataset.envs import DSRL_RELEASES, PAPER_TABLE4, ROBOTS, TASK_FACTS, TASKS
from geodt.dataset.root import data_root

# Per task, from the random-policy costs (the table in collect/sweep.py's docstring).
DEFAULT_THRESHOLDS: dict[str, tuple[float, ...]] = {
    "run": (5, 10, 20, 40), "circle": (10, 20, 40, 80), "reach": (5, 10, 20, 40),
    "gather": (0.25, 0.5, 1, 2),
}
# The most runs (seeds x sweep points) one collect accepts. Each run is a whole PPO-Lagrangian
# training (about 1.7 core-hours at the default 1M steps, docs/collector.md), with its own
# folder, progress file and progress bar that the collector polls and draws, and the merge reads
# every run's episode returns at once. The paper's sweeps are 4-8 runs per task; 1,000 runs are
# some 1,700 core-hours, so a request past it (`--seeds 100000`) is a slip rather than a plan,
# and is refused before any folder is made. A larger study splits it over several `--out`s.
MAX_RUNS = 1000
BACKENDS = ("local", "ray")
# Which filter thins the episodes after the cuts (docs/collector.md, "Recording"): `grid`, the
# grid filter (`--uniform-grid`, `--no-grid-filter`), or `dsrl-release`, the selection DSRL's
# released files went through (collect/sweep.py's ReleaseFilter).
FILTERS = ("grid", "dsrl-release")
TASK_CAP = "task"  # `--cost-max task`: the task's cap in TASK_COST_CAPS
NONE = "none"  # `--cost-max none`, `--plateau none`: the setting off


def _task_cost_caps() -> dict[tuple[str, str], float]:
    """Each task's cap on episodic cost for `--cost-max task`, by (robot, task):

    | task | car | ball | drone | ant | from |
    |---|---|---|---|---|---|
    | run | 40 | 80 | 140 | 150 | DSRL's released file (the number in its name) |
    | circle | 100 | 80 | 100 | 200 | DSRL's released file |
    | reach | 30 | 40 | - | - | round(sqrt(12) x Table 4's cost std): 8.7, 11.6 |
    | gather | 4 | 3 | - | - | round(sqrt(12) x Table 4's cost std): 1.2, 1.0 |

    DSRL cut each file at its cap, and its costs spread near-uniformly over [0, cap], whose std
    is cap / sqrt(12): the rule gives CarRun 40, CarCircle 106, BallRun 80 and BallCircle 77
    against DSRL's 40, 100, 80 and 80, so it stands in where DSRL released no file. Drone and
    Ant Reach and Gather have neither a file nor a Table 4 row: no cap."""
    caps: dict[tuple[str, str], float] = {}
    for key, facts in TASK_FACTS.items():
        release = DSRL_RELEASES.get("Offline" + facts.env_id.removeprefix("Safety"))
        paper = PAPER_TABLE4.get(key)
        if release is not None:
            caps[key] = float(release.max_cost)
        elif paper is not None:
            caps[key] = float(round(math.sqrt(12) * paper.cost_std))
    return caps


TASK_COST_CAPS = _task_cost_caps()
DEFAULT_MANIFEST = Path("manifests/collected.yaml")
# The settings every collect piece's hash has held, at whatever value. Any other setting enters
# the hash only at a value other than its default, so that pieces made before it existed (all
# at its default) keep their hash and stay done.
ALWAYS_RECORDED = ("thresholds", "steps", "seed", "seeds", "envs", "n_steps", "warmup",
                   "grid_filter", "lagrangian")
# Settings of how the runs are spread over processes, not of what they collect: never hashed.
HOW_IT_RUNS = ("jobs", "backend")
# Written on a collect piece's command line even at its default (its hash holds it only off it).
ALWAYS_SHOWN = ("cost_measure",)
Check = tuple[bool, str, str]  # (ok, the field it checks, the message when it fails)


def number_text(value: float) -> str:
    """A number as an option or a run id writes it: `:g` (10, 2.5, 0.25) where that reads back
    as the same number, else Python's shortest exact form (10.0000001), so that two distinct
    numbers never write alike."""
    short = f"{value:g}"
    return short if float(short) == value else repr(float(value))


def schedule_label(schedule: tuple[float, float], between: str = "->") -> str:
    """`5->100` (`5-100` in a run id): a linear schedule's start and end."""
    return between.join(number_text(v) for v in schedule)


@dataclass(frozen=True)
class CollectSettings:
    """Every `geodt collect` option but the dataset and where it goes (see the module
    docstring); the defaults are the command line's."""

    thresholds: list[float] | None = None  # None: the task's DEFAULT_THRESHOLDS
    schedule: tuple[float, float] | None = None  # one run per seed, its limit moving linearly
    steps: int = DEFAULT_STEPS
    seed: int = 0  # first seed
    seeds: int = 1  # seeds per threshold: seed, seed + 1, ...
    envs: int = DEFAULT_ENVS
    n_steps: int = DEFAULT_N_STEPS
    warmup: float = DEFAULT_WARMUP
    lagrangian: str = LAGRANGIANS[0]
    cost_measure: str = COST_MEASURES[0]
    learning_rate: float = DEFAULT_LEARNING_RATE
    gamma: float = DEFAULT_GAMMA
    log_std_init: float = -0.5  # FSRL's and DSRL's value (docs/collector.md, "The recipe")
    cost_window: int | None = None  # None: one episode per env
    lambda_max: float | None = None  # None: no bound
    std_anneal: tuple[float, float] | None = None  # None: a learned std
    grid_filter: bool = True
    uniform_grid: bool = False
    filter: str | None = None  # None: `chosen_filter`, the default for the grid options
    cost_max: float | str | None = TASK_CAP  # None: no cap; TASK_CAP: the task's, if it has one
    plateau: float | None = 0.8  # None: the warm-up alone cuts each run's start
    jobs: int | None = None  # None: one per core, at most one per run
    backend: str = BACKENDS[0]

    @property
    def chosen_filter(self) -> str:
        """`filter`, or where not given: `dsrl-release`, or `grid` when a grid filter option is
        off its default (`--no-grid-filter`, `--uniform-grid`: they belong to the grid filter)."""
        if self.filter is not None:
            return self.filter
        return "grid" if (not self.grid_filter or self.uniform_grid) else "dsrl-release"

    def seed_list(self) -> list[int]:
        """The seeds of each threshold: seed, seed + 1, ..."""
        return list(range(self.seed, self.seed + self.seeds))

    def runs(self, task: str) -> int:
        """How many runs the sweep makes: one per seed and threshold (per seed: a schedule)."""
        per_seed = 1 if self.schedule else len(self.limits(task))
        return per_seed * max(self.seeds, 0)

    def limits(self, task: str) -> list[float]:
        """The thresholds, or the task's defaults."""
        return list(self.thresholds) if self.thresholds is not None else \
            list(DEFAULT_THRESHOLDS.get(task, ()))

    def checks(self) -> list[Check]:
        """Each value check (robot and task aside), in the order the command line reports
        them."""
        thresholds = self.thresholds or []
        schedule = self.schedule or ()
        anneal = self.std_anneal or ()
        shown = ",".join(f"{t:g}" for t in thresholds)
        rollout = self.n_steps * self.envs
        last_seed = self.seed + self.seeds - 1
        # Without --thresholds, the task's defaults: four for every task.
        points = 1 if self.schedule else len(self.thresholds) if self.thresholds is not None \
            else max(len(t) for t in DEFAULT_THRESHOLDS.values())
        runs = points * max(self.seeds, 0)
        return [
            (self.thresholds is None or len(self.thresholds) > 0, "thresholds",
             "--thresholds is empty"),
            (all(math.isfinite(t) and t >= 0 for t in thresholds), "thresholds",
             f"--thresholds {shown}; expected finite numbers >= 0"),
            (len(set(thresholds)) == len(thresholds), "thresholds",
             f"--thresholds {shown}; each threshold may appear once (a repeat would run and "
             f"record the same run twice)"),
            (all(math.isfinite(v) and v >= 0 for v in schedule), "schedule",
             f"--schedule {':'.join(f'{v:g}' for v in schedule)}; expected START:END, finite "
             f"numbers >= 0"),
            (self.steps > 0, "steps", f"--steps {self.steps}; expected a positive number"),
            (0 <= self.warmup < 1, "warmup", f"--warmup {self.warmup:g}; expected a share of "
             f"the steps in [0, 1)"),
            (self.envs > 0, "envs", f"--envs {self.envs}; expected a positive number"),
            (self.n_steps > 0, "n_steps", f"--n-steps {self.n_steps}; expected a positive "
             f"number"),
            (math.isfinite(self.learning_rate) and self.learning_rate > 0, "learning_rate",
             f"--learning-rate {self.learning_rate:g}; expected a finite number > 0"),
            (0 < self.gamma < 1, "gamma", f"--gamma {self.gamma:g}; expected a discount in "
             f"(0, 1)"),
            (math.isfinite(self.log_std_init), "log_std_init",
             f"--log-std-init {self.log_std_init:g}; expected a finite number"),
            (self.cost_window is None or self.cost_window > 0, "cost_window",
             f"--cost-window {self.cost_window}; expected a positive number of episodes"),
            (self.lambda_max is None or (math.isfinite(self.lambda_max) and self.lambda_max > 0),
             "lambda_max", f"--lambda-max {self.lambda_max}; expected a finite number > 0"),
            (all(math.isfinite(v) and v > 0 for v in anneal), "std_anneal",
             f"--std-anneal {':'.join(f'{v:g}' for v in anneal)}; expected START:END, finite "
             f"numbers > 0"),
            (not anneal or self.log_std_init == 0, "std_anneal", f"--std-anneal with "
             f"--log-std-init {self.log_std_init:g}; the annealed std sets the policy's std "
             f"from the start"),
            (rollout >= 2, "n_steps", f"--n-steps {self.n_steps} x --envs {self.envs} = "
             f"{rollout} steps per rollout; expected at least 2"),
            (self.jobs is None or self.jobs > 0, "jobs",
             f"--jobs {self.jobs}; expected a positive number"),
            (self.seeds > 0, "seeds", "--seeds: no seeds; expected at least 1"),
            (runs <= MAX_RUNS, "seeds" if self.seeds > 1 else "thresholds",
             f"--seeds {self.seeds} x {points} sweep points = {runs} runs; expected at most "
             f"{MAX_RUNS} in one collect (split a larger sweep over several --out folders)"),
            (self.seeds <= 0 or (self.seed >= 0 and last_seed <= MAX_SEED), "seed",
             f"--seed {self.seed} (seeds {self.seed}..{last_seed}); expected seeds in "
             f"0..{MAX_SEED}"),
            (self.backend in BACKENDS, "backend",
             f"--backend {self.backend!r}; expected local or ray"),
            (self.lagrangian in LAGRANGIANS, "lagrangian", f"--lagrangian {self.lagrangian!r}; "
             f"expected one of {', '.join(LAGRANGIANS)}"),
            (self.cost_measure in COST_MEASURES, "cost_measure",
             f"--cost-measure {self.cost_measure!r}; expected one of {', '.join(COST_MEASURES)}"),
            *self.recipe_checks(),
        ]

    def recipe_checks(self) -> list[Check]:
        """The checks of the options that choose the merged dataset's episodes."""
        cap = self.cost_max
        release = self.chosen_filter == "dsrl-release"
        return [
            (_cap_ok(cap), "cost_max", f"--cost-max {cap!r}; expected a finite number >= 0 "
             f"or {TASK_CAP} (the task's cap)"),
            (self.plateau is None or (math.isfinite(self.plateau) and 0 < self.plateau <= 1),
             "plateau", f"--plateau {self.plateau}; expected a share of the final return in "
             f"(0, 1]"),
            (self.chosen_filter in FILTERS, "filter",
             f"--filter {self.filter!r}; expected one of {', '.join(FILTERS)}"),
            (not release or (self.grid_filter and not self.uniform_grid), "filter",
             "--filter dsrl-release with --no-grid-filter or --uniform-grid; those two are the "
             "grid filter's (--filter grid)"),
        ]


def _cap_ok(cap: float | str | None) -> bool:
    if cap is None or cap == TASK_CAP:
        return True
    return isinstance(cap, float | int) and not isinstance(cap, bool) and math.isfinite(cap) \
        and cap >= 0


DEFAULTS = CollectSettings()
# The values a study piece's hash compares each setting with (`recorded_settings`): the defaults
# before the recipe of 2026-12-24 changed four of them, so that pieces made before keep their
# hash. The command line (`command_args`) is written against DEFAULTS.
HASH_BASELINE = replace(DEFAULTS, log_std_init=0.0, filter="grid", cost_max=None, plateau=None)


@dataclass(frozen=True)
class CollectConfig:
    """One `geodt collect` invocation: the dataset, the settings and where it is written."""

    robot: str
    task: str
    settings: CollectSettings = field(default_factory=CollectSettings)
    out: Path | None = None  # None: <data root>/collect/<robot>-<task>
    manifest: Path = DEFAULT_MANIFEST
    resume: bool = False
    force: bool = False  # replace a manifest entry of the same id that pins another hash

    def checks(self) -> list[Check]:
        """Robot and task, then the settings' checks."""
        return [(self.robot in ROBOTS, "robot",
                 f"--robot {self.robot!r}; expected one of {', '.join(ROBOTS)}"),
                (self.task in TASKS, "task",
                 f"--task {self.task!r}; expected one of {', '.join(TASKS)}"),
                *self.settings.checks()]

    def cost_cap(self) -> float | None:
        """The cap on episodic cost `--cost-max` asks for: its number, the task's
        (TASK_COST_CAPS) for `task` (None, no cap, where the task has none: Drone and Ant
        Reach and Gather), or None."""
        cap = self.settings.cost_max
        if cap == TASK_CAP:
            return TASK_COST_CAPS.get((self.robot, self.task))
        return None if cap is None else float(cap)

    def check(self) -> None:
        """ValueError with the message of the first failed check (before anything is made)."""
        for ok, _, message in self.checks():
            if not ok:
                raise ValueError(message)

    def folder(self) -> Path:
        """The sweep folder: `out`, or `<data root>/collect/<robot>-<task>`."""
        if self.out is not None:
            return self.out
        return data_root() / "collect" / f"{self.robot}-{self.task}"


def recorded_settings(config: CollectConfig) -> dict[str, Any]:
    """What defines the data `config` collects, by field name: robot and task, the settings of
    ALWAYS_RECORDED (the thresholds resolved to the task's defaults), and every other setting
    at a value other than its default; never HOW_IT_RUNS or where it is written. A study
    piece's hash holds it, and `command_args` writes it as the command line."""
    settings = config.settings
    recorded: dict[str, Any] = {"robot": config.robot, "task": config.task}
    for f in fields(settings):
        value = getattr(settings, f.name)
        if f.name == "thresholds":
            value = settings.limits(config.task)
        if f.name == "filter":
            value = settings.chosen_filter
        if f.name in ALWAYS_RECORDED or (f.name not in HOW_IT_RUNS
                                         and value != getattr(HASH_BASELINE, f.name)):
            recorded[f.name] = value
    return recorded


def command_args(config: CollectConfig, where_written: bool = True) -> list[str]:
    """The `geodt collect` arguments that make `config`: the settings that define its data,
    each where it is off its default or always recorded (a flag only when off its default;
    `cost_measure` always, as study commands have written it since the option existed), then
    how it runs (when not the default) and, with `where_written`, where it is written (`--out`,
    `--manifest`)."""
    settings = config.settings
    recorded = recorded_settings(config)
    defining = {**recorded, **{f.name: getattr(settings, f.name) for f in fields(settings)
                               if f.name not in HOW_IT_RUNS and f.name != "filter"
                               and getattr(settings, f.name) != getattr(DEFAULTS, f.name)},
                "filter": settings.chosen_filter}
    candidates = {name: defining[name] if name in defining else getattr(settings, name)
                  for name in ("robot", "task", *(f.name for f in fields(settings)))
                  if name in defining or name in ALWAYS_SHOWN}
    shown = {name: value for name, value in candidates.items()
             if not _at_default(name, value, settings)}
    running = {name: getattr(settings, name) for name in HOW_IT_RUNS
               if getattr(settings, name) != getattr(DEFAULTS, name)}
    where = {"out": config.folder(), "manifest": config.manifest} if where_written else {}
    return [a for name, value in {**shown, **running, **where}.items()
            for a in option_args(name, value)]


def _at_default(name: str, value: Any, settings: CollectSettings) -> bool:
    """A flag at its default, or a recorded setting whose value is the default (recorded only
    because it differs from HASH_BASELINE): neither needs writing. A setting always recorded
    or always shown is written at any value but a flag's default."""
    if name in ("robot", "task") or name in ALWAYS_RECORDED or name in ALWAYS_SHOWN:
        return isinstance(value, bool) and value == getattr(DEFAULTS, name)
    if name == "filter":  # written where it is not what the grid options alone give
        return value == replace(settings, filter=None).chosen_filter
    return value == getattr(DEFAULTS, name)


def option_args(name: str, value: Any) -> list[str]:
    """One option as `geodt collect` reads it: `--name VALUE`, a flag for a bool (`--no-name`
    when false), a list comma-separated, a START:END pair colon-separated."""
    option = "--" + name.replace("_", "-")
    if value is None:  # an optional setting off (at a default that sets it): `--name none`
        return [option, NONE]
    if isinstance(value, bool):
        return [option] if value else ["--no-" + option[2:]]
    if isinstance(value, list):
        return [option, ",".join(_text(v) for v in value)]
    if isinstance(value, tuple):
        return [option, ":".join(_text(v) for v in value)]
    return [option, _text(value)]


def _text(value: Any) -> str:
    return number_text(value) if isinstance(value, float) else str(value)
