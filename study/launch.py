"""Launching a study: plan, start what is ready, plan again whenever pieces end, until
nothing runs and nothing is left to start.

Ready pieces (missing, inputs known, dependencies done) start in the plan's order through a
backend: `local` runs them one after another (`--jobs 1`, their output shown) or keeps `--jobs
N` of them running in a pool of threads, each waiting on its piece's command; `ray` submits
every ready piece as one Ray task (`ray.remote`) with the CPUs of `resources.cpus` and, for
training, the GPUs of `resources.train_gpus`, and Ray places them as its resources allow. A
failed piece is reported at the end; the pieces that need it wait, every other piece goes on.
Stale pieces stop the study before anything runs (and when a new plan finds one), unless
`--force`.
"""

from __future__ import annotations

import importlib.util
import os
import sys
import time
from collections.abc import Callable
from concurrent.futures import FIRST_COMPLETED, Future, ThreadPoolExecutor, wait
from dataclasses import dataclass, field
from typing import Any

from geodt.collect.config import BACKENDS
from geodt.collect.sweep import usable_cores
from geodt.collect.workers import environment
from geodt.study.commands import RunContext, stop_running
from geodt.study.kinds import kind_of
from geodt.study.piece import STALE, Piece
from geodt.study.pieces import PieceResult, execute
from geodt.study.plan import Plan, make_plan
from geodt.study.spec import Study, StudyError

RAY_MISSING = "--backend ray needs Ray, which is not installed: pip install 'geodt[ray]'"
Say = Callable[[str], None]


@dataclass
class StudyRun:
    """What `run_study` did."""

    plan: Plan
    results: list[PieceResult] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def failed(self) -> list[PieceResult]:
        """The pieces that failed."""
        return [r for r in self.results if not r.ok]

    @property
    def made(self) -> list[PieceResult]:
        """The pieces this run made (not those another process made while it waited)."""
        return [r for r in self.results if r.ok and not r.skipped]


def check_options(jobs: int, backend: str) -> None:
    """Refuse `--jobs` below 1, an unknown backend, and Ray when it is not installed."""
    if jobs < 1:
        raise ValueError(f"--jobs {jobs}; expected >= 1")
    if backend not in BACKENDS:
        raise ValueError(f"--backend {backend!r}; expected local or ray")
    if backend == "ray" and importlib.util.find_spec("ray") is None:
        raise ValueError(RAY_MISSING)


def refuse_stale(plan: Plan, force: bool) -> None:
    """Stop (exit 2) on pieces whose records differ from the plan, unless forced."""
    stale = plan.stale()
    if stale and not force:
        first = stale[0]
        more = f" (and {len(stale) - 1} more stale piece(s))" if len(stale) > 1 else ""
        raise StudyError(first.records.folder, first.id, f"{first.note}; pass --force to redo "
                         f"it{more}")


def run_study(study: Study, jobs: int = 1, backend: str = "local", force: bool = False,
              say: Say = print) -> StudyRun:
    """Make every missing piece of `study`; returns the final plan and what each piece did."""
    check_options(jobs, backend)
    started = time.time()
    plan = make_plan(study)
    refuse_stale(plan, force)
    ctx = RunContext(cwd=os.getcwd(), env=plan.env, echo=jobs == 1 and backend == "local",
                     threads=max(1, usable_cores() // jobs) if jobs > 1 else None)
    run = StudyRun(plan)
    with environment(plan.env):  # the data pieces run in this process
        _schedule(run, jobs, backend, force, ctx, say)
    run.seconds = time.time() - started
    return run


def _schedule(run: StudyRun, jobs: int, backend: str, force: bool, ctx: RunContext,
              say: Say) -> None:
    """Keep the launcher's slots full: start ready pieces (in the plan's order) while a slot is
    free and, each time pieces end, plan again, so that a run's evaluations start as soon as it
    is trained. Ends when nothing runs and no piece is ready; each piece is tried once."""
    study = run.plan.study
    launcher: LocalLauncher | RayLauncher | None = None  # Ray starts when there is work
    tried: set[str] = set()
    try:
        while True:
            ready = [p for p in run.plan.ready(force) if p.id not in tried]
            if launcher is None and ready:
                launcher = RayLauncher(study, jobs) if backend == "ray" else LocalLauncher(jobs)
            if launcher is None:
                return
            for piece in ready[:launcher.free()]:
                tried.add(piece.id)
                launcher.start(piece, ctx, say)
            if not launcher.busy():
                return
            run.results += launcher.wait(say)
            run.plan = make_plan(study)
            refuse_stale(run.plan, force)
    except KeyboardInterrupt:
        if launcher is not None:
            launcher.stop()
        raise
    finally:
        if launcher is not None:
            launcher.close()


def announce(piece: Piece, say: Say, echo: bool) -> None:
    """The line that says a piece starts (a heading above its output when echoed)."""
    what = "redo (--force)" if piece.state == STALE else \
        ("wait for" if piece.state == "running" else "make")
    line = f"{what} {piece.id}" + (f" ({piece.note})" if piece.note else "")
    say(f"\n=== {line}" if echo else line)


def outcome(result: PieceResult) -> str:
    """The line that says how a piece ended."""
    if result.skipped:
        return f"done {result.piece_id} (made by another process)"
    if result.ok:
        return f"done {result.piece_id} ({result.seconds:.0f} s)"
    return f"FAILED {result.piece_id}: exit {result.exit}: {result.message} (log {result.log})"


class LocalLauncher:
    """Pieces in this process: with one job each runs to its end when started, its output
    shown; with more, each in a thread of a pool of `jobs`, waiting on its command."""

    def __init__(self, jobs: int) -> None:
        self.jobs = jobs
        self.pool = ThreadPoolExecutor(max_workers=jobs) if jobs > 1 else None
        self.running: dict[Future[PieceResult], Piece] = {}
        self.ended: list[PieceResult] = []  # with one job: the piece run by `start`

    def free(self) -> int:
        """How many pieces can start now."""
        return self.jobs - self.busy()

    def busy(self) -> int:
        """How many pieces were started and not yet handed back by `wait`."""
        return len(self.running) + len(self.ended)

    def start(self, piece: Piece, ctx: RunContext, say: Say) -> None:
        """Start the piece (with one job: run it)."""
        announce(piece, say, ctx.echo)
        if self.pool is None:
            self.ended.append(execute(piece, ctx))
            say(outcome(self.ended[-1]))
        else:
            self.running[self.pool.submit(execute, piece, ctx)] = piece

    def wait(self, say: Say) -> list[PieceResult]:
        """Wait until at least one started piece has ended; the results of those that have."""
        if self.running:
            done, _ = wait(self.running, return_when=FIRST_COMPLETED)
            for future in [f for f in self.running if f in done]:  # in the order started
                del self.running[future]
                self.ended.append(future.result())
                say(outcome(self.ended[-1]))
        ended, self.ended = self.ended, []
        return ended

    def stop(self) -> None:
        """After an interrupt: stop the commands still running."""
        stop_running()

    def close(self) -> None:
        """Wait for the pool's threads to end."""
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)


class RayLauncher:
    """One Ray task per piece, on the cluster in RAY_ADDRESS or a local instance."""

    def __init__(self, study: Study, jobs: int) -> None:
        try:
            import ray
        except ImportError:
            raise ValueError(RAY_MISSING) from None
        self.ray = ray
        self.started = not ray.is_initialized()
        if self.started:
            num_cpus = None if os.environ.get("RAY_ADDRESS") else jobs  # None: the cluster's
            ray.init(num_cpus=num_cpus, include_dashboard=False, log_to_driver=False)
        self.cpus = study.resources.cpus
        self.train_gpus = train_gpus(study.resources.train_gpus, ray)
        self.task = ray.remote(execute)
        self.running: dict[Any, Piece] = {}

    def free(self) -> int:
        """No bound: every ready piece is submitted, and Ray queues what its CPUs and GPUs
        cannot place yet."""
        return sys.maxsize

    def busy(self) -> int:
        """How many submitted tasks have not been handed back by `wait`."""
        return len(self.running)

    def start(self, piece: Piece, ctx: RunContext, say: Say) -> None:
        """Submit the piece as one task."""
        announce(piece, say, False)
        gpus = self.train_gpus if kind_of(piece).gpus else 0
        ref = self.task.options(num_cpus=self.cpus, num_gpus=gpus).remote(piece, ctx)
        self.running[ref] = piece

    def wait(self, say: Say) -> list[PieceResult]:
        """Wait until at least one task has ended; the results of those that have."""
        done, _ = self.ray.wait(list(self.running), num_returns=1)
        results = []
        for ref in [r for r in self.running if r in done]:
            results.append(self._result(self.running.pop(ref), ref))
            say(outcome(results[-1]))
        return results

    def _result(self, piece: Piece, ref: Any) -> PieceResult:
        try:
            return self.ray.get(ref)
        except self.ray.exceptions.RayError as exc:  # the task itself died (worker lost)
            return PieceResult(piece.id, False, exit=1,
                               message=f"Ray task failed: {exc}".splitlines()[0])

    def stop(self) -> None:
        """After an interrupt: each task stops its command as Ctrl-C would."""
        for ref in self.running:
            self.ray.cancel(ref)

    def close(self) -> None:
        """Stop the local Ray instance this launcher started."""
        if self.started:
            self.ray.shutdown()


def train_gpus(setting: str | float, ray: Any) -> float:
    """GPUs per training task: `auto` is 1 when the cluster or this machine has a GPU."""
    if setting != "auto":
        return float(setting)
    if ray.cluster_resources().get("GPU", 0) > 0:
        return 1.0
    import torch

    return 1.0 if torch.cuda.is_available() else 0.0
