"""`load_weights`: a checkpoint's state dict into a model or its optimizer, or a named refusal."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch

from geodt.core.errors import RunFolderError
from geodt.train.checkpoint import load_weights


def stepped_optimizer(model: torch.nn.Module) -> torch.optim.AdamW:
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-2)
    model(torch.ones(3, 2)).sum().backward()
    optimizer.step()
    return optimizer


def test_model_and_optimizer_states_load_and_misfits_are_named(tmp_path: Path) -> None:
    path = tmp_path / "last.pt"
    torch.manual_seed(0)
    source = torch.nn.Linear(2, 2)
    saved = stepped_optimizer(source).state_dict()
    target = torch.nn.Linear(2, 2)
    load_weights(target, source.state_dict(), path)
    assert torch.equal(target.weight, source.weight) and torch.equal(target.bias, source.bias)
    optimizer = torch.optim.AdamW(target.parameters(), lr=1e-2)
    load_weights(optimizer, saved, path, "optimizer")
    restored = optimizer.state_dict()["state"]
    assert restored[0]["step"] == 1.0
    assert torch.equal(restored[0]["exp_avg"], saved["state"][0]["exp_avg"])
    with pytest.raises(RunFolderError, match="^.*last.pt: model: does not fit the model"):
        load_weights(torch.nn.Linear(2, 3), source.state_dict(), path)
    other = torch.optim.AdamW([torch.nn.Parameter(torch.zeros(1))], lr=1e-2)
    with pytest.raises(RunFolderError, match="^.*last.pt: optimizer: does not fit the model"):
        load_weights(other, saved, path, "optimizer")
