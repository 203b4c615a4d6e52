"""The command line: outputs, exit codes, one-line errors and no partial files."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from geodt.cli import app
from geodt.dataset import io
from geodt.dataset.hashing import content_hash
from geodt.dataset.model import Trajectories
from tests.conftest import copy_columns, one_error_line, write_raw_hdf5

runner = CliRunner()


def run(*args: str):
    return runner.invoke(app, [str(a) for a in args])


def test_version() -> None:
    result = run("--version")
    assert result.exit_code == 0 and re.match(r"geodt \d+\.\d+", result.stdout)


def test_info_prints_hash_and_counts(ball_file: Path, ball_run: Trajectories) -> None:
    result = run("dataset", "info", ball_file)
    assert result.exit_code == 0
    assert content_hash(ball_run) in result.stdout
    for text in ("hdf5", "SafetyBallRun-v0", "ball", "run", "300"):
        assert text in result.stdout


def test_validate_exit_codes_and_json(tmp_path: Path, ball_file: Path,
                                      ball_run: Trajectories) -> None:
    assert run("dataset", "validate", ball_file).exit_code == 0
    columns = copy_columns(ball_run)
    columns["costs"][3] = -1
    bad = tmp_path / "bad.hdf5"
    io.write(bad, Trajectories(columns, ball_run.meta))
    result = run("dataset", "validate", ball_file, bad, "--json")
    assert result.exit_code == 1
    reports = json.loads(result.stdout)
    assert [r["ok"] for r in reports] == [True, False]
    assert reports[1]["findings"][0]["check"] == "negative-cost"
    text = run("dataset", "validate", bad).stdout
    assert "error negative-cost [costs]: " in text  # the key is printed, not read as markup


def test_convert_and_stats_formats(tmp_path: Path, ball_file: Path) -> None:
    out = tmp_path / "ball.mcap"
    result = run("dataset", "convert", ball_file, out)
    assert result.exit_code == 0 and out.exists()
    for fmt in ("table", "markdown", "csv", "json", "latex"):
        result = run("dataset", "stats", out, "--format", fmt)
        assert result.exit_code == 0, fmt
        assert "Ball" in result.stdout
    assert "population" in run("dataset", "stats", "--help").stdout


def test_register_split_and_stats_over_manifest(tmp_path: Path, ball_file: Path,
                                                monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("GEODT_DATA", str(tmp_path))
    manifest = tmp_path / "m.yaml"
    assert run("dataset", "register", ball_file, "--manifest", manifest, "--id", "b").exit_code == 0
    result = run("dataset", "split", "--manifest", manifest, "--seed", "1")
    assert result.exit_code == 0 and "2 train / 1 eval" in result.stdout
    assert (tmp_path / "m.splits.json").exists()
    result = run("dataset", "stats", "--manifest", manifest, "--format", "csv")
    assert result.stdout.splitlines()[1].startswith("Ball,Run,3,300,")


def test_unknown_extension(tmp_path: Path, ball_file: Path) -> None:
    one_error_line(run("dataset", "convert", ball_file, tmp_path / "x.csv"), "x.csv", ".csv")
    one_error_line(run("dataset", "info", tmp_path / "notes.txt"), "notes.txt", "extension")


def test_non_file_path(tmp_path: Path) -> None:
    folder = tmp_path / "folder.hdf5"
    folder.mkdir()
    one_error_line(run("dataset", "info", folder), "folder.hdf5", "not a file")
    one_error_line(run("dataset", "info", tmp_path / "missing.mcap"), "missing.mcap")


@pytest.mark.parametrize("ext", [".hdf5", ".parquet", ".mcap"])
def test_truncated_files(tmp_path: Path, ball_run: Trajectories, ext: str) -> None:
    path = tmp_path / f"cut{ext}"
    io.write(path, ball_run)
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    one_error_line(run("dataset", "info", path), path.name)


def test_corrupt_bytes(tmp_path: Path) -> None:
    path = tmp_path / "noise.hdf5"
    path.write_bytes(np.random.default_rng(0).bytes(4096))
    one_error_line(run("dataset", "info", path), "noise.hdf5", "not a readable HDF5")


def test_missing_key_and_wrong_shape(tmp_path: Path, ball_run: Trajectories) -> None:
    columns = copy_columns(ball_run)
    del columns["timeouts"]
    path = write_raw_hdf5(tmp_path / "nokey.hdf5", columns)
    one_error_line(run("dataset", "info", path), "nokey.hdf5", "timeouts", "missing")
    columns = copy_columns(ball_run)
    columns["actions"] = columns["actions"][:, :, None]
    path = write_raw_hdf5(tmp_path / "shape.hdf5", columns)
    one_error_line(run("dataset", "info", path), "shape.hdf5", "actions", "expected 2-D")


def test_malformed_manifest(tmp_path: Path) -> None:
    manifest = tmp_path / "m.yaml"
    manifest.write_text("datasets:\n  - id: x\n    path: [1\n")
    one_error_line(run("dataset", "stats", "--manifest", manifest), "m.yaml", "YAML")


def leftovers(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


def test_failed_conversion_leaves_nothing(tmp_path: Path, ball_run: Trajectories) -> None:
    src = tmp_path / "src.parquet"
    io.write(src, ball_run.chunks(100), rows_per_part=100)
    last = sorted(src.glob("part-*.parquet"))[-1]
    last.write_bytes(last.read_bytes()[:100])  # the stream breaks after two good parts
    out = tmp_path / "out"
    out.mkdir()
    for ext in (".hdf5", ".parquet", ".mcap"):
        one_error_line(run("dataset", "convert", src, out / f"dst{ext}"), "part-00002")
    assert leftovers(out) == []


@pytest.mark.parametrize("ext", [".hdf5", ".parquet", ".mcap"])
def test_interrupted_write_leaves_nothing(tmp_path: Path, ball_run: Trajectories,
                                          ext: str) -> None:
    def interrupted():
        yield from ball_run.chunks(100)
        raise KeyboardInterrupt

    dst = tmp_path / f"dst{ext}"
    with pytest.raises(KeyboardInterrupt):
        io.write(dst, interrupted())
    assert leftovers(tmp_path) == []


def test_convert_refuses_a_folder_or_a_file_as_destination(tmp_path: Path,
                                                          ball_file: Path) -> None:
    (tmp_path / "folder.hdf5").mkdir()
    one_error_line(run("dataset", "convert", ball_file, tmp_path / "folder.hdf5"), "is a folder")
    (tmp_path / "afile").write_text("x")
    one_error_line(run("dataset", "convert", ball_file, tmp_path / "afile" / "x.mcap"),
                   "not a folder")
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(
        ["afile", "folder.hdf5", ball_file.name])
    assert list((tmp_path / "folder.hdf5").iterdir()) == []


@pytest.mark.parametrize("dst, rows, fragment", [
    ("x.parquet", "-5", "--part-rows: -5; expected >= 1"),
    ("x.mcap", "100", "parts are for Parquet only"),
])
def test_convert_checks_part_rows(tmp_path: Path, ball_file: Path, dst: str, rows: str,
                                  fragment: str) -> None:
    one_error_line(run("dataset", "convert", ball_file, tmp_path / dst, "--part-rows", rows),
                   fragment)
    assert not (tmp_path / dst).exists()


@pytest.mark.parametrize("ext", [".hdf5", ".parquet", ".mcap"])
def test_converting_an_empty_dataset_names_the_destination(tmp_path: Path, ball_run: Trajectories,
                                                           ext: str) -> None:
    empty = write_raw_hdf5(tmp_path / "empty.hdf5",
                           {name: values[:0] for name, values in ball_run.columns.items()})
    dst = tmp_path / f"out{ext}"
    one_error_line(run("dataset", "convert", empty, dst), str(dst), "no episodes to write")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty.hdf5"]
