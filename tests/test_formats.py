"""Round trips between every pair of formats are lossless, and each file follows its layout."""

from __future__ import annotations

import itertools
import json
from pathlib import Path

import h5py
import numpy as np
import pyarrow.parquet as pq
import pytest

from geodt.core.errors import LimitError
from geodt.dataset import io
from geodt.dataset.errors import DTypeError, MetadataError, ShapeError
from geodt.dataset.formats import format_names
from geodt.dataset.hashing import content_hash
from geodt.dataset.model import (
    COLUMN_NAMES,
    MAX_EPISODE_STEPS,
    Trajectories,
    canonical_column,
    check_episode_lengths,
    concatenate,
    episode_meta_from_lists,
    regroup,
)
from tests.conftest import make_data, write_raw_hdf5

# (name, extension, write options, format): the folder-of-parts Parquet layout is its own case;
# a Minari dataset is a folder named NAME-vN, its format named (no extension names it).
LAYOUTS = {
    "hdf5": (".hdf5", {}, None),
    "parquet": (".parquet", {}, None),
    "parquet-parts": (".parquet", {"rows_per_part": 120}, None),
    "mcap": (".mcap", {}, None),
    "minari": ("-v0", {}, "minari"),
}


def assert_same(a: Trajectories, b: Trajectories) -> None:
    for name in COLUMN_NAMES:
        assert a.columns[name].dtype == b.columns[name].dtype, name
        assert a.columns[name].shape == b.columns[name].shape, name
        assert a.columns[name].tobytes() == b.columns[name].tobytes(), name
    assert a.meta == b.meta
    assert set(a.episode_meta) == set(b.episode_meta)
    for key, values in a.episode_meta.items():
        assert list(values) == list(b.episode_meta[key]), key


def test_registry_lists_four_formats() -> None:
    assert sorted(format_names()) == ["hdf5", "mcap", "minari", "parquet"]


@pytest.mark.parametrize("src,dst", list(itertools.permutations(LAYOUTS, 2)))
def test_conversion_is_lossless(tmp_path: Path, ball_run: Trajectories, src: str,
                                dst: str) -> None:
    src_ext, src_opts, src_fmt = LAYOUTS[src]
    dst_ext, dst_opts, dst_fmt = LAYOUTS[dst]
    first, second = tmp_path / f"a{src_ext}", tmp_path / f"b{dst_ext}"
    io.write(first, ball_run.chunks(150), fmt=src_fmt, **src_opts)
    result = io.convert(first, second, to=dst_fmt, rows_per_chunk=64, **dst_opts)
    back = tmp_path / f"c{src_ext}"
    io.convert(second, back, to=src_fmt, **src_opts)
    expected = content_hash(ball_run)
    assert result.content_hash == expected
    assert io.content_hash_of(second) == expected == io.content_hash_of(back)
    assert_same(ball_run, io.read(second))
    assert_same(ball_run, io.read(back))


def test_nan_payloads_survive_every_format(tmp_path: Path, ball_run: Trajectories) -> None:
    columns = {k: v.copy() for k, v in ball_run.columns.items()}
    columns["rewards"].view(np.uint32)[5] = 0x7FC0_1234  # a NaN with a payload
    data = Trajectories(columns, ball_run.meta, ball_run.episode_meta)
    for name, (ext, opts, fmt) in LAYOUTS.items():
        path = tmp_path / f"{name}{ext}"
        io.write(path, data, fmt=fmt, **opts)
        assert io.read(path).columns["rewards"].view(np.uint32)[5] == 0x7FC0_1234, name


def test_hdf5_is_dsrl_flat_layout(ball_file: Path, ball_run: Trajectories) -> None:
    with h5py.File(ball_file) as handle:
        root_datasets = sorted(k for k, v in handle.items() if isinstance(v, h5py.Dataset))
        assert root_datasets == sorted(COLUMN_NAMES)
        assert handle["observations"].shape == (300, 7)
        assert handle["observations"].dtype == np.float32
        assert handle["terminals"].dtype == np.bool_
        assert handle["observations"].compression == "gzip"
        meta = json.loads(handle.attrs["geodt_meta"])
        assert meta["env_id"] == "SafetyBallRun-v0"
        assert meta["format_version"] == 2
        episodes = handle["geodt_episodes"]
        assert len(episodes) == 0  # attributes only: DSRL's loader reads every dataset
        assert list(episodes.attrs["env_seed"]) == list(ball_run.episode_meta["env_seed"])


def test_dsrl_file_without_our_metadata_loads(tmp_path: Path, ball_run: Trajectories) -> None:
    columns = {k: v.astype(np.float64) if v.dtype == np.float32 else v
               for k, v in ball_run.columns.items()}
    columns["rewards"] = columns["rewards"][:, None]  # DSRL's loader accepts (N, 1)
    path = write_raw_hdf5(tmp_path / "SafetyBallRun-v0-80-940.hdf5", columns)
    data = io.read(path)
    assert data.meta.env_id == "SafetyBallRun-v0"
    assert (data.meta.robot, data.meta.task, data.meta.max_episode_steps) == ("ball", "run", 100)
    assert data.meta.source == "dsrl"
    assert data.columns["rewards"].shape == (300,)
    assert data.columns["observations"].dtype == np.float32
    assert np.array_equal(data.columns["observations"], ball_run.columns["observations"])


def test_parquet_layout_and_sidecar(tmp_path: Path, ball_run: Trajectories) -> None:
    import pyarrow as pa
    import pyarrow.parquet as pq

    path = tmp_path / "ball.parquet"
    io.write(path, ball_run)
    table = pq.read_table(path)
    assert table.column("episode_id").to_pylist()[99:101] == [0, 1]
    assert table.column("t").to_pylist()[98:102] == [98, 99, 0, 1]
    vector = table.schema.field("observations").type
    assert pa.types.is_fixed_size_list(vector) and vector.list_size == 7
    assert vector.value_type == pa.float32()
    assert table.column("ep_env_seed").to_pylist()[100] == ball_run.episode_meta["env_seed"][1]
    assert b"geodt" in table.schema.metadata
    sidecar = json.loads((tmp_path / "ball.parquet.json").read_text())
    assert (sidecar["n_episodes"], sidecar["n_transitions"]) == (3, 300)


def test_parquet_parts_folder(tmp_path: Path, ball_run: Trajectories) -> None:
    path = tmp_path / "ball.parquet"
    io.write(path, ball_run.chunks(100), rows_per_part=100)
    assert sorted(p.name for p in path.iterdir()) == [
        "_geodt.json", "part-00000.parquet", "part-00001.parquet", "part-00002.parquet"]
    assert io.read(path).n_episodes == 3


@pytest.mark.parametrize("chunk_rows, part_rows, part_episodes", [
    (300, 100, [1, 1, 1]),  # one chunk split into parts
    (300, 250, [2, 1]),     # a part takes the episodes that fit
    (100, 200, [2, 1]),     # small chunks gathered into parts
    (200, 50, [1, 1, 1]),   # an episode longer than a part gets a part of its own
    (100, 1000, [3]),
])
def test_parquet_parts_follow_part_rows_not_chunks(tmp_path: Path, ball_run: Trajectories,
                                                   chunk_rows: int, part_rows: int,
                                                   part_episodes: list[int]) -> None:
    path = tmp_path / "ball.parquet"
    io.write(path, ball_run.chunks(chunk_rows), rows_per_part=part_rows)
    parts = sorted(path.glob("part-*.parquet"))
    assert [pq.read_metadata(p).num_rows for p in parts] == [100 * n for n in part_episodes]
    assert content_hash(io.read(path)) == content_hash(ball_run)


def test_duckdb_and_polars_read_parquet_without_our_code(tmp_path: Path,
                                                         ball_run: Trajectories) -> None:
    import duckdb
    import polars as pl

    path = tmp_path / "ball.parquet"
    io.write(path, ball_run)
    expected = ball_run.episode_sums("rewards")
    rows = duckdb.sql(f"select episode_id, sum(rewards::double) from '{path}' "
                      "group by episode_id order by episode_id").fetchall()
    assert [r[0] for r in rows] == [0, 1, 2]
    assert np.allclose([r[1] for r in rows], expected)
    frame = pl.read_parquet(path)
    assert frame.height == 300
    assert np.array_equal(np.array(frame["observations"].to_list(), dtype=np.float32),
                          ball_run.columns["observations"])
    parts = tmp_path / "parts.parquet"
    io.write(parts, ball_run.chunks(100), rows_per_part=100)
    assert duckdb.sql(f"select count(*) from '{parts}/*.parquet'").fetchall()[0][0] == 300
    assert pl.scan_parquet(f"{parts}/*.parquet").select(pl.len()).collect().item() == 300


def test_chunks_hold_whole_episodes(tmp_path: Path, ball_run: Trajectories) -> None:
    for name, (ext, opts, fmt) in LAYOUTS.items():
        path = tmp_path / f"{name}{ext}"
        io.write(path, ball_run, fmt=fmt, **opts)
        chunks = list(io.iter_chunks(path, rows_per_chunk=150))
        assert sum(c.n_episodes for c in chunks) == 3, name
        assert [c.first_episode for c in chunks] == \
            list(np.cumsum([0] + [c.n_episodes for c in chunks[:-1]])), name
        for chunk in chunks:
            assert chunk.columns["timeouts"][-1], name


@pytest.mark.parametrize("rows", [50, 150, 200, 300, 1000])
def test_every_format_chunks_alike(tmp_path: Path, ball_run: Trajectories, rows: int) -> None:
    """Each reader cuts a file into the chunks `Trajectories.chunks` gives in memory: the most
    whole episodes that fit in `rows_per_chunk` steps (one alone when it is longer)."""
    expected = [c.n_transitions for c in ball_run.chunks(rows)]
    assert expected == {50: [100] * 3, 150: [100] * 3, 200: [200, 100], 300: [300],
                        1000: [300]}[rows]
    for name, (ext, opts, fmt) in LAYOUTS.items():
        path = tmp_path / f"{name}{ext}"
        io.write(path, ball_run, fmt=fmt, **opts)
        chunks = list(io.iter_chunks(path, rows_per_chunk=rows))
        assert [c.n_transitions for c in chunks] == expected, name


def test_projection_reads_only_summary_columns(ball_file: Path) -> None:
    data = io.read(ball_file, columns=("rewards", "costs"))
    assert set(data.columns) == {"rewards", "costs", "terminals", "timeouts"}
    assert data.n_episodes == 3


@pytest.mark.parametrize("values", [["zero", 1, 2], [[1, 2], [3]], [{"a": 1}, {"a": 2}]])
def test_episode_fields_must_be_all_strings_or_all_numbers(values: list) -> None:
    with pytest.raises(MetadataError, match="episode_meta.field: values of types"):
        episode_meta_from_lists({"field": values}, "f.mcap")


def test_episode_fields_must_match_the_episodes(ball_run: Trajectories) -> None:
    with pytest.raises(ShapeError, match=r"episode_meta.env_seed: shape \(2,\)"):
        Trajectories(ball_run.columns, ball_run.meta, {"env_seed": np.arange(2)})


def test_episode_length_limit_is_inclusive() -> None:
    """An episode of exactly MAX_EPISODE_STEPS steps is read; one step more is refused."""
    check_episode_lengths(np.array([MAX_EPISODE_STEPS]))
    with pytest.raises(LimitError, match=f"runs {MAX_EPISODE_STEPS + 1} steps"):
        check_episode_lengths(np.array([5, MAX_EPISODE_STEPS + 6]))


def test_integer_rewards_are_refused_not_cast() -> None:
    with pytest.raises(DTypeError, match="expected a float dtype"):
        canonical_column("rewards", np.array([1, 2, 3]))


def test_episode_sums_accumulate_in_float64(ball_run: Trajectories) -> None:
    """float32 would lose the unit steps next to 1e8 (its spacing there is 8)."""
    rewards = np.ones(ball_run.n_transitions, dtype=np.float32)
    rewards[ball_run.starts] = 1e8
    data = Trajectories({**ball_run.columns, "rewards": rewards}, ball_run.meta)
    assert data.episode_sums("rewards").tolist() == [1e8 + 99] * 3


def test_joined_chunks_keep_the_first_chunks_episode_index(ball_run: Trajectories) -> None:
    joined = concatenate([ball_run.select_episodes(1, 2), ball_run.select_episodes(2, 3)])
    assert (joined.first_episode, joined.n_episodes) == (1, 2)
    assert joined.episode_ids()[0] == 1


@pytest.mark.parametrize("cuts", [(), (1,), (2,), (1, 2, 3, 4)])
@pytest.mark.parametrize("rows", [1, 6, 9, 12, 13, 40])
def test_regrouped_blocks_make_the_in_memory_chunks(cuts: tuple, rows: int) -> None:
    """However a stream splits the episodes into blocks, regrouping gives `chunks`' cuts."""
    data = make_data(lengths=(5, 7, 1, 12, 3), flags=("terminal", "timeout") * 2 + ("terminal",))
    bounds = [0, *cuts, data.n_episodes]
    blocks = [data.select_episodes(a, b) for a, b in zip(bounds, bounds[1:], strict=False)]
    got = list(regroup(blocks, rows))
    want = list(data.chunks(rows))
    assert [(c.first_episode, c.n_transitions) for c in got] == \
        [(c.first_episode, c.n_transitions) for c in want]
    assert concatenate(got).columns["observations"].tobytes() == \
        data.columns["observations"].tobytes()
