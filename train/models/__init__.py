"""GeoDT, its Transformer baselines (CDT, Prompt-DT) and the step-based baselines of Table 1
(BC-All, BC-Safe, BCQ-L, CPQ), behind one registry.

Every model takes a `ModelBatch` and offers `forward(batch) -> ModelOutput` and
`loss(batch) -> (total, terms)` with `terms` a dict of detached, namespaced scalars
("loss/...", "policy/...", "geo/...", "gate/...", "proto/...", "feasibility/...", "cost/...").

    model = build_model("geodt", GeoDTConfig(state_dim=39, act_dim=2))
    model = build_model("cdt", {"state_dim": 39, "act_dim": 2})   # a mapping works too
    total, terms = model.loss(batch)

Module map (paper equations): decomposition.py (eq. 3-6), context.py (eq. 7-13, 34-35),
transformer.py (eq. 16's backbone), policy.py (eq. 17-18), geodt.py (eq. 14-15, 19, 36),
cdt.py and pdt.py (baselines), batch.py (the data contract); transition.py (what the step-based
models share), bc.py, bcql.py and cpq.py.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from geodt.train.models.batch import COST_TRANSFORMS, ModelBatch, ModelOutput, random_batch
from geodt.train.models.bc import BC, BCConfig
from geodt.train.models.bcql import BCQL, BCQLConfig
from geodt.train.models.cdt import CDT, CDTConfig
from geodt.train.models.common import count_parameters, parameter_groups
from geodt.train.models.cpq import CPQ, CPQConfig
from geodt.train.models.geodt import GeoDT, GeoDTConfig
from geodt.train.models.pdt import PromptDT, PromptDTConfig
from torch import nn

__all__ = [
    "BC",
    "BCConfig",
    "BCQL",
    "BCQLConfig",
    "COST_TRANSFORMS",
    "CPQ",
    "CPQConfig",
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
# BC-All and BC-Safe are one model; BC-Safe's data keep only the safe episodes (train.config).
MODELS: dict[str, type[nn.Module]] = {"geodt": GeoDT, "cdt": CDT, "pdt": PromptDT,
                                      "bc_all": BC, "bc_safe": BC, "bcql": BCQL, "cpq": CPQ}

ModelConfig = GeoDTConfig | CDTConfig | PromptDTConfig | BCConfig | BCQLConfig | CPQConfig


def config_class(name: str) -> type:
    """The config dataclass of the model registered as `name`."""
    return _lookup(name).config_class  # type: ignore[attr-defined,no-any-return]


def _lookup(name: str) -> type[nn.Module]:
    try:
        return MODELS[name.lower()]
    except KeyError:
        raise ValueError(f"unknown model {name!r}; choose one of {sorted(MODELS)}") from None


def build_model(name: str, config: ModelConfig | Mapping[str, Any]) -> nn.Module:
    """Build the model registered as `name` (a key of `MODELS`) from its config.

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
