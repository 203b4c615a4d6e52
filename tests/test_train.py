"""The trainer on tiny real datasets: data pipeline, configuration, training, resume, CLI."""

from __future__ import annotations

import math
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from typer.testing import CliRunner

from geodt.cli import app
from geodt.dataset import io
from geodt.dataset.errors import HashMismatchError, ManifestError
from geodt.dataset.manifest import entry_for_file, upsert_entry
from geodt.dataset.split import load_split
from geodt.train import trainer as trainer_module
from geodt.train.config import DataConfig, resolve
from geodt.train.data import MultiTaskData
from geodt.train.models import Model
from geodt.train.models.common import TEMPERATURE_PARAMETER
from geodt.train.trainer import train_with_overrides
from tests.conftest import TINY_DATA, cli_error, csv_rows, make_manifest, tiny_sections


@pytest.mark.parametrize("key, value, error", [
    ("content_hash", "0" * 64, HashMismatchError),
    ("episodes", 999, ManifestError),
    ("obs_dim", 9, ManifestError),
    ("env_id", "SafetyAntRun-v0", ManifestError),
    ("kappa", 0, ManifestError),  # a manifest's kappa may be 0; training divides by it
])
def test_a_wrong_entry_stops_before_any_split_is_saved(tmp_path: Path, car_files, key: str,
                                                       value, error: type) -> None:
    manifest = make_manifest(tmp_path, car_files)
    raw = yaml.safe_load(manifest.read_text())
    raw["datasets"][1][key] = value
    manifest.write_text(yaml.safe_dump(raw))
    with pytest.raises(error, match=rf"{raw['datasets'][1]['id']}\.{key}"):
        MultiTaskData(manifest)
    assert not manifest.with_name("car.splits.json").exists()


def test_batches_mix_tasks_equally_with_padded_dims(tmp_path: Path, car_files) -> None:
    data = MultiTaskData(make_manifest(tmp_path, car_files), options=DataConfig(**TINY_DATA))
    assert (data.state_dim, data.act_dim) == (8, 2)
    batch = data.sample(10, context=6, prompt=5, rng=np.random.default_rng(0))
    real_dims = batch["state_dim_mask"].sum(axis=1)
    assert list(real_dims) == [7] * 5 + [8] * 5  # equal draws, no task id anywhere
    assert np.all(batch["states"][:5, :, 7] == 0) and np.all(batch["prompt_states"][:5, :, 7] == 0)
    assert batch["states"].shape == (10, 6, 8) and batch["prompt_states"].shape == (10, 5, 8)
    assert np.all(batch["cost_scale"] == 1.0)  # cost-to-go is fed in units of kappa
    run = data.tasks[0]
    train_steps = np.concatenate([np.arange(s, s + n) for s, n in
                                  zip(run.train.starts, run.train.lengths, strict=True)])
    states = io.read(car_files["SafetyCarRun-v0"]).columns["observations"][train_steps]
    assert np.allclose(run.state_mean, states.mean(axis=0), atol=1e-5)
    assert (tmp_path / "car.splits.json").exists()


def test_the_train_table_holds_only_the_train_episodes(tmp_path: Path, car_files) -> None:
    """The held-out episodes stay unseen: neither training windows nor the state statistics
    come from them (the split's indices read back from its file, the steps from the dataset)."""
    manifest = make_manifest(tmp_path, car_files)
    data = MultiTaskData(manifest, options=DataConfig(**TINY_DATA))  # per task: one task's steps
    for task in data.tasks:
        split = load_split(manifest, task.entry.id, task.entry.content_hash)
        assert split.eval and not set(split.eval) & set(split.train)  # episodes held out
        recorded = io.read(car_files[task.entry.env_id])
        assert task.train.episodes.tolist() == split.train
        assert task.train.starts.tolist() == recorded.starts[split.train].tolist()
        assert task.window_table("train").episodes.tolist() == split.train
        assert task.eval.episodes.tolist() == split.eval
        steps = np.concatenate([np.arange(recorded.starts[i], recorded.ends[i])
                                for i in split.train])
        states = recorded.columns["observations"][steps].astype(np.float64)
        assert np.allclose(task.state_mean, states.mean(axis=0), atol=1e-5)


def test_config_layers(tmp_path: Path, car_files) -> None:
    config = resolve({"model": {"name": "pdt"}, "train": {"steps": 7}}, ["train.steps=9",
                                                                          "model.use_cost=true"])
    model = config.model.settings
    assert (model["n_heads"], config.model.context, config.train.grad_clip) == (1, 20, 0.5)
    assert (config.train.steps, model["use_cost"]) == (9, True)
    assert resolve({"model": {"name": "cdt"}}, []).model.context == 10
    with pytest.raises(ManifestError, match="model.protoypes"):
        resolve({}, ["model.protoypes=0"])
    with pytest.raises(ManifestError, match="unknown setting for cdt"):
        resolve({"model": {"name": "cdt"}}, ["model.prototypes=0"])
    with pytest.raises(ManifestError, match="train.steps"):
        resolve({}, ["train.steps=many"])


def test_missing_data_and_hash_mismatch_say_what_to_do(tmp_path: Path, car_files) -> None:
    manifest = make_manifest(tmp_path, car_files)
    raw = yaml.safe_load(manifest.read_text())
    raw["datasets"].append({"id": "car-reach", "env_id": "SafetyCarReach-v0", "robot": "car",
                            "task": "reach"})
    manifest.write_text(yaml.safe_dump(raw))
    with pytest.raises(ManifestError, match="geodt collect --robot car --task reach"):
        MultiTaskData(manifest)
    raw["datasets"].pop()
    raw["datasets"][0]["content_hash"] = "0" * 64
    manifest.write_text(yaml.safe_dump(raw))
    with pytest.raises(HashMismatchError, match="content hash"):
        MultiTaskData(manifest)


# The random policy's actions are uniform on [-1, 1]: no policy predicts them, and the best
# Gaussian fit (mean 0, variance 1/3) has nll 0.5 * log(2 pi e / 3) per action dim.
UNIFORM_NLL = 2 * 0.5 * math.log(2 * math.pi * math.e / 3)  # 1.739 for Car's 2 action dims


@pytest.mark.parametrize("model", ["geodt", "cdt", "pdt"])
def test_training_fits_the_random_actions(tmp_path: Path, car_files, model: str) -> None:
    manifest = make_manifest(tmp_path, car_files, **tiny_sections(model, steps=60))
    result = train_with_overrides(manifest, [], out=tmp_path / "run")
    rows = (tmp_path / "run" / "train.csv").read_text().splitlines()
    header = rows[0].split(",")
    losses = [float(r.split(",")[header.index("loss/total")]) for r in rows[1:]]
    nll = {int(r["step"]): float(r["nll"]) for r in csv_rows(tmp_path / "run" / "eval.csv")}
    assert list(nll) == [20, 40, 60] and result.steps == 60
    # eval-split nll (seed 0): 2.12 -> 1.78 GeoDT, 2.14 -> 1.82 CDT, 2.28 -> 1.81 PDT
    assert nll[60] < nll[20] - 0.25
    assert UNIFORM_NLL - 0.05 < nll[60] < UNIFORM_NLL + 0.12
    assert result.last_loss == pytest.approx(losses[-1])
    assert {"lr", "samples_per_s", "sampling_share"} <= set(header)
    if model == "geodt":
        assert {"gate/mean", "proto/usage_entropy", "loss/geo"} <= set(header)
    assert (tmp_path / "run" / "best.pt").exists() and (tmp_path / "run" / "last.pt").exists()


def test_resume_equals_uninterrupted(tmp_path: Path, car_files) -> None:
    manifest = make_manifest(tmp_path, car_files, **tiny_sections(steps=20,
                                                                  checkpoint_every=10))
    train_with_overrides(manifest, [], out=tmp_path / "straight")
    train_with_overrides(manifest, ["train.steps=10"], out=tmp_path / "split")
    # extended to the manifest's 20 steps (and logged more often: that may change too)
    train_with_overrides(manifest, ["train.log_every=5"], out=tmp_path / "split", resume=True)
    a = torch.load(tmp_path / "straight" / "last.pt", weights_only=False)["model"]
    b = torch.load(tmp_path / "split" / "last.pt", weights_only=False)["model"]
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key


def test_snapshots_keep_the_checkpoint_of_their_steps(tmp_path: Path, car_files) -> None:
    """`train.snapshot_every` keeps step-N.pt at each N-th step: the state of that step (what a
    run of N steps ends with), kept beside last.pt; extending the run adds the later ones."""
    manifest = make_manifest(tmp_path, car_files, **tiny_sections(steps=20,
                                                                  checkpoint_every=5))
    run = tmp_path / "long"
    train_with_overrides(manifest, ["train.snapshot_every=10"], out=run)
    assert sorted(p.name for p in run.glob("step-*.pt")) == ["step-10.pt", "step-20.pt"]
    first, second = (torch.load(run / f"step-{n}.pt", weights_only=False)["model"]
                     for n in (10, 20))
    assert any(not torch.equal(first[k], second[k]) for k in first)  # the check below can bite
    train_with_overrides(manifest, ["train.steps=10"], out=tmp_path / "short")
    for snapshot, other in (("step-10.pt", tmp_path / "short" / "last.pt"),
                            ("step-20.pt", run / "last.pt")):
        kept = torch.load(run / snapshot, weights_only=False)
        assert kept["step"] == int(snapshot[5:7])
        reference = torch.load(other, weights_only=False)["model"]
        assert all(torch.equal(kept["model"][k], reference[k]) for k in reference), snapshot
    train_with_overrides(manifest, ["train.steps=30", "train.snapshot_every=15"], out=run,
                         resume=True)
    assert sorted(p.name for p in run.glob("step-*.pt")) == ["step-10.pt", "step-20.pt",
                                                             "step-30.pt"]


def test_cli_prints_and_saves_resolved_config(tmp_path: Path, car_files) -> None:
    manifest = make_manifest(tmp_path, car_files, **tiny_sections(steps=10))
    out = tmp_path / "cli-run"
    result = CliRunner().invoke(app, ["train", "--manifest", str(manifest), "--set",
                                      "model.prototypes=0", "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert '"prototypes": 0' in result.stdout
    assert yaml.safe_load((out / "config.yaml").read_text())["model"]["prototypes"] == 0
    again = CliRunner().invoke(app, ["train", "--manifest", str(manifest), "--out", str(out)])
    assert again.exit_code == 2 and "--resume" in again.stderr


@pytest.fixture
def tiny_run(tmp_path: Path, car_files) -> tuple[Path, Path]:
    """(manifest, run folder) of a 20-step run checkpointed at 10 and 20, logged every 5."""
    manifest = make_manifest(tmp_path, car_files, **tiny_sections(
        steps=20, checkpoint_every=10, log_every=5, eval_every=10))
    train_with_overrides(manifest, [], out=tmp_path / "run")
    return manifest, tmp_path / "run"


@pytest.mark.parametrize("damage, fragment", [
    (lambda p: p.write_bytes(p.read_bytes()[:len(p.read_bytes()) // 2]), "not a readable"),
    (lambda p: p.write_bytes(b""), "not a readable"),
    (lambda p: p.write_bytes(bytes(range(256)) * 20), "not a readable"),
    (lambda p: torch.save({"a": 1}, p), "model: missing; not a geodt checkpoint"),
    (lambda p: torch.save([1, 2], p), "holds a list"),
], ids=["truncated", "empty", "random", "other-dict", "list"])
def test_damaged_checkpoints_are_one_error(tiny_run: tuple[Path, Path], damage,
                                           fragment: str) -> None:
    manifest, run = tiny_run
    damage(run / "last.pt")
    cli_error(["train", "--manifest", manifest, "--out", run, "--resume"], "last.pt", fragment)
    cli_error(["eval", run, "--checkpoint", "last", "--episodes", "1", "--seed", "0"],
              "last.pt", fragment)


def test_resume_refuses_other_data_and_keeps_the_folder(tiny_run: tuple[Path, Path],
                                                        tmp_path: Path, car_files) -> None:
    manifest, run = tiny_run
    config = (run / "config.yaml").read_text()
    # another run's checkpoint on other data: one task only
    (tmp_path / "one").mkdir()
    other = make_manifest(tmp_path / "one", {"SafetyCarRun-v0": car_files["SafetyCarRun-v0"]},
                          **tiny_sections(steps=20, checkpoint_every=10, log_every=5,
                                          eval_every=10))
    train_with_overrides(other, [], out=tmp_path / "other")
    (run / "last.pt").write_bytes((tmp_path / "other" / "last.pt").read_bytes())
    cli_error(["train", "--manifest", manifest, "--out", run, "--resume"], "last.pt",
              "normalization")
    # a refused resume leaves config.yaml as it was
    cli_error(["train", "--manifest", manifest, "--out", run, "--resume", "--set",
               "train.learning_rate=0.01"], "config.train.learning_rate")
    assert (run / "config.yaml").read_text() == config


def test_a_refused_resume_leaves_the_splits_file(tmp_path: Path, car_files) -> None:
    sections = tiny_sections(steps=10, checkpoint_every=10)
    manifest = make_manifest(tmp_path, {"SafetyCarRun-v0": car_files["SafetyCarRun-v0"]},
                             **sections)
    train_with_overrides(manifest, [], out=tmp_path / "run")
    splits = manifest.with_name("car.splits.json")
    before = splits.read_text()
    upsert_entry(manifest, entry_for_file(car_files["SafetyCarCircle-v0"], "carcircle-v0"))
    cli_error(["train", "--manifest", manifest, "--out", tmp_path / "run", "--resume"],
              "normalization")
    assert splits.read_text() == before


def test_resume_drops_log_rows_after_the_checkpoint(tiny_run: tuple[Path, Path]) -> None:
    manifest, run = tiny_run
    state = torch.load(run / "last.pt", weights_only=False)
    assert state["step"] == 20
    # as if interrupted at step 15 after the step-10 checkpoint, mid-way through a log row
    train_csv = (run / "train.csv").read_bytes().decode().splitlines(keepends=True)
    # the step-15 row cut to its first character, "1": a step the checkpoint's 10 would keep
    (run / "train.csv").write_bytes(("".join(train_csv[:3]) + train_csv[3][:1]).encode())
    eval_csv = (run / "eval.csv").read_text().splitlines(keepends=True)
    shutil.copy(run / "last.pt", run / "final.pt")
    older = torch.load(run / "final.pt", weights_only=False)
    older["step"] = 10  # rewinding only the counter is enough to check the logs
    torch.save(older, run / "last.pt")
    train_with_overrides(manifest, [], out=run, resume=True)
    steps = [int(line.split(",")[0]) for line in (run / "train.csv").read_text().splitlines()[1:]]
    assert steps == [5, 10, 15, 20]
    evals = [int(line.split(",")[0]) for line in (run / "eval.csv").read_text().splitlines()[1:]]
    assert evals == [10, 20] and len(eval_csv) == 3
    for name in ("train.csv", "eval.csv"):  # one line ending throughout (the csv module's)
        raw = (run / name).read_bytes()
        assert raw.count(b"\r\n") == raw.count(b"\n"), name


def test_train_out_must_be_a_usable_folder(tmp_path: Path, car_files) -> None:
    manifest = make_manifest(tmp_path, car_files, **tiny_sections(steps=10))
    (tmp_path / "afile").write_text("x")
    cli_error(["train", "--manifest", manifest, "--out", tmp_path / "afile"], "is a file")
    cli_error(["train", "--manifest", manifest, "--out", tmp_path / "afile" / "run"],
              "cannot create the run folder")
    # what an interrupted run leaves before its first checkpoint is not trained over
    (tmp_path / "left").mkdir()
    (tmp_path / "left" / "train.csv").write_text("step,loss\n5,1.0\n")
    cli_error(["train", "--manifest", manifest, "--out", tmp_path / "left"], "holds a run",
              "train.csv")
    cli_error(["train", "--manifest", manifest, "--out", tmp_path / "left", "--resume"],
              "nothing to resume")


@pytest.mark.slow
def test_torchrun_two_cpu_processes(tmp_path: Path, car_files) -> None:
    manifest = make_manifest(tmp_path, car_files, **tiny_sections(steps=10))
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    command = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
               "-m", "geodt", "train", "--manifest", str(manifest), "--out", str(tmp_path / "ddp")]
    subprocess.run(command, check=True, env=env, timeout=300)
    assert torch.load(tmp_path / "ddp" / "last.pt", weights_only=False)["step"] == 10


def test_warmup_rises_linearly_from_the_first_step() -> None:
    """The first step already runs at 1 / warmup of the rate, the warmup-th at the full rate."""
    param = torch.nn.Parameter(torch.zeros(1))
    optimizer = torch.optim.AdamW([param], lr=1.0)
    schedule = trainer_module.warmup_schedule(optimizer, 4)
    rates = []
    for _ in range(6):
        rates.append(optimizer.param_groups[0]["lr"])
        optimizer.step()
        schedule.step()
    assert rates == pytest.approx([0.25, 0.5, 0.75, 1.0, 1.0, 1.0])


class _RecordedTrainer(trainer_module.Trainer):
    """The trainer `train` builds, kept for the test to look at."""

    made: list[trainer_module.Trainer] = []

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.made.append(self)


@pytest.mark.parametrize("clip", [0.5, 0.0])
def test_gradients_are_clipped_without_the_temperature(tmp_path: Path, car_files,
                                                       monkeypatch: pytest.MonkeyPatch,
                                                       clip: float) -> None:
    """Every step clips the gradient norm of every parameter but the entropy temperature to
    train.grad_clip (0 turns clipping off), and calls the model's after_step once."""
    calls: list[tuple[list[int], float]] = []
    clip_norm = torch.nn.utils.clip_grad_norm_

    def recording_clip(params, max_norm, *args, **kwargs):
        params = list(params)
        calls.append(([id(p) for p in params], max_norm))
        return clip_norm(params, max_norm, *args, **kwargs)

    after_steps = []
    monkeypatch.setattr(torch.nn.utils, "clip_grad_norm_", recording_clip)
    monkeypatch.setattr(Model, "after_step", lambda self: after_steps.append(1))
    monkeypatch.setattr(_RecordedTrainer, "made", [])
    monkeypatch.setattr(trainer_module, "Trainer", _RecordedTrainer)
    manifest = make_manifest(tmp_path, car_files, **tiny_sections(steps=3, grad_clip=clip))
    train_with_overrides(manifest, [], out=tmp_path / "run")
    model = _RecordedTrainer.made[0].model
    named = dict(model.named_parameters())
    assert TEMPERATURE_PARAMETER in {name.rsplit(".", 1)[-1] for name in named}
    expected = [id(p) for name, p in named.items()
                if name.rsplit(".", 1)[-1] != TEMPERATURE_PARAMETER]
    if clip == 0:
        assert calls == []
    else:
        assert len(calls) == 3
        assert all(sorted(ids) == sorted(expected) and norm == clip for ids, norm in calls)
    assert len(after_steps) == 3


def test_the_last_step_is_checkpointed_and_scored_off_the_intervals(tmp_path: Path,
                                                                     car_files) -> None:
    """A run of 7 steps checkpointed and scored every 5 still ends with both at step 7."""
    manifest = make_manifest(tmp_path, car_files, **tiny_sections(
        steps=7, checkpoint_every=5, eval_every=5, log_every=5))
    train_with_overrides(manifest, [], out=tmp_path / "run")
    assert torch.load(tmp_path / "run" / "last.pt", weights_only=True)["step"] == 7
    assert [int(row["step"]) for row in csv_rows(tmp_path / "run" / "eval.csv")] == [5, 7]
    assert [int(row["step"]) for row in csv_rows(tmp_path / "run" / "train.csv")] == [5, 7]


def test_a_trainer_scores_the_same_held_out_batch_every_time(tmp_path: Path, car_files) -> None:
    """The held-out terms of a model that draws in its loss (BCQ-L's VAE) are the same at two
    evaluations of the same weights, whatever training drew between them."""
    sections = tiny_sections("bcql", steps=2)
    sections["model"] = {"name": "bcql"}
    manifest = make_manifest(tmp_path, car_files, **sections)
    config = trainer_module.load_config(manifest, [])
    trainer = trainer_module.Trainer(manifest, config, tmp_path / "run",
                                     rollout_scorer=lambda _: {"reward": 0.0, "cost": 0.0})
    trainer.train_step()
    first = trainer.eval_terms()
    torch.rand(100)  # training's stream moves on
    assert trainer.eval_terms() == first


def test_a_timestep_embedding_shorter_than_a_task_is_refused(tmp_path: Path, car_files) -> None:
    """CarCircle's episodes run to 300 steps: an embedding of 299 rows would fold its last step
    into the one before, so the run is refused before anything is written; 300 rows train."""
    manifest = make_manifest(tmp_path, car_files, **tiny_sections("cdt", steps=2))
    with pytest.raises(ManifestError, match=r"^.*model\.max_timestep: 299, but carcircle-v0's "
                                            r"episodes run to 300 steps; set "
                                            r"model\.max_timestep to at least 300$"):
        train_with_overrides(manifest, ["model.max_timestep=299"], out=tmp_path / "short")
    assert not (tmp_path / "short" / "train.csv").exists()
    cli_error(["train", "--manifest", manifest, "--set", "model.max_timestep=299", "--out",
               tmp_path / "cli"], "model.max_timestep: 299, but carcircle-v0's episodes")
    result = train_with_overrides(manifest, ["model.max_timestep=300"], out=tmp_path / "fits")
    assert result.steps == 2


def test_the_first_batch_is_checked_against_the_models_contract(tmp_path: Path, car_files,
                                                               monkeypatch) -> None:
    """A data path that hands the model a wrong batch is named by its field at the first step."""
    manifest = make_manifest(tmp_path, car_files, **tiny_sections("cdt", steps=2))
    sample = MultiTaskData.sample

    def wrong_horizon(self, *args, **kwargs):
        return {**sample(self, *args, **kwargs), "horizon": np.zeros(16, np.int64)}

    monkeypatch.setattr(MultiTaskData, "sample", wrong_horizon)
    with pytest.raises(ValueError, match="^horizon: every time limit must be >= 1$"):
        train_with_overrides(manifest, [], out=tmp_path / "run")
