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
    cli_error(["train", "--manifest", manifest, "--out", run, "--resume", "--set",
               "train.steps=5"], "config.train.steps", "below the checkpoint's step 10")
    result = CliRunner().invoke(app, ["train", "--manifest", str(manifest), "--out", str(run),
                                      "--resume", "--set", "train.steps=10"])
    assert result.exit_code == 0 and "nothing left to train" in result.stdout


def test_changed_settings_names_each_difference() -> None:
    saved = {"train": {"steps": 10, "seed": 0}, "model": {"name": "cdt"}}
    now = {"train": {"steps": 20, "seed": 0}, "model": {"name": "cdt", "use_cost": True}}
    assert changed_settings(saved, now) == {"train.steps": (10, 20),
                                            "model.use_cost": (None, True)}
