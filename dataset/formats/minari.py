"""Minari datasets (Farama's format of offline RL data) as a source and as a destination.

A Minari dataset is a folder, `<root>/<dataset id>/data/` holding `metadata.json` and the storage's
files; `minari.load_dataset(id)` looks for it under Minari's root (`MINARI_DATASETS_PATH`, else
`~/.minari/datasets`). Every read and write goes through the `minari` package (an optional extra,
`pip install 'geodt[minari]'`), so any storage Minari reads (HDF5, Arrow) is a source here.

How our columns map onto Minari's episodes:

- `observations` (T + 1 rows, Minari's rule) are the episode's states and its last next state;
  `next_observations` are read back as the states shifted by one. An episode whose next states
  are not its states shifted by one (data assembled by hand) also gets `infos["next_observations"]`
  (T + 1 rows, the first a copy of the first state), so nothing is lost.
- `actions`, `rewards`; `terminations` and `truncations` are our `terminals` and `timeouts`.
- The per-step cost is `infos["cost"]`, T + 1 values as Minari's collector records infos (the
  reset's first, 0 here). A source's cost key is named by `cost_key` (default `cost`); T values
  are read as they are, T + 1 without the reset's.
- Our dataset metadata and content hash are under `geodt` in Minari's `metadata.json`; each
  episode's fields (seed, cost threshold...) are that episode's Minari metadata, `geodt_<field>`.

A Minari episode without an end flag, other than the last, is closed with a timeout when read
(our episodes are delimited by their flags); a flag inside an episode is refused.
"""

from __future__ import annotations

import contextlib
import re
from collections.abc import Iterable, Iterator, Sequence
from contextvars import ContextVar
from pathlib import Path
from typing import Any

import numpy as np

from geodt.core.atomic import atomic_path
from geodt.core.errors import NotAFileError, WriteError
from geodt.core.parsing import load_json
from geodt.dataset.errors import MetadataError, MissingKeyError, ShapeError, UnknownFormatError
from geodt.dataset.formats.base import (
    DEFAULT_CHUNK_ROWS,
    NO_EPISODES,
    FileSummary,
    Format,
    StoredColumn,
    columns_with_flags,
    register,
    writable_chunks,
)
from geodt.dataset.hashing import ContentHasher
from geodt.dataset.model import (
    COLUMN_NAMES,
    COLUMN_SPECS,
    DatasetMeta,
    Trajectories,
    canonical_column,
    regroup,
)

METADATA_FILE = "metadata.json"
DATA_FOLDER = "data"
META_KEY = "geodt"  # our DatasetMeta and content hash, in Minari's metadata.json
EPISODE_FIELD_PREFIX = "geodt_"  # an episode's fields among its Minari metadata
NEXT_STATES_KEY = "next_observations"
DEFAULT_COST_KEY = "cost"
# Minari's dataset id rule, `(namespace/)name-v(version)` (minari.dataset.minari_dataset).
DATASET_ID = re.compile(r"(?:[-_\w][-_\w/]*[-_\w]+/)?[-_.\w]+-v\d+")
INSTALL = "pip install 'geodt[minari]'"
NO_DATASET = (f"no Minari dataset here (no {DATA_FOLDER}/{METADATA_FILE}, and no local dataset "
              "of that id)")

# The info key a Minari source's per-step cost is read from (`cost_key`).
_COST_KEY: ContextVar[str] = ContextVar("minari_cost_key", default=DEFAULT_COST_KEY)


@contextlib.contextmanager
def cost_key(key: str) -> Iterator[None]:
    """Read a Minari source's per-step cost from `infos[key]` inside this block."""
    token = _COST_KEY.set(key)
    try:
        yield
    finally:
        _COST_KEY.reset(token)


def _minari(path: Path) -> Any:
    try:
        import minari
    except ImportError:
        raise UnknownFormatError(path, "format", f"Minari datasets need the minari package "
                                 f"({INSTALL})") from None
    return minari


def _root() -> Path | None:
    """Minari's local root, when the package is installed (it creates the folder)."""
    try:
        from minari.storage.datasets_root_dir import get_dataset_path
    except ImportError:
        return None
    return Path(get_dataset_path())


def data_folder(path: Path) -> Path | None:
    """The `data` folder of the Minari dataset at `path` (the dataset's folder, its `data`
    folder, or a local dataset id under Minari's root), or None when there is none."""
    for candidate in (path / DATA_FOLDER, path):
        if (candidate / METADATA_FILE).is_file():
            return candidate
    if not path.exists() and DATASET_ID.fullmatch(str(path)):
        root = _root()
        if root is not None and (root / path / DATA_FOLDER / METADATA_FILE).is_file():
            return root / path / DATA_FOLDER
    return None


def dataset_id_for(path: Path) -> str:
    """The Minari id of a dataset written to the folder `path`: its place under Minari's root
    (`ns/name-v0`), else the folder's name; either must follow Minari's id rule."""
    root, resolved = _root(), path.resolve()
    if root is not None and resolved.is_relative_to(root.resolve()):
        dataset_id = resolved.relative_to(root.resolve()).as_posix()
    else:
        dataset_id = path.name
    if not DATASET_ID.fullmatch(dataset_id):
        raise WriteError(path, None, f"a Minari dataset's folder is named NAME-vN (Minari's id "
                         f"rule, `(namespace/)name-v(version)`), got {dataset_id[:80]!r}")
    return dataset_id


class MinariFormat(Format):
    """Minari datasets: a folder `<id>/data` read and written through the minari package."""

    name = "minari"
    extensions = ()
    description = "Minari (Farama), a dataset folder read and written by the minari package"

    def detects(self, path: Path) -> bool:
        return data_folder(path) is not None

    def check_path(self, path: Path) -> None:
        if data_folder(path) is None:
            raise NotAFileError(path, None, NO_DATASET)

    def _open(self, path: Path) -> Any:
        minari = _minari(path)
        folder = data_folder(path)
        if folder is None:
            raise NotAFileError(path, None, NO_DATASET)
        # Our bounded parse first (core.parsing): minari's own reads any JSON as it comes.
        metadata = folder / METADATA_FILE
        if not isinstance(load_json(metadata.read_bytes(), metadata, None, MetadataError), dict):
            raise MetadataError(metadata, None, "expected a JSON object")
        try:
            return minari.MinariDataset(folder.resolve())
        except (ValueError, KeyError, AssertionError, OSError) as exc:
            raise MetadataError(path, METADATA_FILE, "not a Minari dataset minari can open "
                                f"({type(exc).__name__})") from None

    def summary(self, path: Path) -> FileSummary:
        dataset = self._open(path)
        meta = _meta(dataset, path)
        steps = int(dataset.total_steps)
        widths = {"observations": (meta.obs_dim,), "next_observations": (meta.obs_dim,),
                  "actions": (meta.act_dim,)}
        columns = {name: StoredColumn(COLUMN_SPECS[name].dtype, (steps, *widths.get(name, ())))
                   for name in COLUMN_NAMES}
        return FileSummary(meta, columns, steps)

    def iter_chunks(self, path: Path, columns: Sequence[str] = COLUMN_NAMES,
                    rows_per_chunk: int = DEFAULT_CHUNK_ROWS) -> Iterator[Trajectories]:
        wanted = columns_with_flags(columns, path)
        dataset = self._open(path)
        meta, key = _meta(dataset, path), _COST_KEY.get()
        order = _ours(dataset).get("episode_fields")
        order = order if isinstance(order, list) else []
        total = len(dataset)
        # every episode's metadata in one read of the storage, not one open per episode
        records = list(dataset.storage.get_episode_metadata(range(total)))

        def episodes() -> Iterator[Trajectories]:
            for index, episode in enumerate(dataset.iterate_episodes()):
                found = _episode_columns(episode, index, index == total - 1, key, path)
                fields = _episode_fields(records[index], order)
                yield Trajectories({n: found[n] for n in wanted}, meta, fields, index)

        yield from regroup(episodes(), rows_per_chunk)

    def write(self, path: Path, chunks: Iterable[Trajectories], **_: Any) -> None:
        minari = _minari(path)
        dataset_id = dataset_id_for(path)
        with atomic_path(path) as tmp:
            tmp.mkdir()
            storage, meta, hasher, episodes = None, None, ContentHasher(), 0
            fields: list[str] = []
            for chunk in writable_chunks(chunks):
                if storage is None:
                    meta, fields = chunk.meta, list(chunk.episode_meta)
                    # absolute: Minari measures its files from the working folder otherwise
                    storage = _new_storage(tmp.resolve() / DATA_FOLDER, chunk)
                hasher.update(chunk.columns)
                storage.update_episodes(list(_buffers(chunk, episodes)))
                if chunk.episode_meta:
                    storage.update_episode_metadata(
                        _field_records(chunk), range(episodes, episodes + chunk.n_episodes))
                episodes += chunk.n_episodes
            if storage is None or meta is None:
                raise WriteError(path, None, NO_EPISODES)
            storage.update_metadata({
                "dataset_id": dataset_id, "minari_version": minari.__version__,
                "description": f"{meta.env_id or 'a dataset'} written by geodt",
                META_KEY: {"meta": meta.to_dict(), "content_hash": hasher.hexdigest(),
                           "episode_fields": fields}})


def _new_storage(folder: Path, chunk: Trajectories) -> Any:
    import gymnasium as gym
    from minari.dataset.minari_storage import MinariStorage

    meta = chunk.meta
    obs_dim = chunk.columns["observations"].shape[1]
    act_dim = chunk.columns["actions"].shape[1]
    states = gym.spaces.Box(-np.inf, np.inf, (obs_dim,), np.float32)
    actions = gym.spaces.Box(meta.action_low, meta.action_high, (act_dim,), np.float32)
    # The env's spec when its package has registered it (Minari's recover_environment uses it).
    spec = gym.registry.get(meta.env_id) if meta.env_id else None
    return MinariStorage.new(folder, observation_space=states, action_space=actions,
                             env_spec=spec, data_format="hdf5")


def _buffers(chunk: Trajectories, first: int) -> Iterator[Any]:
    """One Minari EpisodeBuffer per episode of `chunk`; `first` is its first episode's id."""
    from minari.data_collector import EpisodeBuffer

    columns = chunk.columns
    for i, (start, end) in enumerate(zip(chunk.starts, chunk.ends, strict=True)):
        states = columns["observations"][start:end]
        next_states = columns["next_observations"][start:end]
        costs = columns["costs"][start:end]
        infos = {DEFAULT_COST_KEY: np.concatenate([np.zeros(1, costs.dtype), costs])}
        if not np.array_equal(next_states[:-1], states[1:]):
            infos[NEXT_STATES_KEY] = np.concatenate([states[:1], next_states])
        yield EpisodeBuffer(
            id=first + i, observations=np.concatenate([states, next_states[-1:]]),
            actions=columns["actions"][start:end], rewards=columns["rewards"][start:end],
            terminations=columns["terminals"][start:end],
            truncations=columns["timeouts"][start:end], infos=infos)


def _field_records(chunk: Trajectories) -> list[dict[str, Any]]:
    return [{f"{EPISODE_FIELD_PREFIX}{name}": values[i]
             for name, values in chunk.episode_meta.items()} for i in range(chunk.n_episodes)]


def _meta(dataset: Any, path: Path) -> DatasetMeta:
    """Our metadata as written (`geodt` in metadata.json), else what Minari's own records say:
    the env id of its env spec, the dims of its spaces."""
    ours = _ours(dataset)
    if ours:
        meta = ours.get("meta")
        if not isinstance(meta, dict):
            raise MetadataError(path, f"{METADATA_FILE}.{META_KEY}.meta", "expected an object")
        return DatasetMeta.from_dict(meta, str(path))
    states, actions = dataset.observation_space, dataset.action_space
    for name, space in (("observation_space", states), ("action_space", actions)):
        if len(getattr(space, "shape", None) or ()) != 1:
            raise ShapeError(path, name, f"{type(space).__name__} of shape "
                             f"{getattr(space, 'shape', None)}; expected a flat Box")
    spec = dataset.spec.env_spec
    env_id = spec.id if spec is not None else ""
    return DatasetMeta.for_env(env_id, int(states.shape[0]), int(actions.shape[0]),
                               source=f"minari:{dataset.spec.dataset_id}",
                               action_low=float(np.min(actions.low)),
                               action_high=float(np.max(actions.high)))


def _episode_columns(episode: Any, index: int, last: bool, key: str,
                     path: Path) -> dict[str, np.ndarray]:
    """Our seven columns of one Minari episode (see the module's docstring)."""
    steps = len(episode)
    where = f"episode_{index}"
    states = np.asarray(episode.observations)
    if states.ndim != 2 or len(states) != steps + 1:
        raise ShapeError(path, f"{where}.observations", f"shape {states.shape}; expected "
                         f"({steps + 1}, obs_dim): T + 1 states of a flat Box")
    infos = episode.infos or {}
    next_states = infos.get(NEXT_STATES_KEY)
    next_states = states[1:] if next_states is None else np.asarray(next_states)[1:]
    terminals = np.asarray(episode.terminations, dtype=bool).copy()
    timeouts = np.asarray(episode.truncations, dtype=bool).copy()
    inside = np.flatnonzero((terminals | timeouts)[:-1])
    if len(inside):
        raise ShapeError(path, f"{where}.terminations|truncations", f"an end flag at step "
                         f"{int(inside[0])} of {steps}; an episode ends at its last step only")
    if not last and not (terminals[-1] or timeouts[-1]):
        timeouts[-1] = True  # close it, so that it does not run into the next episode
    raw = {"observations": states[:-1], "next_observations": next_states,
           "actions": np.asarray(episode.actions), "rewards": np.asarray(episode.rewards),
           "costs": _costs(infos, key, steps, where, path), "terminals": terminals,
           "timeouts": timeouts}
    return {name: canonical_column(name, raw[name], str(path)) for name in COLUMN_NAMES}


def _costs(infos: dict[str, Any], key: str, steps: int, where: str, path: Path) -> np.ndarray:
    if key not in infos:
        keys = ", ".join(sorted(infos)) or "none"
        raise MissingKeyError(path, f"{where}.infos.{key}", f"no per-step cost (info keys: "
                              f"{keys}); name the cost's info key with --cost-key")
    costs = np.asarray(infos[key])
    if costs.ndim != 1 or len(costs) not in (steps, steps + 1):
        raise ShapeError(path, f"{where}.infos.{key}", f"shape {costs.shape}; expected "
                         f"({steps},) or ({steps + 1},) with the reset's first")
    return costs[len(costs) - steps:]


def _ours(dataset: Any) -> dict[str, Any]:
    """What our writer put under `geodt` in the dataset's metadata ({} for another's)."""
    ours = dataset.storage.metadata.get(META_KEY)
    return ours if isinstance(ours, dict) else {}


def _episode_fields(record: dict[str, Any], order: Sequence[str]) -> dict[str, np.ndarray]:
    """An episode's fields from its Minari metadata `record`, in the order they were written."""
    found = {name[len(EPISODE_FIELD_PREFIX):]: np.asarray([value])
             for name, value in record.items() if name.startswith(EPISODE_FIELD_PREFIX)}
    ranked = {name: i for i, name in enumerate(order)}
    return dict(sorted(found.items(), key=lambda item: ranked.get(item[0], len(ranked))))


MINARI = register(MinariFormat())
