"""Typed configuration of a training run: defaults < manifest sections < `--set` overrides.

A training manifest is a dataset manifest (see docs/data-formats.md) with extra sections:

```yaml
datasets: [...]            # one per task; each pinned by content hash
split: {eval_fraction: 0.1, seed: 0}
prompt: {length: 20}
model: {name: geodt, prototypes: 8, ...}
train: {steps: 100000, batch_size: 512, ...}
data: {state_norm: task, episode_weighting: uniform, augment: 0.0, ...}
```

`--set model.prototypes=0 --set train.steps=2000` overrides any field; values are parsed as
YAML scalars. Both layers pass the same checks: a section must be a mapping (or empty), every
setting must be known and of its default's type, numbers finite and within their bounds, and the
model's settings must pass its own config class's checks. Errors name `section.key`. The resolved
configuration is printed and saved in the run folder.
"""

from __future__ import annotations

import math
import re
from collections.abc import Iterable
from dataclasses import MISSING, asdict, dataclass, field, fields, is_dataclass
from typing import Any

from geodt.core.errors import GeodtError, OptionError
from geodt.core.parsing import described, load_yaml, name_described, split_override
from geodt.core.seeds import MAX_SEED
from geodt.dataset.errors import ManifestError
from geodt.dataset.model import MAX_EPISODE_STEPS
from geodt.dataset.sampling import EPISODE_WEIGHTINGS
from geodt.train.models import MODELS, config_class
from geodt.train.models.batch import cost_transform_problem
from geodt.train.selection import SELECTIONS, held_out_term

# The defaults that differ by model (Table 5's prompt length and gradient clipping, other `train`
# and `data` settings) are facts of the model's registry entry (train/models/__init__.py); heads
# and context are defaults of each model's own config class, the one place they are written down.
# Fields of a model's config that the trainer fills in from the data and the other sections.
TRAINER_SET = ("state_dim", "act_dim", "prompt", "cost_transform")
# Top-level manifest keys that describe the manifest and configure nothing.
MANIFEST_ONLY = ("name", "description")
# Inclusive lower bounds of numeric settings (the *_every intervals divide the step count).
AT_LEAST: dict[str, int] = {
    "split.seed": 0, "prompt.length": 0, "train.steps": 1, "train.batch_size": 1,
    "train.warmup_steps": 0, "train.weight_decay": 0, "train.seed": 0, "train.log_every": 1,
    "train.checkpoint_every": 1, "train.snapshot_every": 0, "train.eval_every": 1,
    "train.diagnostic_every": 1,
    "train.select_episodes": 1, "train.grad_clip": 0,
}
ABOVE_ZERO = ("train.learning_rate", "train.reward_scale")
# Upper bounds of the sizes a manifest or `--set` can give (docs/model.md lists them). Each is
# far past any useful run; a larger value is a typo that would otherwise end in an allocation no
# machine holds, or an integer the seeding cannot take.
MAX_WINDOW = 1000  # context and prompt steps: the longest time limit of any task (Ant Reach)
MAX_WIDTH = 4096  # embed_dim and MLP widths: 32x the paper's 128; a layer holds 16M+ weights
MAX_DEPTH = 64  # Transformer blocks or MLP hidden layers: 20x the paper's 3
MAX_HEADS = 64  # attention heads: 8x the paper's 8 (and embed_dim must divide by them)
MAX_PROTOTYPES = 1024  # GeoDT's prototype memory M: 128x the paper's 8
MAX_SAMPLES = 1024  # a Q-learner's actions per state: 100x OSRL's 10, batch x samples at once
MAX_STEPS = 10**9  # updates, and the step counts of warmup and intervals: 10^4x the paper's 10^5
MAX_BATCH = 65_536  # windows per batch: 128x the paper's 512
MAX_BATCH_STEPS = 2**22  # batch x (context + prompt) steps drawn at once: ~2 GB of float32 inputs
MAX_SELECT_EPISODES = 1000  # episodes per task of each train.select=rollout scoring: 50x eval's 20
MAX_AUGMENT = 100  # relabelled copies per train episode: the train table grows 1 + augment times
MAX_AUGMENT_DEGREE = 20  # of the fitted Pareto frontier: least squares is ill-conditioned past it
SEED_LIMIT = MAX_SEED + 1  # seeds lie in [0, 2**32) (core/seeds.py)
AT_MOST: dict[str, int] = {
    "prompt.length": MAX_WINDOW, "train.steps": MAX_STEPS, "train.batch_size": MAX_BATCH,
    "train.warmup_steps": MAX_STEPS, "train.log_every": MAX_STEPS,
    "train.checkpoint_every": MAX_STEPS, "train.snapshot_every": MAX_STEPS,
    "train.eval_every": MAX_STEPS,
    "train.diagnostic_every": MAX_STEPS, "train.select_episodes": MAX_SELECT_EPISODES,
    "data.augment": MAX_AUGMENT, "data.augment_degree": MAX_AUGMENT_DEGREE,
}
# The same for the model settings, by name, for every model that has the setting.
MODEL_AT_MOST: dict[str, int] = {
    "context": MAX_WINDOW, "embed_dim": MAX_WIDTH, "hidden_dim": MAX_WIDTH,
    "vae_hidden_dim": MAX_WIDTH, "n_layers": MAX_DEPTH, "n_hidden": MAX_DEPTH,
    "n_heads": MAX_HEADS, "prototypes": MAX_PROTOTYPES, "samples": MAX_SAMPLES,
    "max_timestep": MAX_EPISODE_STEPS,  # timestep embedding rows: no episode read is longer
}
SEEDS = ("split.seed", "train.seed")
# Whose train-split statistics scale the states (train/data.py): each task's, all tasks' pooled,
# or none.
STATE_NORMS = ("task", "pooled", "none")
# Devices a run may name: `auto` picks CUDA when this machine has it, else the CPU.
DEVICE_NAME = re.compile(r"auto|cpu|cuda(:[0-9]+)?")
DEVICE_CHOICES = "auto, cpu, cuda or cuda:N"
SHOWN_SET = 80  # characters of a refused `--set` an error line repeats


@dataclass
class SplitConfig:
    eval_fraction: float = 0.1  # App. C.3: 90/10 by trajectory
    seed: int = 0


@dataclass
class PromptConfig:
    length: int = 20


@dataclass
class ModelSection:
    """The `model` section: `name` picks the model (a key of `train.models.MODELS`);
    `settings` are the fields of that model's own config class (`GeoDTConfig`, `CDTConfig`,
    ...), starting from its defaults. The ablations of Table 2 are settings here
    (`prototypes`, `decomposition`, ...)."""

    name: str = "geodt"
    settings: dict[str, Any] = field(default_factory=lambda: model_defaults("geodt"))

    @property
    def context(self) -> int:
        """Steps per training window: the model's `context`; 1 for the step-based models,
        which have no such setting (a manifest's `model.context` is then another model's)."""
        return int(self.settings.get("context", 1))


def model_defaults(name: str) -> dict[str, Any]:
    """The default settings of a model, from its config class (minus what the trainer sets)."""
    return {f.name: f.default for f in fields(config_class(name))
            if f.name not in TRAINER_SET and f.default is not MISSING}


def _model_settings(name: str, section: dict[str, Any],
                    asked: Iterable[str] = ()) -> dict[str, Any]:
    """The model's settings from the merged `model` section. Settings of the manifest that only
    other models have (GeoDT's `prototypes` when training CDT) are left out, so that one
    manifest serves every model (`--set model.name=cdt`); a setting no model has, or one that
    `--set` asks for (`asked`) and this model lacks, is an error."""
    settings = model_defaults(name)
    elsewhere = {key for other in MODELS if other != name for key in model_defaults(other)}
    for key, value in section.items():
        if key in settings:
            settings[key] = _coerce(settings[key], value, f"model.{key}")
        elif key not in elsewhere or key in asked:
            raise ManifestError(None, f"model.{key}", f"unknown setting for {name}; known: "
                                f"{', '.join(settings)}")
    return settings


@dataclass
class TrainConfig:
    steps: int = 100_000
    batch_size: int = 512
    learning_rate: float = 1e-4
    weight_decay: float = 1e-4
    warmup_steps: int = 500
    grad_clip: float = 0.25  # the gradient norm's bound; 0: no clipping
    reward_scale: float = 0.1  # CDT's return scale
    cost_transform: str = "kappa"  # cost-to-go fed in units of the task's kappa ("none": raw)
    seed: int = 0
    device: str = "auto"
    log_every: int = 100
    checkpoint_every: int = 1000
    snapshot_every: int = 0  # also keep step-N.pt every this many steps (0: none)
    eval_every: int = 1000  # scores the model; the best so far is best.pt (train.select)
    select: str = "loss"  # best.pt by eval-split nll ("loss") or by episodes ("rollout")
    select_episodes: int = 2  # episodes per task of each evaluation with select=rollout
    gradient_diagnostic: bool = False
    diagnostic_every: int = 500


@dataclass
class DataConfig:
    """How training data is drawn and what the model's states are scaled with (train/data.py;
    docs/model.md says what each model uses)."""

    state_norm: str = "task"  # task | pooled | none: whose train-split statistics scale states
    episode_weighting: str = "uniform"  # uniform | linear | inverse (OSRL's CDT cost sampling)
    augment: float = 0.0  # Pareto-relabelled copies per filtered train episode (0: none)
    augment_degree: int = 4  # degree of the fitted Pareto frontier
    augment_headroom: float = 0.06  # target returns up to max return + this x return range
    augment_max_decrease: float = 0.17  # x return range (a repeated target's new source)
    safe_only: bool = False  # train on the episodes with cost return <= kappa alone (BC-Safe)


@dataclass
class RunConfig:
    split: SplitConfig = field(default_factory=SplitConfig)
    prompt: PromptConfig = field(default_factory=PromptConfig)
    model: ModelSection = field(default_factory=ModelSection)
    train: TrainConfig = field(default_factory=TrainConfig)
    data: DataConfig = field(default_factory=DataConfig)

    def to_dict(self) -> dict[str, Any]:
        """Plain data; the model section reads as in a manifest: `{name, **settings}`."""
        data = asdict(self)
        data["model"] = {"name": self.model.name, **self.model.settings}
        return data


def _apply(target: Any, values: dict[str, Any], where: str = "") -> None:
    known = {f.name: f for f in fields(target)}
    for key, value in values.items():
        name = f"{where}.{key}" if where else key
        if key not in known:
            raise ManifestError(None, name, f"unknown setting; known: {', '.join(known)}")
        current = getattr(target, key)
        if is_dataclass(current):
            _apply(current, _mapping(value, name), name)
        else:
            setattr(target, key, _coerce(current, value, name))


def _mapping(value: Any, where: str) -> dict[str, Any]:
    """A section's settings; an empty section (YAML null: only comments under it) has none."""
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise ManifestError(None, where, f"expected a mapping of settings, got {described(value)}")
    return value


def _coerce(current: Any, value: Any, where: str) -> Any:
    if current is None:  # an optional setting (model.hidden_dim): checked with the model
        return value
    if value is None:
        raise ManifestError(None, where, f"expected {type(current).__name__}, got null")
    if isinstance(current, bool) != isinstance(value, bool):  # YAML's true is an int in Python
        want = "true or false" if isinstance(current, bool) else type(current).__name__
        raise ManifestError(None, where, f"expected {want}, got {described(value)}")
    is_number = isinstance(value, int | float) and not isinstance(value, bool)
    if is_number and isinstance(current, int | float) and not math.isfinite(value):
        raise ManifestError(None, where, f"expected a finite number, got {value}")
    if isinstance(current, float) and is_number:
        return float(value)
    if isinstance(current, int) and is_number and float(value).is_integer():
        return int(value)
    if not isinstance(value, type(current)):
        raise ManifestError(None, where,
                            f"expected {type(current).__name__}, got {described(value)}")
    return value


def parse_overrides(items: list[str]) -> dict[str, Any]:
    """`["model.prototypes=0", "train.steps=2000"]` -> nested dict of YAML-parsed values."""
    nested: dict[str, Any] = {}
    for item in items:
        try:
            key, raw = split_override(item, dotted=False)
        except ValueError as exc:
            raise ManifestError(None, "--set", str(exc)) from None
        node = nested
        *parents, leaf = key.split(".")
        for part in parents:
            node = node.setdefault(part, {})
            if not isinstance(node, dict):
                raise ManifestError(None, "--set", f"{item!r}; an earlier --set gave "
                                    f"{part!r} a value, not settings")
        node[leaf] = _scalar(raw, item)
    return nested


def _scalar(raw: str, item: str) -> Any:
    """The YAML value of one `--set`, parsed with the manifest's bounds (`load_yaml`)."""
    if not raw.strip():
        return ""
    try:
        return load_yaml(raw, None, ManifestError)
    except ManifestError as exc:
        shown = item if len(item) <= SHOWN_SET else f"{item[:SHOWN_SET]}..."
        raise ManifestError(None, "--set", f"{shown!r}: {exc.reason}") from None


# Settings a study varies between arms of one method (docs/results.md's decisive experiments):
# `geodt eval` records them, and the report tells apart the runs of one method that differ in
# them (report/load.py, `distinguish_arms`).
ARM_SETTINGS = ("data.state_norm", "data.episode_weighting", "data.augment", "model.init",
                "train.warmup_steps")


def arm_settings(config: RunConfig) -> dict[str, Any]:
    """The run's values of ARM_SETTINGS (a model without the setting leaves it out)."""
    sections = config.to_dict()
    found = {}
    for key in ARM_SETTINGS:
        section, name = key.split(".", 1)
        if name in sections[section]:
            found[key] = sections[section][name]
    return found


def default_arm_settings(model: str) -> dict[str, Any]:
    """ARM_SETTINGS as `geodt train` resolves them for `model` with nothing set."""
    return arm_settings(resolve({"model": {"name": model}}, []))


def resolve(sections: dict[str, Any], overrides: list[str]) -> RunConfig:
    """Defaults, then the model's own (its registry entry: Table 5's and others), then the
    manifest, then `--set`; the result is checked (`check`). Errors are `ManifestError`s naming
    `section.key` and no file (the caller adds the manifest's)."""
    config = RunConfig()
    own = {k: v for k, v in sections.items() if k not in MANIFEST_ONLY}
    asked = parse_overrides(overrides)
    merged = _merge(own, asked)
    model_section = dict(_mapping(merged.pop("model", None), "model"))
    name = model_section.pop("name", config.model.name)
    if not isinstance(name, str) or name not in MODELS:
        raise ManifestError(None, "model.name", f"{name_described(name)}; expected one of "
                            f"{', '.join(MODELS)}")
    config.model = ModelSection(name, _model_settings(name, model_section,
                                                      asked.get("model", {})))
    _apply(config, MODELS[name].section_defaults())
    _apply(config, merged)
    check(config)
    return config


def check(config: RunConfig) -> None:
    """Refuse settings of the right type that cannot be right, naming `section.key`."""
    values = {f"{section}.{key}": value for section, settings in config.to_dict().items()
              if section != "model" for key, value in settings.items()}
    for key, lowest in AT_LEAST.items():
        if values[key] < lowest:
            raise ManifestError(None, key, f"expected >= {lowest}, got {values[key]!r}")
    for key in ABOVE_ZERO:
        if values[key] <= 0:
            raise ManifestError(None, key, f"expected > 0, got {values[key]!r}")
    _check_sizes(config, values)
    if not 0 <= config.split.eval_fraction < 1:
        raise ManifestError(None, "split.eval_fraction",
                            f"expected a share in [0, 1), got {config.split.eval_fraction!r}")
    if config.train.select not in SELECTIONS:
        raise ManifestError(None, "train.select", f"{config.train.select!r}; expected one of "
                            f"{', '.join(SELECTIONS)}")
    if not DEVICE_NAME.fullmatch(config.train.device):
        raise ManifestError(None, "train.device", f"{config.train.device!r}; expected "
                            f"{DEVICE_CHOICES}")
    problem = cost_transform_problem(config.train.cost_transform)
    if problem:
        raise ManifestError(None, "train.cost_transform", problem)
    _check_data(config.data)
    _check_model(config)
    _check_selection(config)


def usable_device(name: str, where: str) -> str:
    """The device `name` stands for on this machine (`auto` resolved); a name that is not one
    of DEVICE_CHOICES, or a CUDA device this machine lacks, is an OptionError naming `where`."""
    import torch

    if not isinstance(name, str) or not DEVICE_NAME.fullmatch(name):
        raise OptionError(None, where, f"{name!r}; expected {DEVICE_CHOICES}")
    if name == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda"):
        index, count = int(name.partition(":")[2] or 0), torch.cuda.device_count()
        if not torch.cuda.is_available():
            why = (f"torch {torch.__version__} is built without CUDA" if torch.version.cuda is None
                   else "no CUDA device is visible")
            raise OptionError(None, where, f"{name!r}: {why}; use cpu or auto")
        if index >= count:
            raise OptionError(None, where, f"{name!r}: this machine has {count} CUDA device(s), "
                              f"numbered from 0")
    return name


def check_seed(value: int, key: str, error: type[GeodtError] = ManifestError) -> None:
    """Refuse a seed outside [0, SEED_LIMIT), naming `key`."""
    if not 0 <= value < SEED_LIMIT:
        raise error(None, key, f"expected a seed in [0, 2**32), got {value!r}")


def _check_sizes(config: RunConfig, values: dict[str, Any]) -> None:
    """The upper bounds (AT_MOST, MODEL_AT_MOST, MAX_BATCH_STEPS) and the seeds' range."""
    for key in SEEDS:
        check_seed(values[key], key)
    sized = {**{key: (values[key], most) for key, most in AT_MOST.items()},
             **{f"model.{key}": (config.model.settings[key], most)
                for key, most in MODEL_AT_MOST.items() if key in config.model.settings}}
    for key, (value, most) in sized.items():
        # a setting of another type (hidden_dim "wide") is refused by its own check
        if isinstance(value, int | float) and not isinstance(value, bool) and value > most:
            raise ManifestError(None, key, f"expected <= {most}, got {value!r}")
    steps = config.train.batch_size * (config.model.context + config.prompt.length)
    if steps > MAX_BATCH_STEPS:
        raise ManifestError(None, "train.batch_size", f"{config.train.batch_size} windows of "
                            f"{config.model.context} steps and a {config.prompt.length}-step "
                            f"prompt are {steps} steps a batch; expected <= {MAX_BATCH_STEPS}")


def _check_data(data: DataConfig) -> None:
    """The `data` section: known choices, sizes >= 0."""
    for key, allowed in (("state_norm", STATE_NORMS), ("episode_weighting", EPISODE_WEIGHTINGS)):
        value = getattr(data, key)
        if value not in allowed:
            raise ManifestError(None, f"data.{key}", f"{value!r}; expected one of "
                                f"{', '.join(allowed)}")
    for key in ("augment", "augment_degree", "augment_headroom", "augment_max_decrease"):
        if getattr(data, key) < 0:
            raise ManifestError(None, f"data.{key}", f"expected >= 0, got {getattr(data, key)!r}")


def _check_selection(config: RunConfig) -> None:
    """`train.select=loss` needs a held-out loss of the policy, which the Q-learners lack."""
    if config.train.select == "loss" and held_out_term(config.model.name) is None:
        raise ManifestError(None, "train.select", f"'loss' chooses by a held-out likelihood of "
                            f"the policy, which {config.model.name} does not have; use rollout")


def _check_model(config: RunConfig) -> None:
    """Build the model's own config with stand-in data dims: its checks (positive sizes,
    embed_dim divisible by n_heads, dropout in [0, 1), ...) are written down there alone."""
    settings = config.model.settings
    hidden = settings.get("hidden_dim")
    if hidden is not None and (not isinstance(hidden, int) or isinstance(hidden, bool)
                               or hidden < 1):
        raise ManifestError(None, "model.hidden_dim", f"expected an integer >= 1 or null, "
                            f"got {hidden!r}")
    try:
        model_config(config, state_dim=1, act_dim=1)
    except (TypeError, ValueError) as exc:
        raise ManifestError(None, _named_setting(str(exc), settings), str(exc)) from None


def model_config(config: RunConfig, state_dim: int, act_dim: int) -> Any:
    """The chosen model's own config: the run's model settings, prompt length, cost transform
    and the data dims (`TRAINER_SET`)."""
    cls = config_class(config.model.name)
    filled = {"prompt": config.prompt.length, "state_dim": state_dim, "act_dim": act_dim,
              "cost_transform": config.train.cost_transform}
    wanted = {f.name for f in fields(cls)}
    return cls(**config.model.settings, **{k: v for k, v in filled.items() if k in wanted})


def _named_setting(message: str, settings: dict[str, Any]) -> str:
    """`section.key` of the setting a model config's message names first ("model" if none)."""
    names = {key: f"model.{key}" for key in settings} | {"prompt": "prompt.length"}
    found = [(match.start(), key) for name, key in names.items()
             if (match := re.search(rf"\b{name}\b", message))]
    return min(found)[1] if found else "model"


def _merge(base: dict[str, Any], extra: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for key, value in extra.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = _merge(out[key], value)
        else:
            out[key] = value
    return out
