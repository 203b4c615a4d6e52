"""Paths read from files stay inside their root, and errors never echo a file's content.

A checkpoint names its manifest, and a manifest its datasets, by paths that a hostile file can
point anywhere: at a secret, through `../`, or through a symlink. Each test plants a secret
outside the root and checks that the command refuses with one line (exit 2) that names the
file and the key, and that the secret never appears in what it prints.
"""

from __future__ import annotations

import hashlib
import shutil
from pathlib import Path

import pytest
import torch
import yaml
from typer.testing import CliRunner

from geodt.cli import app
from geodt.collect.random_policy import record_random_episodes
from geodt.dataset import io
from geodt.dataset.errors import ManifestError
from geodt.dataset.manifest import entry_for_file, load_manifest, upsert_entry
from geodt.train.trainer import train_with_overrides
from tests.conftest import make_manifest, one_error_line, tiny_sections

CAR_RUN = "SafetyCarRun-v0"
SECRET = "PLANTED-SECRET-7f3a"
# A line as /etc/shadow holds it: YAML reads it as a key, which the manifest check names.
SHADOW = f"root:$6${SECRET}:19000:0:99999:7:::\n"
# A value that the manifest check would quote, were the file read as a manifest.
VALUE = f"version: {SECRET}\n"
runner = CliRunner()


def refused(args: list[object], *fragments: str) -> str:
    """Run `geodt ARGS`: one error line with every fragment, exit 2, and no trace of SECRET in
    anything printed. Returns the error line."""
    result = runner.invoke(app, [str(a) for a in args])
    one_error_line(result, *fragments)
    assert SECRET not in result.output + result.stderr
    return result.stderr.strip()


def plant_secret(folder: Path, name: str = "secret.yaml", text: str = SHADOW) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / name).write_text(text)
    return folder / name


# --- 1. the manifest a checkpoint names --------------------------------------------------------


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A 2-step GeoDT run on two CarRun episodes; its data and manifest in `data/`."""
    data = tmp_path_factory.mktemp("hostile-paths") / "data"
    data.mkdir()
    file = data / f"{CAR_RUN}.hdf5"
    io.write(file, record_random_episodes(CAR_RUN, 2, seed=5))
    manifest = make_manifest(data, {CAR_RUN: file}, **tiny_sections(
        steps=2, checkpoint_every=2, eval_every=2, log_every=2))
    train_with_overrides(manifest, [], out=data.parent / "run")
    return data.parent / "run"


def tampered(run: Path, folder: Path, manifest: Path) -> Path:
    """A copy of `run` whose checkpoints name `manifest`."""
    shutil.copytree(run, folder)
    for name in ("best.pt", "last.pt"):
        state = torch.load(folder / name, weights_only=True)
        state["manifest"] = str(manifest)
        torch.save(state, folder / name)
    return folder


@pytest.mark.parametrize("command", [["eval", "--episodes", "1"], ["probe", "--windows", "4"]])
def test_a_checkpoint_naming_a_secret_file_is_refused_unread(trained: Path, tmp_path: Path,
                                                             command: list[str]) -> None:
    secret = plant_secret(tmp_path / "private", text=VALUE)
    run = tampered(trained, tmp_path / "run", secret)
    refused([command[0], run, *command[1:]], str(run), "manifest",
            "is not known as the manifest this run trained on", "secret.splits.json",
            "pass --manifest")


def test_a_symlink_to_a_secret_with_a_split_file_beside_it_is_refused(trained: Path,
                                                                      tmp_path: Path) -> None:
    """The split file must lie beside the real file: one planted beside the link does not
    count."""
    secret = plant_secret(tmp_path / "private", text=VALUE)
    link = tmp_path / "mine" / "car.yaml"
    link.parent.mkdir()
    link.symlink_to(secret)
    shutil.copy(trained.parent / "data" / "car.splits.json", link.with_name("car.splits.json"))
    run = tampered(trained, tmp_path / "run", link)
    refused(["eval", run, "--episodes", "1"], "manifest", "symlinks followed", "pass --manifest")


def test_a_split_file_of_other_data_does_not_vouch_for_a_manifest(trained: Path,
                                                                  tmp_path: Path) -> None:
    secret = plant_secret(tmp_path / "private", text=VALUE)
    secret.with_name("secret.splits.json").write_text('{"version": 1, "splits": {}}')
    run = tampered(trained, tmp_path / "run", secret)
    refused(["probe", run, "--windows", "4"], "manifest", "holds no split of carrun-v0")


# --- 2. YAML that is not ours: one line, naming the file, quoting nothing ----------------------


@pytest.mark.parametrize("character", ["\x00", "\x07", "\ufffe"], ids=["NUL", "BEL", "U+FFFE"])
def test_a_character_yaml_refuses_is_one_line_in_every_yaml_file(tmp_path: Path,
                                                                 character: str) -> None:
    text = f"version: 1\nname: {SECRET}{character}\n"
    manifest = plant_secret(tmp_path, "m.yaml", text)
    code = f"U+{ord(character):04X}"
    refused(["dataset", "stats", "--manifest", manifest], str(manifest),
            f"line 2: character {code} is not allowed in YAML")
    study = plant_secret(tmp_path, "s.yaml", text)
    refused(["study", "run", study, "--dry-run"], str(study), code)
    refused(["train", "--manifest", manifest], str(manifest), code)


@pytest.mark.parametrize("text, problem", [
    (f"version: 1\nname: *{SECRET}\n", "line 2, column 7: found undefined alias"),
    (f"version: 1\nname: !{SECRET} x\n", "could not determine a constructor for the tag"),
    (f"version: 1\nname: !{SECRET}!x y\n", "found undefined tag handle"),
    (f"version: 1\nname: '{SECRET}\n", "line 3, column 1: found unexpected end of stream"),
], ids=["alias", "tag", "tag-handle", "unclosed-quote"])
def test_yaml_syntax_errors_quote_no_text_of_the_file(tmp_path: Path, text: str,
                                                      problem: str) -> None:
    manifest = plant_secret(tmp_path, "m.yaml", text)
    refused(["dataset", "stats", "--manifest", manifest], str(manifest), "not valid YAML",
            problem)


def test_a_file_that_is_no_manifest_is_not_repeated(tmp_path: Path) -> None:
    """A shadow line reads as a YAML key; a key that is not a name is refused unquoted."""
    manifest = plant_secret(tmp_path, "m.yaml")
    refused(["dataset", "stats", "--manifest", manifest], str(manifest),
            "a key that is not a name", "not a manifest?")
    one_error_line(runner.invoke(app, ["dataset", "stats", "--manifest", str(plant_secret(
        tmp_path, "n.yaml", "version: 1\ncolour: red\n"))]), "colour: unknown key")


# --- 3. dataset paths of a manifest -------------------------------------------------------------


@pytest.fixture
def root(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A data root holding one registered dataset (manifest `m.yaml` beside it), and a secret
    HDF5 file outside the root."""
    data = tmp_path / "data"
    data.mkdir()
    monkeypatch.setenv("GEODT_DATA", str(data))
    io.write(data / "x.hdf5", record_random_episodes("SafetyBallRun-v0", 1, seed=1))
    upsert_entry(data / "m.yaml", entry_for_file(data / "x.hdf5", "x"))
    shutil.copy(data / "x.hdf5", plant_secret(tmp_path / "private", "secret.hdf5"))
    return data


def point_at(root: Path, path: str, **changes: object) -> Path:
    """`m.yaml` with its entry's path replaced (and `changes` made to the entry)."""
    manifest = root / "m.yaml"
    raw = yaml.safe_load(manifest.read_text())
    raw["datasets"][0].update(path=path, **changes)
    manifest.write_text(yaml.safe_dump(raw))
    return manifest


@pytest.mark.parametrize("kind", ["absolute", "dot-dot", "symlink"])
def test_a_dataset_path_that_leaves_the_data_root_is_refused(root: Path, kind: str) -> None:
    secret = root.parent / "private" / "secret.hdf5"
    (root / "link.hdf5").symlink_to(secret)
    path = {"absolute": str(secret), "dot-dot": "../private/secret.hdf5",
            "symlink": "link.hdf5"}[kind]
    digest = hashlib.sha256(secret.read_bytes()).hexdigest()
    manifest = point_at(root, path, file_sha256="0" * 64)
    result = runner.invoke(app, ["dataset", "stats", "--manifest", str(manifest)])
    assert digest not in result.output + result.stderr  # the file outside is never hashed
    one_error_line(result, str(manifest), "x.path", repr(path),
                   f"leads out of the data root {root}", "expected a path inside it")
    with pytest.raises(ManifestError, match="x.path: .* leads out of the data root"):
        load_manifest(manifest, verify=False)


def test_an_absolute_path_inside_the_data_root_loads(root: Path) -> None:
    manifest = point_at(root, str(root / "x.hdf5"))
    assert load_manifest(manifest).entry("x").resolved_path() == root / "x.hdf5"


def test_a_wrong_byte_hash_inside_the_data_root_names_the_actual_one(root: Path) -> None:
    digest = hashlib.sha256((root / "x.hdf5").read_bytes()).hexdigest()
    manifest = point_at(root, "x.hdf5", file_sha256="0" * 64)
    one_error_line(runner.invoke(app, ["dataset", "stats", "--manifest", str(manifest)]),
                   "x.file_sha256", f"sha256 {digest}")


def test_register_refuses_a_file_outside_the_data_root(root: Path) -> None:
    secret = root.parent / "private" / "secret.hdf5"
    refused(["dataset", "register", secret, "--manifest", root / "m.yaml"], str(secret),
            f"outside the data root {root}", "GEODT_DATA")
    assert "secret" not in (root / "m.yaml").read_text()
