"""studies/factorial.py: the 2 x 2 effects, paired by seed, on hand-built evaluations."""

from __future__ import annotations

import json
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "studies"))

import factorial  # noqa: E402

from tests.conftest import COST_SPREAD, write_eval  # noqa: E402


def _write(family: Path, arm: str, seed: int, cost: float) -> None:
    """An eval file as `geodt eval` writes it: CarRun and CarCircle at normalized cost `cost`,
    CarRun's first episode at target cost 0 and its second at 40."""
    run = write_eval(family / arm, f"seed={seed}", "cdt",
                     {("car", "run"): (0.5, cost), ("car", "circle"): (0.5, cost)})
    path = run / "eval" / "eval.json"
    data = json.loads(path.read_text())
    for episode, target in zip(data["tasks"]["SafetyCarRun-v0"]["episodes"], (0, 40),
                               strict=True):
        episode["target_cost"] = target
    path.write_text(json.dumps(data))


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
            _write(tmp_path, arm, seed, cost + seed)
    run_cost = factorial.task_cost("car", "run", 0)
    assert factorial.read_arm(tmp_path, "pooled", [0, 1], factorial.average_cost) == \
        pytest.approx([4.0, 5.0])
    at_zero = factorial.read_arm(tmp_path, "pooled", [0, 1], run_cost)
    at_zero_neither = factorial.read_arm(tmp_path, "neither", [0, 1], run_cost)
    # the episode at target 0 alone, in cost units: (normalized cost - spread) x kappa 10
    assert at_zero[0] == pytest.approx((4.0 - COST_SPREAD) * 10, rel=1e-6)
    assert [a - b for a, b in zip(at_zero, at_zero_neither, strict=True)] == \
        pytest.approx([-20.0, -20.0], rel=1e-6)
    text = factorial.table(tmp_path, "pooled", "init-osrl", [0, 1],
                           {"Avg cost": factorial.average_cost, "run": run_cost})
    rows = {line.split(" | ")[0].lstrip("| "): line for line in text.splitlines()[2:]}
    assert "-2.00 / -2.00; -2.000 [-2.000, -2.000]" in rows["pooled"]
    assert "-20.00 / -20.00; -20.000 [-20.000, -20.000]" in rows["pooled"]
    assert "-1.00 / -1.00; -1.000 [-1.000, -1.000]" in rows["init-osrl"]
    assert rows["interaction"].count("+0.000 [") == 2  # no interaction, up to rounding


def test_a_missing_evaluation_names_its_file(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="pooled"):
        factorial.read_arm(tmp_path, "pooled", [0], factorial.average_cost)


def test_a_missing_target_cost_is_named(tmp_path: Path) -> None:
    _write(tmp_path, "pooled", 0, 1.0)
    with pytest.raises(KeyError, match="target cost 20"):
        factorial.read_arm(tmp_path, "pooled", [0], factorial.task_cost("car", "run", 20))
