"""The model registry: every entry's defaults, the names config accepts, and a model registered
from outside the package trained, evaluated and reported through the CLI."""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest
import torch
import yaml
from torch import Tensor, nn
from typer.testing import CliRunner

from geodt.cli import app
from geodt.collect.random_policy import record_random_episodes
from geodt.dataset import io
from geodt.dataset.errors import ManifestError
from geodt.report.labels import method_labels
from geodt.train.config import resolve
from geodt.train.models import MODELS, Model, ModelEntry, register_model
from geodt.train.models.batch import ModelBatch, ModelOutput
from geodt.train.models.common import masked_mean, parameter_groups
from geodt.train.models.registry import build_model
from tests.conftest import make_manifest

runner = CliRunner()
RUN, CIRCLE = "SafetyCarRun-v0", "SafetyCarCircle-v0"

# The per-model defaults as train/config.py's tables held them before the registry.
OLD_TRAINER_DEFAULTS = {
    "geodt": {"prompt": 20, "grad_clip": 0.25},
    "cdt": {"prompt": 0, "grad_clip": 0.25},
    "pdt": {"prompt": 20, "grad_clip": 0.50},
    "bc_all": {"prompt": 0, "grad_clip": 0.0},
    "bc_safe": {"prompt": 0, "grad_clip": 0.0},
    "bcql": {"prompt": 0, "grad_clip": 0.0},
    "cpq": {"prompt": 0, "grad_clip": 0.0},
}
# The four baselines registered after the tables: step models with critics, like BCQ-L and CPQ.
NEW_CRITIC_MODELS = {"lspc": "LSPC", "softmod": "SoftMod", "fisor": "FISOR", "o3srl": "O3SRL"}
OLD_TRAINER_DEFAULTS.update({name: {"prompt": 0, "grad_clip": 0.0} for name in NEW_CRITIC_MODELS})
OLD_TRAIN_DEFAULTS = {
    "bc_all": {"weight_decay": 0.0, "warmup_steps": 0, "cost_transform": "none"},
    "bc_safe": {"weight_decay": 0.0, "warmup_steps": 0, "cost_transform": "none"},
    "bcql": {"weight_decay": 0.0, "warmup_steps": 0, "cost_transform": "none",
             "select": "rollout"},
    "cpq": {"weight_decay": 0.0, "warmup_steps": 0, "cost_transform": "none",
            "select": "rollout"},
}
OLD_TRAIN_DEFAULTS.update({name: OLD_TRAIN_DEFAULTS["cpq"] for name in NEW_CRITIC_MODELS})
OLD_DATA_DEFAULTS = {  # CDT's OSRL data side (linear weighting, relabelling) is a setting now
    "bc_safe": {"safe_only": True},
}
LABELS = {"geodt": "GeoDT", "cdt": "CDT", "pdt": "PDT", "bc_all": "BC-All", "bc_safe": "BC-Safe",
          "bcql": "BCQ-L", "cpq": "CPQ", **NEW_CRITIC_MODELS}
HELD_OUT = {"geodt": "loss/nll", "cdt": "loss/nll", "pdt": "loss/nll", "bc_all": "loss/mse",
            "bc_safe": "loss/mse", "bcql": None, "cpq": None,
            **dict.fromkeys(NEW_CRITIC_MODELS)}


def test_every_entry_holds_the_old_tables_values() -> None:
    assert list(MODELS) == ["geodt", "cdt", "pdt", "bc_all", "bc_safe", "bcql", "cpq",
                            *NEW_CRITIC_MODELS]
    for name, entry in MODELS.items():
        assert entry.name == name and entry.label == LABELS[name]
        assert {"prompt": entry.prompt_length, "grad_clip": entry.grad_clip} == \
            OLD_TRAINER_DEFAULTS[name]
        assert dict(entry.train_defaults) == OLD_TRAIN_DEFAULTS.get(name, {})
        assert dict(entry.data_defaults) == OLD_DATA_DEFAULTS.get(name, {})
        assert entry.held_out_term == HELD_OUT[name]
    assert MODELS["bc_all"].model_class is MODELS["bc_safe"].model_class


@pytest.mark.parametrize("name", list(OLD_TRAINER_DEFAULTS))
def test_resolve_applies_the_entry_defaults(name: str) -> None:
    config = resolve({"model": {"name": name}}, []).to_dict()
    assert config["prompt"]["length"] == OLD_TRAINER_DEFAULTS[name]["prompt"]
    assert config["train"]["grad_clip"] == OLD_TRAINER_DEFAULTS[name]["grad_clip"]
    assert isinstance(config["train"]["grad_clip"], float)
    for key, value in OLD_TRAIN_DEFAULTS.get(name, {}).items():
        assert config["train"][key] == value, key
    for key, value in OLD_DATA_DEFAULTS.get(name, {}).items():
        assert config["data"][key] == value, key
    # the manifest still wins over the entry
    assert resolve({"model": {"name": name}, "prompt": {"length": 3}}, []).prompt.length == 3


def test_a_name_missing_from_models_is_refused() -> None:
    message = ("model.name: 'linear'; expected one of geodt, cdt, pdt, bc_all, bc_safe, bcql, "
               "cpq, lspc, softmod, fisor, o3srl")
    with pytest.raises(ManifestError) as refused:
        resolve({}, ["model.name=linear"])
    assert str(refused.value) == message


# --- a model from outside the package -------------------------------------------------------


@dataclass
class LinearConfig:
    """A linear policy's settings; the trainer fills in the data dims."""

    state_dim: int
    act_dim: int
    gain: float = 1.0


class LinearPolicy(Model):
    """tanh(gain * W s): the action of each step from its state alone."""

    config_class = LinearConfig
    updates: list[int] = []  # one entry per `after_step` call, across instances

    def __init__(self, config: LinearConfig) -> None:
        super().__init__()
        self.config = config
        self.linear = nn.Linear(config.state_dim, config.act_dim)

    def forward(self, batch: ModelBatch, last_only: bool = False) -> ModelOutput:
        mean = torch.tanh(self.config.gain * self.linear(batch.states))
        return ModelOutput(action_mean=mean, action_log_std=torch.zeros_like(mean))

    def loss(self, batch: ModelBatch) -> tuple[Tensor, dict[str, Tensor]]:
        errors = (self.forward(batch).action_mean - batch.actions).pow(2).mean(-1)
        mse = masked_mean(errors, batch.mask)
        return mse, {"loss/mse": mse.detach(), "loss/total": mse.detach()}

    def after_step(self) -> None:
        LinearPolicy.updates.append(1)


LINEAR = ModelEntry("linear", LinearPolicy, "Linear", prompt_length=0, grad_clip=0.0,
                    train_defaults={"weight_decay": 0.0, "warmup_steps": 0},
                    held_out_term="loss/mse")


@pytest.fixture
def linear_model() -> Iterator[ModelEntry]:
    """The linear policy registered as "linear" for one test, and unregistered after it."""
    entry = register_model(LINEAR)
    LinearPolicy.updates.clear()
    try:
        yield entry
    finally:
        del MODELS[entry.name]


def test_the_report_lists_models_in_table_1s_order(linear_model: ModelEntry) -> None:
    """Rows follow the entries' `table_row` (Table 1's order, not registration order); a model
    registered without one comes last."""
    assert list(MODELS)[3:5] == ["bc_all", "bc_safe"]  # registered before the Q-learners
    assert list(method_labels()) == ["geodt", "cdt", "pdt", "bcql", "cpq", "bc_all", "bc_safe",
                                     *NEW_CRITIC_MODELS, "linear"]


def test_register_model_refuses_what_cannot_work(linear_model: ModelEntry) -> None:
    with pytest.raises(ValueError, match="registered already"):
        register_model(LINEAR)
    with pytest.raises(ValueError, match="select='rollout'"):
        register_model(ModelEntry("linear2", LinearPolicy, "L2", 0, 0.0, held_out_term=None))
    with pytest.raises(TypeError, match="not a geodt.train.models.base.Model"):
        register_model(ModelEntry("plain", nn.Linear, "Plain", 0, 0.0))  # type: ignore[arg-type]
    assert "linear2" not in MODELS and "plain" not in MODELS


def test_the_base_hooks_default_to_the_shared_behaviour(linear_model: ModelEntry) -> None:
    model = build_model("linear", {"state_dim": 3, "act_dim": 2})
    assert isinstance(model, LinearPolicy) and not model.reuses_prompt
    assert model.encode_prompt(None) is None  # type: ignore[arg-type]
    ours = [(g["weight_decay"], len(g["params"])) for g in model.optimizer_groups(0.1)]
    shared = [(g["weight_decay"], len(g["params"])) for g in parameter_groups(model, 0.1)]
    assert ours == shared == [(0.1, 1), (0.0, 1)]  # the weight decays, the bias does not


@pytest.fixture(scope="module")
def car_manifest(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two Car tasks of 4 random episodes each, trained on by the linear policy."""
    folder = tmp_path_factory.mktemp("registry-data")
    files = {}
    for env_id in (RUN, CIRCLE):
        files[env_id] = folder / f"{env_id}.hdf5"
        io.write(files[env_id], record_random_episodes(env_id, 4, seed=5))
    return make_manifest(folder, files, model={"name": "linear", "gain": 0.5},
                         train={"steps": 20, "batch_size": 16, "log_every": 10,
                                "eval_every": 10, "checkpoint_every": 10,
                                "learning_rate": 1e-2})


def test_a_registered_model_trains_evaluates_and_reports(linear_model: ModelEntry,
                                                         car_manifest: Path,
                                                         tmp_path: Path) -> None:
    run = tmp_path / "run"
    trained = runner.invoke(app, ["train", "--manifest", str(car_manifest), "--out", str(run)])
    assert trained.exit_code == 0, trained.output
    config = yaml.safe_load((run / "config.yaml").read_text())
    assert config["model"] == {"name": "linear", "gain": 0.5}
    assert (config["prompt"]["length"], config["train"]["grad_clip"]) == (0, 0.0)
    assert (config["train"]["weight_decay"], config["train"]["warmup_steps"]) == (0.0, 0)
    assert len(LinearPolicy.updates) == 20  # the trainer's hook after every step
    assert (run / "eval.csv").read_text().splitlines()[0] == "step,mse,loss"

    evaluated = runner.invoke(app, ["eval", str(run), "--episodes", "2", "--seed", "0",
                                    "--envs", "2"])
    assert evaluated.exit_code == 0, evaluated.output
    result = json.loads((run / "eval" / "eval.json").read_text())
    assert result["model"] == "linear" and result["model_settings"] == {"gain": 0.5}
    assert sorted(result["tasks_trained"]) == sorted([RUN, CIRCLE])
    assert [len(result["tasks"][t]["episodes"]) for t in (RUN, CIRCLE)] == [2, 2]

    out = tmp_path / "report"
    reported = runner.invoke(app, ["report", str(run), "--out", str(out)])
    assert reported.exit_code == 0, reported.output
    text = (out / "report.md").read_text()
    table = text.split("### Table 1: multi-task performance", 1)[1].split("###", 1)[0]
    [row] = [line for line in table.splitlines() if line.startswith("| Linear |")]
    reward = result["tasks"][RUN]["normalized_reward"]["mean"]
    assert f"{reward:.2f}" in row
