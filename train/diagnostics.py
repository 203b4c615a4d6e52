"""Gradient diagnostic of App. B.2 / Table 3: do tasks pull the shared geometric parameters in
conflicting directions?

For each task, one batch of that task alone gives the gradient of the total loss with respect to
the shared geometric parameters (the gate of eq. 3, the geometric encoder phi, the relational
structure and the prototypes of eq. 7-12, `gate.*` and `context.*` in GeoDT; for a baseline
without them, its state embedding and transformer). Reported: the mean pairwise cosine similarity
between task gradients, the share of task pairs with negative cosine, and the mean gradient norm.
"""

from __future__ import annotations

from itertools import combinations
from typing import Any

import numpy as np
import torch

from train.models.batch import to_batch

GEOMETRIC_PREFIXES = ("gate.", "context.")
FALLBACK_PREFIXES = ("embed_state.", "transformer.")


def shared_parameters(model: torch.nn.Module) -> list[torch.nn.Parameter]:
    """The parameters the diagnostic looks at (geometric ones when the model has them)."""
    named = list(model.named_parameters())
    chosen = [p for n, p in named if n.startswith(GEOMETRIC_PREFIXES)]
    return chosen or [p for n, p in named if n.startswith(FALLBACK_PREFIXES)]


def task_gradient(model: torch.nn.Module, batch: Any,
                  params: list[torch.nn.Parameter]) -> torch.Tensor:
    """Flattened gradient of the loss on one task's batch (the model's .grad is left alone)."""
    loss, _ = model.loss(batch)
    grads = torch.autograd.grad(loss, params, allow_unused=True)
    return torch.cat([(g if g is not None else torch.zeros_like(p)).reshape(-1)
                      for g, p in zip(grads, params, strict=True)])


def gradient_conflict(gradients: list[torch.Tensor]) -> dict[str, float]:
    """Mean pairwise cosine, negative pair ratio and mean norm of per-task gradients."""
    cosines = [float(torch.nn.functional.cosine_similarity(a, b, dim=0))
               for a, b in combinations(gradients, 2)]
    norms = [float(g.norm()) for g in gradients]
    return {"cosine_mean": float(np.mean(cosines)) if cosines else float("nan"),
            "negative_pair_ratio": float(np.mean([c < 0 for c in cosines])) if cosines
            else float("nan"),
            "grad_norm_mean": float(np.mean(norms))}


def diagnose(trainer: Any, samples_per_task: int) -> dict[str, float]:
    """Run the diagnostic on the trainer's model with fresh per-task batches.

    The batches come from a generator of their own (seeded by the run's seed and step), so
    turning the diagnostic on does not change the training batches.
    """
    model = trainer.model
    params = shared_parameters(model)
    cfg = trainer.config
    rng = np.random.default_rng([cfg.train.seed, trainer.step])
    gradients = []
    for task in trainer.data.tasks:
        arrays = trainer.data.task_batch(task, samples_per_task, cfg.model.context,
                                         cfg.prompt.length, rng, "train")
        gradients.append(task_gradient(model, to_batch(arrays, trainer.device), params))
    return gradient_conflict(gradients)
