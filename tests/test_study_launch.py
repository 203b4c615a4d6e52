"""The study launcher's and status's small parts, each alone: what a run counts as made and
failed, the lines that announce and end a piece, the GPUs a training task asks for, the rates
the time left is estimated from, and the scheduler that keeps the slots full."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import pytest

import geodt.study.commands as commands
import geodt.study.launch as launch
from geodt.study.commands import RunContext
from geodt.study.kinds import KINDS
from geodt.study.launch import StudyRun, outcome, train_gpus
from geodt.study.piece import DONE
from geodt.study.pieces import PieceResult
from geodt.study.records import RecordPaths
from geodt.study.spec import StudyError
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


# --- scheduling: slots refilled as pieces end ----------------------------------------------------


class Board:
    """A study's pieces (id -> dependencies) and which of them have ended well: a stand-in for
    the plan, which `make_plan` builds again from it each time pieces end."""

    def __init__(self, deps: dict[str, list[str]], seconds: dict[str, float],
                 fails: tuple[str, ...] = (), stale_after: str = "") -> None:
        self.deps, self.seconds, self.fails = deps, seconds, fails
        self.stale_after = stale_after  # once it has ended, the plan finds a stale piece
        self.ended: set[str] = set()
        self.events: list[str] = []
        self.plans = 0

    def plan(self, study: object = None) -> SimpleNamespace:
        """The plan as it stands: every piece not ended whose dependencies have."""
        self.plans += 1
        ready = [SimpleNamespace(id=i, state="missing", note="") for i, d in self.deps.items()
                 if i not in self.ended and all(x in self.ended for x in d)]
        stale = [SimpleNamespace(id="eval x", note="its outputs changed",
                                 records=SimpleNamespace(folder=Path("runs/x")))] \
            if self.stale_after in self.ended else []
        return SimpleNamespace(study=None, ready=lambda force=False: ready,
                               stale=lambda: stale)

    def execute(self, piece: SimpleNamespace, ctx: object) -> PieceResult:
        """Run a piece: note its start and end, taking its seconds between."""
        self.events.append(f"start {piece.id}")
        time.sleep(self.seconds.get(piece.id, 0.0))
        self.events.append(f"end {piece.id}")
        if piece.id in self.fails:
            return PieceResult(piece.id, False, exit=1, message="broke")
        self.ended.add(piece.id)
        return PieceResult(piece.id, True)


def schedule(board: Board, monkeypatch: pytest.MonkeyPatch, jobs: int,
             lines: list[str] | None = None) -> StudyRun:
    """Run the board's pieces through the launcher's scheduler with `jobs` local slots."""
    monkeypatch.setattr(launch, "execute", board.execute)
    monkeypatch.setattr(launch, "make_plan", board.plan)
    run = StudyRun(plan=board.plan())  # type: ignore[arg-type]
    say = (lines.append if lines is not None else lambda line: None)
    launch._schedule(run, jobs, "local", False, RunContext(cwd=".", echo=jobs == 1), say)
    return run


def test_a_piece_starts_as_soon_as_its_dependency_ends_while_a_longer_one_runs(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """A short training's evaluation takes the slot it frees while a long training still runs
    (not after the long one, as when every ready piece had to end before planning again)."""
    board = Board({"train long": [], "train short": [], "eval short": ["train short"]},
                  {"train long": 1.0, "train short": 0.05, "eval short": 0.05})
    run = schedule(board, monkeypatch, jobs=2)
    assert board.events.index("start eval short") < board.events.index("end train long")
    assert board.events[:2] == ["start train long", "start train short"]
    assert [r.piece_id for r in run.results] == ["train short", "eval short", "train long"]
    assert board.plans == 1 + 3  # once before, then once each time a piece ended


def test_never_more_pieces_run_than_jobs_and_ready_ones_start_in_the_plans_order(
        monkeypatch: pytest.MonkeyPatch) -> None:
    board = Board({f"p{i}": [] for i in range(5)}, {f"p{i}": 0.05 for i in range(5)})
    schedule(board, monkeypatch, jobs=2)
    running, most = 0, 0
    for event in board.events:
        running += 1 if event.startswith("start") else -1
        most = max(most, running)
    assert most == 2
    assert [e for e in board.events if e.startswith("start")] == \
        [f"start p{i}" for i in range(5)]


def test_one_job_runs_each_piece_to_its_end_with_its_lines_around_it(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """... and plans again after each: b, ready once a has ended, comes before c in the plan."""
    board = Board({"a": [], "b": ["a"], "c": []}, {})
    lines: list[str] = []
    run = schedule(board, monkeypatch, jobs=1, lines=lines)
    assert board.events == ["start a", "end a", "start b", "end b", "start c", "end c"]
    assert lines == ["\n=== make a", "done a (0 s)", "\n=== make b", "done b (0 s)",
                     "\n=== make c", "done c (0 s)"]
    assert [r.piece_id for r in run.results] == ["a", "b", "c"]


def test_a_failed_piece_is_tried_once_its_dependents_wait_and_the_others_go_on(
        monkeypatch: pytest.MonkeyPatch) -> None:
    board = Board({"train a": [], "eval a": ["train a"], "train b": [], "eval b": ["train b"]},
                  {"train a": 0.05}, fails=("train a",))
    run = schedule(board, monkeypatch, jobs=2)
    assert [r.piece_id for r in run.failed] == ["train a"]
    assert sorted(r.piece_id for r in run.made) == ["eval b", "train b"]
    assert "start eval a" not in board.events and board.events.count("start train a") == 1


def test_a_local_launcher_has_as_many_slots_as_jobs(monkeypatch: pytest.MonkeyPatch) -> None:
    board = Board({}, {"a": 0.05, "b": 0.3})
    monkeypatch.setattr(launch, "execute", board.execute)
    launcher = launch.LocalLauncher(2)
    lines: list[str] = []
    try:
        assert (launcher.free(), launcher.busy()) == (2, 0)
        for name in "ab":
            launcher.start(SimpleNamespace(id=name, state="missing", note=""),
                           RunContext(cwd="."), lines.append)
        assert (launcher.free(), launcher.busy()) == (0, 2)
        assert [r.piece_id for r in launcher.wait(lines.append)] == ["a"]  # b runs on
        assert (launcher.free(), launcher.busy()) == (1, 1)
        assert [r.piece_id for r in launcher.wait(lines.append)] == ["b"]
        assert (launcher.free(), launcher.busy()) == (2, 0)
        assert lines == ["make a", "make b", "done a (0 s)", "done b (0 s)"]
    finally:
        launcher.close()


def test_a_piece_found_stale_when_planning_again_stops_the_study(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """A piece another process changed while this one ran is refused (without --force) as
    before the start: nothing more starts."""
    board = Board({"a": [], "b": ["a"]}, {}, stale_after="a")
    with pytest.raises(StudyError, match="eval x.*its outputs changed; pass --force"):
        schedule(board, monkeypatch, jobs=1)
    assert board.events == ["start a", "end a"]


def test_nothing_ready_starts_nothing(monkeypatch: pytest.MonkeyPatch) -> None:
    """With every piece done (or waiting on a failed one) no launcher is made: Ray would not
    start."""
    made: list[int] = []
    monkeypatch.setattr(launch, "LocalLauncher", lambda jobs: made.append(jobs))
    board = Board({}, {})
    assert schedule(board, monkeypatch, jobs=2).results == [] and made == []


def test_an_interrupt_starts_no_other_piece_and_stops_the_running_ones(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """With several pieces at once, an interrupt of the launcher (SIGINT or SIGTERM to its pid,
    which its commands do not get) starts no further piece and stops the commands still
    running."""
    board = Board({f"p{i}": [] for i in range(5)}, {f"p{i}": 1.0 for i in range(5)})
    stopped: list[bool] = []
    monkeypatch.setattr(launch, "stop_running", lambda: stopped.append(True))
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)  # Ctrl-C's own
    signal_it = threading.Timer(0.2, os.kill, args=(os.getpid(), signal.SIGINT))
    signal_it.start()  # lands in the main thread while p0 and p1 run
    try:
        with pytest.raises(KeyboardInterrupt):
            schedule(board, monkeypatch, jobs=2)
    finally:
        signal_it.join()
        signal.signal(signal.SIGINT, previous)
    assert stopped == [True]
    assert sorted(e for e in board.events if e.startswith("start")) == ["start p0", "start p1"]
    assert sorted(e for e in board.events if e.startswith("end")) == ["end p0", "end p1"]


def test_stop_running_stops_a_command_that_would_run_on() -> None:
    """What an interrupt calls: every live command is stopped as Ctrl-C would stop it."""
    child = subprocess.Popen([sys.executable, "-c", "import signal, time; "  # a geodt command's
                              "signal.signal(signal.SIGINT, signal.default_int_handler); "
                              "time.sleep(60)"])
    commands._LIVE.add(child)
    try:
        time.sleep(0.3)
        assert child.poll() is None  # running, and it would for 60 s unless stopped
        begin = time.monotonic()
        with pytest.MonkeyPatch.context() as patch:
            patch.setattr(commands, "INTERRUPT_GRACE_S", 0.2)
            commands.stop_running()
        assert child.poll() is not None and time.monotonic() - begin < 30
    finally:
        commands._LIVE.discard(child)
        if child.poll() is None:
            child.kill()
