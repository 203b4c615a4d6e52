"""Parquet integrity: a folder's parts against its sidecar, sidecar contents, page checksums."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from geodt.cli import app
from geodt.collect.random_policy import record_random_episodes
from geodt.core.errors import GeodtError
from geodt.dataset import io
from geodt.dataset.errors import CorruptFileError, MissingKeyError, ShapeError
from geodt.dataset.hashing import content_hash
from geodt.dataset.model import Trajectories

runner = CliRunner()


@pytest.fixture(scope="module")
def five() -> Trajectories:
    """Five BallRun episodes of 100 steps."""
    return record_random_episodes("SafetyBallRun-v0", 5, seed=1)


@pytest.fixture
def folder(tmp_path: Path, five: Trajectories) -> Path:
    """A folder of three parts holding 2, 2 and 1 episodes."""
    path = tmp_path / "ball.parquet"
    io.write(path, five.chunks(100), rows_per_part=200)
    assert sorted(p.name for p in path.glob("part-*.parquet")) == [
        "part-00000.parquet", "part-00001.parquet", "part-00002.parquet"]
    return path


def assert_refused(path: Path, error: type[GeodtError], *fragments: str) -> None:
    """Both the summary and a full read refuse `path`; the CLI prints one line and exits 2."""
    for action in (io.summary, io.read):
        with pytest.raises(error) as caught:
            action(path)
        for fragment in fragments:
            assert fragment in str(caught.value), (fragment, str(caught.value))
    result = runner.invoke(app, ["dataset", "info", str(path)])
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), lines
    assert all(fragment in lines[0] for fragment in fragments), lines[0]


def test_folder_reads_when_intact(folder: Path, five: Trajectories) -> None:
    assert io.summary(folder).n_transitions == 500
    assert content_hash(io.read(folder)) == content_hash(five)


def test_deleted_part_is_refused(folder: Path) -> None:
    (folder / "part-00001.parquet").unlink()
    assert_refused(folder, MissingKeyError, "ball.parquet", "part-00001.parquet", "missing")


def test_deleted_last_part_is_refused(folder: Path) -> None:
    (folder / "part-00002.parquet").unlink()
    assert_refused(folder, MissingKeyError, "ball.parquet", "part-00002.parquet")


def test_added_foreign_part_is_refused(tmp_path: Path, folder: Path, five: Trajectories) -> None:
    other = tmp_path / "other.parquet"
    io.write(other, five)
    shutil.copy(other, folder / "part-00003.parquet")
    assert_refused(folder, CorruptFileError, "ball.parquet", "part-00003.parquet", "not listed")


def test_swapped_parts_are_refused(folder: Path) -> None:
    first, second = folder / "part-00000.parquet", folder / "part-00001.parquet"
    first_bytes = first.read_bytes()
    first.write_bytes(second.read_bytes())
    second.write_bytes(first_bytes)
    assert_refused(folder, CorruptFileError, "part-0000", "episode_id", "out of order")


def test_part_with_other_dims_names_the_part(tmp_path: Path, folder: Path,
                                             car_circle: Trajectories) -> None:
    assert car_circle.meta.obs_dim != 7
    other = tmp_path / "car.parquet"
    io.write(other, car_circle)
    shutil.copy(other, folder / "part-00001.parquet")
    assert_refused(folder, ShapeError, "part-00001.parquet", "observations")


@pytest.mark.parametrize("key, value", [("n_transitions", 400), ("n_episodes", 6)])
def test_counts_are_checked_against_the_sidecar(folder: Path, key: str, value: int) -> None:
    sidecar = folder / "_geodt.json"
    info = json.loads(sidecar.read_text())
    sidecar.write_text(json.dumps({**info, key: value}))
    with pytest.raises(CorruptFileError, match=f"_geodt.json: {key}: "):
        io.read(folder)
    result = runner.invoke(app, ["dataset", "info", str(folder)])
    assert result.exit_code == 2 and key in result.stderr, result.output


def test_folder_without_sidecar_is_refused(folder: Path) -> None:
    (folder / "_geodt.json").unlink()
    assert_refused(folder, MissingKeyError, "ball.parquet", "_geodt.json")


def test_malformed_sidecar_is_refused(folder: Path) -> None:
    (folder / "_geodt.json").write_text('{"parts": "part-00000.parquet"}')
    with pytest.raises(GeodtError, match="_geodt.json"):
        io.read(folder)


def test_chunks_numbered_from_zero_still_make_a_consistent_folder(tmp_path: Path,
                                                                  five: Trajectories) -> None:
    # Chunks built independently (each with first_episode 0) are numbered on by the writer.
    chunks = [Trajectories(c.columns, c.meta, c.episode_meta) for c in five.chunks(100)]
    path = tmp_path / "renumbered.parquet"
    io.write(path, chunks, rows_per_part=200)
    assert pq.read_table(path / "part-00001.parquet").column("episode_id")[0].as_py() == 2
    assert content_hash(io.read(path)) == content_hash(five)


def schema_info(path: Path) -> dict:
    return json.loads(pq.read_schema(path).metadata[b"geodt"])


def test_file_sidecar_names_the_final_file(tmp_path: Path, five: Trajectories) -> None:
    path = tmp_path / "b.parquet"
    io.write(path, five)
    sidecar = json.loads((tmp_path / "b.parquet.json").read_text())
    assert sidecar["parts"] == ["b.parquet"]
    assert sidecar["episode_fields"] == list(five.episode_meta)
    assert (sidecar["n_episodes"], sidecar["n_transitions"]) == (5, 500)
    for key, value in schema_info(path).items():
        assert sidecar[key] == value, key


def test_folder_sidecar_repeats_the_schema_metadata(folder: Path, five: Trajectories) -> None:
    sidecar = json.loads((folder / "_geodt.json").read_text())
    assert sidecar["parts"] == ["part-00000.parquet", "part-00001.parquet", "part-00002.parquet"]
    assert sidecar["episode_fields"] == list(five.episode_meta)
    for key, value in schema_info(folder / "part-00000.parquet").items():
        assert sidecar[key] == value, key


def flip_data_page_bytes(path: Path, column: str = "observations") -> None:
    """Invert 4 bytes in the middle of `column`'s first column chunk (inside a data page)."""
    chunk = next(rg.column(i) for rg in [pq.read_metadata(path).row_group(0)]
                 for i in range(rg.num_columns) if rg.column(i).path_in_schema.startswith(column))
    start = chunk.dictionary_page_offset if chunk.has_dictionary_page else chunk.data_page_offset
    offset = start + chunk.total_compressed_size // 2
    data = bytearray(path.read_bytes())
    data[offset:offset + 4] = bytes(b ^ 0xFF for b in data[offset:offset + 4])
    path.write_bytes(bytes(data))


def test_flipped_bytes_in_a_data_page_are_refused(tmp_path: Path, five: Trajectories) -> None:
    path = tmp_path / "flip.parquet"
    io.write(path, five)
    flip_data_page_bytes(path)
    with pytest.raises(CorruptFileError, match="flip.parquet") as caught:
        io.read(path)
    assert "checksum" in str(caught.value).lower()
    result = runner.invoke(app, ["dataset", "info", str(path)])
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "flip.parquet" in lines[0], lines


def test_flipped_bytes_in_a_part_name_the_part(folder: Path) -> None:
    flip_data_page_bytes(folder / "part-00001.parquet")
    with pytest.raises(CorruptFileError, match="part-00001.parquet"):
        io.read(folder)


def test_files_written_without_checksums_still_read(tmp_path: Path, five: Trajectories) -> None:
    path = tmp_path / "new.parquet"
    io.write(path, five)
    old = tmp_path / "old.parquet"
    pq.write_table(pq.read_table(path), old, write_page_checksum=False)
    assert content_hash(io.read(old)) == content_hash(five)


def test_folders_with_an_older_sidecar_still_read(folder: Path, five: Trajectories) -> None:
    sidecar = folder / "_geodt.json"
    info = json.loads(sidecar.read_text())
    info.pop("episode_fields", None)
    sidecar.write_text(json.dumps(info))
    for part in folder.glob("part-*.parquet"):
        pq.write_table(pq.read_table(part), part, write_page_checksum=False)
    assert content_hash(io.read(folder)) == content_hash(five)
