"""GeoDT, its Transformer baselines (CDT, Prompt-DT) and the step-based baselines of Table 1
(BC-All, BC-Safe, BCQ-L, CPQ, LSPC, SoftMod, FISOR, O3SRL), behind one registry (`MODELS`,
registry.py).

Every model is a `base.Model`: it takes a `ModelBatch` and offers `forward(batch) -> ModelOutput`
and `loss(batch) -> (total, terms)` with `terms` a dict of detached, namespaced scalars
("loss/...", "policy/...", "geo/...", "gate/...", "proto/...", "feasibility/...", "cost/...").

    model = build_model("geodt", GeoDTConfig(state_dim=39, act_dim=2))
    model = build_model("cdt", {"state_dim": 39, "act_dim": 2})   # a mapping works too
    total, terms = model.loss(batch)

Module map (paper equations): decomposition.py (eq. 3-6), context.py (eq. 7-13, 34-35),
transformer.py (eq. 16's backbone), policy.py (eq. 17-18), geodt.py (eq. 14-15, 19, 36),
cdt.py and pdt.py (baselines), batch.py (the data contract); transition.py (what the step-based
models share), bc.py, bcql.py, cpq.py, lspc.py, fisor.py, td3bc.py (the learner of
o3srl.py and softmod.py); base.py (the model interface), registry.py (the
entries and `register_model`).
"""

from __future__ import annotations

from geodt.train.models.base import Model
from geodt.train.models.batch import COST_TRANSFORMS, ModelBatch, ModelOutput, random_batch
from geodt.train.models.bc import BC, BCConfig
from geodt.train.models.bcql import BCQL, BCQLConfig
from geodt.train.models.cdt import CDT, CDTConfig
from geodt.train.models.common import count_parameters, parameter_groups
from geodt.train.models.cpq import CPQ, CPQConfig
from geodt.train.models.fisor import FISOR, FISORConfig
from geodt.train.models.geodt import GeoDT, GeoDTConfig
from geodt.train.models.lspc import LSPC, LSPCConfig
from geodt.train.models.o3srl import O3SRL, O3SRLConfig
from geodt.train.models.pdt import PromptDT, PromptDTConfig
from geodt.train.models.registry import (
    MODELS,
    ModelEntry,
    build_model,
    config_class,
    register_model,
)
from geodt.train.models.softmod import SoftMod, SoftModConfig

__all__ = [
    "BC",
    "BCConfig",
    "BCQL",
    "BCQLConfig",
    "COST_TRANSFORMS",
    "CPQ",
    "CPQConfig",
    "FISOR",
    "FISORConfig",
    "LSPC",
    "LSPCConfig",
    "MODELS",
    "CDT",
    "CDTConfig",
    "GeoDT",
    "GeoDTConfig",
    "Model",
    "ModelBatch",
    "ModelEntry",
    "ModelOutput",
    "O3SRL",
    "O3SRLConfig",
    "PromptDT",
    "PromptDTConfig",
    "SoftMod",
    "SoftModConfig",
    "build_model",
    "config_class",
    "count_parameters",
    "parameter_groups",
    "random_batch",
    "register_model",
]

# The step-based baselines train as OSRL trains them: no prompt, no gradient clipping (0), Adam
# (no weight decay, no warmup) on raw costs. The learners with critics have no held-out
# likelihood, so their best checkpoint is the one with the best rollouts.
_STEP_MODEL_TRAINING = {"weight_decay": 0.0, "warmup_steps": 0, "cost_transform": "none"}
_Q_LEARNER_TRAINING = {**_STEP_MODEL_TRAINING, "select": "rollout"}

# Prompt lengths and gradient clipping of the Transformers: Table 5 of the paper (heads and
# context are defaults of each model's own config class, the one place they are written down).
# No Transformer gets a data-side practice by default (OSRL's CDT one is the setting
# data.episode_weighting=linear, data.augment=0.2; docs/model.md); BC-Safe trains on the safe
# episodes alone. Registration order is the order messages list the names in; `table_row` the
# order of the report's rows (Table 1's).
# The four Table 1 baselines with critics of their own, trained like BCQ-L and CPQ.
_CRITIC_BASELINES: tuple[tuple[str, type[Model], str], ...] = (
    ("lspc", LSPC, "LSPC"), ("softmod", SoftMod, "SoftMod"), ("fisor", FISOR, "FISOR"),
    ("o3srl", O3SRL, "O3SRL"))
for _entry in (
    ModelEntry("geodt", GeoDT, "GeoDT", prompt_length=20, grad_clip=0.25, table_row=0),
    ModelEntry("cdt", CDT, "CDT", prompt_length=0, grad_clip=0.25, table_row=1),
    ModelEntry("pdt", PromptDT, "PDT", prompt_length=20, grad_clip=0.50, table_row=2),
    ModelEntry("bc_all", BC, "BC-All", prompt_length=0, grad_clip=0.0,
               train_defaults=_STEP_MODEL_TRAINING, held_out_term="loss/mse", table_row=5),
    ModelEntry("bc_safe", BC, "BC-Safe", prompt_length=0, grad_clip=0.0,
               train_defaults=_STEP_MODEL_TRAINING, data_defaults={"safe_only": True},
               held_out_term="loss/mse", table_row=6),
    ModelEntry("bcql", BCQL, "BCQ-L", prompt_length=0, grad_clip=0.0,
               train_defaults=_Q_LEARNER_TRAINING, held_out_term=None, table_row=3),
    ModelEntry("cpq", CPQ, "CPQ", prompt_length=0, grad_clip=0.0,
               train_defaults=_Q_LEARNER_TRAINING, held_out_term=None, table_row=4),
    *(ModelEntry(name, model_class, label, prompt_length=0, grad_clip=0.0,
                 train_defaults=_Q_LEARNER_TRAINING, held_out_term=None, table_row=row)
      for row, (name, model_class, label) in enumerate(_CRITIC_BASELINES, start=7)),
):
    register_model(_entry)
del _entry
