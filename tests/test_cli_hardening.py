"""Options and output of eval, report, train and collect: a destination that cannot be written is
refused before any episode runs and leaves nothing behind, unknown or missing devices and negative
seeds are one line naming the option, and names from outside are printed as they are (no rich
markup, no emoji codes)."""

from __future__ import annotations

import os
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch
import yaml
from typer.testing import CliRunner

import geodt.evaluate.runner  # noqa: F401 (imported before a test drops privileges)
import geodt.report.build  # noqa: F401
from geodt.cli import app
from geodt.collect.random_policy import record_random_episodes
from geodt.dataset import io
from geodt.train.trainer import train_with_overrides
from tests.conftest import (
    GEODT_CAR,
    cli_error,
    make_manifest,
    one_error_line,
    tiny_sections,
    unprivileged,
    write_eval,
)

CAR_RUN = "SafetyCarRun-v0"
ODD_NAME = "run-:fire:-[bold]x"  # an emoji code and a markup tag in a path
NO_CUDA = pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA")


def invoke(*args: object):
    return CliRunner().invoke(app, [str(a) for a in args])


@pytest.fixture(scope="module")
def shared() -> Iterator[Path]:
    """A folder anyone may read (an unprivileged process reads the run in it)."""
    path = Path(tempfile.mkdtemp(prefix="geodt-cli-"))
    path.chmod(0o755)
    yield path
    for item in [path, *path.rglob("*")]:
        if item.is_dir():
            item.chmod(0o755)
    shutil.rmtree(path)


@pytest.fixture(scope="module")
def tiny_run(shared: Path) -> tuple[Path, Path]:
    """(manifest, run folder) of a 2-step GeoDT run on two CarRun episodes, in a folder whose
    name holds an emoji code and a markup tag; readable by anyone."""
    data = shared / f"{CAR_RUN}.hdf5"
    io.write(data, record_random_episodes(CAR_RUN, 2, seed=5))
    manifest = make_manifest(shared, {CAR_RUN: data}, **tiny_sections(
        steps=2, checkpoint_every=2, eval_every=2, log_every=2))
    train_with_overrides(manifest, [], out=shared / ODD_NAME)
    for item in shared.rglob("*"):
        item.chmod(0o755 if item.is_dir() else 0o644)
    return manifest, shared / ODD_NAME


def read_only(folder: Path) -> Path:
    folder.mkdir()
    folder.chmod(0o555)
    return folder


# --- destinations ------------------------------------------------------------------------------


def test_eval_into_a_read_only_folder_is_refused_before_any_episode(
        tiny_run: tuple[Path, Path], shared: Path) -> None:
    folder = read_only(shared / "ro-eval")
    args = ["eval", tiny_run[1], "--episodes", "1", "--envs", "1", "--out", folder / "eval"]
    invoke(*args, "--seed", "-1")  # typer imports its option parsers at the first call
    with unprivileged():
        result = invoke(*args, "--seed", "0")
    one_error_line(result, str(folder / "eval" / "eval.json"), "cannot write (Permission "
                   "denied); nothing was written")
    assert "episodes" not in result.stdout  # no progress bar: nothing ran
    assert list(folder.iterdir()) == []


def test_eval_refuses_an_out_whose_result_name_is_a_folder(tiny_run: tuple[Path, Path],
                                                           tmp_path: Path) -> None:
    (tmp_path / "e" / "sweep.json").mkdir(parents=True)
    result = invoke("eval", tiny_run[1], "--sweep-costs", "0:10:2", "--episodes", "1", "--seed",
                    "0", "--out", tmp_path / "e")
    one_error_line(result, str(tmp_path / "e" / "sweep.json"), "is a folder")
    assert "episodes" not in result.stdout
    assert [p.name for p in (tmp_path / "e").iterdir()] == ["sweep.json"]


def test_report_into_a_read_only_folder_is_one_error(shared: Path) -> None:
    run = write_eval(shared, "car-geodt", "geodt", GEODT_CAR)
    for item in run.rglob("*"):
        item.chmod(0o755 if item.is_dir() else 0o644)
    folder = read_only(shared / "ro-report")
    invoke("report", run, "--lam", "2")  # typer imports its option parsers at the first call
    with unprivileged():
        result = invoke("report", run, "--out", folder, "--format", "both")
    one_error_line(result, str(folder / "report.md"), "cannot write (Permission denied)")
    assert list(folder.iterdir()) == []


def test_report_writes_none_of_its_files_when_one_cannot_be(tmp_path: Path) -> None:
    run = write_eval(tmp_path, "car-geodt", "geodt", GEODT_CAR)
    out = tmp_path / "out"
    (out / "report.tex").mkdir(parents=True)
    one_error_line(invoke("report", run, "--out", out, "--format", "both"),
                   str(out / "report.tex"), "is a folder")
    assert [p.name for p in out.iterdir()] == ["report.tex"]  # report.md was not written


def test_collect_out_that_is_a_file_is_one_error(tmp_path: Path) -> None:
    afile = tmp_path / "afile"
    afile.write_text("x")
    for out in (afile, afile / "sweep"):
        result = invoke("collect", "--robot", "ball", "--task", "run", "--thresholds", "5",
                        "--steps", "256", "--out", out, "--manifest", tmp_path / "m.yaml")
        one_error_line(result, f"{afile}: is a file; expected a folder")
    assert afile.read_text() == "x" and sorted(p.name for p in tmp_path.iterdir()) == ["afile"]


# --- options -----------------------------------------------------------------------------------


def test_eval_refuses_an_unknown_device(tiny_run: tuple[Path, Path], tmp_path: Path) -> None:
    cli_error(["eval", tiny_run[1], "--device", "tpu", "--out", tmp_path / "e"],
              "--device: 'tpu'; expected auto, cpu, cuda or cuda:N")
    cli_error(["eval", tiny_run[1], "--device", "cuda:x", "--out", tmp_path / "e"],
              "--device: 'cuda:x'; expected")
    assert not (tmp_path / "e").exists()


@NO_CUDA
def test_eval_refuses_cuda_on_a_machine_without_it(tiny_run: tuple[Path, Path],
                                                   tmp_path: Path) -> None:
    why = (f"torch {torch.__version__} is built without CUDA" if torch.version.cuda is None
           else "no CUDA device is visible")
    cli_error(["eval", tiny_run[1], "--device", "cuda", "--out", tmp_path / "e"],
              f"--device: 'cuda': {why}; use cpu or auto")
    assert not (tmp_path / "e").exists()


def empty_manifest(tmp_path: Path) -> Path:
    path = tmp_path / "m.yaml"
    path.write_text(yaml.safe_dump({"version": 1, "datasets": []}))
    return path


def test_train_refuses_an_unknown_device(tmp_path: Path) -> None:
    manifest = empty_manifest(tmp_path)
    cli_error(["train", "--manifest", manifest, "--set", "train.device=tpu", "--out",
               tmp_path / "run"], f"{manifest}: train.device: 'tpu'; expected auto, cpu, cuda "
              "or cuda:N")
    assert not (tmp_path / "run").exists()


@NO_CUDA
def test_train_refuses_cuda_before_making_the_run_folder(tmp_path: Path) -> None:
    cli_error(["train", "--manifest", empty_manifest(tmp_path), "--set", "train.device=cuda",
               "--out", tmp_path / "run"], "train.device: 'cuda': ", "use cpu or auto")
    assert not (tmp_path / "run").exists()


def test_negative_seeds_name_the_option(tiny_run: tuple[Path, Path], tmp_path: Path) -> None:
    cli_error(["eval", tiny_run[1], "--seed", "-1", "--out", tmp_path / "e"],
              "--seed: -1; expected seeds from 0 to 4294967295")
    cli_error(["dataset", "split", tiny_run[0], "--seed", "-1"], "--seed: -1; expected >= 0")


def test_a_deeply_nested_set_value_is_one_error(tmp_path: Path) -> None:
    value = "train.steps=" + "[" * 5000 + "]" * 5000
    result = invoke("train", "--manifest", empty_manifest(tmp_path), "--set", value)
    one_error_line(result, f"--set: '{value[:80]}...': line 1: nested deeper than 64 levels")
    assert len(result.stderr) < 300


def test_deeply_nested_eval_files_are_one_error(tmp_path: Path) -> None:
    run = write_eval(tmp_path, "deep", "geodt", GEODT_CAR)
    file = run / "eval" / "eval.json"
    file.write_text("[" * 100_000 + "]" * 100_000)
    one_error_line(invoke("report", run, "--out", tmp_path / "out"), str(file),
                   "nested deeper than 64 levels")
    assert not (tmp_path / "out").exists()


# --- output ------------------------------------------------------------------------------------


def test_names_from_outside_are_printed_as_they_are(shared: Path, tmp_path: Path) -> None:
    run = write_eval(tmp_path, "one-task", "geodt", {("car", "run"): (0.9, 0.5)})
    out = tmp_path / ODD_NAME
    result = invoke("report", run, "--out", out)
    assert result.exit_code == 0, result.output
    assert f"wrote {out / 'report.md'}" in result.stdout and "\N{FIRE}" not in result.stdout
    assert os.path.isfile(out / "report.md")
    for args in (["eval", shared / ODD_NAME / "none"], ["dataset", "info", out / "x.hdf5"]):
        result = invoke(*args)
        one_error_line(result, f"{args[-1]}: ")
        assert "\N{FIRE}" not in result.stderr
