"""`geodt train`: a training loop that reads top to bottom.

Per step: sample a multi-task batch (numpy gathers), move it to the device, compute the model's
loss terms, AdamW step with linear warmup and gradient clipping. Every `log_every` steps the loss
terms, mean gate, prototype usage entropy, learning rate, samples/s and the share of step time
spent sampling go to `metrics.csv` and TensorBoard; every `eval_every` steps the model is scored
(`train.selection`: the eval-split nll, or episodes with `train.select=rollout`) and the best so
far is `best.pt`; every `checkpoint_every` steps `last.pt` is written (model, optimizer,
scheduler, step, RNG states, the best score, resolved config, normalization statistics), and
every `snapshot_every` steps (when set) the same as `step-N.pt`, kept; so
`--resume` continues exactly, with a larger `train.steps` if asked (`check_resumable`). Under
`torchrun` the same command trains with DistributedDataParallel (gloo on CPU, nccl on GPU);
rank 0 logs and checkpoints.
"""

from __future__ import annotations

import csv
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
import yaml

from geodt.core.atomic import check_name_lengths, write_text_atomic
from geodt.core.errors import GeodtError, RunFolderError
from geodt.core.names import snapshot_name
from geodt.dataset.errors import ManifestError
from geodt.dataset.manifest import parse_manifest, read_manifest_text
from geodt.train.checkpoint import (
    check_resumable,
    check_statistics,
    load_weights,
    read_checkpoint,
    save_checkpoint,
)
from geodt.train.config import RunConfig, model_config, resolve, usable_device
from geodt.train.data import MultiTaskData
from geodt.train.diagnostics import diagnose
from geodt.train.memory import reuse_freed_memory
from geodt.train.models import Model, build_model
from geodt.train.models.batch import ModelBatch, to_batch
from geodt.train.seeding import restore_rng_state, rng_state, seed_everything
from geodt.train.selection import (
    RolloutScorer,
    Score,
    check_selection,
    held_out_name,
    held_out_term,
    score,
)

EVAL_SEED_OFFSET = 1_000_003  # the eval batch is fixed: its own generator, reseeded each time


@dataclass
class Distributed:
    """Rank and world size (1 when not launched by torchrun)."""

    rank: int = 0
    world: int = 1

    @property
    def main(self) -> bool:
        return self.rank == 0


def init_distributed(device: torch.device) -> Distributed:
    """Join the process group torchrun set up, if any."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return Distributed()
    backend = "nccl" if device.type == "cuda" else "gloo"
    torch.distributed.init_process_group(backend)
    return Distributed(torch.distributed.get_rank(), world)


def pick_device(name: str, where: str = "train.device") -> torch.device:
    """`auto` is CUDA when present, else the CPU; a device this machine lacks is refused
    naming `where` (`usable_device`)."""
    name = usable_device(name, where)
    if name.startswith("cuda") and "LOCAL_RANK" in os.environ:
        name = f"cuda:{os.environ['LOCAL_RANK']}"
    return torch.device(name)


class LossModule(torch.nn.Module):
    """Wraps a model so that `forward` returns its loss: DDP syncs gradients of forward only."""

    def __init__(self, model: Model) -> None:
        super().__init__()
        self.model = model

    def forward(self, batch: ModelBatch) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        return self.model.loss(batch)


def warmup_schedule(optimizer: torch.optim.Optimizer,
                    warmup_steps: int) -> torch.optim.lr_scheduler.LambdaLR:
    """Linear warmup to the base learning rate, then constant."""
    return torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda step: min(1.0, (step + 1) / max(1, warmup_steps)))


@dataclass
class TrainResult:
    """Where the run is and how it ended."""

    folder: Path
    steps: int
    last_loss: float
    best: Score | None  # the evaluation that chose best.pt


class MetricLog:
    """CSV and TensorBoard writers for one run (rank 0 only)."""

    def __init__(self, folder: Path) -> None:
        from torch.utils.tensorboard import SummaryWriter

        self.folder = folder
        self.tensorboard = SummaryWriter(str(folder / "tensorboard"))
        self.files: dict[str, tuple[Any, csv.DictWriter]] = {}

    def write(self, name: str, step: int, values: dict[str, float]) -> None:
        row = {"step": step, **values}
        if name not in self.files:
            path = self.folder / f"{name}.csv"
            handle = path.open("a", newline="")
            writer = csv.DictWriter(handle, fieldnames=list(row), extrasaction="ignore")
            if path.stat().st_size == 0:
                writer.writeheader()
            self.files[name] = (handle, writer)
        handle, writer = self.files[name]
        writer.writerow(row)
        handle.flush()
        for key, value in values.items():
            self.tensorboard.add_scalar(f"{name}/{key}", value, step)

    def close(self) -> None:
        for handle, _ in self.files.values():
            handle.close()
        self.tensorboard.close()


def default_run_dir(manifest: Path, config: RunConfig) -> Path:
    return Path("runs") / "train" / f"{manifest.stem}-{config.model.name}-seed{config.train.seed}"


def load_config(manifest: Path, overrides: list[str]) -> RunConfig:
    """The resolved configuration of a manifest with `--set` overrides."""
    if not manifest.is_file():
        raise RunFolderError(manifest, None, "no such manifest file")
    parsed = parse_manifest(read_manifest_text(manifest), manifest)
    try:
        return resolve(parsed.sections, overrides)
    except GeodtError as exc:
        raise type(exc)(manifest, exc.key, exc.reason) from None


class Trainer:
    """Everything one run holds: data, model, optimizer, schedule, generators and logs."""

    def __init__(self, manifest: Path, config: RunConfig, folder: Path,
                 resuming: bool = False, rollout_scorer: RolloutScorer | None = None) -> None:
        """`rollout_scorer` scores the model with `train.select=rollout` (the evaluation
        layer's `rollout_values`); the other selection needs none."""
        self.config, self.folder = config, folder
        self.rollout_scorer = rollout_scorer
        self.manifest = Path(manifest).resolve()
        self.device = pick_device(config.train.device)
        reuse_freed_memory()
        self.dist = init_distributed(self.device)
        self.sampler = seed_everything(config.train.seed + self.dist.rank)
        self.data = MultiTaskData.for_run(manifest, config, save_new_splits=not resuming)
        check_selection(config.train.select, self.data, rollout_scorer)
        settings = model_settings(config, self.data)
        self.max_timestep: int | None = getattr(settings, "max_timestep", None)
        check_time_limits(self.data, self.max_timestep)
        self.model: Model = build_model(config.model.name, settings)
        self.model.to(self.device)
        groups = self.model.optimizer_groups(config.train.weight_decay)
        # One fused kernel per step instead of a loop over parameters (CPU and CUDA).
        self.optimizer = torch.optim.AdamW(groups, lr=config.train.learning_rate, fused=True)
        # The entropy temperature stays out of clipping: its gradient would dominate the norm.
        self.clipped = [p for g in groups if g["name"] != "temperature" for p in g["params"]]
        self.scheduler = warmup_schedule(self.optimizer, config.train.warmup_steps)
        self.step = 0
        self.validated = False  # the first batch is checked against the model's contract
        self.best: Score | None = None
        self.loss_module: torch.nn.Module = LossModule(self.model)
        if self.dist.world > 1:
            self.loss_module = torch.nn.parallel.DistributedDataParallel(self.loss_module)

    @property
    def rank_batch(self) -> int:
        return max(1, self.config.train.batch_size // self.dist.world)

    def checkpoint_state(self) -> dict[str, Any]:
        return {"model": self.model.state_dict(), "optimizer": self.optimizer.state_dict(),
                "scheduler": self.scheduler.state_dict(), "step": self.step,
                "best": self.best.to_dict() if self.best else None,
                "rng": rng_state(self.sampler),
                "config": self.config.to_dict(), "normalization": self.data.normalization(),
                "state_dim": self.data.state_dim, "act_dim": self.data.act_dim,
                "manifest": str(self.manifest)}

    def save(self, name: str) -> None:
        if self.dist.main:
            save_checkpoint(self.checkpoint_state(), self.folder / name)

    def restore(self, path: Path) -> None:
        """Continue from checkpoint `path`: the same data and configuration (but for the
        `RESUMABLE` settings), or an error."""
        state = read_checkpoint(path, self.device)
        check_resumable(path, state, self.config.to_dict())
        check_statistics(path, state, self.data)
        for key in ("optimizer", "scheduler", "rng"):
            if key not in state:
                raise RunFolderError(path, key, "missing; not a checkpoint to resume from")
        load_weights(self.model, state["model"], path)
        load_weights(self.optimizer, state["optimizer"], path, "optimizer")
        self.scheduler.load_state_dict(state["scheduler"])
        self.step, self.best = state["step"], Score.from_dict(state.get("best"))
        restore_rng_state(state["rng"], self.sampler)

    def sample(self, rng: np.random.Generator, split: str = "train") -> ModelBatch:
        cfg = self.config
        arrays = self.data.sample(self.rank_batch, cfg.model.context, cfg.prompt.length, rng,
                                  split)
        return to_batch(arrays, self.device)

    def train_step(self) -> tuple[dict[str, float], float]:
        """One optimizer step; returns the loss terms and the seconds spent sampling."""
        self.model.train()
        started = time.perf_counter()
        batch = self.sample(self.sampler)
        sampling = time.perf_counter() - started
        if not self.validated:  # once: it costs a device sync
            batch.validate(self.data.state_dim, self.data.act_dim, self.max_timestep)
            self.validated = True
        loss, terms = self.loss_module(batch)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if self.config.train.grad_clip > 0:
            torch.nn.utils.clip_grad_norm_(self.clipped, self.config.train.grad_clip)
        self.optimizer.step()
        self.model.after_step()
        self.scheduler.step()
        self.step += 1
        return {k: float(v) for k, v in terms.items()}, sampling

    @torch.no_grad()
    def eval_terms(self) -> dict[str, float]:
        """The held-out term (the Transformers' action nll, BC's mse; none for the Q-learners)
        and the total loss on a fixed batch of the eval split (dropout off)."""
        self.model.eval()
        seed = self.config.train.seed + EVAL_SEED_OFFSET
        devices = [self.device.index or 0] if self.device.type == "cuda" else []
        # The models that draw in their loss (the VAEs' latents) draw the same numbers at every
        # evaluation, and training's own stream goes on as if none had happened.
        with torch.random.fork_rng(devices=devices):
            torch.manual_seed(seed)
            loss, terms = self.model.loss(self.sample(np.random.default_rng(seed), "eval"))
        term = held_out_term(self.config.model.name)
        held_out = {} if term is None else {held_out_name(term): float(terms[term])}
        return {**held_out, "loss": float(loss)}


def model_settings(config: RunConfig, data: MultiTaskData) -> Any:
    """The chosen model's own config for the run's data (`config.model_config`)."""
    return model_config(config, data.state_dim, data.act_dim)


def check_time_limits(data: MultiTaskData, max_timestep: int | None) -> None:
    """Refuse a Transformer whose timestep embedding (`model.max_timestep` rows) cannot hold
    every step of a task's episodes: the steps past it would all share its last row, silently,
    in training and in evaluation alike. Step models (no embedding) pass None."""
    if max_timestep is None:
        return
    for task in data.tasks:
        if task.horizon > max_timestep:
            raise ManifestError(data.manifest.path, "model.max_timestep",
                                f"{max_timestep}, but {task.entry.id}'s episodes run to "
                                f"{task.horizon} steps; set model.max_timestep to at least "
                                f"{task.horizon}")


# What a run writes into its folder: any of them there means the folder holds (part of) a run.
RUN_FILES = ("last.pt", "best.pt", "config.yaml", "train.csv", "eval.csv", "gradients.csv",
             "tensorboard", "eval")
LOGS = ("train", "eval", "gradients")


def prepare_folder(folder: Path, resume: bool) -> Path | None:
    """Create the run folder; return the checkpoint to resume from. A folder with files of a
    run is refused unless it is resumed, and resuming needs its `last.pt`."""
    last = folder / "last.pt"
    if folder.exists() and not folder.is_dir():
        raise RunFolderError(folder, None, "is a file; --out names the run's folder")
    found = [name for name in RUN_FILES if (folder / name).exists()]
    if found and not resume:
        raise RunFolderError(folder, None, f"holds a run ({', '.join(found)}); pass --resume to "
                             "continue it, or choose another --out")
    if resume and not last.exists():
        raise RunFolderError(folder, "last.pt", "nothing to resume: no checkpoint yet (a run "
                             "that stopped before its first one starts again in a new or emptied "
                             "folder)")
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise RunFolderError(folder, None, f"cannot create the run folder ({exc.strerror})") \
            from None
    return last if resume else None


def trim_logs(folder: Path, step: int) -> None:
    """Drop the log rows written after checkpoint `step` (they are logged again as the run
    continues) and a last row cut short by an interrupt."""
    for name in LOGS:
        path = folder / f"{name}.csv"
        if not path.exists():
            continue
        with path.open(newline="") as handle:  # keep the csv module's \r\n line ends
            lines = handle.read().splitlines(keepends=True)
        whole = lines[:-1] if lines and not lines[-1].endswith("\n") else lines
        kept = whole[:1] + [line for line in whole[1:] if _row_step(line) <= step]
        if kept != lines:
            write_text_atomic(path, "".join(kept), newline="")


def _row_step(line: str) -> int:
    head = line.split(",", 1)[0]
    return int(head) if head.isdigit() else 1 << 62  # an unreadable row goes too


def train_with_overrides(manifest: Path, overrides: list[str], out: Path | None = None,
                         resume: bool = False, progress: Any = None,
                         rollout_scorer: RolloutScorer | None = None) -> TrainResult:
    """`train` with the configuration of a manifest and `--set` overrides (`load_config`): what
    `geodt train --manifest M --set ...` does."""
    return train(manifest, load_config(manifest, overrides), out, resume, progress,
                 rollout_scorer)


def train(manifest: Path, config: RunConfig, out: Path | None = None, resume: bool = False,
          progress: Any = None, rollout_scorer: RolloutScorer | None = None) -> TrainResult:
    """Train a model on a manifest's data with the resolved `config` (`load_config`);
    `progress(step, total, terms)` is called after each log. `train.select=rollout` needs a
    `rollout_scorer` (geodt.evaluate.selection.rollout_values)."""
    pick_device(config.train.device)  # a device this machine lacks: refused before any file
    folder = out or default_run_dir(manifest, config)
    check_name_lengths(folder, "--out", written=False)
    checkpoint = prepare_folder(folder, resume)
    trainer = Trainer(manifest, config, folder, resuming=checkpoint is not None,
                      rollout_scorer=rollout_scorer)
    if checkpoint is not None:
        trainer.restore(checkpoint)
        trainer.data.save_splits()
    if trainer.dist.main:
        if checkpoint is not None:
            trim_logs(folder, trainer.step)
        write_text_atomic(folder / "config.yaml",
                          yaml.safe_dump(config.to_dict(), sort_keys=False))
    log = MetricLog(folder) if trainer.dist.main else None
    terms: dict[str, float] = {}
    try:
        terms = _loop(trainer, log, progress)
    finally:
        if log:
            log.close()
        if trainer.dist.world > 1:
            torch.distributed.destroy_process_group()
    last_loss = terms.get("loss/total", math.nan)
    return TrainResult(folder, trainer.step, last_loss, trainer.best)


def _loop(trainer: Trainer, log: MetricLog | None, progress: Any) -> dict[str, float]:
    cfg = trainer.config.train
    terms: dict[str, float] = {}
    window_start, sampling = time.perf_counter(), 0.0
    steps_in_window = 0
    while trainer.step < cfg.steps:
        terms, seconds = trainer.train_step()
        sampling += seconds
        steps_in_window += 1
        step = trainer.step
        if step % cfg.log_every == 0 or step == cfg.steps:
            elapsed = time.perf_counter() - window_start
            rates = {"lr": float(trainer.scheduler.get_last_lr()[0]),
                     "samples_per_s": steps_in_window * cfg.batch_size / elapsed,
                     "sampling_share": sampling / elapsed}
            if log:
                log.write("train", step, {**terms, **rates})
            if progress:
                progress(step, cfg.steps, {**terms, **rates})
            window_start, sampling, steps_in_window = time.perf_counter(), 0.0, 0
        if cfg.gradient_diagnostic and step % cfg.diagnostic_every == 0:
            values = diagnose(trainer, max(1, cfg.batch_size // len(trainer.data.tasks)))
            if log:
                log.write("gradients", step, values)
        if step % cfg.eval_every == 0 or step == cfg.steps:
            result = score(trainer, trainer.eval_terms())
            if log:
                log.write("eval", step, result.values)
            if result.better_than(trainer.best):
                trainer.best = result
                trainer.save("best.pt")
        # The snapshot first: a last.pt of step N means step-N.pt is there too, so a run
        # resumed from it never skips one.
        if cfg.snapshot_every and step % cfg.snapshot_every == 0:
            trainer.save(f"{snapshot_name(step)}.pt")
        if step % cfg.checkpoint_every == 0 or step == cfg.steps:
            trainer.save("last.pt")
    return terms
