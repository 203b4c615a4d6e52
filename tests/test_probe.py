"""`collect.probe`: a run's latest policy replayed with its action noise and at its mean."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import torch as th

from geodt.collect.envs import ReproducibleEnv
from geodt.collect.job import JobSpec, PPOSettings, load_checkpoint, run_job
from geodt.collect.probe import load_run_policy, play, probe_run


@pytest.fixture(scope="module")
def trained_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real BallRun run of 512 steps (100-step episodes), its checkpoint written."""
    folder = tmp_path_factory.mktemp("probe") / "limit-5-seed-0"
    run_job(JobSpec(run_id="limit-5-seed-0", env_id="SafetyBallRun-v0", seed=0,
                    total_steps=512, run_dir=str(folder), threshold=5.0, n_envs=2,
                    ppo=PPOSettings(n_steps=128, batch_size=128, n_epochs=2)))
    return folder


def test_the_probe_replays_the_checkpoint_policy(trained_run: Path) -> None:
    result = probe_run(trained_run, episodes=2, seed=3)
    saved = load_checkpoint(trained_run / "checkpoint.pt")["policy"]["log_std"]
    assert list(result["std"].values()) == pytest.approx(th.exp(saved).tolist())
    for name in ("sampled", "mean"):
        played = result[name]
        assert played["length"] == 100 and played["ended early"] == 0.0  # Ball never dies
        terms = [v for k, v in played.items() if k.startswith("cost_")]
        # a step's cost is min(1, sum of its terms): at least the largest term, at most the sum
        assert max(terms, default=0.0) <= played["cost"] <= sum(terms) + 1e-9
    # noise moves the ball: sampled and mean actions give different episodes
    assert result["sampled"]["return"] != result["mean"]["return"]
    assert probe_run(trained_run, episodes=2, seed=3) == result  # seeded: repeatable


def test_play_averages_each_term_over_every_episode(trained_run: Path) -> None:
    """Three episodes played together give the mean of the same three played one by one, a
    cost term one of them never reported counting 0 there."""
    model, spec = load_run_policy(trained_run)
    env = ReproducibleEnv(spec.env_id, 0)
    model.set_random_seed(0)
    singles = [play(model, env, 1, deterministic=False) for _ in range(3)]
    env = ReproducibleEnv(spec.env_id, 0)
    model.set_random_seed(0)
    together = play(model, env, 3, deterministic=False)
    assert set(together) == {key for single in singles for key in single}
    for key, value in together.items():
        assert value == pytest.approx(sum(single.get(key, 0.0) for single in singles) / 3), key


def test_the_probe_command_prints_both_lines(trained_run: Path) -> None:
    out = subprocess.run([sys.executable, "-m", "geodt.collect.probe", str(trained_run),
                          "--episodes", "1"], capture_output=True, text=True, check=True).stdout
    assert "action std" in out
    assert "  sampled: return" in out and "  mean: return" in out


def test_the_mean_action_ignores_the_sampling_seed(trained_run: Path) -> None:
    """"mean" takes the policy's mean action (the sampling seed changes nothing), "sampled"
    draws from it (another seed, other episodes)."""
    model, spec = load_run_policy(trained_run)

    def episode(deterministic: bool, sampling_seed: int) -> dict[str, float]:
        env = ReproducibleEnv(spec.env_id, 0)
        model.set_random_seed(sampling_seed)
        return play(model, env, 1, deterministic)

    assert episode(True, 1) == episode(True, 2)
    assert episode(False, 1) != episode(False, 2)


def test_a_folder_that_is_not_a_run_is_refused_in_one_line(tmp_path: Path) -> None:
    done = subprocess.run([sys.executable, "-m", "geodt.collect.probe", str(tmp_path)],
                          capture_output=True, text=True)
    assert done.returncode == 1
    assert done.stderr.strip() == (
        f"error: {tmp_path / 'config.json'}: no such file; expected a run folder "
        "(<sweep>/runs/<run id>) that has written a checkpoint")
