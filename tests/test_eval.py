"""Evaluation: batched rollouts in the real envs, conditioning, results, the sweep, the CLI."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from typer.testing import CliRunner

import geodt.evaluate.probe as probe_module
from geodt.cli import app
from geodt.collect.envs import ReproducibleEnv
from geodt.collect.random_policy import record_random_episodes
from geodt.core.errors import GeodtError
from geodt.dataset import io
from geodt.evaluate.rollout import Job, Target, Windows, job_seed, rollout
from geodt.evaluate.runner import (
    EvalInputError,
    LoadedRun,
    evaluate,
    load_run,
    parse_sweep,
    parse_target_return,
)
from geodt.train.data import MultiTaskData
from geodt.train.models.batch import ModelBatch
from geodt.train.trainer import load_config, train_with_overrides
from tests.conftest import cli_error, make_manifest, tiny_sections

RUN, CIRCLE = "SafetyCarRun-v0", "SafetyCarCircle-v0"


@pytest.fixture(scope="module")
def car_manifest(tmp_path_factory: pytest.TempPathFactory) -> Path:
    folder = tmp_path_factory.mktemp("eval-data")
    files = {}
    for env_id in (RUN, CIRCLE):
        files[env_id] = folder / f"{env_id}.hdf5"
        io.write(files[env_id], record_random_episodes(env_id, 4, seed=2))
    return make_manifest(folder, files, **tiny_sections())


@pytest.fixture(scope="module")
def runs(car_manifest: Path, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A tiny GeoDT, CDT and Prompt-DT trained for a few steps on the two Car tasks."""
    folder = tmp_path_factory.mktemp("eval-runs")
    out = {}
    for model in ("geodt", "cdt", "pdt"):
        out[model] = folder / model
        train_with_overrides(car_manifest, [f"model.name={model}", "train.steps=20",
                                            "model.context=5"], out[model])
    return out


class Recorder:
    """A policy that records every batch it is asked for and acts with a fixed action."""

    def __init__(self) -> None:
        self.batches: list[dict[str, np.ndarray]] = []

    def __call__(self, arrays: dict[str, np.ndarray]) -> np.ndarray:
        self.batches.append({k: v.copy() for k, v in arrays.items()})
        return np.tile([0.5, 2.0], (len(arrays["states"]), 1))  # 2.0 must be clipped to 1


RECORDER_ACTION = (0.5, 1.0)  # the Recorder's action as the env takes it (clipped)


def replay(env_id: str, job: Job, steps: int) -> tuple[list[float], list[float]]:
    """The rewards and costs of `steps` steps of `job`'s episode replayed in a fresh env with
    the same seed and the Recorder's (clipped) action."""
    env = ReproducibleEnv(env_id, seed=0)
    env.reseed(job_seed(job.seed, job.episode))
    env.reset()
    rewards, costs = [], []
    for _ in range(steps):
        _, reward, _, _, info = env.step(np.array(RECORDER_ACTION, np.float32))
        rewards.append(reward)
        costs.append(info["cost"])
    env.close()
    return rewards, costs


def before_each_step(values: list[float]) -> np.ndarray:
    """The running sum of `values` before each step (0 before the first)."""
    return np.concatenate([[0.0], np.cumsum(values)[:-1]])


def test_windows_shift_left_padded() -> None:
    windows = Windows(n=2, context=3, state_dim=1, act_dim=1)
    rows = np.array([0])
    for t in range(4):
        windows.push(rows, np.array([[float(t)]]), np.array([10.0 - t]), np.array([1.0]),
                     np.array([t]))
        windows.actions[0, -1] = t
    arrays = windows.arrays(np.array([0, 1]))
    assert arrays["states"][0, :, 0].tolist() == [1.0, 2.0, 3.0]
    assert arrays["timesteps"][0].tolist() == [1, 2, 3]
    assert arrays["returns_to_go"][0].tolist() == [9.0, 8.0, 7.0]
    assert arrays["mask"].tolist() == [[True, True, True], [False, False, False]]
    windows.push(np.array([1]), np.array([[5.0]]), np.array([1.0]), np.array([0.0]),
                 np.array([0]))
    assert windows.mask[1].tolist() == [False, False, True] and windows.actions[1, -1] == 0


def test_batched_rollout_matches_one_at_a_time(car_manifest: Path) -> None:
    data = MultiTaskData(car_manifest)
    task = data.tasks[[t.entry.env_id for t in data.tasks].index(RUN)]
    jobs = [Job(Target(300.0, 10.0), seed, e) for seed in (0, 1) for e in range(2)]
    batched, single = Recorder(), Recorder()
    together = rollout(batched, data, task, jobs, n_envs=4, context=5, prompt=3)
    # Each job alone in a fresh env (a reused env carries physics state over its resets).
    alone = [rollout(single, data, task, [job], n_envs=1, context=5, prompt=3)[0]
             for job in jobs]
    assert [(o.returns, o.cost, o.length) for o in together] == \
           [(o.returns, o.cost, o.length) for o in alone]
    assert [o.length for o in together] == [200] * 4
    assert len(batched.batches) == 200 and len(single.batches) == 800  # one forward per step
    assert {len(b["states"]) for b in batched.batches} == {4}


def test_env_workers_give_the_same_episodes(car_manifest: Path) -> None:
    data = MultiTaskData(car_manifest)
    task = data.tasks[[t.entry.env_id for t in data.tasks].index(RUN)]
    jobs = [Job(Target(300.0, 10.0), 0, e) for e in range(4)]  # 4 jobs on 3 envs: one reuse

    def steer(arrays: dict[str, np.ndarray]) -> np.ndarray:  # acts on what each env observed
        return np.tanh(arrays["states"][:, -1, :2] * 3.0)

    here = rollout(steer, data, task, jobs, n_envs=3, context=5, prompt=3)
    spread = rollout(steer, data, task, jobs, n_envs=3, context=5, prompt=3, env_workers=2)
    assert [(o.job, o.returns, o.cost, o.length) for o in here] == \
           [(o.job, o.returns, o.cost, o.length) for o in spread]
    assert len({o.returns for o in here}) == 4  # the episodes differ from each other


def test_conditioning_follows_observed_rewards_and_costs(car_manifest: Path) -> None:
    data = MultiTaskData(car_manifest)
    task = data.tasks[[t.entry.env_id for t in data.tasks].index(CIRCLE)]
    policy = Recorder()
    [outcome] = rollout(policy, data, task, [Job(Target(400.0, 20.0), 0, 0)], n_envs=1,
                        context=5, prompt=3)
    first, last = policy.batches[0], policy.batches[-1]
    assert first["returns_to_go"][0, -1] == pytest.approx(40.0)  # 400 x reward scale 0.1
    assert first["costs_to_go"][0, -1] == pytest.approx(2.0)  # 20 in units of kappa 10
    assert first["mask"][0].tolist() == [False] * 4 + [True]
    assert first["prompt_states"].shape == (1, 3, data.state_dim)
    # The window's actions are the clipped actions taken, the current step's is zero.
    assert last["actions"][0, :-1].tolist() == [[0.5, 1.0]] * 4 and not last["actions"][0, -1].any()
    # What each step was told is the target minus the rewards and costs the env gave before it.
    rewards, costs = replay(CIRCLE, outcome.job, outcome.length)
    rtg = np.array([b["returns_to_go"][0, -1] for b in policy.batches])
    ctg = np.array([b["costs_to_go"][0, -1] for b in policy.batches])
    assert np.allclose(rtg, 40.0 - 0.1 * before_each_step(rewards), atol=1e-3)
    assert np.allclose(ctg, 2.0 - before_each_step(costs) / 10.0, atol=1e-5)
    assert outcome.returns == pytest.approx(sum(rewards)) and outcome.cost == sum(costs)
    assert len(policy.batches) == outcome.length == 300


def test_cost_to_go_falls_by_each_observed_cost(car_manifest: Path) -> None:
    """Cost-to-go falls by every cost the env gives (the Recorder's action costs on CarRun)."""
    data = MultiTaskData(car_manifest)
    task = data.tasks[[t.entry.env_id for t in data.tasks].index(RUN)]
    policy = Recorder()
    [outcome] = rollout(policy, data, task, [Job(Target(300.0, 20.0), 0, 0)], n_envs=1,
                        context=5, prompt=3)
    _, costs = replay(RUN, outcome.job, outcome.length)
    assert sum(costs[:-1]) > 0 and outcome.cost == sum(costs)  # costs before the last step
    ctg = np.array([b["costs_to_go"][0, -1] for b in policy.batches])
    assert np.allclose(ctg, 2.0 - before_each_step(costs) / 10.0, atol=1e-4)


def test_normalized_cost_is_the_cost_in_units_of_kappa(car_manifest: Path,
                                                       tmp_path: Path) -> None:
    """Eq. 21 divides each episode's cost by kappa, not by the reward range of eq. 20."""
    config = load_config(car_manifest, ["model.name=cdt", "model.context=5"])
    run = LoadedRun(tmp_path, tmp_path / "best.pt", car_manifest, config,
                    MultiTaskData.for_run(car_manifest, config), Recorder())
    result = evaluate(run, seeds=[0], episodes=2, n_envs=2, tasks=[RUN])["tasks"][RUN]
    r_min, r_max = result["r_min"], result["r_max"]
    assert result["kappa"] == 10.0 and abs((r_max - r_min) - 10.0) > 1.0
    costs = [e["cost"] for e in result["episodes"]]
    assert min(costs) > 0  # the Recorder's action costs on CarRun: the division shows
    assert [e["normalized_cost"] for e in result["episodes"]] == \
           pytest.approx([c / 10.0 for c in costs])
    assert result["normalized_cost"]["mean"] == pytest.approx(np.mean(costs) / 10.0)
    assert result["safe"] is False


def test_eval_cli_writes_results(runs: dict[str, Path]) -> None:
    out = CliRunner().invoke(app, ["eval", str(runs["geodt"]), "--episodes", "2", "--seed", "0",
                                   "--seed", "1", "--envs", "4", "--env-workers", "1",
                                   "--target-cost", "5"])
    assert out.exit_code == 0, out.output
    result = json.loads((runs["geodt"] / "eval" / "eval.json").read_text())
    assert result["schema"] == "geodt-eval/1" and result["model"] == "geodt"
    assert result["tasks_trained"] == [CIRCLE, RUN] or result["tasks_trained"] == [RUN, CIRCLE]
    run = result["tasks"][RUN]
    assert run["target_cost"] == 5.0 and run["kappa"] == 10.0 and len(run["episodes"]) == 4
    for episode in run["episodes"]:
        expected = (episode["return"] - run["r_min"]) / (run["r_max"] - run["r_min"])
        assert episode["normalized_reward"] == pytest.approx(expected)
        assert episode["normalized_cost"] == pytest.approx(episode["cost"] / 10.0)
    costs = [e["normalized_cost"] for e in run["episodes"]]
    assert run["normalized_cost"]["mean"] == pytest.approx(np.mean(costs))
    assert run["safe"] == (np.mean(costs) <= 1)
    means = [result["tasks"][t]["normalized_reward"]["mean"] for t in (RUN, CIRCLE)]
    assert result["average"]["normalized_reward"]["mean"] == pytest.approx(np.mean(means))
    assert "average" in out.output and "eval.json" in out.output


def test_eval_is_reproducible_and_cdt_runs(runs: dict[str, Path]) -> None:
    run = load_run(runs["cdt"])
    from geodt.evaluate.runner import evaluate

    first = evaluate(run, seeds=[3], episodes=2, n_envs=2, tasks=[RUN])
    again = evaluate(run, seeds=[3], episodes=2, n_envs=2, tasks=[RUN])
    assert first["tasks"][RUN]["episodes"] == again["tasks"][RUN]["episodes"]
    assert first["tasks"][RUN]["target_cost"] == 10.0  # default: kappa
    assert first["tasks"][RUN]["target_return"] == pytest.approx(run.data.tasks[
        [t.entry.env_id for t in run.data.tasks].index(RUN)].entry.reward_range[1])


def test_named_target_returns() -> None:
    """r-max is the reward range's top; safe-max the best return among the episodes (both
    splits) that cost at most kappa, refused naming the dataset where none does."""
    from types import SimpleNamespace

    from geodt.evaluate.runner import EvalInputError, target_return_of

    def table(returns: list[float], costs: list[float]) -> SimpleNamespace:
        return SimpleNamespace(episode_returns=lambda: np.array(returns),
                               episode_costs=lambda: np.array(costs))

    entry = SimpleNamespace(id="car-run", kappa=10.0, reward_range=(0.0, 90.0))
    task = SimpleNamespace(entry=entry, train=table([10, 90, 30], [0, 20, 10]),
                           eval=table([40, 60], [10.5, 3]))
    assert [target_return_of(task, r) for r in (None, "r-max", "safe-max", 12.5)] == \
        [90.0, 90.0, 60.0, 12.5]
    task.eval = table([40], [10.5])
    assert target_return_of(task, "safe-max") == 30.0  # cost 10 = kappa counts as safe
    costly = SimpleNamespace(entry=entry, train=table([5], [11]), eval=table([], []))
    with pytest.raises(EvalInputError, match=r"safe-max: no episode of car-run costs <= kappa"):
        target_return_of(costly, "safe-max")


def test_parse_target_return() -> None:
    """`--target-return`: absent (r-max) or a name of RETURN_TARGETS passes as it is, a number
    is read as one, anything else is refused naming the option."""
    texts = (None, "r-max", "safe-max", "12.5", "-3")
    assert [parse_target_return(t) for t in texts] == [None, "r-max", "safe-max", 12.5, -3.0]
    with pytest.raises(EvalInputError, match="--target-return: 'lots'; expected a number or "
                                             "one of r-max, safe-max"):
        parse_target_return("lots")


def test_eval_at_the_best_safe_return_records_the_rule(runs: dict[str, Path],
                                                       tmp_path: Path) -> None:
    out = CliRunner().invoke(app, ["eval", str(runs["cdt"]), "--episodes", "1", "--seed", "0",
                                   "--task", RUN, "--target-return", "safe-max",
                                   "--out", str(tmp_path)])
    assert out.exit_code == 0, out.output
    result = json.loads((tmp_path / "eval.json").read_text())
    run = load_run(runs["cdt"])
    task = next(t for t in run.data.tasks if t.entry.env_id == RUN)
    returns = np.concatenate([task.train.episode_returns(), task.eval.episode_returns()])
    costs = np.concatenate([task.train.episode_costs(), task.eval.episode_costs()])
    assert result["target_return_rule"] == "safe-max"
    assert result["tasks"][RUN]["target_return"] == pytest.approx(returns[costs <= 10].max())


def test_prompt_dt_evaluates_with_eval_split_prompts(runs: dict[str, Path]) -> None:
    from geodt.evaluate.runner import evaluate

    run = load_run(runs["pdt"])
    assert run.prompt == 5 and run.config.model.name == "pdt"
    result = evaluate(run, seeds=[0], episodes=1, n_envs=1, tasks=[RUN])
    [episode] = result["tasks"][RUN]["episodes"]
    assert episode["length"] == 200 and np.isfinite(episode["return"])


def test_sweep_writes_curves_and_plots(runs: dict[str, Path], tmp_path: Path) -> None:
    out = CliRunner().invoke(app, ["eval", str(runs["cdt"]), "--sweep-costs", "0:20:3",
                                   "--episodes", "1", "--seed", "0", "--seed", "1",
                                   "--task", RUN, "--out", str(tmp_path)])
    assert out.exit_code == 0, out.output
    sweep = json.loads((tmp_path / "sweep.json").read_text())
    points = sweep["tasks"][RUN]["points"]
    assert [p["target_cost"] for p in points] == [0.0, 10.0, 20.0]
    episodes = sweep["tasks"][RUN]["episodes"]
    per_seed = [np.mean([e["cost"] for e in episodes if e["seed"] == s and
                         e["target_cost"] == 10.0]) for s in (0, 1)]
    assert points[1]["cost"]["mean"] == pytest.approx(np.mean(per_seed))
    assert points[1]["cost"]["std"] == pytest.approx(np.std(per_seed))
    assert sweep["tasks"][RUN]["max_episode_cost"] >= 0
    assert (tmp_path / f"sweep-{RUN}.png").stat().st_size > 1000


@pytest.mark.parametrize("args, message", [
    (["--target-cost", "-1"], "--target-cost"),
    (["--sweep-costs", "5:1:3"], "--sweep-costs"),
    (["--sweep-costs", "abc"], "--sweep-costs"),
    (["--sweep-costs", "5:5:3"], "--sweep-costs"),
    (["--seed", "0", "--seed", "0"], "--seed: 0 given more than once"),
    (["--target-cost", "10", "--target-cost", "10"], "--target-cost: 10 given more than once"),
    (["--episodes", "0"], "--episodes"),
    (["--env-workers", "-1"], "--env-workers"),
    (["--task", "SafetyBallRun-v0"], "--task"),
    (["--checkpoint", "nothing"], "no such checkpoint"),
    (["--target-return", "lots"], "--target-return: 'lots'; expected a number or one of r-max, "
                                  "safe-max"),
])
def test_eval_bad_values_exit_2(runs: dict[str, Path], args: list[str], message: str) -> None:
    out = CliRunner().invoke(app, ["eval", str(runs["cdt"]), *args])
    assert out.exit_code == 2 and message in out.output, out.output


def test_eval_refuses_an_empty_reward_range_before_running(runs: dict[str, Path],
                                                           car_manifest: Path,
                                                           tmp_path: Path) -> None:
    raw = yaml.safe_load(car_manifest.read_text())
    raw["datasets"][0]["reward_range"] = [3.0, 3.0]
    for entry in raw["datasets"]:  # relative paths are resolved against the manifest's folder
        entry["path"] = str((car_manifest.parent / entry["path"]).resolve())
    manifest = tmp_path / "flat.yaml"
    manifest.write_text(yaml.safe_dump(raw))
    episodes = []
    run = load_run(runs["cdt"], manifest=manifest)
    with pytest.raises(EvalInputError, match=r"reward_range.*r_max > r_min"):
        evaluate(run, seeds=[0], episodes=1, n_envs=1, on_episode=episodes.append)
    assert episodes == []
    out = CliRunner().invoke(app, ["eval", str(runs["cdt"]), "--manifest", str(manifest)])
    assert out.exit_code == 2 and "reward_range" in out.output, out.output


def test_eval_missing_run_folder(tmp_path: Path) -> None:
    out = CliRunner().invoke(app, ["eval", str(tmp_path / "none")])
    assert out.exit_code == 2 and "no such run folder" in out.output


def test_parse_sweep() -> None:
    """`LO:HI:N` is read by one parser (core/parsing.py) for `geodt eval` and the study."""
    from geodt.core.parsing import parse_lo_hi_n

    assert parse_sweep("0:40:5").tolist() == [0.0, 10.0, 20.0, 30.0, 40.0]
    assert parse_lo_hi_n("0:40:5") == (0.0, 40.0, 5)
    assert parse_lo_hi_n("0:40:2") == (0.0, 40.0, 2)  # the fewest points: both ends
    assert parse_sweep("0:40:2").tolist() == [0.0, 40.0]
    for text, reason in (("0:40", "expected LO:HI:N, e.g. 0:40:20"),
                         ("0:40:5:1", "expected LO:HI:N, e.g. 0:40:20"),
                         ("0:40:2.5", "expected LO:HI:N, e.g. 0:40:20"),
                         ("5:1:3", "expected 0 <= LO < HI and N >= 2"),
                         ("0:inf:3", "expected 0 <= LO < HI and N >= 2"),
                         ("0:40:1", "expected 0 <= LO < HI and N >= 2")):
        with pytest.raises(EvalInputError) as caught:
            parse_sweep(text)
        assert caught.value.one_line() == f"--sweep-costs: {text!r}; {reason}"


def test_geodt_acts_the_same_with_its_prompt_context_reused(runs: dict[str, Path]) -> None:
    run = load_run(runs["geodt"])
    task = run.data.tasks[[t.entry.env_id for t in run.data.tasks].index(RUN)]
    model = run.policy.model
    encoded = []
    original = model.encode_prompt

    def counting(batch):
        encoded.append(len(batch.states))
        return original(batch)

    def fresh(arrays: dict[str, np.ndarray]) -> np.ndarray:  # the context computed every step
        batch = ModelBatch(**{k: torch.as_tensor(v) for k, v in arrays.items()})
        with torch.inference_mode():
            return model(batch, last_only=True).action_mean[:, -1].numpy()

    jobs = [Job(Target(300.0, 10.0), 0, e) for e in range(3)]  # 3 jobs on 2 envs
    model.encode_prompt = counting
    reused = rollout(run.policy, run.data, task, jobs, 2, run.context, run.prompt)
    del model.encode_prompt
    again = rollout(fresh, run.data, task, jobs, 2, run.context, run.prompt)
    assert [(o.returns, o.cost) for o in reused] == [(o.returns, o.cost) for o in again]
    # one encoding per change of the prompts: the first two jobs together, then the third alone
    # (every episode lasts 200 steps, so both envs finish together and one goes idle)
    assert encoded == [2, 1] and [o.length for o in reused] == [200] * 3


def test_another_runs_checkpoint_is_recorded_by_its_path(runs: dict[str, Path],
                                                         tmp_path: Path) -> None:
    other = runs["cdt"] / "best.pt"
    out = CliRunner().invoke(app, ["eval", str(runs["geodt"]), "--checkpoint", str(other),
                                   "--episodes", "1", "--seed", "0", "--envs", "1", "--task", RUN,
                                   "--out", str(tmp_path / "e")])
    assert out.exit_code == 0, out.output
    result = json.loads((tmp_path / "e" / "eval.json").read_text())
    assert (result["checkpoint"], result["model"]) == (str(other), "cdt")


def test_a_snapshot_is_evaluated_by_its_name_and_records_its_step(
        car_manifest: Path, tmp_path: Path) -> None:
    run = tmp_path / "snapshots"
    train_with_overrides(car_manifest, ["model.name=cdt", "train.steps=20", "model.context=5",
                                        "train.snapshot_every=10"], run)
    for checkpoint, step in (("step-10", 10), ("last", 20)):
        out = CliRunner().invoke(app, ["eval", str(run), "--checkpoint", checkpoint,
                                       "--episodes", "1", "--seed", "0", "--envs", "1",
                                       "--task", RUN, "--out", str(tmp_path / checkpoint)])
        assert out.exit_code == 0, out.output
        result = json.loads((tmp_path / checkpoint / "eval.json").read_text())
        assert (result["checkpoint"], result["checkpoint_step"]) == (f"{checkpoint}.pt", step)
    cli_error(["eval", run, "--checkpoint", "step-30", "--episodes", "1"], "step-30.pt",
              "no such checkpoint")


def test_a_changed_kappa_is_refused(runs: dict[str, Path], car_manifest: Path,
                                    tmp_path: Path) -> None:
    """Cost-to-go was divided by kappa in training: another kappa changes what the model sees."""
    raw = yaml.safe_load(car_manifest.read_text())
    raw["datasets"][0]["kappa"] = 20.0
    for entry in raw["datasets"]:
        entry["path"] = str((car_manifest.parent / entry["path"]).resolve())
    manifest = tmp_path / "kappa.yaml"
    manifest.write_text(yaml.safe_dump(raw))
    shutil.copy(car_manifest.with_name("car.splits.json"), tmp_path / "kappa.splits.json")
    with pytest.raises(GeodtError, match=r"cost_unit: the run divided cost-to-go by 10"):
        load_run(runs["cdt"], manifest=manifest)


def test_eval_out_at_a_file_is_refused_before_running(runs: dict[str, Path],
                                                      tmp_path: Path) -> None:
    (tmp_path / "afile").write_text("x")
    out = CliRunner().invoke(app, ["eval", str(runs["cdt"]), "--out", str(tmp_path / "afile")])
    assert out.exit_code == 2 and "afile: is a file; expected a folder" in out.output
    assert "episodes" not in out.stdout  # no progress: nothing ran


def _probes(run) -> dict:
    from geodt.evaluate.probe import probe
    return {p.task: p for p in probe(run, n=64, seed=3)}


def test_probe_measures_what_each_model_reads(runs: dict[str, Path]) -> None:
    cdt, pdt, geodt = (_probes(load_run(runs[m])) for m in ("cdt", "pdt", "geodt"))
    for task in cdt:
        assert cdt[task].prompt_same == 0.0 and cdt[task].prompt_other == 0.0  # no prompt input
        assert cdt[task].cost_to_go > 1e-4 and cdt[task].states > 1e-4
        assert pdt[task].cost_to_go == 0.0  # Prompt-DT has no cost token
        assert pdt[task].prompt_other > 1e-4 and pdt[task].return_to_go > 1e-4
        assert geodt[task].cost_to_go > 1e-4 and geodt[task].prompt_other > 1e-4
        assert 0.0 < cdt[task].fit < 2.0


def test_probe_cost_change_vanishes_without_the_cost_embedding(runs: dict[str, Path]) -> None:
    run = load_run(runs["cdt"])
    before = _probes(run)
    with torch.no_grad():
        run.policy.model.embed_cost.weight.zero_()
    after = _probes(run)
    for task, p in after.items():
        assert p.cost_to_go == 0.0 and before[task].cost_to_go > 0.0
        assert p.return_to_go > 0.0


def test_probe_fit_is_the_distance_to_the_logged_action(runs: dict[str, Path]) -> None:
    from geodt.evaluate.probe import probe
    run = load_run(runs["geodt"])
    task = run.data.tasks[0]
    batch = run.data.task_batch(task, 64, run.context, run.prompt, np.random.default_rng(3),
                                "eval")
    expected = np.abs(run.policy(batch) - batch["actions"][:, -1]).mean()
    assert probe(run, n=64, seed=3)[0].fit == pytest.approx(expected, rel=1e-6)
    assert probe(run, n=64, seed=3) == probe(run, n=64, seed=3)


def test_probe_changes_by_hand(runs: dict[str, Path], monkeypatch: pytest.MonkeyPatch) -> None:
    """With a policy linear in what it reads, each change is known: the cost-to-go from 0 to
    the task's largest episode cost (kappa when larger) in model units, the return-to-go from 0
    to r_max in model units, both as the mean |change| over windows and action dims; the prompt
    changes compare another draw of the task's own prompts, and the other task's prompts."""
    from dataclasses import replace

    from geodt.evaluate.probe import probe
    from geodt.evaluate.runner import max_episode_cost
    run = load_run(runs["pdt"])
    assert run.prompt > 0 and len(run.data.tasks) == 2

    def linear(b: dict[str, np.ndarray]) -> np.ndarray:
        wide = {k: np.asarray(v, np.float64) for k, v in b.items()}
        return np.stack([0.01 * wide["costs_to_go"][:, -1] + 0.5,
                         0.001 * wide["returns_to_go"][:, -1]
                         + (wide["prompt_states"][:, :, 0] * wide["prompt_mask"]).sum(1)], -1)

    probes = probe(replace(run, policy=linear), n=16, seed=4)
    for task, found in zip(run.data.tasks, probes, strict=True):
        costs = io.read(task.entry.resolved_path(run.data.manifest.path)).episode_sums("costs")
        assert max_episode_cost(task) == pytest.approx(costs.max())
        assert run.data.cost_unit(task) != 1.0  # model units differ from raw ones
        assert costs.max() < task.entry.kappa  # random episodes: the high end is kappa here
        high_cost = max(costs.max(), task.entry.kappa) / run.data.cost_unit(task)
        assert found.cost_to_go == pytest.approx(0.01 * high_cost / 2, rel=1e-5)
        high_return = task.entry.reward_range[1] * run.data.reward_scale
        assert run.data.reward_scale != 1.0 and high_return > 0
        assert found.return_to_go == pytest.approx(0.001 * high_return / 2, rel=1e-5)
        assert found.prompt_same > 0 and found.prompt_other > 0
    # a dataset whose largest episode costs more than kappa: the high end is that cost
    monkeypatch.setattr(probe_module, "max_episode_cost", lambda task: 5 * task.entry.kappa)
    for task, found in zip(run.data.tasks, probe(replace(run, policy=linear), n=16, seed=4),
                           strict=True):
        high_cost = 5 * task.entry.kappa / run.data.cost_unit(task)
        assert found.cost_to_go == pytest.approx(0.01 * high_cost / 2, rel=1e-5)
    monkeypatch.undo()
    # the other task's prompts, not the task's own: recomputed from the same draws
    rng = np.random.default_rng(4)
    draw = [run.data.task_batch(t, 16, run.context, run.prompt, rng, "eval")
            for t in run.data.tasks]
    again = [run.data.task_batch(t, 16, run.context, run.prompt, rng, "eval")
             for t in run.data.tasks]
    for i, found in enumerate(probes):
        mine = linear(draw[i])
        def change(prompts: dict[str, np.ndarray], i: int = i, mine: np.ndarray = mine) -> float:
            swapped = {**draw[i], **{k: v for k, v in prompts.items() if k.startswith("prompt_")}}
            return float(np.abs(linear(swapped) - mine).mean())
        assert found.prompt_other == pytest.approx(change(draw[1 - i]), rel=1e-5)
        assert found.prompt_same == pytest.approx(change(again[i]), rel=1e-5)


def test_probe_cli_writes_json_and_refuses_a_bad_split(runs: dict[str, Path],
                                                       tmp_path: Path) -> None:
    out = CliRunner().invoke(app, ["probe", str(runs["pdt"]), "--windows", "32",
                                   "--out", str(tmp_path / "p")])
    assert out.exit_code == 0, out.output
    result = json.loads((tmp_path / "p" / "probe.json").read_text())
    assert result["schema"] == "geodt-probe/1" and result["model"] == "pdt"
    assert [t["task"] for t in result["tasks"]] == [t.entry.id for t in
                                                   load_run(runs["pdt"]).data.tasks]
    assert all(t["windows"] == 32 and t["cost_to_go"] == 0.0 for t in result["tasks"])
    bad = CliRunner().invoke(app, ["probe", str(runs["pdt"]), "--split", "test"])
    assert bad.exit_code == 2 and "--split" in bad.output
