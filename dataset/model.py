"""The canonical trajectory model that every format reads into and writes from.

A dataset is seven flat step columns (DSRL's keys) plus optional per-episode metadata and one
`DatasetMeta` record. Episode boundaries are not stored separately: an episode ends at every step
where `terminals | timeouts` is set (DSRL's rule). A final step with neither flag still closes a
(partial) episode so no data is dropped; the validator reports it.
"""

from __future__ import annotations

import datetime
import json
import math
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import asdict, dataclass, field, fields, replace
from importlib import metadata as importlib_metadata
from typing import Any

import numpy as np

from geodt.core.errors import LimitError
from geodt.core.parsing import described, load_json
from geodt.dataset.envs import ACTION_HIGH, ACTION_LOW, parse_env_id, task_facts
from geodt.dataset.errors import DTypeError, MetadataError, ShapeError

# 2: HDF5 files keep per-episode metadata in attributes (1: in datasets); other formats
# are unchanged. Readers read every version from 1 to this one.
FORMAT_VERSION = 2


@dataclass(frozen=True)
class ColumnSpec:
    """One step column: name, canonical dtype and which per-step width it has."""

    name: str
    dtype: np.dtype
    width: str | None  # "obs", "act" or None for a scalar per step


FLOAT32 = np.dtype("<f4")
BOOL = np.dtype("bool")
COLUMNS: tuple[ColumnSpec, ...] = (
    ColumnSpec("observations", FLOAT32, "obs"),
    ColumnSpec("next_observations", FLOAT32, "obs"),
    ColumnSpec("actions", FLOAT32, "act"),
    ColumnSpec("rewards", FLOAT32, None),
    ColumnSpec("costs", FLOAT32, None),
    ColumnSpec("terminals", BOOL, None),
    ColumnSpec("timeouts", BOOL, None),
)
COLUMN_NAMES: tuple[str, ...] = tuple(c.name for c in COLUMNS)
COLUMN_SPECS: dict[str, ColumnSpec] = {c.name: c for c in COLUMNS}
FLAG_COLUMNS = ("terminals", "timeouts")
# What `stats` and episode finding need: no observation is read for them.
SUMMARY_COLUMNS = ("rewards", "costs", "terminals", "timeouts")


def toolkit_version() -> str:
    """The installed geodt version (recorded in every file we write)."""
    try:
        return importlib_metadata.version("geodt")
    except importlib_metadata.PackageNotFoundError:
        return "0+unknown"


_NUMBER = (int, float)
# The JSON types each DatasetMeta key accepts (bools are refused where numbers are expected).
_META_TYPES: dict[str, tuple[type, ...]] = {
    "env_id": (str,), "robot": (str,), "task": (str,), "obs_dim": (int,), "act_dim": (int,),
    "max_episode_steps": (int, type(None)), "action_low": _NUMBER, "action_high": _NUMBER,
    "source": (str,), "toolkit_version": (str,), "format_version": (int,), "extra": (dict,),
}


@dataclass
class DatasetMeta:
    """Dataset-level metadata. Keys are locked: unknown keys go under `extra`."""

    env_id: str = ""
    robot: str = ""
    task: str = ""
    obs_dim: int = 0
    act_dim: int = 0
    max_episode_steps: int | None = None
    action_low: float = ACTION_LOW
    action_high: float = ACTION_HIGH
    source: str = ""
    toolkit_version: str = field(default_factory=toolkit_version)
    format_version: int = FORMAT_VERSION
    extra: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def for_env(cls, env_id: str, obs_dim: int, act_dim: int, **kwargs: Any) -> DatasetMeta:
        """Metadata with robot, task and time limit filled in from the env id when it is known."""
        robot, task = parse_env_id(env_id) or ("", "")
        facts = task_facts(env_id)
        kwargs.setdefault("max_episode_steps", facts.max_episode_steps if facts else None)
        return cls(env_id=env_id, robot=robot, task=task, obs_dim=obs_dim, act_dim=act_dim,
                   **kwargs)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], path: str | None = None) -> DatasetMeta:
        """Parse metadata, refusing keys this format version does not define."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise MetadataError(path, "metadata",
                                f"unknown keys {unknown}; expected {sorted(known)}")
        for key, value in data.items():
            want = _META_TYPES[key]
            if isinstance(value, bool) or not isinstance(value, want):
                names = " or ".join("null" if t is type(None) else t.__name__ for t in want)
                raise MetadataError(path, f"metadata.{key}",
                                    f"{described(value)}; expected {names}")
        version = data.get("format_version", FORMAT_VERSION)
        if not 1 <= version <= FORMAT_VERSION:
            raise MetadataError(path, "metadata.format_version",
                                f"{version}; this version reads 1 to {FORMAT_VERSION}")
        _check_meta_values(data, path)
        return cls(**dict(data))

    @classmethod
    def from_json(cls, text: str | bytes, path: str | None = None) -> DatasetMeta:
        """Parse the metadata's JSON text (nesting bounded, see `core.parsing`)."""
        data = load_json(text, path, "metadata", MetadataError)
        if not isinstance(data, dict):
            raise MetadataError(path, "metadata", "expected a JSON object")
        return cls.from_dict(data, path)


def _check_meta_values(data: Mapping[str, Any], path: str | None) -> None:
    """Values of the right type that cannot be right: negative dims, a time limit below one
    step, action bounds that are not finite or not ordered."""
    for key in ("obs_dim", "act_dim"):
        if data.get(key, 0) < 0:
            raise MetadataError(path, f"metadata.{key}", f"{data[key]}; expected >= 0 "
                                "(0: not recorded)")
    steps = data.get("max_episode_steps")
    if steps is not None and steps < 1:
        raise MetadataError(path, "metadata.max_episode_steps",
                            f"{steps}; expected a time limit >= 1 step, or null")
    low, high = data.get("action_low", ACTION_LOW), data.get("action_high", ACTION_HIGH)
    for key, value in (("action_low", low), ("action_high", high)):
        if not math.isfinite(value):
            raise MetadataError(path, f"metadata.{key}", f"{value}; expected a finite number")
    if low > high:
        raise MetadataError(path, "metadata.action_low",
                            f"{low} is above action_high {high}; expected low <= high")


# The longest episode a reader accepts: a thousand times the longest time limit of any task
# (1000 steps). A reader holds a whole episode in memory, so a file whose flags never end one
# would otherwise be read in a single allocation of its declared size.
MAX_EPISODE_STEPS = 1_000_000


def check_episode_lengths(ends: np.ndarray, path: str | None = None,
                          first_step: int = 0) -> None:
    """LimitError naming the first episode longer than MAX_EPISODE_STEPS (`ends` exclusive, as
    `episode_ends` gives them; `first_step` is the global index of step 0)."""
    lengths = np.diff(ends, prepend=0)
    too_long = np.flatnonzero(lengths > MAX_EPISODE_STEPS)
    if len(too_long):
        i = int(too_long[0])
        raise episode_too_long(path, first_step + int(ends[i] - lengths[i]), int(lengths[i]))


def check_episode_length(path: str | None, start: int, steps: int,
                         unfinished: bool = False) -> None:
    """LimitError when the episode of `steps` steps starting at step `start` is longer than
    MAX_EPISODE_STEPS (`unfinished`: a reader holds its first `steps` steps, more may follow)."""
    if steps > MAX_EPISODE_STEPS:
        raise episode_too_long(path, start, steps, unfinished)


def episode_too_long(path: str | None, start: int, steps: int,
                     unfinished: bool = False) -> LimitError:
    """The error for an episode of `steps` steps (at least, when `unfinished`) from `start`."""
    runs = f"at least {steps}" if unfinished else str(steps)
    return LimitError(path, "terminals|timeouts",
                      f"the episode starting at step {start} runs {runs} steps; episodes "
                      f"longer than {MAX_EPISODE_STEPS} steps are not read (a damaged file, or "
                      "end flags that do not mark episodes)")


def episode_ends(terminals: np.ndarray, timeouts: np.ndarray) -> np.ndarray:
    """Exclusive end index of every episode; an unflagged final step closes a partial episode."""
    ends = np.flatnonzero(np.logical_or(terminals, timeouts)) + 1
    n = len(terminals)
    if n and (len(ends) == 0 or ends[-1] != n):
        ends = np.append(ends, n)
    return ends.astype(np.int64)


def starts_from_ends(ends: np.ndarray) -> np.ndarray:
    """Start index of every episode given the exclusive ends."""
    return np.concatenate([[0], ends[:-1]]).astype(np.int64)


def canonical_column(name: str, array: np.ndarray, path: str | None = None) -> np.ndarray:
    """Cast a stored column to its canonical dtype, refusing casts that change meaning."""
    spec = COLUMN_SPECS[name]
    array = np.asarray(array)
    if spec.dtype == BOOL:
        if array.dtype == BOOL:
            return array
        if array.dtype.kind not in "biuf":
            raise DTypeError(path, name, f"dtype {array.dtype} cannot hold flags; expected bool")
        if array.size and not np.isin(array, (0, 1)).all():
            raise DTypeError(path, name, f"flag values outside {{0, 1}} in dtype {array.dtype}")
        return array.astype(BOOL)
    if array.dtype.kind != "f":
        raise DTypeError(path, name, f"dtype {array.dtype}; expected a float dtype (float32)")
    return array.astype(spec.dtype, copy=False)


@dataclass
class Trajectories:
    """Whole episodes in memory: a full dataset or a chunk of one.

    `columns` may hold only some of the seven columns (a projection for statistics); it always
    holds the two flag columns. `episode_meta` maps a field name to one value per episode.
    `first_episode` is the global index of this chunk's first episode.
    """

    columns: dict[str, np.ndarray]
    meta: DatasetMeta
    episode_meta: dict[str, np.ndarray] = field(default_factory=dict)
    first_episode: int = 0

    def __post_init__(self) -> None:
        self._ends = episode_ends(self.columns["terminals"], self.columns["timeouts"])
        for name, values in self.episode_meta.items():
            if np.ndim(values) != 1 or len(values) != len(self._ends):
                raise ShapeError(None, f"episode_meta.{name}",
                                 f"shape {np.shape(values)}; expected one value per episode "
                                 f"({len(self._ends)},)")

    @property
    def n_transitions(self) -> int:
        return len(self.columns["terminals"])

    @property
    def ends(self) -> np.ndarray:
        return self._ends

    @property
    def starts(self) -> np.ndarray:
        return starts_from_ends(self._ends)

    @property
    def lengths(self) -> np.ndarray:
        return np.diff(np.concatenate([[0], self._ends]))

    @property
    def n_episodes(self) -> int:
        return len(self._ends)

    def episode_ids(self) -> np.ndarray:
        """Global episode index of every step."""
        return np.repeat(np.arange(self.n_episodes, dtype=np.int64) + self.first_episode,
                         self.lengths)

    def step_in_episode(self) -> np.ndarray:
        """Index of every step within its episode (t = 0 at each episode start)."""
        return np.arange(self.n_transitions, dtype=np.int64) - np.repeat(self.starts, self.lengths)

    def episode_sums(self, name: str) -> np.ndarray:
        """Per-episode undiscounted sum of a scalar column, accumulated in float64."""
        values = self.columns[name].astype(np.float64)
        if self.n_episodes == 0:
            return np.zeros(0)
        return np.add.reduceat(values, self.starts)

    def select_episodes(self, first: int, stop: int) -> Trajectories:
        """Episodes [first, stop) of this set as a new set (views, no copy)."""
        lo = int(self.starts[first]) if first < self.n_episodes else self.n_transitions
        hi = int(self._ends[stop - 1]) if stop > first else lo
        return Trajectories(
            columns={k: v[lo:hi] for k, v in self.columns.items()},
            meta=self.meta,
            episode_meta={k: v[first:stop] for k, v in self.episode_meta.items()},
            first_episode=self.first_episode + first,
        )

    def take_episodes(self, keep: np.ndarray) -> Trajectories:
        """The episodes where the boolean per-episode mask `keep` is set (copies)."""
        steps = np.repeat(keep, self.lengths)
        return Trajectories({k: v[steps] for k, v in self.columns.items()}, self.meta,
                            {k: v[keep] for k, v in self.episode_meta.items()},
                            self.first_episode)

    def chunks(self, rows_per_chunk: int) -> Iterator[Trajectories]:
        """Split into chunks of whole episodes of about `rows_per_chunk` steps each."""
        for first, stop in episode_groups(self._ends, rows_per_chunk):
            yield self.select_episodes(first, stop)


def episode_groups(ends: np.ndarray, rows_per_chunk: int) -> Iterator[tuple[int, int]]:
    """Group consecutive episodes into [first, stop) ranges of at least one episode and about
    `rows_per_chunk` steps."""
    first, n = 0, len(ends)
    while first < n:
        stop = _fitting(ends, first, rows_per_chunk, at_least_one=True)
        yield first, stop
        first = stop


def _fitting(ends: np.ndarray, first: int, room: int, at_least_one: bool) -> int:
    """Where the run of episodes from `first` that fits in `room` steps stops (`ends` are the
    episodes' cumulative ends); one episode alone when none fits and `at_least_one`."""
    base = 0 if first == 0 else int(ends[first - 1])
    stop = int(np.searchsorted(ends, base + room, side="right"))
    return first + 1 if stop == first and at_least_one else stop


def regroup(blocks: Iterable[Trajectories], rows_per_chunk: int) -> Iterator[Trajectories]:
    """Regroup a stream of blocks of whole, consecutive episodes into the chunks that
    `episode_groups` gives for all of them at once: the most episodes that fit in
    `rows_per_chunk` steps, or one episode alone when it is longer."""
    pending: list[Trajectories] = []
    rows = 0
    for block in blocks:
        ends, first = block.ends, 0
        while first < block.n_episodes:
            stop = _fitting(ends, first, rows_per_chunk - rows, at_least_one=not pending)
            if stop > first:
                pending.append(block.select_episodes(first, stop))
                rows += pending[-1].n_transitions
                first = stop
            # a full chunk goes out now, not after the next block is read
            if first < block.n_episodes or rows >= rows_per_chunk:
                yield _joined(pending)
                pending, rows = [], 0
    if pending:
        yield _joined(pending)


def _joined(parts: list[Trajectories]) -> Trajectories:
    return parts[0] if len(parts) == 1 else concatenate(parts)


def concatenate(parts: Iterable[Trajectories]) -> Trajectories:
    """Join chunks (in order) into one set; the metadata of the first chunk is kept."""
    parts = list(parts)
    if not parts:
        raise ValueError("nothing to concatenate")
    names = parts[0].columns.keys()
    columns = {k: np.concatenate([p.columns[k] for p in parts]) for k in names}
    episode_meta = {
        k: np.concatenate([p.episode_meta[k] for p in parts]) for k in parts[0].episode_meta
    }
    return Trajectories(columns, parts[0].meta, episode_meta, parts[0].first_episode)


def check_column_shapes(columns: Mapping[str, np.ndarray], path: str | None = None) -> None:
    """Equal lengths, 2-D vectors and 1-D scalars; raises ShapeError naming the column."""
    lengths = {k: len(v) for k, v in columns.items()}
    if len(set(lengths.values())) > 1:
        raise ShapeError(path, "lengths", f"columns differ in length: {lengths}")
    for name, array in columns.items():
        want = 2 if COLUMN_SPECS[name].width else 1
        if array.ndim != want:
            raise ShapeError(path, name, f"shape {array.shape}; expected {want}-D")
    for a, b in (("observations", "next_observations"),):
        if a in columns and b in columns and columns[a].shape[1:] != columns[b].shape[1:]:
            raise ShapeError(path, b, f"shape {columns[b].shape} differs from {a} "
                             f"{columns[a].shape}")


# --- per-episode metadata: the types every format carries alike -----------------------------

EPISODE_FIELD_TYPES = ("bool", "int64", "float64", "str")
_SUPPORTED = ("a per-episode field holds one bool, integer (int64), float (float64) or string "
              "per episode, all of one type")
_INT64 = np.iinfo(np.int64)
# The canonical dtype of each kind of episode_meta value (strings stay object arrays).
_KIND_DTYPES: dict[str, np.dtype] = {"bool": BOOL, "int": np.dtype(np.int64),
                                     "float": np.dtype(np.float64)}
# What to do instead, for each kind of value no format carries alike.
_HINTS = {
    "null": "mark a missing value another way: NaN for a float, an empty string, a flag field",
    "list": "store each element as a field of its own",
    "mapping": "store each member as a field of its own",
    "compound": "store each member as a field of its own",
    "timestamp": "store an ISO 8601 string, or an integer count of seconds or nanoseconds",
    "binary": "store text, or the bytes as a hex string",
    "big integer": "store an integer outside int64 as a string",
    "complex": "store the real and imaginary parts as two fields",
    "long float": "store a float64",
}


def _value_kind(value: Any) -> tuple[str, str]:
    """(kind, description) of one per-episode value; the kind is one of EPISODE_FIELD_TYPES's
    Python names (bool, int, float, str) or a key of _HINTS (or 'other')."""
    if value is None:
        return "null", "null (None)"
    if isinstance(value, bool | np.bool_):
        return "bool", "a bool"
    if isinstance(value, datetime.timedelta | np.timedelta64):
        return "timestamp", f"a duration ({type(value).__name__} {value})"
    if isinstance(value, datetime.date | datetime.time | np.datetime64):
        return "timestamp", f"a timestamp ({type(value).__name__} {value})"
    if isinstance(value, int | np.integer):
        if not _INT64.min <= int(value) <= _INT64.max:
            return "big integer", f"the integer {value}, outside int64"
        return "int", "an integer"
    if isinstance(value, np.floating) and value.dtype.itemsize > 8:
        return "long float", f"a {value.dtype} float"
    if isinstance(value, float | np.floating):
        return "float", "a float"
    if isinstance(value, str):
        return "str", "a string"
    if isinstance(value, bytes | bytearray | memoryview):
        return "binary", f"binary data ({type(value).__name__})"
    if isinstance(value, list | tuple | np.ndarray):
        return "list", f"a list ({type(value).__name__})"
    if isinstance(value, Mapping):
        return "mapping", f"a mapping ({type(value).__name__})"
    if isinstance(value, complex | np.complexfloating):
        return "complex", "a complex number"
    return "other", f"a {type(value).__name__}"


def _refusal(path: str | None, name: str, what: str, kind: str) -> MetadataError:
    hint = _HINTS.get(kind)
    return MetadataError(path, f"episode_meta.{name}",
                         f"{what}; {_SUPPORTED}" + (f"; {hint}" if hint else ""))


def _check_strings(name: str, values: list[str], path: str | None) -> None:
    """Strings that HDF5, Parquet and JSON all store as they are: valid Unicode, no NUL."""
    for i, text in enumerate(values):
        if "\x00" in text:
            raise MetadataError(path, f"episode_meta.{name}", f"episode {i} holds a string "
                                "with a NUL character (\\x00), which HDF5 strings cannot "
                                "hold; remove it or store the text encoded (hex, base64)")
        try:
            text.encode("utf-8")
        except UnicodeEncodeError as exc:
            raise MetadataError(path, f"episode_meta.{name}", f"episode {i} holds a string "
                                f"that is not valid Unicode ({exc.reason} at character "
                                f"{exc.start}); strings are stored as UTF-8") from None


def _from_objects(name: str, values: np.ndarray, path: str | None) -> np.ndarray:
    """An object array as the canonical array of the one kind its values have."""
    kinds = [_value_kind(v) for v in values]
    types = sorted({type(v).__name__ for v in values})
    for i, (kind, what) in enumerate(kinds):
        if kind not in ("bool", "int", "float", "str"):
            raise _refusal(path, name, f"values of types {types}: episode {i} holds {what}",
                           kind)
    odd = next((i for i, (kind, _) in enumerate(kinds) if kind != kinds[0][0]), None)
    if odd is not None:
        raise MetadataError(path, f"episode_meta.{name}", f"values of types {types}: episode "
                            f"{odd} holds {kinds[odd][1]}, episode 0 {kinds[0][1]}; "
                            f"{_SUPPORTED}")
    kind = kinds[0][0] if kinds else "str"
    if kind == "str":
        texts = [str(v) for v in values]
        _check_strings(name, texts, path)
        out = np.empty(len(texts), dtype=object)
        out[:] = texts
        return out
    caster = {"bool": bool, "int": int, "float": float}[kind]
    return np.array([caster(v) for v in values], dtype=_KIND_DTYPES[kind])


def _from_numbers(name: str, values: np.ndarray, path: str | None) -> np.ndarray:
    """A bool, integer or float array as bool, int64 or float64, refusing what does not fit."""
    kind = values.dtype.kind
    if kind == "b":
        return values.astype(BOOL, copy=False)
    if kind in "iu":
        if kind == "u" and values.size and values.max() > _INT64.max:
            i = int(np.argmax(values > _INT64.max))
            raise _refusal(path, name, f"episode {i} holds the integer {values[i]}, outside "
                           "int64", "big integer")
        return values.astype(np.int64, copy=False)
    wide = values.astype(np.float64)
    back = wide.astype(values.dtype)
    if not np.array_equal(back, values, equal_nan=True):
        raise _refusal(path, name, f"{values.dtype} values that float64 cannot hold exactly",
                       "long float")
    return wide


_DTYPE_KINDS = {"S": ("binary", "binary data"), "M": ("timestamp", "timestamps"),
                "m": ("timestamp", "durations"), "c": ("complex", "complex numbers")}


def canonical_episode_field(name: Any, values: Any, path: str | None = None) -> np.ndarray:
    """One per-episode field as every format stores and reads it: bool, int64, float64, or an
    object array of str. Narrower numbers are widened exactly (int8..int32, uint8..uint64
    within int64, float16/float32); anything else is a MetadataError naming the field, the
    episode and the type (nulls, lists, mappings and compound values, timestamps, binary data,
    integers outside int64, complex numbers, strings holding NUL or not valid Unicode)."""
    check_episode_field_name(name, path)
    array = values if isinstance(values, np.ndarray) else _object_array(values)
    if array.ndim != 1:
        raise ShapeError(path, f"episode_meta.{name}", f"shape {array.shape}; expected one "
                         "value per episode")
    kind = array.dtype.kind
    if kind in "biuf":
        return _from_numbers(name, array, path)
    if kind in "UO":
        return _from_objects(name, array.astype(object), path)
    if kind == "V":
        what = "compound (structured) values" if array.dtype.names else "opaque values"
        raise _refusal(path, name, f"{what} (dtype {array.dtype})", "compound")
    group, what = _DTYPE_KINDS.get(kind, ("other", "values"))
    raise _refusal(path, name, f"{what} (dtype {array.dtype})", group)


def _object_array(values: Any) -> np.ndarray:
    """A sequence as a 1-D object array, its items kept as they are (lists included)."""
    items = list(values)
    out = np.empty(len(items), dtype=object)
    for i, item in enumerate(items):
        out[i] = item
    return out


def check_episode_field_name(name: Any, path: str | None = None) -> None:
    """A per-episode field's name: a non-empty string, valid Unicode, without NUL."""
    if not isinstance(name, str) or not name or "\x00" in name:
        raise MetadataError(path, "episode_meta", f"field name {name!r}; expected a non-empty "
                            "string without NUL characters")
    try:
        name.encode("utf-8")
    except UnicodeEncodeError:
        raise MetadataError(path, "episode_meta", f"field name {name!r} is not valid "
                            "Unicode") from None


def canonical_episode_meta(episode_meta: Mapping[str, Any],
                           path: str | None = None) -> dict[str, np.ndarray]:
    """Every field made canonical (see `canonical_episode_field`), in order."""
    return {name: canonical_episode_field(name, values, path)
            for name, values in episode_meta.items()}


def episode_meta_to_jsonable(episode_meta: Mapping[str, np.ndarray]) -> dict[str, list]:
    """Per-episode metadata as plain lists (for JSON sidecars and MCAP messages)."""
    return {k: np.asarray(v).tolist() for k, v in episode_meta.items()}


def episode_meta_from_lists(data: Mapping[str, list],
                            path: str | None = None) -> dict[str, np.ndarray]:
    """Inverse of `episode_meta_to_jsonable`: each field as `canonical_episode_field` makes it
    (one bool, integer, float or string per episode, all of one type)."""
    return {key: canonical_episode_field(key, _object_array(values), path)
            for key, values in data.items()}


def with_meta(data: Trajectories, **changes: Any) -> Trajectories:
    """A copy of `data` whose DatasetMeta has `changes` applied."""
    return Trajectories(data.columns, replace(data.meta, **changes), data.episode_meta,
                        data.first_episode)
