"""The registry of models: `MODELS` maps each name `model.name` may take to its `ModelEntry`.

An entry holds everything the toolkit knows about a model: its class (a `base.Model`), its label
in tables, the defaults it trains with (prompt length and gradient clipping, Table 5; other
`train` and `data` settings) and the loss term `train.select=loss` scores it by. The built-in
models register in `train/models/__init__.py`; one model class may serve several names (BC-All
and BC-Safe differ by their data alone).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, is_dataclass
from types import MappingProxyType
from typing import Any

from geodt.train.models.base import Model

__all__ = ["MODELS", "ModelEntry", "build_model", "config_class", "register_model"]


@dataclass(frozen=True)
class ModelEntry:
    """One registered name: the model class and the facts the trainer, the evaluator, the
    studies and the report read about it.

    `prompt_length` and `grad_clip` are the model's `prompt.length` and `train.grad_clip`
    defaults; `train_defaults` and `data_defaults` set other `train` and `data` settings
    before the manifest's; `held_out_term` is the loss term `train.select=loss` minimises on
    the eval split (None: the model has none and is chosen by rollouts); `table_row` orders the
    report's rows (models without one follow, in registration order).
    """

    name: str
    model_class: type[Model]
    label: str
    prompt_length: int
    grad_clip: float
    train_defaults: Mapping[str, Any] = field(default_factory=dict)
    data_defaults: Mapping[str, Any] = field(default_factory=dict)
    held_out_term: str | None = "loss/nll"
    table_row: int | None = None  # where the report's tables list it (None: after those with one)

    def __post_init__(self) -> None:
        # Read-only copies: entries that share a mapping cannot change each other's defaults.
        for name in ("train_defaults", "data_defaults"):
            object.__setattr__(self, name, MappingProxyType(dict(getattr(self, name))))

    @property
    def config_class(self) -> type:
        """The config dataclass the model is built from."""
        return self.model_class.config_class

    def section_defaults(self) -> dict[str, dict[str, Any]]:
        """The entry's defaults as manifest sections: {"prompt": ..., "train": ..., "data": ...}."""
        return {"prompt": {"length": self.prompt_length},
                "train": {"grad_clip": self.grad_clip, **self.train_defaults},
                "data": dict(self.data_defaults)}


# Name -> entry, in registration order (the order error messages list the names in).
MODELS: dict[str, ModelEntry] = {}


def register_model(entry: ModelEntry) -> ModelEntry:
    """Add `entry` to `MODELS`. Its name must be new and lower case, its class a `Model` with a
    dataclass `config_class`; a model without a held-out term must default to
    `train.select=rollout`."""
    if entry.name in MODELS:
        raise ValueError(f"model {entry.name!r} is registered already")
    if entry.name != entry.name.lower():
        raise ValueError(f"model name {entry.name!r} must be lower case")
    if not issubclass(entry.model_class, Model):
        raise TypeError(f"{entry.model_class.__name__} is not a geodt.train.models.base.Model")
    if not is_dataclass(getattr(entry.model_class, "config_class", None)):
        raise TypeError(f"{entry.model_class.__name__}.config_class must be a dataclass")
    if entry.held_out_term is None and entry.train_defaults.get("select") != "rollout":
        raise ValueError(f"model {entry.name!r} has no held-out term: its train_defaults need "
                         "select='rollout'")
    MODELS[entry.name] = entry
    return entry


def lookup(name: str) -> ModelEntry:
    """The entry registered as `name` (any case), or a ValueError listing the names."""
    try:
        return MODELS[name.lower()]
    except KeyError:
        raise ValueError(f"unknown model {name!r}; choose one of {sorted(MODELS)}") from None


def config_class(name: str) -> type:
    """The config dataclass of the model registered as `name`."""
    return lookup(name).config_class


def build_model(name: str, config: Any) -> Model:
    """Build the model registered as `name` (a key of `MODELS`) from its config.

    `config` is the model's config dataclass or a mapping of its fields (unknown keys raise
    TypeError, as the dataclass does). Passing another model's config raises TypeError.
    """
    entry = lookup(name)
    wanted = entry.config_class
    if isinstance(config, Mapping):
        config = wanted(**config)
    if not isinstance(config, wanted):
        raise TypeError(f"model {name!r} needs a {wanted.__name__}, got {type(config).__name__}")
    return entry.model_class(config)
