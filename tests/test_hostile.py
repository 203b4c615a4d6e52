"""Hostile inputs (made by tests/hostile.py): every command refuses them with one error line that
names the file and the key, before it reads what they point at or allocates what they declare;
writes that fail leave nothing behind; concurrent manifest updates keep every entry."""

from __future__ import annotations

import errno
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import tracemalloc
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from types import SimpleNamespace

import h5py
import numpy as np
import pytest
from typer.testing import CliRunner

import geodt.dataset.formats.mcap as mcap_format
import geodt.dataset.model as model
from geodt.cli import app
from geodt.core.errors import GeodtError, LimitError, OptionError, WriteError
from geodt.core.locks import lock_path
from geodt.core.parsing import MAX_NESTING, MAX_YAML_NODES
from geodt.dataset import io
from geodt.dataset.errors import (
    CorruptFileError,
    ForeignStorageError,
    ManifestError,
    MetadataError,
)
from geodt.dataset.formats.hdf5 import MAX_EXPANSION, SMALL_FILE_SLACK
from geodt.dataset.hashing import content_hash
from geodt.dataset.manifest import (
    entry_for_file,
    load_manifest,
    parse_manifest,
    upsert_entry,
)
from geodt.dataset.model import COLUMN_NAMES, DatasetMeta, Trajectories
from geodt.dataset.sampling import EpisodeTable, sample_windows
from geodt.dataset.split import load_split
from geodt.dataset.stats import compute_stats, render
from tests import hostile
from tests.conftest import one_error_line, unprivileged

REPO = Path(__file__).resolve().parents[1]
runner = CliRunner()


def invoke(*args: object):
    return runner.invoke(app, [str(a) for a in args])


def synthetic(lengths: tuple[int, ...] = (10, 6), fields: bool = True) -> Trajectories:
    """Episodes of the given lengths with BallRun's dims, and one per-episode field."""
    columns = hostile.dsrl_columns(lengths, obs=7, act=2)
    episode_meta = {"env_seed": np.arange(len(lengths))} if fields else {}
    return Trajectories(columns, DatasetMeta.for_env("SafetyBallRun-v0", 7, 2), episode_meta)


def assert_refused(path: Path, error: type[GeodtError], *fragments: str) -> None:
    """`io.read` raises `error` with every fragment; `info`, `stats`, `convert` and `register`
    print one error line holding them (exit 2) and write nothing; `validate` reports it (exit 1)."""
    with pytest.raises(error) as caught:
        io.read(path)
    for fragment in (str(path), *fragments):
        assert fragment in str(caught.value), (fragment, str(caught.value))
    out = path.with_name("converted.parquet")
    manifest = path.with_name("m.yaml")
    for args in (["info", path], ["stats", path], ["convert", path, out],
                 ["register", path, "--manifest", manifest]):
        one_error_line(invoke("dataset", *args), str(path), *fragments)
    assert not out.exists() and not manifest.exists()
    result = invoke("dataset", "validate", path, "--json")
    assert result.exit_code == 1, result.output
    [finding] = [f for f in json.loads(result.stdout)[0]["findings"]
                 if f["check"] == error.__name__]
    assert finding["level"] == "error"
    assert all(f in f"{finding['key']}: {finding['message']}" for f in fragments), finding


# --- 2. storage outside the file ---------------------------------------------------------------


@pytest.fixture
def secret(tmp_path: Path) -> Path:
    """A file that a dataset must never read: 64 bytes of text."""
    path = tmp_path / "secret.txt"
    path.write_bytes(b"root:x:0:0:root:/root:/bin/bash\n" * 2)
    return path


def _v1_meta() -> str:
    return DatasetMeta(obs_dim=3, act_dim=2, format_version=1).to_json()


FOREIGN = {
    "external-raw-storage": lambda d, s, c: (
        hostile.external_storage(d / "x.hdf5", s, c), "rewards", "external raw storage"),
    "external-link": lambda d, s, c: (
        hostile.external_link(d / "x.hdf5", d / "other.h5", c), "rewards", "external link"),
    "soft-link": lambda d, s, c: (
        hostile.soft_link(d / "x.hdf5", c), "rewards", "soft link to /costs"),
    "virtual-dataset": lambda d, s, c: (
        hostile.virtual_dataset(d / "x.hdf5", d / "src.h5", c), "rewards", "virtual dataset"),
    "virtual-dataset-missing-source": lambda d, s, c: (
        hostile.virtual_dataset(d / "x.hdf5", d / "src.h5", c, keep_source=False), "rewards",
        "virtual dataset"),
    "episode-group-external-link": lambda d, s, c: (
        hostile.episode_group_link(d / "x.hdf5", d / "other.h5", c,
                                   DatasetMeta(obs_dim=3, act_dim=2).to_json()),
        "geodt_episodes", "external link"),
    "episode-field-external-link": lambda d, s, c: (
        hostile.episode_member_link(d / "x.hdf5", d / "other.h5", c, _v1_meta()),
        "geodt_episodes/env_seed", "external link"),
    "episode-field-external-storage": lambda d, s, c: (
        hostile.episode_field_external(d / "x.hdf5", s, c, _v1_meta()),
        "geodt_episodes/env_seed", "external raw storage"),
}


@pytest.mark.parametrize("form", FOREIGN)
def test_storage_outside_the_file_is_refused(tmp_path: Path, secret: Path, form: str) -> None:
    columns = hostile.dsrl_columns(obs=3, act=2)
    path, key, what = FOREIGN[form](tmp_path, secret, columns)
    assert_refused(path, ForeignStorageError, key, what)


def test_external_storage_bytes_are_never_read(tmp_path: Path, secret: Path) -> None:
    path = hostile.external_storage(tmp_path / "x.hdf5", secret, hostile.dsrl_columns())
    with h5py.File(path) as handle:  # h5py itself would read the secret as numbers
        assert handle["rewards"][:].tobytes()[:16] == secret.read_bytes()[:16]
    result = invoke("dataset", "convert", path, tmp_path / "y.mcap")
    one_error_line(result, "rewards", "external raw storage", str(secret))
    assert not (tmp_path / "y.mcap").exists()


def test_in_file_links_and_layouts_still_read(tmp_path: Path) -> None:
    """Compact, contiguous and chunked datasets stored in the file read as before."""
    columns = hostile.dsrl_columns()
    path = hostile.write_dsrl(tmp_path / "x.hdf5", columns, skip=("rewards", "costs"))
    with h5py.File(path, "a") as handle:
        handle.create_dataset("rewards", data=columns["rewards"])  # contiguous
        plist = h5py.h5p.create(h5py.h5p.DATASET_CREATE)
        plist.set_layout(h5py.h5d.COMPACT)
        space = h5py.h5s.create_simple((16,))
        h5py.h5d.create(handle.id, b"costs", h5py.h5t.IEEE_F32LE, space, dcpl=plist).write(
            h5py.h5s.ALL, h5py.h5s.ALL, columns["costs"])
    data = io.read(path)
    assert np.array_equal(data.columns["rewards"], columns["rewards"])
    assert np.array_equal(data.columns["costs"], columns["costs"])


# --- 3. resource bombs -------------------------------------------------------------------------


@contextmanager
def peak_allocation() -> Iterator[SimpleNamespace]:
    """The peak bytes Python and numpy allocate inside the block."""
    out = SimpleNamespace(peak=0)
    tracemalloc.start()
    try:
        yield out
    finally:
        out.peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()


def test_rows_the_file_does_not_store_are_refused_before_reading(tmp_path: Path) -> None:
    path = hostile.unstored_rows(tmp_path / "bomb.hdf5", 200_000_000)
    assert path.stat().st_size < 64 << 10  # a few KB declaring 200M steps
    with peak_allocation() as used, pytest.raises(LimitError) as caught:
        io.info(path)
    assert used.peak < 4 << 20  # the flags alone would be 400 MB
    message = str(caught.value)
    assert "observations" in message and "(200000000, 3)" in message
    assert f"{path.stat().st_size} bytes" in message and "does not store" in message
    # `stats` reads four columns and names the largest of those (rewards).
    assert_refused(path, LimitError, "declares shape (200000000",
                   "does not store the rows it declares")


def test_the_declared_bytes_of_all_columns_count_together(tmp_path: Path) -> None:
    """200k declared rows: every column alone fits the bound, their sum does not."""
    path = hostile.unstored_rows(tmp_path / "bomb.hdf5", 200_000)
    with h5py.File(path) as handle:
        sizes = [handle[name].size * handle[name].dtype.itemsize for name in COLUMN_NAMES]
    bound = MAX_EXPANSION * path.stat().st_size + SMALL_FILE_SLACK
    assert max(sizes) < bound < sum(sizes)
    with pytest.raises(LimitError, match="does not store the rows it declares"):
        io.info(path)


def test_flags_written_sparsely_still_read(tmp_path: Path) -> None:
    """Chunks of a flag column never written read as False: a sparse writer's file is fine."""
    columns = hostile.dsrl_columns((10, 6, 40))
    path = hostile.write_dsrl(tmp_path / "x.hdf5", columns, skip=("timeouts",))
    with h5py.File(path, "a") as handle:
        ds = handle.create_dataset("timeouts", shape=(56,), dtype=bool, chunks=(4,))
        for step in np.flatnonzero(columns["timeouts"]):
            ds[step] = True
        assert ds.id.get_num_chunks() == 3 < 14  # most chunks hold no data
    assert np.array_equal(io.read(path).columns["timeouts"], columns["timeouts"])


@pytest.mark.parametrize("fmt", ["hdf5", "parquet", "mcap"])
def test_an_episode_longer_than_the_bound_is_refused(tmp_path: Path, fmt: str,
                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    path = tmp_path / f"long.{fmt}"
    io.write(path, synthetic((20, 60)))
    monkeypatch.setattr(model, "MAX_EPISODE_STEPS", 50)
    with pytest.raises(LimitError) as caught:
        list(io.iter_chunks(path, rows_per_chunk=16))
    assert str(path) in str(caught.value)
    assert "episode starting at step 20 runs 60 steps" in str(caught.value)
    assert "longer than 50 steps are not read" in str(caught.value)


def test_parquet_without_end_flags_stops_at_the_bound(tmp_path: Path,
                                                      monkeypatch: pytest.MonkeyPatch) -> None:
    """The unfinished episode a Parquet reader carries between batches is bounded too."""
    data = synthetic((200,), fields=False)
    data.columns["timeouts"][:] = False
    path = tmp_path / "open.parquet"
    io.write(path, data)
    monkeypatch.setattr(model, "MAX_EPISODE_STEPS", 50)
    with pytest.raises(LimitError, match="starting at step 0 runs at least 64 steps"):
        list(io.iter_chunks(path, rows_per_chunk=16))


def test_a_zstd_bomb_chunk_is_refused_before_decompressing(tmp_path: Path,
                                                          monkeypatch: pytest.MonkeyPatch
                                                          ) -> None:
    bomb = hostile.zstd_bomb(1 << 30)
    assert len(bomb) < 40_000  # 1 GiB of zeros in 32 KB
    monkeypatch.setattr("mcap.writer.zstandard", SimpleNamespace(compress=lambda data: bomb))
    path = tmp_path / "bomb.mcap"
    io.write(path, synthetic())
    monkeypatch.undo()
    with peak_allocation() as used, pytest.raises(LimitError) as caught:
        io.read(path)
    assert used.peak < 8 << 20
    assert f"declares {1 << 30} bytes from {len(bomb)} stored" in str(caught.value)
    assert_refused(path, LimitError, "chunk at offset", "times its size is not read")


def _manifest_with(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "m.yaml"
    path.write_text(text)
    return path


def test_a_yaml_alias_bomb_is_refused_at_once(tmp_path: Path) -> None:
    bomb = hostile.yaml_alias_bomb(levels=9)
    assert len(bomb) < 1200  # stands for 10**9 nodes
    body = "".join(f"  {line}\n" for line in bomb.splitlines())
    manifest = _manifest_with(tmp_path, f"version: 1\ntrain:\n{body}datasets: []\n")
    data = tmp_path / "x.hdf5"
    io.write(data, synthetic())
    started = time.perf_counter()
    result = invoke("dataset", "register", data, "--manifest", manifest)
    assert time.perf_counter() - started < 5
    one_error_line(result, str(manifest), f"more than {MAX_YAML_NODES} nodes",
                   "aliases expanded")
    assert manifest.read_text().startswith("version: 1\ntrain:")  # left as it was


def test_small_yaml_aliases_still_load(tmp_path: Path) -> None:
    manifest = _manifest_with(tmp_path, "version: 1\ntrain:\n  a: &pair [1, 2]\n  b: *pair\n"
                                        "  c:\n    <<: {steps: 5}\n    lr: 0.1\n")
    assert load_manifest(manifest).sections["train"] == {"a": [1, 2], "b": [1, 2],
                                                        "c": {"steps": 5, "lr": 0.1}}


def test_a_recursive_yaml_alias_is_refused(tmp_path: Path) -> None:
    manifest = _manifest_with(tmp_path, "version: 1\ntrain: &t\n  again: *t\n")
    with pytest.raises(ManifestError, match="line 3: alias \\*t refers to a node that holds it"):
        load_manifest(manifest)


def _deep_yaml(tmp_path: Path, depth: int) -> Path:
    return _manifest_with(tmp_path, "version: 1\ntrain: " + "[" * depth + "]" * depth + "\n")


def _deep_hdf5(tmp_path: Path, depth: int) -> Path:
    return hostile.write_dsrl(tmp_path / "x.hdf5", hostile.dsrl_columns(),
                              meta=hostile.deep_json(depth))


def _deep_parquet_schema(tmp_path: Path, depth: int) -> Path:
    path = tmp_path / "x.parquet"
    io.write(path, synthetic())
    info = json.dumps(hostile.schema_info(path))
    deep = info.replace('"episode_fields"', '"deep": ' + "[" * depth + "]" * depth +
                        ', "episode_fields"')
    return hostile.rewrite_parquet(path, info=deep)


def _deep_sidecar(tmp_path: Path, depth: int) -> Path:
    path = tmp_path / "x.parquet"
    io.write(path, synthetic(), rows_per_part=8)
    (path / "_geodt.json").write_text(hostile.deep_json(depth))
    return path


def _deep_mcap_meta(tmp_path: Path, depth: int) -> Path:
    return hostile.mcap_record(tmp_path / "x.mcap", meta=hostile.deep_json(depth))


def _deep_mcap_fields(tmp_path: Path, depth: int) -> Path:
    return hostile.mcap_record(tmp_path / "x.mcap",
                               episode_meta_fields="[" * depth + "]" * depth)


DEEP = {  # where the nesting is, what reads it, the key the error names
    "hdf5-geodt_meta": (_deep_hdf5, "metadata"),
    "parquet-schema-metadata": (_deep_parquet_schema, "schema metadata 'geodt'"),
    "parquet-folder-sidecar": (_deep_sidecar, "_geodt.json"),
    "mcap-record-meta": (_deep_mcap_meta, "metadata"),
    "mcap-episode-meta-fields": (_deep_mcap_fields, "geodt.dataset.episode_meta_fields"),
}


@pytest.mark.parametrize("depth", [MAX_NESTING + 1, 100_000])
@pytest.mark.parametrize("place", DEEP)
def test_deeply_nested_metadata_is_one_error(tmp_path: Path, place: str, depth: int) -> None:
    make, key = DEEP[place]
    path = make(tmp_path, depth)
    with pytest.raises(MetadataError) as caught:
        io.summary(path) if place != "parquet-folder-sidecar" else io.read(path)
    assert key in str(caught.value)
    assert f"nested deeper than {MAX_NESTING} levels" in str(caught.value)
    one_error_line(invoke("dataset", "info", path), key, "nested deeper than")


def test_deeply_nested_episode_metadata_in_mcap_is_one_error(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    deep = '{"env_seed": ' + "[" * 100_000 + "]" * 100_000 + "}"
    monkeypatch.setattr(mcap_format, "_meta_json", lambda lists, index, path: deep)
    path = tmp_path / "x.mcap"
    io.write(path, synthetic())
    monkeypatch.undo()
    one_error_line(invoke("dataset", "info", path), str(path), "episode 0: metadata_json",
                   "nested deeper than")


@pytest.mark.parametrize("depth", [MAX_NESTING + 1, 5_000])  # 5,000: past Python's recursion
def test_deeply_nested_manifests_and_splits_are_one_error(tmp_path: Path, depth: int) -> None:
    manifest = _deep_yaml(tmp_path, depth)
    with pytest.raises(ManifestError, match=f"line 2: nested deeper than {MAX_NESTING}"):
        load_manifest(manifest)
    one_error_line(invoke("dataset", "stats", "--manifest", manifest), str(manifest),
                   "nested deeper than")
    split = tmp_path / "x.hdf5.split.json"
    split.write_text('{"splits": ' + "[" * depth + "]" * depth + "}")
    with pytest.raises(ManifestError, match="nested deeper than"):
        load_split(tmp_path / "x.hdf5", "x")


# --- 4. write errors ---------------------------------------------------------------------------


@pytest.fixture
def shared_dir() -> Iterator[Path]:
    """A folder anyone may read (and so an unprivileged process may read the source)."""
    path = Path(tempfile.mkdtemp(prefix="geodt-hostile-"))
    path.chmod(0o755)
    yield path
    for folder in [path, *path.rglob("*")]:
        if folder.is_dir():
            folder.chmod(0o755)
    shutil.rmtree(path)


def _read_only(folder: Path) -> Path:
    folder.mkdir()
    folder.chmod(0o555)
    return folder


WRITES = {"hdf5": ("o.hdf5", []), "parquet": ("o.parquet", []), "mcap": ("o.mcap", []),
          "parquet-parts": ("parts.parquet", ["--part-rows", "8"])}


@pytest.mark.parametrize("target", WRITES)
def test_convert_into_a_read_only_folder_is_one_error(shared_dir: Path, target: str) -> None:
    source = shared_dir / "x.hdf5"
    io.write(source, synthetic())
    source.chmod(0o644)
    folder = _read_only(shared_dir / "ro")
    name, extra = WRITES[target]
    with unprivileged():
        result = invoke("dataset", "convert", source, folder / name, *extra)
    one_error_line(result, str(folder / name), "cannot write (Permission denied)")
    assert list(folder.iterdir()) == []


def test_register_and_split_in_a_read_only_folder_are_one_error(shared_dir: Path) -> None:
    folder = shared_dir / "ro"
    folder.mkdir()
    source, manifest = folder / "x.hdf5", folder / "m.yaml"
    io.write(source, synthetic())
    manifest.write_text("version: 1\ndatasets: []\n")
    for path in (source, manifest):
        path.chmod(0o644)
    folder.chmod(0o555)
    before = sorted(folder.iterdir())
    with unprivileged():
        registered = invoke("dataset", "register", source, "--manifest", manifest)
        split = invoke("dataset", "split", source)
    one_error_line(registered, str(manifest), "cannot write (Permission denied)")
    one_error_line(split, "x.hdf5.split.json", "cannot write (Permission denied)")
    assert sorted(folder.iterdir()) == before
    assert manifest.read_text() == "version: 1\ndatasets: []\n"


FULL_DISK_DRIVER = """
import json, resource, signal, sys
from typer.testing import CliRunner
from geodt.cli import app
source, folder, limit = sys.argv[1], sys.argv[2], int(sys.argv[3])
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # writes past the limit fail with EFBIG instead
resource.setrlimit(resource.RLIMIT_FSIZE, (limit, resource.getrlimit(resource.RLIMIT_FSIZE)[1]))
results = {}
for key, (name, extra) in json.loads(sys.argv[4]).items():
    result = CliRunner().invoke(app, ["dataset", "convert", source, f"{folder}/{name}", *extra])
    results[key] = [result.exit_code, result.stderr]
print(json.dumps(results))
"""


@pytest.mark.skipif(not hasattr(signal, "SIGXFSZ"), reason="POSIX file size limits")
def test_a_full_disk_is_one_error_and_no_crash(tmp_path: Path) -> None:
    """Real failing writes (a file size limit: the OS refuses bytes past 4 KB) in every format;
    HDF5 used to crash the process (exit 139) once the error had been printed."""
    source, folder = tmp_path / "x.parquet", tmp_path / "out"
    io.write(source, synthetic((40, 40, 40)))
    folder.mkdir()
    done = subprocess.run([sys.executable, "-c", FULL_DISK_DRIVER, source, folder, "4096",
                           json.dumps(WRITES)], cwd=REPO, capture_output=True, text=True,
                          timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    results = json.loads(done.stdout.strip().splitlines()[-1])
    for key, (name, _) in WRITES.items():
        code, stderr = results[key]
        lines = stderr.strip().splitlines()
        assert code == 2 and len(lines) == 1, (key, stderr)
        assert lines[0] == f"error: {folder / name}: cannot write (File too large); nothing " \
                           "was written", key
    assert list(folder.iterdir()) == []


def _no_space(*args: object, **kwargs: object) -> None:
    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


@pytest.mark.parametrize("fmt, patch", [
    ("hdf5", "geodt.dataset.formats.hdf5._GuardedFile._write_all"),
    ("parquet", "pyarrow.parquet.ParquetWriter.write_table"),
])
def test_no_space_left_is_one_error(tmp_path: Path, fmt: str, patch: str,
                                    monkeypatch: pytest.MonkeyPatch) -> None:
    source = tmp_path / "x.mcap"
    io.write(source, synthetic())
    monkeypatch.setattr(patch, _no_space)
    target = tmp_path / f"o.{fmt}"
    one_error_line(invoke("dataset", "convert", source, target), str(target),
                   "cannot write (No space left on device); nothing was written")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.mcap"]


# --- 7. concurrent manifest updates ------------------------------------------------------------


RACER = """
import sys, time
from pathlib import Path
from geodt.dataset.manifest import DatasetEntry, upsert_entry
manifest, folder, name, count = Path(sys.argv[1]), Path(sys.argv[2]), sys.argv[3], int(sys.argv[4])
(folder / f"ready-{name}").touch()
while not (folder / "go").exists():
    time.sleep(0.002)
for i in range(count):
    upsert_entry(manifest, DatasetEntry(
        id=f"{name}-{i}", path="x.hdf5", format="hdf5", env_id="SafetyBallRun-v0", robot="ball",
        task="run", content_hash="0" * 64, episodes=1, transitions=1, obs_dim=7, act_dim=2,
        kappa=10.0, reward_range=[0.0, 1.0]))
"""


def test_concurrent_registers_keep_every_entry(tmp_path: Path) -> None:
    manifest = tmp_path / "m.yaml"
    io.write(tmp_path / "x.hdf5", synthetic())
    upsert_entry(manifest, entry_for_file(tmp_path / "x.hdf5", "first"))
    manifest.write_text("# shared by three processes\n" + manifest.read_text())
    names, count = ["a", "b", "c"], 6
    racers = [subprocess.Popen([sys.executable, "-c", RACER, manifest, tmp_path, name,
                                str(count)], cwd=REPO, stderr=subprocess.PIPE, text=True)
              for name in names]
    deadline = time.monotonic() + 120
    while not all((tmp_path / f"ready-{n}").exists() for n in names):
        assert time.monotonic() < deadline and all(r.poll() is None for r in racers)
        time.sleep(0.01)
    (tmp_path / "go").touch()
    for racer in racers:
        _, err = racer.communicate(timeout=120)
        assert racer.returncode == 0, err[-2000:]
    ids = parse_manifest(manifest.read_text(), manifest).order
    assert ids[0] == "first"
    assert sorted(ids[1:]) == sorted(f"{n}-{i}" for n in names for i in range(count))
    assert manifest.read_text().startswith("# shared by three processes\n")
    assert not lock_path(manifest).exists()


def test_a_manifest_held_locked_is_refused_after_the_wait(tmp_path: Path,
                                                          monkeypatch: pytest.MonkeyPatch
                                                          ) -> None:
    import fcntl

    manifest = tmp_path / "m.yaml"
    data = tmp_path / "x.hdf5"
    io.write(data, synthetic())
    entry = entry_for_file(data)
    monkeypatch.setattr("geodt.core.locks.LOCK_TIMEOUT_S", 0.2)
    with open(lock_path(manifest), "w") as held:
        fcntl.flock(held, fcntl.LOCK_EX)
        with pytest.raises(GeodtError, match=r"locked by another process \(waited 0.2 s\)"):
            upsert_entry(manifest, entry)
    assert not manifest.exists()


# --- 8. a destination inside its source --------------------------------------------------------


def test_convert_refuses_a_destination_inside_or_around_its_source(tmp_path: Path) -> None:
    parts = tmp_path / "x.parquet"
    io.write(parts, synthetic((10, 6, 8)), rows_per_part=10)
    before = content_hash(io.read(parts))
    link = tmp_path / "link.parquet"
    link.symlink_to(parts, target_is_directory=True)
    for dst, extra, what in [
        (parts / "inner.hdf5", [], "inside the source"),
        (parts / "part-00009.parquet", [], "inside the source"),
        (parts / "sub" / "y.parquet", ["--part-rows", "4"], "inside the source"),
        (link / "y.mcap", [], "inside the source"),
    ]:
        one_error_line(invoke("dataset", "convert", parts, dst, *extra), str(dst), what)
    single = parts / "part-00000.parquet"  # a part reads as a dataset of its own
    one_error_line(invoke("dataset", "convert", single, parts, "--part-rows", "4"),
                   str(parts), "holds the source")
    with pytest.raises(WriteError, match="destination is the source file"):
        io.convert(link, parts)
    assert sorted(p.name for p in parts.iterdir()) == [
        "_geodt.json", "part-00000.parquet", "part-00001.parquet", "part-00002.parquet"]
    assert content_hash(io.read(parts)) == before


@pytest.mark.parametrize("unforeseen", [TypeError, AttributeError, KeyError, IndexError,
                                        ValueError, UnicodeError])
def test_whatever_a_reader_did_not_foresee_is_one_error_naming_the_file(
        tmp_path: Path, unforeseen: type[Exception]) -> None:
    path = tmp_path / "odd.hdf5"
    with pytest.raises(CorruptFileError, match=f"^{path}: cannot be read as a dataset"), \
            io.reading(path):
        raise unforeseen("odd metadata")


def test_convert_refuses_a_hard_link_to_its_source(tmp_path: Path) -> None:
    """Another name of the same file (not a symlink: a second directory entry) is the source."""
    source = tmp_path / "x.hdf5"
    io.write(source, synthetic((10, 6)))
    before = source.read_bytes()
    other = tmp_path / "other.hdf5"
    os.link(source, other)
    assert os.path.samefile(source, other) and not other.is_symlink()
    with pytest.raises(WriteError, match="destination is the source file"):
        io.convert(source, other)
    assert source.read_bytes() == before


def test_a_conversion_in_many_chunks_counts_them_all(tmp_path: Path) -> None:
    source = tmp_path / "x.hdf5"
    io.write(source, synthetic((10, 6, 8, 5)))
    result = io.convert(source, tmp_path / "y.parquet", rows_per_chunk=10)
    assert (result.n_episodes, result.n_transitions) == (4, 29)
    assert result.raw_bytes == sum(v.nbytes for v in io.read(source).columns.values())
    assert len(list(io.iter_chunks(source, rows_per_chunk=10))) == 4  # one episode a chunk
    whole = io.info(source)
    for path in (source, tmp_path / "y.parquet"):
        described = io.info(path, rows_per_chunk=10)
        assert (described.n_episodes, described.n_transitions) == (4, 29)
        assert described.return_range == whole.return_range
        assert described.content_hash == whole.content_hash
    returns = io.read(source).episode_sums("rewards")
    assert whole.return_range == (float(returns.min()), float(returns.max()))
    # the lowest and highest returns are not both in the last episode
    assert {int(returns.argmin()), int(returns.argmax())} != {3}


# --- 10. validation gaps -----------------------------------------------------------------------


def test_an_episode_field_varying_inside_an_episode_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "x.parquet"
    io.write(path, synthetic((10, 6)))
    hostile.rewrite_parquet(path, column="ep_env_seed", row=13, value=7)
    assert_refused(path, MetadataError, "ep_env_seed",
                   "varies inside episode 1: 7 at its step 3, 1 at its first")


def test_nan_episode_fields_are_constant(tmp_path: Path) -> None:
    data = synthetic((10, 6), fields=False)
    data.episode_meta["threshold"] = np.array([np.nan, 2.0])
    path = tmp_path / "x.parquet"
    io.write(path, data)
    assert np.isnan(io.read(path).episode_meta["threshold"][0])


@pytest.fixture
def three_parts(tmp_path: Path) -> Path:
    path = tmp_path / "x.parquet"
    io.write(path, synthetic((10, 6, 8)), rows_per_part=10)
    return path


def test_a_part_with_other_dataset_metadata_is_refused(three_parts: Path) -> None:
    part = three_parts / "part-00001.parquet"
    info = hostile.schema_info(part)
    info["meta"]["env_id"] = "SafetyCarRun-v0"
    hostile.rewrite_parquet(part, info=info)
    assert_refused(three_parts, MetadataError, "part-00001.parquet", "metadata.env_id",
                   "'SafetyCarRun-v0'; part-00000.parquet has 'SafetyBallRun-v0'")


def test_a_part_with_other_episode_fields_is_refused(three_parts: Path) -> None:
    part = three_parts / "part-00002.parquet"
    info = hostile.schema_info(part)
    info["episode_fields"] = []
    hostile.rewrite_parquet(part, info=info)
    assert_refused(three_parts, MetadataError, "part-00002.parquet", "episode_fields",
                   "[]; part-00000.parquet has ['env_seed']")


def test_duplicate_episode_fields_are_refused(tmp_path: Path) -> None:
    mcap = hostile.mcap_record(tmp_path / "x.mcap", episode_meta_fields='["seed", "seed"]')
    assert_refused(mcap, MetadataError, "geodt.dataset.episode_meta_fields",
                   "lists 'seed' twice")
    parquet = tmp_path / "x.parquet"
    io.write(parquet, synthetic())
    info = hostile.schema_info(parquet)
    info["episode_fields"] = ["env_seed", "env_seed"]
    hostile.rewrite_parquet(parquet, info=info)
    assert_refused(parquet, MetadataError, "episode_fields", "lists 'env_seed' twice")


@pytest.mark.parametrize("change, key, reason", [
    ({"max_episode_steps": -1}, "metadata.max_episode_steps", "-1; expected a time limit >= 1"),
    ({"max_episode_steps": 0}, "metadata.max_episode_steps", "0; expected a time limit >= 1"),
    ({"action_low": float("nan")}, "metadata.action_low", "nan; expected a finite number"),
    ({"action_high": float("inf")}, "metadata.action_high", "inf; expected a finite number"),
    ({"action_low": 2.0, "action_high": 1.0}, "metadata.action_low",
     "2.0 is above action_high 1.0"),
    ({"obs_dim": -3}, "metadata.obs_dim", "-3; expected >= 0"),
], ids=["steps-negative", "steps-zero", "low-nan", "high-inf", "low-above-high", "dim-negative"])
def test_metadata_values_that_cannot_be_right_are_refused(tmp_path: Path, change: dict,
                                                          key: str, reason: str) -> None:
    meta = {**DatasetMeta(obs_dim=3, act_dim=2).to_dict(), **change}
    path = hostile.write_dsrl(tmp_path / "x.hdf5", hostile.dsrl_columns(),
                              meta=json.dumps(meta))
    assert_refused(path, MetadataError, key, reason)


# --- 11. duplicate YAML keys -------------------------------------------------------------------


@pytest.fixture
def manifest(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setenv("GEODT_DATA", str(tmp_path))
    data = tmp_path / "x.hdf5"
    io.write(data, synthetic())
    path = tmp_path / "m.yaml"
    upsert_entry(path, entry_for_file(data, "x"))
    return path


def test_a_key_given_twice_is_refused_naming_it_and_its_lines(manifest: Path) -> None:
    lines = manifest.read_text().splitlines(keepends=True)
    at = next(i for i, line in enumerate(lines) if line.strip().startswith("kappa:"))
    manifest.write_text("".join([*lines[:at + 1], "    kappa: 1.0\n", *lines[at + 1:]]))
    with pytest.raises(ManifestError) as caught:
        load_manifest(manifest)
    assert str(caught.value) == (f"{manifest}: kappa: line {at + 2}: key given twice in one "
                                 f"mapping (first on line {at + 1}); keep one")
    one_error_line(invoke("dataset", "stats", "--manifest", manifest), str(manifest), "kappa",
                   f"line {at + 2}", f"first on line {at + 1}")


def test_a_top_level_key_given_twice_is_refused(manifest: Path) -> None:
    manifest.write_text(manifest.read_text() + "version: 1\n")
    with pytest.raises(ManifestError, match="version: line .*: key given twice .*first on "
                                            "line 1"):
        load_manifest(manifest)


# --- 13. stats --ddof and JSON -----------------------------------------------------------------


def test_ddof_must_be_usable(tmp_path: Path) -> None:
    path = tmp_path / "x.hdf5"
    io.write(path, synthetic((10, 6, 8)))
    one_error_line(invoke("dataset", "stats", path, "--ddof", "-1"), "--ddof: -1; expected 0")
    one_error_line(invoke("dataset", "stats", path, "--ddof", "3"), str(path), "ddof",
                   "3 needs more than 3 trajectories; Ball Run has 3")
    with pytest.raises(OptionError, match="-1; expected 0"):
        compute_stats([path], ddof=-1)
    [row] = compute_stats([path], ddof=2)
    assert np.isfinite(row.reward_std)


def test_stats_json_writes_null_for_undefined_values(tmp_path: Path) -> None:
    data = synthetic((10, 6))
    data.columns["costs"][:] = 2.0  # every trajectory costs more than kappa (10)
    path = tmp_path / "x.hdf5"
    io.write(path, data)
    rows = compute_stats([path])
    assert np.isnan(rows[0].best_safe_reward)

    def refuse(constant: str) -> None:
        raise AssertionError(f"{constant} is not JSON")

    [parsed] = json.loads(render(rows, "json"), parse_constant=refuse)
    assert parsed["best_safe_reward"] is None and parsed["safe_share"] == 0.0
    result = invoke("dataset", "stats", path, "--format", "json")
    assert result.exit_code == 0
    assert json.loads(result.stdout, parse_constant=refuse)[0]["best_safe_reward"] is None


# --- DSRL flags on disk ------------------------------------------------------------------------


def test_dsrl_flags_from_an_independent_writer_keep_their_meaning(tmp_path: Path) -> None:
    """A file written with h5py alone, as DSRL's tools write it: the first episode is cut by
    the time limit at step 9, the second dies at step 15. The reader must give the timeout as a
    timeout and the terminal as a terminal, and the sampler must bootstrap after the first but
    not after the second."""
    columns = hostile.dsrl_columns((10, 6))
    columns["timeouts"][:] = False
    columns["timeouts"][9] = True
    columns["terminals"][15] = True
    path = hostile.write_dsrl(tmp_path / "SafetyBallRun-v0-0-2.hdf5", columns)
    with h5py.File(path) as handle:
        assert sorted(handle) == sorted(hostile.DSRL_KEYS)
        assert np.flatnonzero(handle["timeouts"][:]).tolist() == [9]
        assert np.flatnonzero(handle["terminals"][:]).tolist() == [15]
    data = io.read(path)
    assert np.flatnonzero(data.columns["timeouts"]).tolist() == [9]
    assert np.flatnonzero(data.columns["terminals"]).tolist() == [15]
    assert data.ends.tolist() == [10, 16]
    table = EpisodeTable.from_trajectories(data)
    batch = sample_windows(table, 400, 1, np.random.default_rng(0))
    steps = table.starts[batch.episodes] + batch.timesteps[:, -1]
    assert set(steps.tolist()) == set(range(16))
    valid = dict(zip(steps.tolist(), batch.next_valid[:, -1].tolist(), strict=True))
    assert valid[9] is True and valid[15] is False
    assert all(valid[s] for s in range(15))
    at_timeout = np.flatnonzero(steps == 9)[0]
    assert np.array_equal(batch.next_states[at_timeout, -1], columns["next_observations"][9])
