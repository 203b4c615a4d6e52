"""One small file per defect: the validator reports exactly that defect, at the right level."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

from geodt.cli import app
from geodt.core.errors import GeodtError
from geodt.dataset import io
from geodt.dataset.envs import binary_cost_task
from geodt.dataset.model import FORMAT_VERSION, Trajectories, episode_ends, with_meta
from geodt.dataset.validate import ERROR, WARNING, validate_file
from tests.conftest import copy_columns, write_raw_hdf5


def checks(path: Path) -> set[tuple[str, str]]:
    return {(f.level, f.check) for f in validate_file(path).findings}


def planted(tmp_path: Path, data: Trajectories, plant: Callable[[dict], None]) -> Path:
    """Write `data` after `plant` changed its columns in place."""
    columns = copy_columns(data)
    plant(columns)
    path = tmp_path / "defect.hdf5"
    # a plant that moves episode boundaries leaves the per-episode fields behind
    same = len(episode_ends(columns["terminals"], columns["timeouts"])) == data.n_episodes
    io.write(path, Trajectories(columns, data.meta, data.episode_meta if same else {}))
    return path


def raw(tmp_path: Path, data: Trajectories, columns: dict) -> Path:
    return write_raw_hdf5(tmp_path / "raw.hdf5", columns, geodt_meta=data.meta.to_json())


def test_real_recording_is_clean(ball_file: Path) -> None:
    report = validate_file(ball_file)
    assert report.findings == []
    assert (report.ok, report.n_episodes, report.n_transitions) == (True, 3, 300)


def _set(key: str, index: int | tuple, value: float) -> Callable[[dict], None]:
    def plant(columns: dict) -> None:
        columns[key][index] = value
    return plant


def _inf_observation(columns: dict) -> None:
    columns["observations"][11, 2] = np.inf
    columns["next_observations"][10, 2] = np.inf  # the same state, seen from the step before


def _merge_first_two_episodes(columns: dict) -> None:
    columns["timeouts"][99] = False
    columns["timeouts"][199] = False
    columns["terminals"][199] = True
    columns["next_observations"][99] = columns["observations"][100]


def _timeout_midway(columns: dict) -> None:
    columns["timeouts"][49] = True


@pytest.mark.parametrize("plant,expected", [
    (_set("rewards", 10, np.nan), (ERROR, "finite")),
    (_inf_observation, (ERROR, "finite")),
    (_set("next_observations", (10, 0), 123.0), (ERROR, "next-observation")),
    (_set("costs", 10, -1.0), (ERROR, "negative-cost")),
    (_set("costs", 10, 0.5), (WARNING, "non-binary-cost")),
    (_set("actions", (10, 1), 1.5), (WARNING, "action-bounds")),
    (_set("terminals", 99, True), (WARNING, "terminal-and-timeout")),
    (_set("timeouts", 299, False), (ERROR, "open-episode")),
    (_merge_first_two_episodes, (ERROR, "episode-length")),
    (_timeout_midway, (ERROR, "timeout-position")),
], ids=["nan", "inf", "next-obs", "negative-cost", "non-binary-cost", "action-bounds",
        "terminal-and-timeout", "open-episode", "too-long", "early-timeout"])
def test_value_defects(tmp_path: Path, ball_run: Trajectories, plant: Callable,
                       expected: tuple[str, str]) -> None:
    path = planted(tmp_path, ball_run, plant)
    assert checks(path) == {expected}
    assert validate_file(path).ok == (expected[0] == WARNING)


def test_finding_points_at_first_bad_step(tmp_path: Path, ball_run: Trajectories) -> None:
    def plant(columns: dict) -> None:
        columns["costs"][[150, 40]] = -2.0
    [finding] = validate_file(planted(tmp_path, ball_run, plant)).findings
    assert (finding.count, finding.first_index) == (2, 40)


def test_findings_add_up_over_chunks_with_global_indices(tmp_path: Path, ball_run: Trajectories,
                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    """Read one 100-step episode per chunk: a defect in the second and third episodes is one
    finding counting both, pointing at its first step in the file, not in its chunk."""
    def plant(columns: dict) -> None:
        columns["costs"][[250, 150, 160]] = -2.0
    path = planted(tmp_path, ball_run, plant)
    whole = io.iter_chunks
    monkeypatch.setattr(io, "iter_chunks", lambda p, *a, **k: whole(p, rows_per_chunk=100))
    assert sum(1 for _ in io.iter_chunks(path)) == 3
    [finding] = validate_file(path).findings
    assert (finding.count, finding.first_index) == (3, 150)


@pytest.mark.parametrize("plant", [
    _set("costs", 10, 1.0),
    _set("actions", (10, 0), -1.0),
    _set("actions", (11, 1), 1.0),
], ids=["cost-one", "action-at-low-bound", "action-at-high-bound"])
def test_values_on_their_bounds_are_clean(tmp_path: Path, ball_run: Trajectories,
                                          plant: Callable) -> None:
    """A step cost of 1 is binary, and an action on its bound is inside it."""
    assert binary_cost_task(ball_run.meta.env_id)  # the non-binary check applies here
    assert (ball_run.meta.action_low, ball_run.meta.action_high) == (-1.0, 1.0)
    assert validate_file(planted(tmp_path, ball_run, plant)).findings == []


def test_missing_key(tmp_path: Path, ball_run: Trajectories) -> None:
    columns = copy_columns(ball_run)
    del columns["costs"]
    [finding] = validate_file(raw(tmp_path, ball_run, columns)).findings
    assert (finding.level, finding.check, finding.key) == (ERROR, "MissingKeyError", "costs")


def test_unequal_lengths(tmp_path: Path, ball_run: Trajectories) -> None:
    columns = copy_columns(ball_run)
    columns["costs"] = columns["costs"][:-1]
    [finding] = validate_file(raw(tmp_path, ball_run, columns)).findings
    assert (finding.level, finding.key) == (ERROR, "lengths")


def test_a_two_column_scalar_is_refused_not_cut(tmp_path: Path, ball_run: Trajectories) -> None:
    """DSRL's (N, 1) scalar columns are squeezed; an (N, 2) one is an error, not its first
    column."""
    columns = copy_columns(ball_run)
    columns["rewards"] = np.stack([columns["rewards"]] * 2, axis=1)
    report = validate_file(raw(tmp_path, ball_run, columns))
    assert not report.ok and {f.key for f in report.errors} == {"rewards"}


def test_dims_differ_from_env(tmp_path: Path, ball_run: Trajectories) -> None:
    columns = copy_columns(ball_run)
    columns["observations"] = columns["observations"][:, :6]
    columns["next_observations"] = columns["next_observations"][:, :6]
    report = validate_file(raw(tmp_path, ball_run, columns))
    assert {(f.level, f.check, f.key) for f in report.findings} == {
        (ERROR, "dims", "observations"), (ERROR, "dims", "next_observations"),
        (ERROR, "metadata", "metadata.obs_dim")}  # the metadata still says 7


def test_float64_stored_is_a_warning(tmp_path: Path, ball_run: Trajectories) -> None:
    columns = copy_columns(ball_run)
    columns["rewards"] = columns["rewards"].astype(np.float64)
    report = validate_file(raw(tmp_path, ball_run, columns))
    assert [(f.level, f.check, f.key) for f in report.findings] == [
        (WARNING, "dtype", "rewards")]


def test_flags_outside_zero_one_are_an_error(tmp_path: Path, ball_run: Trajectories) -> None:
    columns = copy_columns(ball_run)
    columns["terminals"] = columns["terminals"].astype(np.int8)
    columns["terminals"][5] = 2
    report = validate_file(raw(tmp_path, ball_run, columns))
    assert (ERROR, "DTypeError") in {(f.level, f.check) for f in report.findings}
    assert not report.ok


def test_metadata_is_checked_against_the_data(tmp_path: Path, ball_run: Trajectories) -> None:
    path = tmp_path / "meta.hdf5"
    io.write(path, with_meta(ball_run, obs_dim=9, env_id="Nope-v0"))
    assert {(f.level, f.check, f.key) for f in validate_file(path).findings} == {
        (ERROR, "metadata", "metadata.obs_dim"), (WARNING, "env-id", "metadata.env_id")}


def test_an_empty_file_is_an_error(tmp_path: Path, ball_run: Trajectories) -> None:
    empty = {name: values[:0] for name, values in ball_run.columns.items()}
    path = raw(tmp_path, ball_run, empty)
    report = validate_file(path)
    assert not report.ok and ("error", "empty") in {(f.level, f.check) for f in report.findings}


@pytest.mark.parametrize("change, key", [
    ({"env_id": 5}, "metadata.env_id"),
    ({"obs_dim": "7"}, "metadata.obs_dim"),
    ({"obs_dim": True}, "metadata.obs_dim"),
    ({"format_version": FORMAT_VERSION + 1}, "metadata.format_version"),
])
def test_metadata_of_the_wrong_type_is_named(tmp_path: Path, ball_run: Trajectories,
                                             change: dict, key: str) -> None:
    path = tmp_path / "typed.hdf5"
    io.write(path, ball_run)
    with h5py.File(path, "r+") as f:
        meta = json.loads(f.attrs["geodt_meta"])
        f.attrs["geodt_meta"] = json.dumps({**meta, **change})
    with pytest.raises(GeodtError, match=key) as caught:
        io.read(path)
    assert caught.value.path == str(path)
    assert [f.key for f in validate_file(path).findings] == [key]


@pytest.mark.parametrize("damage", ["group-as-dataset", "meta-as-bytes", "short-field"])
def test_odd_hdf5_metadata_is_one_error_naming_the_file(tmp_path: Path, ball_run: Trajectories,
                                                         damage: str) -> None:
    path = tmp_path / "odd.hdf5"
    io.write(path, ball_run)
    with h5py.File(path, "r+") as f:
        if damage == "group-as-dataset":
            del f["geodt_episodes"]
            f["geodt_episodes"] = np.arange(ball_run.n_episodes)
        elif damage == "meta-as-bytes":
            f.attrs["geodt_meta"] = np.void(b"\xff\xfe{")
        else:
            f["geodt_episodes"].attrs["env_seed"] = np.arange(ball_run.n_episodes - 1)
    with pytest.raises(GeodtError) as caught:
        io.read(path)
    assert caught.value.path == str(path)
    result = CliRunner().invoke(app, ["dataset", "info", str(path)])
    assert result.exit_code == 2 and str(path) in result.stderr
    assert len(result.stderr.strip().splitlines()) == 1
    assert not validate_file(path).ok
