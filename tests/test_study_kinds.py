"""The study's piece kinds and command runners, each part alone: when a collection or a
training resumes, what a training that cannot resume clears, the check of a run's saved
configuration, the outputs a finished piece must have, and how a command's environment, log
and last error are made."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from geodt.study import commands, kinds
from geodt.study.commands import RunContext, child_env, last_error, run_command, run_in_process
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


def test_only_training_asks_for_gpus_and_collect_and_train_own_their_folders() -> None:
    assert [k.name for k in kinds.KINDS.values() if k.gpus] == ["train"]
    assert [k.name for k in kinds.KINDS.values() if k.own_folder] == ["collect", "train"]
    assert [k.name for k in kinds.PER_RUN] == ["eval", "sweep"]


# --- how a piece's command runs ------------------------------------------------------------------


def test_a_commands_environment_is_the_studys_over_the_launchers(
        monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("GEODT_DATA", "/launcher/data")
    monkeypatch.setenv("OMP_NUM_THREADS", "3")  # the user's own choice stays
    monkeypatch.delenv("MKL_NUM_THREADS", raising=False)
    monkeypatch.delenv("OPENBLAS_NUM_THREADS", raising=False)
    ctx = RunContext(cwd=".", env={"GEODT_DATA": "/study/data"}, threads=4)
    env = child_env(ctx)
    assert env["GEODT_DATA"] == "/study/data" and env["PYTHONUNBUFFERED"] == "1"
    assert (env["OMP_NUM_THREADS"], env["MKL_NUM_THREADS"], env["OPENBLAS_NUM_THREADS"]) == \
        ("3", "4", "4")
    assert "MKL_NUM_THREADS" not in child_env(RunContext(cwd="."))  # one job: no share set


def test_the_last_error_is_the_last_error_line_of_this_attempt(tmp_path: Path) -> None:
    log = tmp_path / "train.log"
    earlier = "error: an earlier attempt's\n"
    log.write_text(earlier + "step 1\nerror: first\nstep 2\nerror: second\ntraceback line\n")
    assert last_error(log, len(earlier)) == "error: second"
    log.write_text(earlier + "step 1\nlast words\n\n")
    assert last_error(log, len(earlier)) == "last words"  # no error line: the last line
    log.write_text(earlier)
    assert last_error(log, len(earlier)) == "no output"


def test_a_failed_command_reports_its_exit_and_the_error_it_logged(tmp_path: Path) -> None:
    """A real `geodt` child that fails: its exit status, its error line, its output logged
    after the header of its command line."""
    log = tmp_path / "p.log"
    log.write_text("error: from before\n")
    with (tmp_path / ".p.lock").open("ab") as lock:
        code, message = run_command(["dataset", "info", str(tmp_path / "missing.hdf5")], log,
                                    lock, RunContext(cwd=str(tmp_path)))
    assert code == 2 and message.startswith("error:") and "missing.hdf5" in message
    text = log.read_text()
    assert text.startswith("error: from before\n\n$ geodt dataset info ")


def data_piece(tmp_path: Path) -> Piece:
    return piece("data", tmp_path / "d")


@pytest.mark.parametrize(("raised", "code"), [(StudyError(Path("m.yaml"), "car", "bad"), 2),
                                              (OSError("disk full"), 1)])
def test_an_in_process_piece_that_fails_logs_why_and_exits_as_a_command_would(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str],
        raised: Exception, code: int) -> None:
    """Bad input exits 2 with its one line; anything else exits 1 with its trace in the log."""
    def fail(piece: Piece, say: object) -> None:
        raise raised

    monkeypatch.setattr(commands, "make_data", fail)
    got, message = run_in_process(data_piece(tmp_path), RunContext(cwd=".", echo=True))
    log = (tmp_path / "d" / "data.log").read_text()
    assert got == code
    if isinstance(raised, StudyError):
        assert message == raised.one_line() and f"error: {message}" in log
    else:
        assert message == "OSError: disk full" and "Traceback" in log
    assert capsys.readouterr().out.startswith("# data k\n")


def test_an_in_process_piece_shows_its_lines_only_when_echoed(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
        capsys: pytest.CaptureFixture[str]) -> None:
    monkeypatch.setattr(commands, "make_data", lambda piece, say: say("2 datasets checked"))
    assert run_in_process(data_piece(tmp_path), RunContext(cwd=".")) == (0, "")
    assert capsys.readouterr().out == ""
    assert run_in_process(data_piece(tmp_path), RunContext(cwd=".", echo=True)) == (0, "")
    assert capsys.readouterr().out == "# data k\n2 datasets checked\n"
    assert (tmp_path / "d" / "data.log").read_text().count("2 datasets checked") == 2


def fake_geodt(tmp_path: Path, main: str) -> RunContext:
    """A context whose commands run a stand-in `geodt` package (first on PYTHONPATH) whose
    `__main__` is `main`."""
    fake = tmp_path / "fake" / "geodt"
    fake.mkdir(parents=True)
    (fake / "__init__.py").write_text("")
    (fake / "__main__.py").write_text(main)
    return RunContext(cwd=str(tmp_path), env={"PYTHONPATH": str(tmp_path / "fake")})


def test_a_command_holds_its_pieces_lock_itself(tmp_path: Path) -> None:
    """The command inherits the lock's descriptor, so the piece stays locked while it runs even
    when its launcher is gone: the stand-in reports whether the descriptor it is given is open
    on the lock file."""
    ctx = fake_geodt(tmp_path, "import os, sys\n"
                     "fd, path = int(sys.argv[1]), sys.argv[2]\n"
                     "try:\n"
                     "    held = os.fstat(fd).st_ino == os.stat(path).st_ino\n"
                     "except OSError:\n"
                     "    held = False\n"
                     "print('held' if held else 'not held')\n"
                     "sys.exit(0 if held else 3)\n")
    lock_path, log = tmp_path / ".p.lock", tmp_path / "p.log"
    with lock_path.open("ab") as lock:
        code, _ = run_command([str(lock.fileno()), str(lock_path)], log, lock, ctx)
    assert log.read_text().splitlines()[-1] == "held" and code == 0


def test_a_failure_without_an_error_line_reports_its_own_last_line(tmp_path: Path) -> None:
    """Not an error line an earlier attempt left in the same log."""
    ctx = fake_geodt(tmp_path, "import sys\nprint('step 5')\nprint('boom')\nsys.exit(1)\n")
    log = tmp_path / "p.log"
    log.write_text("error: an earlier attempt's\n")
    with (tmp_path / ".p.lock").open("ab") as lock:
        assert run_command(["x"], log, lock, ctx) == (1, "boom")
