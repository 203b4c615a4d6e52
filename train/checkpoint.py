"""Reading a run's checkpoints and checking them against the data and model they are used with.

`geodt train --resume` and `geodt eval` both read `last.pt` / `best.pt` here, so a damaged file,
a file of another kind, or one made on other data is one error naming the file and the key
(exit 2) rather than a traceback, and a run never goes on silently on data it was not trained on.

A checkpoint holds tensors and plain values only (numbers, strings, None, and lists, tuples and
dicts of them): it is read with `torch.load(weights_only=True)`, which builds nothing else, so a
file whose pickle names any other object (a `__reduce__` that would run code, or a numpy array
of a checkpoint written before this rule) is refused without being unpickled.
`save_checkpoint` checks the rule before writing.
"""

from __future__ import annotations

import pickle
import re
import warnings
from collections import OrderedDict
from pathlib import Path
from typing import Any

import numpy as np
import torch

from geodt.core.atomic import atomic_path
from geodt.core.errors import GeodtError, RunFolderError
from geodt.core.settings import refused_change
from geodt.dataset.errors import DatasetError
from geodt.dataset.formats.base import short_reason
from geodt.dataset.split import load_split, split_file_for
from geodt.train.config import resolve

__all__ = ["CHECKPOINT_KEYS", "PLAIN_TYPES", "RESUMABLE",
           "check_plain", "check_resumable", "check_statistics", "load_plain", "load_weights",
           "read_checkpoint", "recorded_manifest", "save_checkpoint"]

# What every checkpoint of `Trainer.checkpoint_state` holds and its readers rely on.
CHECKPOINT_KEYS = ("model", "config", "normalization", "state_dim", "act_dim", "step")
STATS_TOLERANCE = 1e-4
# Settings a resumed run may change: how long it runs, what it logs and where. The rest changes
# the model, the data it sees, the optimization it continues or what best.pt means.
RESUMABLE = ("train.steps", "train.log_every", "train.checkpoint_every", "train.snapshot_every",
             "train.eval_every", "train.gradient_diagnostic", "train.diagnostic_every",
             "train.device")


# What a checkpoint may hold besides tensors: what `torch.load(weights_only=True)` builds.
PLAIN_TYPES = (str, int, float, bool, bytes, type(None))
# The object a refused pickle names, in torch's weights-only error ("GLOBAL numpy.x.y was not").
_REFUSED_GLOBAL = re.compile(r"GLOBAL (\S+) was not an allowed global")
_REFUSED_DETAIL = re.compile(r"WeightsUnpickler error:\s*(.+)")


def check_plain(state: Any) -> None:
    """Refuse (TypeError naming the key) a value `load_plain` would not read back: anything
    but tensors, plain scalars, and lists, tuples and dicts (str or int keys) of them. Types are
    matched exactly: a numpy float is a float subclass, but its pickle names numpy."""
    stack: list[tuple[str, Any]] = [("", state)]
    while stack:
        where, value = stack.pop()
        kind = type(value)
        if kind in (dict, OrderedDict):
            for key, item in value.items():
                if type(key) not in (str, int):
                    raise TypeError(f"checkpoint{where}: key {key!r} is a {type(key).__name__}")
                stack.append((f"{where}.{key}", item))
        elif kind in (list, tuple, torch.Size):
            stack.extend((f"{where}[{i}]", item) for i, item in enumerate(value))
        elif kind not in PLAIN_TYPES and not isinstance(value, torch.Tensor):
            raise TypeError(f"checkpoint{where}: a {kind.__module__}.{kind.__qualname__}; a "
                            "checkpoint holds only tensors and plain values")


def save_checkpoint(state: dict[str, Any], path: Path) -> None:
    """Write `state` atomically after `check_plain`."""
    check_plain(state)
    with atomic_path(path) as tmp:
        torch.save(state, tmp)


def load_plain(path: Path, device: torch.device | str = "cpu",
               error: type[GeodtError] = RunFolderError,
               refused_hint: str = "train the run again") -> Any:
    """Read a checkpoint with `torch.load(weights_only=True)`; `error(path, None, reason)` when
    it is unreadable or its pickle names an object other than tensors and plain values (it is
    not unpickled; `refused_hint` says what to do about one of an earlier geodt)."""
    try:
        with warnings.catch_warnings():  # torch warns of pickle protocols it was not written with
            warnings.simplefilter("ignore")
            return torch.load(path, map_location=device, weights_only=True)
    except pickle.UnpicklingError as exc:
        raise error(path, None, _unpickling_reason(str(exc), refused_hint)) from None
    except Exception as exc:  # torch raises RuntimeError, EOFError, ... for a damaged file
        raise error(path, None, f"not a readable checkpoint ({short_reason(exc)})") from None


def _unpickling_reason(message: str, refused_hint: str) -> str:
    found = _REFUSED_GLOBAL.search(message)
    if found:
        return (f"its pickle names {found.group(1)}; a checkpoint may hold only tensors and "
                "plain values, so it is refused without being unpickled (that could run code). "
                f"One written by an earlier geodt holds numpy arrays this way: {refused_hint}")
    detail = _REFUSED_DETAIL.search(message)
    # Without torch's detail line, its message is advice to load unsafely: not repeated here.
    reason = detail.group(1).strip()[:200] if detail else "refused by the weights-only reader"
    return f"not a readable checkpoint (UnpicklingError: {reason})"


def read_checkpoint(path: Path, device: torch.device | str = "cpu") -> dict[str, Any]:
    """A checkpoint's contents, refused by name when the file is not one of ours (see the
    module docstring for what is refused unread)."""
    state = load_plain(path, device)
    if not isinstance(state, dict):
        raise RunFolderError(path, None, f"holds a {type(state).__name__}; not a geodt "
                             "checkpoint")
    missing = [key for key in CHECKPOINT_KEYS if key not in state]
    if missing:
        raise RunFolderError(path, missing[0], "missing; not a geodt checkpoint")
    return state


def recorded_manifest(path: Path, state: dict[str, Any]) -> Path:
    """The manifest checkpoint `path` names (training records its absolute path), symlinks
    resolved, once it is known to be the one the run trained on: training keeps the splits of
    a manifest beside it (`dataset.split.split_file_for`), and that file must hold every
    dataset of the checkpoint with the content hash the checkpoint records. A checkpoint can
    name any path; so no other file (`/etc/shadow`, a symlink to one) is opened as a manifest.
    RunFolderError at key `manifest` otherwise (pass --manifest)."""
    named = state.get("manifest")
    if not isinstance(named, str) or not named:
        raise RunFolderError(path, "manifest", "the checkpoint does not name its manifest; "
                             "pass --manifest")
    datasets = _trained_datasets(path, state["normalization"])
    refused = f"{named!r} is not known as the manifest this run trained on"
    try:
        manifest = Path(named).resolve()
    except (OSError, RuntimeError):  # RuntimeError: a symlink loop (Python < 3.13)
        raise RunFolderError(path, "manifest", f"{refused} (it cannot be resolved); pass "
                             "--manifest") from None
    split = split_file_for(manifest)
    if not split.is_file():
        raise RunFolderError(path, "manifest", f"{refused}: no {split.name} beside it "
                             "(symlinks followed), as training leaves one; pass --manifest")
    for dataset_id, content_hash in datasets:
        try:
            load_split(manifest, dataset_id, content_hash)
        except DatasetError:  # its reason may quote that file: not repeated
            raise RunFolderError(path, "manifest", f"{refused}: its {split.name} holds no "
                                 f"split of {dataset_id} for the data the run trained on; "
                                 "pass --manifest") from None
    if not manifest.is_file():
        raise RunFolderError(manifest, None, "the run's manifest is missing; pass --manifest")
    return manifest


def _trained_datasets(path: Path, saved: Any) -> list[tuple[str, str | None]]:
    """(id, content hash or None) of each dataset a checkpoint's `normalization` records."""
    if not isinstance(saved, list) or not all(isinstance(s, dict) and isinstance(
            s.get("id"), str) for s in saved):
        raise RunFolderError(path, "normalization", "expected one mapping with an `id` per "
                             "dataset; not a geodt checkpoint")
    return [(s["id"], s["content_hash"] if isinstance(s.get("content_hash"), str) else None)
            for s in saved]


def load_weights(target: torch.nn.Module | torch.optim.Optimizer, weights: Any, path: Path,
                 key: str = "model") -> None:
    """Load a state dict saved in checkpoint `path` into a model (or its optimizer, `key`
    "optimizer"); weights of another model or other dims are refused by name."""
    try:
        target.load_state_dict(weights)
    except (RuntimeError, KeyError, TypeError, ValueError) as exc:
        first = str(exc).strip().splitlines()
        detail = next((line.strip() for line in first[1:] if line.strip()), first[0] if first
                      else type(exc).__name__)
        raise RunFolderError(path, key, "does not fit the model this run builds (another "
                             f"model, settings or data dims?): {detail[:200]}") from None


def check_statistics(path: Path, state: dict[str, Any], data: Any) -> None:
    """The data must be what the run trained on: the same datasets (ids, and content hashes
    where the checkpoint records them), dims, state statistics, and the cost unit the model's
    cost-to-go was divided by. `data` is a `train.data.MultiTaskData`."""
    saved = state["normalization"]
    if [s["id"] for s in saved] != [t.entry.id for t in data.tasks]:
        raise RunFolderError(path, "normalization", "the manifest's datasets differ from the "
                             "ones the run trained on")
    if (state["state_dim"], state["act_dim"]) != (data.state_dim, data.act_dim):
        raise RunFolderError(path, "state_dim", "the data's dims differ from the run's")
    for stats, task in zip(saved, data.tasks, strict=True):
        where = f"normalization.{task.entry.id}"
        recorded = stats.get("content_hash")
        if recorded is not None and recorded != task.entry.content_hash:
            raise RunFolderError(path, f"{where}.content_hash", "the run trained on other data "
                                 f"({recorded[:16]}...; the manifest now has "
                                 f"{task.entry.content_hash[:16]}...)")
        for key, now in (("state_mean", task.state_mean), ("state_std", task.state_std)):
            if not np.allclose(stats[key], now, atol=STATS_TOLERANCE):
                raise RunFolderError(path, f"{where}.{key}",
                                     "differs from the data's; the split or data changed")
        unit = stats.get("cost_unit")
        if unit is not None and unit != data.cost_unit(task):
            raise RunFolderError(path, f"{where}.cost_unit", f"the run divided cost-to-go by "
                                 f"{unit:g}, the manifest now gives {data.cost_unit(task):g} "
                                 "(kappa changed?)")


def check_resumable(path: Path, state: dict[str, Any], now: dict[str, Any]) -> None:
    """A resume may change only `RESUMABLE` settings, and `train.steps` not below the
    checkpoint's step. The checkpoint's configuration is resolved first, so a setting added
    since it was written reads as its default."""
    try:
        saved = resolve(state["config"], []).to_dict()
    except GeodtError as exc:
        raise RunFolderError(path, f"config.{exc.key}", exc.reason) from None
    refused = refused_change(saved, now, RESUMABLE, "checkpoint")
    if refused:
        key, change = refused
        raise RunFolderError(path, f"config.{key}", f"{change}; a "
                             f"resume may change only {', '.join(RESUMABLE)}: start a new run "
                             "for the rest")
    steps, step = now["train"]["steps"], int(state["step"])
    if steps < step:
        raise RunFolderError(path, "config.train.steps", f"{steps} is below the checkpoint's "
                             f"step {step}; a resume extends a run, it cannot shorten it")
