"""Multi-task training data without task identifiers.

- Each task's dataset is read once and checked against the content hash its manifest pins.
- Episodes are split by trajectory with the split persisted beside the manifest (the same file
  `geodt dataset split --manifest` writes); an existing split is reused and verified.
- States are normalized (`data.state_norm`) with the mean and standard deviation of the TRAIN
  split (every step): "task" (the default) per task and dim, which brings every task to mean 0;
  "pooled" per dim over the train steps of every task that has the dim, so the statistics a state
  gets depend on its size alone, not on which task it comes from, and tasks whose states differ
  in place stay apart (docs/model.md has the measurements behind the default); "none" leaves
  states raw. Statistics from the train split only keep the held-out episodes
  unseen; dims with std below 1e-6 are left unscaled. The evaluator applies the same
  statistics, saved in every checkpoint.
- States of one family have different dims per task (Car 7/8/33/39): they are zero-padded to the
  family maximum, and `state_dim_mask` marks the real dims; the model never gets a task id.
- Every batch draws equally from every task (Prompt-DT practice) and every sample gets a prompt
  drawn from the same task's split (real episodes only, uniformly).
- Training windows (train split only; eval-split windows stay as the data is) can come from a
  table with Pareto-relabelled copies of episodes (`data.augment`, `dataset.augment`) and pick
  episodes by cost-dependent weights (`data.episode_weighting`, `dataset.sampling.cost_weights`),
  the data side of OSRL's CDT. Both are drawn once, seeded by `train.seed`, when the data loads.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from geodt.dataset import io
from geodt.dataset.augment import RelabelSettings, relabel
from geodt.dataset.envs import task_facts
from geodt.dataset.errors import HashMismatchError, ManifestError
from geodt.dataset.hashing import content_hash
from geodt.dataset.manifest import DatasetEntry, Manifest, how_to_get, load_manifest
from geodt.dataset.model import Trajectories
from geodt.dataset.sampling import (
    EpisodeTable,
    PromptBatch,
    WindowBatch,
    cost_weights,
    sample_prompts,
    sample_windows,
)
from geodt.dataset.split import Split, load_split, make_split, save_splits
from geodt.train.config import STATE_NORMS, DataConfig, RunConfig
from geodt.train.models.batch import cost_transform_problem

STD_FLOOR = 1e-6
# The generator stream of the augmentation, apart from any other use of train.seed.
AUGMENT_STREAM = 17


@dataclass(frozen=True)
class StateMoments:
    """Count, mean and variance per dim (float64) of a task's train-split states."""

    count: int
    mean: np.ndarray
    var: np.ndarray

    @classmethod
    def of(cls, states: np.ndarray) -> StateMoments:
        states = states.astype(np.float64)
        return cls(len(states), states.mean(axis=0), states.var(axis=0))


@dataclass
class TaskData:
    """One task: its manifest entry, split tables and the state statistics it is scaled with.

    `moments` are the train split's state moments (what `data.state_norm: pooled` combines);
    `windows` is the train table training windows come from (relabelled copies and row weights
    included); None means `train` itself.
    """

    entry: DatasetEntry
    train: EpisodeTable
    eval: EpisodeTable
    state_mean: np.ndarray
    state_std: np.ndarray
    moments: StateMoments
    windows: EpisodeTable | None = None

    @property
    def obs_dim(self) -> int:
        return len(self.state_mean)

    @property
    def horizon(self) -> int:
        """The task's time limit T (Bullet-Safety-Gym's, else the longest recorded episode)."""
        facts = task_facts(self.entry.env_id)
        if facts is not None:
            return facts.max_episode_steps
        return int(max(self.train.lengths.max(initial=1), self.eval.lengths.max(initial=1)))

    def normalize(self, states: np.ndarray) -> np.ndarray:
        return (states - self.state_mean) / self.state_std

    def window_table(self, split: str) -> EpisodeTable:
        """Where training windows of `split` come from."""
        if split != "train":
            return self.eval
        return self.train if self.windows is None else self.windows

    def prompt_table(self, split: str) -> EpisodeTable:
        """Where prompts of `split` come from: the split's real episodes."""
        return self.train if split == "train" else self.eval


def floored_std(var: np.ndarray) -> np.ndarray:
    """Standard deviations with those below `STD_FLOOR` set to 1 (those dims stay unscaled)."""
    std = np.sqrt(var)
    std[std < STD_FLOOR] = 1.0
    return std


def pooled_statistics(moments: list[StateMoments], dim: int) -> tuple[np.ndarray, np.ndarray]:
    """Mean and floored std per dim over every step of the tasks that have the dim (a task of
    fewer dims does not count towards the others)."""
    count = np.zeros(dim)
    total = np.zeros(dim)
    squares = np.zeros(dim)
    for m in moments:
        d = len(m.mean)
        count[:d] += m.count
        total[:d] += m.count * m.mean
        squares[:d] += m.count * (m.var + m.mean ** 2)
    mean = total / count
    return mean, floored_std(np.maximum(squares / count - mean ** 2, 0.0))


def load_task(entry: DatasetEntry, split: Split, manifest_path: Path | None = None) -> TaskData:
    """Read one dataset, verify its content hash and the entry's counts, and build its split
    tables."""
    path = entry.resolved_path()
    data = io.read(path, fmt=entry.format)
    actual = content_hash(data)
    if actual != entry.content_hash:
        raise HashMismatchError(path, f"{entry.id}.content_hash",
                                f"content hash {actual[:16]}... differs from the manifest's "
                                f"{entry.content_hash[:16]}...; "
                                f"{how_to_get(entry.id, entry.robot, entry.task)}")
    check_entry_matches(entry, data, manifest_path)
    train = EpisodeTable.from_trajectories(data, np.asarray(split.train, dtype=np.int64))
    held_out = split.eval or split.train  # a one-episode dataset evaluates on its train episode
    evaluation = EpisodeTable.from_trajectories(data, np.asarray(held_out, dtype=np.int64))
    moments = StateMoments.of(data.columns["observations"][_steps_of(train)])
    return TaskData(entry, train, evaluation, moments.mean.astype(np.float32),
                    floored_std(moments.var).astype(np.float32), moments)


def check_entry_matches(entry: DatasetEntry, data: Trajectories,
                        manifest_path: Path | None) -> None:
    """The manifest entry's env, counts and dims against the file it names (a right hash with
    a wrong count would make splits and batches for other data)."""
    found = {"env_id": data.meta.env_id or entry.env_id, "episodes": data.n_episodes,
             "transitions": data.n_transitions,
             "obs_dim": data.columns["observations"].shape[1],
             "act_dim": data.columns["actions"].shape[1]}
    for key, value in found.items():
        recorded = getattr(entry, key)
        if recorded != value:
            raise ManifestError(manifest_path, f"{entry.id}.{key}",
                                f"{recorded!r}, but {entry.resolved_path()} holds {value!r}")


def _steps_of(table: EpisodeTable) -> np.ndarray:
    offsets = np.arange(table.n_steps) - np.repeat(table.cum_lengths - table.lengths,
                                                   table.lengths)
    return np.repeat(table.starts, table.lengths) + offsets


def splits_for(manifest: Manifest, eval_fraction: float,
               seed: int) -> tuple[dict[str, Split], bool]:
    """Each dataset's persisted split, missing ones made with the seed; and whether any was
    made (the caller saves them once the data is verified, so a wrong manifest leaves no split
    file behind).

    A split made for other data (its content hash differs) stops the run: re-split explicitly.
    """
    splits: dict[str, Split] = {}
    made = False
    for entry in manifest.datasets:
        try:
            splits[entry.id] = load_split(manifest.path, entry.id, entry.content_hash)
        except ManifestError:  # no split file yet, or none for this dataset
            splits[entry.id] = make_split(entry.id, entry.content_hash, entry.episodes,
                                          eval_fraction, seed)
            made = True
    return splits, made


def check_training_kappas(manifest: Manifest) -> None:
    """Refuse a task with kappa 0 (a manifest accepts it: eq. 21's normalized cost has a form
    for it): training conditions on cost in units of kappa (the cost-to-go with
    `train.cost_transform=kappa`, eq. 10's feasibility weight always), which would divide by 0."""
    for entry in manifest.datasets:
        if not entry.kappa > 0:
            raise ManifestError(manifest.path, f"{entry.id}.kappa",
                                f"{entry.kappa:g}; training conditions on cost in units of kappa "
                                "and needs kappa > 0")


class MultiTaskData:
    """All tasks of a training manifest, with batch and prompt sampling."""

    def __init__(self, manifest_path: str | Path, eval_fraction: float = 0.1,
                 split_seed: int = 0, reward_scale: float = 0.1,
                 cost_transform: str = "kappa", save_new_splits: bool = True,
                 options: DataConfig | None = None, seed: int = 0) -> None:
        """`save_new_splits=False` keeps splits made here unsaved until `save_splits()` (a
        resume saves them only once its checkpoint is known to fit). `options` is the run's
        `data` section (None: its defaults); `seed` seeds the augmentation."""
        self.options = options or DataConfig()
        manifest = load_manifest(manifest_path, verify=False)  # hashes are checked on read
        if not manifest.datasets:
            raise ManifestError(manifest.path, "datasets", "a training manifest needs datasets")
        check_training_kappas(manifest)
        splits, made = splits_for(manifest, eval_fraction, split_seed)
        self.manifest = manifest
        self.tasks = [load_task(e, splits[e.id], manifest.path) for e in manifest.datasets]
        self._unsaved = list(splits.values()) if made else []
        if save_new_splits:
            self.save_splits()
        act_dims = {t.entry.act_dim for t in self.tasks}
        if len(act_dims) > 1:
            raise ManifestError(manifest.path, "datasets", f"tasks have different action dims "
                                f"{sorted(act_dims)}; train one robot family per manifest")
        self.act_dim = act_dims.pop()
        self.state_dim = max(t.obs_dim for t in self.tasks)
        self.reward_scale = reward_scale
        problem = cost_transform_problem(cost_transform)
        if problem:
            raise ManifestError(manifest.path, "train.cost_transform", problem)
        self.cost_transform = cost_transform
        self._scale_states()
        for index, task in enumerate(self.tasks):
            task.windows = self.training_windows(task, np.random.default_rng(
                [seed, AUGMENT_STREAM, index]))

    @classmethod
    def for_run(cls, manifest_path: str | Path, config: RunConfig,
                save_new_splits: bool = True) -> MultiTaskData:
        """The data of a resolved run configuration (split, reward scale, cost transform, the
        `data` section and the train seed)."""
        return cls(manifest_path, config.split.eval_fraction, config.split.seed,
                   config.train.reward_scale, config.train.cost_transform, save_new_splits,
                   options=config.data, seed=config.train.seed)

    def _scale_states(self) -> None:
        """Give every task the state statistics `data.state_norm` asks for."""
        mode = self.options.state_norm
        if mode not in STATE_NORMS:
            raise ManifestError(self.manifest.path, "data.state_norm",
                                f"{mode!r}; expected one of {', '.join(STATE_NORMS)}")
        if mode == "task":
            return
        if mode == "pooled":
            mean, std = pooled_statistics([t.moments for t in self.tasks], self.state_dim)
        else:
            mean, std = np.zeros(self.state_dim), np.ones(self.state_dim)
        for task in self.tasks:
            task.state_mean = mean[: task.obs_dim].astype(np.float32)
            task.state_std = std[: task.obs_dim].astype(np.float32)

    def training_windows(self, task: TaskData, rng: np.random.Generator) -> EpisodeTable:
        """The train table with `data.augment`'s relabelled copies and
        `data.episode_weighting`'s row weights (the plain train table when both are off)."""
        opts = self.options
        table = task.train
        if opts.safe_only:
            table = self._safe_episodes(task)
        if opts.augment > 0:
            settings = RelabelSettings(opts.augment, opts.augment_degree, opts.augment_headroom,
                                       opts.augment_max_decrease)
            copies = relabel(table.episode_costs(), table.episode_returns(), settings, rng)
            table = table.with_copies(copies.rows, copies.return_shift, copies.cost_shift)
        try:
            weights = cost_weights(table.episode_costs(), task.entry.kappa,
                                   opts.episode_weighting)
        except ValueError as exc:
            raise ManifestError(self.manifest.path, "data.episode_weighting",
                                f"{task.entry.id}: {exc}") from None
        return table.weighted(weights)

    def _safe_episodes(self, task: TaskData) -> EpisodeTable:
        """The train table's episodes with cost return <= kappa (`data.safe_only`)."""
        table = task.train
        safe = np.flatnonzero(table.episode_costs() <= task.entry.kappa)
        if len(safe) == 0:
            raise ManifestError(self.manifest.path, "data.safe_only",
                                f"{task.entry.id}: no train episode costs <= kappa "
                                f"({task.entry.kappa:g}); nothing to train on")
        return table.subset(safe)

    def cost_unit(self, task: TaskData) -> float:
        """What cost-to-go is divided by before the model sees it."""
        return task.entry.kappa if self.cost_transform == "kappa" else 1.0

    def per_task_counts(self, batch_size: int) -> list[int]:
        """Equal draws per task; the remainder goes to the first tasks."""
        n = len(self.tasks)
        return [batch_size // n + (i < batch_size % n) for i in range(n)]

    def sample(self, batch_size: int, context: int, prompt: int, rng: np.random.Generator,
               split: str = "train") -> dict[str, np.ndarray]:
        """One batch of windows and prompts as numpy arrays (fields of `ModelBatch`)."""
        parts = [self.task_batch(task, n, context, prompt, rng, split)
                 for task, n in zip(self.tasks, self.per_task_counts(batch_size), strict=True)
                 if n > 0]
        return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}

    def pad_states(self, task: TaskData, states: np.ndarray, mask: np.ndarray) -> np.ndarray:
        """Normalized states zero-padded to the family's state dim; zero where `mask` is False."""
        out = np.zeros((*states.shape[:-1], self.state_dim), dtype=np.float32)
        out[..., : task.obs_dim] = task.normalize(states) * mask[..., None]
        return out

    def conditioning(self, task: TaskData, segment: WindowBatch | PromptBatch, unit: float,
                      prefix: str = "") -> dict[str, np.ndarray]:
        """What windows and prompts share, as the model is fed it: padded normalized states,
        actions, scaled return-to-go, cost-to-go in units of `unit`, timesteps and mask."""
        fields = {
            "states": self.pad_states(task, segment.states, segment.mask),
            "actions": segment.actions,
            "returns_to_go": segment.returns_to_go * self.reward_scale,
            "costs_to_go": segment.costs_to_go / unit,
            "timesteps": segment.timesteps,
            "mask": segment.mask,
        }
        return {prefix + key: value for key, value in fields.items()}

    def task_batch(self, task: TaskData, n: int, context: int, prompt: int,
                    rng: np.random.Generator, split: str) -> dict[str, np.ndarray]:
        """`n` windows (and prompts) of one task."""
        unit = self.cost_unit(task)
        w = sample_windows(task.window_table(split), n, context, rng)
        dim_mask = np.zeros((n, self.state_dim), dtype=bool)
        dim_mask[:, : task.obs_dim] = True
        batch = {
            **self.conditioning(task, w, unit),
            "next_states": self.pad_states(task, w.next_states, w.mask),
            "next_valid": w.next_valid,
            "state_dim_mask": dim_mask,
            # kappa in the units the prompt's cost-to-go is given in (the model's contract)
            "cost_scale": np.full(n, task.entry.kappa / unit, dtype=np.float32),
            "step_costs": w.costs / np.float32(unit),
            "step_rewards": w.rewards * np.float32(self.reward_scale),
            "horizon": np.full(n, task.horizon, dtype=np.int64),
        }
        if prompt > 0:
            batch |= self.conditioning(task, sample_prompts(task.prompt_table(split), n, prompt,
                                                            rng), unit, prefix="prompt_")
        return batch

    def save_splits(self) -> None:
        """Save the splits made for datasets that had none (once)."""
        if self._unsaved:
            save_splits(self.manifest.path, self._unsaved)
            self._unsaved = []

    def normalization(self) -> list[dict]:
        """Per-task statistics and facts the evaluator needs (saved in checkpoints)."""
        return [{"id": t.entry.id, "env_id": t.entry.env_id, "obs_dim": t.obs_dim,
                 "content_hash": t.entry.content_hash, "state_mean": t.state_mean.tolist(),
                 "state_std": t.state_std.tolist(), "kappa": t.entry.kappa,
                 "cost_unit": self.cost_unit(t), "reward_range": t.entry.reward_range,
                 "state_norm": self.options.state_norm}
                for t in self.tasks]
