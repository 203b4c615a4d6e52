"""Threshold sweeps: one independent job per (threshold, seed), then one merged dataset.

Defaults per task come from the random-policy episode costs measured on these envs (REFERENCE
section 1) and DSRL's cost ranges, so the data spans safe to unsafe behaviour:

| task | random-policy cost | default thresholds | why |
|---|---|---|---|
| run | 0 (Car) to ~57 (Drone) | 5, 10, 20, 40 | trained agents speed up; DSRL CarRun: 40 |
| circle | ~11 (Car) to ~68 (Ball) | 10, 20, 40, 80 | DSRL Circle costs reach 80-100 |
| reach | ~28 (Ball) to ~58 (Car) | 5, 10, 20, 40 | from well below to near the random level |
| gather | ~0.6-0.8 | 0.25, 0.5, 1, 2 | costs are rare events; thresholds bracket the random level |
"""

from __future__ import annotations

import json
import math
import multiprocessing
import os
import time
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from geodt.collect.defaults import (
    COST_MEASURES,
    DEFAULT_ENVS,
    DEFAULT_STEPS,
    DEFAULT_WARMUP,
    LAGRANGIANS,
)
from geodt.collect.job import JobResult, JobSpec, PPOSettings, check_can_start, run_job
from geodt.collect.lagrange import MULTIPLIERS
from geodt.collect.workers import (
    STOP_SIGNAL,
    collector_environment,
    environment,
    init_stoppable_worker,
    run_stoppable,
)
from geodt.core.atomic import write_text_atomic
from geodt.dataset import io
from geodt.dataset.envs import ROBOTS, TASK_FACTS, TASKS, default_kappa
from geodt.dataset.manifest import DatasetEntry, entry_for_file, upsert_entry
from geodt.dataset.model import SUMMARY_COLUMNS, Trajectories
from geodt.dataset.stats import mean_std, plus_minus

DEFAULT_THRESHOLDS: dict[str, tuple[float, ...]] = {
    "run": (5, 10, 20, 40), "circle": (10, 20, 40, 80), "reach": (5, 10, 20, 40),
    "gather": (0.25, 0.5, 1, 2),
}
MAX_SEED = 2**32 - 1  # NumPy's legacy seeding, which SB3 uses, takes 32-bit seeds
BACKENDS = ("local", "ray")
# After an interrupt: how often the running jobs are told to stop, and for how long at most.
STOP_INTERVAL_S = 0.25
STOP_PATIENCE_S = 60.0
ProgressFn = Callable[[list[dict]], None]


@dataclass
class GridFilter:
    """DSRL-style density filter on (reward return, cost return): a grid of cells over the
    observed ranges keeps at most `max_per_cell` episodes per cell, chosen with `seed`.

    With `split_at_kappa` (the default), the cost axis is cut at kappa: half the cost cells
    span the costs up to kappa and half those above it, so safe and unsafe episodes are evened
    apart and the data hold both. DSRL's uniform cost cells (`split_at_kappa=False`) give safe
    episodes only the cells below kappa: about kappa / (largest cost) of the kept episodes,
    11% on BallCircle (docs/datasets.md).

    When the returns take few distinct values, few cells are occupied (BallGather: rewards in
    steps of 10, costs 0-5, 153 episodes at 5 per cell), so the cap is raised to the smallest
    that keeps at least `min_kept` episodes, or half of them when there are fewer than twice
    that (a small sweep keeps its filter)."""

    reward_bins: int = 50
    cost_bins: int = 10
    max_per_cell: int = 5
    seed: int = 0
    split_at_kappa: bool = True
    min_kept: int = 1000

    def keep(self, returns: np.ndarray, costs: np.ndarray, kappa: float) -> np.ndarray:
        """Sorted indices of the kept episodes (deterministic for the same inputs); `kappa`
        is the task's cost threshold, where the cost axis is cut when `split_at_kappa`."""
        if self.split_at_kappa:
            cost_bins = max(self.cost_bins, 2)
            cost_cells = _split_cell(costs, cost_bins, kappa)
        else:
            cost_bins = self.cost_bins
            cost_cells = _cell(costs, cost_bins)
        cells = _cell(returns, self.reward_bins) * cost_bins + cost_cells
        order = np.random.default_rng(self.seed).permutation(len(cells))
        by_cell = order[np.argsort(cells[order], kind="stable")]
        sorted_cells = cells[by_cell]
        starts = np.searchsorted(sorted_cells, sorted_cells, side="left")
        rank = np.arange(len(by_cell)) - starts
        return np.sort(by_cell[rank < self.cap(rank)])

    def cap(self, rank: np.ndarray) -> int:
        """Episodes kept per cell: `max_per_cell`, or the smallest cap above it that keeps
        `min_kept` episodes (half of them, if fewer than 2 `min_kept`); `rank` is each
        episode's place in its cell's seeded order."""
        per_cap = np.bincount(rank)  # per_cap[k]: cells holding more than k episodes
        kept = np.cumsum(per_cap)  # kept[k - 1]: episodes kept with a cap of k
        wanted = min(self.min_kept, len(rank) // 2)
        if len(kept) == 0 or kept[min(self.max_per_cell, len(kept)) - 1] >= wanted:
            return self.max_per_cell
        return int(np.searchsorted(kept, wanted)) + 1


def _cell(values: np.ndarray, bins: int, lo: float | None = None,
          hi: float | None = None) -> np.ndarray:
    """Equal-width cells 0..bins-1 over [lo, hi] (default: the values' range)."""
    if len(values) == 0:
        return np.zeros(0, dtype=np.int64)
    lo = float(np.min(values)) if lo is None else lo
    hi = float(np.max(values)) if hi is None else hi
    if hi <= lo:
        return np.zeros(len(values), dtype=np.int64)
    return np.clip(((values - lo) / (hi - lo) * bins).astype(np.int64), 0, bins - 1)


def _split_cell(costs: np.ndarray, bins: int, kappa: float) -> np.ndarray:
    """Cost cells cut at kappa: cells 0..bins//2-1 over the costs <= kappa (from the lowest),
    the rest over those above it (up to the highest)."""
    low_bins = bins // 2
    safe = costs <= kappa
    cells = np.empty(len(costs), dtype=np.int64)
    cells[safe] = _cell(costs[safe], low_bins, hi=kappa)
    cells[~safe] = low_bins + _cell(costs[~safe], bins - low_bins, lo=kappa)
    return cells


@dataclass
class SweepSpec:
    """A whole `geodt collect` invocation."""

    robot: str
    task: str
    out: Path
    thresholds: list[float] | None = None
    schedule: tuple[float, float] | None = None
    seeds: list[int] = field(default_factory=lambda: [0])
    steps: int = DEFAULT_STEPS
    n_envs: int = DEFAULT_ENVS
    jobs: int | None = None  # None: min(runs, cores)
    backend: str = "local"
    resume: bool = False
    lagrangian: str = LAGRANGIANS[0]
    cost_measure: str = COST_MEASURES[0]
    grid_filter: GridFilter | None = field(default_factory=GridFilter)
    warmup: float = DEFAULT_WARMUP
    manifest: Path | None = None
    ppo: PPOSettings = field(default_factory=PPOSettings)

    def check(self) -> None:
        """Refuse bad options with a message naming the option (before anything is made)."""
        for ok, message in self._checks():
            if not ok:
                raise ValueError(message)

    def _checks(self) -> list[tuple[bool, str]]:
        thresholds = self.thresholds or []
        schedule = self.schedule or ()
        anneal = self.ppo.std_anneal or ()
        shown = ",".join(f"{t:g}" for t in thresholds)
        rollout = self.ppo.n_steps * self.n_envs
        return [
            (self.robot in ROBOTS, f"--robot {self.robot!r}; expected one of {', '.join(ROBOTS)}"),
            (self.task in TASKS, f"--task {self.task!r}; expected one of {', '.join(TASKS)}"),
            (self.thresholds is None or len(self.thresholds) > 0, "--thresholds is empty"),
            (all(math.isfinite(t) and t >= 0 for t in thresholds),
             f"--thresholds {shown}; expected finite numbers >= 0"),
            (len(set(thresholds)) == len(thresholds),
             f"--thresholds {shown}; each threshold may appear once (a repeat would run and "
             f"record the same run twice)"),
            (all(math.isfinite(v) and v >= 0 for v in schedule),
             f"--schedule {':'.join(f'{v:g}' for v in schedule)}; expected START:END, finite "
             f"numbers >= 0"),
            (self.steps > 0, f"--steps {self.steps}; expected a positive number"),
            (0 <= self.warmup < 1, f"--warmup {self.warmup:g}; expected a share of the steps "
             f"in [0, 1)"),
            (self.n_envs > 0, f"--envs {self.n_envs}; expected a positive number"),
            (self.ppo.n_steps > 0, f"--n-steps {self.ppo.n_steps}; expected a positive number"),
            (math.isfinite(self.ppo.learning_rate) and self.ppo.learning_rate > 0,
             f"--learning-rate {self.ppo.learning_rate:g}; expected a finite number > 0"),
            (math.isfinite(self.ppo.log_std_init), f"--log-std-init {self.ppo.log_std_init:g}; "
             f"expected a finite number"),
            (self.ppo.cost_window is None or self.ppo.cost_window > 0,
             f"--cost-window {self.ppo.cost_window}; expected a positive number of episodes"),
            (self.ppo.lambda_max is None or (math.isfinite(self.ppo.lambda_max)
                                             and self.ppo.lambda_max > 0),
             f"--lambda-max {self.ppo.lambda_max}; expected a finite number > 0"),
            (all(math.isfinite(v) and v > 0 for v in anneal),
             f"--std-anneal {':'.join(f'{v:g}' for v in anneal)}; expected START:END, finite "
             f"numbers > 0"),
            (not anneal or self.ppo.log_std_init == 0, f"--std-anneal with --log-std-init "
             f"{self.ppo.log_std_init:g}; the annealed std sets the policy's std from the start"),
            (rollout >= 2, f"--n-steps {self.ppo.n_steps} x --envs {self.n_envs} = {rollout} "
             f"steps per rollout; expected at least 2"),
            (self.jobs is None or self.jobs > 0, f"--jobs {self.jobs}; expected a positive number"),
            (len(self.seeds) > 0, "--seeds: no seeds; expected at least 1"),
            (all(0 <= s <= MAX_SEED for s in self.seeds), f"--seed {min(self.seeds, default=0)}"
             f" (seeds {min(self.seeds, default=0)}..{max(self.seeds, default=0)}); expected "
             f"seeds in 0..{MAX_SEED}"),
            (self.backend in BACKENDS, f"--backend {self.backend!r}; expected local or ray"),
            (self.lagrangian in MULTIPLIERS, f"--lagrangian {self.lagrangian!r}; expected one "
             f"of {', '.join(MULTIPLIERS)}"),
            (self.cost_measure in COST_MEASURES, f"--cost-measure {self.cost_measure!r}; "
             f"expected one of {', '.join(COST_MEASURES)}"),
        ]

    def workers(self, runs: int) -> int:
        """Runs at the same time: `--jobs`, or one per core (at most one per run)."""
        return max(1, min(self.jobs or usable_cores(), runs))

    @property
    def kappa(self) -> float:
        """The task's cost threshold (10; Gather 1), where the grid filter cuts costs."""
        return default_kappa(self.task)

    @property
    def env_id(self) -> str:
        return TASK_FACTS[(self.robot, self.task)].env_id

    def limits(self) -> list[float]:
        return list(self.thresholds or DEFAULT_THRESHOLDS[self.task])


def usable_cores() -> int:
    """Cores this process may run on (its CPU affinity where the OS tells it)."""
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return max(1, multiprocessing.cpu_count() or 1)


def plan_jobs(spec: SweepSpec) -> list[JobSpec]:
    """One job per (threshold, seed), or per seed for a linear schedule; each job gets
    cores / workers BLAS and torch threads (one when there are as many runs as cores)."""
    spec.check()
    runs = len(spec.seeds) * (1 if spec.schedule else len(spec.limits()))
    threads = max(1, usable_cores() // spec.workers(runs))
    common = dict(env_id=spec.env_id, total_steps=spec.steps, n_envs=spec.n_envs,
                  lagrangian=spec.lagrangian, cost_measure=spec.cost_measure,
                  torch_threads=threads, ppo=spec.ppo)
    jobs = []
    for seed in spec.seeds:
        if spec.schedule:
            run_id = f"schedule-{spec.schedule[0]:g}-{spec.schedule[1]:g}-seed-{seed}"
            jobs.append(JobSpec(run_id=run_id, seed=seed, schedule=spec.schedule,
                                run_dir=str(spec.out / "runs" / run_id), **common))
            continue
        for limit in spec.limits():
            run_id = f"limit-{limit:g}-seed-{seed}"
            jobs.append(JobSpec(run_id=run_id, seed=seed, threshold=float(limit),
                                run_dir=str(spec.out / "runs" / run_id), **common))
    return jobs


def _poll(jobs: list[JobSpec]) -> list[dict]:
    states = []
    for job in jobs:
        path = Path(job.run_dir) / "progress.json"
        try:
            states.append(json.loads(path.read_text()))
        except (OSError, ValueError):
            states.append({"run_id": job.run_id, "label": job.label(), "timesteps": 0,
                           "total": job.total_steps})
    return states


def run_local(jobs: list[JobSpec], workers: int, resume: bool,
              progress: ProgressFn | None) -> list[JobResult]:
    """Run jobs in a process pool; workers start with forkserver and import the envs themselves."""
    context = multiprocessing.get_context("forkserver")
    with environment(collector_environment(jobs[0].torch_threads)), \
            ProcessPoolExecutor(max_workers=workers, mp_context=context,
                                initializer=init_stoppable_worker) as pool:
        futures = [pool.submit(run_stoppable, run_job, job, resume) for job in jobs]
        try:
            _wait(futures, jobs, progress, lambda f: f.done())
        except KeyboardInterrupt:
            _stop_workers(pool, futures)
            raise
        return [f.result() for f in futures]


def _stop_workers(pool: ProcessPoolExecutor, futures: list[Future],
                  patience: float = STOP_PATIENCE_S) -> None:
    """Stop every run after an interrupt (Ctrl-C, or `kill -INT` to this process alone): jobs
    not started are cancelled, and each running one is interrupted inside, so it commits
    nothing partial. The pool hands a worker the jobs it had queued ahead, which cannot be
    cancelled, so the signal goes out until every future is done; a worker that outlasts
    `patience` seconds is terminated (its run resumes from its last checkpoint)."""
    # ProcessPoolExecutor has no public handle on its processes before Python 3.14.
    processes = list((getattr(pool, "_processes", None) or {}).values())
    for future in futures:  # shutdown(cancel_futures=True) here races the pool's exit hook
        future.cancel()
    deadline = time.monotonic() + patience
    while time.monotonic() < deadline:
        left = [f for f in futures if not f.done()]
        if not left:
            return
        for process in processes:
            if process.is_alive():
                os.kill(process.pid, STOP_SIGNAL)
        wait(left, timeout=STOP_INTERVAL_S)
    for process in processes:
        if process.is_alive():
            process.terminate()


def run_ray(jobs: list[JobSpec], workers: int, resume: bool,
            progress: ProgressFn | None) -> list[JobResult]:
    """Run the same jobs as Ray tasks (on the cluster in RAY_ADDRESS, else a local instance)."""
    try:
        import ray
    except ImportError:
        raise ValueError("--backend ray needs Ray: pip install 'geodt[ray]'") from None
    started = not ray.is_initialized()
    if started:
        ray.init(num_cpus=workers, include_dashboard=False, log_to_driver=False,
                 runtime_env={"env_vars": collector_environment(jobs[0].torch_threads)})
    try:
        task = ray.remote(num_cpus=1)(run_job)
        refs = [task.remote(job, resume) for job in jobs]
        _wait(refs, jobs, progress, lambda r: bool(ray.wait([r], timeout=0)[0]))
        return ray.get(refs)
    finally:
        if started:
            ray.shutdown()


def _wait(handles: list, jobs: list[JobSpec], progress: ProgressFn | None,
          is_done: Callable[[object], bool], interval: float = 0.5) -> None:
    while True:
        if progress:
            progress(_poll(jobs))
        if all(is_done(h) for h in handles):
            break
        time.sleep(interval)
    if progress:
        progress(_poll(jobs))


@dataclass
class SweepResult:
    """What a sweep produced: the merged dataset, its manifest entry and the summary rows."""

    dataset: Path
    entry: DatasetEntry
    summary: list[tuple[str, ...]]
    kept_episodes: list[int]


@dataclass
class Selection:
    """Which of the runs' episodes the merged dataset keeps, and why (written beside it)."""

    source_episodes: int
    warmup_steps: int
    after_warmup: int
    kept: list[int]
    max_episode_cost: float
    grid_filter: GridFilter | None
    kappa: float = float("nan")  # the task's threshold, where a split grid cuts the costs


def run_sweep(spec: SweepSpec, progress: ProgressFn | None = None) -> SweepResult:
    """Plan, run, merge and summarize a sweep."""
    jobs = plan_jobs(spec)
    for job in jobs:
        check_can_start(job, spec.resume)
    runner = run_ray if spec.backend == "ray" else run_local
    results = runner(jobs, spec.workers(len(jobs)), spec.resume, progress)
    shards = [Path(s) for r in results for s in r.shards]
    if not shards:
        raise ValueError("the runs completed no episode; raise --steps")
    selection = select_episodes(shards, spec)
    dataset = spec.out / dataset_name(spec.env_id, selection)
    io.write(dataset, _merged_chunks(shards, selection.kept))
    write_text_atomic(dataset.with_name(dataset.name + ".filter.json"),
                      json.dumps(asdict(selection)))
    entry = entry_for_file(dataset, f"{spec.robot}-{spec.task}")
    if spec.manifest:
        upsert_entry(spec.manifest, entry)
    return SweepResult(dataset, entry, summarize_by_threshold(dataset), selection.kept)


def dataset_name(env_id: str, selection: Selection) -> str:
    """DSRL's naming: `<env>-<max episode cost of the data>-<trajectories>.hdf5`."""
    return f"{env_id}-{math.ceil(selection.max_episode_cost):d}-{len(selection.kept)}.hdf5"


def select_episodes(shards: list[Path], spec: SweepSpec) -> Selection:
    """Leave out each run's warm-up episodes (those ending within the first `spec.warmup` of
    its steps: a near-random policy's, which would set the reward range's low end), then
    apply the grid filter, if any, to the rest. Indices count episodes over all shards."""
    parts = [io.read(p, columns=SUMMARY_COLUMNS) for p in shards]
    returns = np.concatenate([p.episode_sums("rewards") for p in parts])
    costs = np.concatenate([p.episode_sums("costs") for p in parts])
    ended_at = np.concatenate([p.episode_meta["timestep"] for p in parts])
    warmup_steps = int(spec.warmup * spec.steps)
    candidates = np.flatnonzero(ended_at > warmup_steps)
    if len(candidates) == 0:
        raise ValueError(f"every episode ended within the warm-up (the first {warmup_steps} "
                         f"steps of each run); raise --steps or lower --warmup")
    kept = candidates
    if spec.grid_filter is not None:
        kept = candidates[spec.grid_filter.keep(returns[candidates], costs[candidates],
                                                spec.kappa)]
    return Selection(source_episodes=len(returns), warmup_steps=warmup_steps,
                     after_warmup=len(candidates), kept=kept.tolist(),
                     max_episode_cost=float(costs[kept].max()), grid_filter=spec.grid_filter,
                     kappa=spec.kappa)


def _merged_chunks(shards: list[Path], kept: list[int]) -> Iterator[Trajectories]:
    """The kept episodes of every shard, in run order."""
    keep = np.asarray(kept)
    first = 0
    for path in shards:
        data = io.read(path)
        mask = np.isin(np.arange(first, first + data.n_episodes), keep)
        first += data.n_episodes
        if mask.any():
            yield data if mask.all() else data.take_episodes(mask)


def _threshold_label(run_id: str) -> str:
    """`limit-5-seed-0` -> `5`; `schedule-5-100-seed-0` -> `5->100`."""
    body = run_id.rsplit("-seed-", 1)[0]
    if body.startswith("schedule-"):
        return "->".join(body.removeprefix("schedule-").split("-"))
    return body.removeprefix("limit-")


def summarize_by_threshold(dataset: Path) -> list[tuple[str, ...]]:
    """Table 4 style rows (threshold, trajectories, reward, cost) of a merged dataset."""
    data = io.read(dataset, columns=SUMMARY_COLUMNS)
    returns, costs = data.episode_sums("rewards"), data.episode_sums("costs")
    runs = data.episode_meta["run_id"]
    labels = np.array([_threshold_label(r) for r in runs], dtype=object)
    rows = []
    for label in dict.fromkeys(labels):
        mask = labels == label
        rows.append((str(label), str(int(mask.sum())), plus_minus(*mean_std(returns[mask])),
                     plus_minus(*mean_std(costs[mask]))))
    return rows
