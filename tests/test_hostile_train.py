"""Sizes out of bounds and names too long for the file system: training, probing and the output
paths of train, eval, probe, report and convert are refused with one line naming the key or
option (exit 2), before any work."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import pytest
import yaml

from geodt.core.atomic import TEMPORARY_EXTRA, check_name_lengths
from geodt.core.errors import WriteError
from geodt.core.seeds import MAX_SEED
from geodt.dataset.errors import ManifestError
from geodt.evaluate import limits
from geodt.evaluate.probe import check_probe_options
from geodt.evaluate.runner import EvalInputError, check_run_options, parse_sweep
from geodt.train.config import MAX_BATCH_STEPS, SEED_LIMIT, resolve
from tests.conftest import cli_error

# (setting, the largest value accepted, the model it belongs to)
BOUNDS = [
    ("model.context", 1000, "geodt"), ("prompt.length", 1000, "geodt"),
    ("model.embed_dim", 4096, "geodt"), ("model.n_layers", 64, "geodt"),
    ("model.n_heads", 64, "geodt"), ("model.prototypes", 1024, "geodt"),
    ("model.hidden_dim", 4096, "geodt"), ("model.max_timestep", 1_000_000, "geodt"),
    ("model.hidden_dim", 4096, "bcql"), ("model.vae_hidden_dim", 4096, "cpq"),
    ("model.n_hidden", 64, "bc_all"), ("model.samples", 1024, "cpq"),
    ("train.steps", 10**9, "geodt"), ("train.batch_size", 65_536, "bc_all"),
    ("train.warmup_steps", 10**9, "geodt"), ("train.eval_every", 10**9, "geodt"),
    ("train.select_episodes", 1000, "geodt"), ("data.augment", 100, "geodt"),
    ("data.augment_degree", 20, "geodt"),
]
# A setting that needs another one to be accepted at its bound (heads must divide the width).
COMPANIONS = {"model.n_heads": ["model.embed_dim=128"]}
LONG = "x" * 300  # one name past every file system's 255 bytes


def refused(overrides: list[str], key: str) -> str:
    """Resolve the overrides; the reason of the ManifestError naming `key` they must raise."""
    with pytest.raises(ManifestError) as caught:
        resolve({}, overrides)
    assert caught.value.key == key, caught.value
    return caught.value.reason


@pytest.mark.parametrize(("key", "most", "model"), BOUNDS,
                         ids=[f"{k}-{m}" for k, _, m in BOUNDS])
def test_every_size_has_an_upper_bound(key: str, most: int, model: str) -> None:
    base = [f"model.name={model}", *COMPANIONS.get(key, [])]
    config = resolve({}, [*base, f"{key}={most}"])
    section, name = key.split(".")
    found = (config.model.settings[name] if section == "model"
             else getattr(getattr(config, section), name))
    assert found == most
    # data.augment is a float: "got 101.0"
    assert refused([*base, f"{key}={most + 1}"], key).startswith(
        f"expected <= {most}, got {most + 1}")


def test_a_context_of_a_hundred_million_is_refused_from_the_manifest_and_set() -> None:
    """The size that was killed for memory with no error line."""
    assert refused(["model.context=100000000"], "model.context") == \
        "expected <= 1000, got 100000000"
    with pytest.raises(ManifestError) as caught:
        resolve({"model": {"context": 100_000_000}}, [])
    assert caught.value.key == "model.context"


def test_the_steps_of_a_batch_are_bounded() -> None:
    """4173 windows of 1000 steps and a 5-step prompt: 4,193,865 steps, just under 2**22;
    one window more is over."""
    ok = resolve({}, ["model.context=1000", "prompt.length=5", "train.batch_size=4173"])
    assert ok.train.batch_size * 1005 <= MAX_BATCH_STEPS
    # exactly 2**22 steps (4096 windows of 1000 + 24) is still accepted
    resolve({}, ["model.context=1000", "prompt.length=24", "train.batch_size=4096"])
    assert MAX_BATCH_STEPS == 4096 * 1024
    reason = refused(["model.context=1000", "prompt.length=5", "train.batch_size=4174"],
                     "train.batch_size")
    assert reason == ("4174 windows of 1000 steps and a 5-step prompt are 4194870 steps a "
                      f"batch; expected <= {MAX_BATCH_STEPS}")


@pytest.mark.parametrize("key", ["train.seed", "split.seed"])
def test_seeds_lie_in_32_bits(key: str) -> None:
    assert getattr(resolve({}, [f"{key}={SEED_LIMIT - 1}"]), key.split(".")[0]).seed == \
        SEED_LIMIT - 1
    assert refused([f"{key}={SEED_LIMIT}"], key) == \
        f"expected a seed in [0, 2**32), got {SEED_LIMIT}"
    assert refused([f"{key}=100000000000000000000"], key).endswith("100000000000000000000")


def write_manifest(tmp_path: Path) -> Path:
    """A manifest with no datasets: the configuration is refused before any would be read."""
    path = tmp_path / "m.yaml"
    path.write_text(yaml.safe_dump({"version": 1, "datasets": []}))
    return path


@pytest.mark.parametrize(("item", "key"), [
    ("model.context=100000000", "model.context"),
    ("train.seed=100000000000000000000", "train.seed"),
    ("train.steps=100000000000000000000", "train.steps"),
    ("train.batch_size=1000000000", "train.batch_size"),
])
def test_train_prints_one_line_naming_the_key(tmp_path: Path, item: str, key: str) -> None:
    manifest = write_manifest(tmp_path)
    cli_error(["train", "--manifest", manifest, "--set", item, "--out", tmp_path / "run"],
              str(manifest), f"{key}: expected")
    assert not (tmp_path / "run").exists()


def test_probe_options_are_bounded() -> None:
    run = SimpleNamespace(context=1000, prompt=20)
    check_probe_options(4112, 0, run)  # 4112 x 1020 = 4,194,240 steps <= 2**22
    for windows, seed, option, reason in [
            (1, 0, "--windows", "expected 2 to 65536 windows per task, got 1"),
            (10**12, 0, "--windows", "got 1000000000000"),
            (4113, 0, "--windows", "4113 windows of 1000 steps and a 20-step prompt are "
                                   f"4195260 steps; expected <= {MAX_BATCH_STEPS}"),
            (512, -1, "--seed", "expected a seed in [0, 2**32), got -1"),
            (512, 2**32, "--seed", "got 4294967296")]:
        with pytest.raises(EvalInputError) as caught:
            check_probe_options(windows, seed, run)
        assert caught.value.key == option and caught.value.reason.endswith(reason), caught.value


@pytest.mark.parametrize("args", [["--windows", "1000000000000"], ["--seed", "-1"]])
def test_probe_refuses_its_options_before_reading_the_run(tmp_path: Path, args: list[str]) -> None:
    cli_error(["probe", tmp_path / "no-run", *args], args[0])


def test_name_lengths_follow_the_file_system(tmp_path: Path) -> None:
    check_name_lengths(tmp_path / ("x" * 255), written=False)
    check_name_lengths(tmp_path / ("x" * (255 - TEMPORARY_EXTRA)))
    for name, written, size, most in [("x" * 256, False, 256, 255),
                                      ("é" * 128, False, 256, 255),  # 128 characters
                                      ("x" * (256 - TEMPORARY_EXTRA), True, 238, 237)]:
        with pytest.raises(WriteError) as caught:
            check_name_lengths(tmp_path / name, "--out", written=written)
        assert caught.value.key == "--out"
        assert f"is {size} bytes; at most {most}" in caught.value.reason
    with pytest.raises(WriteError, match="DST: the name 'x.json' is 6 bytes; at most 2"):
        check_name_lengths(tmp_path / "x.json", "DST", suffix="y" * (253 - TEMPORARY_EXTRA))
    deep = tmp_path.joinpath(*["d" * 200] * 21)
    with pytest.raises(WriteError, match="the path is .* bytes; it must be shorter than 4096"):
        check_name_lengths(deep, "--out", written=False)


def test_a_written_path_leaves_room_for_its_temporary_name(tmp_path: Path) -> None:
    """The temporary sibling's longer name must fit in PATH_MAX too (4096 bytes here)."""
    def path_of(size: int) -> Path:  # a path of `size` bytes under tmp_path
        left = size - len(str(tmp_path)) - 1
        parts = [("d" * 199)] * (left // 200)
        rest = left - 200 * len(parts)
        return tmp_path.joinpath(*parts, "f" * rest) if rest else tmp_path.joinpath(*parts)

    fits = path_of(4095 - TEMPORARY_EXTRA)
    assert len(str(fits)) == 4095 - TEMPORARY_EXTRA
    check_name_lengths(fits)
    check_name_lengths(path_of(4095), written=False)
    with pytest.raises(WriteError, match=f"it must be shorter than {4096 - TEMPORARY_EXTRA} "):
        check_name_lengths(path_of(4096 - TEMPORARY_EXTRA))


def test_long_output_names_are_refused_with_one_line(tmp_path: Path) -> None:
    long = tmp_path / LONG
    cli_error(["train", "--manifest", write_manifest(tmp_path), "--out", long],
              "--out: the name 'xxxx", "is 300 bytes; at most 255")
    cli_error(["eval", tmp_path / "no-run", "--out", long], "--out:", "300 bytes")
    cli_error(["probe", tmp_path / "no-run", "--out", long / "eval"], "--out:", "300 bytes")
    cli_error(["report", tmp_path / "no-run", "--out", long], "--out:", "300 bytes")
    cli_error(["dataset", "convert", tmp_path / "a.hdf5", f"{long}.parquet"], "DST:",
              "308 bytes; at most 232 (255 less the 23 that its temporary or sidecar names add)")
    cli_error(["dataset", "convert", tmp_path / "a.hdf5", long / "a.hdf5"], "DST:", "300 bytes")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.yaml"]


@pytest.mark.parametrize(("seeds", "episodes", "envs", "workers", "option"), [
    (list(range(limits.MAX_EVAL_SEEDS + 1)), 20, 20, 0, "--seed"),
    ([MAX_SEED + 1], 20, 20, 0, "--seed"),
    ([0], limits.MAX_EPISODES + 1, 20, 0, "--episodes"),
    ([0], 20, limits.MAX_ENVS + 1, 0, "--envs"),
    ([0], 20, 20, limits.MAX_ENV_WORKERS + 1, "--env-workers"),
])
def test_eval_options_are_bounded(seeds: list[int], episodes: int, envs: int, workers: int,
                                  option: str) -> None:
    """Each `geodt eval` size one past its bound is refused naming the option; at the bound
    it passes."""
    with pytest.raises(EvalInputError, match=f"^{option}: "):
        check_run_options(seeds, episodes, envs, workers)
    check_run_options([0, MAX_SEED], limits.MAX_EPISODES, limits.MAX_ENVS,
                      limits.MAX_ENV_WORKERS)


def test_eval_sweep_points_are_bounded() -> None:
    assert len(parse_sweep(f"0:10:{limits.MAX_SWEEP_POINTS}")) == limits.MAX_SWEEP_POINTS
    with pytest.raises(EvalInputError, match="--sweep-costs.*expected at most"):
        parse_sweep(f"0:10:{limits.MAX_SWEEP_POINTS + 1}")


def test_eval_prints_one_line_for_a_seed_past_its_bound(tmp_path: Path) -> None:
    cli_error(["eval", tmp_path, "--seed", str(2**40)], "--seed", "expected seeds from 0 to")
