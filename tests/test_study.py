"""Studies: the study file's checks, the plan and its hashes, a tiny study end to end (killed
with SIGKILL in the middle of a training run, then finished by the same command), stale pieces,
failures, locks, and the Ray backend."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

from geodt.cli import app
from geodt.collect.random_policy import record_random_episodes
from geodt.dataset import io
from geodt.dataset.manifest import entry_for_file, upsert_entry
from geodt.study.piece import DONE, MISSING, RUNNING, STALE
from geodt.study.plan import make_plan
from geodt.study.records import read_json
from geodt.study.spec import StudyError, parse_study
from geodt.study.status import study_status, summary_line
from tests.conftest import cli_error, one_error_line
from tests.processes import live_members

REPO = Path(__file__).resolve().parent.parent
TRAIN_STEPS = 400  # long enough (a few seconds) to be killed between two checkpoints
SCALE = [f"train.steps={TRAIN_STEPS}", "train.batch_size=8", "train.log_every=10",
         "train.eval_every=50", "train.checkpoint_every=10", "train.warmup_steps=5"]
EVALUATION = {"episodes": 1, "seeds": [0], "envs": 1,
              "sweep": {"costs": "0:10:2", "episodes": 1, "seeds": [0], "envs": 2}}


def tiny_study(folder: Path, **changes: object) -> Path:
    """A study in `folder`: Ball Run collected (one tiny PPO-Lagrangian run) and Ball Circle
    given (two random-policy episodes), one tiny GeoDT, its evaluation, a budget sweep and the
    report. `changes` replace top-level sections."""
    data = folder / "data"
    circle = data / "ball-circle.hdf5"
    manifest = folder / "ball.yaml"
    if not manifest.exists():
        data.mkdir(parents=True)
        io.write(circle, record_random_episodes("SafetyBallCircle-v0", 2, seed=1))
        os.environ["GEODT_DATA"] = str(data)
        try:
            upsert_entry(manifest, entry_for_file(circle, "ball-circle"))
        finally:
            del os.environ["GEODT_DATA"]
        raw = yaml.safe_load(manifest.read_text())
        raw["datasets"].insert(0, {"id": "ball-run", "env_id": "SafetyBallRun-v0",
                                   "robot": "ball", "task": "run"})
        raw["prompt"] = {"length": 3}
        manifest.write_text(yaml.safe_dump(raw, sort_keys=False))
    study = {
        "name": "tiny", "out": str(folder / "runs"), "data_root": str(data),
        "datasets": {"ball": {"manifest": str(manifest), "collect": {
            "thresholds": [5], "steps": 512, "envs": 2, "n_steps": 128, "warmup": 0,
            "grid_filter": False, "jobs": 1}}},
        "defaults": ["model.embed_dim=16", "model.n_layers=1", "model.n_heads=2",
                     "model.context=4", "model.dropout=0.0"],
        "scale": SCALE,
        "methods": {"geodt": {"model": "geodt"}},
        "seeds": [0],
        "evaluation": EVALUATION,
        **changes,
    }
    path = folder / "tiny.yaml"
    path.write_text(yaml.safe_dump(study, sort_keys=False))
    return path


def plan_of(path: Path):
    return make_plan(parse_study(yaml.safe_load(path.read_text()), path))


def states(path: Path) -> dict[str, str]:
    return {p.id: p.state for p in plan_of(path).pieces}


# --- the study file ------------------------------------------------------------------------------


@pytest.mark.parametrize("change, fragments", [
    ({"methods": {"geodt": {"model": "gdt"}}}, ["methods.geodt.model", "geodt, cdt, pdt"]),
    ({"methods": {"geodt": {"model": "geodt", "overrides": ["model.prototypes"]}}},
     ["methods.geodt.overrides[0]", "section.key=value"]),
    ({"methods": {"geodt": {"model": "geodt", "overrides": ["train.seed=3"]}}},
     ["methods.geodt.overrides[0]", "seeds"]),
    ({"methods": {"geodt": {"model": "geodt", "overrides": ["model.foo=1"]}}},
     ["methods.geodt", "model.foo: unknown setting for geodt"]),
    ({"evaluation": {"episodes": "x"}}, ["evaluation.episodes", "expected an integer"]),
    ({"evaluation": {"episods": 3}}, ["evaluation.episods", "unknown key"]),
    ({"evaluation": {"sweep": {"costs": "5:1:3"}}}, ["evaluation.sweep.costs", "LO:HI:N"]),
    ({"evaluation": {"seeds": [0, 0]}}, ["evaluation.seeds", "once"]),
    ({"evaluation": {"checkpoints": ["best"]}}, ["evaluation.checkpoints", "step-N"]),
    ({"evaluation": {"checkpoints": ["step-10", "step-10"]}},
     ["evaluation.checkpoints", "once"]),
    ({"evaluation": {"target_return": "most"}},
     ["evaluation.target_return", "a finite number or one of r-max, safe-max"]),
    ({"references": {"methods": ["cdt"]}}, ["references.methods[0]", "not a method"]),
    ({"scale": ["train.steps=abc"]}, ["scale", "train.steps", "expected int"]),
    ({"defaults": ["model.foo=1"]}, ["defaults", "model.foo"]),
    ({"datasets": {"ball": {"manifest": "nope.yaml"}}}, ["datasets.ball.manifest", "no such"]),
    ({"datasets": {"ball": {"manifest": "x", "collect": {"steps": 0}}}},
     ["datasets.ball.collect.steps", "--steps 0; expected a positive number"]),
    ({"datasets": {"ball": {"manifest": "x", "ids": []}}}, ["datasets.ball.ids", "non-empty"]),
    ({"datasets": {"ball": {"manifest": "x", "ids": ["a", "a"]}}}, ["datasets.ball.ids", "once"]),
    ({"datasets": {"ball": {"manifest": "x", "collect": {"cost_measure": "rates"}}}},
     ["datasets.ball.collect.cost_measure", "episode, rate"]),
    ({"datasets": {"ball": {"manifest": "x", "collect": {"cost_window": 0}}}},
     ["datasets.ball.collect.cost_window", "--cost-window 0; expected a positive number"]),
    ({"datasets": {"ball": {"manifest": "x", "collect": {"std_anneal": "0.5"}}}},
     ["datasets.ball.collect.std_anneal", "a string (3 characters); expected START:END"]),
    ({"datasets": {"ball": {"manifest": "x", "collect": {"schedule": [1, 2, 3]}}}},
     ["datasets.ball.collect.schedule", "expected START:END or a list of two numbers"]),
    ({"datasets": {"ball": {"manifest": "x", "collect": {"robot": "car"}}}},
     ["datasets.ball.collect.robot", "unknown key"]),
    ({"methods": {"a/b": {"model": "geodt"}}}, ["methods.a/b", "a name is"]),
    ({"resources": {"train_gpus": "two"}}, ["resources.train_gpus", "auto"]),
    ({"report": {"lam": 2}}, ["report.lam", "[0, 1]"]),
    ({"version": 2}, ["version", "version 1"]),
    ({"seeds": []}, ["seeds", "at least one"]),
])
def test_a_bad_study_file_is_one_line_naming_the_key(tmp_path: Path, change: dict,
                                                     fragments: list[str]) -> None:
    path = tiny_study(tmp_path, **change)
    cli_error(["study", "run", path, "--dry-run"], "tiny.yaml", *fragments)
    assert not (tmp_path / "runs").exists()


SECRET = "root:s3cret-hash:19000"  # a line of a file that is not a study


@pytest.mark.parametrize("change, key", [
    ({"evaluation": {"episodes": SECRET}}, "evaluation.episodes"),
    ({"report": {"lam": SECRET}}, "report.lam"),
    ({"seeds": SECRET}, "seeds"),
    ({"methods": {"geodt": {"model": SECRET}}}, "methods.geodt.model"),
    ({"references": {"methods": [SECRET]}}, "references.methods[0]"),
    ({"scale": [SECRET]}, "scale[0]"),
    ({"datasets": {"ball": {"manifest": "x", "collect": {"std_anneal": SECRET}}}},
     "datasets.ball.collect.std_anneal"),
])
def test_a_study_value_of_the_wrong_kind_is_described_not_repeated(
        tmp_path: Path, change: dict, key: str) -> None:
    path = tiny_study(tmp_path, **change)
    result = CliRunner().invoke(app, ["study", "run", str(path), "--dry-run"])
    assert result.exit_code == 2 and key in result.output
    assert "s3cret" not in result.output
    assert "a string (22 characters)" in result.output or "expected one of" in result.output


def test_missing_study_file_and_bad_options(tmp_path: Path) -> None:
    cli_error(["study", "status", tmp_path / "none.yaml"], "none.yaml", "no such study file")
    path = tiny_study(tmp_path)
    cli_error(["study", "run", path, "--jobs", "0"], "--jobs 0")
    cli_error(["study", "run", path, "--backend", "slurm"], "--backend 'slurm'")


def test_study_files_are_read_as_strictly_as_manifests(tmp_path: Path) -> None:
    """A key given twice, deep nesting and an alias bomb are one line each, not taken."""
    path = tiny_study(tmp_path)
    text = path.read_text()
    twice = tmp_path / "twice.yaml"
    twice.write_text(text + "name: other\n")
    cli_error(["study", "status", twice], "twice.yaml", "name", "given twice")
    deep = tmp_path / "deep.yaml"
    deep.write_text("version: 1\nname: " + "[" * 5000 + "]" * 5000 + "\n")
    cli_error(["study", "status", deep], "deep.yaml", "nested deeper")
    bomb = tmp_path / "bomb.yaml"
    bomb.write_text("a: &a [x, x, x, x, x, x, x, x, x, x]\n" + "".join(
        f"{chr(98 + i)}: &{chr(98 + i)} [{', '.join([f'*{chr(97 + i)}'] * 10)}]\n"
        for i in range(8)))
    cli_error(["study", "status", bomb], "bomb.yaml", "aliases expanded")


def test_ray_backend_without_ray_is_one_line(tmp_path: Path, monkeypatch) -> None:
    import geodt.study.launch as launch

    real = launch.importlib.util.find_spec
    monkeypatch.setattr(launch.importlib.util, "find_spec",
                        lambda name, *a: None if name == "ray" else real(name, *a))
    cli_error(["study", "run", tiny_study(tmp_path), "--backend", "ray"], "--backend ray",
              "pip install 'geodt[ray]'")


def test_ids_pick_the_family_datasets(tmp_path: Path) -> None:
    """`datasets.F.ids` trains on those datasets of the manifest alone (nothing is collected for
    the others); an id the manifest lacks is one line naming it and the ids it has."""
    tiny_study(tmp_path)
    path = tiny_study(tmp_path, datasets={"ball": {"manifest": str(tmp_path / "ball.yaml"),
                                                   "ids": ["ball-circle"]}})
    plan = plan_of(path)
    assert [p.kind for p in plan.pieces].count("collect") == 0
    data = plan.piece("data ball")
    assert [e["id"] for e in data.extra["entries"]] == ["ball-circle"]
    assert plan.piece("train ball/geodt/seed=0").hash is not None  # nothing left to collect
    tiny_study(tmp_path, datasets={"ball": {"manifest": str(tmp_path / "ball.yaml"),
                                            "ids": ["ball-circle", "ball-gather"]}})
    cli_error(["study", "run", path, "--dry-run"], "tiny.yaml", "datasets.ball.ids[1]",
              "'ball-gather' is not in", "ball-run, ball-circle")


def _outside(folder: Path) -> Path:
    """A folder outside the study with a sentinel file that must stay as it is, alone."""
    folder.mkdir()
    (folder / "important.yaml").write_text("keep me\n")
    return folder


def _rename_dataset(study_folder: Path, index: int, new_id: str) -> Path:
    manifest = study_folder / "ball.yaml"
    raw = yaml.safe_load(manifest.read_text())
    raw["datasets"][index]["id"] = new_id
    manifest.write_text(yaml.safe_dump(raw, sort_keys=False))
    return manifest


@pytest.mark.parametrize("force", [False, True])
def test_a_pending_id_that_climbs_out_touches_nothing_outside(tmp_path: Path,
                                                              force: bool) -> None:
    """A pending id `../../my-project` would put the collect records (and a --force clear)
    in a folder beside the study's data root: refused before anything is written."""
    outside = _outside(tmp_path / "my-project")
    path = tiny_study(tmp_path)
    manifest = _rename_dataset(tmp_path, 0, "../../my-project")
    cli_error(["study", "run", path, *(["--force"] if force else [])], str(manifest),
              "datasets[0].id", "a string (16 characters)", "a name is letters")
    assert sorted(p.name for p in outside.iterdir()) == ["important.yaml"]
    assert (outside / "important.yaml").read_text() == "keep me\n"
    assert not (tmp_path / "runs").exists() and not (tmp_path / "data" / "collect").exists()


def test_an_absolute_id_overwrites_no_file(tmp_path: Path) -> None:
    """An id `/abs/dir/important` would make the single-dataset manifest
    `/abs/dir/important.yaml`: refused, and that file keeps its bytes."""
    outside = _outside(tmp_path / "outside")
    path = tiny_study(tmp_path)
    manifest = _rename_dataset(tmp_path, 1, str(outside / "important"))
    cli_error(["study", "run", path], str(manifest), "datasets[1].id", "a name is letters")
    assert sorted(p.name for p in outside.iterdir()) == ["important.yaml"]
    assert (outside / "important.yaml").read_text() == "keep me\n"
    assert not (tmp_path / "runs").exists()


def test_a_symlink_out_of_the_study_folder_is_refused_before_any_write(tmp_path: Path) -> None:
    """A family folder that is a symlink to a folder elsewhere would take the runs' records and
    a --force clear there: the plan is refused first, naming the piece."""
    outside = _outside(tmp_path / "outside")
    path = tiny_study(tmp_path)
    (tmp_path / "runs").mkdir()
    (tmp_path / "runs" / "ball").symlink_to(outside, target_is_directory=True)
    with pytest.raises(StudyError, match="outside the study's folders"):
        plan_of(path)
    cli_error(["study", "run", path, "--force"], "train ball/geodt/seed=0",
              f"outside the study's folders {(tmp_path / 'runs').resolve()}")
    assert sorted(p.name for p in outside.iterdir()) == ["important.yaml"]
    assert sorted(p.name for p in (tmp_path / "runs").iterdir()) == ["ball"]
    assert not (tmp_path / "data" / "collect").exists()


# --- the plan ------------------------------------------------------------------------------------


def shipped_plan(name: str, folder: Path):
    """The plan of a study file of the repository, its outputs and data moved to `folder` (so
    that what this checkout has made does not change it)."""
    path = REPO / "studies" / f"{name}.yaml"
    raw = {**yaml.safe_load(path.read_text()), "out": str(folder / "runs" / name),
           "data_root": str(folder / "data")}
    return make_plan(parse_study(raw, path))


def test_shipped_studies_plan(monkeypatch, tmp_path: Path) -> None:
    """The shipped study files of the repository plan the pieces they describe (a dry run)."""
    monkeypatch.chdir(REPO)
    printed = {}
    for name in ("demo", "car", "paper", "car-decisive", "car-two-task", "car-long"):
        result = CliRunner().invoke(app, ["study", "run", f"studies/{name}.yaml", "--dry-run"])
        assert result.exit_code == 0, result.output
        printed[name] = result.output
    assert "geodt train --manifest runs/demo/manifests/car.yaml --set model.name=cdt " \
        "--set train.seed=0 --out runs/demo/car/cdt/seed=0" in printed["demo"]
    assert "geodt dataset fetch OfflineBallRun-v0" in printed["paper"]
    kinds = {name: [p.kind for p in shipped_plan(name, tmp_path).pieces]
             for name in ("demo", "car", "paper")}
    # demo: 2 collections, 1 data, (2 multi-task + 2 x 2 single-task) runs, their 6 evals,
    # 2 sweeps (multi-task only), 1 report
    assert [kinds["demo"].count(k) for k in ("collect", "data", "train", "eval", "sweep",
                                             "report")] == [2, 1, 6, 6, 2, 1]
    # car: 15 methods (7 Transformer ones, 8 step-based) x 3 seeds + 3 references x 4 datasets
    assert kinds["car"].count("train") == 15 * 3 + 3 * 4
    assert (kinds["car"].count("fetch"), kinds["car"].count("collect")) == (0, 0)  # collected
    # paper: two families, every run evaluated, sweeps of 3 methods x 3 seeds per family
    assert kinds["paper"].count("train") == 2 * (15 * 3 + 3 * 4 * 3)
    assert kinds["paper"].count("sweep") == 2 * 3 * 3
    car = shipped_plan("car", tmp_path)
    ablation = next(p for p in car.pieces if p.key == "car/geodt-no-prototype/seed=1")
    assert ablation.config["run"]["model"]["prototypes"] == 0
    bcql = next(p for p in car.pieces if p.key == "car/bcql/seed=0")
    assert bcql.config["run"]["model"]["name"] == "bcql"
    fisor = next(p for p in car.pieces if p.key == "car/fisor/seed=2")
    assert fisor.config["run"]["model"]["name"] == "fisor"
    assert bcql.config["run"]["train"]["select"] == "rollout"
    assert ablation.config["run"]["train"]["seed"] == 1
    assert ablation.config["run"]["train"]["steps"] == 3000
    assert [e["id"] for e in car.piece("data car").extra["entries"]] == \
        ["car-run", "car-reach", "car-gather", "car-circle"]  # collected.yaml's order
    assert ablation.note == "after data"
    assert "--paper" in car.piece("report report").args  # report.paper: true
    assert "--paper" not in shipped_plan("demo", tmp_path).piece("report report").args


def test_hashes_follow_what_makes_each_piece(tmp_path: Path) -> None:
    """The collect hash is known at once; the rest open until its dataset exists. With every
    dataset given, a changed evaluation changes the eval hashes only, a changed scale the
    runs' and everything after them."""
    path = tiny_study(tmp_path)
    plan = plan_of(path)
    collect = plan.piece("collect ball-run")
    assert collect.hash is not None and collect.config["thresholds"] == [5]
    assert all(p.hash is None for p in plan.pieces if p.kind != "collect")
    given = tiny_study(tmp_path, datasets={"ball": {"manifest": str(_complete(tmp_path))}})

    def hashes(**changes: object) -> dict[str, str]:
        tiny_study(tmp_path, datasets={"ball": {"manifest": str(given.parent / "given.yaml")}},
                   **changes)
        return {p.id: p.hash for p in plan_of(given).pieces}

    base = hashes()
    assert all(base.values())
    more_episodes = hashes(evaluation={**EVALUATION, "episodes": 2})
    assert {k for k in base if base[k] != more_episodes[k]} == \
        {"eval ball/geodt/seed=0", "report report"}
    longer = hashes(scale=["train.steps=50"])  # the manifest the runs read holds the scale
    assert {k for k in base if base[k] != longer[k]} == \
        {"data ball", "train ball/geodt/seed=0", "eval ball/geodt/seed=0",
         "sweep ball/geodt/seed=0", "report report"}
    other_seed = hashes(methods={"geodt": {"model": "geodt", "seeds": [1]}})
    assert "train ball/geodt/seed=1" in other_seed and other_seed["data ball"] == base["data ball"]
    assert hashes() == base  # the same file, the same hashes


def test_the_cost_measure_reaches_the_collector(tmp_path: Path) -> None:
    """`collect.cost_measure` is passed to `geodt collect`; the default leaves the collect hash
    as it was before the setting existed, and the command to the collector's default."""
    default = plan_of(tiny_study(tmp_path)).piece("collect ball-run")
    assert "cost_measure" not in default.config
    assert default.args[default.args.index("--cost-measure") + 1] == "episode"
    # A flag shows only off its default (the tiny study turns the grid filter off).
    assert "--grid-filter" not in default.args
    assert ("--no-grid-filter" in default.args) is (not default.config["grid_filter"])
    settings = yaml.safe_load((tmp_path / "tiny.yaml").read_text())["datasets"]
    settings["ball"]["collect"]["cost_measure"] = "rate"
    rate = plan_of(tiny_study(tmp_path, datasets=settings)).piece("collect ball-run")
    assert rate.config["cost_measure"] == "rate" and rate.hash != default.hash
    assert rate.args[rate.args.index("--cost-measure") + 1] == "rate"


# The hashes of the shipped studies' collect pieces: the demo's as they were before a study could
# set every `geodt collect` option (data collected with them must stay done; the demo pins the
# settings the recipe of 2026-12-24 changed), the paper's as the recipe's defaults make them.
SHIPPED_COLLECT_HASHES = {
    ("demo", "collect car-run"):
        "8a6722d0b3cef62ada6ef68f513974a0d4164f216852ad2e5275202ff3a239af",
    ("demo", "collect car-circle"):
        "5ed8d497af87aaa0fdd6e72c356adf918606f290b6824e779e12c6c69c4cc60b",
    ("paper", "collect car-reach"):
        "af41ad61a4020ae15062d1bc7dfde01ae4aba5a5cdd83ca92dca2f3f690ef805",
    ("paper", "collect ball-gather"):
        "0f7897a88df05fe34cd42984b59bb23d38dae3ba74d4f1ff7ce97df42f7b2be7",
}


def test_the_shipped_collect_pieces_keep_their_hashes(tmp_path: Path) -> None:
    for (name, piece_id), expected in SHIPPED_COLLECT_HASHES.items():
        assert shipped_plan(name, tmp_path).piece(piece_id).hash == expected, piece_id


# Every collect setting at a value other than its hash baseline (collect/config.py's
# HASH_BASELINE: the defaults before the recipe; std_anneal apart: it needs log_std_init 0), the
# thresholds two that `:g` writes alike.
EVERY_SETTING = [
    {"thresholds": [2.5, 10.0000001, 10.0000002], "schedule": "5:100", "steps": 700, "seed": 3,
     "seeds": 2, "envs": 3, "n_steps": 64, "warmup": 0.1, "lagrangian": "gradient",
     "cost_measure": "crash", "learning_rate": 0.0002, "gamma": 0.995, "log_std_init": -0.5,
     "cost_window": 32,
     "lambda_max": 2.5, "grid_filter": False, "uniform_grid": True, "jobs": 2,
     "backend": "ray", "cost_max": 40.5, "plateau": 0.5},
    {"std_anneal": [0.5, 0.1], "log_std_init": 0.0, "filter": "dsrl-release",
     "cost_max": "task"},
    {"std_anneal": "0.5:0.1", "log_std_init": 0.0, "grid_filter": True, "filter": "grid"},
]


def test_every_collect_option_can_be_set_in_a_study(tmp_path: Path, monkeypatch) -> None:
    """Each option of `geodt collect` is a field of the collection config: the plan sets the
    dataset and where it goes, every other is a `datasets.F.collect` key of the same name. A
    setting off its default enters the piece's hash, and the piece's command reads back in
    `geodt collect` as the very sweep the study describes."""
    from dataclasses import fields, replace

    import typer.main

    import geodt.collect.sweep as collect_sweep
    from geodt.collect.config import HASH_BASELINE, HOW_IT_RUNS, CollectConfig, CollectSettings
    from geodt.collect.sweep import SweepSpec

    command = typer.main.get_command(app).get_command(None, "collect")
    options = {param.name for param in command.params}
    settings = {f.name for f in fields(CollectSettings)}
    plan_sets = {f.name for f in fields(CollectConfig)} - {"settings"}
    assert options == settings | plan_sets
    assert plan_sets == {"robot", "task", "out", "manifest", "resume", "force"}
    assert set().union(*EVERY_SETTING) == settings
    seen: list[SweepSpec] = []

    def capture(spec: SweepSpec, progress: object) -> None:
        seen.append(spec)
        raise KeyboardInterrupt

    monkeypatch.setattr(collect_sweep, "run_sweep", capture)
    default = plan_of(tiny_study(tmp_path)).piece("collect ball-run")
    for changed in EVERY_SETTING:
        study = tiny_study(tmp_path, datasets={"ball": {
            "manifest": str(tmp_path / "ball.yaml"), "collect": changed}})
        piece = plan_of(study).piece("collect ball-run")
        family = parse_study(yaml.safe_load(study.read_text()), study).families[0]
        hashed = {k for k in changed if k not in HOW_IT_RUNS and k != "grid_filter"
                  and changed[k] != getattr(HASH_BASELINE, k)}
        assert hashed <= set(piece.config) and piece.hash != default.hash
        assert not set(HOW_IT_RUNS) & set(piece.config)
        out = tmp_path / "data" / "collect" / "ball-run"
        expected = SweepSpec.from_config(CollectConfig("ball", "run", family.collect, out,
                                                       out / "manifest.yaml"))
        result = CliRunner().invoke(app, piece.args)
        assert result.exit_code == 130, result.output
        got = seen.pop()  # unset thresholds are written as the task's defaults
        assert replace(got, thresholds=got.limits()) == \
            replace(expected, thresholds=expected.limits())
    assert expected.ppo.std_anneal == (0.5, 0.1) and got.grid_filter is not None


def test_a_named_target_return_reaches_each_evaluation(tmp_path: Path) -> None:
    study = tiny_study(tmp_path, evaluation={**EVALUATION, "target_return": "safe-max"})
    evals = [p for p in plan_of(study).pieces if p.kind == "eval"]
    assert evals and all(p.args[p.args.index("--target-return") + 1] == "safe-max"
                         for p in evals)


def test_snapshot_evaluations_are_pieces_of_their_own(tmp_path: Path) -> None:
    """`evaluation.checkpoints` adds one evaluation per snapshot, in the run's eval-step-N/,
    and the report reads them beside each run's main evaluation."""
    snapshots = {"scale": [*SCALE, "train.snapshot_every=100"]}
    study = tiny_study(tmp_path, evaluation={**EVALUATION, "checkpoint": "last",
                                             "checkpoints": ["step-100", "step-200"]},
                       **snapshots)
    plan = plan_of(study)
    run = tmp_path / "runs" / "ball" / "geodt" / "seed=0"
    evals = {p.key: p for p in plan.pieces if p.kind == "eval"}
    assert sorted(evals) == ["ball/geodt/seed=0", "ball/geodt/seed=0@step-100",
                             "ball/geodt/seed=0@step-200"]
    snapshot = evals["ball/geodt/seed=0@step-100"]
    assert snapshot.records.folder == run / "eval-step-100"
    assert snapshot.args[snapshot.args.index("--checkpoint") + 1] == "step-100"
    assert snapshot.args[snapshot.args.index("--out") + 1] == str(run / "eval-step-100")
    main = evals["ball/geodt/seed=0"]
    assert "--out" not in main.args and main.records.folder == run / "eval"
    assert snapshot.config != main.config and snapshot.deps == main.deps
    report = plan.piece("report report")
    assert report.args[1:4] == [str(run), str(run / "eval-step-100" / "eval.json"),
                                str(run / "eval-step-200" / "eval.json")]
    assert set(report.deps) >= {e.id for e in evals.values()}


@pytest.mark.parametrize("scale, checkpoints, fragment", [
    ([], ["step-100"], "train.snapshot_every is 0"),
    (["train.snapshot_every=100"], ["step-150"], "a multiple of 100 up to 400"),
    (["train.snapshot_every=100"], ["step-500"], "a multiple of 100 up to 400"),
    (["train.snapshot_every=100"], ["step-400"], "step-400 is `last`, evaluated already"),
])
def test_a_snapshot_the_runs_will_not_keep_is_refused_when_planned(
        tmp_path: Path, scale: list[str], checkpoints: list[str], fragment: str) -> None:
    study = tiny_study(tmp_path, scale=[*SCALE, *scale], evaluation={
        **EVALUATION, "checkpoint": "last", "checkpoints": checkpoints})
    cli_error(["study", "run", study, "--dry-run"], "tiny.yaml: evaluation.checkpoints: ",
              f"{checkpoints[0]}: run ball/geodt/seed=0 has no such snapshot", fragment)


def test_the_dronerun_recipe_in_a_study(tmp_path: Path) -> None:
    """docs/collector.md's DroneRun settings (`--cost-measure crash --cost-window 32`) reach the
    collector from a study file, and make a piece of their own."""
    default = plan_of(tiny_study(tmp_path)).piece("collect ball-run")
    study = tiny_study(tmp_path, datasets={"ball": {"manifest": str(tmp_path / "ball.yaml"),
                                                    "collect": {"cost_measure": "crash",
                                                                "cost_window": 32}}})
    piece = plan_of(study).piece("collect ball-run")
    command = " ".join(piece.args)
    assert "--cost-measure crash" in command and "--cost-window 32" in command
    assert (piece.config["cost_measure"], piece.config["cost_window"]) == ("crash", 32)
    assert piece.hash != default.hash


def test_the_kinds_table_holds_what_plan_launch_and_status_read(tmp_path: Path) -> None:
    from geodt.study.kinds import KINDS
    from geodt.study.status import BUILT_IN_RATES

    plan = shipped_plan("paper", tmp_path)
    assert [kind for kind in KINDS] == ["collect", "fetch", "data", "train", "eval", "sweep",
                                        "report"]
    assert {p.kind for p in plan.pieces} == set(KINDS)
    assert all(KINDS[p.kind].build.__name__ == f"build_{p.kind}" for p in plan.pieces)
    assert BUILT_IN_RATES == {"collect": 890.0, "data": 2.0, "train": 1070.0, "eval": 1.0,
                              "sweep": 0.9, "report": 0.3}
    assert [k for k, kind in KINDS.items() if kind.gpus] == ["train"]
    assert [k for k, kind in KINDS.items() if kind.own_folder] == ["collect", "train"]
    assert [k for k, kind in KINDS.items() if kind.reported] == ["eval", "sweep"]
    assert [KINDS[k].run.__name__ for k in KINDS] == ["run_geodt"] * 2 + ["run_data"] + \
        ["run_geodt"] * 4


def test_an_estimate_is_the_start_up_and_the_work_at_its_rate(tmp_path: Path) -> None:
    """A piece's estimate: its kind's start-up plus its units at the kind's rate; a finished
    piece's rate counts its seconds past the start-up."""
    from geodt.study.status import estimate, working_seconds

    train = plan_of(tiny_study(tmp_path)).piece("train ball/geodt/seed=0")
    assert train.units == TRAIN_STEPS * 8
    assert estimate(train, {"train": 100.0}) == pytest.approx(12.0 + TRAIN_STEPS * 8 / 100.0)
    assert estimate(train, {}) is None
    assert working_seconds("train", 42.0) == pytest.approx(30.0)
    assert working_seconds("train", 10.0) == pytest.approx(1.0)  # at least a tenth
    assert working_seconds("data", 5.0) == pytest.approx(5.0)  # in-process: no start-up


def _complete(folder: Path) -> Path:
    """The tiny study's manifest with both datasets given (no collection)."""
    data = folder / "data"
    run = data / "ball-run.hdf5"
    if not run.exists():
        io.write(run, record_random_episodes("SafetyBallRun-v0", 2, seed=2))
    raw = yaml.safe_load((folder / "ball.yaml").read_text())
    os.environ["GEODT_DATA"] = str(data)
    try:
        raw["datasets"][0] = entry_for_file(run, "ball-run").to_dict()
    finally:
        del os.environ["GEODT_DATA"]
    path = folder / "given.yaml"
    path.write_text(yaml.safe_dump(raw, sort_keys=False))
    return path


def given_study(folder: Path, **changes: object) -> Path:
    """The tiny study with both datasets given (`_complete`): every piece's hash is known."""
    tiny_study(folder)
    return tiny_study(folder, datasets={"ball": {"manifest": str(_complete(folder))}}, **changes)


def test_a_dataset_moved_with_its_content_keeps_every_hash(tmp_path: Path) -> None:
    """A dataset is its content: the path its manifest entry gives is no part of a hash."""
    path = given_study(tmp_path)
    before = {p.id: p.hash for p in plan_of(path).pieces}
    manifest = tmp_path / "given.yaml"
    raw = yaml.safe_load(manifest.read_text())
    raw["datasets"][0]["path"] = "elsewhere/" + raw["datasets"][0]["path"]
    manifest.write_text(yaml.safe_dump(raw, sort_keys=False))
    assert {p.id: p.hash for p in plan_of(path).pieces} == before


@pytest.mark.parametrize("record", ["another hash", "an entry that is no mapping"])
def test_a_collect_record_of_other_settings_gives_no_dataset(tmp_path: Path,
                                                             record: str) -> None:
    """The entry a collect piece recorded counts only under the piece's own hash, and only as
    a mapping: otherwise the data piece and every piece after it stay open (no hash)."""
    path = tiny_study(tmp_path)
    collect = plan_of(path).piece("collect ball-run")
    entry = yaml.safe_load(_complete(tmp_path).read_text())["datasets"][0]
    marker = {"hash": "0" * 64 if record == "another hash" else collect.hash,
              "info": {"entry": entry if record == "another hash" else [entry]}}
    collect.records.folder.mkdir(parents=True, exist_ok=True)
    collect.records.done.write_text(json.dumps(marker))
    plan = plan_of(path)
    assert plan.piece("data ball").hash is None
    marker["hash"], marker["info"] = collect.hash, {"entry": entry}  # its own: taken
    collect.records.done.write_text(json.dumps(marker))
    assert plan_of(path).piece("data ball").hash is not None


def test_each_piece_s_command_and_size_follow_the_study(tmp_path: Path) -> None:
    """What each piece runs and how much work it counts: the collect's runs (thresholds x
    seeds), the scale over the defaults (a nested merge), each evaluation's targets, tasks,
    seeds and episodes, and the sweep's own seeds and the evaluation's checkpoint."""
    tiny_study(tmp_path)
    collect = {"thresholds": [5, 10], "seeds": 2, "steps": 512, "envs": 2, "n_steps": 128,
               "warmup": 0, "grid_filter": False, "jobs": 1}
    path = tiny_study(
        tmp_path, datasets={"ball": {"manifest": str(tmp_path / "ball.yaml"),
                                     "collect": collect}},
        scale=[*SCALE, "model.embed_dim=24"], references={"methods": ["geodt"]},
        evaluation={"episodes": 2, "seeds": [0, 1], "envs": 1, "checkpoint": "last",
                    "target_costs": [5, 10], "target_return": 500,
                    "sweep": {"costs": "0:10:3", "episodes": 1, "seeds": [4], "envs": 2}})
    plan = plan_of(path)
    assert plan.piece("collect ball-run").units == 512 * 4
    model = plan.piece("train ball/geodt/seed=0").config["run"]["model"]
    assert (model["embed_dim"], model["n_layers"], model["context"]) == (24, 1, 4)
    multi, single = plan.piece("eval ball/geodt/seed=0"), \
        plan.piece("eval ball/geodt/task=ball-circle/seed=0")
    assert (multi.units, single.units) == (2 * 2 * 2 * 2, 1 * 2 * 2 * 2)
    targets = multi.args[multi.args.index("--target-cost"):][:6]
    assert targets == ["--target-cost", "5", "--target-cost", "10", "--target-return", "500"]
    sweep = plan.piece("sweep ball/geodt/seed=0")
    assert sweep.units == 2 * 1 * 1 * 3
    assert [sweep.args[i + 1] for i, a in enumerate(sweep.args) if a == "--seed"] == ["4"]
    assert sweep.args[sweep.args.index("--checkpoint") + 1] == "last"


def test_bad_defaults_are_named_as_the_defaults(tmp_path: Path) -> None:
    with pytest.raises(StudyError) as caught:
        plan_of(tiny_study(tmp_path, defaults=["model.foo=1"]))
    assert caught.value.key == "defaults" and caught.value.reason.startswith("model.foo")


def test_a_pending_dataset_to_collect_has_the_collector_s_id(tmp_path: Path) -> None:
    tiny_study(tmp_path)
    raw = yaml.safe_load((tmp_path / "ball.yaml").read_text())
    raw["datasets"][0]["id"] = "ball-run-2"
    (tmp_path / "other.yaml").write_text(yaml.safe_dump(raw, sort_keys=False))
    path = tiny_study(tmp_path, datasets={"ball": {"manifest": str(tmp_path / "other.yaml")}})
    with pytest.raises(StudyError) as caught:
        plan_of(path)
    assert caught.value.key == "ball-run-2"
    assert "has the id ball-run (the id `geodt collect` gives it)" in caught.value.reason


def test_a_failed_piece_is_reported_and_its_dependents_wait(tmp_path: Path) -> None:
    """A dataset whose recorded hash is wrong fails the data piece (exit 1, the reason named);
    the runs after it are not started."""
    tiny_study(tmp_path)
    manifest = _complete(tmp_path)
    raw = yaml.safe_load(manifest.read_text())
    raw["datasets"][1]["content_hash"] = "0" * 64
    manifest.write_text(yaml.safe_dump(raw, sort_keys=False))
    path = tiny_study(tmp_path, datasets={"ball": {"manifest": str(manifest)}})
    result = CliRunner().invoke(app, ["study", "run", str(path)])
    assert result.exit_code == 1, result.output
    assert "FAILED data ball: exit 2" in result.stderr
    assert "ball-circle.content_hash" in result.stderr
    assert not (tmp_path / "runs" / "ball" / "geodt").exists()
    attempt = read_json(tmp_path / "runs" / "manifests" / "ball.attempt.json")
    assert attempt["exit"] == 2
    assert states(path)["data ball"] == MISSING


def test_a_piece_is_ready_when_every_piece_it_needs_is_done_and_stale_only_if_forced(
        tmp_path: Path) -> None:
    path = given_study(tmp_path)
    plan = plan_of(path)
    report = plan.pieces[-1]  # the report comes last
    assert report.id.startswith("report")
    assert len(report.deps) > 1 and all(p.hash is not None for p in plan.pieces)
    last = report.deps[-1]
    for piece in plan.pieces:
        piece.state = MISSING if piece.id in (report.id, last) else DONE
    assert [p.id for p in plan.ready()] == [last]  # the report waits for its last need too
    plan.piece(last).state = STALE
    assert plan.ready() == [] and [p.id for p in plan.ready(force=True)] == [last]
    plan.piece(last).state = DONE
    assert plan.ready() == [report]


def test_work_no_study_recorded_makes_a_piece_stale(tmp_path: Path) -> None:
    """A run folder holding a run's files without an attempt record (a `geodt train` by hand
    into it), or an unfinished attempt of other settings, would be resumed into: stale."""
    path = given_study(tmp_path)
    run = next(p for p in plan_of(path).pieces if p.id.startswith("train "))
    assert states(path)[run.id] == MISSING
    run.records.folder.mkdir(parents=True)
    (run.records.folder / "train.csv").write_text("step\n")
    assert plan_of(path).piece(run.id).note == "its folder holds files no study recorded"
    assert states(path)[run.id] == STALE
    (run.records.folder / "train.csv").unlink()
    run.records.attempt.write_text(json.dumps({"hash": "0" * 64, "attempt": 1}))
    assert plan_of(path).piece(run.id).note == "an unfinished attempt of other settings is there"
    assert states(path)[run.id] == STALE
    run.records.attempt.write_text(json.dumps({"hash": run.hash, "attempt": 1}))
    assert states(path)[run.id] == MISSING  # its own attempt: resumed, once its data is done
    data = plan_of(path).piece("data ball")  # needs nothing: its note is its own
    data.records.folder.mkdir(parents=True, exist_ok=True)
    for exit_code, note in [(None, "resumes"), (0, "resumes"),
                            (2, f"failed last time (exit 2; {data.records.log})")]:
        data.records.attempt.write_text(json.dumps({"hash": data.hash, "exit": exit_code}))
        assert (plan_of(path).piece(data.id).state, plan_of(path).piece(data.id).note) == \
            (MISSING, note)


def test_a_plan_of_exactly_its_bound_is_accepted(tmp_path: Path, monkeypatch) -> None:
    import geodt.study.plan as plan_module

    path = tiny_study(tmp_path)
    size = len(plan_of(path).pieces)
    monkeypatch.setattr(plan_module, "MAX_PIECES", size)
    assert len(plan_of(path).pieces) == size
    monkeypatch.setattr(plan_module, "MAX_PIECES", size - 1)
    with pytest.raises(StudyError, match=f"the plan would hold {size} pieces"):
        plan_of(path)


def test_a_locked_piece_is_running(tmp_path: Path) -> None:
    """A piece whose lock another process holds shows as running, and status says so."""
    path = tiny_study(tmp_path)
    collect = plan_of(path).piece("collect ball-run")
    lock = collect.records.lock
    lock.parent.mkdir(parents=True)
    holder = subprocess.Popen([sys.executable, "-c", (
        "import fcntl, sys, time\n"
        f"f = open({str(lock)!r}, 'ab'); fcntl.flock(f, fcntl.LOCK_EX)\n"
        "print('held', flush=True); time.sleep(60)")], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        assert states(path)["collect ball-run"] == RUNNING
        status = study_status(plan_of(path))
        assert status.counts[RUNNING] == 1
    finally:
        holder.kill()
        holder.wait()
    assert states(path)["collect ball-run"] == MISSING


def test_status_prints_names_as_they_are(tmp_path: Path) -> None:
    """An emoji code or a markup tag in a study's path is printed as written."""
    folder = tmp_path / "study-:fire:-[bold]x"
    result = CliRunner().invoke(app, ["study", "status", str(tiny_study(folder))])
    assert result.exit_code == 0, result.output
    flat = "".join(result.stdout.split())
    assert "study-:fire:-[bold]x" in flat and "\N{FIRE}" not in result.stdout


# --- end to end ----------------------------------------------------------------------------------


def _records(folder: Path) -> dict[str, dict]:
    return {str(p.relative_to(folder)): read_json(p) for p in sorted(folder.rglob("*.done.json"))}


def _wait_until_gone(group: int, timeout: float = 30.0) -> None:
    """Wait until every process of a killed process group has exited (and let go its locks)."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        if not live_members(group):
            return
        time.sleep(0.05)
    raise AssertionError(f"processes of group {group} still running")


def test_kill_9_in_the_middle_then_the_same_command_finishes(tmp_path: Path) -> None:
    path = tiny_study(tmp_path)
    command = [sys.executable, "-m", "geodt", "study", "run", str(path), "--jobs", "2"]
    run_dir = tmp_path / "runs" / "ball" / "geodt" / "seed=0"
    proc = subprocess.Popen(command, cwd=REPO, stdout=subprocess.DEVNULL,
                            stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None and not (run_dir / "last.pt").exists():
        time.sleep(0.02)
    os.killpg(proc.pid, signal.SIGKILL)  # the study and the training run it started
    proc.wait()
    _wait_until_gone(proc.pid)
    assert (run_dir / "last.pt").exists() and not (run_dir / "train.done.json").exists()
    before = _records(tmp_path)
    assert {Path(k).name for k in before} == {"collect.done.json", "ball.done.json"}
    assert states(path)["train ball/geodt/seed=0"] == MISSING

    resumed = CliRunner().invoke(app, command[3:])  # the same command
    assert resumed.exit_code == 0, resumed.output
    after = _records(tmp_path)
    assert {k: after[k] for k in before} == before  # nothing finished was made again
    log = (run_dir / "train.log").read_text()
    assert log.count("$ geodt train") == 2 and log.count("--resume") == 1
    assert after["runs/ball/geodt/seed=0/train.done.json"]["attempts"] == 2
    steps = [int(line.split(",")[0]) for line in (run_dir / "train.csv").read_text()
             .splitlines()[1:]]
    assert steps == list(range(10, TRAIN_STEPS + 1, 10))  # each logged step once
    collect_log = (tmp_path / "data" / "collect" / "ball-run" / "collect.log").read_text()
    assert collect_log.count("$ geodt collect") == 1

    evaluation = json.loads((run_dir / "eval" / "eval.json").read_text())
    assert set(evaluation["tasks"]) == {"SafetyBallRun-v0", "SafetyBallCircle-v0"}
    assert all(len(t["episodes"]) == 1 for t in evaluation["tasks"].values())
    sweep = json.loads((run_dir / "eval" / "sweep.json").read_text())
    assert [p["target_cost"] for p in sweep["tasks"]["SafetyBallRun-v0"]["points"]] == [0, 10]
    report = (tmp_path / "runs" / "report" / "report.md").read_text()
    assert "| GeoDT |" in report
    assert all(p.state == DONE for p in plan_of(path).pieces)

    again = CliRunner().invoke(app, ["study", "run", str(path)])
    assert again.exit_code == 0 and "0 piece(s) made" in again.output
    assert _records(tmp_path) == after
    status = CliRunner().invoke(app, ["study", "status", str(path)])
    assert status.exit_code == 0 and "nothing left to make" in status.output
    assert status.output.count(" done ") == 6

    # Another report option: the report's marker no longer matches; refused, then forced.
    changed = tiny_study(tmp_path, report={"lam": 0.25})
    refused = CliRunner().invoke(app, ["study", "run", str(changed)])
    one_error_line(refused, "report report", "--force")
    assert states(changed)["report report"] == STALE
    forced = CliRunner().invoke(app, ["study", "run", str(changed), "--force"])
    assert forced.exit_code == 0, forced.output
    final = _records(tmp_path)
    report_marker = "runs/report/report.done.json"
    assert final[report_marker]["hash"] == plan_of(changed).piece("report report").hash
    assert "--lam 0.25" in final[report_marker]["command"]
    assert {k: v for k, v in final.items() if k != report_marker} == \
        {k: v for k, v in after.items() if k != report_marker}
    assert "nothing left to make" in summary_line(study_status(plan_of(changed)))


@pytest.mark.skipif(__import__("importlib").util.find_spec("ray") is None,
                    reason="Ray is not installed (pip install 'geodt[ray]')")
def test_ray_backend_runs_the_same_pieces(tmp_path: Path) -> None:
    """The pieces run as Ray tasks (in Ray's worker processes) and record the same way."""
    path = given_study(tmp_path, scale=["train.steps=20", "train.batch_size=8",
                                        "train.log_every=10", "train.eval_every=10",
                                        "train.checkpoint_every=10"],
                       evaluation={"episodes": 1, "seeds": [0], "envs": 1})
    result = CliRunner().invoke(app, ["study", "run", str(path), "--backend", "ray",
                                      "--jobs", "2"])
    assert result.exit_code == 0, result.output
    assert all(p.state == DONE for p in plan_of(path).pieces)
    data = read_json(tmp_path / "runs" / "manifests" / "ball.attempt.json")
    assert data["pid"] != os.getpid()  # even the in-process piece ran in a Ray worker
    assert "| GeoDT |" in (tmp_path / "runs" / "report" / "report.md").read_text()


def test_the_data_piece_writes_the_familys_manifest_and_one_per_dataset(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """With single-task references: the family's manifest holds every dataset in its order and
    the family's sections, and each dataset gets a manifest of its own with the same sections."""
    from geodt.study.data import make_data

    piece = plan_of(given_study(tmp_path, references={"methods": ["geodt"]})).piece("data ball")
    monkeypatch.setenv("GEODT_DATA", str(tmp_path / "data"))
    lines: list[str] = []
    make_data(piece, lines.append)
    whole = yaml.safe_load(Path(piece.extra["manifest"]).read_text())
    assert [d["id"] for d in whole["datasets"]] == ["ball-run", "ball-circle"]
    assert whole["prompt"] == {"length": 3}
    for dataset in ("ball-run", "ball-circle"):
        single = yaml.safe_load((Path(piece.extra["singles"]) / f"{dataset}.yaml").read_text())
        assert [d["id"] for d in single["datasets"]] == [dataset]
        assert single["prompt"] == {"length": 3}
    assert lines[0].startswith("ball-run: ") and " ok (hdf5, 2 episodes" in lines[0]
    assert lines[-1].startswith("Dataset statistics (Table 4 layout)\n| Domain | Task |")


def test_a_dataset_with_a_validation_error_stops_the_data_piece_before_any_manifest(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A negative step cost (its hashes recorded, so only validation can find it) is refused
    with the check's name; no manifest is written."""
    from geodt.dataset.model import Trajectories
    from geodt.study.data import make_data

    path = given_study(tmp_path)
    data = tmp_path / "data"
    circle = record_random_episodes("SafetyBallCircle-v0", 2, seed=1)
    costs = circle.columns["costs"].copy()
    costs[5] = -1.0
    io.write(data / "ball-circle.hdf5",
             Trajectories({**circle.columns, "costs": costs}, circle.meta, circle.episode_meta))
    monkeypatch.setenv("GEODT_DATA", str(data))
    manifest = tmp_path / "given.yaml"
    raw = yaml.safe_load(manifest.read_text())
    raw["datasets"][1] = entry_for_file(data / "ball-circle.hdf5", "ball-circle").to_dict()
    manifest.write_text(yaml.safe_dump(raw, sort_keys=False))
    piece = plan_of(path).piece("data ball")
    with pytest.raises(StudyError, match="costs: negative-cost: negative costs"):
        make_data(piece, lambda line: None)
    assert not Path(piece.extra["manifest"]).exists()
