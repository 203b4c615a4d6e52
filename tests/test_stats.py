"""Table 4 statistics: values, grouping, ordering and every output format."""

from __future__ import annotations

import csv
import io as stdio
import json
from pathlib import Path

import numpy as np

from geodt.dataset import io
from geodt.dataset.model import Trajectories
from geodt.dataset.stats import compute_stats, render
from tests.conftest import cli_error


def test_values_match_numpy(ball_file: Path, ball_run: Trajectories) -> None:
    [row] = compute_stats([ball_file])
    returns = ball_run.episode_sums("rewards")
    costs = ball_run.episode_sums("costs")
    assert (row.domain, row.task, row.trajectories, row.transitions) == ("Ball", "Run", 3, 300)
    assert np.isclose(row.reward_mean, returns.mean())
    assert np.isclose(row.reward_std, returns.std(ddof=0))
    assert np.isclose(row.cost_mean, costs.mean())
    [sample] = compute_stats([ball_file], ddof=1)
    assert np.isclose(sample.reward_std, returns.std(ddof=1))


def test_files_of_one_task_pool_and_rows_follow_table4_order(
        tmp_path: Path, ball_file: Path, car_circle: Trajectories, ball_run: Trajectories) -> None:
    car = tmp_path / "car-circle.parquet"
    io.write(car, car_circle)
    again = tmp_path / "ball-run-again.mcap"
    io.write(again, ball_run)
    rows = compute_stats([ball_file, car, again])
    assert [(r.domain, r.task, r.trajectories) for r in rows] == [("Car", "Circle", 2),
                                                                  ("Ball", "Run", 6)]
    assert np.isclose(rows[0].cost_mean, car_circle.episode_sums("costs").mean())


def test_render_formats(ball_file: Path, ball_run: Trajectories) -> None:
    rows = compute_stats([ball_file])
    mean = ball_run.episode_sums("rewards").mean()
    markdown = render(rows, "markdown").splitlines()
    assert markdown[0] == "| Domain | Task | Trajectories | Average Reward | Average Cost |"
    assert markdown[2].startswith(f"| Ball | Run | 3 | {mean:.1f} +/- ")
    parsed = list(csv.DictReader(stdio.StringIO(render(rows, "csv"))))
    assert float(parsed[0]["reward_mean"]) == rows[0].reward_mean
    assert json.loads(render(rows, "json"))[0]["trajectories"] == 3
    latex = render(rows, "latex")
    assert r"\begin{tabular}" in latex and rf"{mean:.1f} $\pm$" in latex


def test_details_give_safe_share_best_returns_and_the_content_hash(
        tmp_path: Path, ball_file: Path, ball_run: Trajectories) -> None:
    from geodt.dataset.hashing import content_hash
    from geodt.dataset.stats import safe_front, scatter_plot

    rewards = np.array([5.0, 9.0, 7.0, 3.0])
    costs = np.array([10.0, 10.5, 0.0, 40.0])
    # cost <= kappa counts as safe (10.0 is safe, 10.5 is not); the best safe return is 7, not 9
    assert safe_front(rewards, costs, 10.0) == (0.5, 7.0, 9.0)
    assert np.isnan(safe_front(rewards, costs, -1.0)[1])
    [plain] = compute_stats([ball_file])
    assert plain.hashes is None and "Content hash" not in render([plain], "markdown")
    [row] = compute_stats([ball_file], details=True)
    returns, episode_costs = ball_run.episode_sums("rewards"), ball_run.episode_sums("costs")
    assert row.kappa == 10.0
    assert row.safe_share == np.mean(episode_costs <= 10.0)
    assert row.best_reward == returns.max()
    assert row.hashes == [content_hash(ball_run)]
    table = render([row], "markdown")
    assert "Content hash" in table and content_hash(ball_run)[:12] in table
    png = scatter_plot(row, tmp_path / "plots" / "scatter-ball-run.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not list(png.parent.glob(".*partial"))


def test_rows_beside_the_papers_name_means_beyond_2x(ball_file: Path, ball_run: Trajectories
                                                     ) -> None:
    from geodt.dataset.envs import PAPER_TABLE4
    from geodt.dataset.stats import PAPER_HEADERS, TaskStats

    [row] = compute_stats([ball_file], beside_paper=True)
    paper = PAPER_TABLE4[("ball", "run")]
    assert (paper.trajectories, paper.reward_mean, paper.cost_mean) == (940, 618.6, 48.7)
    table = render([row], "markdown").splitlines()
    assert table[0].endswith("| " + " | ".join(PAPER_HEADERS) + " |")
    assert "| 940 | 618.6 +/- 270.1 | 48.7 +/- 23.1 |" in table[2]
    assert "Paper reward" not in render(compute_stats([ball_file]), "markdown")

    def beyond(reward: float, cost: float, task: str = "Run") -> str:
        return TaskStats("Ball", task, 1, 1, reward, 0, cost, 0, []).paper_cells()[-1]

    # 2x either way is still within; past it the ratio ours / paper is named
    assert beyond(618.6 * 2, 48.7 / 2) == "-"
    assert beyond(618.6 * 2.01, 48.7) == "reward 2.01x"
    assert beyond(618.6, 48.7 * 0.49) == "cost 0.49x"
    assert beyond(100, 200) == "reward 0.16x, cost 4.11x"
    assert TaskStats("Ant", "Run", 1, 1, 1, 0, 1, 0, []).paper_cells() == ("-",) * 4


def test_non_finite_rewards_or_costs_are_one_line(tmp_path: Path, ball_run: Trajectories) -> None:
    """A NaN or inf reward or cost gives no table of `inf +/- nan`: one line naming the file and
    the column, exit 2."""
    for column, value in (("rewards", np.inf), ("costs", np.nan)):
        values = ball_run.columns[column].copy()
        values[3] = value
        bad = Trajectories({**ball_run.columns, column: values}, ball_run.meta,
                           ball_run.episode_meta)
        path = tmp_path / f"bad-{column}.hdf5"
        io.write(path, bad)
        cli_error(["dataset", "stats", str(path)], path.name, column, "non-finite")


def _with_costs(data: Trajectories, env_id: str | None = None) -> Trajectories:
    """The same episodes with step costs of 1 at steps 100-104 and 200-219 (episode costs 0, 5
    and 20), under another env id when given."""
    import dataclasses

    from geodt.dataset.envs import parse_env_id

    step_costs = np.zeros_like(data.columns["costs"])
    step_costs[100:105], step_costs[200:220] = 1.0, 1.0
    meta = data.meta if env_id is None else dataclasses.replace(
        data.meta, env_id=env_id, task=parse_env_id(env_id)[1])
    return Trajectories({**data.columns, "costs": step_costs}, meta, data.episode_meta)


def test_pooled_rows_sum_transitions_and_gather_rows_use_kappa_1(
        tmp_path: Path, ball_file: Path, ball_run: Trajectories) -> None:
    """Two files of one task give one row whose transitions are both files'; a Gather row's
    safe share counts episodes at cost <= 1 (the paper's kappa for Gather), not <= 10."""
    again = tmp_path / "ball-run-again.parquet"
    io.write(again, ball_run)
    [row] = compute_stats([ball_file, again], details=True)
    assert (row.trajectories, row.transitions) == (6, 2 * ball_run.n_transitions)
    gather_data = _with_costs(ball_run, "SafetyBallGather-v0")
    costs = gather_data.episode_sums("costs")
    assert costs.tolist() == [0.0, 5.0, 20.0]
    assert np.mean(costs <= 1.0) != np.mean(costs <= 10.0)  # kappa 1 and 10 count apart
    gather = tmp_path / "ball-gather.hdf5"
    io.write(gather, gather_data)
    [gather_row] = compute_stats([gather], details=True)
    assert (gather_row.task, gather_row.kappa) == ("Gather", 1.0)
    assert gather_row.safe_share == np.mean(costs <= 1.0)


def test_a_robots_tasks_come_in_table4s_order_not_by_name(tmp_path: Path, ball_file: Path,
                                                          ball_run: Trajectories) -> None:
    gather = tmp_path / "ball-gather.hdf5"
    io.write(gather, _with_costs(ball_run, "SafetyBallGather-v0"))
    assert sorted(["Run", "Gather"]) == ["Gather", "Run"]  # by name they would come the other way
    assert [r.task for r in compute_stats([gather, ball_file])] == ["Run", "Gather"]


def test_pooled_files_each_keep_their_own_content_hash(tmp_path: Path, ball_file: Path,
                                                        ball_run: Trajectories) -> None:
    from geodt.dataset.hashing import content_hash

    other = _with_costs(ball_run)
    path = tmp_path / "ball-run-costly.parquet"
    io.write(path, other)
    [row] = compute_stats([ball_file, path], details=True)
    assert row.hashes == [content_hash(ball_run), content_hash(other)]
    assert content_hash(ball_run) != content_hash(other)


def test_a_detailed_markdown_table_has_a_separator_cell_per_header(ball_file: Path) -> None:
    lines = render(compute_stats([ball_file], details=True, beside_paper=True),
                   "markdown").splitlines()
    assert lines[1] == "|" + "---|" * 13 and lines[0].count(" | ") == 12


def test_csv_names_each_column_of_its_value() -> None:
    from geodt.dataset.stats import TaskStats

    row = TaskStats("Ball", "Run", 3, 300, 1.5, 0.5, 2.5, 0.25, [], kappa=10.0, safe_share=0.5,
                    best_safe_reward=7.0, best_reward=9.0)
    [parsed] = list(csv.DictReader(stdio.StringIO(render([row], "csv"))))
    assert {k: parsed[k] for k in ("trajectories", "transitions", "reward_mean", "reward_std",
                                   "cost_mean", "cost_std", "safe_share", "best_safe_reward",
                                   "best_reward")} == {
        "trajectories": "3", "transitions": "300", "reward_mean": "1.5", "reward_std": "0.5",
        "cost_mean": "2.5", "cost_std": "0.25", "safe_share": "0.5", "best_safe_reward": "7.0",
        "best_reward": "9.0"}


def test_a_mean_and_spread_are_printed_with_the_same_decimals() -> None:
    from geodt.dataset.stats import plus_minus

    assert plus_minus(1.234, 0.5678) == "1.2 ± 0.6"
    assert plus_minus(1.234, 0.5678, 3) == "1.234 ± 0.568"
