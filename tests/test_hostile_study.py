"""Studies under hostile use: outputs replaced by same-size bytes, pieces made again under the
pieces that read them, old records, absurd sizes, `args` the study sets itself or the command
lacks, study files that are not files, names too long for the file system, and a symlink
swapped in between planning and a forced redo.

Most tests run the study with the commands of train, eval, sweep and report replaced by small
writers of their files (`fake_commands`), so that what is checked is the records, not the
models; the data piece runs as it is, on two tiny real datasets.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import typing
from pathlib import Path

import pytest
import typer.main
import yaml
from typer.testing import CliRunner

from geodt.cli import app
from geodt.collect.random_policy import record_random_episodes
from geodt.dataset import io
from geodt.dataset.manifest import entry_for_file, upsert_entry
from geodt.study.commands import RunContext
from geodt.study.kinds import KINDS
from geodt.study.piece import DONE, STALE
from geodt.study.pieces import clear, execute
from geodt.study.plan import make_plan, planned_pieces
from geodt.study.records import read_json
from geodt.study.spec import (
    EVAL_ARGS,
    EVAL_SET,
    MAX_EPISODES,
    MAX_PIECES,
    MAX_SEEDS,
    MAX_SWEEP_POINTS,
    StudyError,
    load_study,
    parse_study,
)
from tests.conftest import cli_error, one_error_line

REPO = Path(__file__).resolve().parent.parent
RUN = "ball/geodt/seed=0"
COMMANDS = ("train", "eval", "sweep", "report")


@pytest.fixture(scope="module")
def episodes() -> dict[str, object]:
    """Two random-policy episodes of Ball Run and of Ball Circle."""
    return {"ball-run": record_random_episodes("SafetyBallRun-v0", 2, seed=2),
            "ball-circle": record_random_episodes("SafetyBallCircle-v0", 2, seed=1)}


@pytest.fixture
def study(tmp_path: Path, episodes: dict, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A study of the two datasets (given, nothing to collect): one tiny GeoDT with seeds 0 and
    1, its evaluation, a budget sweep and the report."""
    data = tmp_path / "data"
    data.mkdir()
    monkeypatch.setenv("GEODT_DATA", str(data))
    manifest = tmp_path / "ball.yaml"
    for dataset_id, trajectories in episodes.items():
        io.write(data / f"{dataset_id}.hdf5", trajectories)
        upsert_entry(manifest, entry_for_file(data / f"{dataset_id}.hdf5", dataset_id))
    raw = yaml.safe_load(manifest.read_text())
    manifest.write_text(yaml.safe_dump({**raw, "prompt": {"length": 3}}, sort_keys=False))
    return write_study(tmp_path, BASE, {
        "name": "tiny", "out": str(tmp_path / "runs"), "data_root": str(data),
        "datasets": {"ball": {"manifest": str(manifest)}},
        "defaults": ["model.embed_dim=16", "model.n_layers=1", "model.n_heads=2",
                     "model.context=4"],
        "scale": ["train.steps=20", "train.batch_size=8"],
        "methods": {"geodt": {"model": "geodt"}}, "seeds": [0, 1],
        "evaluation": {"episodes": 1, "seeds": [0], "envs": 1,
                       "sweep": {"costs": "0:10:2", "episodes": 1, "envs": 1}}})


BASE = "base.yaml"  # the study as the fixture wrote it, beside the one under test


def write_study(folder: Path, *names_and_raw: object) -> Path:
    """Write `raw` as `tiny.yaml` (and under the other names given first); returns its path."""
    *names, raw = names_and_raw
    for name in (*names, "tiny.yaml"):
        (folder / str(name)).write_text(yaml.safe_dump(raw, sort_keys=False))
    return folder / "tiny.yaml"


def changed(path: Path, **sections: object) -> Path:
    """The fixture's study with some top-level sections replaced, written over `path`."""
    return write_study(path.parent, {**yaml.safe_load((path.parent / BASE).read_text()),
                                     **sections})


def plan_of(path: Path):
    return make_plan(parse_study(yaml.safe_load(path.read_text()), path))


def states(path: Path) -> dict[str, tuple[str, str]]:
    return {p.id: (p.state, p.note) for p in plan_of(path).pieces}


CALLS: list[str] = []  # the pieces `fake_run` ran, in order


def fake_run(piece, args: list[str], ctx: RunContext, lock) -> tuple[int, str]:
    """What each command writes, as bytes that depend on the piece alone (so a piece made again
    writes the same bytes); the piece's id is appended to CALLS."""
    folder = piece.records.folder
    folder.mkdir(parents=True, exist_ok=True)
    if piece.kind == "train":
        (folder / "config.yaml").write_text(yaml.safe_dump(piece.config["run"], sort_keys=False))
        for name in ("best.pt", "last.pt"):
            (folder / name).write_bytes(f"{name} of {piece.key}".encode())
    else:
        name = {"eval": "eval.json", "sweep": "sweep.json", "report": "report.md"}[piece.kind]
        (folder / name).write_text(json.dumps({"piece": piece.id}))
    CALLS.append(piece.id)
    return 0, ""


@pytest.fixture
def fake_commands(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """The commands of train, eval, sweep and report replaced by `fake_run`; returns the ids of
    the pieces it ran, in order."""
    CALLS.clear()
    for kind in COMMANDS:
        monkeypatch.setitem(KINDS, kind, dataclasses.replace(KINDS[kind], run=fake_run))
    return CALLS


def run(*args: object):
    return CliRunner().invoke(app, ["study", *map(str, args)])


def made(path: Path, calls: list[str]) -> list[str]:
    """Run the study to the end; every piece done; the pieces it ran, which are then forgotten."""
    result = run("run", path)
    assert result.exit_code == 0, result.output
    assert all(state == DONE for state, _ in states(path).values())
    ran = list(calls)
    calls.clear()
    return ran


def downstream(run_key: str = RUN) -> set[str]:
    return {f"eval {run_key}", f"sweep {run_key}", "report report"}


# --- outputs are checked by content, and a change reaches every piece after it ------------------


@pytest.mark.parametrize("replacement", ["garbage", "another seed"])
def test_a_same_size_output_is_stale_and_so_is_every_piece_after_it(
        study: Path, fake_commands: list[str], replacement: str) -> None:
    made(study, fake_commands)
    best = study.parent / "runs" / RUN / "best.pt"
    other = study.parent / "runs" / "ball/geodt/seed=1" / "best.pt"
    new = b"x" * best.stat().st_size if replacement == "garbage" else other.read_bytes()
    assert len(new) == best.stat().st_size and new != best.read_bytes()
    best.write_bytes(new)
    found = states(study)
    assert found[f"train {RUN}"] == (STALE, "its outputs changed since it was made")
    assert {k for k, (state, _) in found.items() if state == STALE} == {f"train {RUN}",
                                                                        *downstream()}
    assert found[f"eval {RUN}"][1] == f"made from train {RUN}, which is not done now"
    assert found["train ball/geodt/seed=1"][0] == DONE
    status = run("status", study)
    assert status.exit_code == 0 and "4 done, 0 running, 0 missing, 4 stale" in status.output
    one_error_line(run("run", study), f"train {RUN}", "its outputs changed",
                   "(and 3 more stale piece(s))")
    forced = run("run", study, "--force")
    assert forced.exit_code == 0, forced.output
    assert f"redo (--force) train {RUN} (its outputs changed since it was made)" in forced.output
    assert sorted(fake_commands) == sorted([f"train {RUN}", *downstream()])
    assert all(state == DONE for state, _ in states(study).values())


def test_a_piece_made_stale_while_the_study_runs_stops_it(study: Path,
                                                          fake_commands: list[str],
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    """A run's checkpoint changed while its evaluation runs (another process, say): the next
    round's plan finds the run stale and the study stops there, naming it."""
    def eval_and_change_the_run(piece, args: list[str], ctx: RunContext, lock) -> tuple[int, str]:
        best = study.parent / "runs" / RUN / "best.pt"
        if piece.key == RUN:
            best.write_bytes(b"y" * best.stat().st_size)
        return fake_run(piece, args, ctx, lock)

    monkeypatch.setitem(KINDS, "eval", dataclasses.replace(KINDS["eval"],
                                                           run=eval_and_change_the_run))
    one_error_line(run("run", study), f"train {RUN}", "its outputs changed")
    assert "report report" not in fake_commands


def test_a_piece_made_again_makes_the_pieces_after_it_stale(study: Path,
                                                            fake_commands: list[str]) -> None:
    """An evaluation made again (the same bytes, even) is another input of the report: the
    report is stale, and `study status` says so."""
    made(study, fake_commands)
    piece = plan_of(study).piece(f"eval {RUN}")
    before = (piece.records.folder / "eval.json").read_bytes()
    clear(piece)
    result = execute(piece, RunContext(cwd=os.getcwd()))
    assert result.ok and not result.skipped, result
    assert (piece.records.folder / "eval.json").read_bytes() == before
    found = states(study)
    assert {k for k, (state, _) in found.items() if state == STALE} == {"report report"}
    assert found["report report"][1] == \
        f"made from eval {RUN} as it was before it was made again or changed"
    assert "1 stale" in run("status", study).output
    forced = run("run", study, "--force")
    assert forced.exit_code == 0, forced.output
    assert fake_commands == [f"eval {RUN}", "report report"]  # eval by hand, then the report


def test_a_changed_evaluation_is_made_again_with_the_report(study: Path,
                                                            fake_commands: list[str]) -> None:
    made(study, fake_commands)
    result = study.parent / "runs" / RUN / "eval" / "eval.json"
    result.write_text(result.read_text().replace("eval", "EVAL"))
    assert {k for k, (state, _) in states(study).items() if state == STALE} == \
        {f"eval {RUN}", "report report"}
    forced = run("run", study, "--force")
    assert forced.exit_code == 0, forced.output
    assert fake_commands == [f"eval {RUN}", "report report"]
    marker = read_json(study.parent / "runs" / "report" / "report.done.json")
    eval_marker = read_json(result.parent / "eval.done.json")
    assert marker["made_from"][f"eval {RUN}"] == plan_of(study).piece("report report") \
        .made_from[f"eval {RUN}"]
    assert eval_marker["sha256"] == {str(result): hashlib.sha256(result.read_bytes()).hexdigest()}


def test_a_dependency_no_longer_done_makes_the_pieces_after_it_stale(
        study: Path, fake_commands: list[str]) -> None:
    made(study, fake_commands)
    (study.parent / "runs" / "manifests" / "ball.done.json").unlink()
    found = states(study)
    assert found["data ball"][0] == "missing"
    assert found[f"train {RUN}"] == (STALE, "made from data ball, which is not done now")
    assert sum(state == STALE for state, _ in found.values()) == 7  # 2 runs, 2 evals, 2 sweeps
    one_error_line(run("run", study), "train ball/geodt/seed=0", "data ball")


def test_old_markers_without_content_hashes_are_stale(study: Path,
                                                      fake_commands: list[str]) -> None:
    """A done marker of an earlier version (sizes only) is stale: `--force` makes it again."""
    made(study, fake_commands)
    for marker in (study.parent / "runs").rglob("*.done.json"):
        record = json.loads(marker.read_text())
        del record["sha256"], record["made_from"]
        marker.write_text(json.dumps(record))
    found = states(study)
    assert {note for _, note in found.values()} == \
        {"recorded without its outputs' content hashes (an earlier version)"}
    assert run("run", study).exit_code == 2
    assert run("run", study, "--force").exit_code == 0
    assert all(state == DONE for state, _ in states(study).values())


# --- bounds -------------------------------------------------------------------------------------


@pytest.mark.parametrize("change, fragments", [
    ({"evaluation": {"episodes": 10**21}},
     ["evaluation.episodes", f"about 10^21 episodes; expected at most {MAX_EPISODES}"]),
    ({"evaluation": {"sweep": {"costs": "0:10:2", "episodes": MAX_EPISODES + 1}}},
     ["evaluation.sweep.episodes", "expected at most"]),
    ({"evaluation": {"sweep": {"costs": "0:40:100000000"}}},
     ["evaluation.sweep.costs", f"100000000 budgets (N); expected at most {MAX_SWEEP_POINTS}"]),
    ({"seeds": list(range(MAX_SEEDS + 1))}, ["seeds", f"{MAX_SEEDS + 1} seeds; expected at most"]),
    ({"evaluation": {"seeds": list(range(MAX_SEEDS + 1))}}, ["evaluation.seeds", "at most"]),
    ({"methods": {"geodt": {"model": "geodt", "seeds": list(range(MAX_SEEDS + 1))}}},
     ["methods.geodt.seeds", "at most"]),
    ({"references": {"methods": ["geodt"], "seeds": list(range(MAX_SEEDS + 1))}},
     ["references.seeds", "at most"]),
    ({"seeds": [2**40]}, ["seeds", "expected seeds in 0..4294967295"]),
    ({"evaluation": {"seeds": [10**300]}}, ["evaluation.seeds", "in 0..4294967295"]),
    ({"datasets": {"ball": {"manifest": "x", "collect": {"steps": 10**23}}}},
     ["datasets.ball.collect.steps", "about 10^23 env steps a run; expected at most"]),
    # a collection's runs: collect/config.py's bound, through the collector's own checks
    ({"datasets": {"ball": {"manifest": "x", "collect": {"seeds": 10**6}}}},
     ["datasets.ball.collect.seeds", "--seeds 1000000"]),
])
def test_sizes_past_their_bounds_are_one_line_when_the_file_is_read(
        study: Path, change: dict, fragments: list[str]) -> None:
    path = changed(study, **change)
    with pytest.raises(StudyError):
        load_study(path)
    cli_error(["study", "status", path], "tiny.yaml", *fragments)


def test_train_steps_past_training_s_bound_are_one_line(study: Path) -> None:
    """`train.steps` is bounded by training's own bound, checked as the plan resolves a run."""
    path = changed(study, scale=[f"train.steps={10**23}", "train.batch_size=8"])
    cli_error(["study", "run", path, "--dry-run"], "tiny.yaml", "scale", "train.steps",
              "expected <=")
    path = changed(study, methods={"geodt": {"model": "geodt",
                                             "overrides": [f"train.steps={10**23}"]}})
    cli_error(["study", "status", path], "tiny.yaml", "methods.geodt", "train.steps")


def refused_key(path: Path) -> str | None:
    """The key of the StudyError the study at `path` is refused with."""
    with pytest.raises(StudyError) as caught:
        make_plan(load_study(path))
    return caught.value.key


def test_a_plan_past_its_bound_is_refused_before_any_piece_is_built(study: Path) -> None:
    methods = {f"m{i}": {"model": "geodt"} for i in range(6)}
    path = changed(study, methods=methods, seeds=list(range(MAX_SEEDS)))
    cli_error(["study", "status", path], "tiny.yaml", "methods", "the plan would hold 18002 "
              "pieces (6000 multi-task and 0 single-task runs", f"at most {MAX_PIECES}")
    assert refused_key(path) == "methods"
    methods = {name: {"model": "geodt"} for name in ("a", "b", "c")}
    references = changed(study, methods=methods, references={
        "methods": list(methods), "seeds": list(range(MAX_SEEDS))})
    cli_error(["study", "status", references], "references", "6 multi-task and 6000 "
              "single-task runs")
    assert refused_key(references) == "references"  # the larger part is named


def test_the_planned_count_is_the_plan_s(study: Path, tmp_path: Path) -> None:
    """`planned_pieces` (the bound's count, made before any piece is built) counts what the
    plan then holds, for this study and the shipped ones."""
    from geodt.study.plan import _read_family

    for path, raw in [(study, yaml.safe_load(study.read_text()))] + [
            (REPO / "studies" / f"{name}.yaml",
             {**yaml.safe_load((REPO / "studies" / f"{name}.yaml").read_text()),
              "out": str(tmp_path / name), "data_root": str(tmp_path / "data")})
            for name in ("demo", "car", "paper", "car-decisive", "car-two-task", "car-long")]:
        parsed = parse_study(raw, path)
        entries = [_read_family(parsed, family)[2] for family in parsed.families]
        assert planned_pieces(parsed, entries)[0] == len(make_plan(parsed).pieces), path


# --- messages ------------------------------------------------------------------------------------


def test_an_out_or_data_root_that_is_a_file_is_one_line(study: Path) -> None:
    afile = study.parent / "afile"
    afile.write_text("keep\n")
    for key in ("out", "data_root"):
        path = changed(study, **{key: str(afile)})
        cli_error(["study", "run", path], f"tiny.yaml: {key}: ", "is a file; expected a folder")
        nested = changed(study, **{key: str(afile / "inside")})
        cli_error(["study", "status", nested], f"tiny.yaml: {key}: ", f"{afile} is a file")
    assert afile.read_text() == "keep\n"


def test_a_file_where_a_piece_s_folder_would_be_is_one_line_at_plan_time(study: Path) -> None:
    (study.parent / "runs").mkdir()
    (study.parent / "runs" / "manifests").write_text("keep\n")
    cli_error(["study", "run", study, "--dry-run"], "tiny.yaml", "data ball",
              "manifests is a file; expected a folder")
    assert (study.parent / "runs" / "manifests").read_text() == "keep\n"


def test_names_too_long_for_the_file_system_are_one_line(study: Path) -> None:
    long = "a" * 300
    cli_error(["study", "run", study.parent / f"{long}.yaml", "--dry-run"],
              "a name in this path is longer than the file system allows")
    result = CliRunner().invoke(app, ["study", "run", str(changed(study, name=long)),
                                      "--dry-run"])
    one_error_line(result, "tiny.yaml: name: 'aaaa", "...'; a name is")
    assert len(result.stderr) < 300  # the name is shown clipped
    path = changed(study, out=str(study.parent / long))
    cli_error(["study", "run", path, "--dry-run"], "tiny.yaml", "out", "is 300 bytes")
    deep = study.parent.joinpath(*["d" * 200] * 21)
    cli_error(["study", "status", changed(study, out=str(deep))], "out", "the path is")
    deep = deep.parent  # `out` fits, a piece's records do not
    cli_error(["study", "status", changed(study, out=str(deep))], "tiny.yaml: data ball: its "
              "records: the path is")


def test_a_study_file_that_is_not_a_file_says_what_it_is(study: Path) -> None:
    folder = study.parent
    (folder / "dir.yaml").mkdir()
    os.mkfifo(folder / "fifo.yaml")
    (folder / "loop.yaml").symlink_to(folder / "loop.yaml")
    cases = {"dir.yaml": "a folder; expected a study file",
             "fifo.yaml": "not a regular file (a FIFO, socket or device)",
             "loop.yaml": "a symlink loop", "none.yaml": "no such study file"}
    for name, reason in cases.items():
        for command in ("status", "run"):
            cli_error(["study", command, folder / name], f"{name}: {reason}")


@pytest.mark.parametrize("where, args, fragments", [
    ("evaluation", ["--out", "x"], ["evaluation.args[0]", "'--out': the study sets it itself"]),
    ("evaluation", ["--episodes=3"], ["evaluation.args[0]", "from `episodes`"]),
    ("sweep", ["--seed", "4"], ["evaluation.sweep.args[0]", "'--seed': the study sets it"]),
    ("evaluation", ["--bogus"], ["evaluation.args[0]", "'--bogus': an option; expected",
                                 "--env-workers"]),
    ("evaluation", ["--help"], ["evaluation.args[0]", "'--help': an option"]),
    ("evaluation", ["--env-workers"], ["evaluation.args[0]", "expected a value after it"]),
    ("evaluation", ["--env-workers", "two"], ["evaluation.args[1]", "'two': expected an integer"]),
    ("evaluation", ["--task", "a", "b"], ["evaluation.args[2]", "a value without its option"]),
    ("sweep", ["--target", "1,2"], ["evaluation.sweep.args[0]", "excludes a sweep"]),
])
def test_eval_args_are_checked_when_the_file_is_read(study: Path, where: str, args: list[str],
                                                     fragments: list[str]) -> None:
    raw = yaml.safe_load(study.read_text())
    section = raw["evaluation"]["sweep"] if where == "sweep" else raw["evaluation"]
    section["args"] = args
    cli_error(["study", "run", write_study(study.parent, raw), "--dry-run"], "tiny.yaml",
              *fragments)
    assert not (study.parent / "runs").exists()


def test_eval_args_a_study_may_add_reach_the_command(study: Path) -> None:
    evaluation = {**yaml.safe_load(study.read_text())["evaluation"],
                  "args": ["--env-workers", "2", "--task=ball-run", "--target", "100,5"]}
    piece = plan_of(changed(study, evaluation=evaluation)).piece(f"eval {RUN}")
    assert piece.args[-5:] == ["--env-workers", "2", "--task=ball-run", "--target", "100,5"]
    cli_error(["study", "status", changed(study, evaluation={**evaluation,
                                                             "target_costs": [5]})],
              "evaluation.args[3]", "--target: a (return, cost) pair excludes target_costs")


def test_the_options_a_study_may_add_or_sets_are_the_eval_command_s() -> None:
    """EVAL_ARGS and EVAL_SET are every option of `geodt eval`, each with its value's type."""
    command = typer.main.get_command(app).get_command(None, "eval")
    options = {opt: param for param in command.params for opt in param.opts
               if opt.startswith("--")}
    assert set(options) - {"--help"} == set(EVAL_ARGS) | set(EVAL_SET)
    assert not set(EVAL_ARGS) & set(EVAL_SET)
    for option, kind in EVAL_ARGS.items():
        param = options[option]
        annotation = param.type_descriptor.annotation
        value = typing.get_args(annotation)[0] if param.multiple else annotation
        assert not param.is_flag and (str if value is Path else value) is kind, option


@pytest.mark.parametrize("jobs, seen_by_each", [("1", (None, True)), ("2", (2, False))])
def test_pieces_side_by_side_share_the_cores_and_one_alone_is_echoed(
        study: Path, fake_commands: list[str], monkeypatch: pytest.MonkeyPatch, jobs: str,
        seen_by_each: tuple[int | None, bool]) -> None:
    """`--jobs 2` on 4 cores: each command gets 2 BLAS/torch threads and its output goes to its
    log only; one piece at a time runs with the threads it chooses, its output shown."""
    seen: list[tuple[int | None, bool]] = []

    def recording(piece, args: list[str], ctx: RunContext, lock) -> tuple[int, str]:
        seen.append((ctx.threads, ctx.echo))
        return fake_run(piece, args, ctx, lock)

    monkeypatch.setitem(KINDS, "train", dataclasses.replace(KINDS["train"], run=recording))
    monkeypatch.setattr("geodt.study.launch.usable_cores", lambda: 4)
    result = run("run", study, "--jobs", jobs)
    assert result.exit_code == 0, result.output
    assert seen == [seen_by_each] * 2  # the two training seeds
    assert (f"=== make train {RUN}" in result.output) == (jobs == "1")  # a heading when echoed


def test_a_command_that_writes_no_result_fails_its_piece(study: Path, fake_commands: list[str],
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    def writes_nothing(piece, args, ctx, lock):
        return 0, ""

    monkeypatch.setitem(KINDS, "eval", dataclasses.replace(KINDS["eval"], run=writes_nothing))
    result = run("run", study)
    assert result.exit_code == 1, result.output
    assert f"FAILED eval {RUN}: exit 2" in result.stderr
    assert "the command exited 0 but wrote no eval.json" in result.stderr
    assert states(study)[f"eval {RUN}"][0] != DONE


# --- a forced redo resolves its folder again ----------------------------------------------------


def test_a_symlink_swapped_in_after_planning_is_refused_when_cleared(
        study: Path, fake_commands: list[str], tmp_path: Path) -> None:
    made(study, fake_commands)
    best = study.parent / "runs" / RUN / "best.pt"
    best.write_bytes(b"x" * best.stat().st_size)
    piece = plan_of(study).piece(f"train {RUN}")
    assert piece.state == STALE
    outside = tmp_path / "outside"
    (outside / "geodt" / "seed=0").mkdir(parents=True)
    (outside / "geodt" / "seed=0" / "important.yaml").write_text("keep\n")
    family = study.parent / "runs" / "ball"
    family.rename(tmp_path / "moved")
    family.symlink_to(outside, target_is_directory=True)
    with pytest.raises(StudyError, match="outside the study's folders"):
        clear(piece)
    result = execute(piece, RunContext(cwd=os.getcwd()))
    assert not result.ok and "outside the study's folders" in result.message
    assert sorted(p.name for p in (outside / "geodt" / "seed=0").iterdir()) == \
        ["important.yaml"]
    assert fake_commands == []


def test_a_command_killed_by_a_signal_fails_its_piece(study: Path, fake_commands: list[str],
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    """A negative exit status (the command died of a signal, as `subprocess` reports it) is a
    failure: no done marker, and the attempt records the status."""
    def killed(piece, args, ctx, lock) -> tuple[int, str]:
        fake_run(piece, args, ctx, lock)
        return -9, "killed by SIGKILL"

    monkeypatch.setitem(KINDS, "train", dataclasses.replace(KINDS["train"], run=killed))
    piece = plan_of(study).piece(f"train {RUN}")
    piece.records.folder.mkdir(parents=True, exist_ok=True)
    result = execute(piece, RunContext(cwd=os.getcwd()))
    assert not result.ok and result.exit == -9
    assert not piece.records.done.exists()
    assert read_json(piece.records.attempt)["exit"] == -9


def test_a_forced_redo_clears_a_stale_piece_but_keeps_its_lock_and_log(
        study: Path, fake_commands: list[str]) -> None:
    made(study, fake_commands)
    piece = plan_of(study).piece(f"train {RUN}")
    folder = piece.records.folder
    (folder / "best.pt").write_bytes(b"x" * (folder / "best.pt").stat().st_size)
    (folder / "left-over.txt").write_text("from the attempt before\n")
    piece.records.log.write_text("the first attempt's output\n")
    assert plan_of(study).piece(f"train {RUN}").state == STALE
    forced = run("run", study, "--force")
    assert forced.exit_code == 0, forced.output
    assert not (folder / "left-over.txt").exists()
    assert piece.records.lock.exists()
    assert piece.records.log.read_text().startswith("the first attempt's output\n")
    assert (folder / "best.pt").read_bytes() == f"best.pt of {piece.key}".encode()


@pytest.mark.parametrize("damage", ["{not json", "[1, 2]", "[" * 100_000])
def test_a_damaged_done_marker_counts_as_none(study: Path, fake_commands: list[str],
                                              damage: str) -> None:
    """Records are written atomically, so an unreadable one was damaged by someone else: the
    piece is not done, the report after it is stale, and a forced run makes both again."""
    made(study, fake_commands)
    piece = plan_of(study).piece(f"eval {RUN}")
    piece.records.done.write_text(damage)
    assert read_json(piece.records.done) is None
    assert states(study)[f"eval {RUN}"][0] == "missing"
    assert states(study)["report report"][0] == STALE
    again = run("run", study, "--force")
    assert again.exit_code == 0, again.output
    assert fake_commands[0] == f"eval {RUN}"
