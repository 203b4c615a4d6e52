"""The one place that seeds Python, NumPy and torch, and captures or restores their states.

Captured states are plain values and tensors only (what `torch.load(weights_only=True)` reads):
NumPy's global state is kept as its dict form with the key as a list of ints, never as the
array its tuple form holds.
"""

from __future__ import annotations

import random
from typing import Any

import numpy as np
import torch


def seed_everything(seed: int) -> np.random.Generator:
    """Seed the global generators; returns the generator that drives batch sampling."""
    random.seed(seed)
    np.random.seed(seed % 2**32)
    torch.manual_seed(seed)
    return np.random.default_rng(seed)


def numpy_global_state() -> dict[str, Any]:
    """NumPy's global (legacy) generator state as plain values."""
    state = np.random.get_state(legacy=False)
    key = state["state"]["key"]
    return {**state, "state": {"key": [int(v) for v in key], "pos": int(state["state"]["pos"])}}


def set_numpy_global_state(state: dict[str, Any]) -> None:
    """Restore a state captured by `numpy_global_state`."""
    inner = state["state"]
    np.random.set_state({**state, "state": {"key": np.asarray(inner["key"], dtype=np.uint32),
                                            "pos": inner["pos"]}})


def rng_state(sampler: np.random.Generator) -> dict[str, Any]:
    """Every generator state a resumed run needs to continue exactly."""
    state = {"python": random.getstate(), "numpy": numpy_global_state(),
             "torch": torch.get_rng_state(), "sampler": sampler.bit_generator.state}
    if torch.cuda.is_available():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def restore_rng_state(state: dict[str, Any], sampler: np.random.Generator) -> None:
    """Put every generator back to a state captured by `rng_state`."""
    random.setstate(state["python"])
    set_numpy_global_state(state["numpy"])
    torch.set_rng_state(state["torch"].cpu())  # a checkpoint read onto a GPU moved it there
    sampler.bit_generator.state = state["sampler"]
    if "cuda" in state and torch.cuda.is_available():
        torch.cuda.set_rng_state_all([s.cpu() for s in state["cuda"]])
