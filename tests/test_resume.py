"""`geodt train --resume` extends a run (a larger train.steps) and refuses other changes."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import torch
import yaml
from typer.testing import CliRunner

from geodt.cli import app
from geodt.core.settings import changed_settings
from geodt.train.selection import Score
from geodt.train.trainer import train_with_overrides
from tests.conftest import cli_error, make_manifest, tiny_sections


@pytest.fixture(scope="module")
def short_run(tmp_path_factory: pytest.TempPathFactory,
              car_files) -> tuple[Path, Path]:
    """(manifest, run folder) of a 10-step CDT run (the manifest asks for 40). Tests that
    resume it for real work on a copy."""
    folder = tmp_path_factory.mktemp("resume")
    manifest = make_manifest(folder, car_files, **tiny_sections(
        "cdt", steps=40, checkpoint_every=10, eval_every=10))
    train_with_overrides(manifest, ["train.steps=10"], out=folder / "run")
    return manifest, folder / "run"


def test_a_larger_step_count_extends_the_run(short_run: tuple[Path, Path],
                                             tmp_path: Path) -> None:
    manifest = short_run[0]
    run = Path(shutil.copytree(short_run[1], tmp_path / "run"))
    # the saved best score is kept: as if step 10 had scored better than any later step will
    state = torch.load(run / "last.pt", weights_only=False)
    assert Score.from_dict(state["best"]).step == 10
    state["best"] = Score(10, {"nll": -100.0, "loss": -99.0}, (-100.0,)).to_dict()
    torch.save(state, run / "last.pt")
    best_pt = (run / "best.pt").read_bytes()
    result = CliRunner().invoke(app, ["train", "--manifest", str(manifest), "--out", str(run),
                                      "--resume", "--set", "train.steps=30", "--set",
                                      "train.eval_every=5"])
    assert result.exit_code == 0, result.output
    state = torch.load(run / "last.pt", weights_only=False)
    assert state["step"] == 30 and state["config"]["train"]["steps"] == 30
    assert yaml.safe_load((run / "config.yaml").read_text())["train"]["eval_every"] == 5
    steps = [int(line.split(",")[0]) for line in (run / "eval.csv").read_text().splitlines()[1:]]
    assert steps == [10, 15, 20, 25, 30]
    assert Score.from_dict(state["best"]).step == 10 and (run / "best.pt").read_bytes() == best_pt
    # and again without --set: the manifest's 40 steps
    train_with_overrides(manifest, [], out=run, resume=True)
    assert torch.load(run / "last.pt", weights_only=False)["step"] == 40


@pytest.mark.parametrize("setting, key", [
    ("model.embed_dim=64", "config.model.embed_dim"),
    ("model.name=geodt", "config.model.name"),
    ("prompt.length=3", "config.prompt.length"),
    ("split.seed=1", "config.split.seed"),
    ("train.batch_size=8", "config.train.batch_size"),
    ("train.learning_rate=0.01", "config.train.learning_rate"),
    ("train.seed=1", "config.train.seed"),
    ("train.cost_transform=none", "config.train.cost_transform"),
    ("train.select=rollout", "config.train.select"),
])
def test_a_change_of_model_data_or_optimization_is_refused(short_run: tuple[Path, Path],
                                                           setting: str, key: str) -> None:
    manifest, run = short_run
    cli_error(["train", "--manifest", manifest, "--out", run, "--resume", "--set", setting],
              "last.pt", key, "a resume may change only train.steps")
    assert torch.load(run / "last.pt", weights_only=False)["step"] == 10


def test_a_resume_cannot_shorten_a_run(short_run: tuple[Path, Path], tmp_path: Path) -> None:
    manifest = short_run[0]
    run = Path(shutil.copytree(short_run[1], tmp_path / "run"))
    for fewer in (5, 9):
        cli_error(["train", "--manifest", manifest, "--out", run, "--resume", "--set",
                   f"train.steps={fewer}"], "config.train.steps", "below the checkpoint's step 10")
    result = CliRunner().invoke(app, ["train", "--manifest", str(manifest), "--out", str(run),
                                      "--resume", "--set", "train.steps=10"])
    assert result.exit_code == 0 and "nothing left to train" in result.stdout


def _shift_first_mean(state: dict) -> None:
    first = state["normalization"][0]
    first["state_mean"] = [m + 1.0 for m in first["state_mean"]]


@pytest.mark.parametrize("edit, key, fragment", [
    (lambda s: s["normalization"][0].update(content_hash="0" * 64), "content_hash",
     "the run trained on other data"),
    (_shift_first_mean, "state_mean", "differs from the data's"),
    (lambda s: s["normalization"][0].update(cost_unit=123.0), "cost_unit",
     "divided cost-to-go by 123"),
    (lambda s: s["normalization"].reverse(), "normalization",
     "the manifest's datasets differ from the ones the run trained on"),
    (lambda s: s.pop("step"), "step", "missing; not a geodt checkpoint"),
], ids=["content-hash", "state-mean", "cost-unit", "task-order", "no-step"])
def test_a_checkpoint_of_other_data_is_refused(short_run: tuple[Path, Path], tmp_path: Path,
                                               edit, key: str, fragment: str) -> None:
    """A resume checks the checkpoint against the data: each dataset's content hash, state
    statistics and cost unit, the datasets' order, and that the checkpoint is one of ours."""
    manifest = short_run[0]
    run = Path(shutil.copytree(short_run[1], tmp_path / "run"))
    state = torch.load(run / "last.pt", weights_only=True)
    assert len(state["normalization"]) == 2
    edit(state)
    torch.save(state, run / "last.pt")
    cli_error(["train", "--manifest", manifest, "--out", run, "--resume"], "last.pt", key,
              fragment)


def test_changed_settings_names_each_difference() -> None:
    saved = {"train": {"steps": 10, "seed": 0}, "model": {"name": "cdt"}}
    now = {"train": {"steps": 20, "seed": 0}, "model": {"name": "cdt", "use_cost": True}}
    assert changed_settings(saved, now) == {"train.steps": (10, 20),
                                            "model.use_cost": (None, True)}
