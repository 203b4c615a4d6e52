"""Minari datasets in and out (dataset/formats/minari.py), with the real `minari` package: a
collected dataset that `minari.load_dataset` opens and iterates, costs included; a Minari dataset
made by Minari's own API read by `info`, `validate`, `stats` and `convert`; the round trip through
Minari keeping the content hash."""

from __future__ import annotations

import json
import re
import sys
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from geodt.cli import app
from geodt.collect.random_policy import record_random_episodes
from geodt.core.errors import NotAFileError, WriteError
from geodt.dataset import io
from geodt.dataset.errors import MissingKeyError, ShapeError
from geodt.dataset.formats.minari import (
    EPISODE_FIELD_PREFIX,
    MINARI,
    NEXT_STATES_KEY,
    cost_key,
    data_folder,
)
from geodt.dataset.model import Trajectories
from tests.conftest import one_error_line

minari = pytest.importorskip("minari")
runner = CliRunner()
DATASET_ID = "geodt/ball-run-v0"


@pytest.fixture(autouse=True)
def minari_root(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """Minari's local root in the test's folder (where `load_dataset` looks)."""
    root = tmp_path / "minari"
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(root))
    return root


@pytest.fixture(scope="module")
def episodes() -> Trajectories:
    """Three real BallRun episodes (100 steps each) with costs of their own (1 on every 7th
    step: the random policy's episodes cost nothing) and a last episode cut short: its last
    step carries no end flag, as a partial episode at the end of a file."""
    data = record_random_episodes("SafetyBallRun-v0", 3, seed=7)
    columns = {name: values.copy() for name, values in data.columns.items()}
    columns["costs"] = (np.arange(data.n_transitions) % 7 == 0).astype(np.float32)
    columns["timeouts"][-1] = False
    return Trajectories(columns, data.meta, data.episode_meta)


def write_minari(folder: Path, data: Trajectories) -> Path:
    source = folder / "episodes.hdf5"
    io.write(source, data)
    result = runner.invoke(app, ["dataset", "convert", str(source), str(folder / "out"),
                                 "--to", "minari"])
    assert result.exit_code == 2  # a folder that is not named NAME-vN
    target = folder / "minari" / DATASET_ID
    result = runner.invoke(app, ["dataset", "convert", str(source), str(target), "--to",
                                 "minari"])
    assert result.exit_code == 0, result.output
    assert not (folder / "out").exists()
    return target


def test_minari_loads_and_iterates_a_converted_dataset(tmp_path: Path,
                                                       episodes: Trajectories) -> None:
    write_minari(tmp_path, episodes)
    dataset = minari.load_dataset(DATASET_ID)
    assert (dataset.total_episodes, dataset.total_steps) == (3, 300)
    assert dataset.env_spec is not None and dataset.env_spec.id == "SafetyBallRun-v0"
    assert dataset.spec.dataset_id == DATASET_ID
    columns = episodes.columns
    for episode, start, end in zip(dataset.iterate_episodes(), episodes.starts, episodes.ends,
                                   strict=True):
        assert episode.observations.shape == (end - start + 1, 7)
        assert np.array_equal(episode.observations[:-1], columns["observations"][start:end])
        assert np.array_equal(episode.observations[-1], columns["next_observations"][end - 1])
        assert np.array_equal(episode.actions, columns["actions"][start:end])
        assert np.array_equal(episode.rewards, columns["rewards"][start:end])
        # the cost of every step, after the reset's (0), as Minari's collector records infos
        assert episode.infos["cost"][0] == 0
        assert np.array_equal(episode.infos["cost"][1:], columns["costs"][start:end])
        assert episode.infos["cost"].sum() > 0
        assert np.array_equal(episode.truncations, columns["timeouts"][start:end])
        assert NEXT_STATES_KEY not in episode.infos  # the next states are the states shifted
    records = list(dataset.storage.get_episode_metadata(range(3)))
    assert [r[f"{EPISODE_FIELD_PREFIX}env_seed"] for r in records] == \
        episodes.episode_meta["env_seed"].tolist()


@pytest.mark.parametrize("suffix", [".hdf5", ".parquet", ".mcap"])
def test_the_round_trip_through_minari_keeps_the_content_hash(tmp_path: Path,
                                                              episodes: Trajectories,
                                                              suffix: str) -> None:
    target = write_minari(tmp_path, episodes)
    back = tmp_path / f"back{suffix}"
    io.convert(DATASET_ID, back)  # by local id
    assert io.content_hash_of(back) == io.content_hash_of(tmp_path / "episodes.hdf5") == \
        io.content_hash_of(target)
    read = io.read(back)
    assert list(read.episode_meta) == list(episodes.episode_meta)  # the fields' order too
    for name, values in episodes.episode_meta.items():
        assert read.episode_meta[name].tolist() == values.tolist()
    assert read.meta.env_id == "SafetyBallRun-v0" and read.meta.source == episodes.meta.source
    # the content hash recorded beside Minari's own metadata is the data's
    recorded = json.loads((target / "data" / "metadata.json").read_text())["geodt"]
    assert recorded["content_hash"] == io.content_hash_of(target)


def test_next_states_that_are_not_the_states_shifted_are_kept(tmp_path: Path,
                                                             episodes: Trajectories) -> None:
    columns = {name: values.copy() for name, values in episodes.columns.items()}
    columns["next_observations"][10] += 1.0  # not observations[11] any more
    changed = Trajectories(columns, episodes.meta, episodes.episode_meta)
    write_minari(tmp_path, changed)
    first = next(minari.load_dataset(DATASET_ID).iterate_episodes())
    assert first.infos[NEXT_STATES_KEY].shape == (101, 7)
    io.convert(DATASET_ID, tmp_path / "back.hdf5")
    assert io.content_hash_of(tmp_path / "back.hdf5") == io.content_hash_of(
        tmp_path / "episodes.hdf5")


def minari_made(root: Path, info_key: str = "cost", flags: str = "end") -> str:
    """A dataset made by Minari's own API: two episodes of 5 and 4 steps, infos of T + 1 values
    under `info_key` (the reset's first); `flags`: "end" (each episode ends with a flag),
    "inside" (a termination at step 1 too), "cut-inside" (a truncation at step 2 too), "none"
    (no end flags)."""
    import gymnasium as gym
    from minari.data_collector import EpisodeBuffer

    buffers = []
    for i, steps in enumerate((5, 4)):
        ends = np.zeros(steps, dtype=bool)
        if flags != "none":
            ends[-1] = True
        if flags == "inside":
            ends[1] = True
        cuts = np.zeros(steps, dtype=bool)
        if flags == "cut-inside":
            cuts[2] = True
        buffers.append(EpisodeBuffer(
            id=i, observations=np.arange((steps + 1) * 3, dtype=np.float32).reshape(-1, 3) + i,
            actions=np.full((steps, 2), 0.5, np.float32),
            rewards=np.arange(steps, dtype=np.float32), terminations=ends,
            truncations=cuts,
            infos={info_key: np.arange(steps + 1, dtype=np.float32)}))
    dataset_id = f"other/made-{info_key}-{flags}-v0"
    minari.create_dataset_from_buffers(
        dataset_id, buffers, observation_space=gym.spaces.Box(-10, 100, (3,), np.float32),
        action_space=gym.spaces.Box(-1, 1, (2,), np.float32), algorithm_name="hand",
        author="t", author_email="t@example.org", code_permalink="none", description="two")
    return dataset_id


def test_a_dataset_minari_made_is_read_converted_and_checked(tmp_path: Path,
                                                             minari_root: Path) -> None:
    dataset_id = minari_made(minari_root)
    data = io.read(dataset_id)
    assert data.n_episodes == 2 and data.n_transitions == 9
    # T + 1 infos: the reset's value is left out, the step costs are 1..T
    assert data.columns["costs"].tolist() == [1, 2, 3, 4, 5, 1, 2, 3, 4]
    assert data.columns["terminals"].tolist() == [0, 0, 0, 0, 1, 0, 0, 0, 1]
    assert np.array_equal(data.columns["next_observations"][:4],
                          data.columns["observations"][1:5])
    assert (data.meta.obs_dim, data.meta.act_dim) == (3, 2)
    assert data.meta.source == f"minari:{dataset_id}"
    for command in (["info"], ["validate"], ["stats"]):
        result = runner.invoke(app, ["dataset", *command, dataset_id])
        assert result.exit_code == 0, result.output
    folder = minari_root / dataset_id
    assert data_folder(folder) == folder / "data"
    result = runner.invoke(app, ["dataset", "convert", str(folder), str(tmp_path / "x.parquet")])
    assert result.exit_code == 0 and "2 episodes, 9 steps" in result.output
    # into each of our formats and back into Minari: the same content throughout
    expected = io.content_hash_of(dataset_id)
    for suffix in (".hdf5", ".parquet", ".mcap"):
        ours = tmp_path / f"made{suffix}"
        io.convert(dataset_id, ours)
        back = minari_root / "other" / f"back{suffix.replace('.', '-')}-v0"
        io.convert(ours, back, to="minari")
        assert io.content_hash_of(ours) == io.content_hash_of(back) == expected


def test_the_cost_key_is_named_and_a_dataset_without_it_is_refused(minari_root: Path) -> None:
    dataset_id = minari_made(minari_root, info_key="safety_cost")
    one_error_line(runner.invoke(app, ["dataset", "info", dataset_id]),
                   "episode_0.infos.cost: no per-step cost (info keys: safety_cost)",
                   "--cost-key")
    result = runner.invoke(app, ["dataset", "stats", dataset_id, "--cost-key", "safety_cost",
                                 "--format", "csv"])
    assert result.exit_code == 0 and ",12.5,2.5," in result.output  # cost 15 and 10
    with cost_key("safety_cost"):
        assert io.read(dataset_id).episode_sums("costs").tolist() == [15, 10]
    with pytest.raises(MissingKeyError):
        io.read(dataset_id)  # the block ended: back to `cost`


def test_end_flags_inside_an_episode_are_refused_and_missing_ones_added(
        minari_root: Path) -> None:
    with pytest.raises(ShapeError, match="an end flag at step 1 of 5"):
        io.read(minari_made(minari_root, flags="inside"))
    with pytest.raises(ShapeError, match=re.escape("episode_0.terminations|truncations: an end "
                                                   "flag at step 2 of 5")):
        io.read(minari_made(minari_root, flags="cut-inside"))
    data = io.read(minari_made(minari_root, flags="none"))
    # the first episode is closed with a timeout; the last stays as it was (a partial episode)
    assert data.n_episodes == 2 and data.columns["timeouts"].tolist() == [0, 0, 0, 0, 1,
                                                                           0, 0, 0, 0]


def test_without_the_minari_package_the_error_says_what_to_install(
        tmp_path: Path, episodes: Trajectories, monkeypatch: pytest.MonkeyPatch) -> None:
    source = tmp_path / "episodes.hdf5"
    io.write(source, episodes)
    monkeypatch.setitem(sys.modules, "minari", None)  # `import minari` raises ImportError
    target = tmp_path / "minari" / DATASET_ID
    one_error_line(runner.invoke(app, ["dataset", "convert", str(source), str(target), "--to",
                                       "minari"]),
                   "Minari datasets need the minari package (pip install 'geodt[minari]')")
    assert not target.exists()


def test_a_failed_write_leaves_nothing(tmp_path: Path, episodes: Trajectories) -> None:
    target = tmp_path / "minari" / DATASET_ID

    def chunks():
        yield episodes.select_episodes(0, 2)
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        io.write(target, chunks(), fmt="minari")
    assert not target.exists() and list(target.parent.iterdir()) == []


def test_no_episodes_are_refused_and_leave_nothing(tmp_path: Path, episodes: Trajectories) -> None:
    target = tmp_path / "minari" / DATASET_ID
    with pytest.raises(WriteError, match="no episodes"):
        io.write(target, iter([]), fmt="minari")
    assert not target.exists() and list(target.parent.iterdir()) == []


def test_a_folder_without_minaris_metadata_is_not_a_minari_dataset(tmp_path: Path) -> None:
    plain = tmp_path / "plain-v0"
    (plain / "data").mkdir(parents=True)
    (plain / "data" / "notes.txt").write_text("x")
    assert data_folder(plain) is None and not MINARI.detects(plain)
    with pytest.raises(NotAFileError, match="no Minari dataset here"):
        MINARI.check_path(plain)


@pytest.mark.parametrize("text, reason", [("[1, 2]", "expected a JSON object"),
                                          ("[" * 100 + "]" * 100, "nested deeper than 64"),
                                          ("{\"dataset_id\": 1", "not valid JSON")])
def test_a_metadata_file_that_is_not_minaris_is_refused_in_one_line(
        minari_root: Path, text: str, reason: str) -> None:
    dataset_id = minari_made(minari_root)
    (minari_root / dataset_id / "data" / "metadata.json").write_text(text)
    one_error_line(runner.invoke(app, ["dataset", "info", dataset_id]), "metadata.json",
                   reason)
