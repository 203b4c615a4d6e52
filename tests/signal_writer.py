"""A process for tests/test_signals.py to interrupt: it writes datasets one after another and
says on stdout how each write ended.

    python -m tests.signal_writer FOLDER FORMAT COUNT [--cli-sigterm | --ignore-sigint]

For i in 0..COUNT-1 it prints `start i`, writes FOLDER/out-i.FORMAT from CHUNKS chunks that
arrive at least PAUSE_S apart (real work in between: the writer compresses them), then prints
`done i` or, after a KeyboardInterrupt, `interrupted i after K of N chunks` (K: the chunks the
writer had taken). `--cli-sigterm` installs the command line's SIGTERM handler first;
`--ignore-sigint` ignores Ctrl-C, as a background job does.
"""

from __future__ import annotations

import signal
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from geodt.core.signals import sigterm_as_interrupt
from geodt.dataset import io
from geodt.dataset.model import DatasetMeta, Trajectories

CHUNKS = 10
STEPS = 16000  # per chunk: 80 episodes of 200 steps
OBS, ACT = 24, 4
PAUSE_S = 0.1  # between chunks, as when they come from a slow source


def chunk(index: int, rng: np.random.Generator) -> Trajectories:
    """One chunk of whole episodes of 200 steps, with per-episode fields of every type."""
    states = rng.normal(size=(STEPS + 1, OBS)).astype(np.float32)
    timeouts = np.zeros(STEPS, bool)
    timeouts[199::200] = True
    episodes = np.arange(STEPS // 200) + STEPS // 200 * index
    return Trajectories(
        {"observations": states[:-1], "next_observations": states[1:],
         "actions": rng.normal(size=(STEPS, ACT)).astype(np.float32),
         "rewards": rng.normal(size=STEPS).astype(np.float32),
         "costs": np.zeros(STEPS, np.float32), "terminals": np.zeros(STEPS, bool),
         "timeouts": timeouts},
        DatasetMeta.for_env("SafetyBallRun-v0", OBS, ACT),
        {"seed": episodes, "threshold": episodes * 0.5, "name": episodes.astype(str).astype(object),
         "odd": episodes % 2 == 1},
        first_episode=STEPS // 200 * index)


def slow_chunks(seed: int, taken: list[int]) -> Iterator[Trajectories]:
    """CHUNKS chunks, one every PAUSE_S at least; `taken` counts those the writer took."""
    rng = np.random.default_rng(seed)
    for index in range(CHUNKS):
        time.sleep(PAUSE_S)
        taken[0] += 1
        yield chunk(index, rng)


def main(folder: Path, fmt: str, count: int, mode: str | None) -> None:
    if mode == "--cli-sigterm":
        sigterm_as_interrupt()
    elif mode == "--ignore-sigint":
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    for i in range(count):
        print(f"start {i}", flush=True)
        taken = [0]
        try:
            io.write(folder / f"out-{i}.{fmt}", slow_chunks(i, taken))
        except KeyboardInterrupt:
            print(f"interrupted {i} after {taken[0]} of {CHUNKS} chunks", flush=True)
        else:
            print(f"done {i}", flush=True)


if __name__ == "__main__":
    main(Path(sys.argv[1]), sys.argv[2], int(sys.argv[3]), (sys.argv[4:] or [None])[0])
