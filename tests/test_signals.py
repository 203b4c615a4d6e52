"""Ctrl-C and SIGTERM in the middle of a write, sent to real processes: the write stops, nothing
is left behind (neither the output nor a temporary file), and the command exits with 130.

Each test signals only the processes it started. Signals land at random moments of the write,
several times per test: in h5py's callbacks a KeyboardInterrupt used to be swallowed
("Exception ignored"), the write went on and the command ended with status 0 or crashed.
"""

from __future__ import annotations

import os
import random
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from geodt.core.atomic import atomic_path
from geodt.core.signals import deferred_signals, deliver_pending, sigterm_as_interrupt
from geodt.dataset import io
from geodt.dataset.model import concatenate
from tests.signal_writer import CHUNKS, STEPS, chunk

REPO = Path(__file__).resolve().parents[1]
FORMATS = ("hdf5", "parquet", "mcap")  # each also the extension
STARTED_BYTES = 200_000  # in the temporary file: the library is writing data
MAX_DELAY_S = 0.4  # after that; every write takes longer than this
WAIT_S = 60.0
INTERRUPTED = ("interrupted: finished files and committed work are kept, partial files are not "
               "(collect and train continue with --resume)")


@pytest.fixture(autouse=True)
def python_signal_dispositions() -> Iterator[None]:
    """Python's own SIGINT handler and the default SIGTERM action for each test.

    The runner may hand down others: a background job starts with SIGINT ignored (which its
    child processes inherit), and an in-process Ray session installs a SIGTERM handler.
    """
    saved = signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    yield
    signal.signal(signal.SIGINT, saved[0])
    signal.signal(signal.SIGTERM, saved[1])


def _left(folder: Path, name: str = "") -> list[str]:
    """What writes (of `name`, if given) left in `folder` (their inputs are kept elsewhere)."""
    return sorted(p.name for p in folder.iterdir() if name in p.name)


def _wait_for_temporary(folder: Path, name: str, process: subprocess.Popen,
                        size: int = STARTED_BYTES) -> None:
    """Wait until the temporary file of `name` holds `size` bytes: the storage library is then
    busy writing data (for HDF5: compressing chunks and calling back into Python to write
    them), where a signal used to be lost."""
    deadline = time.monotonic() + WAIT_S
    while (held := _temporary_bytes(folder, name)) is None or held < size:
        assert process.poll() is None, process.communicate()
        assert time.monotonic() < deadline, f"no temporary file of {size} bytes for {name}"
        time.sleep(0.005)


def _temporary_bytes(folder: Path, name: str) -> int | None:
    """The size of the temporary file of `name`, None while there is none."""
    for path in folder.glob(f".{name}.*.partial"):
        try:
            return path.stat().st_size
        except FileNotFoundError:
            return None
    return None


def _writer(folder: Path, fmt: str, count: int, mode: str | None = None) -> subprocess.Popen:
    args = [sys.executable, "-m", "tests.signal_writer", str(folder), fmt, str(count)]
    return subprocess.Popen(args + ([mode] if mode else []), cwd=REPO, text=True,
                            stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE)


def _interrupt_writes(tmp_path: Path, fmt: str, signals: list[signal.Signals],
                      seed: int) -> None:
    """Interrupt one write per signal in one writer process, each at a random moment."""
    rng = random.Random(seed)
    process = _writer(tmp_path, fmt, len(signals), "--cli-sigterm")
    watchdog = threading.Timer(WAIT_S * len(signals), process.kill)  # a hung writer fails
    watchdog.start()
    try:
        for i, signum in enumerate(signals):
            assert process.stdout.readline().strip() == f"start {i}"
            _wait_for_temporary(tmp_path, f"out-{i}.{fmt}", process)
            time.sleep(rng.uniform(0, MAX_DELAY_S))
            process.send_signal(signum)
            said = process.stdout.readline().split()
            assert said[:3] == ["interrupted", str(i), "after"], (signum, i, said)
            # Stopped at the next chunk, not once the whole write was done.
            assert int(said[3]) < CHUNKS, (signum, i, said)
            assert _left(tmp_path, f"out-{i}.") == [], (signum, i)
        assert process.wait(timeout=WAIT_S) == 0
        assert _left(tmp_path) == []
        assert process.stderr.read() == ""  # no "Exception ignored", no traceback
    finally:
        watchdog.cancel()
        process.kill()
        process.communicate()


@pytest.mark.parametrize("fmt", FORMATS)
def test_ctrl_c_and_sigterm_stop_a_write_and_leave_nothing(tmp_path: Path, fmt: str) -> None:
    both = [signal.SIGINT, signal.SIGTERM]
    _interrupt_writes(tmp_path, fmt, both * (2 if fmt == "hdf5" else 1), seed=len(fmt))


@pytest.mark.slow
def test_many_interrupted_hdf5_writes(tmp_path: Path) -> None:
    _interrupt_writes(tmp_path, "hdf5", [signal.SIGINT] * 12 + [signal.SIGTERM] * 8, seed=1)


def test_sigterm_outside_the_command_line_ends_the_process_after_cleanup(tmp_path: Path
                                                                          ) -> None:
    process = _writer(tmp_path, "hdf5", 1)
    try:
        assert process.stdout.readline().strip() == "start 0"
        _wait_for_temporary(tmp_path, "out-0.hdf5", process)
        time.sleep(0.3)
        process.send_signal(signal.SIGTERM)
        assert process.wait(timeout=WAIT_S) == -signal.SIGTERM  # the default action, ...
        assert process.stdout.read() == ""
        assert _left(tmp_path) == []  # ... taken once the temporary file was removed
    finally:
        process.kill()
        process.communicate()


def test_an_ignored_ctrl_c_stays_ignored(tmp_path: Path) -> None:
    process = _writer(tmp_path, "parquet", 1, "--ignore-sigint")
    try:
        assert process.stdout.readline().strip() == "start 0"
        _wait_for_temporary(tmp_path, "out-0.parquet", process)
        process.send_signal(signal.SIGINT)
        assert process.stdout.readline().strip() == "done 0"
        assert process.wait(timeout=WAIT_S) == 0
    finally:
        process.kill()
        process.communicate()
    assert io.summary(tmp_path / "out-0.parquet").n_transitions == STEPS * CHUNKS


@pytest.fixture(scope="module")
def source(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A Parquet dataset of 160,000 steps to convert (seconds to HDF5, less to the others)."""
    rng = np.random.default_rng(0)
    path = tmp_path_factory.mktemp("source") / "src.parquet"
    io.write(path, concatenate([chunk(i, rng) for i in range(CHUNKS)]))
    return path


# HDF5 output is signalled while the library writes chunks; Parquet and MCAP output are quick,
# signalled as soon as their temporary file appears.
@pytest.mark.parametrize("signum,fmt,size", [(signal.SIGINT, "hdf5", STARTED_BYTES),
                                             (signal.SIGTERM, "parquet", 0),
                                             (signal.SIGTERM, "mcap", 0)])
def test_the_command_exits_130_and_leaves_nothing(tmp_path: Path, source: Path,
                                                  signum: signal.Signals, fmt: str,
                                                  size: int) -> None:
    # A quick format can finish its write before the signal lands (stdout says `wrote`):
    # that attempt interrupted nothing, so it is made again, at most three times in all.
    for attempt in range(3):
        out = tmp_path / f"out-{attempt}"
        out.mkdir()
        command = [sys.executable, "-m", "geodt", "dataset", "convert", str(source),
                   str(out / f"x.{fmt}")]
        process = subprocess.Popen(command, cwd=REPO, text=True, stdin=subprocess.DEVNULL,
                                   stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        try:
            _wait_for_temporary(out, f"x.{fmt}", process, size)
            time.sleep(random.Random(signum).uniform(0, 0.2) / (attempt + 1))
            process.send_signal(signum)
            stdout, stderr = process.communicate(timeout=WAIT_S)
        finally:
            process.kill()
        if not stdout.startswith("wrote"):
            break
    assert (process.returncode, stdout) == (130, "")
    assert " ".join(stderr.split()) == INTERRUPTED  # nothing else: no "Exception ignored"
    assert _left(out) == []


# --- the deferral itself, in this process ------------------------------------------------------


@pytest.fixture
def restored_handlers() -> Iterator[None]:
    saved = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    yield
    for signum, handler in saved.items():
        signal.signal(signum, handler)


def test_a_deferred_ctrl_c_waits_for_a_safe_point(restored_handlers: None) -> None:
    with pytest.raises(KeyboardInterrupt), deferred_signals():
        signal.raise_signal(signal.SIGINT)
        reached = True  # the handler only noted it
        with deferred_signals():  # nested: the same deferral
            pass
        deliver_pending()
        reached = False
    assert reached
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_a_signal_at_the_end_of_a_write_stops_it_before_the_rename(
        tmp_path: Path, restored_handlers: None) -> None:
    restore = sigterm_as_interrupt()
    final = tmp_path / "x.bin"
    with pytest.raises(KeyboardInterrupt), atomic_path(final) as tmp:
        tmp.write_bytes(b"complete")
        signal.raise_signal(signal.SIGTERM)
    restore()
    assert _left(tmp_path) == []
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL


def test_a_signal_the_block_noted_last_is_acted_on_as_it_ends(restored_handlers: None) -> None:
    """No safe point after it inside the block: the end of the block is one."""
    with pytest.raises(KeyboardInterrupt), deferred_signals():
        signal.raise_signal(signal.SIGINT)
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_deferred_signals_reach_their_handlers_in_the_order_they_came(
        restored_handlers: None) -> None:
    seen: list[int] = []
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, lambda number, _: seen.append(number))
    with deferred_signals():
        signal.raise_signal(signal.SIGINT)
        signal.raise_signal(signal.SIGTERM)
        signal.raise_signal(signal.SIGTERM)
        assert seen == []
    assert seen == [signal.SIGINT, signal.SIGTERM, signal.SIGTERM]


def test_a_child_forked_under_sigterm_as_interrupt_ends_by_sigterm(
        restored_handlers: None) -> None:
    """The handler acts in the process that installed it; a forked child that set none takes
    SIGTERM's default action (it ends by the signal), as it would have without the handler."""
    restore = sigterm_as_interrupt()
    try:
        pid = os.fork()
        if pid == 0:  # the child: end at once whatever happens, with a code that says what
            try:
                signal.raise_signal(signal.SIGTERM)
                os._exit(4)  # it went on
            except KeyboardInterrupt:
                os._exit(3)
            except BaseException:
                os._exit(5)
        _, status = os.waitpid(pid, 0)
    finally:
        restore()
    assert os.WIFSIGNALED(status) and os.WTERMSIG(status) == signal.SIGTERM, status


def test_an_ignored_signal_is_not_delivered(restored_handlers: None) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    with deferred_signals():
        signal.raise_signal(signal.SIGINT)
        deliver_pending()
    assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN


def test_outside_the_main_thread_nothing_is_deferred(tmp_path: Path) -> None:
    seen: list[object] = []

    def write() -> None:
        with atomic_path(tmp_path / "y.bin") as tmp:
            tmp.write_bytes(b"from a thread")
            seen.append(signal.getsignal(signal.SIGINT))

    thread = threading.Thread(target=write)
    thread.start()
    thread.join()
    assert seen == [signal.default_int_handler]
    assert (tmp_path / "y.bin").read_bytes() == b"from a thread"
