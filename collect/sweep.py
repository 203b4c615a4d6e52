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

import contextlib
import json
import math
import multiprocessing
import multiprocessing.forkserver
import os
import shlex
import signal
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import TypeVar

import numpy as np

from geodt.collect.config import (
    DEFAULT_MANIFEST,
    DEFAULT_THRESHOLDS,
    CollectConfig,
    CollectSettings,
    command_args,
    number_text,
    recorded_settings,
    schedule_label,
)
from geodt.collect.defaults import (
    COST_MEASURES,
    DEFAULT_ENVS,
    DEFAULT_STEPS,
    DEFAULT_WARMUP,
    LAGRANGIANS,
)
from geodt.collect.job import (
    JobResult,
    JobSpec,
    PPOSettings,
    check_can_start,
    finished_result,
    run_job,
    verify_shards,
)
from geodt.collect.workers import (
    STOP_SIGNAL,
    collector_environment,
    environment,
    init_stoppable_worker,
    run_stoppable,
)
from geodt.core.atomic import write_text_atomic
from geodt.core.errors import RunFolderError
from geodt.core.parsing import load_json
from geodt.core.paths import is_inside
from geodt.core.signals import deferred_signals, deliver_pending
from geodt.dataset import io
from geodt.dataset.card import (
    COLLECT_RECORD,
    FILTER_RECORD,
    collect_record,
    record_path,
    write_card,
)
from geodt.dataset.envs import TASK_FACTS, default_kappa
from geodt.dataset.errors import ManifestError
from geodt.dataset.manifest import (
    DatasetEntry,
    entry_for_file,
    parse_manifest,
    read_manifest_text,
    upsert_entry,
)
from geodt.dataset.model import SUMMARY_COLUMNS, Trajectories
from geodt.dataset.root import DATA_ROOT_ENV, data_root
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
        by_cell, rank = _ranked(cells, np.random.default_rng(self.seed))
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


def _ranked(cells: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """The episodes' indices grouped by cell, each cell's in a seeded random order, and each
    one's place (0, 1, ...) in its cell's order."""
    order = rng.permutation(len(cells))
    by_cell = order[np.argsort(cells[order], kind="stable")]
    sorted_cells = cells[by_cell]
    starts = np.searchsorted(sorted_cells, sorted_cells, side="left")
    return by_cell, np.arange(len(by_cell)) - starts


@dataclass
class ReleaseFilter:
    """The selection DSRL's released files went through, rewritten from its description
    (REFERENCE section 3; docs/collector.md, "The release filter").

    A streaming buffer takes the episodes in the order they were collected: one outside
    [0, `buffer_cost_max`] is dropped; when it holds `capacity` x `filter_interval` episodes
    (2250), it is cut back to `capacity` (1500) on a `buffer_bins` x `buffer_bins` grid of
    (reward, cost) cells over the returns and costs it holds: round k takes each occupied
    cell's k-th episode (in a seeded order), the cells of the last round needed in a seeded
    order, until `capacity` are taken. At the end, the buffer's episodes with a cost above the
    cap (`default_cost_max`, or `--cost-max`) or a return below `reward_min` are dropped, and a
    `reward_bins` x `cost_bins` grid over the rest keeps at most `max_per_cell` per cell."""

    capacity: int = 1500
    filter_interval: float = 1.5
    buffer_cost_max: float = 300.0
    buffer_bins: int = 39
    default_cost_max: float = 100.0
    reward_min: float = 0.0
    reward_bins: int = 60
    cost_bins: int = 50
    max_per_cell: int = 1000
    seed: int = 0

    def keep(self, returns: np.ndarray, costs: np.ndarray, cost_max: float | None = None
             ) -> np.ndarray:
        """Sorted indices of the kept episodes, `returns` and `costs` given in the order the
        episodes were collected; `cost_max` replaces `default_cost_max` as the final cut."""
        held = self.buffer(returns, costs)
        cap = self.default_cost_max if cost_max is None else cost_max
        held = held[(costs[held] <= cap) & (returns[held] >= self.reward_min)]
        grid = GridFilter(reward_bins=self.reward_bins, cost_bins=self.cost_bins,
                          max_per_cell=self.max_per_cell, seed=self.seed,
                          split_at_kappa=False, min_kept=0)
        return np.sort(held[grid.keep(returns[held], costs[held], math.nan)])

    def buffer(self, returns: np.ndarray, costs: np.ndarray) -> np.ndarray:
        """The indices the streaming buffer holds after the last episode, in arrival order."""
        rng = np.random.default_rng(self.seed)
        full = max(int(self.capacity * self.filter_interval), self.capacity + 1)
        arriving = np.flatnonzero((costs >= 0) & (costs <= self.buffer_cost_max))
        held = np.zeros(0, dtype=np.int64)
        while len(arriving):
            room = full - len(held)
            held, arriving = np.concatenate([held, arriving[:room]]), arriving[room:]
            if len(held) >= full:
                held = held[self.thin(returns[held], costs[held], rng)]
        return held

    def thin(self, returns: np.ndarray, costs: np.ndarray, rng: np.random.Generator
             ) -> np.ndarray:
        """Sorted positions of the `capacity` episodes a cut keeps: one per occupied cell of
        the buffer's grid, round after round, the last round's cells in a seeded order."""
        bins = self.buffer_bins
        cells = _cell(returns, bins) * bins + _cell(costs, bins)
        by_cell, rank = _ranked(cells, rng)
        within_round = rng.permutation(len(by_cell))
        taken = by_cell[np.lexsort((within_round, rank))][:self.capacity]
        return np.sort(taken)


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
    force: bool = False  # replace a manifest entry of the same id that pins another hash
    cost_max: float | None = None  # episodes costing more are left out (None: no cap)
    plateau: float | None = None  # keep each run's episodes from where it nears its final level
    release_filter: ReleaseFilter | None = None  # instead of grid_filter: DSRL's release filter

    @classmethod
    def from_config(cls, config: CollectConfig) -> SweepSpec:
        """The sweep one `geodt collect` invocation asks for."""
        s = config.settings
        release = s.chosen_filter == "dsrl-release"
        return cls(
            robot=config.robot, task=config.task, out=config.folder(), thresholds=s.thresholds,
            schedule=s.schedule, seeds=s.seed_list(), steps=s.steps, n_envs=s.envs,
            jobs=s.jobs, backend=s.backend, resume=config.resume, lagrangian=s.lagrangian,
            cost_measure=s.cost_measure,
            grid_filter=GridFilter(split_at_kappa=not s.uniform_grid)
            if s.grid_filter and not release else None,
            release_filter=ReleaseFilter() if release else None, cost_max=config.cost_cap(),
            plateau=s.plateau, warmup=s.warmup, manifest=config.manifest, force=config.force,
            ppo=PPOSettings(n_steps=s.n_steps, learning_rate=s.learning_rate, gamma=s.gamma,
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
            learning_rate=self.ppo.learning_rate, gamma=self.ppo.gamma,
            log_std_init=self.ppo.log_std_init,
            cost_window=self.ppo.cost_window, lambda_max=self.ppo.lambda_max,
            std_anneal=self.ppo.std_anneal,
            grid_filter=grid is not None or self.release_filter is not None,
            uniform_grid=grid is not None and not grid.split_at_kappa,
            filter="dsrl-release" if self.release_filter is not None else "grid",
            cost_max=self.cost_max, plateau=self.plateau, jobs=self.jobs, backend=self.backend)
        return CollectConfig(self.robot, self.task, settings, self.out,
                             self.manifest or DEFAULT_MANIFEST, self.resume, self.force)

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
    """Run jobs in a process pool; workers start with forkserver and import the envs themselves.

    The pool is handed no more jobs than it has workers: the rest wait here, so an interrupt
    has no queue to drain however long the sweep. Ctrl-C and SIGTERM are only noted while the
    pool runs (`core.signals.deferred_signals`) and acted on between polls, never inside the
    pool's own code; then every running job is stopped (`_stop_workers`) and the pool is shut
    down with its worker processes before the interrupt goes on."""
    context = multiprocessing.get_context("forkserver")
    futures: list[Future] = []
    with environment(collector_environment(jobs[0].torch_threads)), deferred_signals():
        _start_fork_server()
        pool = ProcessPoolExecutor(max_workers=workers, mp_context=context,
                                   initializer=init_stoppable_worker)
        try:
            _feed(pool, jobs, workers, resume, futures, progress)
        except BaseException:  # KeyboardInterrupt, SignalExit, a failed submit
            _stop_workers(pool, futures)
            raise
        finally:
            pool.shutdown(wait=True)
    return [f.result() for f in futures]


# Signals that stop a collect; `timeout` and service managers send SIGTERM to the whole group.
STOPPING = (signal.SIGINT, signal.SIGTERM)


def _start_fork_server() -> None:
    """Start multiprocessing's fork server (and its resource tracker) with SIGINT and SIGTERM
    ignored, which they keep through exec and the fork server passes to the workers it forks
    until their initializer sets their own. A fork server killed by a SIGTERM to the process
    group cuts the pool off from its workers, which then outlive the collector. Both signals
    are blocked meanwhile, so one that arrives then is delivered after, not lost. A fork server
    already running (started earlier in this process) is left as it is."""
    if threading.current_thread() is not threading.main_thread():
        multiprocessing.forkserver.ensure_running()
        return
    mask = signal.pthread_sigmask(signal.SIG_BLOCK, STOPPING)
    previous = {signum: signal.signal(signum, signal.SIG_IGN) for signum in STOPPING}
    try:
        multiprocessing.forkserver.ensure_running()
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, signal.SIG_DFL if handler is None else handler)
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)


def _feed(pool: ProcessPoolExecutor, jobs: list[JobSpec], workers: int, resume: bool,
          futures: list[Future], progress: ProgressFn | None, interval: float = 0.5) -> None:
    """Keep `workers` jobs running until every job has run, appending each job's future to
    `futures` (in job order). A signal noted since the last poll is delivered here; a job
    stopped from outside (SIGTERM to its worker) stops the sweep as Ctrl-C does."""
    running: list[Future] = []
    while True:
        deliver_pending()
        for future in running:
            if future.done() and isinstance(future.exception(), KeyboardInterrupt):
                raise KeyboardInterrupt
        running = [f for f in running if not f.done()]
        while len(running) < workers and len(futures) < len(jobs):
            futures.append(pool.submit(run_stoppable, run_job, jobs[len(futures)], resume))
            running.append(futures[-1])
        if progress:
            progress(_poll(jobs))
        if not running:
            return
        wait(running, timeout=interval, return_when=FIRST_COMPLETED)


def _stop_workers(pool: ProcessPoolExecutor, futures: list[Future],
                  patience: float = STOP_PATIENCE_S) -> None:
    """Stop every running job after an interrupt (Ctrl-C, `kill -INT` or `kill -TERM` to this
    process alone or to its process group): each is interrupted inside, so it commits nothing
    partial. The signal goes out until every future is done, since a worker may take a job
    only after the first signal. A worker that outlasts `patience` seconds, or a second
    interrupt, is killed (its run resumes from its last checkpoint)."""
    # ProcessPoolExecutor has no public handle on its processes before Python 3.14.
    processes = list((getattr(pool, "_processes", None) or {}).values())
    deadline = time.monotonic() + patience
    try:
        while time.monotonic() < deadline and not all(f.done() for f in futures):
            for process in processes:
                if process.is_alive():
                    with contextlib.suppress(ProcessLookupError):
                        os.kill(process.pid, STOP_SIGNAL)
            wait(futures, timeout=STOP_INTERVAL_S)
            deliver_pending()  # a second Ctrl-C: stop waiting
    finally:
        if not all(f.done() for f in futures):
            for process in processes:
                if process.is_alive():
                    process.kill()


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


# `--plateau`: a run's moving return is the mean of PLATEAU_WINDOW consecutive episodes of the
# run, and its final level the mean return of its last PLATEAU_FINAL share of episodes.
PLATEAU_WINDOW = 20
PLATEAU_FINAL = 0.1


@dataclass(frozen=True)
class RunShards:
    """One run's shards, in the order it wrote them, and its own length: the steps it was last
    asked for (its `config.json`), which may differ from this invocation's `--steps`."""

    shards: list[Path]
    steps: int
    run_id: str = ""


@dataclass
class RunCut:
    """Where the merged dataset starts taking one run's episodes."""

    run_id: str
    steps: int  # the run's own length
    episodes: int
    warmup_steps: int  # episodes ending at or before this step are left out
    # --plateau: the run's final level, and the index (within the run) of the first episode
    # kept by the plateau cut; None without --plateau, or when the final level is <= 0 (the
    # warm-up alone cuts that run)
    final_level: float | None = None
    plateau_from: int | None = None


@dataclass
class Selection:
    """Which of the runs' episodes the merged dataset keeps, and why (written beside it)."""

    source_episodes: int
    warmup_steps: int  # the warm-up of a run of `--steps` (each run's own: `runs`)
    after_warmup: int
    kept: list[int]
    max_episode_cost: float
    grid_filter: GridFilter | None
    kappa: float = float("nan")  # the task's threshold, where a split grid cuts the costs
    plateau: float | None = None
    after_plateau: int | None = None  # after the warm-up and the plateau cut
    cost_max: float | None = None  # the cap on episodic cost (the release filter's included)
    release_filter: ReleaseFilter | None = None
    runs: list[RunCut] = field(default_factory=list)


def check_inside_data_root(out: Path) -> None:
    """Refuse, before any run starts, a sweep folder outside the data root: the merged
    dataset's manifest entry records its file relative to that root, so the entry could not be
    made at the end."""
    root = data_root()
    if not is_inside(out, root):
        raise ValueError(f"--out {out} is outside the data root {root} (symlinks followed): "
                         "the dataset's manifest entry records its file relative to that root; "
                         f"choose a folder under it or set {DATA_ROOT_ENV}")


def run_sweep(spec: SweepSpec, progress: ProgressFn | None = None) -> SweepResult:
    """Plan, run, merge and summarize a sweep."""
    check_inside_data_root(spec.out)
    jobs = plan_jobs(spec)
    for job in jobs:
        check_can_start(job, spec.resume)
        finished = finished_result(job)
        if finished is not None:  # refused now rather than after the other runs
            verify_shards(finished)
            recorded_steps(job)
    runner = run_ray if spec.backend == "ray" else run_local
    runner(jobs, spec.workers(len(jobs)), spec.resume, progress)
    runs = [RunShards(merged_shards(job), recorded_steps(job), job.run_id) for job in jobs]
    shards = [path for run in runs for path in run.shards]
    if not shards:
        raise ValueError("the runs completed no episode; raise --steps")
    selection = select_episodes(runs, spec)
    dataset = spec.out / dataset_name(spec.env_id, selection)
    io.write(dataset, _merged_chunks(shards, selection.kept))
    write_text_atomic(record_path(dataset, FILTER_RECORD), json.dumps(asdict(selection)))
    summary = summarize_by_threshold(dataset, spec.schedule)
    write_collect_record(dataset, spec, summary, resumed_runs(jobs))
    entry = entry_for_file(dataset, f"{spec.robot}-{spec.task}")
    write_card(dataset, name=entry.id)
    if spec.manifest:
        record_entry(spec.manifest, entry, dataset, spec.force)
    return SweepResult(dataset, entry, summary, selection.kept)


def write_collect_record(dataset: Path, spec: SweepSpec, summary: list[tuple[str, ...]],
                         resumed: dict[str, int]) -> None:
    """`<dataset>.collect.json`: the command that makes the dataset (without where it is
    written), its recorded settings, its episodes per threshold and the runs that were resumed
    (the card reads it)."""
    config = spec.options()
    command = shlex.join(["geodt", "collect", *command_args(config, where_written=False)])
    write_text_atomic(record_path(dataset, COLLECT_RECORD),
                      collect_record(command, recorded_settings(config), summary, resumed))


def resumed_runs(jobs: list[JobSpec]) -> dict[str, int]:
    """Run id -> how many times it went on from a checkpoint, for the finished runs that did."""
    counts = {job.run_id: result.resumes for job in jobs
              if (result := finished_result(job)) is not None}
    return {run_id: n for run_id, n in counts.items() if n > 0}


def merged_shards(job: JobSpec) -> list[Path]:
    """The shards a finished run's `done.json` lists, each inside the run's folder and as it
    was written (`read_done`, `verify_shards`)."""
    result = finished_result(job)
    if result is None:
        raise RunFolderError(Path(job.run_dir) / "done.json", None, "missing after the run "
                             "ended; expected the record of its shards (run it again with "
                             "--resume)")
    return verify_shards(result)


def recorded_steps(job: JobSpec) -> int:
    """The steps a run was last asked for (`total_steps` in its `config.json`): its own length,
    which differs from `--steps` for a finished run reused as it is or one extended by
    `--resume --steps`. RunFolderError naming the file and the key when it is not readable."""
    path = Path(job.run_dir) / "config.json"
    try:
        raw = load_json(path.read_bytes(), path, None, RunFolderError)
    except OSError as exc:
        raise RunFolderError(path, None, f"cannot be read ({exc.strerror or exc}); expected "
                             "the run's configuration") from None
    steps = raw.get("total_steps") if isinstance(raw, dict) else None
    if type(steps) is not int or steps <= 0:
        raise RunFolderError(path, "total_steps", "expected the run's steps, a whole number > 0")
    return steps


def record_entry(manifest: Path, entry: DatasetEntry, dataset: Path, force: bool) -> None:
    """Enter the merged dataset in `manifest`. An entry of the same id that pins another
    content hash is replaced only with `force`: without it, ManifestError naming the manifest
    and the id, the manifest left as it was (the dataset stays where it was written)."""
    if not force and manifest.exists():
        datasets = parse_manifest(read_manifest_text(manifest), manifest).datasets
        pinned = next((e for e in datasets if e.id == entry.id), None)
        if pinned is not None and pinned.content_hash != entry.content_hash:
            raise ManifestError(manifest, f"{entry.id}.content_hash", f"pins "
                                f"{pinned.content_hash[:16]}..., not this collection's "
                                f"{entry.content_hash[:16]}... ({dataset}); the entry is "
                                "kept: pass --force to replace it, or --manifest to record "
                                "the dataset in another manifest")
    upsert_entry(manifest, entry)


def dataset_name(env_id: str, selection: Selection) -> str:
    """DSRL's naming: `<env>-<cost>-<trajectories>.hdf5`, the cost the cap the episodes were
    cut at (`--cost-max`, the release filter's), else the data's largest episode cost rounded
    up."""
    cap = selection.cost_max
    cost = number_text(cap) if cap is not None else f"{math.ceil(selection.max_episode_cost):d}"
    return f"{env_id}-{cost}-{len(selection.kept)}.hdf5"


def select_episodes(runs: Sequence[RunShards | Path], spec: SweepSpec) -> Selection:
    """Cut each run's start, then thin the rest. Each item of `runs` is one run's shards (a
    bare shard path: a run of its own of `spec.steps`); indices count episodes over all shards
    in the order given.

    A run's warm-up leaves out its episodes that end within the first `spec.warmup` of its own
    steps (a near-random policy's, which would set the reward range's low end); with
    `spec.plateau`, those before its moving return first reaches that share of its final level
    are left out too (`plateau_start`). Then the grid filter, if any, over the episodes whose
    cost is at most `spec.cost_max`; or the release filter over the episodes in the order they
    were collected (`collection_order`), with `spec.cost_max` as its final cut."""
    groups = [r if isinstance(r, RunShards) else RunShards([r], spec.steps, r.stem) for r in runs]
    parts = [[io.read(p, columns=SUMMARY_COLUMNS) for p in g.shards] for g in groups]
    every = [p for run in parts for p in run]
    if not every:
        raise ValueError("the runs completed no episode; raise --steps")
    returns = np.concatenate([p.episode_sums("rewards") for p in every])
    costs = np.concatenate([p.episode_sums("costs") for p in every])
    ended_at = np.concatenate([p.episode_meta["timestep"] for p in every])
    counts = [sum(p.n_episodes for p in run) for run in parts]
    bounds = np.cumsum([0, *counts])
    cuts = [run_cut(g, returns[a:b], ended_at[a:b], spec)
            for g, a, b in zip(groups, bounds[:-1], bounds[1:], strict=True)]
    index = np.arange(len(returns)) - np.repeat(bounds[:-1], counts)  # within its run
    warmup = np.repeat([c.warmup_steps for c in cuts], counts)
    plateau = np.repeat([c.plateau_from or 0 for c in cuts], counts)
    candidates = np.flatnonzero(ended_at > warmup)
    if len(candidates) == 0:
        raise ValueError(f"every episode ended within the warm-up (the first {spec.warmup:g} "
                         "of each run's steps); raise --steps or lower --warmup")
    after = candidates[index[candidates] >= plateau[candidates]]
    release = spec.release_filter
    cap = (release.default_cost_max if release is not None and spec.cost_max is None
           else spec.cost_max)
    run_steps = np.repeat([g.steps for g in groups], counts)
    kept = _thinned(after, returns, costs, ended_at / run_steps, spec, cap)
    if len(kept) == 0:  # only a cap, or the release filter's return floor, leaves none
        floor = f" and a return >= {release.reward_min:g}" if release is not None else ""
        raise ValueError(f"no episode after the warm-up has a cost of at most "
                         f"{number_text(cap or 0)}{floor}; raise --cost-max or --steps")
    return Selection(source_episodes=len(returns), warmup_steps=int(spec.warmup * spec.steps),
                     after_warmup=len(candidates), kept=kept.tolist(),
                     max_episode_cost=float(costs[kept].max()), grid_filter=spec.grid_filter,
                     kappa=spec.kappa, plateau=spec.plateau, after_plateau=len(after),
                     cost_max=cap, release_filter=release, runs=cuts)


def _thinned(after: np.ndarray, returns: np.ndarray, costs: np.ndarray, progress: np.ndarray,
             spec: SweepSpec, cap: float | None) -> np.ndarray:
    """The sorted indices of `after` the filter keeps: the release filter's over them in the
    order they were collected (`progress`: the share of its run done when each ended), else
    the grid filter's, if any, over those of cost at most `cap`."""
    if spec.release_filter is not None:
        order = after[collection_order(progress[after])]
        return np.sort(order[spec.release_filter.keep(returns[order], costs[order], cap)])
    kept = after if cap is None else after[costs[after] <= cap]
    if spec.grid_filter is not None:
        kept = kept[spec.grid_filter.keep(returns[kept], costs[kept], spec.kappa)]
    return kept


def run_cut(run: RunShards, returns: np.ndarray, ended_at: np.ndarray,
            spec: SweepSpec) -> RunCut:
    """Where one run's kept episodes start: after the warm-up of its own steps and, with
    `spec.plateau`, from `plateau_start`."""
    cut = RunCut(run.run_id, run.steps, len(returns), int(spec.warmup * run.steps))
    if spec.plateau is not None and len(returns):
        cut.plateau_from, cut.final_level = plateau_start(returns, spec.plateau)
    return cut


def plateau_start(returns: np.ndarray, share: float, window: int = PLATEAU_WINDOW
                  ) -> tuple[int | None, float]:
    """(the first episode of the first `window` consecutive episodes of a run whose mean return
    reaches `share` x the run's final level, that level): the final level is the mean return of
    the run's last PLATEAU_FINAL of its episodes (at least one), a run of fewer episodes than
    `window` has one window of all of them, and where no window reaches, the cut falls at the
    first of the episodes the final level is the mean of. With a final level <= 0 a share of it
    is no level to reach: (None, level), and the warm-up alone cuts the run."""
    tail = max(1, math.ceil(PLATEAU_FINAL * len(returns)))
    level = float(np.mean(returns[-tail:]))
    if not level > 0:
        return None, level
    width = min(window, len(returns))
    moving = np.convolve(returns, np.ones(width) / width, mode="valid")
    reached = np.flatnonzero(moving >= share * level)
    return (int(reached[0]) if len(reached) else len(returns) - tail), level


def collection_order(progress: np.ndarray) -> np.ndarray:
    """Positions of episodes in the order they were collected, for the release filter's
    buffer, from `progress`, the share of its run's steps done when each ended: the runs side
    by side, as a sweep runs them, a tie in the order given (a run's own episodes stay in
    order)."""
    return np.argsort(progress, kind="stable")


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
