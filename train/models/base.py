"""What every model of the package offers the trainer and the evaluator (`Model`).

A model is a `torch.nn.Module` built from one config dataclass (`config_class`, whose fields
`train.config` fills from a manifest's `model` section and the data). It must define:

- `forward(batch, last_only=False) -> ModelOutput`: `action_mean` (B,H,A) (with `last_only`:
  at least the last step's, which is the action an evaluation episode takes);
- `loss(batch) -> (total, terms)`: the scalar the optimizer minimises and a dict of detached,
  namespaced scalars for the logs, with "loss/total" among them.

Hooks with defaults that do nothing special, for the models that need more:

- `optimizer_groups(weight_decay)`: the optimizer's parameter groups (default:
  `common.parameter_groups`; the step-based models give one learning rate per part);
- `after_step()`: called after every optimizer step (the step-based models' target networks);
- prompt reuse: a model whose prompt is encoded apart from its window (GeoDT) names the batch
  fields that encoding reads in `PROMPT_INPUTS`, returns the encoding from `encode_prompt(batch)`
  and takes it back as `forward(batch, last_only, prompt_context=...)`. Evaluation then encodes
  an episode's fixed prompt once. The default (`PROMPT_INPUTS = ()`) has nothing to reuse.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Any, ClassVar

from torch import Tensor, nn

from geodt.train.models.batch import ModelBatch, ModelOutput
from geodt.train.models.common import parameter_groups

__all__ = ["Model"]


class Model(nn.Module, ABC):
    """The interface of a trainable policy (see the module docstring)."""

    config_class: ClassVar[type]  # the config dataclass the model is built from
    # The batch fields `encode_prompt` reads: equal fields give an equal encoding. Empty: the
    # model has no prompt encoding to reuse.
    PROMPT_INPUTS: ClassVar[tuple[str, ...]] = ()

    @abstractmethod
    def forward(self, batch: ModelBatch, last_only: bool = False) -> ModelOutput:
        """The model's outputs for `batch`; `last_only`: the last step's action is enough."""

    @abstractmethod
    def loss(self, batch: ModelBatch) -> tuple[Tensor, dict[str, Tensor]]:
        """The total loss and its detached, namespaced terms ("loss/total" among them)."""

    def optimizer_groups(self, weight_decay: float) -> list[dict]:
        """The optimizer's parameter groups (`parameter_groups`: no decay on biases, norms,
        embeddings, prototypes and the temperature)."""
        return parameter_groups(self, weight_decay)

    def after_step(self) -> None:
        """Called after every optimizer step; nothing to do by default."""

    @property
    def reuses_prompt(self) -> bool:
        """Whether `encode_prompt`'s result can be passed back to `forward`."""
        return bool(self.PROMPT_INPUTS)

    def encode_prompt(self, batch: ModelBatch) -> Any:
        """The prompt's encoding from the fields in `PROMPT_INPUTS` (None: nothing to reuse)."""
        return None
