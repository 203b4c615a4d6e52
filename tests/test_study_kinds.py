"""The study's piece kinds and command runners, each part alone: when a collection or a
training resumes, what a training that cannot resume clears, the check of a run's saved
configuration, the outputs a finished piece must have, and how a command's environment, log
and last error are made."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from geodt.study import kinds
from geodt.study.piece import Piece, record_names
from geodt.study.pieces import clear
from geodt.study.records import RecordPaths
from geodt.study.spec import StudyError
from geodt.train.trainer import RUN_FILES


def piece(kind: str, folder: Path, **config: object) -> Piece:
    folder.mkdir(parents=True, exist_ok=True)
    return Piece(kind, "k", RecordPaths(folder, kind), dict(config), None,
                 args=[kind, "--out", str(folder)])


def test_a_collection_resumes_once_its_runs_folder_is_there(tmp_path: Path) -> None:
    collect = piece("collect", tmp_path / "c")
    assert kinds.KINDS["collect"].run_args(collect) == ["collect", "--out", str(tmp_path / "c")]
    (tmp_path / "c" / "runs").mkdir()
    assert kinds.KINDS["collect"].run_args(collect)[-1] == "--resume"


def test_a_training_without_a_checkpoint_starts_again_with_its_records_kept(
        tmp_path: Path) -> None:
    train = piece("train", tmp_path / "r")
    folder = tmp_path / "r"
    for name in RUN_FILES:
        if name in ("tensorboard", "eval"):
            (folder / name).mkdir()
            (folder / name / "inside").write_text("x")
        elif name != "last.pt":
            (folder / name).write_text("x")
    for name in record_names(train):
        (folder / name).write_text("record")
    (folder / "notes.txt").write_text("mine")
    assert kinds.KINDS["train"].run_args(train) == train.args  # no --resume
    assert sorted(p.name for p in folder.iterdir()) == sorted([*record_names(train), "notes.txt"])
    (folder / "last.pt").write_text("x")
    assert kinds.KINDS["train"].run_args(train) == [*train.args, "--resume"]


def test_a_run_whose_saved_configuration_differs_from_the_plan_fails_its_piece(
        tmp_path: Path) -> None:
    run = {"train": {"steps": 3000}, "model": {"name": "cdt"}}
    train = piece("train", tmp_path / "r", run=run)
    (tmp_path / "r" / "config.yaml").write_text(yaml.safe_dump(run))
    kinds.check_run_config(train)
    (tmp_path / "r" / "config.yaml").write_text(yaml.safe_dump({**run, "train": {"steps": 6000}}))
    with pytest.raises(StudyError, match="config.yaml.*differs from the study's plan"):
        kinds.check_run_config(train)


def test_a_finished_training_records_its_checkpoints_config_and_snapshots_in_step_order(
        tmp_path: Path) -> None:
    run = {"train": {"steps": 30000}}
    train = piece("train", tmp_path / "r", run=run)
    folder = tmp_path / "r"
    (folder / "config.yaml").write_text(yaml.safe_dump(run))
    for name in ("best.pt", "last.pt", "step-20000.pt", "step-3000.pt", "step-x.pt"):
        (folder / name).write_text("x")
    outputs, extra = kinds.KINDS["train"].outputs(train)
    assert [p.name for p in outputs] == ["best.pt", "last.pt", "config.yaml", "step-3000.pt",
                                         "step-20000.pt"]
    assert extra == {}


def test_an_evaluation_that_wrote_no_result_is_not_done(tmp_path: Path) -> None:
    evaluation = piece("eval", tmp_path / "e")
    with pytest.raises(StudyError, match="exited 0 but wrote no eval.json here"):
        kinds.KINDS["eval"].outputs(evaluation)
    (tmp_path / "e" / "eval.json").write_text("{}")
    assert kinds.KINDS["eval"].outputs(evaluation) == ([tmp_path / "e" / "eval.json"], {})
    report = piece("report", tmp_path / "p")
    (tmp_path / "p" / "report.tex").write_text("x")  # either file is the report
    assert kinds.KINDS["report"].outputs(report)[0] == [tmp_path / "p" / "report.tex"]


def test_a_forced_sweep_redo_removes_its_result_and_figures_and_nothing_beside_them(
        tmp_path: Path) -> None:
    """The sweep's folder is shared (the run's eval folder): only what it made goes."""
    sweep = piece("sweep", tmp_path / "eval")
    sweep.homes = (tmp_path,)
    folder = tmp_path / "eval"
    for name in ("sweep.json", "sweep-SafetyCarRun-v0.png", "eval.json", "sweep.log",
                 "sweep.done.json", "sweep.attempt.json", ".sweep.lock"):
        (folder / name).write_text("x")
    clear(sweep)
    assert sorted(p.name for p in folder.iterdir()) == [".sweep.lock", "eval.json", "sweep.log"]


def test_only_training_asks_for_gpus_and_only_collections_and_trainings_own_their_folder(
        ) -> None:
    assert [k.name for k in kinds.KINDS.values() if k.gpus] == ["train"]
    assert [k.name for k in kinds.KINDS.values() if k.own_folder] == ["collect", "train"]
    assert [k.name for k in kinds.PER_RUN] == ["eval", "sweep"]
