"""Typed configuration of a training run: defaults < manifest sections < `--set` overrides.

A training manifest is a dataset manifest (see docs/data-formats.md) with extra sections:

```yaml
datasets: [...]            # one per task; each pinned by content hash
split: {eval_fraction: 0.1, seed: 0}
prompt: {length: 20}
model: {name: geodt, prototypes: 8, ...}
train: {steps: 100000, batch_size: 512, ...}
```

`--set model.prototypes=0 --set train.steps=2000` overrides any field; values are parsed as
YAML scalars. The resolved configuration is printed and saved in the run folder.
"""

from __future__ import annotations

from dataclasses import MISSING, asdict, dataclass, field, fields, is_dataclass
from typing import Any

import yaml

from dataset.errors import ManifestError

# Table 5 of the paper, the part the trainer owns; heads and context are defaults of each model's
# own config class (train/models), the one place they are written down.
TRAINER_DEFAULTS: dict[str, dict[str, Any]] = {
    "geodt": {"prompt": 20, "grad_clip": 0.25},
    "cdt": {"prompt": 0, "grad_clip": 0.25},
    "pdt": {"prompt": 20, "grad_clip": 0.50},
}
# Fields of a model's config that the trainer fills in from the data and the other sections.
TRAINER_SET = ("state_dim", "act_dim", "prompt", "cost_transform")


@dataclass
class SplitConfig:
    eval_fraction: float = 0.1  # App. C.3: 90/10 by trajectory
    seed: int = 0


@dataclass
class PromptConfig:
    length: int = 20


@dataclass
class ModelConfig:
    """`name` picks the model; `settings` are the fields of that model's own config class
    (`GeoDTConfig`, `CDTConfig`, `PromptDTConfig`), starting from its defaults. The ablations of
    Table 2 are settings here (`prototypes`, `decomposition`, ...)."""

    name: str = "geodt"
    settings: dict[str, Any] = field(default_factory=lambda: model_defaults("geodt"))

    @property
    def context(self) -> int:
        return int(self.settings["context"])


def model_defaults(name: str) -> dict[str, Any]:
    """The default settings of a model, from its config class (minus what the trainer sets)."""
    from train.models import config_class

    return {f.name: f.default for f in fields(config_class(name))
            if f.name not in TRAINER_SET and f.default is not MISSING}


def _model_settings(name: str, section: dict[str, Any]) -> dict[str, Any]:
    settings = model_defaults(name)
    for key, value in section.items():
        if key not in settings:
            raise ManifestError(None, f"model.{key}", f"unknown setting for {name}; known: "
                                f"{', '.join(settings)}")
        settings[key] = _coerce(settings[key], value, f"model.{key}")
    return settings


@dataclass
class TrainConfig:
    steps: int = 100_000
    batch_size: int = 512
    learning_rate: float = 1e-4
    weight_decay: float = 1e-4
    warmup_steps: int = 500
    grad_clip: float = 0.25
    reward_scale: float = 0.1  # CDT's return scale
    cost_transform: str = "kappa"  # cost-to-go fed in units of the task's kappa ("none": raw)
    seed: int = 0
    device: str = "auto"
    log_every: int = 100
    checkpoint_every: int = 1000
    eval_every: int = 1000  # held-out loss on the eval split
    gradient_diagnostic: bool = False
    diagnostic_every: int = 500


@dataclass
class RunConfig:
    split: SplitConfig = field(default_factory=SplitConfig)
    prompt: PromptConfig = field(default_factory=PromptConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    train: TrainConfig = field(default_factory=TrainConfig)

    def to_dict(self) -> dict[str, Any]:
        """Plain data; the model section reads as in a manifest: `{name, **settings}`."""
        data = asdict(self)
        data["model"] = {"name": self.model.name, **self.model.settings}
        return data


def _apply(target: Any, values: dict[str, Any], where: str) -> None:
    known = {f.name: f for f in fields(target)}
    for key, value in values.items():
        if key not in known:
            raise ManifestError(None, f"{where}.{key}",
                                f"unknown setting; known: {', '.join(known)}")
        current = getattr(target, key)
        if is_dataclass(current):
            if not isinstance(value, dict):
                raise ManifestError(None, f"{where}.{key}", "expected a mapping")
            _apply(current, value, f"{where}.{key}")
        else:
            setattr(target, key, _coerce(current, value, f"{where}.{key}"))


def _coerce(current: Any, value: Any, where: str) -> Any:
    if current is None or value is None:
        return value
    if isinstance(current, bool):
        if not isinstance(value, bool):
            raise ManifestError(None, where, f"expected true or false, got {value!r}")
        return value
    is_number = isinstance(value, int | float) and not isinstance(value, bool)
    if isinstance(current, float) and is_number:
        return float(value)
    if isinstance(current, int) and is_number and float(value).is_integer():
        return int(value)
    if not isinstance(value, type(current)):
        raise ManifestError(None, where, f"expected {type(current).__name__}, got {value!r}")
    return value


def parse_overrides(items: list[str]) -> dict[str, Any]:
    """`["model.prototypes=0", "train.steps=2000"]` -> nested dict of YAML-parsed values."""
    nested: dict[str, Any] = {}
    for item in items:
        key, sep, raw = item.partition("=")
        if not sep or not key:
            raise ManifestError(None, "--set", f"{item!r}; expected section.key=value")
        node = nested
        *parents, leaf = key.strip().split(".")
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = yaml.safe_load(raw) if raw.strip() else ""
    return nested


def resolve(sections: dict[str, Any], overrides: list[str]) -> RunConfig:
    """Defaults, then the model's Table 5 settings, then the manifest, then `--set`."""
    config = RunConfig()
    merged = _merge(dict(sections), parse_overrides(overrides))
    model_section = dict(merged.pop("model", None) or {})
    name = model_section.pop("name", config.model.name)
    if name not in TRAINER_DEFAULTS:
        raise ManifestError(None, "model.name", f"{name!r}; expected one of "
                            f"{', '.join(TRAINER_DEFAULTS)}")
    config.model = ModelConfig(name, _model_settings(name, model_section))
    table5 = TRAINER_DEFAULTS[name]
    config.prompt.length, config.train.grad_clip = table5["prompt"], table5["grad_clip"]
    _apply(config, merged, "config")
    return config


def _merge(base: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in extra.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out
