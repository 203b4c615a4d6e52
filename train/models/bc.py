"""BC-All and BC-Safe: behaviour cloning of single steps, OSRL's two simplest references.

A deterministic actor s -> hidden (ReLU, dropout) -> tanh action, trained by mean squared error
on the data's actions. BC-All clones every training episode; BC-Safe is the same model trained
only on the episodes whose cost return is at most kappa (`data.safe_only`, which the trainer
turns on for `bc_safe`; OSRL keeps the episodes at or under its cost limit of 10). Neither is
conditioned on a target: `geodt eval`'s target return and cost leave their actions unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from geodt.train.models.batch import ModelBatch
from geodt.train.models.transition import TransitionConfig, TransitionModel, last_states

__all__ = ["BC", "BCConfig"]


@dataclass
class BCConfig(TransitionConfig):
    """BC's settings: the shared step-model fields (actor width 256 x 2, lr 1e-3)."""


class BC(TransitionModel):
    """`forward(batch) -> ModelOutput` (the last step's action), `loss(batch) -> (mse,
    terms)`."""

    config_class = BCConfig

    def __init__(self, config: BCConfig) -> None:
        super().__init__()
        self.config = config
        self.actor = config.network(config.state_dim, config.act_dim)

    def act(self, states: Tensor) -> Tensor:
        return torch.tanh(self.actor(states))

    def loss(self, batch: ModelBatch) -> tuple[Tensor, dict[str, Tensor]]:
        """Mean squared error of the last step's action."""
        mse = (self.act(last_states(batch)) - batch.actions[:, -1]).pow(2).mean()
        return mse, {"loss/mse": mse.detach(), "loss/total": mse.detach()}

    def part_learning_rates(self) -> dict[str, float]:
        return {"actor": self.config.actor_lr}
