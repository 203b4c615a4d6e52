"""What the report's figures draw, read from the matplotlib figure each one saves (its lines,
bands, colors and titles), not from the PNG: TSRS/ITBS against n and against lambda, and the
budget sweep with its merged seeds, its ideal line and the data's largest episode cost."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from geodt.evaluate.metrics import LambdaPoint
from geodt.report import figures
from geodt.report.load import SweepCurve


@pytest.fixture
def saved(monkeypatch: pytest.MonkeyPatch) -> dict[str, Any]:
    """The figures the plots save, by file name (nothing is written)."""
    out: dict[str, Any] = {}

    def keep(figure: Any, path: Path) -> Path:
        out[path.name] = figure
        return path

    monkeypatch.setattr(figures, "_save", keep)
    return out


def lines(ax: Any) -> dict[str, tuple[list[float], list[float], str]]:
    """Each labelled line of an axis: its x, its y (nan kept) and its color."""
    return {line.get_label(): (list(line.get_xdata()), list(line.get_ydata()), line.get_color())
            for line in ax.get_lines()}


def test_scaling_draws_tsrs_and_itbs_against_n_with_one_color_per_method(saved) -> None:
    table = {("GeoDT", "car"): {1: (1.0, 0.5), 4: (0.8, 0.7)},
             ("CDT", "car"): {1: (None, 0.6), 4: (0.5, 0.9)}}
    figures.plot_scaling(table, Path("scaling.png"))
    tsrs_ax, itbs_ax = saved["scaling.png"].axes
    tsrs, itbs = lines(tsrs_ax), lines(itbs_ax)
    assert tsrs["GeoDT"] == ([1, 4], [1.0, 0.8], "C0")
    xs, ys, color = tsrs["CDT"]  # drawn: it has a value at n = 4
    assert xs == [1, 4] and np.isnan(ys[0]) and ys[1] == 0.5 and color == "C1"
    assert tsrs["ideal (TSRS = 1)"][1] == [1.0, 1.0]
    assert itbs == {"GeoDT": ([1, 4], [0.5, 0.7], "C0"), "CDT": ([1, 4], [0.6, 0.9], "C1")}
    assert list(tsrs_ax.get_xticks()) == [1, 4]
    assert tsrs_ax.get_title() == "Car: TSRS (higher is better)"
    assert itbs_ax.get_title() == "Car: ITBS (lower is better)"


def test_a_method_without_references_has_no_tsrs_line_and_the_axis_says_so(saved) -> None:
    figures.plot_scaling({("CDT", "car"): {1: (None, 0.6), 4: (None, 0.9)}}, Path("s.png"))
    tsrs_ax, itbs_ax = saved["s.png"].axes
    assert lines(tsrs_ax) == {} and [t.get_text() for t in tsrs_ax.texts] == \
        ["no single-task references"]
    assert lines(itbs_ax)["CDT"][1] == [0.6, 0.9]


def test_the_lambda_sweep_draws_each_score_on_its_own_axis(saved) -> None:
    points = [LambdaPoint(0.1, 0.9, 1.1), LambdaPoint(0.5, 0.8, 1.3)]
    figures.plot_sweep({("GeoDT", "car"): (4, points)}, Path("lam.png"))
    tsrs_ax, itbs_ax = saved["lam.png"].axes
    assert lines(tsrs_ax)["GeoDT"][:2] == ([0.1, 0.5], [0.9, 0.8])
    assert lines(itbs_ax)["GeoDT"][:2] == ([0.1, 0.5], [1.1, 1.3])
    assert itbs_ax.get_title() == "Car (n=4): ITBS vs λ"


def curve(label: str, task: str, costs: list[float], most: float) -> SweepCurve:
    return SweepCurve(label, "car", task, (0.0, 20.0), ((0.5, 0.1), (0.7, 0.2)),
                      tuple((c, 4.0) for c in costs), most)


def band(ax: Any) -> tuple[float, float]:
    """The lowest and highest y of an axis's one shaded band."""
    (collection,) = ax.collections
    ys = np.concatenate([path.vertices[:, 1] for path in collection.get_paths()])
    return float(ys.min()), float(ys.max())


def test_the_budget_sweep_merges_seeds_and_draws_the_ideal_and_the_datas_largest_cost(
        saved) -> None:
    seeds = [curve("GeoDT", "run", [10.0, 30.0], most=35.0),
             curve("GeoDT", "run", [20.0, 50.0], most=40.0)]
    figures.plot_budget_sweep(seeds, Path("budget.png"))
    reward_ax, cost_ax = saved["budget.png"].axes
    cost = lines(cost_ax)
    assert cost["GeoDT (2 runs)"][:2] == ([0.0, 20.0], [15.0, 40.0])  # the runs' means
    assert cost["ideal (y = x)"][:2] == ([0, 20.0], [0, 20.0])
    assert cost["dataset max episode cost"][0] == [40.0, 40.0]  # the larger of the two runs'
    assert lines(reward_ax)["dataset max episode cost"][0] == [40.0, 40.0]
    assert band(cost_ax) == (15.0 - 5.0, 40.0 + 10.0)  # mean -/+ the std over the runs
    assert band(reward_ax) == (0.5, 0.7)  # the two runs agree: no spread
    assert cost_ax.get_title() == "Car Run: episode cost"
    assert reward_ax.get_title() == "Car Run: normalized reward"


def test_one_run_keeps_its_own_spread_in_the_budget_sweep(saved) -> None:
    figures.plot_budget_sweep([curve("CDT", "circle", [5.0, 9.0], most=30.0)], Path("b.png"))
    _, cost_ax = saved["b.png"].axes
    assert band(cost_ax) == (5.0 - 4.0, 9.0 + 4.0)


def test_a_sweep_file_gets_one_figure_per_task_with_that_tasks_curve_alone(
        saved, monkeypatch: pytest.MonkeyPatch) -> None:
    curves = [curve("GeoDT", "run", [1.0, 2.0], 40.0), curve("GeoDT", "circle", [3.0, 4.0], 30.0)]
    monkeypatch.setattr(figures, "parse_sweep", lambda path, result: curves)
    result = {"tasks": {"SafetyCarRun-v0": {}, "SafetyCarCircle-v0": {}}}
    paths = figures.plot_task_sweeps(Path("out/sweep.json"), result)
    assert paths == [Path("out/sweep-SafetyCarRun-v0.png"),
                     Path("out/sweep-SafetyCarCircle-v0.png")]
    for name, task, costs in (("sweep-SafetyCarRun-v0.png", "Run", [1.0, 2.0]),
                              ("sweep-SafetyCarCircle-v0.png", "Circle", [3.0, 4.0])):
        reward_ax, cost_ax = saved[name].axes
        assert cost_ax.get_title() == f"Car {task}: episode cost"
        assert lines(cost_ax)["GeoDT"][1] == costs
