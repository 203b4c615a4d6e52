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

from dataclasses import asdict, dataclass, field, fields, is_dataclass
from typing import Any

import yaml

from dataset.errors import ManifestError

# Table 5 of the paper: per-model transformer settings that differ between GeoDT, CDT and PDT.
MODEL_DEFAULTS: dict[str, dict[str, Any]] = {
    "geodt": {"n_heads": 8, "context": 20, "prompt": 20, "grad_clip": 0.25},
    "cdt": {"n_heads": 8, "context": 10, "prompt": 0, "grad_clip": 0.25},
    "pdt": {"n_heads": 1, "context": 20, "prompt": 20, "grad_clip": 0.50},
}


@dataclass
class SplitConfig:
    eval_fraction: float = 0.1  # App. C.3: 90/10 by trajectory
    seed: int = 0


@dataclass
class PromptConfig:
    length: int = 20


@dataclass
class ModelConfig:
    """Model choice and its switches (the ablations of Table 2 are fields here)."""

    name: str = "geodt"
    embed_dim: int = 128
    n_layers: int = 3
    n_heads: int = 8
    context: int = 20
    dropout: float = 0.1
    max_timestep: int = 1000
    decomposition: bool = True
    feasibility_weighting: bool = True
    prototypes: int = 8
    lambda_geo: float = 1.0
    lambda_bal: float = 0.0
    alpha: float = 1.0
    weighting: str = "multiplicative"
    use_cost: bool = False  # Prompt-DT only: add cost-to-go tokens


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
        return asdict(self)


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
    name = merged.get("model", {}).get("name", config.model.name)
    if name not in MODEL_DEFAULTS:
        raise ManifestError(None, "model.name", f"{name!r}; expected one of "
                            f"{', '.join(MODEL_DEFAULTS)}")
    table5 = MODEL_DEFAULTS[name]
    config.model.n_heads, config.model.context = table5["n_heads"], table5["context"]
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
