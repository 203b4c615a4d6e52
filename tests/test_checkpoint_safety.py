"""Checkpoints hold tensors and plain values only and are read with `weights_only=True`: a pickle
that would run code is refused without running it (eval --checkpoint, train --resume, collect
--resume), a checkpoint of the earlier numpy-array format is refused naming it, and what the
trainer and the collector save still reads back exactly."""

from __future__ import annotations

import pickle
import random
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

import geodt.collect.job as job
from geodt.cli import app
from geodt.collect.random_policy import record_random_episodes
from geodt.dataset import io
from geodt.train.checkpoint import check_plain, load_plain, read_checkpoint, save_checkpoint
from geodt.train.seeding import restore_rng_state, rng_state
from geodt.train.trainer import train_with_overrides
from tests.conftest import cli_error, make_manifest, one_error_line, tiny_sections

CAR_RUN = "SafetyCarRun-v0"
REFUSED = "refused without being unpickled"


class Payload:
    """Unpickled, it writes `marker`: what a hostile checkpoint would do instead."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self) -> tuple:
        return exec, (f"open({str(self.marker)!r}, 'w').write('ran')",)


def hostile(path: Path, marker: Path, form: str = "torch") -> Path:
    """A checkpoint file whose 'model' is a `Payload`: torch's zip format or a bare pickle."""
    state = {"model": Payload(marker), "config": {}, "step": 0}
    if form == "torch":
        torch.save(state, path)
    else:
        path.write_bytes(pickle.dumps(state, protocol=int(form)))
    return path


@pytest.fixture(scope="module")
def tiny_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """(manifest, run folder) of a 4-step GeoDT run on two CarRun episodes."""
    folder = tmp_path_factory.mktemp("safety")
    data = folder / f"{CAR_RUN}.hdf5"
    io.write(data, record_random_episodes(CAR_RUN, 2, seed=4))
    manifest = make_manifest(folder, {CAR_RUN: data}, **tiny_sections(
        steps=4, checkpoint_every=2, eval_every=2, log_every=2))
    train_with_overrides(manifest, [], out=folder / "run")
    return manifest, folder / "run"


def test_the_payload_runs_when_unpickled_plainly(tmp_path: Path) -> None:
    """The control: the crafted file is live, so the refusals below are what stop it."""
    marker = tmp_path / "ran"
    torch.load(hostile(tmp_path / "x.pt", marker), weights_only=False)
    assert marker.read_text() == "ran"


@pytest.mark.parametrize("form, fragment", [
    ("torch", f"its pickle names exec; a checkpoint may hold only tensors and plain values, so "
              f"it is {REFUSED}"),
    ("2", f"its pickle names exec; a checkpoint may hold only tensors and plain values, so it "
          f"is {REFUSED}"),
    ("4", "not a readable checkpoint (UnpicklingError: Unsupported operand"),
])
def test_eval_checkpoint_refuses_a_pickle_that_runs_code(tiny_run: tuple[Path, Path],
                                                          tmp_path: Path, form: str,
                                                          fragment: str) -> None:
    marker = tmp_path / "ran"
    evil = hostile(tmp_path / "evil.pt", marker, form)
    cli_error(["eval", tiny_run[1], "--checkpoint", evil, "--episodes", "1", "--seed", "0",
               "--out", tmp_path / "e"], str(evil), fragment)
    assert not marker.exists() and not (tmp_path / "e").exists()


def test_train_resume_refuses_a_pickle_that_runs_code(tiny_run: tuple[Path, Path],
                                                       tmp_path: Path) -> None:
    manifest, source = tiny_run
    run = Path(shutil.copytree(source, tmp_path / "run"))
    marker = tmp_path / "ran"
    hostile(run / "last.pt", marker)
    before = sorted(p.name for p in run.iterdir())
    cli_error(["train", "--manifest", manifest, "--out", run, "--resume", "--set",
               "train.steps=6"], str(run / "last.pt"), "its pickle names exec", REFUSED)
    assert not marker.exists()
    assert sorted(p.name for p in run.iterdir()) == before


def old_format(path: Path, target: Path) -> Path:
    """`path` re-saved as an earlier geodt wrote it: NumPy's global state as its tuple, which
    holds an array (the reason such files need a full unpickler)."""
    state = torch.load(path, weights_only=False)
    state["rng"]["numpy"] = np.random.get_state()
    torch.save(state, target)
    return target


def test_a_checkpoint_of_the_earlier_format_is_refused_naming_numpy(tiny_run: tuple[Path, Path],
                                                                     tmp_path: Path) -> None:
    manifest, source = tiny_run
    run = Path(shutil.copytree(source, tmp_path / "run"))
    old_format(source / "last.pt", run / "last.pt")
    cli_error(["train", "--manifest", manifest, "--out", run, "--resume"], str(run / "last.pt"),
              "its pickle names numpy.", "One written by an earlier geodt holds numpy arrays "
              "this way: train the run again")


def test_checkpoints_read_back_with_weights_only(tiny_run: tuple[Path, Path]) -> None:
    for name in ("last.pt", "best.pt"):
        state = torch.load(tiny_run[1] / name, weights_only=True)
        check_plain(state)
        numpy_state = state["rng"]["numpy"]
        assert numpy_state["bit_generator"] == "MT19937"
        assert len(numpy_state["state"]["key"]) == 624
        assert all(type(v) is int for v in numpy_state["state"]["key"])
    assert read_checkpoint(tiny_run[1] / "last.pt")["step"] == 4


@pytest.mark.parametrize("value, where, kind", [
    ({"a": {"b": np.float64(1.0)}}, "checkpoint.a.b", "numpy.float64"),
    ({"rng": [np.zeros(3)]}, "checkpoint.rng[0]", "numpy.ndarray"),
    ({"seen": {1, 2}}, "checkpoint.seen", "builtins.set"),
    ({"path": Path("x")}, "checkpoint.path", "pathlib.PosixPath"),
])
def test_save_refuses_what_weights_only_cannot_read(tmp_path: Path, value: dict, where: str,
                                                    kind: str) -> None:
    with pytest.raises(TypeError, match=f"^{re.escape(where)}: a {kind}; a checkpoint holds only"):
        save_checkpoint(value, tmp_path / "x.pt")
    assert list(tmp_path.iterdir()) == []


def test_rng_states_round_trip_exactly_through_a_plain_checkpoint(tmp_path: Path) -> None:
    sampler = np.random.default_rng(3)
    np.random.normal()  # an odd count of normal draws leaves a cached gaussian in the state
    state = rng_state(sampler)
    torch.save(state, tmp_path / "rng.pt")

    def draws() -> tuple:
        return (random.random(), np.random.normal(size=3).tolist(), np.random.randint(9, size=3)
                .tolist(), torch.rand(3).tolist(), sampler.random(3).tolist())

    expected = draws()
    restore_rng_state(load_plain(tmp_path / "rng.pt"), sampler)
    assert draws() == expected


# --- the collector -----------------------------------------------------------------------------


def tiny_spec(tmp_path: Path, name: str = "run", steps: int = 512) -> job.JobSpec:
    return job.JobSpec(run_id=name, env_id="SafetyBallRun-v0", seed=0, total_steps=steps,
                       run_dir=str(tmp_path / name), threshold=5.0, n_envs=2,
                       ppo=job.PPOSettings(n_steps=128, batch_size=128, n_epochs=1))


def test_a_job_checkpoint_restores_exactly(tmp_path: Path) -> None:
    """Save, restore into a fresh model, save again: the two files hold the same values."""
    spec = tiny_spec(tmp_path)
    job.run_job(spec)
    first = Path(spec.run_dir) / "checkpoint.pt"
    saved = job.load_checkpoint(first)
    model, envs = job.build_model(spec)
    store = job.ShardStore(Path(spec.run_dir) / "shards")
    assert job._restore(model, envs, store, first) == saved["attempt"] + 1
    job._save(model, envs, store, tmp_path / "again.pt", saved["attempt"])
    again = job.load_checkpoint(tmp_path / "again.pt")
    assert_same(saved, again)


def assert_same(a: object, b: object, where: str = "") -> None:
    """Equal plain values and bit-equal tensors, recursively."""
    assert type(a) is type(b), where
    if isinstance(a, dict):
        assert a.keys() == b.keys(), where
        for key in a:
            assert_same(a[key], b[key], f"{where}.{key}")
    elif isinstance(a, list | tuple):
        assert len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_same(x, y, f"{where}[{i}]")
    elif isinstance(a, torch.Tensor):
        assert torch.equal(a, b), where
    else:
        assert a == b, where


def test_job_checkpoints_that_need_unpickling_are_refused(tmp_path: Path) -> None:
    spec = tiny_spec(tmp_path, steps=256 * 2)
    job.run_job(spec)
    path = Path(spec.run_dir) / "checkpoint.pt"
    with pytest.raises(job.RunFolderError,
                       match="its pickle names numpy.*remove the run's folder to start it again"):
        job.load_checkpoint(old_format(path, tmp_path / "old.pt"))
    marker = tmp_path / "ran"
    with pytest.raises(job.RunFolderError, match=f"its pickle names exec.*{REFUSED}"):
        job.load_checkpoint(hostile(tmp_path / "evil.pt", marker))
    assert not marker.exists()


def test_collect_resume_refuses_a_pickle_that_runs_code(tmp_path: Path) -> None:
    out = tmp_path / "sweep"
    folder = out / "runs" / "limit-5-seed-0"
    folder.mkdir(parents=True)
    marker = tmp_path / "ran"
    hostile(folder / "checkpoint.pt", marker)
    result = CliRunner().invoke(app, [
        "collect", "--robot", "ball", "--task", "run", "--thresholds", "5", "--steps", "256",
        "--envs", "1", "--n-steps", "128", "--out", str(out), "--manifest", str(out / "m.yaml"),
        "--jobs", "1", "--resume"])
    one_error_line(result, str(folder / "checkpoint.pt"), "its pickle names exec", REFUSED)
    assert not marker.exists() and not (out / "m.yaml").exists()
