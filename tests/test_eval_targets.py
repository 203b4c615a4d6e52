"""`geodt eval --target R,C`: (return, cost) pairs, per task or for all, and bad combinations."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from geodt.cli import app
from geodt.collect.random_policy import record_random_episodes
from geodt.dataset import io
from geodt.evaluate.rollout import Target
from geodt.evaluate.runner import (
    EvalInputError,
    TargetPair,
    evaluate,
    load_run,
    parse_target,
    plan_targets,
    target_label,
)
from geodt.train.trainer import train_with_overrides
from tests.conftest import cli_error, make_manifest, tiny_sections

RUN, CIRCLE = "SafetyCarRun-v0", "SafetyCarCircle-v0"


@pytest.fixture(scope="module")
def cdt_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A CDT trained for 2 steps on CarRun and CarCircle (2 episodes each)."""
    folder = tmp_path_factory.mktemp("targets")
    files = {}
    for env_id in (RUN, CIRCLE):
        files[env_id] = folder / f"{env_id}.hdf5"
        io.write(files[env_id], record_random_episodes(env_id, 2, seed=5))
    manifest = make_manifest(folder, files, **tiny_sections("cdt", steps=2))
    train_with_overrides(manifest, ["model.context=4"], folder / "run")
    return folder / "run"


def test_parse_target() -> None:
    assert parse_target("450,10") == TargetPair(Target(450.0, 10.0))
    assert parse_target(" SafetyCarRun-v0 = 575 , 20") == TargetPair(Target(575.0, 20.0), RUN)
    for bad in ("450", "450,10,2", "a,b", "=450,10", "450,-1", "inf,10", "450,nan"):
        with pytest.raises(EvalInputError, match="--target"):
            parse_target(bad)


@pytest.mark.parametrize("args, message", [
    (["--target", "450"], "--target: '450'; expected RETURN,COST or TASK=RETURN,COST"),
    (["--target", "450,-1"], "expected a finite return and a finite cost >= 0"),
    (["--target", "450,10", "--target-cost", "5"],
     "--target: a (return, cost) pair and --target-cost: choose one"),
    (["--target", "450,10", "--target-return", "500"], "and --target-return: choose one"),
    (["--target", "450,10", "--sweep-costs", "0:10:3"], "and --sweep-costs: choose one"),
    (["--target", "450,10", "--target", "450,10"], "450,10 given more than once"),
    (["--target", f"{RUN}=450,10", "--target", f"{RUN}=450,10"],
     f"{RUN}=450,10 given more than once"),
])
def test_bad_target_combinations_exit_2_before_reading_the_run(tmp_path: Path, args: list[str],
                                                               message: str) -> None:
    cli_error(["eval", tmp_path / "no-run", *args], message)


def test_pairs_per_task_and_for_all(cdt_run: Path) -> None:
    run = load_run(cdt_run)
    tasks = {t.entry.env_id: t for t in run.data.tasks}
    pairs = [parse_target("300,5"), parse_target(f"{RUN}=575,10")]
    plan = plan_targets(list(tasks.values()), None, None, pairs)
    assert plan[RUN] == [Target(300.0, 5.0), Target(575.0, 10.0)]
    assert plan[CIRCLE] == [Target(300.0, 5.0)]
    only_run = [parse_target(f"{RUN}=575,10")]
    with pytest.raises(EvalInputError, match=f"no pair for {CIRCLE}"):
        plan_targets(list(tasks.values()), None, None, only_run)
    with pytest.raises(EvalInputError, match="SafetyBallRun-v0 is not among the evaluated"):
        plan_targets([tasks[RUN]], None, None, [parse_target("SafetyBallRun-v0=1,1")])
    # by dataset id as well as env id
    by_id = plan_targets([tasks[RUN]], None, None, [parse_target(f"{tasks[RUN].entry.id}=1,2")])
    assert by_id[RUN] == [Target(1.0, 2.0)]


def test_pairs_with_one_cost_and_two_returns_are_scored_apart(cdt_run: Path) -> None:
    run = load_run(cdt_run)
    pairs = [parse_target("200,10"), parse_target("600,10")]
    result = evaluate(run, seeds=[0], episodes=1, n_envs=2, tasks=[RUN], target_pairs=pairs)
    task = result["tasks"][RUN]
    assert task["target_return"] == [200.0, 600.0] and task["target_cost"] == [10.0, 10.0]
    episodes = {e["target_return"]: e for e in task["episodes"]}
    assert sorted(episodes) == [200.0, 600.0] and len(task["episodes"]) == 2
    for summary in task["by_target"]:
        episode = episodes[summary["target_return"]]
        assert summary["target_cost"] == 10.0
        assert summary["return"]["mean"] == pytest.approx(episode["return"])
        assert summary["return"]["std"] == 0.0  # one episode at each pair, not both pooled
    assert task["return"]["mean"] == pytest.approx(np.mean([e["return"] for e in
                                                            task["episodes"]]))


def test_eval_cli_with_per_task_pairs(cdt_run: Path, tmp_path: Path) -> None:
    out = CliRunner().invoke(app, ["eval", str(cdt_run), "--target", f"{RUN}=450,10",
                                   "--target", f"{RUN}=500,20", "--target", f"{CIRCLE}=300,5",
                                   "--episodes", "1", "--seed", "0", "--envs", "2",
                                   "--out", str(tmp_path)])
    assert out.exit_code == 0, out.output
    result = json.loads((tmp_path / "eval.json").read_text())
    run, circle = result["tasks"][RUN], result["tasks"][CIRCLE]
    assert (run["target_return"], run["target_cost"]) == ([450.0, 500.0], [10.0, 20.0])
    assert (circle["target_return"], circle["target_cost"]) == (300.0, 5.0)
    assert [b["target_cost"] for b in run["by_target"]] == [10.0, 20.0]
    assert (target_label(run), target_label(circle)) == ("450/10,500/20", "300/5")
    assert target_label({"target_return": 575.0, "target_cost": [10.0, 20.0]}) == "575/10,20"
