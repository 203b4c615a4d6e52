"""The study launcher's and status's small parts, each alone: what a run counts as made and
failed, the lines that announce and end a piece, the GPUs a training task asks for, and the rates
the time left is estimated from."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import pytest

from geodt.study.kinds import KINDS
from geodt.study.launch import StudyRun, outcome, train_gpus
from geodt.study.piece import DONE
from geodt.study.pieces import PieceResult
from geodt.study.records import RecordPaths
from geodt.study.status import BUILT_IN_RATES, study_rates

MADE = PieceResult("eval a", True, seconds=12.4)
WAITED = PieceResult("eval b", True, skipped=True)
FAILED = PieceResult("train c", False, exit=2, message="bad input", log="c/train.log")


def test_a_run_counts_what_it_made_and_what_failed() -> None:
    run = StudyRun(plan=None, results=[MADE, WAITED, FAILED])  # type: ignore[arg-type]
    assert run.made == [MADE] and run.failed == [FAILED]


def test_each_way_a_piece_ends_has_its_line() -> None:
    assert outcome(MADE) == "done eval a (12 s)"
    assert outcome(WAITED) == "done eval b (made by another process)"
    assert outcome(FAILED) == "FAILED train c: exit 2: bad input (log c/train.log)"


def test_a_training_task_asks_for_the_gpus_set_or_found() -> None:
    no_gpu = SimpleNamespace(cluster_resources=lambda: {"CPU": 2.0})
    gpu = SimpleNamespace(cluster_resources=lambda: {"CPU": 2.0, "GPU": 1.0})
    assert (train_gpus(0.5, no_gpu), train_gpus(2, gpu)) == (0.5, 2.0)
    assert train_gpus("auto", gpu) == 1.0


def eval_piece(folder: Path, state: str, **records: dict) -> SimpleNamespace:
    """An eval piece of 60 episodes with its records in `folder`: each of `records` (`done`,
    `attempt`) written as that JSON."""
    paths = RecordPaths(folder, "eval")
    paths.folder.mkdir()
    for name, content in records.items():
        getattr(paths, name).write_text(json.dumps(content))
    return SimpleNamespace(kind="eval", state=state, records=paths, units=60)


def test_rates_come_from_pieces_done_in_one_attempt_summed_over_them(tmp_path: Path) -> None:
    """Two evaluations of 30 episodes in 10 and 20 s past the start-up: 60 / 30 = 2 episodes a
    second. A resumed piece (its seconds are its last attempt's) and one of 0 s are left out."""
    overhead = KINDS["eval"].overhead
    markers = {"a": {"seconds": overhead + 10, "units": 30},
               "b": {"seconds": overhead + 20, "units": 30},
               "resumed": {"seconds": overhead + 1, "units": 1000, "attempts": 2},
               "instant": {"seconds": 0, "units": 1000}}
    pieces = [eval_piece(tmp_path / name, DONE, done=marker) for name, marker in markers.items()]
    rates, measured = study_rates(SimpleNamespace(pieces=pieces))  # type: ignore[arg-type]
    assert measured == ["eval"] and rates["eval"] == pytest.approx(2.0)
    assert rates["train"] == BUILT_IN_RATES["train"]


def test_durations_change_unit_at_90_s_and_at_90_min() -> None:
    from geodt.study.status import duration

    assert [duration(s) for s in (None, 42.0, 89.4, 90.0, 5399.0, 5400.0)] == [
        "-", "42 s", "89 s", "1.5 min", "90.0 min", "1.5 h"]


def _row(kind: str, left: float | None) -> SimpleNamespace:
    return SimpleNamespace(piece=SimpleNamespace(kind=kind), left=left)


def test_the_summary_says_where_its_rates_come_from_and_what_it_cannot_estimate() -> None:
    from geodt.study.status import Status, summary_line

    counts = {"done": 2, "running": 0, "missing": 2, "stale": 0}
    rows = [_row("train", 0.0), _row("eval", 120.0), _row("report", 30.0)]
    line = summary_line(Status(rows, counts, 150.0, ["eval", "report"]))  # type: ignore[arg-type]
    assert line == ("2 done, 0 running, 2 missing, 0 stale; about 2.5 min left, one piece at a "
                    "time (rates of the pieces done)")
    assert summary_line(Status(rows, counts, 150.0, ["eval"])).endswith(  # type: ignore[arg-type]
        "(rates of the pieces done, built-in ones for the other kinds)")
    assert summary_line(Status(rows, counts, 150.0, [])).endswith(  # type: ignore[arg-type]
        "(built-in rates)")
    fetch = Status([_row("fetch", None)], counts, 0.0, [], unknown=1)  # type: ignore[list-item]
    assert summary_line(fetch) == ("2 done, 0 running, 2 missing, 0 stale; about 0 s left, and 1 "
                                   "download(s), one piece at a time (built-in rates)")
    assert summary_line(Status([], {"done": 4}, 0.0, [])) == "4 done; nothing left to make"


def test_a_running_piece_has_its_elapsed_time_and_what_is_left_of_its_estimate(
        tmp_path: Path) -> None:
    from geodt.study.piece import MISSING, RUNNING
    from geodt.study.status import estimate, study_status

    made = eval_piece(tmp_path / "made", DONE, done={"seconds": 5.0, "units": 60, "attempts": 2})
    pieces = [eval_piece(tmp_path / "late", RUNNING, attempt={"started": 0.0}),
              eval_piece(tmp_path / "early", RUNNING, attempt={"started": 990.0}),
              eval_piece(tmp_path / "waiting", MISSING),
              SimpleNamespace(kind="fetch", state=MISSING, units=1,
                              records=RecordPaths(tmp_path, "f")),
              made]
    plan = SimpleNamespace(pieces=pieces, counts=lambda: {"running": 2, "missing": 2})
    status = study_status(plan, now=1000.0)  # type: ignore[arg-type]
    expected = estimate(pieces[0], BUILT_IN_RATES)  # type: ignore[arg-type]
    assert expected is not None and expected > 10
    assert [(r.seconds, r.left) for r in status.rows[:3]] == [
        (1000.0, 0.0), (10.0, pytest.approx(expected - 10)), (None, pytest.approx(expected))]
    assert status.rows[3].left is None and status.unknown == 1
    assert (status.rows[4].seconds, status.rows[4].left) == (5.0, 0.0)  # done: nothing left
    assert status.left == pytest.approx(2 * expected - 10)
