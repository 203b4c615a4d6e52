"""Manifests: entries from files, data root resolution, and refusals that say which field."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from geodt.cli import app
from geodt.dataset.errors import HashMismatchError, ManifestError, ShapeError
from geodt.dataset.manifest import (
    entry_for_file,
    load_manifest,
    parse_manifest,
    read_manifest_text,
    upsert_entry,
)
from geodt.dataset.model import Trajectories
from tests.conftest import cli_error, write_raw_hdf5


@pytest.fixture
def manifest_path(tmp_path: Path, ball_file: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setenv("GEODT_DATA", str(tmp_path))
    path = tmp_path / "m.yaml"
    upsert_entry(path, entry_for_file(ball_file, "ball-run"))
    return path


def edit(path: Path, change) -> None:
    raw = yaml.safe_load(path.read_text())
    change(raw)
    path.write_text(yaml.safe_dump(raw))


def test_entry_records_counts_hash_and_normalizers(manifest_path: Path,
                                                   ball_run: Trajectories) -> None:
    entry = load_manifest(manifest_path).entry("ball-run")
    returns = ball_run.episode_sums("rewards")
    assert entry.path == "ball-run.hdf5"  # relative to the data root
    assert (entry.env_id, entry.robot, entry.task) == ("SafetyBallRun-v0", "ball", "run")
    assert (entry.episodes, entry.transitions, entry.obs_dim, entry.act_dim) == (3, 300, 7, 2)
    assert entry.kappa == 10.0
    assert np.allclose(entry.reward_range, [returns.min(), returns.max()])
    assert len(entry.content_hash) == 64


def test_gather_kappa_is_one(tmp_path: Path, ball_file: Path) -> None:
    from geodt.dataset import io
    from geodt.dataset.model import with_meta

    data = with_meta(io.read(ball_file), env_id="SafetyBallGather-v0", task="gather")
    path = tmp_path / "g.parquet"
    io.write(path, data)
    assert entry_for_file(path).kappa == 1.0


@pytest.mark.parametrize("change,key", [
    (lambda m: m["datasets"][0].update(colour="red"), "colour"),
    (lambda m: m["datasets"][0].update(episodes="three"), "episodes"),
    (lambda m: m["datasets"][0].pop("content_hash"), "content_hash"),
    (lambda m: m["datasets"][0].update(reward_range=[5, 1]), "reward_range"),
    (lambda m: m.update(extras=1), "extras"),
    (lambda m: m["datasets"].append(dict(m["datasets"][0])), "ball-run"),
    (lambda m: m["datasets"][0].update(kappa=float("nan")), "kappa"),
    (lambda m: m["datasets"][0].update(kappa=-1), "kappa"),
    (lambda m: m["datasets"][0].update(kappa=float("inf")), "kappa"),
    (lambda m: m["datasets"][0].update(reward_range=[float("nan")] * 2), "reward_range"),
    (lambda m: m["datasets"][0].update(reward_range=[True, 2]), "reward_range"),
    (lambda m: m["datasets"][0].update(reward_range=[1]), "reward_range"),
    (lambda m: m["datasets"][0].update(reward_range=[0, float("inf")]), "reward_range"),
    (lambda m: m.update(version=True), "version"),
    (lambda m: m.update(version=1.0), "version"),
    (lambda m: m.update(version=2), "version"),
    (lambda m: m.update(version=0), "version"),
    (lambda m: m["datasets"][0].update(id=""), ".id"),
    (lambda m: m["datasets"][0].update(id="  "), ".id"),
    (lambda m: m["datasets"][0].update(episodes=0), "episodes"),
    (lambda m: m["datasets"][0].update(transitions=0), "transitions"),
    (lambda m: m["datasets"][0].update(transitions=2), "transitions"),  # fewer than episodes
    (lambda m: m["datasets"][0].update(obs_dim=0), "obs_dim"),
    (lambda m: m["datasets"][0].update(act_dim=-1), "act_dim"),
    (lambda m: m["datasets"][0].update(file_size=-1), "file_size"),
    (lambda m: m["datasets"][0].update(content_hash="z" * 64), "content_hash"),
    (lambda m: m["datasets"][0].update(content_hash="a" * 63), "content_hash"),
    (lambda m: m["datasets"][0].update(episodes=True), "episodes"),
    (lambda m: m["datasets"][0].update(file_sha256="A" * 64), "file_sha256"),
], ids=["unknown-key", "wrong-type", "missing-key", "bad-range", "unknown-top-level", "dup-id",
        "kappa-nan", "kappa-negative", "kappa-inf", "range-nan", "range-bool", "range-one",
        "range-inf", "version-bool", "version-float", "version-2", "version-0", "id-empty",
        "id-blank", "episodes-0", "transitions-0", "transitions-below-episodes", "obs-dim-0",
        "act-dim-negative", "file-size-negative", "hash-not-hex", "hash-63-digits",
        "episodes-bool", "sha256-upper-case"])
def test_malformed_entries_are_refused(manifest_path: Path, change, key: str) -> None:
    edit(manifest_path, change)
    with pytest.raises(ManifestError) as caught:
        load_manifest(manifest_path)
    assert key in str(caught.value) and str(manifest_path) in str(caught.value)


@pytest.mark.parametrize("change", [
    lambda m: m["datasets"][0].update(kappa=0),  # eq. 21 has a form for it: (C + 1) / 1
    lambda m: m["datasets"][0].update(reward_range=[3.0, 3.0]),  # one return: refused by eval
], ids=["kappa-0", "range-of-one-value"])
def test_values_at_their_bounds_are_accepted(manifest_path: Path, change) -> None:
    edit(manifest_path, change)
    raw = yaml.safe_load(manifest_path.read_text())["datasets"][0]
    entry = load_manifest(manifest_path).datasets[0]
    assert (entry.kappa, entry.reward_range) == (raw["kappa"], raw["reward_range"])


SECRET = "root:s3cret-hash:19000"  # a line of a file that is not a manifest


def secret_in(key: str, value: object) -> object:
    """`SECRET` where `key` wants another type: inside a list for a string key."""
    return [SECRET] if isinstance(value, str) else SECRET


@pytest.mark.parametrize("key", ["id", "env_id", "robot", "task", "path", "episodes",
                                 "transitions", "obs_dim", "act_dim", "kappa", "reward_range",
                                 "content_hash"])
def test_a_value_of_the_wrong_kind_is_described_not_repeated(manifest_path: Path,
                                                             key: str) -> None:
    edit(manifest_path, lambda m: m["datasets"][0].update({key: secret_in(key,
                                                                          m["datasets"][0][key])}))
    with pytest.raises(ManifestError) as caught:
        load_manifest(manifest_path)
    assert caught.value.key.endswith(f".{key}")
    assert "s3cret" not in str(caught.value)
    assert "a list (1 item)" in caught.value.reason or "a string (" in caught.value.reason


def test_reward_range_shows_numbers_and_describes_the_rest(manifest_path: Path) -> None:
    edit(manifest_path, lambda m: m["datasets"][0].update(reward_range=[5, SECRET]))
    with pytest.raises(ManifestError) as caught:
        load_manifest(manifest_path)
    assert "got [5, a string (22 characters)]" in caught.value.reason


def test_two_empty_ids_are_refused(tmp_path: Path) -> None:
    path = tmp_path / "m.yaml"
    path.write_text("datasets:\n"
                    "  - {id: '', env_id: SafetyBallRun-v0, robot: ball, task: run}\n"
                    "  - {id: '', env_id: SafetyBallRun-v0, robot: ball, task: run}\n")
    with pytest.raises(ManifestError, match=r"datasets\[0\] \(\)\.id: expected a non-empty id"):
        parse_manifest(path.read_text(), path)


def test_pending_entry_values_are_checked(tmp_path: Path) -> None:
    path = tmp_path / "m.yaml"
    path.write_text("datasets:\n  - {id: x, env_id: E, robot: ball, task: run, kappa: -1}\n")
    with pytest.raises(ManifestError, match=r"\(x\)\.kappa"):
        parse_manifest(path.read_text(), path)


def test_equal_reward_bounds_load(manifest_path: Path) -> None:
    # A one-episode dataset has r_min == r_max; evaluation, not loading, refuses to normalize.
    edit(manifest_path, lambda m: m["datasets"][0].update(reward_range=[5, 5]))
    assert load_manifest(manifest_path).entry("ball-run").reward_range == [5, 5]


def not_utf8(manifest_path: Path, where: str) -> int:
    """Plant a byte that is not UTF-8 in the manifest; return its offset."""
    text = manifest_path.read_bytes()
    if where == "comment":  # a Latin-1 e-acute in a comment
        planted = b"# caf\xe9\n" + text
        offset = planted.index(b"\xe9")
    else:  # a 0xff inside a value
        offset = text.index(b"SafetyBallRun") + 3
        planted = text[:offset] + b"\xff" + text[offset + 1:]
    manifest_path.write_bytes(planted)
    return offset


@pytest.mark.parametrize("where", ["comment", "value"])
def test_bytes_that_are_not_utf8_are_refused(manifest_path: Path, ball_file: Path,
                                              where: str) -> None:
    offset = not_utf8(manifest_path, where)
    with pytest.raises(ManifestError) as caught:
        load_manifest(manifest_path)
    message = str(caught.value)
    assert str(manifest_path) in message and f"offset {offset}" in message, message
    with pytest.raises(ManifestError, match=f"offset {offset}"):
        upsert_entry(manifest_path, entry_for_file(ball_file, "second"))


@pytest.mark.parametrize("command", ["stats", "split", "register"])
def test_cli_names_a_manifest_that_is_not_utf8(manifest_path: Path, ball_file: Path,
                                               command: str) -> None:
    offset = not_utf8(manifest_path, "value")
    extra = [ball_file] if command == "register" else []
    cli_error(["dataset", command, *extra, "--manifest", manifest_path], str(manifest_path),
              "not valid UTF-8", f"offset {offset}")


def test_train_names_a_manifest_that_is_not_utf8(manifest_path: Path) -> None:
    offset = not_utf8(manifest_path, "value")
    cli_error(["train", "--manifest", manifest_path], str(manifest_path), f"offset {offset}")


def empty_dataset(tmp_path: Path) -> Path:
    """A DSRL-layout HDF5 file with every column present and zero rows."""
    columns = {name: np.zeros((0, 3), np.float32) for name in ("observations",
                                                                "next_observations")}
    columns |= {"actions": np.zeros((0, 2), np.float32), "rewards": np.zeros(0, np.float32),
                "costs": np.zeros(0, np.float32), "terminals": np.zeros(0, bool),
                "timeouts": np.zeros(0, bool)}
    return write_raw_hdf5(tmp_path / "empty.hdf5", columns)


def test_an_empty_dataset_gets_no_entry(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("GEODT_DATA", str(tmp_path))
    path = empty_dataset(tmp_path)
    with pytest.raises(ShapeError) as caught:
        entry_for_file(path)
    assert str(path) in str(caught.value) and "episodes" in str(caught.value)
    manifest = tmp_path / "m.yaml"
    cli_error(["dataset", "register", path, "--manifest", manifest], str(path), "episodes")
    assert not manifest.exists()


@pytest.mark.parametrize("options,key", [({"kappa": -1}, "kappa"),
                                         ({"reward_range": (5, 1)}, "reward_range"),
                                         ({"reward_range": (0, float("nan"))}, "reward_range")])
def test_entry_for_file_refuses_values_no_load_accepts(ball_file: Path, options: dict,
                                                       key: str) -> None:
    with pytest.raises(ManifestError) as caught:
        entry_for_file(ball_file, "ball-run", **options)
    assert str(ball_file) in str(caught.value) and key in str(caught.value)


def test_malformed_yaml(tmp_path: Path) -> None:
    path = tmp_path / "bad.yaml"
    path.write_text("datasets: [unclosed\n")
    with pytest.raises(ManifestError, match="not valid YAML"):
        load_manifest(path)


def test_missing_file_is_refused(manifest_path: Path, ball_file: Path) -> None:
    ball_file.unlink()
    with pytest.raises(ManifestError, match="ball-run.path.*does not exist"):
        load_manifest(manifest_path)


def test_hash_mismatch_is_refused(manifest_path: Path) -> None:
    edit(manifest_path, lambda m: m["datasets"][0].update(content_hash="0" * 64))
    with pytest.raises(HashMismatchError, match="ball-run.content_hash"):
        load_manifest(manifest_path)
    assert load_manifest(manifest_path, verify=False).datasets[0].id == "ball-run"


@pytest.mark.parametrize("off_by", [1, -1])
def test_a_file_of_another_size_is_refused(manifest_path: Path, ball_file: Path,
                                           off_by: int) -> None:
    size = ball_file.stat().st_size
    edit(manifest_path, lambda m: m["datasets"][0].update(file_size=size + off_by))
    with pytest.raises(HashMismatchError, match=rf"ball-run.file_size: {size} bytes; manifest "
                                                rf".* records {size + off_by}$"):
        load_manifest(manifest_path)
    edit(manifest_path, lambda m: m["datasets"][0].update(file_size=size))
    assert load_manifest(manifest_path).datasets[0].file_size == size


def test_a_manifest_with_old_mac_line_endings_reads_as_lines(tmp_path: Path) -> None:
    path = tmp_path / "m.yaml"
    path.write_bytes(COMMENTED.replace("\n", "\r").encode())
    manifest = parse_manifest(read_manifest_text(path), path)
    assert manifest.sections == {"split": {"eval_fraction": 0.1}, "train": {"steps": 100}}
    assert [e.id for e in manifest.pending] == ["ball-reach", "ball-run"]


def test_data_root_from_environment(manifest_path: Path, tmp_path: Path,
                                    monkeypatch: pytest.MonkeyPatch) -> None:
    other = tmp_path / "elsewhere"
    other.mkdir()
    (tmp_path / "ball-run.hdf5").rename(other / "ball-run.hdf5")
    monkeypatch.setenv("GEODT_DATA", str(other))
    entry = load_manifest(manifest_path).entry("ball-run")
    assert entry.resolved_path() == other / "ball-run.hdf5"
    monkeypatch.delenv("GEODT_DATA")
    monkeypatch.chdir(tmp_path)
    (tmp_path / "data").mkdir()
    (other / "ball-run.hdf5").rename(tmp_path / "data" / "ball-run.hdf5")
    assert load_manifest(manifest_path).entry("ball-run").resolved_path() == \
        Path("data/ball-run.hdf5")


def test_upsert_replaces_same_id(manifest_path: Path, ball_file: Path) -> None:
    upsert_entry(manifest_path, entry_for_file(ball_file, "ball-run", kappa=5))
    upsert_entry(manifest_path, entry_for_file(ball_file, "second"))
    manifest = load_manifest(manifest_path)
    assert [e.id for e in manifest.datasets] == ["ball-run", "second"]
    assert manifest.entry("ball-run").kappa == 5.0


COMMENTED = """\
# Training manifest: a header comment that says how to get the data.
version: 1
split:
  eval_fraction: 0.1   # App. C.3
datasets:
  - id: ball-reach     # collected later
    env_id: SafetyBallReach-v0
    robot: ball
    task: reach
  - id: ball-run
    env_id: SafetyBallRun-v0
    robot: ball
    task: run

# the training settings
train:
  steps: 100   # short
"""


def test_upsert_keeps_comments_outside_the_datasets_block(tmp_path: Path, ball_file: Path,
                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("GEODT_DATA", str(tmp_path))
    path = tmp_path / "m.yaml"
    path.write_text(COMMENTED)
    upsert_entry(path, entry_for_file(ball_file, "ball-run"))
    text = path.read_text()
    for kept in ("# Training manifest: a header comment", "eval_fraction: 0.1   # App. C.3",
                 "\n# the training settings\ntrain:\n  steps: 100   # short\n"):
        assert kept in text
    manifest = parse_manifest(text, path)  # load_manifest refuses the pending entry
    assert [e.id for e in manifest.datasets] == ["ball-run"]
    assert [e.id for e in manifest.pending] == ["ball-reach"]
    # the produced dataset keeps the place of its pending entry: the task order is the file's
    assert [e.id for e in manifest.ordered_entries()] == ["ball-reach", "ball-run"]
    assert text.index("id: ball-reach") < text.index("id: ball-run")
    assert manifest.sections == {"split": {"eval_fraction": 0.1}, "train": {"steps": 100}}
    # Windows line endings stay
    path.write_bytes(COMMENTED.replace("\n", "\r\n").encode())
    upsert_entry(path, entry_for_file(ball_file, "ball-run"))
    raw = path.read_bytes()
    assert b"eval_fraction: 0.1   # App. C.3\r\n" in raw
    assert raw.count(b"\n") == raw.count(b"\r\n")
    # a datasets list in flow style is edited too, its comment kept
    path.write_text("# kept\ndatasets: []\n")
    upsert_entry(path, entry_for_file(ball_file, "ball-run"))
    assert path.read_text().startswith("# kept\n")
    assert [e.id for e in load_manifest(path).datasets] == ["ball-run"]


def test_register_keeps_every_comment_and_the_order_of_keys(
        tmp_path: Path, ball_file: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Comments inside the datasets block, on entries kept and on the one replaced, stay; an
    entry's keys keep the order the user gave them; quoting and blank lines stay."""
    monkeypatch.setenv("GEODT_DATA", str(tmp_path))
    path = tmp_path / "m.yaml"
    path.write_text(COMMENTED)
    runner = CliRunner()
    result = runner.invoke(app, ["dataset", "register", str(ball_file), "--id", "ball-run",
                                 "--manifest", str(path)])
    assert result.exit_code == 0, result.output
    first = path.read_text()
    assert "  - id: ball-reach     # collected later\n" in first
    assert "\n\n# the training settings\ntrain:\n" in first
    # the pending entry became the dataset in its place, its keys in the order entries have
    ball_run = first[first.index("  - id: ball-run"):first.index("\n\n# the training")]
    assert [line.split(":")[0].strip() for line in ball_run.splitlines()] == [
        "- id", "path", "format", "env_id", "robot", "task", "content_hash", "episodes",
        "transitions", "obs_dim", "act_dim", "kappa", "reward_range"]
    # a hand edit (a comment on an entry, keys reordered, a quoted value) survives the next
    edited = first.replace("    format: hdf5\n", "    format: 'hdf5'   # the file's format\n")
    path.write_text(edited)
    result = runner.invoke(app, ["dataset", "register", str(ball_file), "--id", "second",
                                 "--manifest", str(path)])
    assert result.exit_code == 0, result.output
    second = path.read_text()
    assert second.startswith(edited[:edited.index("\n\n# the training")])
    assert "    format: 'hdf5'   # the file's format\n" in second
    assert second.index("id: second") < second.index("# the training settings")
    assert [e.id for e in parse_manifest(second, path).datasets] == ["ball-run", "second"]


def test_an_entry_that_loses_a_key_keeps_the_files_comments(
        tmp_path: Path, ball_file: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """Registering a file again without its old `source` removes that key in place: the rest of
    the file, comments included, stays as it was."""
    monkeypatch.setenv("GEODT_DATA", str(tmp_path))
    path = tmp_path / "m.yaml"
    path.write_text(COMMENTED)
    upsert_entry(path, entry_for_file(ball_file, "ball-run", source="by hand"))
    assert "source: by hand" in path.read_text()
    upsert_entry(path, entry_for_file(ball_file, "ball-run"))
    text = path.read_text()
    assert "source:" not in text
    for kept in ("# Training manifest: a header comment", "eval_fraction: 0.1   # App. C.3",
                 "  - id: ball-reach     # collected later\n", "\n# the training settings\n"):
        assert kept in text


# --- names that become paths ----------------------------------------------------------------------

PENDING = {"id": "ball-run", "env_id": "SafetyBallRun-v0", "robot": "ball", "task": "run"}
HOSTILE_NAMES = ["/abs/dir/important", "../../x", "..", ".hidden", "a/b", "a\\b", "a b", "",
                 "x" * 129, "-x", "é"]


def pending_manifest(folder: Path, **changes: str) -> Path:
    path = folder / "m.yaml"
    path.write_text(yaml.safe_dump({"datasets": [{**PENDING, **changes}]}))
    return path


@pytest.mark.parametrize("key", ["id", "robot", "task"])
@pytest.mark.parametrize("name", [n for n in HOSTILE_NAMES if n])
def test_an_id_robot_or_task_that_is_not_a_name_is_refused(tmp_path: Path, key: str,
                                                            name: str) -> None:
    path = pending_manifest(tmp_path, **{key: name})
    with pytest.raises(ManifestError) as caught:
        parse_manifest(path.read_text(), path)
    where = "datasets[0]" if key == "id" else "datasets[0] (ball-run)"
    assert caught.value.key == f"{where}.{key}"
    # The value is described, not repeated: a file that is not ours never reaches a message.
    assert f"a string ({len(name)} character" in caught.value.reason
    assert repr(name) not in str(caught.value) and "at most 128 characters" in caught.value.reason


def test_a_full_entry_with_a_path_as_id_is_refused_on_the_command_line(
        manifest_path: Path, tmp_path: Path) -> None:
    outside = tmp_path / "outside"
    outside.mkdir()
    edit(manifest_path, lambda raw: raw["datasets"][0].update(id=str(outside / "important")))
    cli_error(["dataset", "stats", "--manifest", manifest_path], str(manifest_path),
              "datasets[0].id", "a name is letters")
    assert list(outside.iterdir()) == []


@pytest.mark.parametrize("name", ["OfflineCarCircle-v0", "OfflineAntRun-v0", "ball-run",
                                  "car_2.b", "x" * 128])
def test_dsrl_and_collected_ids_are_names(tmp_path: Path, name: str) -> None:
    path = pending_manifest(tmp_path, id=name)
    assert parse_manifest(path.read_text(), path).pending[0].id == name


def test_every_shipped_manifest_follows_the_name_rule() -> None:
    repo = Path(__file__).resolve().parent.parent
    paths = sorted([*repo.glob("manifests/*.yaml"), *repo.glob("studies/manifests/*.yaml")])
    assert paths
    for path in paths:
        manifest = parse_manifest(path.read_text(), path)
        assert manifest.order, path


def test_entry_for_file_refuses_an_id_that_is_not_a_name(ball_file: Path) -> None:
    with pytest.raises(ManifestError, match="a name is letters"):
        entry_for_file(ball_file, "../escape")
