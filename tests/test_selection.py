"""How best.pt is chosen (`train.select`): by the eval-split nll, or by rollouts."""

from __future__ import annotations

import csv
import inspect
from pathlib import Path
from types import SimpleNamespace

import pytest
import torch

from geodt.dataset.errors import ManifestError
from geodt.evaluate.runner import evaluate, load_run
from geodt.evaluate.selection import rollout_values
from geodt.train.config import resolve
from geodt.train.selection import SELECT_SEED_OFFSET, Score, check_selection, rollout_key
from geodt.train.trainer import train_with_overrides
from tests.conftest import cli_error, make_manifest, tiny_sections


def eval_rows(run: Path) -> list[dict[str, float]]:
    with (run / "eval.csv").open(newline="") as handle:
        return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(handle)]


def best_of(run: Path) -> Score:
    score = Score.from_dict(torch.load(run / "best.pt", weights_only=False)["best"])
    assert score is not None
    return score


def test_loss_selection_ranks_by_nll_alone() -> None:
    low_nll = Score(10, {"nll": 1.0, "loss": 5.0}, (1.0,))
    assert low_nll.better_than(None)
    assert low_nll.better_than(Score(20, {"nll": 2.0, "loss": 3.0}, (2.0,)))
    assert not Score(30, {"nll": 1.0}, (1.0,)).better_than(low_nll)  # a tie keeps the earlier


def test_rollout_key_prefers_safe_then_reward() -> None:
    safe_low, safe_high = rollout_key(0.2, 0.3), rollout_key(0.95, 0.6)
    unsafe_rich, unsafe_less = rollout_key(1.5, 0.9), rollout_key(1.2, 0.1)
    assert safe_high < safe_low  # both safe: the higher reward
    assert safe_low < unsafe_less < unsafe_rich  # safe first; unsafe: the lower cost
    assert rollout_key(1.2, 0.5) < unsafe_less  # same cost: the higher reward


def test_best_pt_is_the_lowest_eval_nll(tmp_path: Path, car_files) -> None:
    manifest = make_manifest(tmp_path, car_files, **tiny_sections(steps=120))
    result = train_with_overrides(manifest, [], out=tmp_path / "run")
    rows = eval_rows(tmp_path / "run")
    by_nll = min(rows, key=lambda r: r["nll"])
    by_loss = min(rows, key=lambda r: r["loss"])
    # The eval nll overfits after ~60 steps while the total (nll + alpha * act_dim + L_geo)
    # still falls (seed 0: lowest at 60 and 120), so the two rules pick different steps.
    assert by_nll["step"] < by_loss["step"]
    best = best_of(tmp_path / "run")
    assert best.step == by_nll["step"] and best.values["nll"] == pytest.approx(by_nll["nll"])
    assert result.best == best
    assert torch.load(tmp_path / "run" / "best.pt", weights_only=False)["step"] == best.step


def test_rollout_selection_scores_as_geodt_eval(tmp_path: Path, car_files) -> None:
    sections = tiny_sections("cdt", steps=20, eval_every=10, select="rollout",
                             select_episodes=2)
    manifest = make_manifest(tmp_path, car_files, **sections)
    train_with_overrides(manifest, [], out=tmp_path / "run", rollout_scorer=rollout_values)
    rows = eval_rows(tmp_path / "run")
    assert [r["step"] for r in rows] == [10, 20] and {"reward", "cost", "nll"} <= set(rows[0])
    chosen = min(rows, key=lambda r: rollout_key(r["cost"], r["reward"]))
    best = best_of(tmp_path / "run")
    assert best.step == chosen["step"]
    # the same episodes as geodt eval of best.pt with the selection's seed and two episodes
    # (each its own), both scores normalized as geodt eval's (a raw cost differs: kappa 10)
    result = evaluate(load_run(tmp_path / "run", "best"), seeds=[SELECT_SEED_OFFSET],
                      episodes=2, n_envs=2)
    assert result["average"]["normalized_reward"]["mean"] == pytest.approx(chosen["reward"])
    assert result["average"]["normalized_cost"]["mean"] == pytest.approx(chosen["cost"])


def test_rollout_selection_needs_a_scorer_of_rollouts(tmp_path: Path,
                                                     car_files) -> None:
    # the trainer sits below evaluation: its caller hands it the rollouts (geodt train does)
    manifest = make_manifest(tmp_path, car_files, **tiny_sections("cdt", steps=10,
                                                                  select="rollout"))
    with pytest.raises(ValueError, match="train.select=rollout: the trainer needs a "
                                         "rollout_scorer"):
        train_with_overrides(manifest, [], out=tmp_path / "run")
    assert not (tmp_path / "run" / "last.pt").exists()


def test_bad_selection_settings_are_one_error(tmp_path: Path, car_files) -> None:
    with pytest.raises(ManifestError, match="train.select.*expected one of loss, rollout"):
        resolve({}, ["train.select=reward"])
    with pytest.raises(ManifestError, match="train.select_episodes.*expected >= 1"):
        resolve({}, ["train.select_episodes=0"])
    manifest = make_manifest(tmp_path, car_files, **tiny_sections(steps=10))
    cli_error(["train", "--manifest", manifest, "--out", tmp_path / "run", "--set",
               "train.select=best"], "car.yaml", "train.select")


@pytest.mark.parametrize("reward_range", [(5.0, 5.0), (6.0, 5.0)])
def test_rollout_selection_refuses_a_reward_range_without_width(
        tmp_path: Path, reward_range: tuple[float, float]) -> None:
    """Eq. 20 divides by r_max - r_min: an empty or reversed range is refused by name."""
    entry = SimpleNamespace(id="car-run", reward_range=reward_range)
    data = SimpleNamespace(tasks=[SimpleNamespace(entry=entry)],
                           manifest=SimpleNamespace(path=tmp_path / "car.yaml"))
    with pytest.raises(ManifestError, match="car-run.reward_range.*needs r_max > r_min"):
        check_selection("rollout", data, rollout_values)
    check_selection("loss", data, None)  # the loss needs no reward range


def test_selection_episodes_are_apart_from_geodt_evals() -> None:
    """The selection's episodes never reuse `geodt eval`'s seeds (0, 1, 2 by default), so a
    checkpoint is not chosen on the episodes it is then scored on."""
    eval_seeds = inspect.signature(evaluate).parameters["seeds"].default
    assert tuple(eval_seeds) == (0, 1, 2)
    assert all(SELECT_SEED_OFFSET + seed not in eval_seeds for seed in range(1000))


def test_rollout_scores_normalize_each_tasks_episodes_then_average_the_tasks(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """Per task: jobs at (r_max, kappa) with the selection's seed, one episode index each, as
    many envs as episodes; the score is the mean over tasks of each task's mean normalized
    reward and cost. The rollouts are replaced by fixed outcomes (the episodes of real ones are
    compared with `geodt eval` above, where a tiny run costs 0)."""
    from types import SimpleNamespace

    import geodt.evaluate.selection as selection
    from geodt.evaluate.rollout import Job, Target

    tasks = [SimpleNamespace(entry=SimpleNamespace(reward_range=(0.0, 100.0), kappa=10.0)),
             SimpleNamespace(entry=SimpleNamespace(reward_range=(50.0, 150.0), kappa=1.0))]
    outcomes = [[(50.0, 5.0), (100.0, 15.0)], [(100.0, 0.0), (150.0, 4.0)]]
    calls: list[tuple[list[Job], int]] = []

    def fixed_rollout(policy, data, task, jobs, n_envs, context, prompt_length):
        calls.append((jobs, n_envs))
        return [SimpleNamespace(returns=r, cost=c) for r, c in outcomes[tasks.index(task)]]

    monkeypatch.setattr(selection, "rollout", fixed_rollout)
    monkeypatch.setattr(selection, "Policy", lambda model, device: None)
    config = SimpleNamespace(train=SimpleNamespace(select_episodes=2, seed=3),
                             model=SimpleNamespace(context=10), prompt=SimpleNamespace(length=5))
    trainer = SimpleNamespace(config=config, model=None, device="cpu",
                              data=SimpleNamespace(tasks=tasks))
    values = selection.rollout_values(trainer)
    assert values["reward"] == pytest.approx((0.75 + 0.75) / 2)
    assert values["cost"] == pytest.approx((1.0 + 2.0) / 2, rel=1e-6)
    assert calls[0] == ([Job(Target(100.0, 10.0), SELECT_SEED_OFFSET + 3, e) for e in (0, 1)],
                        2)
    assert calls[1][0][0].target == Target(150.0, 1.0)
