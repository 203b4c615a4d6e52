"""Shared test data: a few short episodes recorded from real Bullet envs, once per session.

Also the fixtures and helpers that several test modules use: tiny training runs on two Car
tasks, synthetic episodes that encode their flat step index, fake `geodt eval` results, a
local HTTP server (tests/http_server.py) and acting as an unprivileged user.
"""

from __future__ import annotations

import csv
import json
import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest
import yaml
from typer.testing import CliRunner

from geodt.cli import app
from geodt.collect.random_policy import record_random_episodes
from geodt.dataset import io
from geodt.dataset.manifest import entry_for_file, upsert_entry
from geodt.dataset.model import DatasetMeta, Trajectories
from geodt.dataset.root import data_root
from geodt.dataset.stats import mean_std
from geodt.evaluate.metrics import EPS, normalized_cost, normalized_reward
from tests.http_server import Served, local_server


@pytest.fixture(scope="session")
def ball_run() -> Trajectories:
    """Three complete BallRun episodes (100 steps each) from a seeded random policy."""
    return record_random_episodes("SafetyBallRun-v0", 3, seed=7)


@pytest.fixture(scope="session")
def car_circle() -> Trajectories:
    """Two complete CarCircle episodes (300 steps each) from a seeded random policy."""
    return record_random_episodes("SafetyCarCircle-v0", 2, seed=3)


@pytest.fixture
def ball_file(tmp_path: Path, ball_run: Trajectories) -> Path:
    """The BallRun episodes written as a DSRL-layout HDF5 file."""
    path = tmp_path / "ball-run.hdf5"
    io.write(path, ball_run)
    return path


def write_raw_hdf5(path: Path, columns: dict[str, np.ndarray], **attrs: str) -> Path:
    """Write arrays as they are (no checks, no casts): how tests make files with defects."""
    with h5py.File(path, "w") as handle:
        for name, values in columns.items():
            handle.create_dataset(name, data=values)
        for key, value in attrs.items():
            handle.attrs[key] = value
    return path


def copy_columns(data: Trajectories) -> dict[str, np.ndarray]:
    """Writable copies of a set's columns, for planting defects."""
    return {k: v.copy() for k, v in data.columns.items()}


def one_error_line(result, *fragments: str) -> None:
    """A CLI result that exited 2 with one `error:` line holding every fragment."""
    assert result.exit_code == 2, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), lines
    for fragment in fragments:
        assert fragment in lines[0], (fragment, lines[0])


def cli_error(args: list, *fragments: str) -> None:
    """Run `geodt ARGS` and check it with `one_error_line`."""
    one_error_line(CliRunner().invoke(app, [str(a) for a in args]), *fragments)


# --- training on two real Car tasks ---------------------------------------------------------------

# The tiny runs name the starting point their numeric bars were measured with, PyTorch's layer
# init and per-task state statistics (the defaults too), so a change of default leaves them as
# they are; the defaults have tests of their own (test_models.py, test_model_inputs.py,
# test_augment.py).
TINY_MODEL = {"embed_dim": 32, "n_layers": 1, "dropout": 0.0, "init": "pytorch"}
TINY_DATA = {"state_norm": "task"}


@pytest.fixture(scope="module")
def car_files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Two Car tasks with different state sizes (Run 7, Circle 8), 4 episodes each."""
    folder = tmp_path_factory.mktemp("car")
    files = {}
    for env_id in ("SafetyCarRun-v0", "SafetyCarCircle-v0"):
        path = folder / f"{env_id}.hdf5"
        io.write(path, record_random_episodes(env_id, 4, seed=1))
        files[env_id] = path
    return files


def make_manifest(folder: Path, files: dict[str, Path], **sections) -> Path:
    """`folder/car.yaml` registering `files` (env id -> file), with `sections` added; each path
    absolute (inside the tests' data root), so that a copy of the manifest elsewhere reads."""
    manifest = folder / "car.yaml"
    for env_id, path in files.items():
        upsert_entry(manifest, entry_for_file(path, env_id.removeprefix("Safety").lower()))
    raw = yaml.safe_load(manifest.read_text())
    for entry in raw["datasets"]:
        entry["path"] = str(data_root().resolve() / entry["path"])
    raw.update(sections)
    manifest.write_text(yaml.safe_dump(raw))
    return manifest


def tiny_sections(model: str = "geodt", steps: int = 40, **train) -> dict:
    """Manifest sections of a tiny, fast run of `model`; `train` overrides train settings."""
    return {"model": {"name": model, **TINY_MODEL},
            "train": {"steps": steps, "batch_size": 16, "log_every": 10, "eval_every": 20,
                      "checkpoint_every": 10, "warmup_steps": 5, "learning_rate": 1e-3,
                      **train},
            "prompt": {"length": 5}, "data": dict(TINY_DATA)}


def csv_rows(path: Path) -> list[dict[str, str]]:
    """The rows of a CSV log, each a dict by column name."""
    with path.open(newline="") as handle:
        return list(csv.DictReader(handle))


# --- synthetic episodes whose states encode their flat step index ---------------------------------

OBS, ACT = 3, 2
LENGTHS = (3, 25, 8)
# Episode 0 ends terminal, episode 1 in a timeout, episode 2 terminal.
FLAGS = ("terminal", "timeout", "terminal")


def make_data(lengths=LENGTHS, flags=FLAGS) -> Trajectories:
    """Observation i is (i+1) + (0, .25, .5): the flat index can be read back from any state.

    next_observations are the negated encoding, so the source of a next state is visible.
    Rewards are the step index within the episode, costs 1 on every third flat step.
    """
    n = sum(lengths)
    flat = np.arange(n)
    obs = (flat[:, None] + 1 + np.array([0.0, 0.25, 0.5])).astype(np.float32)
    terminals = np.zeros(n, dtype=bool)
    timeouts = np.zeros(n, dtype=bool)
    ends = np.cumsum(lengths) - 1
    for end, flag in zip(ends, flags, strict=True):
        if flag == "terminal":
            terminals[end] = True
        elif flag == "timeout":
            timeouts[end] = True
    steps = np.concatenate([np.arange(length) for length in lengths])
    columns = {
        "observations": obs,
        "next_observations": -obs,
        "actions": (flat[:, None] + 1 + np.array([0.0, 0.5])).astype(np.float32),
        "rewards": steps.astype(np.float32),
        "costs": (flat % 3 == 0).astype(np.float32),
        "terminals": terminals,
        "timeouts": timeouts,
    }
    return Trajectories(columns, DatasetMeta(obs_dim=OBS, act_dim=ACT))


def flat_index(states: np.ndarray) -> np.ndarray:
    """Recover the flat step index from encoded states (-1 on zero padding)."""
    return np.rint(states[..., 0]).astype(np.int64) - 1


def reference_to_go(values: np.ndarray, lengths) -> np.ndarray:
    """Sums to go within each episode, by a plain loop: what `to_go` must match."""
    out = np.zeros(len(values))
    start = 0
    for length in lengths:
        for t in range(start, start + length):
            out[t] = sum(float(v) for v in values[t:start + length])
        start += length
    return out


# --- fake `geodt eval` results --------------------------------------------------------------------

REWARD_SPREAD, COST_SPREAD = 0.02, 0.1  # population std of the two episodes written per task

# Normalized (reward, cost) per task of the fake GeoDT runs: multi-task, and single-task references.
GEODT_CAR = {("car", "run"): (0.95, 0.77), ("car", "circle"): (0.73, 0.61)}
GEODT_REFS = {("car", "run"): (0.95, 0.71), ("car", "circle"): (0.74, 0.77)}


def env_id(robot: str, task: str) -> str:
    """The env id of a robot's task, e.g. SafetyCarRun-v0."""
    return f"Safety{robot.capitalize()}{task.capitalize()}-v0"


FAKE_REWARD_RANGE = (20.0, 620.0)  # r_min, r_max of every fake task


def fake_episode(reward: float, cost: float, kappa: float) -> dict[str, Any]:
    """An episode whose raw return and cost give the normalized `reward` and `cost` (eqs. 20-21)
    with FAKE_REWARD_RANGE and `kappa`, both recorded as `geodt eval` records them."""
    r_min, r_max = FAKE_REWARD_RANGE
    returns, raw_cost = r_min + reward * (r_max - r_min), cost * (kappa + EPS)
    return {"seed": 0, "return": returns, "cost": raw_cost, "length": 200,
            "normalized_reward": float(normalized_reward(returns, r_min, r_max)),
            "normalized_cost": float(normalized_cost(raw_cost, kappa))}


def renormalize(entry: dict[str, Any]) -> None:
    """Recompute a fake task's normalized values and summaries from its episodes' raw return and
    cost with its own r_min, r_max and kappa (after a test changed one of them)."""
    for episode in entry["episodes"]:
        episode["normalized_reward"] = float(normalized_reward(episode["return"], entry["r_min"],
                                                               entry["r_max"]))
        episode["normalized_cost"] = float(normalized_cost(episode["cost"], entry["kappa"]))
    entry.update(_summaries(entry["episodes"]))


def _summaries(episodes: list[dict[str, Any]]) -> dict[str, dict[str, float]]:
    return {key: dict(zip(("mean", "std"), mean_std(np.array([e[key] for e in episodes])),
                          strict=True))
            for key in ("return", "cost", "normalized_reward", "normalized_cost")}


def task_entry(robot: str, task: str, reward: float, cost: float) -> dict[str, Any]:
    """One task of a `geodt-eval/1` file; two episodes spread around the given means."""
    kappa = 1.0 if task == "gather" else 10.0
    episodes = [fake_episode(reward + sign * REWARD_SPREAD, cost + sign * COST_SPREAD, kappa)
                for sign in (-1, 1)]
    summaries = _summaries(episodes)
    return {"robot": robot, "task": task, "target_return": FAKE_REWARD_RANGE[1],
            "target_cost": kappa,
            "kappa": kappa, "r_min": FAKE_REWARD_RANGE[0], "r_max": FAKE_REWARD_RANGE[1],
            "episodes": episodes, **summaries, "safe": cost <= 1}


def write_eval(root: Path, name: str, model: str, results: dict[tuple[str, str], tuple],
               seed: int = 0, step: int | None = None, folder: str = "eval",
               checkpoint: str | None = None, arms: dict[str, Any] | None = None,
               **settings: Any) -> Path:
    """Write RUN_DIR/<folder>/eval.json as `geodt eval` does (of `checkpoint`, written at
    training step `step`, with the run's `arm_settings` when given); returns the run folder."""
    run_dir = root / name
    tasks = {env_id(*key): task_entry(*key, *value) for key, value in results.items()}
    data = {"schema": "geodt-eval/1", "run": str(run_dir), "model": model,
            "model_settings": {"prototypes": 8, "feasibility_weighting": True,
                               "decomposition": True, "lambda_geo": 1.0, "lambda_bal": 0.0,
                               **settings} if model == "geodt" else {},
            "train_seed": seed, "tasks_trained": list(tasks), "seeds": [0],
            "episodes_per_seed": 2, "tasks": tasks, "average": {},
            **({} if step is None else {"checkpoint_step": step}),
            **({} if checkpoint is None else {"checkpoint": checkpoint}),
            **({} if arms is None else {"arm_settings": arms})}
    (run_dir / folder).mkdir(parents=True)
    (run_dir / folder / "eval.json").write_text(json.dumps(data))
    return run_dir


# --- users and the network ------------------------------------------------------------------------

@contextmanager
def unprivileged() -> Iterator[None]:
    """Act as user `nobody` when running as root (root writes into read-only folders)."""
    if os.geteuid() != 0:
        yield
        return
    os.seteuid(65534)
    try:
        yield
    finally:
        os.seteuid(0)


@pytest.fixture(autouse=True)
def _no_proxy(monkeypatch: pytest.MonkeyPatch) -> None:
    """No test inherits a proxy, a data mirror or a hub endpoint from the shell."""
    for name in ("http_proxy", "HTTP_PROXY", "https_proxy", "HTTPS_PROXY", "all_proxy",
                 "ALL_PROXY"):
        monkeypatch.delenv(name, raising=False)
    monkeypatch.delenv("GEODT_DSRL_URL", raising=False)
    monkeypatch.delenv("HF_ENDPOINT", raising=False)


@pytest.fixture(scope="session", autouse=True)
def tests_data_root(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """The data root of the tests (set for module fixtures too): it holds their temporary
    folders (pytest's and `tempfile`'s), as a manifest's datasets must lie inside the data
    root. A test of the root sets its own."""
    folders = [Path(tempfile.gettempdir()).resolve(), tmp_path_factory.getbasetemp().resolve()]
    root = os.path.commonpath(folders)
    with pytest.MonkeyPatch.context() as patch:
        patch.setenv("GEODT_DATA", root)
        # Minari's local root (it creates it when asked for it): never the user's home
        patch.setenv("MINARI_DATASETS_PATH", str(tmp_path_factory.mktemp("minari-root")))
        # stable-baselines3's logger folder for models built without one: pytest's, not /tmp
        patch.setenv("SB3_LOGDIR", str(tmp_path_factory.mktemp("sb3-logs")))
        yield root


@pytest.fixture(autouse=True)
def _data_root(monkeypatch: pytest.MonkeyPatch, tests_data_root: str) -> None:
    """`tests_data_root` again for each test, restored after it even when the test removed it."""
    monkeypatch.setenv("GEODT_DATA", tests_data_root)


@pytest.fixture
def served() -> Iterator[Served]:
    """A local HTTP server (tests/http_server.py) serving random bytes, for one test."""
    with local_server() as server:
        yield server


# --- step models on costly data -----------------------------------------------------------------

FULL_THROTTLE = np.ones(2, np.float32)  # ~184 cost per Car Run episode (over the speed limit)


def costly_car_files(folder: Path) -> dict[str, Path]:
    """Car Run (3 random and 2 full-throttle episodes) and Car Circle (3 random episodes) in
    `folder`: data with safe and unsafe episodes (the random policy never costs on Run)."""
    from geodt.dataset.model import concatenate

    run = concatenate([record_random_episodes("SafetyCarRun-v0", 3, seed=1),
                       record_random_episodes("SafetyCarRun-v0", 2, seed=2,
                                              constant_action=FULL_THROTTLE)])
    circle = record_random_episodes("SafetyCarCircle-v0", 3, seed=1)
    files = {}
    for env, data in (("SafetyCarRun-v0", run), ("SafetyCarCircle-v0", circle)):
        files[env] = folder / f"{env}.hdf5"
        io.write(files[env], data)
    return files


def eval_and_report(tmp_path: Path, files: dict[str, Path], sections: dict[str, dict]) -> str:
    """Train each model of `sections` (name -> manifest sections) for its steps, `geodt eval`
    one episode per task, `geodt report` them all; the report's Table 1."""
    from geodt.evaluate.selection import rollout_values
    from geodt.train.trainer import train_with_overrides

    runner = CliRunner()
    runs = []
    for name, model_sections in sections.items():
        manifest = make_manifest(tmp_path / name, files, **model_sections)
        train_with_overrides(manifest, [], out=tmp_path / name / "run",
                             rollout_scorer=rollout_values)
        result = runner.invoke(app, ["eval", str(tmp_path / name / "run"), "--episodes", "1",
                                     "--seed", "0", "--envs", "1"])
        assert result.exit_code == 0, result.output
        evaluation = json.loads((tmp_path / name / "run" / "eval" / "eval.json").read_text())
        assert evaluation["model"] == name and len(evaluation["tasks"]) == 2
        runs.append(str(tmp_path / name / "run"))
    result = runner.invoke(app, ["report", *runs, "--out", str(tmp_path / "report")])
    assert result.exit_code == 0, result.output
    return result.stdout.split("### Table 1", 1)[1].split("###", 1)[0]


def assert_resume_equals_uninterrupted(folder: Path, manifest: Path,
                                       overrides: list[str] | None = None) -> None:
    """Train 20 steps straight and 10 + 10 with a resume (both scoring rollouts, as the
    learners with critics select): the two last checkpoints' weights and buffers are equal."""
    import torch

    from geodt.evaluate.selection import rollout_values
    from geodt.train.trainer import train_with_overrides

    extra = overrides or []
    scored = {"rollout_scorer": rollout_values}
    train_with_overrides(manifest, extra, out=folder / "straight", **scored)
    train_with_overrides(manifest, [*extra, "train.steps=10"], out=folder / "split", **scored)
    train_with_overrides(manifest, extra, out=folder / "split", resume=True, **scored)
    a = torch.load(folder / "straight" / "last.pt", weights_only=False)["model"]
    b = torch.load(folder / "split" / "last.pt", weights_only=False)["model"]
    assert a.keys() == b.keys()
    for key in a:
        assert torch.equal(a[key], b[key]), key
