"""Settings for worker processes started by the collector and by evaluation (light to import:
a worker that imports this does not pull in torch)."""

from __future__ import annotations

import os
import signal
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any, TypeVar

__all__ = ["BLAS_CODE_PATH", "STOP_SIGNAL", "THREAD_VARIABLES", "collector_environment",
           "environment", "init_stoppable_worker", "run_stoppable", "stop_requested",
           "worker_threads"]

THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
# MKL's conditional numerical reproducibility switch. Left unset, MKL picks its kernels by
# processor, so a collection's bits can differ between processor types (docs/datasets.md);
# `MKL_CBWR=AVX2` fixes one path for every x86-64 processor with AVX2, at about 10% of the
# collector's speed (docs/benchmarks.md). The collector leaves the choice to the user and passes
# a value the user set on to its job processes (Ray's included).
BLAS_CODE_PATH = "MKL_CBWR"


def worker_threads(threads: int) -> dict[str, str]:
    """Environment that caps a worker's BLAS/OpenMP threads: jobs running side by side would
    otherwise each start one thread per core and slow each other down (measured: 0.63 -> 0.75
    of raw env speed on BallReach with two jobs on two cores)."""
    return {name: os.environ.get(name, str(threads)) for name in THREAD_VARIABLES}


def collector_environment(threads: int) -> dict[str, str]:
    """Environment of the collector's job processes: capped threads, and MKL's code path when
    the user fixed one (`MKL_CBWR`)."""
    chosen = os.environ.get(BLAS_CODE_PATH)
    return {**worker_threads(threads), **({BLAS_CODE_PATH: chosen} if chosen is not None else {})}


@contextmanager
def environment(values: dict[str, str]) -> Iterator[None]:
    """Set environment variables for the duration (inherited by processes started inside)."""
    saved = {k: os.environ.get(k) for k in values}
    os.environ.update(values)
    try:
        yield
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value


# How a pool's owner stops the job a worker is running: Ctrl-C goes to the whole process group,
# so workers ignore SIGINT and leave the stopping to their owner, who sends this signal. The
# handler only raises a flag that the job checks between env steps: an exception raised from a
# signal handler can land anywhere (a garbage-collection callback swallows it, for one). SIGTERM
# (`timeout` and service managers send it to the whole group) raises the same flag, so a worker
# stops its job at the next step instead of dying in the middle of a write.
STOP_SIGNAL = signal.SIGUSR1
_stop = False
T = TypeVar("T")


def _request_stop(signum: int, frame: Any) -> None:
    global _stop
    _stop = True


def stop_requested() -> bool:
    """Whether this worker's owner asked the running job to stop."""
    return _stop


def init_stoppable_worker() -> None:
    """Pool initializer: ignore Ctrl-C; `STOP_SIGNAL` and SIGTERM ask the running job to
    stop."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(STOP_SIGNAL, _request_stop)
    signal.signal(signal.SIGTERM, _request_stop)
    # The fork server may have been started with both blocked (collect/sweep.py), a mask that
    # its children inherit.
    signal.pthread_sigmask(signal.SIG_UNBLOCK, (signal.SIGINT, signal.SIGTERM))


def run_stoppable(function: Callable[..., T], *args: Any) -> T:
    """Run one job in a worker set up by `init_stoppable_worker`; the job polls
    `stop_requested()` and ends with a KeyboardInterrupt, as after Ctrl-C."""
    global _stop
    _stop = False
    return function(*args)
