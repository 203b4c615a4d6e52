"""Training configuration: sections that are not mappings and settings out of bounds are refused,
naming `section.key`, whether they come from the manifest or from `--set`."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml
from typer.testing import CliRunner

from geodt.cli import app
from geodt.core.parsing import split_override
from geodt.dataset.errors import ManifestError
from geodt.dataset.manifest import parse_manifest
from geodt.train.config import resolve
from geodt.train.models import CDTConfig
from geodt.train.models.batch import cost_transform_problem
from geodt.train.trainer import load_config

MANIFESTS = sorted(Path(__file__).resolve().parent.parent.joinpath("manifests").glob("*.yaml"))


def refused(sections: dict, overrides: list[str], key: str) -> str:
    """Resolve; return the message of the ManifestError it must raise naming `key`."""
    with pytest.raises(ManifestError) as caught:
        resolve(sections, overrides)
    assert caught.value.key == key, caught.value
    return caught.value.reason


@pytest.mark.parametrize("section", ["model", "train", "split", "prompt"])
@pytest.mark.parametrize("value", [[1, 2], 5, "fast"], ids=["list", "int", "str"])
def test_a_section_that_is_not_a_mapping_is_refused(section: str, value) -> None:
    assert "expected a mapping" in refused({section: value}, [], section)
    assert "expected a mapping" in refused({}, [f"{section}={value!r}"], section)


def test_an_empty_section_and_the_manifest_description_are_fine() -> None:
    config = resolve({"train": None, "model": None, "name": "car", "description": "x"}, [])
    assert config.train.steps == 100_000 and config.model.name == "geodt"


BAD_VALUES = [
    ("train.batch_size", -1), ("train.batch_size", 0), ("train.steps", 0),
    ("train.learning_rate", 0), ("train.learning_rate", -1e-4), ("train.learning_rate", ".nan"),
    ("train.weight_decay", -1), ("train.warmup_steps", -1), ("train.grad_clip", -0.5),
    ("train.reward_scale", 0), ("train.seed", -1), ("train.log_every", 0),
    ("train.checkpoint_every", 0), ("train.eval_every", 0), ("train.diagnostic_every", 0),
    ("train.cost_transform", "log"), ("train.steps", "true"), ("train.steps", "null"),
    ("train.learning_rate", ".inf"), ("split.eval_fraction", 1), ("split.eval_fraction", -0.1),
    ("split.seed", -1), ("prompt.length", -1), ("prompt.length", 0),
    ("model.embed_dim", 0), ("model.embed_dim", 100), ("model.n_layers", 0),
    ("model.n_heads", -8), ("model.context", 0), ("model.dropout", 1), ("model.dropout", ".nan"),
    ("model.max_timestep", 0), ("model.prototypes", 1), ("model.alpha", 0),
    ("model.hidden_dim", 0), ("model.hidden_dim", "wide"), ("model.lambda_geo", -1),
    ("train.steps", 2.5), ("train.batch_size", 64.5), ("data.augment", -0.5),
    ("data.augment_headroom", -0.01), ("data.state_norm", "global"),
]


@pytest.mark.parametrize("key,value", BAD_VALUES, ids=[f"{k}={v}" for k, v in BAD_VALUES])
def test_bad_values_are_refused_from_the_manifest_and_from_set(key: str, value) -> None:
    section, name = key.split(".")
    refused({section: {name: yaml.safe_load(str(value))}}, [], key)
    refused({}, [f"{key}={value}"], key)


@pytest.mark.parametrize("key,value", [("prompt.length", -1), ("model.cost_loss_weight", -1),
                                       ("model.embed_dim", 100)])
def test_cdt_checks_its_own_settings(key: str, value) -> None:
    refused({"model": {"name": "cdt"}}, [f"{key}={value}"], key)


def test_cdt_takes_no_prompt_and_limits_hold_at_their_bounds() -> None:
    config = resolve({"model": {"name": "cdt"}}, ["prompt.length=0", "train.warmup_steps=0",
                                                  "split.eval_fraction=0", "model.dropout=0"])
    assert (config.prompt.length, config.train.warmup_steps) == (0, 0)


@pytest.mark.parametrize("item", ["train.steps=[", "train=5 train.steps=1", "model.name.x=1"])
def test_malformed_overrides_are_refused(item: str) -> None:
    with pytest.raises(ManifestError, match=r"--set|model\.name"):
        resolve({}, item.split())


@pytest.mark.parametrize("item,key,reason", [
    ("=3", "--set", "'=3'; expected section.key=value"),
    ("train.steps", "--set", "'train.steps'; expected section.key=value"),
    # a key without a section reaches the settings, which name it
    ("steps=3", "steps", "unknown setting; known: split, prompt, model, train, data"),
])
def test_set_items_are_refused_with_their_messages(item: str, key: str, reason: str) -> None:
    assert refused({}, [item], key) == reason


@pytest.mark.parametrize("item,dotted,expected", [
    (" train.steps =5", True, ("train.steps", "5")), ("model=x", False, ("model", "x")),
    ("a.b=c=d", True, ("a.b", "c=d")),
    ("model=x", True, "'model=x'; expected section.key=value"),
    ("=x", False, "'=x'; expected section.key=value"),
    ("train.steps", False, "'train.steps'; expected section.key=value"),
])
def test_split_override_with_and_without_a_section(item: str, dotted: bool,
                                                   expected: tuple | str) -> None:
    if isinstance(expected, tuple):
        assert split_override(item, dotted) == expected
        return
    with pytest.raises(ValueError) as caught:
        split_override(item, dotted)
    assert str(caught.value) == expected


@pytest.mark.parametrize("manifest", MANIFESTS, ids=[m.name for m in MANIFESTS])
@pytest.mark.parametrize("model", ["geodt", "cdt", "pdt"])
def test_the_shipped_manifests_resolve_for_every_model(manifest: Path, model: str) -> None:
    """`--set model.name=cdt` on a GeoDT manifest leaves GeoDT's own settings out."""
    sections = parse_manifest(manifest.read_text(), manifest).sections
    config = resolve(sections, [f"model.name={model}"])
    assert config.model.name == model
    assert ("prototypes" in config.model.settings) == (model == "geodt")


def test_a_model_setting_no_model_has_is_refused() -> None:
    assert "unknown setting for cdt" in refused({"model": {"name": "cdt", "protoypes": 8}}, [],
                                                "model.protoypes")


def test_a_set_setting_of_another_model_is_refused_but_a_manifests_is_left_out() -> None:
    """One manifest serves every model: its GeoDT settings are left out when training CDT, but
    asking CDT for one with `--set` is a mistake that must not pass in silence."""
    config = resolve({"model": {"name": "cdt", "prototypes": 8}}, [])
    assert "prototypes" not in config.model.settings
    assert "unknown setting for cdt" in refused({"model": {"name": "cdt"}},
                                                ["model.prototypes=0"], "model.prototypes")


def test_loss_selection_is_refused_for_a_model_without_a_held_out_likelihood() -> None:
    reason = refused({"model": {"name": "bcql"}}, ["train.select=loss"], "train.select")
    assert reason.endswith("which bcql does not have; use rollout")
    assert resolve({"model": {"name": "bcql"}}, ["train.select=rollout"]).train.select == \
        "rollout"


def write_manifest(tmp_path: Path, **sections) -> Path:
    path = tmp_path / "m.yaml"
    path.write_text(yaml.safe_dump({"version": 1, "datasets": [], **sections}))
    return path


def test_load_config_names_the_manifest(tmp_path: Path) -> None:
    path = write_manifest(tmp_path, model=[1, 2])
    with pytest.raises(ManifestError) as caught:
        load_config(path, [])
    assert (caught.value.path, caught.value.key) == (str(path), "model")
    with pytest.raises(ManifestError, match="m.yaml: train.batch_size: expected >= 1"):
        load_config(write_manifest(tmp_path), ["train.batch_size=-1"])


@pytest.mark.parametrize("sections,overrides,key", [
    ({"model": [1, 2]}, [], "model"),
    ({"train": {"batch_size": -1}}, [], "train.batch_size"),
    ({}, ["train.batch_size=-1"], "train.batch_size"),
    ({}, ["model.embed_dim=100"], "model.embed_dim"),
])
def test_train_prints_one_line_naming_manifest_and_key(tmp_path: Path, sections: dict,
                                                       overrides: list[str], key: str) -> None:
    path = write_manifest(tmp_path, **sections)
    args = ["train", "--manifest", str(path), "--out", str(tmp_path / "run")]
    result = CliRunner().invoke(app, args + [a for o in overrides for a in ("--set", o)])
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), lines
    assert str(path) in lines[0] and key in lines[0], lines[0]
    assert not (tmp_path / "run").exists()


def test_every_reader_of_the_cost_transform_gives_one_reason() -> None:
    """The run's configuration and a model's config refuse a cost transform with one reason."""
    assert cost_transform_problem("kappa") is None and cost_transform_problem("none") is None
    assert cost_transform_problem("log") == "'log'; expected one of kappa, none"
    with pytest.raises(ValueError, match="cost_transform: 'log'; expected one of kappa, none"):
        CDTConfig(state_dim=3, act_dim=2, cost_transform="log")


@pytest.mark.parametrize(("text", "where"), [
    ("version: 1\ndatasets: [\n", "line 3, column 1"),
    ("version: 1\ndatasets:\n  - id: a\n   robot: b\n", "line 4, column 4"),
    ("a: 1\n  b: 2\n", "line 2, column 4"),
])
def test_a_yaml_syntax_error_names_its_line_and_column(tmp_path: Path, text: str,
                                                       where: str) -> None:
    path = tmp_path / "m.yaml"
    path.write_text(text)
    with pytest.raises(ManifestError) as caught:
        parse_manifest(text, path)
    assert f"not valid YAML ({where}: " in caught.value.reason
