"""One collection job: PPO-Lagrangian at one threshold (or one linear schedule) and one seed.

A job's folder holds `config.json`, `checkpoint.pt` (written at every rollout boundary, after
the policy update, and at the end), `shards/` (episodes committed atomically before each
checkpoint), `logs/attempt-N/` (SB3's CSV and TensorBoard output), `progress.json` and, when
finished, `done.json` (its shards as paths inside the folder, each with the sha256 it had when
written, which a merge checks: `read_done`, `verify_shards`). A resume must keep the run's
settings (`check_resumable`); one with more steps extends a finished run from its final
checkpoint.

Resuming after Ctrl-C or `kill -9` loads the checkpoint (policy, cost critic, both optimizers,
Lagrange state, timestep count, RNG states, committed shards), removes any shard written after it,
and continues. Episodes that were in progress are dropped (a Bullet env's state cannot be saved),
so committed episodes are never lost or duplicated; the envs start new episodes, so what follows
a resume differs from an uninterrupted run's (`JobResult.resumes` counts the resumes, and the
dataset's card names the runs that had any).

The checkpoint holds tensors and plain values only (NumPy's global state in its dict form, the
key as a list of ints) and is read with `torch.load(weights_only=True)`: a file whose pickle
names any other object, such as a `__reduce__` that would run code, or one written by an earlier
version that kept a numpy array, is refused without being unpickled.
"""

from __future__ import annotations

import json
import pickle
import random
import re
import warnings
from dataclasses import asdict, dataclass, field
from functools import partial
from pathlib import Path

import numpy as np
import torch as th
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import configure
from stable_baselines3.common.monitor import Monitor
from stable_baselines3.common.vec_env import DummyVecEnv

from geodt.collect.config import number_text, schedule_label
from geodt.collect.defaults import (
    COST_MEASURES,
    DEFAULT_ENVS,
    DEFAULT_GAMMA,
    DEFAULT_LEARNING_RATE,
    DEFAULT_N_STEPS,
    LAGRANGIANS,
)
from geodt.collect.envs import ReproducibleEnv
from geodt.collect.lagrange import multiplier_from_state
from geodt.collect.ppo_lag import CostLimit, PPOLagrangian, linear_schedule
from geodt.collect.recorder import (
    EpisodeRecorder,
    RunInfo,
    ShardStore,
    shard_sha256,
    write_json_atomic,
)
from geodt.collect.workers import stop_requested
from geodt.core.atomic import atomic_path
from geodt.core.errors import OptionError, RunFolderError
from geodt.core.parsing import load_json
from geodt.core.settings import refused_change
from geodt.dataset.envs import task_facts
from geodt.dataset.errors import HashMismatchError


@dataclass
class PPOSettings:
    """PPO-Lagrangian hyperparameters. FSRL's PPO-Lag values but for the initial log std (FSRL
    -0.5), the epochs (FSRL 4), the update interval (FSRL: every 20 episodes; here every
    rollout of n_steps x envs steps) and the minibatch (docs/collector.md, "PPO settings")."""

    learning_rate: float = DEFAULT_LEARNING_RATE
    n_steps: int = DEFAULT_N_STEPS  # per env and rollout
    batch_size: int = 512  # FSRL uses 256; 512 halves the optimizer steps per rollout
    n_epochs: int = 10  # FSRL: 4
    gamma: float = DEFAULT_GAMMA
    gae_lambda: float = 0.95
    clip_range: float = 0.2
    target_kl: float | None = 0.02
    vf_coef: float = 0.25
    max_grad_norm: float = 0.5
    net_arch: tuple[int, ...] = (128, 128)
    log_std_init: float = 0.0  # the Gaussian policy's initial log std (SB3's default)
    cost_window: int | None = None  # latest episodes lambda is updated from (None: one per env)
    lambda_max: float | None = None  # the most lambda may grow to (None: no bound)
    std_anneal: tuple[float, float] | None = None  # fixed action std, start -> end over the run


@dataclass
class JobSpec:
    """Everything that defines one run."""

    run_id: str
    env_id: str
    seed: int
    total_steps: int
    run_dir: str
    threshold: float | None = None
    schedule: tuple[float, float] | None = None  # linear limit from start to end
    n_envs: int = DEFAULT_ENVS
    lagrangian: str = LAGRANGIANS[0]
    cost_measure: str = COST_MEASURES[0]
    torch_threads: int = 1
    ppo: PPOSettings = field(default_factory=PPOSettings)

    @classmethod
    def from_dict(cls, data: dict) -> JobSpec:
        data = dict(data)
        ppo = {**data["ppo"], "net_arch": tuple(data["ppo"]["net_arch"])}
        if ppo.get("std_anneal") is not None:
            ppo["std_anneal"] = tuple(ppo["std_anneal"])
        data["ppo"] = PPOSettings(**ppo)
        if data.get("schedule") is not None:
            data["schedule"] = tuple(data["schedule"])
        return cls(**data)

    def label(self) -> str:
        limit = schedule_label(self.schedule) if self.schedule else number_text(
            self.fixed_threshold())
        return f"{self.env_id} limit {limit} seed {self.seed}"

    def fixed_threshold(self) -> float:
        """The threshold of a run without a schedule (OptionError when it has neither)."""
        if self.threshold is None:
            raise OptionError(None, "threshold", f"run {self.run_id} has neither a threshold "
                                                 f"nor a schedule; expected one")
        return self.threshold

    def cost_limit(self) -> float | CostLimit:
        """The run's cost limit: its linear schedule, else its fixed threshold."""
        return linear_schedule(*self.schedule) if self.schedule else self.fixed_threshold()


@dataclass
class JobResult:
    """A finished run: where its shards are, their sha256 (taken as each was written) and how
    much it collected. Its `done.json` (`record`) lists the shards relative to the run folder."""

    run_id: str
    shards: list[str]
    episodes: int
    timesteps: int
    shard_sha256: list[str] = field(default_factory=list)
    resumes: int = 0  # times it went on from a checkpoint (each drops its envs' open episodes)

    def record(self, folder: Path) -> dict:
        """What `done.json` holds: the shards as paths inside `folder`, the run folder."""
        inside = [Path(s).relative_to(folder).as_posix() for s in self.shards]
        return {**asdict(self), "shards": inside}


# Settings a resumed run may change: where its folder is, its thread count (bits can then
# differ from a straight run's), and its length unless a schedule or an annealed std is laid
# over that length. The rest would mix two runs' settings in one run's episodes.
RESUMABLE = frozenset({"run_dir", "torch_threads", "total_steps"})


def check_can_start(spec: JobSpec, resume: bool) -> None:
    """Refuse to overwrite an unfinished run unless asked to resume it, and to continue (or
    reuse, when finished) a run with settings other than those it was started with."""
    folder = Path(spec.run_dir)
    checkpoint, finished = folder / "checkpoint.pt", finished_result(spec)
    if checkpoint.exists() and finished is None and not resume:
        raise RunFolderError(folder, None, "holds an unfinished run; pass --resume to continue "
                             "it or choose another --out")
    if (checkpoint.exists() or finished) and (folder / "config.json").exists():
        check_resumable(folder / "config.json", spec)
    if resume and finished is not None and extends(spec, finished):
        check_extendable(checkpoint, finished)


def check_extendable(checkpoint: Path, result: JobResult) -> None:
    """Refuse to extend a finished run whose checkpoint is not at its end (one written before
    runs saved a final checkpoint): continuing from it would collect its last rollout again
    and replace that rollout's committed episodes."""
    steps = (load_checkpoint(checkpoint)["counters"]["num_timesteps"] if checkpoint.exists()
             else None)
    if steps != result.timesteps:
        raise RunFolderError(checkpoint, None, f"the run finished at {result.timesteps} steps "
                             f"but its checkpoint holds {steps}; it cannot be extended without "
                             "replacing episodes it recorded: start a new run (another --out)")


def finished_result(spec: JobSpec) -> JobResult | None:
    """The run's result if it has finished (its `done.json`), else None; RunFolderError naming
    `done.json` and the key when the record is not one this run wrote (`read_done`)."""
    done = Path(spec.run_dir) / "done.json"
    return read_done(done, spec) if done.exists() else None


_SHA256 = re.compile(r"[0-9a-f]{64}")
_COUNTS = ("episodes", "timesteps", "resumes")


def read_done(done: Path, spec: JobSpec) -> JobResult:
    """The result recorded in a run's `done.json`: its shards, each resolved against the run
    folder (symlinks followed) and refused when it leaves the folder's `shards/`, with the
    sha256 each had when written. A record without hashes (written before runs kept them) is
    refused: its shards cannot be checked."""
    try:
        raw = load_json(done.read_bytes(), done, None, RunFolderError)
    except OSError as exc:
        raise RunFolderError(done, None, f"cannot be read ({exc.strerror or exc})") from None
    if not isinstance(raw, dict):
        raise RunFolderError(done, None, "not a run's done record; expected a JSON object")
    if raw.get("run_id") != spec.run_id:
        raise RunFolderError(done, "run_id", f"not this folder's run; expected {spec.run_id}")
    raw = {"resumes": 0, **raw}  # a record written before runs counted their resumes
    for key in _COUNTS:
        if type(raw.get(key)) is not int or raw[key] < 0:
            raise RunFolderError(done, key, "expected a whole number >= 0")
    shards, hashes = raw.get("shards"), raw.get("shard_sha256")
    if not isinstance(shards, list) or not all(isinstance(s, str) for s in shards):
        raise RunFolderError(done, "shards", "expected a list of paths")
    if hashes is None:
        raise RunFolderError(done, "shard_sha256", "missing: the run finished before runs "
                             "recorded their shards' hashes, so its shards cannot be checked; "
                             "remove this done.json and run the same command with --resume "
                             "(the run continues from its checkpoint and records them)")
    if not isinstance(hashes, list) or len(hashes) != len(shards) or \
            not all(isinstance(h, str) and _SHA256.fullmatch(h) for h in hashes):
        raise RunFolderError(done, "shard_sha256", f"expected one sha256 (64 hex digits) "
                             f"per shard ({len(shards)})")
    folder = Path(spec.run_dir)
    paths = [inside_shards(folder, entry, done, f"shards[{i}]") for i, entry in enumerate(shards)]
    return JobResult(spec.run_id, [str(p) for p in paths], raw["episodes"], raw["timesteps"],
                     list(hashes), raw["resumes"])


def inside_shards(folder: Path, entry: str, done: Path, key: str) -> Path:
    """`entry` resolved against the run folder; RunFolderError naming `done` and `key` when it,
    or a symlink on its way, leads out of the folder's `shards/`."""
    shards = (folder / "shards").resolve()
    path = folder / entry
    try:
        target = path.resolve()
    except (OSError, RuntimeError):  # a symlink loop (RuntimeError before Python 3.13)
        target = None
    if target is None or target == shards or not target.is_relative_to(shards):
        raise RunFolderError(done, key, f"leads outside the run folder's shards ({shards}); "
                             "expected a shard the run wrote there")
    return path


def verify_shards(result: JobResult) -> list[Path]:
    """The result's shards, each checked against the sha256 recorded when it was written;
    HashMismatchError naming the shard that differs (changed or replaced since)."""
    for shard, expected in zip(result.shards, result.shard_sha256, strict=True):
        found = shard_sha256(Path(shard))
        if found != expected:
            raise HashMismatchError(shard, "sha256", f"is {found[:16]}..., not the "
                                    f"{expected[:16]}... that the run's done.json recorded "
                                    "when the shard was written: the shard was changed or "
                                    "replaced since; remove the run's folder to collect it "
                                    "again")
    return [Path(s) for s in result.shards]


def extends(spec: JobSpec, finished: JobResult | None) -> bool:
    """Whether `spec` asks the run that finished with `finished` for more steps than it ran."""
    return finished is not None and spec.total_steps > finished.timesteps


def check_resumable(config: Path, spec: JobSpec) -> None:
    """RunFolderError naming the first setting of `spec` that differs from the run's saved
    `config.json` beyond `RESUMABLE` (a saved setting older versions lacked reads as its
    default)."""
    try:
        saved = asdict(JobSpec.from_dict(json.loads(config.read_text())))
    except (OSError, ValueError, TypeError, KeyError) as exc:
        raise RunFolderError(config, None, f"not a readable run configuration "
                             f"({type(exc).__name__}: {exc})") from None
    laid_over_length = spec.schedule or spec.ppo.std_anneal
    resumable = RESUMABLE - {"total_steps"} if laid_over_length else RESUMABLE
    refused = refused_change(saved, asdict(spec), resumable, "run")
    if refused:
        key, change = refused
        raise RunFolderError(config, key, f"{change}; a resume continues a "
                             "run with the settings it started with: start a new run (another "
                             "--out) for other settings")


def run_job(spec: JobSpec, resume: bool = False) -> JobResult:
    """Train PPO-Lagrangian for `spec.total_steps` env steps, recording every episode."""
    folder = Path(spec.run_dir)
    done = folder / "done.json"
    check_can_start(spec, resume)
    finished = finished_result(spec)
    if finished is not None and not (resume and extends(spec, finished)):
        return finished
    done.unlink(missing_ok=True)  # an extended run is unfinished until it reaches its steps
    checkpoint = folder / "checkpoint.pt"
    folder.mkdir(parents=True, exist_ok=True)
    write_json_atomic(folder / "config.json", asdict(spec))
    th.set_num_threads(spec.torch_threads)
    model, envs = build_model(spec)
    store = ShardStore(folder / "shards")
    attempt = _restore(model, envs, store, checkpoint) if checkpoint.exists() else 0
    if not checkpoint.exists():
        store.restore([], 0)  # a run that died before its first checkpoint starts clean
    model.set_logger(configure(str(folder / "logs" / f"attempt-{attempt}"), ["csv", "tensorboard"]))
    recorder = EpisodeRecorder(RunInfo(spec.run_id, spec.env_id, envs[0].max_episode_steps), store)
    boundary = RolloutBoundary(recorder, envs, folder, spec, attempt)
    remaining = spec.total_steps - model.num_timesteps
    if remaining > 0:
        model.learn(remaining, callback=[recorder, boundary], reset_num_timesteps=False)
    if stop_requested():  # learn() returned early: the pool's owner stops the run
        raise KeyboardInterrupt
    recorder.commit()
    _save(model, envs, store, checkpoint, attempt)  # so that `--resume --steps` can extend it
    result = JobResult(spec.run_id, [str(p) for p in store.paths()], store.episodes,
                       model.num_timesteps, list(store.sha256), attempt)
    write_json_atomic(done, result.record(folder))
    return result


def build_model(spec: JobSpec) -> tuple[PPOLagrangian, list[ReproducibleEnv]]:
    """The run's PPO-Lagrangian model on its envs, as `spec` defines them (no checkpoint read)."""
    seeds = np.random.SeedSequence(spec.seed).generate_state(spec.n_envs)
    envs = [ReproducibleEnv(spec.env_id, int(s)) for s in seeds]
    vec = DummyVecEnv([partial(Monitor, e) for e in envs])
    ppo = asdict(spec.ppo)
    net_arch = list(ppo.pop("net_arch"))
    policy_kwargs = {"net_arch": net_arch, "log_std_init": ppo.pop("log_std_init")}
    facts = task_facts(spec.env_id)
    model = PPOLagrangian("MlpPolicy", vec, cost_limit=spec.cost_limit(),
                          lagrangian=spec.lagrangian, cost_measure=spec.cost_measure,
                          horizon=facts.max_episode_steps if facts else 1,
                          cost_net_arch=net_arch, schedule_steps=spec.total_steps,
                          seed=spec.seed, verbose=0,
                          policy_kwargs=policy_kwargs, **ppo)
    return model, envs


def _save(model: PPOLagrangian, envs: list[ReproducibleEnv], store: ShardStore, path: Path,
          attempt: int) -> None:
    state = {
        "policy": model.policy.state_dict(),
        "policy_optimizer": model.policy.optimizer.state_dict(),
        "cost_critic": model.cost_critic.state_dict(),
        "cost_optimizer": model.cost_optimizer.state_dict(),
        "multiplier": model.multiplier.state_dict(),
        "recent_episode_costs": list(model.recent_episode_costs),
        "counters": {"num_timesteps": model.num_timesteps, "n_updates": model._n_updates,
                     "policy_updates": model.policy_updates, "episode_num": model._episode_num},
        "store": store.state(),
        "rng": {"python": random.getstate(), "numpy": _numpy_state(),
                "torch": th.get_rng_state(), "envs": [e.rng_state() for e in envs]},
        "attempt": attempt,
    }
    with atomic_path(path) as tmp:
        th.save(state, tmp)


def _numpy_state() -> dict:
    """NumPy's global generator state as plain values (no array)."""
    state = np.random.get_state(legacy=False)
    inner = state["state"]
    return {**state, "state": {"key": [int(v) for v in inner["key"]], "pos": int(inner["pos"])}}


def _set_numpy_state(state: dict) -> None:
    inner = state["state"]
    np.random.set_state({**state, "state": {"key": np.asarray(inner["key"], dtype=np.uint32),
                                            "pos": inner["pos"]}})


_REFUSED_GLOBAL = re.compile(r"GLOBAL (\S+) was not an allowed global")


def load_checkpoint(path: Path) -> dict:
    """A job's checkpoint read with `torch.load(weights_only=True)`; RunFolderError naming the
    file when it is damaged or its pickle names anything but tensors and plain values."""
    try:
        with warnings.catch_warnings():  # torch warns of pickle protocols it was not written with
            warnings.simplefilter("ignore")
            state = th.load(path, weights_only=True)
    except pickle.UnpicklingError as exc:
        found = _REFUSED_GLOBAL.search(str(exc))
        if found is None:
            raise RunFolderError(path, None, "not a readable checkpoint (UnpicklingError)") \
                from None
        raise RunFolderError(path, None, f"its pickle names {found.group(1)}; a checkpoint may "
                             "hold only tensors and plain values, so it is refused without being "
                             "unpickled (that could run code). One written by an earlier geodt "
                             "holds numpy arrays this way: remove the run's folder to start it "
                             "again") from None
    except Exception as exc:  # RuntimeError, EOFError, ... for a damaged file
        raise RunFolderError(path, None, f"not a readable checkpoint ({type(exc).__name__})") \
            from None
    if not isinstance(state, dict):
        raise RunFolderError(path, None, f"holds a {type(state).__name__}; not a job checkpoint")
    return state


def _restore(model: PPOLagrangian, envs: list[ReproducibleEnv], store: ShardStore,
             path: Path) -> int:
    state = load_checkpoint(path)
    model.policy.load_state_dict(state["policy"])
    model.policy.optimizer.load_state_dict(state["policy_optimizer"])
    model.cost_critic.load_state_dict(state["cost_critic"])
    model.cost_optimizer.load_state_dict(state["cost_optimizer"])
    model.multiplier = multiplier_from_state(state["multiplier"])
    model.recent_episode_costs.extend(state.get("recent_episode_costs", []))
    counters = state["counters"]
    model.num_timesteps, model._n_updates = counters["num_timesteps"], counters["n_updates"]
    model.policy_updates, model._episode_num = counters["policy_updates"], counters["episode_num"]
    store.restore(state["store"]["committed"], state["store"]["episodes"],
                  state["store"].get("sha256"))
    random.setstate(state["rng"]["python"])
    _set_numpy_state(state["rng"]["numpy"])
    th.set_rng_state(state["rng"]["torch"])
    for env, rng in zip(envs, state["rng"]["envs"], strict=True):
        env.set_rng_state(rng)
    return int(state["attempt"]) + 1


class RolloutBoundary(BaseCallback):
    """Commits episodes and checkpoints between rollouts; reports progress."""

    model: PPOLagrangian

    def __init__(self, recorder: EpisodeRecorder, envs: list[ReproducibleEnv], folder: Path,
                 spec: JobSpec, attempt: int) -> None:
        super().__init__()
        self.recorder, self.envs, self.folder = recorder, envs, folder
        self.spec, self.attempt = spec, attempt

    def _on_training_start(self) -> None:
        self.start_timesteps = self.model.num_timesteps

    def _on_rollout_start(self) -> None:
        if self.model.num_timesteps > self.start_timesteps:
            self.recorder.commit()
            _save(self.model, self.envs, self.recorder.store, self.folder / "checkpoint.pt",
                  self.attempt)

    def _on_step(self) -> bool:
        return not stop_requested()

    def _on_rollout_end(self) -> None:
        model = self.model
        rewards = [info["r"] for info in model.ep_info_buffer or []]
        write_json_atomic(self.folder / "progress.json", {
            "run_id": self.spec.run_id, "label": self.spec.label(),
            "timesteps": model.num_timesteps, "total": self.spec.total_steps,
            "ep_reward_mean": float(np.mean(rewards)) if rewards else None,
            "ep_cost_mean": model.last_episode_cost if np.isfinite(model.last_episode_cost)
            else None,
            "lagrange_multiplier": model.multiplier.value,
            "cost_limit": model.current_cost_limit(),
            "episodes": self.recorder.store.episodes + len(self.recorder.pending),
        })
