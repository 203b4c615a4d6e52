"""Launching a study: plan, run what is ready, plan again, until nothing is left to run.

Each round runs every ready piece (missing, its inputs known, its dependencies done) through a
backend: `local` runs them one after another (`--jobs 1`, their output shown) or `--jobs N` at
a time in a pool of threads, each waiting on its piece's command; `ray` makes each piece one
Ray task (`ray.remote`) with the CPUs of `resources.cpus` and, for training, the GPUs of
`resources.train_gpus`. A failed piece is reported at the end; the pieces that need it wait,
every other piece goes on. Stale pieces stop the study before anything runs, unless `--force`.
"""

from __future__ import annotations

import importlib.util
import os
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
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
        _rounds(run, jobs, backend, force, ctx, say)
    run.seconds = time.time() - started
    return run


def _rounds(run: StudyRun, jobs: int, backend: str, force: bool, ctx: RunContext,
            say: Say) -> None:
    """Run the ready pieces, plan again, until no piece is ready (each is tried once)."""
    study = run.plan.study
    launcher: LocalLauncher | RayLauncher | None = None  # Ray starts when there is work
    tried: set[str] = set()
    try:
        while True:
            ready = [p for p in run.plan.ready(force) if p.id not in tried]
            if not ready:
                return
            tried.update(p.id for p in ready)
            if launcher is None:
                launcher = RayLauncher(study, jobs) if backend == "ray" else LocalLauncher(jobs)
            run.results += launcher.run(ready, ctx, say)
            run.plan = make_plan(study)
            refuse_stale(run.plan, force)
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
    """Pieces in this process's threads, each running its command as a child process."""

    def __init__(self, jobs: int) -> None:
        self.jobs = jobs

    def run(self, pieces: list[Piece], ctx: RunContext, say: Say) -> list[PieceResult]:
        """Run the pieces (in order, or `jobs` at a time); one result per piece."""
        if self.jobs == 1:
            results = []
            for piece in pieces:
                announce(piece, say, ctx.echo)
                results.append(execute(piece, ctx))
                say(outcome(results[-1]))
            return results
        with ThreadPoolExecutor(max_workers=self.jobs) as pool:
            futures = []
            for piece in pieces:
                announce(piece, say, False)
                futures.append(pool.submit(execute, piece, ctx))
            results = []
            try:
                for future in futures:
                    results.append(future.result())
                    say(outcome(results[-1]))
            except KeyboardInterrupt:  # no queued piece starts; the running ones stop
                for future in futures:
                    future.cancel()
                stop_running()
                raise
        return results

    def close(self) -> None:
        """Nothing to release."""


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

    def run(self, pieces: list[Piece], ctx: RunContext, say: Say) -> list[PieceResult]:
        """Submit one task per piece, then collect the results in order."""
        refs = []
        for piece in pieces:
            announce(piece, say, False)
            gpus = self.train_gpus if kind_of(piece).gpus else 0
            refs.append(self.task.options(num_cpus=self.cpus, num_gpus=gpus).remote(piece, ctx))
        results = []
        try:
            for piece, ref in zip(pieces, refs, strict=True):
                results.append(self._result(piece, ref))
                say(outcome(results[-1]))
        except KeyboardInterrupt:
            for ref in refs:  # each task stops its command as Ctrl-C would
                self.ray.cancel(ref)
            raise
        return results

    def _result(self, piece: Piece, ref: Any) -> PieceResult:
        try:
            return self.ray.get(ref)
        except self.ray.exceptions.RayError as exc:  # the task itself died (worker lost)
            return PieceResult(piece.id, False, exit=1,
                               message=f"Ray task failed: {exc}".splitlines()[0])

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
