"""Settings for worker processes started by the collector and by evaluation (light to import:
a worker that imports this does not pull in torch)."""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager

__all__ = ["THREAD_VARIABLES", "environment", "worker_threads"]

THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def worker_threads(threads: int) -> dict[str, str]:
    """Environment that caps a worker's BLAS/OpenMP threads: jobs running side by side would
    otherwise each start one thread per core and slow each other down (measured: 0.63 -> 0.75
    of raw env speed on BallReach with two jobs on two cores)."""
    return {name: os.environ.get(name, str(threads)) for name in THREAD_VARIABLES}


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
