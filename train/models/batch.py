"""The data contract between the trainer and the models: `ModelBatch` in, `ModelOutput` out.

Shapes: B = batch, H = context (window length), K = prompt length, d = padded state dim (the
largest state size of the family; each sample's real dims are marked in `state_dim_mask`),
A = action dim. Windows are LEFT-padded (real steps last), prompts RIGHT-padded (real steps
first), the layout `dataset.sampling` produces. Models never receive a task id.

Cost units. `costs_to_go` and `prompt_costs_to_go` are whatever the trainer feeds as the cost
conditioning (already scaled/transformed by it). `cost_scale` is the task's cost scale kappa
expressed in the SAME units as `prompt_costs_to_go`: GeoDT's feasibility weight (eq. 10) uses
`prompt_costs_to_go / cost_scale`, which is then independent of any common factor the trainer
applied to both. (If the trainer divides costs by kappa itself, it passes `cost_scale = 1`.)
`step_costs` are in those units too, and `step_rewards` carry the trainer's reward scale, so a
model that learns values from single steps (BCQ-L, CPQ) sees the costs and rewards it is
conditioned on elsewhere.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, fields
from typing import Any, cast

import numpy as np
import torch
from torch import Tensor

__all__ = ["COST_TRANSFORMS", "PROMPT_FIELDS", "ModelBatch", "ModelOutput", "Prompt",
           "random_batch", "to_batch"]

PROMPT_FIELDS = ("prompt_states", "prompt_actions", "prompt_returns_to_go",
                 "prompt_costs_to_go", "prompt_timesteps", "prompt_mask")


@dataclass
class ModelBatch:
    """One training (or evaluation) batch; every field is a torch tensor.

    Window fields (B, H, ...): `states` (B,H,d) float, `actions` (B,H,A), `returns_to_go` (B,H),
    `costs_to_go` (B,H), `timesteps` (B,H) long, `mask` (B,H) bool (True = real step),
    `next_states` (B,H,d) (successor of each step), `next_valid` (B,H) bool (True where that
    successor is a real, non-absorbing state), `step_costs` (B,H) per-step cost c_t,
    `step_rewards` (B,H) per-step reward r_t (scaled like `returns_to_go`).
    Per sample: `state_dim_mask` (B,d) bool (True = a real dim of the sample's task), `cost_scale`
    (B,) float (kappa, see the module docstring), `horizon` (B,) long (the task's time limit T:
    the episode length a per-step cost limit is spread over).
    Prompt fields (B, K, ...), RIGHT-padded; optional because CDT does not use a prompt.
    """

    states: Tensor
    actions: Tensor
    returns_to_go: Tensor
    costs_to_go: Tensor
    timesteps: Tensor
    mask: Tensor
    next_states: Tensor
    next_valid: Tensor
    state_dim_mask: Tensor
    cost_scale: Tensor
    step_costs: Tensor
    step_rewards: Tensor
    horizon: Tensor
    prompt_states: Tensor | None = None
    prompt_actions: Tensor | None = None
    prompt_returns_to_go: Tensor | None = None
    prompt_costs_to_go: Tensor | None = None
    prompt_timesteps: Tensor | None = None
    prompt_mask: Tensor | None = None

    @property
    def batch_size(self) -> int:
        return self.states.shape[0]

    @property
    def context(self) -> int:
        return self.states.shape[1]

    def to(self, device: torch.device | str, non_blocking: bool = False) -> ModelBatch:
        """A copy with every tensor moved to `device`."""
        moved = {f.name: None if getattr(self, f.name) is None
                 else getattr(self, f.name).to(device, non_blocking=non_blocking)
                 for f in fields(self)}
        return self.replace(**moved)

    def replace(self, **changes: Tensor | None) -> ModelBatch:
        """A copy with some fields replaced (tests and evaluation use this)."""
        # One value type cannot say which fields may be None; the dataclass checks the names.
        return dataclasses.replace(self, **cast("dict[str, Any]", changes))

    def require_prompt(self, model: str) -> Prompt:
        """The prompt's fields; ValueError naming the missing ones when it is incomplete."""
        missing = [name for name in PROMPT_FIELDS if getattr(self, name) is None]
        if missing:
            raise ValueError(f"{model} needs a prompt, but the batch has no {', '.join(missing)}")
        return Prompt(**{name.removeprefix("prompt_"): getattr(self, name)
                         for name in PROMPT_FIELDS})

    def validate(self, state_dim: int, act_dim: int, max_timestep: int | None = None) -> None:
        """Check shapes, dtypes and timestep range; raise ValueError naming the field on a mismatch.

        Costs a device sync when `max_timestep` is given, so call it on the first batch, not on
        every batch. The models clamp timesteps into range silently.
        """
        B, H = self.states.shape[:2]
        expected: dict[str, tuple[int, ...]] = {
            "states": (B, H, state_dim), "actions": (B, H, act_dim), "returns_to_go": (B, H),
            "costs_to_go": (B, H), "timesteps": (B, H), "mask": (B, H),
            "next_states": (B, H, state_dim), "next_valid": (B, H),
            "state_dim_mask": (B, state_dim), "cost_scale": (B,), "step_costs": (B, H),
            "step_rewards": (B, H), "horizon": (B,),
        }
        if self.prompt_states is not None:
            K = self.prompt_states.shape[1]
            expected.update({
                "prompt_states": (B, K, state_dim), "prompt_actions": (B, K, act_dim),
                "prompt_returns_to_go": (B, K), "prompt_costs_to_go": (B, K),
                "prompt_timesteps": (B, K), "prompt_mask": (B, K),
            })
        for name, shape in expected.items():
            value = getattr(self, name)
            if value is None:
                raise ValueError(f"{name}: missing; expected a tensor of shape {shape}")
            if tuple(value.shape) != shape:
                raise ValueError(f"{name}: shape {tuple(value.shape)}, expected {shape}")
        for name in ("mask", "next_valid", "state_dim_mask", "prompt_mask"):
            value = getattr(self, name)
            if value is not None and value.dtype != torch.bool:
                raise ValueError(f"{name}: dtype {value.dtype}, expected torch.bool")
        for name in ("timesteps", "prompt_timesteps", "horizon"):
            value = getattr(self, name)
            if value is not None and value.dtype != torch.long:
                raise ValueError(f"{name}: dtype {value.dtype}, expected torch.long")
        if max_timestep is not None:
            for name, mask in (("timesteps", self.mask), ("prompt_timesteps", self.prompt_mask)):
                value = getattr(self, name)
                if value is None or mask is None or not bool(mask.any()):
                    continue
                real = value[mask]
                if int(real.min()) < 0 or int(real.max()) >= max_timestep:
                    raise ValueError(f"{name}: real steps span [{int(real.min())}, "
                                     f"{int(real.max())}], outside [0, {max_timestep}); raise "
                                     f"max_timestep in the model config")
        if bool((self.cost_scale <= 0).any()):
            raise ValueError("cost_scale: every kappa must be > 0")
        if bool((self.horizon < 1).any()):
            raise ValueError("horizon: every time limit must be >= 1")


@dataclass(frozen=True)
class Prompt:
    """A batch's prompt once `ModelBatch.require_prompt` found every field: (B, K, ...),
    RIGHT-padded, as the `prompt_*` fields of `ModelBatch`."""

    states: Tensor
    actions: Tensor
    returns_to_go: Tensor
    costs_to_go: Tensor
    timesteps: Tensor
    mask: Tensor


@dataclass
class ModelOutput:
    """What every model's `forward` returns; fields a model does not produce are None.

    `action_mean`, `action_log_std` (B,H,A): the diagonal Gaussian of eq. 17 for the action of
    each step, read from that step's state/z token output. The rest is for losses and logging:
    `cost_logits` (B,H) (CDT's per-step cost classifier), `gate` (B,H,d) (eq. 3, zero on padded
    dims), `s_geo` (B,H,d) (eq. 4 of the window states, the input of f_psi), `c_geo` (B,D)
    (eq. 13), `beta` (B,M) (eq. 12), `feasibility` (B,K) (w of eq. 10), `prompt_attention`
    (B,K,K) (A or A_safe of eq. 8/10).
    """

    action_mean: Tensor
    action_log_std: Tensor
    cost_logits: Tensor | None = None
    gate: Tensor | None = None
    s_geo: Tensor | None = None
    c_geo: Tensor | None = None
    beta: Tensor | None = None
    feasibility: Tensor | None = None
    prompt_attention: Tensor | None = None

    @property
    def action_std(self) -> Tensor:
        return self.action_log_std.exp()

    def distribution(self) -> torch.distributions.Normal:
        """The per-dimension Normal of eq. 17 (sum `log_prob` over the last dim for the joint)."""
        return torch.distributions.Normal(self.action_mean, self.action_std)


def random_batch(batch_size: int, context: int, prompt: int, state_dim: int, act_dim: int,
                 generator: torch.Generator | None = None, real_dims: int | None = None,
                 pad_steps: int = 0, pad_prompt: int = 0) -> ModelBatch:
    """A synthetic batch with the contract's layout, for tests and throughput checks.

    `real_dims` (default all) marks the first dims of every sample as real and zeroes the rest;
    `pad_steps` left-pads every window, `pad_prompt` right-pads every prompt. Padded entries
    are zero, as `dataset.sampling` leaves them.
    """
    g = generator
    B, H, K, d, A = batch_size, context, prompt, state_dim, act_dim
    real_dims = d if real_dims is None else real_dims
    if not 0 < real_dims <= d or not 0 <= pad_steps < H or not 0 <= pad_prompt < K:
        raise ValueError("need 0 < real_dims <= state_dim, 0 <= pad_steps < context and "
                         "0 <= pad_prompt < prompt")
    dim_mask = torch.zeros(B, d, dtype=torch.bool)
    dim_mask[:, :real_dims] = True
    mask = torch.ones(B, H, dtype=torch.bool)
    mask[:, :pad_steps] = False
    prompt_mask = torch.ones(B, K, dtype=torch.bool)
    if pad_prompt:
        prompt_mask[:, K - pad_prompt:] = False

    def window(*shape: int) -> Tensor:
        return torch.randn(*shape, generator=g)

    states = window(B, H + 1, d) * dim_mask[:, None, :]
    costs = (torch.rand(B, H + 1, generator=g) < 0.3).float()
    step = torch.arange(H + 1)[None, :] + torch.randint(0, 50, (B, 1), generator=g)
    ctg = costs.flip(1).cumsum(1).flip(1)
    m = mask.float()
    batch = ModelBatch(
        states=states[:, :H] * m[..., None],
        actions=torch.tanh(window(B, H, A)) * m[..., None],
        returns_to_go=window(B, H).abs() * m,
        costs_to_go=ctg[:, :H] * m,
        timesteps=step[:, :H] * mask,
        mask=mask,
        next_states=states[:, 1:] * m[..., None],
        next_valid=mask.clone(),
        state_dim_mask=dim_mask,
        cost_scale=torch.full((B,), 2.0),
        step_costs=costs[:, :H] * m,
        # from the draws made already, so that the prompt's draws stay as they were
        step_rewards=torch.sin(states[:, :H, 0]) * m,
        horizon=torch.full((B,), 200, dtype=torch.long),
    )
    pm = prompt_mask.float()
    p_costs = (torch.rand(B, K, generator=g) < 0.3).float()
    return batch.replace(
        prompt_states=window(B, K, d) * dim_mask[:, None, :] * pm[..., None],
        prompt_actions=torch.tanh(window(B, K, A)) * pm[..., None],
        prompt_returns_to_go=window(B, K).abs() * pm,
        prompt_costs_to_go=p_costs.flip(1).cumsum(1).flip(1) * pm,
        prompt_timesteps=torch.arange(K)[None, :].expand(B, K) * prompt_mask,
        prompt_mask=prompt_mask,
    )


# How the trainer may turn raw cost-to-go into the model's `costs_to_go` input (REFERENCE §6,
# "Cost-to-go conditioning"): a named transform tied to the task's cost scale kappa, instead of
# OSRL's unnamed `50 - C`: "kappa" divides by the task's kappa, "none" feeds it raw
# (`train.data.MultiTaskData.cost_unit` applies it). The models never apply it themselves; their
# configs record the name.
COST_TRANSFORMS = ("kappa", "none")


def cost_transform_problem(name: str) -> str | None:
    """Why `name` is not a cost transform (the reason of the error every reader of
    `train.cost_transform` raises), or None when it is one."""
    if name in COST_TRANSFORMS:
        return None
    return f"{name!r}; expected one of {', '.join(COST_TRANSFORMS)}"


def to_batch(arrays: dict[str, np.ndarray], device: torch.device) -> ModelBatch:
    """numpy batch -> ModelBatch of tensors on `device`."""
    return ModelBatch(**{k: torch.as_tensor(v, device=device) for k, v in arrays.items()})
