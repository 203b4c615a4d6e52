"""Small building blocks shared by the model modules: MLPs, masked reductions, optimizer groups.

Nothing here is specific to one model. `parameter_groups` encodes two practices the trainer needs
to follow for every model of this package (see its docstring): no weight decay on biases, norms,
embeddings and prototypes, and the entropy temperature kept out of weight decay and gradient
clipping.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from typing import overload

from torch import Tensor, nn

from geodt.train.models.batch import cost_transform_problem

__all__ = [
    "INITS",
    "TEMPERATURE_PARAMETER",
    "apply_init",
    "check_positive_integers",
    "PromptedModelConfig",
    "SequenceModelConfig",
    "count_parameters",
    "expand_dim_mask",
    "masked_mean",
    "mlp",
    "named_parameter_shapes",
    "parameter_groups",
]

# Name (last component) of the learnable log-temperature of the entropy term (policy.py).
TEMPERATURE_PARAMETER = "log_alpha"
# Parameters whose last name component is one of these are never weight-decayed.
_NO_DECAY_NAMES = ("bias", TEMPERATURE_PARAMETER, "prototypes")


def mlp(in_dim: int, hidden_dim: int, out_dim: int, n_hidden: int = 1,
        dropout: float = 0.0, activation: type[nn.Module] = nn.GELU) -> nn.Sequential:
    """`n_hidden` Linear + `activation` (+ dropout) layers of width `hidden_dim`, then a Linear
    output."""
    if n_hidden < 1:
        raise ValueError(f"n_hidden must be >= 1, got {n_hidden}")
    layers: list[nn.Module] = []
    width = in_dim
    for _ in range(n_hidden):
        layers += [nn.Linear(width, hidden_dim), activation()]
        if dropout > 0:
            layers.append(nn.Dropout(dropout))
        width = hidden_dim
    layers.append(nn.Linear(width, out_dim))
    return nn.Sequential(*layers)


def masked_mean(values: Tensor, mask: Tensor, dim: int | tuple[int, ...] | None = None) -> Tensor:
    """Mean of `values` over the entries where `mask` is True (broadcast to `values`).

    With `dim=None` the result is a scalar. An all-False slice gives 0 (never NaN), so an empty
    prompt or a window without any valid pair cannot poison a batch.
    """
    mask = mask.to(values.dtype).expand_as(values)
    total = (values * mask).sum() if dim is None else (values * mask).sum(dim)
    count = mask.sum() if dim is None else mask.sum(dim)
    return total / count.clamp(min=1.0)


@overload
def expand_dim_mask(dim_mask: Tensor, like: Tensor) -> Tensor: ...
@overload
def expand_dim_mask(dim_mask: None, like: Tensor) -> None: ...
@overload
def expand_dim_mask(dim_mask: Tensor | None, like: Tensor) -> Tensor | None: ...
def expand_dim_mask(dim_mask: Tensor | None, like: Tensor) -> Tensor | None:
    """Reshape a per-sample state-dimension mask (B, d) to broadcast against `like` (B, ..., d)."""
    if dim_mask is None:
        return None
    if dim_mask.shape[0] != like.shape[0] or dim_mask.shape[-1] != like.shape[-1]:
        raise ValueError(f"state_dim_mask has shape {tuple(dim_mask.shape)}, which does not fit "
                         f"states of shape {tuple(like.shape)}; expected (B, d) with the same B, d")
    return dim_mask.view(dim_mask.shape[0], *([1] * (like.dim() - 2)), dim_mask.shape[-1])


def _no_decay(name: str, param: nn.Parameter, module_types: dict[str, type]) -> bool:
    leaf = name.rsplit(".", 1)[-1]
    owner = module_types.get(name.rsplit(".", 1)[0] if "." in name else "")
    if leaf in _NO_DECAY_NAMES or param.dim() < 2:
        return True
    return owner is not None and issubclass(owner, (nn.Embedding, nn.LayerNorm))


def parameter_groups(model: nn.Module, weight_decay: float) -> list[dict]:
    """AdamW parameter groups: "decay", "no_decay" and "temperature" (each with a "name" key).

    - "decay": weight matrices of Linear layers and the like, with `weight_decay`.
    - "no_decay": biases, LayerNorm and Embedding weights, prototypes (decay would pull the
      prototype memory to the origin), with weight decay 0.
    - "temperature": the entropy temperature `log_alpha`, weight decay 0. Decay would drag the
      temperature to 1 whatever the target entropy says. Keep this group out of gradient
      clipping too: its gradient (alpha * (entropy - target)) is unrelated to the model's and,
      clipped jointly at 0.25, it would scale down every other gradient. OSRL trains the
      temperature with an optimizer of its own for the same reason.

    Empty groups are left out.
    """
    module_types = {name: type(module) for name, module in model.named_modules()}
    groups: dict[str, list[nn.Parameter]] = {"decay": [], "no_decay": [], "temperature": []}
    for name, param in model.named_parameters():
        if not param.requires_grad:
            continue
        if name.rsplit(".", 1)[-1] == TEMPERATURE_PARAMETER:
            groups["temperature"].append(param)
        elif _no_decay(name, param, module_types):
            groups["no_decay"].append(param)
        else:
            groups["decay"].append(param)
    decay = {"decay": weight_decay, "no_decay": 0.0, "temperature": 0.0}
    return [{"name": k, "params": v, "weight_decay": decay[k]} for k, v in groups.items() if v]


def count_parameters(model: nn.Module) -> int:
    """Number of trainable scalars."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad)


def named_parameter_shapes(model: nn.Module) -> Iterator[tuple[str, tuple[int, ...]]]:
    """(name, shape) of every parameter, for comparing configurations."""
    for name, param in model.named_parameters():
        yield name, tuple(param.shape)



def check_positive_integers(config: object, names: tuple[str, ...]) -> None:
    """Raise ValueError naming the first of `names` that is not an integer >= 1."""
    for name in names:
        value = getattr(config, name)
        if not isinstance(value, int) or isinstance(value, bool) or value < 1:
            raise ValueError(f"{name} must be a positive integer, got {value!r}")


# How a Transformer's weights start (`model.init`): PyTorch's own layer defaults (Linear:
# uniform in +-1/sqrt(fan_in), Embedding: N(0, 1)), or OSRL's (and GPT-2's): every Linear and
# Embedding weight N(0, 0.02), biases 0, LayerNorm weight 1 and bias 0.
INITS = ("pytorch", "osrl")
OSRL_INIT_STD = 0.02


def apply_init(model: nn.Module, scheme: str) -> None:
    """Re-initialise `model`'s Linear, Embedding and LayerNorm layers by `scheme` (one of
    INITS); "pytorch" leaves them as built. Other parameters (prototypes, the temperature) keep
    their own initialisation."""
    if scheme == "pytorch":
        return
    for module in model.modules():
        if isinstance(module, nn.Linear | nn.Embedding):
            nn.init.normal_(module.weight, 0.0, OSRL_INIT_STD)
        if isinstance(module, nn.Linear) and module.bias is not None:
            nn.init.zeros_(module.bias)
        if isinstance(module, nn.LayerNorm):
            nn.init.ones_(module.weight)
            nn.init.zeros_(module.bias)


@dataclass
class SequenceModelConfig:
    """The fields every model config shares, with the paper's Table 5 defaults of GeoDT; a model
    config subclasses it and redeclares the fields whose default differs (CDT's context 10,
    Prompt-DT's 1 head). `cost_transform` names the transform the trainer applied to cost-to-go
    (`batch.COST_TRANSFORMS`); the models record it, never apply it."""

    state_dim: int
    act_dim: int
    embed_dim: int = 128
    n_layers: int = 3
    n_heads: int = 8
    context: int = 20
    dropout: float = 0.1
    max_timestep: int = 1000
    cost_transform: str = "kappa"
    init_temperature: float = 0.1
    log_std_min: float = -5.0
    log_std_max: float = 2.0
    init: str = "pytorch"  # INITS: how the weights start

    def __post_init__(self) -> None:
        """Validate the shared fields; raise ValueError naming the field."""
        if self.init not in INITS:
            raise ValueError(f"init must be one of {', '.join(INITS)}, got {self.init!r}")
        check_positive_integers(self, ("state_dim", "act_dim", "embed_dim", "n_layers",
                                       "n_heads", "context", "max_timestep"))
        if self.embed_dim % self.n_heads:
            raise ValueError(f"embed_dim ({self.embed_dim}) must be divisible by n_heads "
                             f"({self.n_heads})")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must lie in [0, 1), got {self.dropout}")
        if not self.init_temperature > 0:  # also refuses NaN
            raise ValueError(f"init_temperature must be > 0, got {self.init_temperature}")
        if not self.log_std_min < self.log_std_max:
            raise ValueError(f"need log_std_min < log_std_max, got {self.log_std_min}, "
                             f"{self.log_std_max}")
        problem = cost_transform_problem(self.cost_transform)
        if problem:
            raise ValueError(f"cost_transform: {problem}")


@dataclass
class PromptedModelConfig(SequenceModelConfig):
    """A model config with a prompt of `prompt` (K) steps."""

    prompt: int = 20

    def __post_init__(self) -> None:
        super().__post_init__()
        if not isinstance(self.prompt, int) or self.prompt < 1:
            raise ValueError(f"prompt must be a positive integer, got {self.prompt!r}")
