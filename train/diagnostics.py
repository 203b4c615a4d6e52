"""Gradient diagnostic of App. B.2 / Table 3: do tasks pull the shared geometric parameters in
conflicting directions?

For each task, one batch of that task alone gives the gradient of the training loss (eq. 19: the
policy loss of eq. 18 plus lambda_geo * L_geo, plus lambda_bal * L_bal when on; the temperature
loss trains `log_alpha` alone and adds nothing here) with respect to the shared geometric
parameters: the gate of eq. 3, the geometric encoder phi, the relational structure and the
prototypes of eq. 7-12 (`gate.*` and `context.*` in GeoDT; for a baseline without them, its state
embedding and transformer; for the step-based baselines, their actor). The gradients are taken
in eval mode (dropout off), so two batches with the same content give the same gradient; in
train mode dropout alone gives two gradients of one batch a cosine near 0.87, which pulls the
negative-pair ratio toward 0.5.

Each logging point (`gradients.csv`) holds the mean pairwise cosine similarity between the task
gradients, the share of task pairs with negative cosine, and the mean gradient norm. As App. B.2
reports them, a run's values are the mean of its last `LAST_POINTS` logging points
(`average_last`); `geodt report` then averages runs (training seeds) into Table 3.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Sequence
from itertools import combinations
from pathlib import Path
from typing import Any

import numpy as np
import torch

from geodt.dataset.errors import MetadataError
from geodt.train.models.base import Model
from geodt.train.models.batch import ModelBatch, to_batch

GEOMETRIC_PREFIXES = ("gate.", "context.")
FALLBACK_PREFIXES = ("embed_state.", "transformer.")
POLICY_PREFIXES = ("actor.",)  # the step-based baselines: their policy network
GRADIENT_LOG = "gradients.csv"
COLUMNS = ("cosine_mean", "negative_pair_ratio", "grad_norm_mean")
LAST_POINTS = 10  # App. B.2: "averaged over the last 10 logging points"


def shared_parameters(model: torch.nn.Module) -> list[torch.nn.Parameter]:
    """The parameters the diagnostic looks at (geometric ones when the model has them)."""
    named = [(n, p) for n, p in model.named_parameters() if p.requires_grad]
    for prefixes in (GEOMETRIC_PREFIXES, FALLBACK_PREFIXES, POLICY_PREFIXES):
        chosen = [p for n, p in named if n.startswith(prefixes)]
        if chosen:
            return chosen
    raise ValueError("the gradient diagnostic found none of the parameters it looks at")


def task_gradient(model: Model, batch: ModelBatch,
                  params: list[torch.nn.Parameter]) -> torch.Tensor:
    """Flattened gradient of the model's training loss on one batch, in the model's current
    mode (the model's .grad is left alone)."""
    loss, _ = model.loss(batch)
    grads = torch.autograd.grad(loss, params, allow_unused=True)
    return torch.cat([(g if g is not None else torch.zeros_like(p)).reshape(-1)
                      for g, p in zip(grads, params, strict=True)])


def task_gradients(model: Model, batches: Sequence[ModelBatch],
                   params: list[torch.nn.Parameter]) -> list[torch.Tensor]:
    """One gradient per batch, in eval mode (dropout off); the model's mode is restored."""
    was_training = model.training
    model.eval()
    try:
        return [task_gradient(model, batch, params) for batch in batches]
    finally:
        model.train(was_training)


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

    Every task's batch is drawn by a generator seeded the same way (the run's seed and step), so
    turning the diagnostic on does not change the training batches, and two tasks with the same
    data get the same batch.
    """
    model = trainer.model
    cfg = trainer.config
    batches = []
    for task in trainer.data.tasks:
        rng = np.random.default_rng([cfg.train.seed, trainer.step])
        arrays = trainer.data.task_batch(task, samples_per_task, cfg.model.context,
                                         cfg.prompt.length, rng, "train")
        batches.append(to_batch(arrays, trainer.device))
    return gradient_conflict(task_gradients(model, batches, shared_parameters(model)))


def read_gradient_log(path: Path) -> list[dict[str, float]]:
    """The logging points of a run's `gradients.csv`, in step order; a file without the columns
    or with an unreadable number is refused by name."""
    with path.open(newline="") as handle:
        reader = csv.DictReader(handle)
        missing = [c for c in ("step", *COLUMNS) if c not in (reader.fieldnames or ())]
        if missing:
            raise MetadataError(path, missing[0], "missing column; not a gradients.csv of "
                                "geodt train")
        rows = []
        for line, row in enumerate(reader, start=2):
            try:
                rows.append({key: float(row[key]) for key in ("step", *COLUMNS)})
            except (TypeError, ValueError):
                raise MetadataError(path, f"line {line}", "not a row of numbers") from None
    return sorted(rows, key=lambda r: r["step"])


def average_last(rows: Sequence[dict[str, float]],
                 points: int = LAST_POINTS) -> dict[str, float]:
    """The mean of each column over the last `points` logging points (NaN ones left out, e.g.
    the cosine of a one-task run)."""
    tail = list(rows)[-points:]
    out = {}
    for key in COLUMNS:
        values = [r[key] for r in tail if not math.isnan(r[key])]
        out[key] = float(np.mean(values)) if values else float("nan")
    return out
