"""What the models see, against hand computations on tiny real datasets.

Training windows and prompts (states, actions, return-to-go x reward scale, cost-to-go / kappa,
timesteps) as `ModelBatch` fields, evaluation prompts from the eval split only, and the three
state normalisations (`data.state_norm`), in training and in the evaluator's inputs.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from geodt.dataset import io
from geodt.dataset.manifest import entry_for_file, upsert_entry
from geodt.dataset.model import Trajectories
from geodt.evaluate.rollout import Job, Slots, Target
from geodt.train.config import DataConfig
from geodt.train.data import MultiTaskData, StateMoments, TaskData, pooled_statistics
from geodt.train.models.batch import to_batch
from tests.conftest import copy_columns

KAPPAS = {"SafetyCarCircle-v0": 4.0, "SafetyBallRun-v0": 2.5}  # neither 1 nor 10
REWARD_SCALE = 0.1


def with_costs(data: Trajectories, every: int) -> Trajectories:
    """The episodes with a cost of 1 on every `every`-th step (random-policy episodes of these
    tasks cost nothing, and a zero cost-to-go would pin nothing)."""
    columns = copy_columns(data)
    columns["costs"] = (np.arange(data.n_transitions) % every == 0).astype(np.float32)
    return Trajectories(columns, data.meta)


@pytest.fixture
def two_tasks(tmp_path: Path, car_circle: Trajectories,
              ball_run: Trajectories) -> tuple[Path, dict[str, Trajectories]]:
    """CarCircle (2 episodes, 8 dims) and BallRun (3 episodes, 7 dims): one eval episode each."""
    manifest = tmp_path / "two.yaml"
    raw = {"SafetyCarCircle-v0": with_costs(car_circle, 3),
           "SafetyBallRun-v0": with_costs(ball_run, 4)}
    for env_id, data in raw.items():
        path = tmp_path / f"{env_id}.hdf5"
        io.write(path, data)
        upsert_entry(manifest, entry_for_file(path, env_id.lower(), kappa=KAPPAS[env_id]))
    return manifest, raw


def steps_of(data: Trajectories, episodes: np.ndarray) -> np.ndarray:
    return np.concatenate([np.arange(data.starts[e], data.starts[e] + data.lengths[e])
                           for e in episodes])


def hand_to_go(values: np.ndarray, data: Trajectories) -> np.ndarray:
    """sum(values[t:end of t's episode]) for every flat step, by a plain loop."""
    out = np.zeros(len(values))
    for start, length in zip(data.starts, data.lengths, strict=True):
        total = 0.0
        for t in reversed(range(start, start + length)):
            total += float(values[t])
            out[t] = total
    return out


def hand_stats(observations: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    states = np.concatenate(observations).astype(np.float64)
    std = states.std(axis=0)
    return states.mean(axis=0), np.where(std < 1e-6, 1.0, std)


def train_states(data: MultiTaskData, raw: dict[str, Trajectories]) -> dict[str, np.ndarray]:
    """Each task's train-split observations, by env id."""
    return {t.entry.env_id: raw[t.entry.env_id].columns["observations"][
        steps_of(raw[t.entry.env_id], t.train.episodes)] for t in data.tasks}


def hand_scaling(mode: str, raw: dict[str, Trajectories],
                 data: MultiTaskData) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """(mean, std) per env id of the two-task fixture under `data.state_norm` = `mode`."""
    train = train_states(data, raw)
    circle, ball = train["SafetyCarCircle-v0"], train["SafetyBallRun-v0"]
    if mode == "pooled":  # dims 0-6 over both tasks' train steps, dim 7 over CarCircle's alone
        first_mean, first_std = hand_stats([circle[:, :7], ball])
        last_mean, last_std = hand_stats([circle[:, 7:]])
        mean, std = np.append(first_mean, last_mean), np.append(first_std, last_std)
        return {"SafetyCarCircle-v0": (mean, std), "SafetyBallRun-v0": (mean[:7], std[:7])}
    if mode == "task":
        return {k: hand_stats([v]) for k, v in train.items()}
    return {k: (np.zeros(v.shape[1]), np.ones(v.shape[1])) for k, v in train.items()}


def match_steps(states: np.ndarray, candidates: np.ndarray, normalized: np.ndarray) -> np.ndarray:
    """The flat step (among `candidates`) whose normalized state each row of `states` is."""
    distance = np.abs(states[:, None, :] - normalized[candidates][None, :, :]).max(axis=2)
    assert distance.min(axis=1).max() < 1e-4, "a state that is none of the expected steps"
    return candidates[distance.argmin(axis=1)]


def check_segment(fields: dict[str, np.ndarray], prefix: str, task: TaskData, data: Trajectories,
                  candidates: np.ndarray, mean: np.ndarray, std: np.ndarray, width: int) -> None:
    """Every real step of a window or prompt against the hand computation."""
    obs = data.columns["observations"].astype(np.float64)
    normalized = np.zeros((len(obs), width))
    normalized[:, : task.obs_dim] = (obs - mean) / std
    mask = fields[prefix + "mask"]
    flat = match_steps(fields[prefix + "states"][mask], candidates, normalized)
    kappa = task.entry.kappa
    expected = {
        "returns_to_go": REWARD_SCALE * hand_to_go(data.columns["rewards"], data)[flat],
        "costs_to_go": hand_to_go(data.columns["costs"], data)[flat] / kappa,
        "timesteps": flat - np.repeat(data.starts, data.lengths)[flat],
        "actions": data.columns["actions"][flat],
    }
    for key, value in expected.items():
        np.testing.assert_allclose(fields[prefix + key][mask], value, rtol=1e-5, atol=1e-4,
                                   err_msg=prefix + key)
    assert np.all(fields[prefix + "states"][~mask] == 0)
    assert np.all(fields[prefix + "costs_to_go"][~mask] == 0)
    assert fields[prefix + "costs_to_go"][mask].max() > 0  # the data has costs


def test_training_batches_are_what_the_hand_computation_says(two_tasks) -> None:
    manifest, raw = two_tasks
    data = MultiTaskData(manifest, reward_scale=REWARD_SCALE)
    scaling = hand_scaling("task", raw, data)  # the default: each task's own statistics
    arrays = data.sample(40, context=6, prompt=4, rng=np.random.default_rng(3))
    batch = to_batch(arrays, "cpu")  # the trainer's path from the sampler to the model
    fields = {name: getattr(batch, name).numpy() for name in arrays}
    begin = 0
    for task, n in zip(data.tasks, data.per_task_counts(40), strict=True):
        source = raw[task.entry.env_id]
        part = {k: v[begin: begin + n] for k, v in fields.items()}
        begin += n
        train = steps_of(source, task.train.episodes)
        mean, std = scaling[task.entry.env_id]
        for prefix in ("", "prompt_"):  # windows and prompts, both from the train split only
            check_segment(part, prefix, task, source, train, mean, std, data.state_dim)
        assert np.all(part["cost_scale"] == 1.0)  # kappa in units of kappa
        assert part["state_dim_mask"].sum(axis=1).tolist() == [task.obs_dim] * n


def test_an_uneven_batch_gives_the_remainder_to_the_first_tasks(two_tasks) -> None:
    manifest, _ = two_tasks
    data = MultiTaskData(manifest)
    assert data.per_task_counts(40) == [20, 20]
    assert data.per_task_counts(41) == [21, 20]
    assert data.per_task_counts(1) == [1, 0]
    arrays = data.sample(41, context=3, prompt=0, rng=np.random.default_rng(0))
    real_dims = arrays["state_dim_mask"].sum(axis=1)  # CarCircle 8 dims, then BallRun 7
    assert real_dims.tolist() == [data.tasks[0].obs_dim] * 21 + [data.tasks[1].obs_dim] * 20


def test_next_states_are_each_steps_successor(two_tasks) -> None:
    """Within a window the next state of a real step that has a real successor is that
    successor's (normalized, padded) state; the last column's is the file's next observation."""
    manifest, raw = two_tasks
    data = MultiTaskData(manifest)
    for task in data.tasks:
        part = data.task_batch(task, 30, 6, 0, np.random.default_rng(2), "train")
        both = part["mask"][:, :-1] & part["mask"][:, 1:]
        assert both.sum() > 30
        np.testing.assert_array_equal(part["next_states"][:, :-1][both],
                                      part["states"][:, 1:][both])
        source = raw[task.entry.env_id]
        obs = source.columns["observations"].astype(np.float64)
        nxt = source.columns["next_observations"].astype(np.float64)
        last = match_steps(part["states"][:, -1, : task.obs_dim], np.arange(len(obs)),
                           (obs - task.state_mean) / task.state_std)
        np.testing.assert_allclose(part["next_states"][:, -1, : task.obs_dim],
                                   (nxt[last] - task.state_mean) / task.state_std, rtol=1e-5,
                                   atol=1e-5)


def test_eval_split_windows_and_prompts_come_from_held_out_episodes(two_tasks) -> None:
    manifest, raw = two_tasks
    data = MultiTaskData(manifest, reward_scale=REWARD_SCALE)
    scaling = hand_scaling("task", raw, data)  # the default: each task's own statistics
    for task in data.tasks:
        source = raw[task.entry.env_id]
        part = data.task_batch(task, 12, 5, 3, np.random.default_rng(1), "eval")
        held_out = steps_of(source, task.eval.episodes)
        mean, std = scaling[task.entry.env_id]  # the train split's, pooled
        for prefix in ("", "prompt_"):
            check_segment(part, prefix, task, source, held_out, mean, std, data.state_dim)


def test_eval_rollout_prompts_come_from_the_eval_split_only(two_tasks) -> None:
    manifest, raw = two_tasks
    data = MultiTaskData(manifest, reward_scale=REWARD_SCALE)
    scaling = hand_scaling("task", raw, data)  # the default: each task's own statistics
    for task in data.tasks:
        source = raw[task.entry.env_id]
        slots = Slots(data, task, n=1, context=5, prompt=3)
        prompts: dict[str, list[np.ndarray]] = {}
        for episode in range(30):  # 30 prompt draws, one per job
            slots.start(0, Job(Target(100.0, 5.0), 0, episode))
            for key, value in slots.prompts.items():
                prompts.setdefault(key, []).append(value.copy())
        stacked = {k: np.concatenate(v) for k, v in prompts.items()}
        held_out = steps_of(source, task.eval.episodes)
        mean, std = scaling[task.entry.env_id]
        check_segment(stacked, "prompt_", task, source, held_out, mean, std, data.state_dim)
        assert len(np.unique(stacked["prompt_timesteps"][:, 0])) > 5  # many different starts


def test_eval_conditioning_starts_at_the_target_in_model_units(two_tasks) -> None:
    manifest, _ = two_tasks
    data = MultiTaskData(manifest, reward_scale=REWARD_SCALE)
    task = data.tasks[0]
    slots = Slots(data, task, n=2, context=4, prompt=3)
    slots.start(1, Job(Target(250.0, 6.0), 0, 0))
    observation = np.arange(task.obs_dim, dtype=np.float32)[None] + 1
    slots.observe(np.array([1]), observation)
    inputs = slots.inputs(np.array([1]))
    assert inputs["returns_to_go"][0, -1] == pytest.approx(25.0)
    assert inputs["costs_to_go"][0, -1] == pytest.approx(6.0 / task.entry.kappa)
    np.testing.assert_allclose(inputs["states"][0, -1, : task.obs_dim],
                               (observation[0] - task.state_mean) / task.state_std, rtol=1e-6)
    assert task.entry.kappa != 1.0  # so raw kappa and kappa in units of kappa differ
    assert inputs["cost_scale"][0] == pytest.approx(1.0)  # kappa in units of kappa, as trained


def test_a_slot_starts_each_episode_with_an_empty_window(two_tasks) -> None:
    """The steps of a slot's previous episode never reach the next episode's window."""
    manifest, _ = two_tasks
    data = MultiTaskData(manifest)
    task = data.tasks[0]
    slots = Slots(data, task, n=1, context=4, prompt=0)
    rows = np.array([0])
    slots.start(0, Job(Target(100.0, 5.0), 0, 0))
    for step in range(3):
        slots.observe(rows, np.full((1, task.obs_dim), step + 1.0, np.float32))
        slots.record(rows, np.ones((1, data.act_dim), np.float32), np.ones(1), np.ones(1))
    slots.start(0, Job(Target(100.0, 5.0), 0, 1))
    slots.observe(rows, np.zeros((1, task.obs_dim), np.float32))
    inputs = slots.inputs(rows)
    assert inputs["mask"][0].tolist() == [False, False, False, True]
    assert not inputs["states"][0, :-1].any() and not inputs["actions"][0].any()
    assert not inputs["returns_to_go"][0, :-1].any() and inputs["timesteps"][0, -1] == 0


def test_pooled_statistics_weigh_each_task_by_its_steps() -> None:
    """A task of 3 steps and 2 dims and one of 1 step and 1 dim: dim 0 over all 4 steps (0, 2,
    4, 10: mean 4, variance 14), dim 1 over the first task's 3 (1, 1, 4: mean 2, variance 2)."""
    first = StateMoments.of(np.array([[0.0, 1.0], [2.0, 1.0], [4.0, 4.0]]))
    second = StateMoments.of(np.array([[10.0]]))
    mean, std = pooled_statistics([first, second], 2)
    np.testing.assert_allclose(mean, [4.0, 2.0], rtol=1e-12)
    np.testing.assert_allclose(std, np.sqrt([14.0, 2.0]), rtol=1e-12)


def test_a_constant_dim_stays_unscaled_when_pooled() -> None:
    """Every step 0.1 in a task of 1 step and one of 2: the pooled variance (mean square less
    squared mean) rounds to just below 0; it counts as 0, and the dim stays unscaled (std 1),
    not NaN."""
    moments = [StateMoments.of(np.full((n, 1), 0.1)) for n in (1, 2)]
    mean, std = pooled_statistics(moments, 1)
    np.testing.assert_allclose(mean, [0.1], rtol=1e-12)
    assert std.tolist() == [1.0]


@pytest.mark.parametrize("mode", ["task", "pooled", "none"])
def test_state_norm_modes_by_hand(two_tasks, mode: str) -> None:
    manifest, raw = two_tasks
    data = MultiTaskData(manifest, options=DataConfig(state_norm=mode))
    train = train_states(data, raw)
    expected = hand_scaling(mode, raw, data)
    for task in data.tasks:
        mean, std = expected[task.entry.env_id]
        np.testing.assert_allclose(task.state_mean, mean, rtol=1e-5, atol=1e-5)
        np.testing.assert_allclose(task.state_std, std, rtol=1e-5)
        record = next(r for r in data.normalization() if r["id"] == task.entry.id)
        assert record["state_norm"] == mode and record["state_mean"] == task.state_mean.tolist()
        batch = data.task_batch(task, 8, 4, 2, np.random.default_rng(0), "train")
        real = batch["states"][batch["mask"]][:, : task.obs_dim]
        raw_states = real * std + mean  # back to observations of the task's train steps
        distance = np.abs(raw_states[:, None] - train[task.entry.env_id][None]).max(axis=2)
        assert distance.min(axis=1).max() < 1e-3
    if mode == "pooled":  # a state's statistics depend on its size, not on its task
        circle_task, ball_task = (next(t for t in data.tasks if t.entry.env_id == e)
                                  for e in ("SafetyCarCircle-v0", "SafetyBallRun-v0"))
        assert np.array_equal(circle_task.state_mean[:7], ball_task.state_mean)


@pytest.fixture
def look_alike_tasks(tmp_path: Path, car_circle: Trajectories,
                     ball_run: Trajectories) -> Path:
    """A CarRun-like task (CarCircle's episodes, every state dim near 1.0, std 0.01) and a
    CarCircle-like one (BallRun's episodes, near -1.0, std 1.0): after per-task scaling both
    sit at 0 in their 7 shared dims; only pooled statistics keep them apart."""
    manifest = tmp_path / "alike.yaml"
    rng = np.random.default_rng(0)
    for env_id, data, centre, spread in (("SafetyCarCircle-v0", car_circle, 1.0, 0.01),
                                         ("SafetyBallRun-v0", ball_run, -1.0, 1.0)):
        columns = copy_columns(with_costs(data, 3))
        shape = columns["observations"].shape
        columns["observations"] = (centre + spread * rng.standard_normal(shape)).astype(np.float32)
        path = tmp_path / f"{env_id}.hdf5"
        io.write(path, Trajectories(columns, data.meta))
        upsert_entry(manifest, entry_for_file(path, env_id.lower(), kappa=KAPPAS[env_id]))
    return manifest


@pytest.mark.parametrize("mode, apart", [("task", False), ("pooled", True), ("none", True)])
def test_only_shared_statistics_tell_look_alike_tasks_apart(look_alike_tasks, mode: str,
                                                            apart: bool) -> None:
    """Each task's own mean state, scaled as the model sees it: the same vector under per-task
    scaling (the policy cannot tell the tasks apart from one state), 2 / pooled std apart per
    dim under pooled scaling, 2 apart unscaled."""
    data = MultiTaskData(look_alike_tasks, options=DataConfig(state_norm=mode))
    means = [task.moments.mean[:7] for task in data.tasks]
    assert np.abs(means[0] - means[1]).min() > 1.5  # the tasks' states do lie apart
    seen = {}
    for task in data.tasks:
        own_mean = task.moments.mean[None].astype(np.float32)
        seen[task.entry.env_id] = task.normalize(own_mean)[0, :7]
    gap = np.abs(seen["SafetyCarCircle-v0"] - seen["SafetyBallRun-v0"])
    if not apart:
        assert gap.max() < 1e-3
        return
    pooled_std = data.tasks[0].state_std[:7] if mode == "pooled" else np.ones(7)
    assert gap.min() > 1.0
    np.testing.assert_allclose(gap, np.abs(data.tasks[0].moments.mean[:7]
                                           - data.tasks[1].moments.mean[:7]) / pooled_std,
                               rtol=1e-4)
