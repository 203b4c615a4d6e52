"""Learning curves of the long comparison (report/curves.py): per-step summaries over seeds, the
trapezoid mean, the seed-paired bootstrap, the comparison, its tables and the figure."""

from __future__ import annotations

from pathlib import Path

import pytest

from geodt.report.curves import (
    Comparison,
    CurvePoint,
    CurveStat,
    Interval,
    area_under_curve,
    compare,
    curve_summary,
    curve_tables,
    paired_bootstrap,
    plot_learning_curves,
)

# (label, seed) -> step -> (reward, cost), all on the car family. GeoDT's seed 2 and CDT's seed
# 3 have no partner, and only CDT has step 60: values that would show if they were used.
RUNS: dict[tuple[str, int], dict[int, tuple[float, float]]] = {
    ("GeoDT", 0): {0: (0.0, 2.0), 10: (0.6, 1.0), 30: (0.9, 0.5)},
    ("GeoDT", 1): {0: (0.0, 2.0), 10: (0.3, 1.5), 30: (0.7, 0.5)},
    ("GeoDT", 2): {0: (9.0, 9.0), 10: (9.0, 9.0), 30: (9.0, 9.0)},
    ("CDT", 0): {0: (0.0, 1.0), 10: (0.3, 1.0), 30: (0.5, 1.0), 60: (5.0, 5.0)},
    ("CDT", 1): {0: (0.0, 1.0), 10: (0.3, 1.0), 30: (0.5, 1.0), 60: (5.0, 5.0)},
    ("CDT", 3): {0: (9.0, 9.0), 10: (9.0, 9.0), 30: (9.0, 9.0), 60: (9.0, 9.0)},
}


def points_of(runs: dict[tuple[str, int], dict[int, tuple[float, float]]],
              family: str = "car") -> list[CurvePoint]:
    return [CurvePoint(label, family, seed, step, reward, cost)
            for (label, seed), curve in runs.items() for step, (reward, cost) in curve.items()]


# --- curve_summary ------------------------------------------------------------------------------


def test_summary_is_the_mean_and_population_std_over_seeds() -> None:
    points = [CurvePoint("GeoDT", "car", 0, 10, 0.25, 0.5),
              CurvePoint("GeoDT", "car", 1, 10, 0.75, 1.5),
              CurvePoint("GeoDT", "car", 1, 20, 0.5, 1.0),
              CurvePoint("CDT", "car", 4, 10, 0.125, 0.25)]
    summary = curve_summary(points)
    assert list(summary) == [("GeoDT", "car"), ("CDT", "car")]
    assert summary[("GeoDT", "car")] == {10: CurveStat(0.5, 0.25, 1.0, 0.5, (0, 1)),
                                         20: CurveStat(0.5, 0.0, 1.0, 0.0, (1,))}
    assert summary[("CDT", "car")] == {10: CurveStat(0.125, 0.0, 0.25, 0.0, (4,))}


def test_summary_refuses_a_point_given_twice() -> None:
    point = CurvePoint("GeoDT", "car", 0, 10, 0.25, 0.5)
    with pytest.raises(ValueError, match="two points for GeoDT on car, seed 0, step 10"):
        curve_summary([point, point])


# --- area_under_curve ---------------------------------------------------------------------------


def test_area_of_a_piecewise_linear_curve() -> None:
    assert area_under_curve([0, 10, 30], [0.0, 1.0, 1.0]) == pytest.approx((5 + 20) / 30)
    assert area_under_curve([0, 10, 30], [0.0, 0.6, 0.9]) == pytest.approx(18 / 30)


def test_area_of_a_constant_curve_and_of_one_point() -> None:
    assert area_under_curve([3000, 6000, 24000], [0.7, 0.7, 0.7]) == pytest.approx(0.7)
    assert area_under_curve([3000], [0.4]) == 0.4


@pytest.mark.parametrize("steps", [[0, 10, 10], [0, 30, 10]])
def test_area_refuses_steps_that_do_not_increase(steps: list[int]) -> None:
    named = ", ".join(map(str, steps))
    with pytest.raises(ValueError, match=rf"strictly increasing, got \[{named}\]"):
        area_under_curve(steps, [0.0, 1.0, 2.0])


def test_area_refuses_mismatched_or_empty_input() -> None:
    with pytest.raises(ValueError, match="2 steps but 3 values"):
        area_under_curve([0, 10], [0.0, 1.0, 2.0])
    with pytest.raises(ValueError, match="no points"):
        area_under_curve([], [])


# --- paired_bootstrap ---------------------------------------------------------------------------


def test_bootstrap_of_equal_differences_is_a_point() -> None:
    assert paired_bootstrap([0.25] * 5) == Interval(0.25, 0.25, 0.25, 5)


def test_bootstrap_of_one_difference() -> None:
    assert paired_bootstrap([0.7]) == Interval(0.7, 0.7, 0.7, 1)


def test_bootstrap_refuses_no_differences() -> None:
    with pytest.raises(ValueError, match="no differences"):
        paired_bootstrap([])


def test_bootstrap_interval_contains_the_mean() -> None:
    interval = paired_bootstrap([-1.0, 0.0, 1.0, 2.0, 3.0])
    assert interval.mean == 1.0 and interval.n == 5
    assert interval.low < interval.mean < interval.high


def test_bootstrap_resamples_with_replacement() -> None:
    """Two differences: the resampled means are 0, 0.5 and 1 with probabilities 1/4, 1/2, 1/4,
    so the 95% interval runs from 0 to 1 (without replacement every mean would be 0.5)."""
    assert paired_bootstrap([0.0, 1.0]) == Interval(0.5, 0.0, 1.0, 2)


def test_bootstrap_bounds_are_the_two_tail_quantiles_of_the_level() -> None:
    """Differences (0, 0, 1): a resample's mean is 0, 1/3, 2/3 or 1 with probabilities 8/27,
    12/27, 6/27 and 1/27, so 96.3% of the draws lie at or below 2/3. The 97.5% quantile (level
    0.95's upper tail) is therefore 1 and the 95% one (level 0.9's) is 2/3; the lower bounds are
    the 2.5% and 5% quantiles, both 0 (29.6% of the draws)."""
    assert paired_bootstrap([0.0, 0.0, 1.0], level=0.95) == Interval(1 / 3, 0.0, 1.0, 3)
    assert paired_bootstrap([0.0, 0.0, 1.0], level=0.9) == Interval(1 / 3, 0.0, 2 / 3, 3)
    assert paired_bootstrap([0.0, 1.0, 1.0], level=0.9) == Interval(2 / 3, 1 / 3, 1.0, 3)


def test_bootstrap_is_reproducible_with_a_fixed_seed() -> None:
    differences = [0.1, -0.3, 0.4, 0.2, 0.0, 0.5]
    assert paired_bootstrap(differences, seed=7) == paired_bootstrap(differences, seed=7)
    assert paired_bootstrap(differences, seed=7) != paired_bootstrap(differences, seed=8)


def test_bootstrap_interval_widens_with_the_spread() -> None:
    """The same resamples of differences spread three times as far around the same mean give
    an interval three times as wide."""
    narrow_values = [0.0, 1.0, 2.0, 3.0, 4.0]
    narrow = paired_bootstrap(narrow_values)
    wide = paired_bootstrap([2 + 3 * (v - 2) for v in narrow_values])
    assert narrow.mean == wide.mean == 2.0
    assert narrow.high - narrow.low > 0
    assert wide.high - wide.low == pytest.approx(3 * (narrow.high - narrow.low))


# --- compare ------------------------------------------------------------------------------------


def test_compare_pairs_the_shared_seeds_at_the_last_shared_step() -> None:
    comparison = compare(points_of(RUNS), "GeoDT", "CDT", "car")
    assert comparison.seeds == (0, 1) and comparison.steps == (0, 10, 30)
    assert (comparison.first, comparison.second, comparison.family) == ("GeoDT", "CDT", "car")
    # step 30: rewards 0.9 − 0.5 and 0.7 − 0.5, costs 0.5 − 1.0 for both seeds
    assert comparison.reward.mean == pytest.approx(0.3) and comparison.reward.n == 2
    assert (comparison.reward.low, comparison.reward.high) == pytest.approx((0.2, 0.4))
    assert comparison.cost == Interval(-0.5, -0.5, -0.5, 2)
    # areas over (0, 10, 30): GeoDT 18/30 and 11.5/30, CDT 9.5/30 for both seeds
    assert comparison.auc_reward.mean == pytest.approx((8.5 + 2.0) / 2 / 30)
    assert (comparison.auc_reward.low, comparison.auc_reward.high) == pytest.approx(
        (2.0 / 30, 8.5 / 30))
    # cost areas: GeoDT 30/30 and 37.5/30, CDT 1.0
    assert comparison.auc_cost.mean == pytest.approx(0.125)


def test_compare_is_first_minus_second() -> None:
    forward = compare(points_of(RUNS), "GeoDT", "CDT", "car")
    backward = compare(points_of(RUNS), "CDT", "GeoDT", "car")
    assert backward.reward.mean == pytest.approx(-0.3)
    assert backward.auc_cost.mean == pytest.approx(-forward.auc_cost.mean)
    assert (backward.reward.low, backward.reward.high) == pytest.approx((-0.4, -0.2))


def test_compare_drops_a_seed_missing_at_one_shared_step() -> None:
    runs = {key: dict(curve) for key, curve in RUNS.items()}
    del runs[("GeoDT", 1)][10]
    comparison = compare(points_of(runs), "GeoDT", "CDT", "car")
    assert comparison.seeds == (0,) and comparison.steps == (0, 10, 30)
    reward = comparison.reward
    assert reward.n == 1 and reward.low == reward.mean == reward.high == pytest.approx(0.4)


def test_compare_uses_only_the_family_asked() -> None:
    points = points_of(RUNS) + points_of({("GeoDT", 0): {30: (-5.0, -5.0)},
                                          ("CDT", 0): {30: (5.0, 5.0)}}, family="ball")
    assert compare(points, "GeoDT", "CDT", "car").reward.mean == pytest.approx(0.3)
    assert compare(points, "GeoDT", "CDT", "ball").reward == Interval(-10.0, -10.0, -10.0, 1)


def test_compare_refuses_without_a_shared_step_or_seed() -> None:
    with pytest.raises(ValueError, match="GeoDT − PDT on car: no training step evaluated for"):
        compare(points_of(RUNS), "GeoDT", "PDT", "car")
    with pytest.raises(ValueError, match="no training step"):
        compare(points_of(RUNS), "GeoDT", "CDT", "ball")
    apart = points_of({("GeoDT", 0): {10: (0.5, 0.5)}, ("CDT", 1): {10: (0.5, 0.5)}})
    with pytest.raises(ValueError, match=r"no training seed evaluated for both at every shared "
                                         r"step \[10\]"):
        compare(apart, "GeoDT", "CDT", "car")
    with pytest.raises(ValueError, match="itself"):
        compare(points_of(RUNS), "GeoDT", "GeoDT", "car")


# --- curve_tables -------------------------------------------------------------------------------


def test_curve_tables_cells() -> None:
    points = [CurvePoint("CDT", "car", 4, 10, 0.125, 0.25),
              CurvePoint("GeoDT", "car", 0, 10, 0.25, 0.5),
              CurvePoint("GeoDT", "car", 1, 10, 0.75, 1.5),
              CurvePoint("GeoDT", "car", 1, 20, 0.5, 1.0),
              CurvePoint("GeoDT", "ball", 0, 10, 0.5, 0.5)]
    comparison = Comparison("GeoDT", "CDT", "car", (0, 1), (10, 20),
                            reward=Interval(0.3, 0.2, 0.4, 2), cost=Interval(-0.5, -0.75, -0.25, 2),
                            auc_reward=Interval(0.175, 0.0667, 0.25, 2),
                            auc_cost=Interval(0.0, 0.0, 0.0, 2), level=0.95)
    car, ball, comparisons = curve_tables(points, [comparison])
    assert car.title == "Learning curves on Car" and ball.title == "Learning curves on Ball"
    assert car.headers == ["Method", "Reward", "Cost", "Reward", "Cost"]
    assert car.groups == [[("", 1), ("Step 10", 2), ("Step 20", 2)]]
    assert [[c.text for c in row] for row in car.rows] == [
        ["GeoDT", "0.500 ± 0.250", "1.000 ± 0.500", "0.500", "1.000"],
        ["CDT", "0.125", "0.250", "–", "–"]]
    assert [[c.text for c in row] for row in ball.rows] == [["GeoDT", "0.500", "0.500"]]
    assert "population std over the training seeds" in car.note and "not evaluated" in car.note
    assert comparisons.headers == ["Comparison", "Seeds", "Reward diff", "Cost diff",
                                   "Reward diff", "Cost diff"]
    assert comparisons.groups == [[("", 2), ("Last shared step", 2),
                                   ("AUC over the shared steps", 2)]]
    assert [[c.text for c in row] for row in comparisons.rows] == [
        ["GeoDT − CDT (car)", "2", "0.300 [0.200, 0.400]", "-0.500 [-0.750, -0.250]",
         "0.175 [0.067, 0.250]", "0.000 [0.000, 0.000]"]]
    assert "percentile bootstrap over the training seeds" in comparisons.note
    assert "trapezoid mean" in comparisons.note and "95% CI" in comparisons.note
    assert "steps 10, 20, seeds 0, 1" in comparisons.note


def test_curve_tables_without_comparisons_or_points() -> None:
    assert len(curve_tables(points_of(RUNS), [])) == 1
    assert curve_tables([], []) == []


# --- plot_learning_curves -----------------------------------------------------------------------


def test_plot_learning_curves_writes_a_png(tmp_path: Path) -> None:
    points = points_of(RUNS) + points_of({("GeoDT", 0): {30: (0.5, 0.5)}}, family="ball")
    path = plot_learning_curves(points, tmp_path / "curves.png")
    assert path == tmp_path / "curves.png"
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_plot_learning_curves_refuses_no_points(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="no learning-curve points"):
        plot_learning_curves([], tmp_path / "curves.png")
    assert not (tmp_path / "curves.png").exists()
