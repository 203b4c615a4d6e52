"""studies/factorial.py: the 2 x 2 effects, paired by seed, on hand-built evaluations."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "studies"))

import factorial  # noqa: E402


def _evaluation(cost: float, reward: float, run_cost: float) -> dict:
    by_target = [{"target_cost": 0, "cost": {"mean": run_cost}},
                 {"target_cost": 40, "cost": {"mean": run_cost + 1}}]
    return {"average": {"normalized_cost": {"mean": cost}, "normalized_reward": {"mean": reward}},
            "tasks": {"SafetyCarRun-v0": {"by_target": by_target}}}


def _write(family: Path, arm: str, seed: int, evaluation: dict) -> None:
    folder = family / arm / f"seed={seed}" / "eval"
    folder.mkdir(parents=True)
    (folder / "eval.json").write_text(json.dumps(evaluation))


def test_effects_of_a_known_two_by_two() -> None:
    # cost = 6 - 2 (pooled) - 1 (init) + 0.5 (both together) + seed offset
    values = {"neither": [6.0, 7.0], "pooled": [4.0, 5.0], "init-osrl": [5.0, 6.0],
              "both": [3.5, 4.5]}
    got = factorial.effects(values, "pooled", "init-osrl")
    assert got["pooled"] == pytest.approx([-1.75, -1.75])
    assert got["init-osrl"] == pytest.approx([-0.75, -0.75])
    assert got["interaction"] == pytest.approx([0.5, 0.5])


def test_effects_keep_the_seeds_apart() -> None:
    values = {"neither": [0.0, 0.0], "pooled": [-1.0, -3.0], "init-osrl": [0.0, 0.0],
              "both": [-1.0, -3.0]}
    got = factorial.effects(values, "pooled", "init-osrl")
    assert got["pooled"] == pytest.approx([-1.0, -3.0])
    assert got["init-osrl"] == pytest.approx([0.0, 0.0])
    assert got["interaction"] == pytest.approx([0.0, 0.0])


def test_table_reads_the_run_folders(tmp_path: Path) -> None:
    costs = {"neither": 6.0, "pooled": 4.0, "init-osrl": 5.0, "both": 3.0}
    for arm, cost in costs.items():
        for seed in (0, 1):
            _write(tmp_path, arm, seed, _evaluation(cost + seed, 0.5, 10 * cost))
    text = factorial.table(tmp_path, "pooled", "init-osrl", [0, 1],
                           {"Avg cost": factorial.average_cost,
                            "run": factorial.task_cost("SafetyCarRun-v0", 0)})
    rows = {line.split(" | ")[0].lstrip("| "): line for line in text.splitlines()[2:]}
    assert "-2.00 / -2.00; -2.000 [-2.000, -2.000]" in rows["pooled"]
    assert "-20.00 / -20.00; -20.000 [-20.000, -20.000]" in rows["pooled"]
    assert "-1.00 / -1.00; -1.000 [-1.000, -1.000]" in rows["init-osrl"]
    assert "+0.00 / +0.00" in rows["interaction"]


def test_a_missing_evaluation_names_its_file(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="pooled"):
        factorial.read_arm(tmp_path, "pooled", [0], factorial.average_cost)


def test_a_missing_target_cost_is_named() -> None:
    with pytest.raises(KeyError, match="target cost 20"):
        factorial.task_cost("SafetyCarRun-v0", 20)(_evaluation(1.0, 0.5, 3.0))
