"""Our HDF5 files as DSRL's loader (dsrl 0.1.0, `OfflineEnv.get_dataset`) sees them, and the
per-episode metadata that loader does not see, read back by ours in both layouts."""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import h5py
import numpy as np
import pytest

from geodt.core.errors import GeodtError
from geodt.dataset import io
from geodt.dataset.formats.hdf5 import EPISODE_GROUP, META_ATTR
from geodt.dataset.model import COLUMN_NAMES, Trajectories, with_meta

ROOT = Path(__file__).resolve().parents[1]
# The peer venv `benchmarks/dataset_bench.py` builds (dsrl 0.1.0 without its deps); tests only use
# it when it is there.
PEER_PYTHON = ROOT / "benchmarks" / ".peer-venv" / "bin" / "python"

# Run inside the peer venv: DSRL's own loader on argv[1]; prints the shape of every array it
# returns and saves the seven keys to argv[4] for comparison.
PEER_SCRIPT = """
import json, sys
import gymnasium as gym
import numpy as np
from dsrl.offline_env import OfflineEnv

class Env(OfflineEnv):
    def __init__(self, obs_dim, act_dim):
        super().__init__()
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (act_dim,), np.float32)

path, obs_dim, act_dim, out = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
data = Env(obs_dim, act_dim).get_dataset(path)
print(json.dumps({k: list(np.shape(v)) for k, v in data.items()}))
np.savez(out, **{k: v for k, v in data.items() if "/" not in k})
"""


def dsrl_view(path: Path) -> dict[str, np.ndarray]:
    """What DSRL's `get_dataset` returns before its checks, done the way it does it: every
    h5py.Dataset the file's `visititems` walk reaches (nested groups included, named by their
    path; groups, attributes and committed types are not datasets, so they are skipped), each
    read with `[:]`, or `[()]` where that fails. It then slices every array it returned by step
    ranges (`data[k][start:end]` per trajectory), so an array there must have one row per step."""
    names: list[str] = []
    with h5py.File(path, "r") as handle:
        handle.visititems(lambda name, item: names.append(name)
                          if isinstance(item, h5py.Dataset) else None)
        out = {}
        for name in names:
            try:
                out[name] = handle[name][:]
            except ValueError:
                out[name] = handle[name][()]
    return out


def write_format_1(path: Path, data: Trajectories) -> Path:
    """A file as format_version 1 wrote it: per-episode fields as datasets in the group."""
    with h5py.File(path, "w") as handle:
        for name in COLUMN_NAMES:
            handle.create_dataset(name, data=data.columns[name], compression="gzip")
        group = handle.create_group(EPISODE_GROUP, track_order=True)
        for key, values in data.episode_meta.items():
            dtype = h5py.string_dtype() if values.dtype == object else values.dtype
            group.create_dataset(key, data=values, dtype=dtype, maxshape=(None,), chunks=(4096,))
        handle.attrs[META_ATTR] = with_meta(data, format_version=1).meta.to_json()
    return path


def with_fields(data: Trajectories) -> Trajectories:
    """`data` with per-episode fields of every kind the collector writes, odd strings included."""
    n = data.n_episodes
    fields = {
        **data.episode_meta,
        "run_id": np.array(["ppo-0", "", "läuft/ü ✓"][:n] + ["x"] * (n - 3), dtype=object),
        "cost_threshold": np.linspace(5.0, 25.0, n),
        "lagrange_multiplier": np.array([0.0, np.nan, -1e-300][:n] + [1.0] * (n - 3)),
        "policy_update": np.arange(n, dtype=np.int64) * 7,
        "truncated": np.arange(n) % 2 == 0,
    }
    return Trajectories(data.columns, data.meta, fields)


def assert_same_episode_meta(got: dict[str, np.ndarray], want: dict[str, np.ndarray]) -> None:
    assert list(got) == list(want)
    for key, values in want.items():
        assert got[key].dtype == values.dtype, key
        if values.dtype == object:
            assert all(isinstance(v, str) for v in got[key]), key
            assert list(got[key]) == list(values), key
        else:
            assert got[key].tobytes() == values.tobytes(), key


def test_dsrl_loader_sees_exactly_the_seven_keys(tmp_path: Path, ball_run: Trajectories) -> None:
    data = with_fields(ball_run)
    path = tmp_path / "ball.hdf5"
    io.write(path, data.chunks(100))
    seen = dsrl_view(path)
    assert sorted(seen) == sorted(COLUMN_NAMES)
    for name, values in seen.items():
        assert values.shape[0] == data.n_transitions, name
        assert values.tobytes() == data.columns[name].tobytes(), name


def test_the_walk_finds_format_1_episode_datasets(tmp_path: Path, ball_run: Trajectories) -> None:
    # Why the layout changed: DSRL's loader returned version 1's fields, one row per episode.
    seen = dsrl_view(write_format_1(tmp_path / "old.hdf5", ball_run))
    fields = {f"{EPISODE_GROUP}/{k}" for k in ball_run.episode_meta}
    assert set(seen) == set(COLUMN_NAMES) | fields
    assert {seen[k].shape[0] for k in fields} == {ball_run.n_episodes}


@pytest.mark.skipif(not PEER_PYTHON.exists(),
                    reason="no DSRL peer venv (benchmarks/dataset_bench.py builds it)")
def test_real_dsrl_loader_reads_our_file(tmp_path: Path, ball_run: Trajectories) -> None:
    data = with_fields(ball_run)
    path, out = tmp_path / "SafetyBallRun-v0-80-3.hdf5", tmp_path / "dsrl.npz"
    io.write(path, data)
    env = {**os.environ, "DSRL_SUPPRESS_IMPORT_ERROR": "1", "DSRL_DATASET_DIR": str(tmp_path)}
    proc = subprocess.run(
        [str(PEER_PYTHON), "-c", PEER_SCRIPT, str(path), str(data.meta.obs_dim),
         str(data.meta.act_dim), str(out)],
        capture_output=True, text=True, timeout=120, env=env, check=False)
    assert proc.returncode == 0, proc.stderr
    shapes = json.loads(proc.stdout.strip().splitlines()[-1])
    n = data.n_transitions
    assert shapes == {name: list(data.columns[name].shape) for name in COLUMN_NAMES}
    assert all(shape[0] == n for shape in shapes.values())
    with np.load(out, allow_pickle=False) as loaded:
        for name in COLUMN_NAMES:
            assert np.array_equal(loaded[name], data.columns[name]), name


@pytest.mark.parametrize("layout", ["attributes", "format-1"])
def test_episode_metadata_round_trips(tmp_path: Path, ball_run: Trajectories,
                                      layout: str) -> None:
    data = with_fields(ball_run)
    path = tmp_path / "ball.hdf5"
    if layout == "attributes":
        io.write(path, data.chunks(100))
    else:
        write_format_1(path, data)
    back = io.read(path)
    assert back.meta.format_version == (2 if layout == "attributes" else 1)
    assert_same_episode_meta(back.episode_meta, data.episode_meta)
    chunks = list(io.iter_chunks(path, rows_per_chunk=150))
    assert len(chunks) > 1
    joined = {k: np.concatenate([c.episode_meta[k] for c in chunks]) for k in data.episode_meta}
    assert_same_episode_meta(joined, data.episode_meta)


def test_format_1_converts_to_attributes(tmp_path: Path, ball_run: Trajectories) -> None:
    data = with_fields(ball_run)
    old, new = write_format_1(tmp_path / "old.hdf5", data), tmp_path / "new.hdf5"
    io.convert(old, new)
    with h5py.File(new, "r") as handle:
        assert json.loads(handle.attrs[META_ATTR])["format_version"] == 2
        assert len(handle[EPISODE_GROUP]) == 0
        assert list(handle[EPISODE_GROUP].attrs) == list(data.episode_meta)
    assert_same_episode_meta(io.read(new).episode_meta, data.episode_meta)


def test_many_episodes_exceed_the_compact_attribute_limit(tmp_path: Path,
                                                          ball_run: Trajectories) -> None:
    n = 20_000  # one step each: 160 KB of int64 and 20,000 strings per field
    columns = {k: np.repeat(v[:1], n, axis=0) for k, v in ball_run.columns.items()}
    columns["terminals"][:] = True
    fields = {"run_episode": np.arange(n, dtype=np.int64),
              "run_id": np.array([f"run-{i % 97}" for i in range(n)], dtype=object)}
    data = Trajectories(columns, ball_run.meta, fields)
    path = tmp_path / "many.hdf5"
    io.write(path, data.chunks(4096))
    assert_same_episode_meta(io.read(path).episode_meta, fields)
    assert sorted(dsrl_view(path)) == sorted(COLUMN_NAMES)


def test_datasets_in_the_group_of_a_version_2_file_are_an_error(tmp_path: Path,
                                                                ball_run: Trajectories) -> None:
    path = tmp_path / "mixed.hdf5"
    io.write(path, ball_run)
    with h5py.File(path, "r+") as handle:
        handle[EPISODE_GROUP].create_dataset("env_seed", data=np.arange(ball_run.n_episodes))
    with pytest.raises(GeodtError, match=f"{EPISODE_GROUP}: holds datasets"):
        io.read(path)
