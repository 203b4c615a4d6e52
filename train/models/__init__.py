"""GeoDT and its Transformer baselines (CDT, Prompt-DT), behind one registry.

Every model takes a `ModelBatch` and offers `forward(batch) -> ModelOutput` and
`loss(batch) -> (total, terms)` with `terms` a dict of detached, namespaced scalars
("loss/...", "policy/...", "geo/...", "gate/...", "proto/...", "feasibility/...", "cost/...").

    model = build_model("geodt", GeoDTConfig(state_dim=39, act_dim=2))
    model = build_model("cdt", {"state_dim": 39, "act_dim": 2})   # a mapping works too
    total, terms = model.loss(batch)

Module map (paper equations): decomposition.py (eq. 3-6), context.py (eq. 7-13, 34-35),
transformer.py (eq. 16's backbone), policy.py (eq. 17-18), geodt.py (eq. 14-15, 19, 36),
cdt.py and pdt.py (baselines), batch.py (the data contract).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from torch import nn

from train.models.batch import COST_TRANSFORMS, ModelBatch, ModelOutput, random_batch
from train.models.cdt import CDT, CDTConfig
from train.models.common import count_parameters, parameter_groups
from train.models.geodt import GeoDT, GeoDTConfig
from train.models.pdt import PromptDT, PromptDTConfig

__all__ = [
    "COST_TRANSFORMS",
    "MODELS",
    "CDT",
    "CDTConfig",
    "GeoDT",
    "GeoDTConfig",
    "ModelBatch",
    "ModelOutput",
    "PromptDT",
    "PromptDTConfig",
    "build_model",
    "config_class",
    "count_parameters",
    "parameter_groups",
    "random_batch",
]

# Registry: model name -> model class (each class names its config as `config_class`).
MODELS: dict[str, type[nn.Module]] = {"geodt": GeoDT, "cdt": CDT, "pdt": PromptDT}

ModelConfig = GeoDTConfig | CDTConfig | PromptDTConfig


def config_class(name: str) -> type:
    """The config dataclass of the model registered as `name`."""
    return _lookup(name).config_class  # type: ignore[attr-defined,no-any-return]


def _lookup(name: str) -> type[nn.Module]:
    try:
        return MODELS[name.lower()]
    except KeyError:
        raise ValueError(f"unknown model {name!r}; choose one of {sorted(MODELS)}") from None


def build_model(name: str, config: ModelConfig | Mapping[str, Any]) -> nn.Module:
    """Build the model registered as `name` ("geodt", "cdt", "pdt") from its config.

    `config` is the model's config dataclass or a mapping of its fields (unknown keys raise
    TypeError, as the dataclass does). Passing another model's config raises TypeError.
    """
    cls = _lookup(name)
    wanted = cls.config_class  # type: ignore[attr-defined]
    if isinstance(config, Mapping):
        config = wanted(**config)
    if not isinstance(config, wanted):
        raise TypeError(f"model {name!r} needs a {wanted.__name__}, got {type(config).__name__}")
    return cls(config)
