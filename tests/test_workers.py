"""The worker processes' settings alone: thread caps that keep the user's own, the environment
block that puts every variable back, and the stop flag of a stoppable worker (in a real forked
process: Ctrl-C ignored, SIGTERM and the stop signal raising the flag, a new job starting
unstopped)."""

from __future__ import annotations

import multiprocessing
import os
import signal

import pytest

from geodt.collect import workers
from geodt.collect.workers import (
    STOP_SIGNAL,
    THREAD_VARIABLES,
    environment,
    init_stoppable_worker,
    run_stoppable,
    stop_requested,
    worker_threads,
)


def test_thread_caps_keep_a_count_the_user_set(monkeypatch: pytest.MonkeyPatch) -> None:
    for name in THREAD_VARIABLES:
        monkeypatch.delenv(name, raising=False)
    monkeypatch.setenv("MKL_NUM_THREADS", "5")
    assert worker_threads(2) == {"OMP_NUM_THREADS": "2", "OPENBLAS_NUM_THREADS": "2",
                                 "MKL_NUM_THREADS": "5"}


def test_an_environment_block_puts_back_what_was_there_and_removes_what_was_not(
        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("GEODT_TEST_KEPT", "before")
    monkeypatch.delenv("GEODT_TEST_NEW", raising=False)
    with environment({"GEODT_TEST_KEPT": "inside", "GEODT_TEST_NEW": "inside"}):
        assert (os.environ["GEODT_TEST_KEPT"], os.environ["GEODT_TEST_NEW"]) == \
            ("inside", "inside")
    assert os.environ["GEODT_TEST_KEPT"] == "before" and "GEODT_TEST_NEW" not in os.environ


def _signalled(sent: int | None) -> tuple[bool, bool]:
    """In a fresh worker that has just been sent SIGINT (it lives on: the owner does the
    stopping): (the flag after `sent`, the flag when the next job starts)."""
    init_stoppable_worker()
    os.kill(os.getpid(), signal.SIGINT)
    if sent is not None:
        os.kill(os.getpid(), sent)
    return stop_requested(), run_stoppable(stop_requested)


def _in_worker(sent: int | None, queue: multiprocessing.Queue) -> None:
    queue.put(_signalled(sent))


@pytest.mark.parametrize("sent", [None, STOP_SIGNAL, signal.SIGTERM])
def test_a_stoppable_worker_ignores_ctrl_c_and_raises_its_flag_on_stop_or_sigterm(
        sent: int | None) -> None:
    context = multiprocessing.get_context("fork")
    queue = context.Queue()
    signal.pthread_sigmask(signal.SIG_BLOCK, (signal.SIGTERM,))  # as the fork server's mask
    try:
        process = context.Process(target=_in_worker, args=(sent, queue))
        process.start()
    finally:
        signal.pthread_sigmask(signal.SIG_UNBLOCK, (signal.SIGTERM,))
    flag, next_job = queue.get(timeout=30)
    process.join(timeout=30)
    assert process.exitcode == 0  # SIGINT did not end it
    assert flag is (sent is not None)
    assert next_job is False  # a new job starts with the flag down
    assert workers.stop_requested() is False  # this process's own flag is untouched
