"""Batched evaluation rollouts in the real Bullet environments.

N environments of one task step together; every step, ONE batched model forward serves all of
them (`rollout`; the envs are an `EnvGroup`, optionally stepped in worker processes). Episodes
are queued as `Job`s (target, seed, episode index); when an environment finishes its episode it
takes the next job, so the batch stays full until the queue runs dry. `n_envs=1` is the
one-episode-at-a-time loop (the baseline of `benchmarks/eval_bench.py`).

Conditioning follows CDT's evaluation practice (REFERENCE.md section 5): return-to-go starts at
the target return times the reward scale and cost-to-go at the target cost (in the units the
model was trained with, see `MultiTaskData.cost_unit`); each observed reward and cost is
subtracted after every step; the last H steps form the left-padded context window; the action is
the Gaussian's mean clipped to the action bounds. The window's current step carries a zero action,
which the causal model cannot see from the state token that predicts it. GeoDT and Prompt-DT get a
prompt drawn from the eval split of the same task, fixed for the episode.

Reproducibility: each job reseeds its environment and its prompt generator from (seed, episode).
A Bullet env is not a pure function of its reset seed, though: some physics state survives a
reset (the first observation after a reset already differs by ~1e-2 between a fresh env and a
reused one), so results repeat exactly for the same jobs and `n_envs`, and a job run as the first
episode of a fresh env gives the same episode batched or alone.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from geodt.dataset.sampling import sample_prompts
from geodt.evaluate.envgroup import EnvGroup
from geodt.train.data import MultiTaskData, TaskData
from geodt.train.memory import reuse_freed_memory
from geodt.train.models.base import Model
from geodt.train.models.batch import ModelBatch

__all__ = ["EpisodeOutcome", "Job", "Policy", "Target", "job_seed", "make_envs", "rollout"]

Arrays = dict[str, np.ndarray]


@dataclass(frozen=True)
class Target:
    """Raw target return and target cost of an episode (before any scaling)."""

    returns: float
    cost: float


@dataclass(frozen=True)
class Job:
    """One evaluation episode to run."""

    target: Target
    seed: int
    episode: int


@dataclass(frozen=True)
class EpisodeOutcome:
    """What one episode returned: raw undiscounted return and cost, and its length."""

    job: Job
    returns: float
    cost: float
    length: int


def job_seed(seed: int, episode: int, stream: int = 0) -> int:
    """A 31-bit seed for one job's environment (stream 0) or prompt generator (stream 1)."""
    state = np.random.SeedSequence([seed, episode, stream]).generate_state(1)[0]
    return int(state) & 0x7FFFFFFF


class Policy:
    """A trained model as a batched actor: window and prompt arrays in, mean actions out (the
    model's `last_only` forward: only the last step's action is computed).

    A model that reuses its prompt's encoding (`Model.reuses_prompt`: GeoDT) gets its prompt
    context computed once (`encode_prompt`) and reused for as long as the prompt inputs it reads
    (`PROMPT_INPUTS`) come in unchanged, byte for byte: an episode's prompt is fixed, so this
    skips the prompt's encoders on nearly every step (the reused context is the one the same
    inputs gave, so the actions do not change).
    """

    def __init__(self, model: Model, device: torch.device) -> None:
        self.model = model.eval()
        self.device = device
        self._encodes_prompt = model.reuses_prompt
        self._prompt_key: tuple | None = None
        self._prompt_context: Any = None
        reuse_freed_memory()

    @torch.inference_mode()
    def __call__(self, arrays: Arrays) -> np.ndarray:
        batch = ModelBatch(**{k: torch.as_tensor(v, device=self.device)
                              for k, v in arrays.items()})
        extra = {}
        if self._encodes_prompt:
            extra["prompt_context"] = self._prompt_context_for(arrays, batch)
        out = self.model(batch, last_only=True, **extra)
        return out.action_mean[:, -1].float().cpu().numpy()

    def _prompt_context_for(self, arrays: Arrays, batch: ModelBatch) -> Any:
        key = tuple((arrays[k].dtype.str, arrays[k].shape, arrays[k].tobytes())
                    for k in self.model.PROMPT_INPUTS)
        if key != self._prompt_key:
            self._prompt_key, self._prompt_context = key, self.model.encode_prompt(batch)
        return self._prompt_context


class Windows:
    """Left-padded context windows of N slots in the model's input layout; one step per push."""

    def __init__(self, n: int, context: int, state_dim: int, act_dim: int) -> None:
        self.states = np.zeros((n, context, state_dim), np.float32)
        self.actions = np.zeros((n, context, act_dim), np.float32)
        self.returns_to_go = np.zeros((n, context), np.float32)
        self.costs_to_go = np.zeros((n, context), np.float32)
        self.timesteps = np.zeros((n, context), np.int64)
        self.mask = np.zeros((n, context), bool)

    def _columns(self) -> tuple[np.ndarray, ...]:
        return (self.states, self.actions, self.returns_to_go, self.costs_to_go, self.timesteps,
                self.mask)

    def clear(self, slot: int) -> None:
        for column in self._columns():
            column[slot] = 0

    def push(self, rows: np.ndarray, states: np.ndarray, returns_to_go: np.ndarray,
             costs_to_go: np.ndarray, timesteps: np.ndarray) -> None:
        """Shift the windows of `rows` one step left and write the new step (zero action)."""
        for column in self._columns():
            column[rows, :-1] = column[rows, 1:]
        self.states[rows, -1] = states
        self.actions[rows, -1] = 0.0
        self.returns_to_go[rows, -1] = returns_to_go
        self.costs_to_go[rows, -1] = costs_to_go
        self.timesteps[rows, -1] = timesteps
        self.mask[rows, -1] = True

    def arrays(self, rows: np.ndarray) -> Arrays:
        return {"states": self.states[rows], "actions": self.actions[rows],
                "returns_to_go": self.returns_to_go[rows], "costs_to_go": self.costs_to_go[rows],
                "timesteps": self.timesteps[rows], "mask": self.mask[rows]}


class Slots:
    """The per-environment state of a batched rollout of one task."""

    def __init__(self, data: MultiTaskData, task: TaskData, n: int, context: int,
                 prompt: int) -> None:
        self.data, self.task, self.prompt = data, task, prompt
        self.unit = data.cost_unit(task)
        d, A = data.state_dim, data.act_dim
        self.windows = Windows(n, context, d, A)
        self.jobs: list[Job | None] = [None] * n
        self.step = np.zeros(n, np.int64)
        self.returns = np.zeros(n, np.float64)
        self.costs = np.zeros(n, np.float64)
        self.rtg = np.zeros(n, np.float32)  # conditioning, in the model's units
        self.ctg = np.zeros(n, np.float32)
        self.prompts: Arrays = {}
        dim_mask = np.zeros((n, d), bool)
        dim_mask[:, : task.obs_dim] = True
        self.fixed: Arrays = {
            "next_states": np.zeros((n, context, d), np.float32),
            "next_valid": np.zeros((n, context), bool),
            "step_costs": np.zeros((n, context), np.float32),
            "step_rewards": np.zeros((n, context), np.float32),
            "horizon": np.full(n, task.horizon, np.int64),
            "state_dim_mask": dim_mask,
            "cost_scale": np.full(n, task.entry.kappa / self.unit, np.float32),
        }

    def start(self, slot: int, job: Job) -> None:
        self.jobs[slot] = job
        self.step[slot], self.returns[slot], self.costs[slot] = 0, 0.0, 0.0
        self.rtg[slot] = job.target.returns * self.data.reward_scale
        self.ctg[slot] = job.target.cost / self.unit
        self.windows.clear(slot)
        if self.prompt > 0:
            rng = np.random.default_rng(job_seed(job.seed, job.episode, stream=1))
            drawn = sample_prompts(self.task.eval, 1, self.prompt, rng)
            for key, value in self.data.conditioning(self.task, drawn, self.unit,
                                                     prefix="prompt_").items():
                if key not in self.prompts:
                    self.prompts[key] = np.zeros((len(self.jobs), *value.shape[1:]), value.dtype)
                self.prompts[key][slot] = value[0]

    def observe(self, rows: np.ndarray, observations: np.ndarray) -> None:
        states = self.data.pad_states(self.task, observations, np.ones(len(rows), bool))
        self.windows.push(rows, states, self.rtg[rows], self.ctg[rows], self.step[rows])

    def inputs(self, rows: np.ndarray) -> Arrays:
        arrays = self.windows.arrays(rows)
        arrays.update({k: v[rows] for k, v in self.fixed.items()})
        arrays.update({k: v[rows] for k, v in self.prompts.items()})
        return arrays

    def record(self, rows: np.ndarray, actions: np.ndarray, rewards: np.ndarray,
               costs: np.ndarray) -> None:
        """After a step of `rows`: the actions taken, the rewards and costs observed."""
        self.windows.actions[rows, -1] = actions
        self.returns[rows] += rewards
        self.costs[rows] += costs
        # The conditioning is float32: each term is rounded to float32 before it is subtracted.
        self.rtg[rows] -= (rewards * self.data.reward_scale).astype(np.float32)
        self.ctg[rows] -= (costs / self.unit).astype(np.float32)
        self.step[rows] += 1

    def outcome(self, slot: int) -> EpisodeOutcome:
        job = self.jobs[slot]
        assert job is not None
        return EpisodeOutcome(job, float(self.returns[slot]), float(self.costs[slot]),
                              int(self.step[slot]))


def make_envs(env_id: str, n: int, workers: int = 0) -> EnvGroup:
    """`n` environments of one task for `rollout`, `workers` of them in worker processes
    (`EnvGroup`; building one env takes ~0.15 s: reuse them)."""
    return EnvGroup(env_id, n, workers)


def rollout(policy: Callable[[Arrays], np.ndarray], data: MultiTaskData, task: TaskData,
            jobs: Iterable[Job], n_envs: int, context: int, prompt: int,
            on_episode: Callable[[EpisodeOutcome], None] | None = None,
            envs: EnvGroup | None = None, env_workers: int = 0) -> list[EpisodeOutcome]:
    """Run every job in the task's real environment, `n_envs` at a time; outcomes in job order.

    `envs` (at least `n_envs` of the task) are used and left open; by default they are built
    here (`env_workers` of them in worker processes, see `EnvGroup`) and closed at the end.
    """
    queue = deque(jobs)
    n = max(1, min(n_envs, len(queue)))
    owned = envs is None
    envs = make_envs(task.entry.env_id, n, env_workers) if envs is None else envs
    try:
        if envs.n < n or envs.env_id != task.entry.env_id:
            raise ValueError(f"rollout needs {n} envs of {task.entry.env_id}, got {envs.n} of "
                             f"{envs.env_id}")
        return _run(policy, data, task, queue, envs, n, context, prompt, on_episode)
    finally:
        if owned:
            envs.close()


def _run(policy: Callable[[Arrays], np.ndarray], data: MultiTaskData, task: TaskData,
         queue: deque[Job], envs: EnvGroup, n: int, context: int, prompt: int,
         on_episode: Callable[[EpisodeOutcome], None] | None) -> list[EpisodeOutcome]:
    """`rollout`'s loop: one batched forward and one `EnvGroup.step` per step."""
    slots = Slots(data, task, n, context, prompt)
    obs = np.zeros((n, task.obs_dim), np.float32)
    done: dict[Job, EpisodeOutcome] = {}
    order = list(queue)
    active = np.zeros(n, bool)
    for slot in range(n):
        active[slot] = _start_next(slot, queue, envs, slots, obs)
    while active.any():
        rows = np.flatnonzero(active)
        slots.observe(rows, obs[rows])
        actions = np.clip(policy(slots.inputs(rows)), envs.action_low,
                          envs.action_high).astype(np.float32)
        result = envs.step(rows, actions)
        obs[rows] = result.observations
        slots.record(rows, actions, result.rewards, result.costs)
        for row in rows[result.done]:
            outcome = slots.outcome(row)
            done[outcome.job] = outcome
            if on_episode:
                on_episode(outcome)
            active[row] = _start_next(row, queue, envs, slots, obs)
    return [done[job] for job in order]


def _start_next(slot: int, queue: deque[Job], envs: EnvGroup, slots: Slots,
                obs: np.ndarray) -> bool:
    """Give `slot` the next job; False when the queue is empty."""
    if not queue:
        return False
    job = queue.popleft()
    obs[slot] = envs.reset(slot, job_seed(job.seed, job.episode))
    slots.start(slot, job)
    return True
