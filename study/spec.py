"""The study file: typed sections, read and checked like the manifests.

Every section is a dataclass; `load_study` reads the YAML, refuses unknown keys, wrong types and
values out of range with a `StudyError` that names the file and the key (`evaluation.episodes`,
`methods.cdt.overrides[1]`), and returns a `Study`. The format is in docs/study.md.
"""

from __future__ import annotations

import errno
import math
import os
import stat
import types
import typing
from dataclasses import MISSING, dataclass, field, fields, is_dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

from geodt.collect.config import MAX_SEED, CollectSettings
from geodt.core.atomic import SHOWN_NAME, check_folder_path, check_name_lengths
from geodt.core.errors import GeodtError
from geodt.core.names import NAME_RULE, SNAPSHOT, is_name
from geodt.core.parsing import (
    described,
    load_yaml,
    name_described,
    parse_interval,
    parse_lo_hi_n,
    split_override,
)
from geodt.evaluate.limits import MAX_EPISODES, MAX_SWEEP_POINTS, RETURN_TARGETS

STUDY_VERSION = 1
REPORT_FORMATS = ("markdown", "latex", "both")
# Settings a study sets itself, never through overrides: the model by `model`, the seed by `seeds`.
OWN_SETTINGS = {"model.name": "model", "train.seed": "seeds"}

# Bounds of what a study file may ask for, checked when it is read (docs/study.md, "Bounds").
# Each is far past any useful study; a larger value is a typo that would plan for minutes and
# estimate years. Training's own bounds (`train.steps`, seeds) are train/config.py's, checked
# when the plan resolves each run; a collection's runs (seeds x thresholds) are bounded by
# collect/config.py's MAX_RUNS and its seeds by MAX_SEED, through `datasets.F.collect`'s checks.
# Episodes and sweep points are the evaluation's own bounds (evaluate/limits.py).
MAX_SEEDS = 1_000  # seeds in one of the study's seed lists: 300x the paper's 3
MAX_COLLECT_STEPS = 10**9  # env steps of each collect run: 1000x the collector's default 10^6
# Pieces of one plan: 30x the paper's 305; planning and `study status` read every piece's
# records and hash its outputs, and 305 pieces plan in a fraction of a second.
MAX_PIECES = 10_000

# The `geodt eval` options a study's `evaluation.args` may add -> the type of their value
# (tests/test_hostile_study.py checks it against the command's options); a sweep takes all but
# `--target`, which excludes a sweep.
EVAL_ARGS: dict[str, type] = {"--target": str, "--env-workers": int, "--task": str,
                              "--manifest": str, "--device": str}
# The `geodt eval` options the study sets itself -> how (the error of an `args` that holds one).
EVAL_SET = {"--episodes": "from `episodes`", "--seed": "from `seeds`", "--envs": "from `envs`",
            "--checkpoint": "from `evaluation.checkpoint`",
            "--target-cost": "from `evaluation.target_costs`",
            "--target-return": "from `evaluation.target_return`",
            "--sweep-costs": "from `evaluation.sweep.costs`",
            "--out": "to the piece's own folder, where its records look for the results"}


class StudyError(GeodtError):
    """A study file is malformed: unknown key, wrong type, a value out of range."""


@runtime_checkable
class Checked(Protocol):
    """A section that checks its own values: (ok, key, message) per check, in report order."""

    def checks(self) -> list[tuple[bool, str, str]]: ...


@dataclass(frozen=True)
class Family:
    """One dataset manifest (one robot family) and how to produce its pending datasets."""

    manifest: Path
    # Every `geodt collect` option by its field name, but the dataset and where it is written
    # (`CollectConfig`'s own fields), which the plan sets for each pending dataset.
    collect: CollectSettings = field(default_factory=CollectSettings)
    ids: list[str] | None = None  # the manifest's datasets this family trains on; None: all
    name: str = ""

    def checks(self) -> list[tuple[bool, str, str]]:
        """(ok, key, what is expected) for each value check."""
        ids = self.ids or []
        collect = self.collect
        return [(self.ids is None or len(ids) > 0, "ids", "expected a non-empty list or null"),
                (len(set(ids)) == len(ids), "ids", "each dataset id may appear once"),
                _at_most(collect.steps, MAX_COLLECT_STEPS, "collect.steps", "env steps a run")]


@dataclass(frozen=True)
class Method:
    """A model and the `--set` overrides that make it this method (an ablation, say)."""

    model: str
    overrides: list[str] = field(default_factory=list)
    seeds: list[int] | None = None  # None: the study's seeds
    name: str = ""

    def checks(self) -> list[tuple[bool, str, str]]:
        """(ok, key, what is expected) for each value check."""
        from geodt.train.models import MODELS  # every model `geodt train` knows

        return [(self.model in MODELS, "model", f"expected one of {', '.join(MODELS)}"),
                *_seed_checks(_or_any(self.seeds), "seeds")]


@dataclass(frozen=True)
class References:
    """The single-task runs TSRS and ITBS compare with: these methods on each dataset alone."""

    methods: list[str] = field(default_factory=list)
    seeds: list[int] | None = None  # None: the study's seeds

    def checks(self) -> list[tuple[bool, str, str]]:
        """(ok, key, what is expected) for each value check."""
        return _seed_checks(_or_any(self.seeds), "seeds")


@dataclass(frozen=True)
class Sweep:
    """The zero-shot budget sweep (`geodt eval --sweep-costs`) of the multi-task runs."""

    costs: str
    episodes: int = 5
    seeds: list[int] | None = None  # None: the evaluation's seeds
    envs: int = 20
    methods: list[str] | None = None  # None: every method
    args: list[str] = field(default_factory=list)

    def checks(self) -> list[tuple[bool, str, str]]:
        """(ok, key, what is expected) for each value check."""
        points = parse_lo_hi_n(self.costs)[2] if _sweep_ok(self.costs) else 0
        return [(_sweep_ok(self.costs), "costs", "expected LO:HI:N with 0 <= LO < HI, N >= 2"),
                _at_most(points, MAX_SWEEP_POINTS, "costs", "budgets (N)"),
                (self.episodes >= 1, "episodes", "expected an integer >= 1"),
                _at_most(self.episodes, MAX_EPISODES, "episodes", "episodes"),
                (self.envs >= 1, "envs", "expected an integer >= 1"),
                *_seed_checks(_or_any(self.seeds), "seeds"),
                *_args_checks(self.args, {k: v for k, v in EVAL_ARGS.items() if k != "--target"},
                              "a sweep")]


@dataclass(frozen=True)
class Evaluation:
    """`geodt eval` of every trained run: episodes per seed, seeds, targets."""

    episodes: int = 20
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2])
    envs: int = 20
    checkpoint: str = "best"
    target_costs: list[float] = field(default_factory=list)  # empty: each task's kappa
    # None: each dataset's maximum return; a number; or `safe-max` (evaluate/runner.py's
    # RETURN_TARGETS: its best return among the episodes of cost <= kappa)
    target_return: float | str | None = None
    args: list[str] = field(default_factory=list)  # more `geodt eval` options, as typed
    sweep: Sweep | None = None
    # Snapshots (`step-N`, kept by `train.snapshot_every`) evaluated as well, each in its own
    # folder `eval-step-N/` of the run: the points of a learning curve
    checkpoints: list[str] = field(default_factory=list)

    def checks(self) -> list[tuple[bool, str, str]]:
        """(ok, key, what is expected) for each value check."""
        costs, snapshots = self.target_costs, self.checkpoints
        targets = bool(costs) or self.target_return is not None
        return [(self.episodes >= 1, "episodes", "expected an integer >= 1"),
                _at_most(self.episodes, MAX_EPISODES, "episodes", "episodes"),
                (self.envs >= 1, "envs", "expected an integer >= 1"),
                (bool(self.checkpoint.strip()), "checkpoint", "expected best, last or a file"),
                (all(SNAPSHOT.fullmatch(c) for c in snapshots), "checkpoints",
                 "expected snapshot names step-N (train.snapshot_every keeps them)"),
                (len(set(snapshots)) == len(snapshots) and self.checkpoint not in snapshots,
                 "checkpoints", "each snapshot may appear once, and not as `checkpoint` too"),
                # every number of the file is finite already (`_scalar`)
                (all(c >= 0 for c in costs), "target_costs", "expected finite numbers >= 0"),
                (len(set(costs)) == len(costs), "target_costs", "each target may appear once"),
                (not isinstance(self.target_return, str)
                 or self.target_return in RETURN_TARGETS, "target_return",
                 f"expected a finite number or one of {', '.join(RETURN_TARGETS)}"),
                *_seed_checks(self.seeds, "seeds"),
                *_args_checks(self.args, EVAL_ARGS if not targets else
                              {k: v for k, v in EVAL_ARGS.items() if k != "--target"},
                              "target_costs or target_return")]


@dataclass(frozen=True)
class ReportSettings:
    """`geodt report` over every evaluated run of the study."""

    format: str = "markdown"
    lam: float = 0.5
    paper: bool = False  # the paper's Tables 1-3 after ours (`geodt report --paper`)

    def checks(self) -> list[tuple[bool, str, str]]:
        """(ok, key, what is expected) for each value check."""
        return [(self.format in REPORT_FORMATS, "format",
                 f"expected one of {', '.join(REPORT_FORMATS)}"),
                (0 <= self.lam <= 1, "lam", "expected a number in [0, 1]")]


@dataclass(frozen=True)
class Resources:
    """What each piece asks Ray for (`--backend ray`); the local pool ignores it."""

    cpus: float = 1.0
    train_gpus: str | float = "auto"  # auto: 1 when CUDA (or a Ray GPU) is present, else 0

    def checks(self) -> list[tuple[bool, str, str]]:
        """(ok, key, what is expected) for each value check."""
        gpus = self.train_gpus
        return [(self.cpus > 0, "cpus", "expected a number > 0"),  # finite: `_scalar`
                (gpus == "auto" or (isinstance(gpus, int | float) and gpus >= 0),
                 "train_gpus", "expected auto or a number >= 0")]


@dataclass(frozen=True)
class Study:
    """A whole study file, checked."""

    path: Path
    name: str
    out: Path
    data_root: Path | None
    families: list[Family]
    methods: list[Method]
    seeds: list[int]
    defaults: list[str] = field(default_factory=list)
    scale: list[str] = field(default_factory=list)
    references: References = field(default_factory=References)
    evaluation: Evaluation = field(default_factory=Evaluation)
    report: ReportSettings = field(default_factory=ReportSettings)
    resources: Resources = field(default_factory=Resources)
    description: str = ""

    def method(self, name: str) -> Method:
        """The method with this name."""
        return next(m for m in self.methods if m.name == name)


TOP_LEVEL = ("version", "name", "description", "out", "data_root", "datasets", "defaults",
             "scale", "methods", "seeds", "references", "evaluation", "report", "resources")
REQUIRED = ("datasets", "methods")


def load_study(path: str | Path) -> Study:
    """Read and check a study file; errors are `StudyError`s naming the file and the key."""
    path = Path(path)
    _check_study_file(path)
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise StudyError(path, None, f"not valid YAML ({str(exc).splitlines()[0]})") from None
    except OSError as exc:
        raise StudyError(path, None, f"cannot be read ({os.strerror(exc.errno or 0)})") from None
    # Bounded like the manifests: duplicate keys, alias bombs and deep nesting are refused.
    return parse_study(load_yaml(text, path, StudyError), path)


# Why a study file cannot be opened, by the error of `stat`.
FILE_ERRORS = {errno.ENOENT: "no such study file",
               errno.ENOTDIR: "no such study file (a part of its path is a file)",
               errno.ELOOP: "a symlink loop; expected a study file",
               errno.ENAMETOOLONG: "a name in this path is longer than the file system allows"}


def _check_study_file(path: Path) -> None:
    """A regular file (symlinks followed), or a StudyError saying what the path is instead; a
    FIFO or a device is refused before it is opened (reading one could wait forever)."""
    try:
        mode = path.stat().st_mode
    except OSError as exc:
        reason = FILE_ERRORS.get(exc.errno or 0, f"cannot be read ({os.strerror(exc.errno or 0)})")
        raise StudyError(path, None, reason) from None
    if stat.S_ISDIR(mode):
        raise StudyError(path, None, "a folder; expected a study file (YAML)")
    if not stat.S_ISREG(mode):
        raise StudyError(path, None, "not a regular file (a FIFO, socket or device); expected a "
                         "study file (YAML)")


def _folder(value: Any, key: str, path: Path) -> Path:
    """A folder the study writes under (`out`, `data_root`): every name short enough for the
    file system, and no file where it or a parent of it would be."""
    folder = Path(_value(str, value, key, path))
    try:
        check_name_lengths(folder, key, written=False, error=StudyError)
        check_folder_path(folder)
    except GeodtError as exc:
        where = f"{exc.path} " if exc.path and exc.path != str(folder) else ""
        raise StudyError(path, key, f"{_clipped(str(folder))}: {where}{exc.reason}") from None
    return folder


def parse_study(raw: Any, path: Path) -> Study:
    """Check the parsed YAML of a study file (see `load_study`)."""
    if not isinstance(raw, dict):
        raise StudyError(path, None, "expected a mapping at the top level")
    _refuse_unknown(raw, TOP_LEVEL, "", path)
    for key in REQUIRED:
        if key not in raw:
            raise StudyError(path, key, "required key missing")
    version = _value(int, raw.get("version", STUDY_VERSION), "version", path)
    if version != STUDY_VERSION:
        raise StudyError(path, "version", f"{version}; this toolkit reads version {STUDY_VERSION}")
    name = _name(_value(str, raw.get("name", path.stem), "name", path), "name", path)
    seeds = _value(list[int], raw.get("seeds", [0]), "seeds", path)
    _check(_seed_checks(seeds, "seeds"), "", path)
    data_root = raw.get("data_root")
    study = Study(
        path=path, name=name,
        out=_folder(raw.get("out", f"runs/{name}"), "out", path),
        data_root=None if data_root is None else _folder(data_root, "data_root", path),
        families=_named(raw["datasets"], Family, "datasets", path),
        methods=_named(raw["methods"], Method, "methods", path),
        seeds=seeds,
        defaults=_overrides(raw.get("defaults", []), "defaults", path),
        scale=_overrides(raw.get("scale", []), "scale", path),
        references=_section(References, raw.get("references"), "references", path),
        evaluation=_section(Evaluation, raw.get("evaluation"), "evaluation", path),
        report=_section(ReportSettings, raw.get("report"), "report", path),
        resources=_section(Resources, raw.get("resources"), "resources", path),
        description=_value(str, raw.get("description", ""), "description", path))
    _check_names(study, path)
    return study


def _check_names(study: Study, path: Path) -> None:
    """Method names the other sections use must exist; overrides stay `--set` style."""
    known = [m.name for m in study.methods]
    sweep = study.evaluation.sweep
    for where, names in (("references.methods", study.references.methods),
                         ("evaluation.sweep.methods", sweep.methods if sweep else None)):
        for i, name in enumerate(names or []):
            if name not in known:
                raise StudyError(path, f"{where}[{i}]", f"{name_described(name)} is not a "
                                 f"method of the study; methods: {', '.join(known)}")
        if names and len(set(names)) != len(names):
            raise StudyError(path, where, "each method may appear once")
    for method in study.methods:
        _overrides(method.overrides, f"methods.{method.name}.overrides", path)


def _named(raw: Any, cls: type, where: str, path: Path) -> list:
    """A mapping of name -> section, each read as `cls` with its `name` filled in."""
    if not isinstance(raw, dict) or not raw:
        raise StudyError(path, where, f"expected a non-empty mapping of name -> settings, got "
                         f"{described(raw)}")
    items = []
    for name, section in raw.items():
        key = f"{where}.{name}"
        _name(name, key, path)
        if section is None:
            section = {}
        if not isinstance(section, dict):
            raise StudyError(path, key, f"expected a mapping, got {described(section)}")
        if "name" in section:
            raise StudyError(path, f"{key}.name", "unknown key; the name is the mapping's key")
        items.append(_section(cls, {**section, "name": name}, key, path))
    return items


def _section(cls: type, raw: Any, where: str, path: Path) -> Any:
    """Read a mapping into the dataclass `cls`: known keys, typed values, then its checks."""
    raw = {} if raw is None else raw
    if not isinstance(raw, dict):
        raise StudyError(path, where, f"expected a mapping, got {described(raw)}")
    hints = typing.get_type_hints(cls)
    # `name` is filled in from the key of a named section (`_named`), never written by hand.
    allowed = [f.name for f in fields(cls) if f.name != "name"]
    _refuse_unknown({k: v for k, v in raw.items() if not (k == "name" and "name" in hints)},
                    allowed, where, path)
    values = {}
    for f in fields(cls):
        key = f"{where}.{f.name}" if where else f.name
        if f.name in raw:
            values[f.name] = _value(hints[f.name], raw[f.name], key, path)
        elif f.default is MISSING and f.default_factory is MISSING:
            raise StudyError(path, key, "required key missing")
    section = cls(**values)
    if isinstance(section, Checked):
        _check(section.checks(), where, path)
    return section


def _check(checks: list[tuple[bool, str, str]], where: str, path: Path) -> None:
    for ok, key, message in checks:
        if not ok:
            raise StudyError(path, f"{where}.{key}" if where else key, message)


def _seed_checks(seeds: list[int], key: str) -> list[tuple[bool, str, str]]:
    return [(len(seeds) > 0, key, "expected at least one seed"),
            _at_most(len(seeds), MAX_SEEDS, key, "seeds"),
            (all(0 <= s <= MAX_SEED for s in seeds), key, f"expected seeds in 0..{MAX_SEED}"),
            (len(set(seeds)) == len(seeds), key, "each seed may appear once")]


def _at_most(value: int, most: int, key: str, what: str) -> tuple[bool, str, str]:
    """The check of a bound (see MAX_EPISODES and the others)."""
    shown = str(value) if value < 10**12 else f"about 10^{len(str(value)) - 1}"
    return value <= most, key, f"{shown} {what}; expected at most {most}"


def _args_checks(args: list[str], allowed: dict[str, type],
                 without_target: str) -> list[tuple[bool, str, str]]:
    """`geodt eval` options as typed (`--opt value` or `--opt=value`): each one of `allowed`
    with a value of its type; one failed check naming the first problem, else none."""
    problem = _args_problem(args, allowed, without_target)
    return [] if problem is None else [(False, f"args[{problem[0]}]", problem[1])]


def _args_problem(args: list[str], allowed: dict[str, type],
                  without_target: str) -> tuple[int, str] | None:
    i = 0
    while i < len(args):
        option, given, value = args[i].partition("=")
        shown = _clipped(option)
        if option in EVAL_SET:
            return i, f"{shown}: the study sets it itself, {EVAL_SET[option]}"
        if option == "--target" and option not in allowed:
            return i, f"--target: a (return, cost) pair excludes {without_target}"
        if option not in allowed:
            what = "an option" if option.startswith("-") else "a value without its option"
            return i, f"{shown}: {what}; expected `geodt eval` options a study may add: " \
                f"{', '.join(allowed)}"
        if not given:
            if i + 1 == len(args):
                return i, f"{option}: expected a value after it"
            i, value = i + 1, args[i + 1]
        if allowed[option] is int and not _is_int(value):
            return i, f"{option} {_clipped(value)}: expected an integer"
        i += 1
    return None


def _is_int(text: str) -> bool:
    try:
        int(text)
    except ValueError:
        return False
    return True


def _clipped(text: str) -> str:
    """A value of the file as an error repeats it: quoted, at most SHOWN_NAME characters."""
    return repr(text if len(text) <= SHOWN_NAME else f"{text[:SHOWN_NAME]}...")


def _or_any(seeds: list[int] | None) -> list[int]:
    """The seeds to check: an unset list (the study's seeds apply) passes."""
    return [0] if seeds is None else seeds


def _sweep_ok(text: str) -> bool:
    try:
        parse_lo_hi_n(text)
    except ValueError:
        return False
    return True


def _refuse_unknown(raw: dict, allowed: Any, where: str, path: Path) -> None:
    unknown = [k for k in raw if k not in allowed]
    if unknown:
        key = f"{where}.{unknown[0]}" if where else str(unknown[0])
        raise StudyError(path, key, f"unknown key; allowed: {', '.join(allowed)}")


def _name(value: Any, where: str, path: Path) -> str:
    """A study, family or method name: each becomes a part of the study's paths."""
    if not is_name(value):
        shown = _clipped(value) if isinstance(value, str) else repr(value)
        raise StudyError(path, where, f"{shown}; {NAME_RULE}")
    return value


def _overrides(raw: Any, where: str, path: Path) -> list[str]:
    """A list of `section.key=value` strings, as `geodt train --set` takes them."""
    items = _value(list[str], raw, where, path)
    for i, item in enumerate(items):
        try:
            key, _ = split_override(item)
        except ValueError:
            raise StudyError(path, f"{where}[{i}]", f"expected section.key=value, got "
                             f"{described(item)}") from None
        if key in OWN_SETTINGS:
            raise StudyError(path, f"{where}[{i}]", f"{key}=...; the study sets {key} "
                             f"through `{OWN_SETTINGS[key]}`")
    return items


TYPE_NAMES = {bool: "true or false", int: "an integer", float: "a number", str: "a string"}


def _value(kind: Any, value: Any, where: str, path: Path) -> Any:
    """`value` as the annotated type `kind` (bool, int, float, str, Path, list[T], T | None,
    a dataclass), or a `StudyError` naming `where`."""
    origin = typing.get_origin(kind)
    if origin in (typing.Union, types.UnionType):
        options = typing.get_args(kind)
        if value is None and type(None) in options:
            return None
        others = [o for o in options if o is not type(None)]
        fitting = [o for o in others if _fits(o, value)]
        if len(others) == 1 or len(fitting) == 1:  # the one type it can be: the error is its own
            return _value((fitting or others)[0], value, where, path)
        for option in others:
            try:
                return _value(option, value, where, path)
            except StudyError:
                continue
        wanted = " or ".join(_type_name(o) for o in options)
        raise StudyError(path, where, f"expected {wanted}, got {described(value)}")
    if origin is list:
        if not isinstance(value, list):
            raise StudyError(path, where, f"expected a list, got {described(value)}")
        (item,) = typing.get_args(kind)
        return [_value(item, v, f"{where}[{i}]", path) for i, v in enumerate(value)]
    if origin is tuple:
        return _pair(value, where, path)
    if isinstance(kind, type) and is_dataclass(kind):
        return _section(kind, value, where, path)
    if kind is Path:
        return Path(_value(str, value, where, path))
    return _scalar(kind, value, where, path)


def _fits(kind: Any, value: Any) -> bool:
    """Whether `value` has the type of a scalar option of a union, so that its refusal (a
    number not finite) is the reason given, not the union's list of types."""
    return kind in TYPE_NAMES and _has_type(kind, value)


def _has_type(kind: type, value: Any) -> bool:
    """Whether `value` reads as the scalar type `kind`: a float takes an integer, and only bool
    takes a boolean."""
    if kind is float:
        return isinstance(value, int | float) and not isinstance(value, bool)
    return isinstance(value, kind) and (kind is bool or not isinstance(value, bool))


def _pair(value: Any, where: str, path: Path) -> tuple[float, float]:
    """A `START:END` pair (`tuple[float, float]`): the text the command line takes, or a list
    of two numbers."""
    if isinstance(value, str):
        try:
            return parse_interval(value)
        except ValueError as exc:
            raise StudyError(path, where, f"{described(value)}; {exc}") from None
    if not isinstance(value, list) or len(value) != 2:
        raise StudyError(path, where, f"expected START:END or a list of two numbers, got "
                         f"{described(value)}")
    start, end = (_value(float, v, f"{where}[{i}]", path) for i, v in enumerate(value))
    return start, end


def _scalar(kind: type, value: Any, where: str, path: Path) -> Any:
    if not _has_type(kind, value):
        raise StudyError(path, where, f"expected {_type_name(kind)}, got {described(value)}")
    if kind is not float:
        return value
    if not math.isfinite(value):
        raise StudyError(path, where, f"expected a finite number, got {value}")
    return float(value)


def _type_name(kind: Any) -> str:
    if kind is type(None):
        return "null"
    if typing.get_origin(kind) is list:
        return "a list"
    if is_dataclass(kind):
        return "a mapping"
    return TYPE_NAMES.get(kind, getattr(kind, "__name__", str(kind)))
