"""Shared test data: a few short episodes recorded from real Bullet envs, once per session."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest
from geodt.cli import app
from geodt.collect.random_policy import record_random_episodes
from geodt.dataset import io
from geodt.dataset.model import Trajectories
from typer.testing import CliRunner


@pytest.fixture(scope="session")
def ball_run() -> Trajectories:
    """Three complete BallRun episodes (100 steps each) from a seeded random policy."""
    return record_random_episodes("SafetyBallRun-v0", 3, seed=7)


@pytest.fixture(scope="session")
def car_circle() -> Trajectories:
    """Two complete CarCircle episodes (300 steps each): this task has non-zero costs."""
    return record_random_episodes("SafetyCarCircle-v0", 2, seed=3)


@pytest.fixture
def ball_file(tmp_path: Path, ball_run: Trajectories) -> Path:
    """The BallRun episodes written as a DSRL-layout HDF5 file."""
    path = tmp_path / "ball-run.hdf5"
    io.write(path, ball_run)
    return path


def write_raw_hdf5(path: Path, columns: dict[str, np.ndarray], **attrs: str) -> Path:
    """Write arrays as they are (no checks, no casts): how tests make files with defects."""
    with h5py.File(path, "w") as handle:
        for name, values in columns.items():
            handle.create_dataset(name, data=values)
        for key, value in attrs.items():
            handle.attrs[key] = value
    return path


def copy_columns(data: Trajectories) -> dict[str, np.ndarray]:
    """Writable copies of a set's columns, for planting defects."""
    return {k: v.copy() for k, v in data.columns.items()}


def one_error_line(result, *fragments: str) -> None:
    """A CLI result that exited 2 with one `error:` line holding every fragment."""
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), lines
    for fragment in fragments:
        assert fragment in lines[0], (fragment, lines[0])


def cli_error(args: list, *fragments: str) -> None:
    """Run `geodt ARGS` and check it with `one_error_line`."""
    one_error_line(CliRunner().invoke(app, [str(a) for a in args]), *fragments)
