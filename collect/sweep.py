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
from typing import TypeVar

import numpy as np

from geodt.collect.config import (
    DEFAULT_MANIFEST,
    DEFAULT_THRESHOLDS,
    CollectConfig,
    CollectSettings,
    number_text,
    schedule_label,
)
from geodt.collect.defaults import (
    COST_MEASURES,
    DEFAULT_ENVS,
    DEFAULT_STEPS,
    DEFAULT_WARMUP,
    LAGRANGIANS,
)
from geodt.collect.job import JobResult, JobSpec, PPOSettings, check_can_start, run_job
from geodt.collect.workers import (
    STOP_SIGNAL,
    collector_environment,
    environment,
    init_stoppable_worker,
    run_stoppable,
)
from geodt.core.atomic import write_text_atomic
from geodt.dataset import io
from geodt.dataset.envs import TASK_FACTS, default_kappa
from geodt.dataset.manifest import DatasetEntry, entry_for_file, upsert_entry
from geodt.dataset.model import SUMMARY_COLUMNS, Trajectories
from geodt.dataset.stats import mean_std, plus_minus

# After an interrupt: how often the running jobs are told to stop, and for how long at most.
STOP_INTERVAL_S = 0.25
STOP_PATIENCE_S = 60.0
ProgressFn = Callable[[list[dict]], None]
Handle = TypeVar("Handle")  # a running job: a Future, or a Ray object reference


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

    @classmethod
    def from_config(cls, config: CollectConfig) -> SweepSpec:
        """The sweep one `geodt collect` invocation asks for."""
        s = config.settings
        return cls(
            robot=config.robot, task=config.task, out=config.folder(), thresholds=s.thresholds,
            schedule=s.schedule, seeds=s.seed_list(), steps=s.steps, n_envs=s.envs,
            jobs=s.jobs, backend=s.backend, resume=config.resume, lagrangian=s.lagrangian,
            cost_measure=s.cost_measure,
            grid_filter=GridFilter(split_at_kappa=not s.uniform_grid) if s.grid_filter else None,
            warmup=s.warmup, manifest=config.manifest,
            ppo=PPOSettings(n_steps=s.n_steps, learning_rate=s.learning_rate,
                            log_std_init=s.log_std_init, cost_window=s.cost_window,
                            lambda_max=s.lambda_max, std_anneal=s.std_anneal))

    def options(self) -> CollectConfig:
        """The `geodt collect` options of this sweep (its seeds as the span from the lowest to
        the highest), which `check` checks."""
        first, last = min(self.seeds, default=0), max(self.seeds, default=-1)
        grid = self.grid_filter
        settings = CollectSettings(
            thresholds=self.thresholds, schedule=self.schedule, steps=self.steps, seed=first,
            seeds=last - first + 1, envs=self.n_envs, n_steps=self.ppo.n_steps,
            warmup=self.warmup, lagrangian=self.lagrangian, cost_measure=self.cost_measure,
            learning_rate=self.ppo.learning_rate, log_std_init=self.ppo.log_std_init,
            cost_window=self.ppo.cost_window, lambda_max=self.ppo.lambda_max,
            std_anneal=self.ppo.std_anneal, grid_filter=grid is not None,
            uniform_grid=grid is not None and not grid.split_at_kappa, jobs=self.jobs,
            backend=self.backend)
        return CollectConfig(self.robot, self.task, settings, self.out,
                             self.manifest or DEFAULT_MANIFEST, self.resume)

    def check(self) -> None:
        """Refuse bad options with a message naming the option (before anything is made): the
        checks of `CollectConfig`."""
        self.options().check()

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

    def job(run_id: str, seed: int, threshold: float | None = None,
            schedule: tuple[float, float] | None = None) -> JobSpec:
        return JobSpec(run_id=run_id, env_id=spec.env_id, seed=seed, total_steps=spec.steps,
                       run_dir=str(spec.out / "runs" / run_id), threshold=threshold,
                       schedule=schedule, n_envs=spec.n_envs, lagrangian=spec.lagrangian,
                       cost_measure=spec.cost_measure, torch_threads=threads, ppo=spec.ppo)

    jobs = []
    for seed in spec.seeds:
        if spec.schedule:
            jobs.append(job(f"schedule-{schedule_label(spec.schedule, '-')}-seed-{seed}", seed,
                            schedule=spec.schedule))
            continue
        for limit in spec.limits():
            jobs.append(job(f"limit-{number_text(limit)}-seed-{seed}", seed,
                            threshold=float(limit)))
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
        # Ray's overloads read run_job, whose second argument has a default, as taking none.
        refs = [task.remote(job, resume) for job in jobs]  # type: ignore[call-arg]
        _wait(refs, jobs, progress, lambda r: bool(ray.wait([r], timeout=0)[0]))
        return ray.get(refs)
    finally:
        if started:
            ray.shutdown()


def _wait(handles: list[Handle], jobs: list[JobSpec], progress: ProgressFn | None,
          is_done: Callable[[Handle], bool], interval: float = 0.5) -> None:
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
    return SweepResult(dataset, entry, summarize_by_threshold(dataset, spec.schedule),
                       selection.kept)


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


def summarize_by_threshold(dataset: Path, schedule: tuple[float, float] | None = None
                           ) -> list[tuple[str, ...]]:
    """Table 4 style rows (threshold, trajectories, reward, cost) of a merged dataset: one per
    threshold its episodes recorded, in the order they first appear; one row for a sweep with
    a linear `schedule` (each episode records the limit of its moment)."""
    data = io.read(dataset, columns=SUMMARY_COLUMNS)
    returns, costs = data.episode_sums("rewards"), data.episode_sums("costs")
    if schedule is not None:
        labels = np.full(data.n_episodes, schedule_label(schedule), dtype=object)
    else:
        limits = data.episode_meta["cost_threshold"]
        labels = np.array([number_text(float(t)) for t in limits], dtype=object)
    rows: list[tuple[str, ...]] = []
    for label in dict.fromkeys(labels):
        mask = labels == label
        rows.append((str(label), str(int(mask.sum())), plus_minus(*mean_std(returns[mask])),
                     plus_minus(*mean_std(costs[mask]))))
    return rows
