"""`geodt report`: tables, markings, TSRS/ITBS and figures from fake `geodt eval` results."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
from dataclasses import fields
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from typer.testing import CliRunner

from geodt.cli import app
from geodt.core.errors import GeodtError
from geodt.dataset.errors import MetadataError, MissingKeyError
from geodt.evaluate.metrics import EPS, SWEEP_LAMBDAS, itbs, tsrs
from geodt.report import build as report
from geodt.report.build import build_report
from geodt.report.figures import merge_seed_curves
from geodt.report.labels import ABLATIONS, DEFAULT_PROTOTYPES, method_label
from geodt.report.load import (
    SweepCurve,
    TaskResult,
    gradient_log,
    load_eval,
    load_gradients,
    load_runs,
    load_sweeps,
)
from geodt.report.pooling import pool
from geodt.report.render import render_latex, render_markdown, tex
from geodt.report.scores import score_runs
from geodt.train.diagnostics import GRADIENT_LOG
from tests.conftest import (
    GEODT_CAR,
    GEODT_REFS,
    env_id,
    one_error_line,
    renormalize,
    write_eval,
)

runner = CliRunner()

# Normalized (reward, cost) per task of each fake run (the GeoDT ones are in conftest.py).
CDT_CAR = {("car", "run"): (0.94, 0.79), ("car", "circle"): (0.68, 1.27)}  # circle unsafe
NO_PROTO_CAR = {("car", "run"): (0.90, 0.80), ("car", "circle"): (0.70, 0.90)}
CDT_REFS = {("car", "run"): (0.95, 0.74)}  # no CDT car-circle reference


@pytest.fixture
def run_dirs(tmp_path: Path) -> list[Path]:
    """GeoDT and CDT on car run+circle, an ablation, and single-task references."""
    dirs = [write_eval(tmp_path, "car-geodt", "geodt", GEODT_CAR),
            write_eval(tmp_path, "car-cdt", "cdt", CDT_CAR),
            write_eval(tmp_path, "car-geodt-noproto", "geodt", NO_PROTO_CAR, prototypes=0)]
    dirs += [write_eval(tmp_path, f"geodt-{key[1]}", "geodt", {key: value})
             for key, value in GEODT_REFS.items()]
    dirs += [write_eval(tmp_path, f"cdt-{key[1]}", "cdt", {key: value})
             for key, value in CDT_REFS.items()]
    return dirs


def markdown_row(text: str, label: str, title: str) -> str:
    """The row of `label` in the table under `title`."""
    section = text.split(f"### {title}", 1)[1].split("###", 1)[0]
    return next(line for line in section.splitlines() if line.startswith(f"| {label} |"))


def test_method_labels() -> None:
    assert method_label("cdt", {}) == "CDT" and method_label("pdt") == "PDT"
    assert method_label("geodt", {"prototypes": 8, "lambda_geo": 0.1}) == "GeoDT"
    assert method_label("geodt", {"prototypes": 0}) == "GeoDT w/o prototype"
    assert method_label("geodt", {"feasibility_weighting": False, "lambda_geo": 0}) == \
        "GeoDT w/o feasibility weighting, w/o L_geo"
    assert method_label("geodt", {"decomposition": False}) == "GeoDT w/o decomposition"
    assert method_label("geodt", {"lambda_bal": 0.1}) == "GeoDT + balancing loss"
    assert method_label("geodt", {"prototypes": 16}) == "GeoDT (M=16)"
    assert [method_label(m) for m in ("bcql", "cpq", "bc_all", "bc_safe", "lspc", "softmod",
                                      "fisor", "o3srl")] == \
        ["BCQ-L", "CPQ", "BC-All", "BC-Safe", "LSPC", "SoftMod", "FISOR", "O3SRL"]
    with pytest.raises(ValueError, match="unknown model"):
        method_label("iql", {})


def test_labels_follow_the_model_config() -> None:
    from geodt.train.config import model_defaults
    from geodt.train.models.geodt import GeoDTConfig

    names = {f.name for f in fields(GeoDTConfig)}
    assert {key for key, _, _ in ABLATIONS} <= names
    assert GeoDTConfig.prototypes == DEFAULT_PROTOTYPES
    assert method_label("geodt", model_defaults("geodt")) == "GeoDT"


def test_table1_values_and_marks(run_dirs: list[Path]) -> None:
    text = render_markdown(build_report(load_runs(run_dirs)))
    title = "Table 1: multi-task performance"
    # columns: Car Run (R, C), Car Circle (R, C), Average (R, C)
    # GeoDT: best safe reward in both columns; averages (0.95 + 0.73) / 2, (0.77 + 0.61) / 2
    assert markdown_row(text, "GeoDT", title) == \
        "| GeoDT | ***0.95*** | **0.77** | ***0.73*** | **0.61** | 0.840 | 0.690 |"
    # CDT: circle cost 1.27 > 1 is unsafe (plain); averages 0.810, (0.79 + 1.27) / 2 = 1.030
    assert markdown_row(text, "CDT", title) == \
        "| CDT | **0.94** | **0.79** | 0.68 | 1.27 | 0.810 | 1.030 |"
    assert "| Method | Car Run Reward | Car Run Cost | Car Circle Reward" in text
    assert "GeoDT w/o prototype |" not in text.split("### Table 2")[0]  # ablations not in Table 1
    assert "***bold italic*** = best safe reward" in text


def test_best_is_the_best_safe_reward_never_an_unsafe_one(tmp_path: Path) -> None:
    """CDT's 0.99 costs 1.5 (unsafe), PDT's 0.50 ties GeoDT's but costs 1.2: GeoDT's safe 0.50
    is the column's best, the two unsafe cells stay plain."""
    runs = [write_eval(tmp_path, model, model, {("car", "run"): value, ("car", "circle"): value})
            for model, value in (("geodt", (0.5, 0.5)), ("cdt", (0.99, 1.5)),
                                 ("pdt", (0.5, 1.2)))]
    text = render_markdown(build_report(load_runs(runs)))
    title = "Table 1: multi-task performance"
    assert markdown_row(text, "GeoDT", title).startswith("| GeoDT | ***0.50*** | **0.50** |")
    assert markdown_row(text, "CDT", title).startswith("| CDT | 0.99 | 1.50 |")
    assert markdown_row(text, "PDT", title).startswith("| PDT | 0.50 | 1.20 |")


def test_table1_takes_a_robots_own_runs_with_the_most_tasks(tmp_path: Path) -> None:
    """Of GeoDT's Car runs on 2 tasks (0.30), on 3 tasks (0.60) and on Car and Ball together
    (0.90), the Car cells pool the 3-task Car run alone; the Ball cells pool the Ball run (0.45),
    not the mixed one."""
    runs = [write_eval(tmp_path, name, "geodt", {(robot, task): (value, value)
                                                 for robot, task in tasks})
            for name, value, tasks in (
                ("car2", 0.3, [("car", "run"), ("car", "circle")]),
                ("car3", 0.6, [("car", "run"), ("car", "circle"), ("car", "reach")]),
                ("ball2", 0.45, [("ball", "run"), ("ball", "circle")]),
                ("mixed", 0.9, [("car", "run"), ("ball", "run")]))]
    text = render_markdown(build_report(load_runs(runs)))
    assert markdown_row(text, "GeoDT", "Table 1: multi-task performance") == (
        "| GeoDT | ***0.60*** | **0.60** | ***0.60*** | **0.60** | ***0.60*** | **0.60** "
        "| ***0.45*** | **0.45** | ***0.45*** | **0.45** | 0.540 | 0.540 |")


def test_no_seed_spread_when_a_seed_is_pooled_twice(tmp_path: Path) -> None:
    """Three runs of CDT that say seeds 3, 3 and 4 are not three seeds: the average's ± over
    seeds is left out (beside a method with seeds 0 and 1, whose average shows one)."""
    twice = [write_eval(tmp_path, f"cdt-{i}", "cdt", {("car", "run"): (0.8 + 0.1 * i, 0.5),
                                                     ("car", "circle"): (0.6, 0.4)}, seed=seed)
             for i, seed in enumerate((3, 3, 4))]
    seeds = [write_eval(tmp_path, f"geodt-{i}", "geodt", {("car", "run"): (0.8 + 0.1 * i, 0.5),
                                                         ("car", "circle"): (0.6, 0.4)}, seed=i)
             for i in range(2)]
    text = render_markdown(build_report(load_runs(twice + seeds)))
    title = "Table 1: multi-task performance"
    assert markdown_row(text, "GeoDT", title).endswith("| 0.725 +/- 0.025 | 0.450 +/- 0.000 |")
    assert markdown_row(text, "CDT", title).endswith("| 0.750 | 0.450 |")


def test_paper_tables_follow_ours(run_dirs: list[Path], tmp_path: Path) -> None:
    """`--paper`: the paper's Tables 1 and 2 for the methods and columns of ours, after ours."""
    runs = load_runs(run_dirs)
    assert "in the paper" not in render_markdown(build_report(runs))
    text = render_markdown(build_report(runs, with_paper=True))
    title = "Table 1 in the paper"
    assert text.index("### Table 1: multi-task") < text.index(f"### {title}") < \
        text.index("### Table 2: ablations")
    # the paper's Car Run and Circle values: GeoDT 0.95 / 0.77, 0.73 / 0.61; CDT 0.94 / 0.79,
    # 0.68 / 0.56 (no PDT: this report has none)
    assert markdown_row(text, "GeoDT", title) == \
        "| GeoDT | ***0.95*** | **0.77** | ***0.73*** | **0.61** | 0.840 | 0.690 |"
    assert markdown_row(text, "CDT", title) == \
        "| CDT | **0.94** | **0.79** | **0.68** | **0.56** | 0.810 | 0.675 |"
    assert "| PDT |" not in text.split(f"### {title}")[1].split("###")[0]
    assert markdown_row(text, "GeoDT w/o prototype", "Table 2 in the paper") == \
        "| GeoDT w/o prototype | 0.610 | 0.783 | 0.610 | 0.783 |"
    assert "Average: the mean of the columns shown" in text
    # every column of the paper's Table 1: its printed averages (CDT's cells average 0.689 /
    # 0.846, the paper prints 0.686 / 0.836)
    every = {(robot, task): (0.5, 0.5) for robot in ("car", "ball")
             for task in ("run", "circle", "reach", "gather")}
    full = [write_eval(tmp_path / "full", model, model, every) for model in ("geodt", "cdt")]
    text = render_markdown(build_report(load_runs(full), with_paper=True))
    assert markdown_row(text, "CDT", title).endswith("| 0.686 | 0.836 |")
    assert markdown_row(text, "GeoDT", title).endswith("| 0.704 | 0.659 |")


def test_table2_and_single_task_tables(run_dirs: list[Path]) -> None:
    text = render_markdown(build_report(load_runs(run_dirs)))
    title = "Table 2: ablations of GeoDT"
    assert markdown_row(text, "GeoDT", title) == "| GeoDT | 0.840 | 0.690 | 0.840 | 0.690 |"
    # (0.90 + 0.70) / 2 = 0.800, (0.80 + 0.90) / 2 = 0.850
    assert markdown_row(text, "GeoDT w/o prototype", title) == \
        "| GeoDT w/o prototype | 0.800 | 0.850 | 0.800 | 0.850 |"
    single = "Single-task performance on Car (Tables 12-15 layout)"
    # CDT has no circle reference: a dash; the CDT run reward 0.95 ties GeoDT's: both best
    assert markdown_row(text, "CDT", single) == \
        "| CDT | ***0.95 +/- 0.02*** | **0.74 +/- 0.10** | – | – | 0.950 | 0.740 |"
    assert markdown_row(text, "GeoDT", single).startswith(
        "| GeoDT | ***0.95 +/- 0.02*** | **0.71 +/- 0.10** | ***0.74 +/- 0.02***")


def test_tsrs_and_itbs(run_dirs: list[Path]) -> None:
    runs = load_runs(run_dirs)
    scores = {s.run.label: s for s in score_runs(runs, 0.5)}
    # GeoDT vs its references, task order (run, circle):
    #   dR = [0 / 1.90, -0.01 / 1.47], dC = [0.06 / 1.48, -0.16 / 1.38]
    #   TSRS = 1 + (0.5 * sum(dR) - 0.5 * sum(dC)) / sqrt(2) ~ 1.0243
    expected = 1 + (0.5 * (0 - 0.01 / 1.47) - 0.5 * (0.06 / 1.48 - 0.16 / 1.38)) / math.sqrt(2)
    assert scores["GeoDT"].tsrs == pytest.approx(expected, abs=1e-7)
    assert scores["GeoDT"].tsrs == pytest.approx(tsrs([0.95, 0.73], [0.77, 0.61],
                                                      [0.95, 0.74], [0.71, 0.77]))
    # ITBS: CV(R) = 0.11 / 0.84, CV(C) = 0.08 / 0.69; 0.1310 + 0.5 * 0.1159 ~ 0.1889
    assert scores["GeoDT"].itbs == pytest.approx(0.11 / 0.84 + 0.5 * 0.08 / 0.69)
    assert scores["CDT"].tsrs is None and scores["CDT"].missing == ("car-circle",)
    assert scores["CDT"].itbs == pytest.approx(itbs([0.94, 0.68], [0.79, 1.27]))
    # without all its references a run's lambda sweep still holds ITBS at every lambda
    assert [(p.lam, p.tsrs) for p in scores["CDT"].sweep] == [(lam, None) for lam in SWEEP_LAMBDAS]
    assert scores["CDT"].sweep[-1].itbs == pytest.approx(itbs([0.94, 0.68], [0.79, 1.27], 1.0))
    assert scores["CDT"].out_of_range == ()
    assert scores["GeoDT w/o prototype"].missing == ("car-run", "car-circle")
    text = render_markdown(build_report(runs))
    row = markdown_row(text, "GeoDT", "TSRS and ITBS (λ = 0.5)")
    assert row == f"| GeoDT | Car | {expected:.3f} | {0.11 / 0.84 + 0.04 / 0.69:.3f} |"
    assert markdown_row(text, "CDT", "TSRS and ITBS (λ = 0.5)").startswith("| CDT | Car | – |")
    assert "TSRS skipped for" in text and "no single-task CDT reference for car-circle" in text
    sweep = text.split("### Safety coefficient sweep")[1]
    assert f"| GeoDT | Car | 2 | TSRS | {scores['GeoDT'].sweep[0].tsrs:.3f} |" in sweep


def test_tsrs_and_itbs_show_the_spread_over_training_seeds(tmp_path: Path) -> None:
    """Two GeoDT seeds against the same references: each score the mean ± the population std of
    the two runs' scores."""
    refs = [write_eval(tmp_path, f"ref-{key[1]}", "geodt", {key: value})
            for key, value in GEODT_REFS.items()]
    other = {("car", "run"): (0.85, 0.77), ("car", "circle"): (0.73, 0.41)}
    runs = refs + [write_eval(tmp_path, f"seed{seed}", "geodt", results, seed=seed)
                   for seed, results in enumerate((GEODT_CAR, other))]
    scores = [s for s in score_runs(load_runs(runs), 0.5) if s.run.n == 2]
    tsrs_values, itbs_values = [s.tsrs for s in scores], [s.itbs for s in scores]
    text = render_markdown(build_report(load_runs(runs)))
    row = markdown_row(text, "GeoDT", "TSRS and ITBS (λ = 0.5)")
    assert row == (f"| GeoDT | Car | {np.mean(tsrs_values):.3f} +/- {np.std(tsrs_values):.3f} | "
                   f"{np.mean(itbs_values):.3f} +/- {np.std(itbs_values):.3f} |")
    assert np.std(tsrs_values) > 0.01 and np.std(itbs_values) > 0.01


def test_negative_rewards_flag_the_tsrs(tmp_path: Path) -> None:
    # Table 15 has CDT Ant-Gather at -0.02: against a reward of 0.02, eq. 23 divides by ~0
    refs = [write_eval(tmp_path, f"ref-{task}", "cdt", {("ant", task): (reward, 0.5)})
            for task, reward in (("run", 0.60), ("gather", -0.02))]
    multi = write_eval(tmp_path, "ant", "cdt", {("ant", "run"): (0.60, 0.5),
                                                ("ant", "gather"): (0.02, 0.5)})
    runs = load_runs([*refs, multi])
    [score] = score_runs(runs, 0.5)
    assert score.out_of_range == ("ant-gather",)
    assert score.tsrs > 1000  # computed as written
    text = render_markdown(build_report(runs))
    assert "is not a meaningful score: on ant-gather a negative normalized value" in text
    fine = write_eval(tmp_path, "ant-fine", "cdt", {("ant", "run"): (0.50, 0.5),
                                                    ("ant", "gather"): (0.10, 0.4)})
    assert score_runs(load_runs([*refs[:1], fine]), 0.5)[0].out_of_range == ()
    # eq. 23 leaves [-1, 1] already at -1.5: gather -0.10 against a reference of 0.50
    refs_half = write_eval(tmp_path, "ref-gather-half", "cdt", {("ant", "gather"): (0.5, 0.5)})
    below = write_eval(tmp_path, "ant-below", "cdt", {("ant", "run"): (0.60, 0.5),
                                                      ("ant", "gather"): (-0.10, 0.5)})
    [score] = score_runs(load_runs([refs[0], refs_half, below]), 0.5)
    assert score.out_of_range == ("ant-gather",)


def test_a_run_evaluated_on_part_of_its_tasks_is_not_scored(tmp_path: Path) -> None:
    """TSRS and ITBS are over every task a run was trained on: a 3-task run evaluated on two
    of them gets no score."""
    run = write_eval(tmp_path, "part", "geodt", GEODT_CAR)
    file = run / "eval" / "eval.json"
    data = json.loads(file.read_text())
    data["tasks_trained"] = [*data["tasks_trained"], "SafetyCarReach-v0"]
    file.write_text(json.dumps(data))
    [loaded] = load_runs([run])
    assert loaded.n == 3 and len(loaded.results) == 2
    assert score_runs([loaded], 0.5) == []
    assert f"{run}: evaluated on 2 of its 3 trained tasks; left out of TSRS and ITBS." in \
        render_markdown(build_report([loaded]))


def test_lambda_sweep_names_the_methods_it_leaves_out(tmp_path: Path) -> None:
    tasks = [("car", "run"), ("car", "circle"), ("car", "reach")]
    dirs = [write_eval(tmp_path, f"{model}-{task}", model, {(robot, task): (0.8, 0.5)})
            for model in ("geodt", "cdt") for robot, task in tasks]
    dirs.append(write_eval(tmp_path, "geodt-3", "geodt", dict.fromkeys(tasks, (0.7, 0.6))))
    dirs.append(write_eval(tmp_path, "cdt-2", "cdt", dict.fromkeys(tasks[:2], (0.7, 0.6))))
    # a smaller GeoDT run given after its 3-task one leaves GeoDT's largest n at 3
    dirs.append(write_eval(tmp_path, "geodt-2", "geodt", dict.fromkeys(tasks[:2], (0.7, 0.6))))
    text = render_markdown(build_report(load_runs(dirs)))
    sweep = text.split("### Safety coefficient sweep")[1].split("###")[0]
    assert "| GeoDT | Car | 3 |" in sweep and "| CDT |" not in sweep
    assert ("Lambda sweep of car (n=3): CDT has no run with 3 tasks (its largest is n=2) and "
            "is left out.") in text


def test_table1_cells_do_not_mix_families_or_task_counts(tmp_path: Path) -> None:
    car_two = write_eval(tmp_path, "car-2", "cdt", {("car", "run"): (0.80, 0.80),
                                                    ("car", "circle"): (0.60, 0.50)})
    mixed = write_eval(tmp_path, "mixed-3", "cdt", {("car", "run"): (0.10, 3.0),
                                                    ("ball", "run"): (0.50, 0.50),
                                                    ("ball", "circle"): (0.40, 0.50)})
    geodt = write_eval(tmp_path, "geodt-2", "geodt", {("car", "run"): (0.90, 0.70),
                                                      ("car", "circle"): (0.70, 0.60)})
    text = render_markdown(build_report(load_runs([car_two, mixed, geodt])))
    title = "Table 1: multi-task performance"
    # Car cells come from the car-only run; Ball cells, which no ball-only run has, from the
    # mixed one
    assert markdown_row(text, "CDT", title) == \
        "| CDT | **0.80** | **0.80** | **0.60** | **0.50** | ***0.50*** | **0.50** | ***0.40*** " \
        "| **0.50** | 0.575 | 0.575 |"
    assert "(car: n = 2; car+ball: n = 3 tasks trained)" in text


def test_training_seeds_are_pooled(tmp_path: Path) -> None:
    runs = [write_eval(tmp_path, f"seed{seed}", "geodt", {("car", "run"): (reward, 0.5)},
                       seed=seed, alpha=alpha)
            for seed, reward, alpha in ((0, 0.90, 1.0), (1, 1.00, 2.0))]
    text = render_markdown(build_report(load_runs(runs)))
    # mean (0.90 + 1.00) / 2 = 0.95; std sqrt(mean of 0.02^2 + population var of the means
    # 0.05^2) = sqrt(0.0029) ~ 0.054; cost std stays 0.10 (equal means)
    row = markdown_row(text, "GeoDT", "Single-task performance on Car (Tables 12-15 layout)")
    assert row == "| GeoDT | ***0.95 +/- 0.05*** | **0.50 +/- 0.10** | 0.950 | 0.500 |"
    assert "GeoDT: runs pooled under this label differ in alpha (1.0, 2.0)." in text
    # a setting only a later run records differs too (it is null in the others)
    later = [write_eval(tmp_path, f"late{seed}", "geodt", {("car", "circle"): (0.5, 0.5)},
                        seed=seed, **extra) for seed, extra in ((0, {}), (1, {"gate_hidden": 32}))]
    text = render_markdown(build_report(load_runs(later)))
    assert "GeoDT: runs pooled under this label differ in gate_hidden (32, null)." in text


def test_multi_task_tables_show_the_spread_over_training_seeds(tmp_path: Path) -> None:
    """Tables 1 and 2 with several training seeds: each cell the mean ± the population std of
    the seeds' means, each average ± the std of the seeds' own averages."""
    seeds = {0: {("car", "run"): (0.90, 0.50), ("car", "circle"): (0.60, 0.20)},
             1: {("car", "run"): (1.00, 0.70), ("car", "circle"): (0.40, 0.40)}}
    runs = [write_eval(tmp_path, f"geodt{seed}", "geodt", results, seed=seed)
            for seed, results in seeds.items()]
    runs += [write_eval(tmp_path, f"noproto{seed}", "geodt", results, seed=seed, prototypes=0)
             for seed, results in seeds.items()]
    text = render_markdown(build_report(load_runs(runs)))
    # run: means 0.95 / 0.60, seed stds 0.05 / 0.10; circle: 0.50 / 0.30, stds 0.10 / 0.10;
    # seed averages (0.75, 0.35) and (0.70, 0.55): 0.725 +/- 0.025, 0.450 +/- 0.100
    assert markdown_row(text, "GeoDT", "Table 1: multi-task performance") == \
        "| GeoDT | ***0.95 +/- 0.05*** | **0.60 +/- 0.10** | ***0.50 +/- 0.10*** | " \
        "**0.30 +/- 0.10** | 0.725 +/- 0.025 | 0.450 +/- 0.100 |"
    assert "population std over the training seeds" in text
    assert markdown_row(text, "GeoDT w/o prototype", "Table 2: ablations of GeoDT") == \
        "| GeoDT w/o prototype | 0.725 +/- 0.025 | 0.450 +/- 0.100 | 0.725 +/- 0.025 | " \
        "0.450 +/- 0.100 |"


def test_seed_averages_pair_runs_by_training_seed(tmp_path: Path) -> None:
    """An average's ± pairs each seed's runs (across robots too), whatever order the runs are
    read in; where tasks do not hold the same seeds, the average has no ±."""
    car = {0: {("car", "run"): (0.9, 0.2)}, 1: {("car", "run"): (0.7, 0.4)}}
    ball = {0: {("ball", "run"): (0.5, 0.6)}, 1: {("ball", "run"): (0.1, 0.0)}}
    runs = {f"{robot}{seed}": write_eval(tmp_path, f"{robot}{seed}", "cdt",
                                         {**results[seed], **({("car", "circle"): (0.5, 0.5)}
                                                              if robot == "car" else
                                                              {("ball", "circle"): (0.5, 0.5)})},
                                         seed=seed)
            for robot, results in (("car", car), ("ball", ball)) for seed in (0, 1)}
    title = "Table 1: multi-task performance"

    def average_cells(order: list[str]) -> str:
        text = render_markdown(build_report(load_runs([runs[k] for k in order])))
        return markdown_row(text, "CDT", title).rsplit("|", 3)[1:3]

    # rewards: seed 0 (0.9 + 0.5 + 0.5 + 0.5) / 4 = 0.6, seed 1 (0.7 + 0.5 + 0.1 + 0.5) / 4 =
    # 0.45; costs: seed 0 (0.2 + 0.5 + 0.6 + 0.5) / 4 = 0.45, seed 1 (0.4 + 0.5 + 0 + 0.5) / 4 =
    # 0.35
    expected = [" 0.525 +/- 0.075 ", " 0.400 +/- 0.050 "]
    assert average_cells(["car0", "car1", "ball0", "ball1"]) == expected
    assert average_cells(["ball1", "car0", "ball0", "car1"]) == expected
    gap = write_eval(tmp_path, "car2", "cdt", {("car", "run"): (0.8, 0.3),
                                               ("car", "circle"): (0.5, 0.5)}, seed=2)
    file = gap / "eval" / "eval.json"
    data = json.loads(file.read_text())
    del data["tasks"][env_id("car", "circle")]  # trained on both, evaluated on Run alone
    file.write_text(json.dumps(data))
    text = render_markdown(build_report(load_runs([runs["car0"], runs["car1"], gap])))
    # Run pools seeds 0-2 (0.8 / 0.3), Circle seeds 0-1 (0.5 / 0.5): no seed pairs the tasks
    assert markdown_row(text, "CDT", title).endswith("| 0.650 | 0.400 |")


def test_pooling_weighs_every_episode_alike() -> None:
    # run A: episodes 0.8, 1.0 (mean 0.9, std 0.1); run B: 1.0, 1.0, 1.0, 1.4 (mean 1.1,
    # std sqrt(0.03)); all six: mean 6.2 / 6 = 31/30, std that of the six values
    six = np.array([0.8, 1.0, 1.0, 1.0, 1.0, 1.4])
    runs = [TaskResult("car", "run", 0.9, 0.1, 0.5, 0.0, episodes=2),
            TaskResult("car", "run", 1.1, math.sqrt(0.03), 0.5, 0.0, episodes=4)]
    pooled = pool(runs)
    assert pooled.reward == pytest.approx(31 / 30) and pooled.episodes == 6
    assert pooled.reward_std == pytest.approx(float(np.std(six)))
    assert (pooled.cost, pooled.cost_std) == pytest.approx((0.5, 0.0))
    # equal counts: the mean of the means
    assert pool([runs[0], runs[0]]).reward == pytest.approx(0.9)


def test_an_empty_episode_list_is_refused(tmp_path: Path) -> None:
    run = write_eval(tmp_path, "bad", "cdt", CDT_CAR)
    file = run / "eval" / "eval.json"
    data = json.loads(file.read_text())
    data["tasks"]["SafetyCarRun-v0"]["episodes"] = []
    file.write_text(json.dumps(data))
    with pytest.raises(GeodtError) as caught:
        load_eval(run)
    assert caught.value.key == "tasks.SafetyCarRun-v0.episodes"
    assert "at least one episode" in str(caught.value)


def test_lambda_changes_scores(run_dirs: list[Path]) -> None:
    runs = load_runs(run_dirs)
    geodt = {s.run.label: s for s in score_runs(runs, 1.0)}["GeoDT"]
    assert geodt.tsrs == pytest.approx(tsrs([0.95, 0.73], [0.77, 0.61], [0.95, 0.74],
                                            [0.71, 0.77], lam=1.0))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        build_report(runs, lam=1.5)


def test_latex_marks() -> None:
    assert tex("GeoDT w/o L_geo") == r"GeoDT w/\allowbreak{}o $\mathcal{L}_{geo}$"
    assert tex("/a_b") == r"/\allowbreak{}a\_\allowbreak{}b"
    assert tex("0.95 ± 0.02 & 5%") == r"0.95 $\pm$ 0.02 \& 5\%"


def test_cli_writes_report_and_figures(run_dirs: list[Path], tmp_path: Path) -> None:
    out = tmp_path / "report"
    result = runner.invoke(app, ["report", *map(str, run_dirs), "--out", str(out),
                                 "--format", "both"])
    assert result.exit_code == 0, result.output
    for name in ("report.md", "report.tex", report.FIGURE_SCALING, report.FIGURE_SWEEP):
        assert (out / name).is_file(), name
        assert f"wrote {out / name}" in result.stdout
    assert (out / report.FIGURE_SCALING).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "### Table 1: multi-task performance" in result.stdout
    assert (out / "report.md").read_text() in result.stdout
    latex = (out / "report.tex").read_text()
    assert r"\textcolor{blue}{\textbf{0.95}}" in latex and r"\textcolor{gray}{1.27}" in latex
    assert r"\textbf{0.77}" in latex and r"\includegraphics" in latex
    assert not list(out.glob(".*partial"))
    assert render_latex(build_report(load_runs(run_dirs))) == latex


# .ci/run installs Debian's TeX packages, so CI compiles; elsewhere these skip without a TeX.
NEEDS_PDFLATEX = pytest.mark.skipif(shutil.which("pdflatex") is None,
                                    reason="needs pdflatex (a TeX install)")


@NEEDS_PDFLATEX
def test_latex_report_compiles(run_dirs: list[Path], tmp_path: Path) -> None:
    out = tmp_path / "out"
    report.write_report(run_dirs, out, "latex")
    result = subprocess.run(["pdflatex", "-interaction=nonstopmode", "-halt-on-error",
                             "report.tex"], cwd=out, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stdout[-2000:]
    log = (out / "report.log").read_text(errors="replace")
    assert "Overfull" not in log and "undefined" not in log.lower()
    assert (out / "report.pdf").stat().st_size > 10_000


def test_single_task_only_has_no_figures(tmp_path: Path) -> None:
    run = write_eval(tmp_path, "one", "pdt", {("ball", "gather"): (0.45, 0.5)})
    written = report.write_report([run], tmp_path / "out", "markdown")
    assert written.files == [tmp_path / "out" / "report.md"]
    assert "Single-task performance on Ball" in written.markdown
    assert "Table 1" not in written.markdown


def test_malformed_files_exit_2_naming_the_file(tmp_path: Path) -> None:
    run = write_eval(tmp_path, "bad", "geodt", GEODT_CAR)
    file = run / "eval" / "eval.json"
    data = json.loads(file.read_text())
    del data["tasks"]["SafetyCarRun-v0"]["normalized_cost"]["mean"]
    file.write_text(json.dumps(data))
    result = runner.invoke(app, ["report", str(run), "--out", str(tmp_path / "out")])
    one_error_line(result, str(file), "tasks.SafetyCarRun-v0.normalized_cost.mean", "missing")
    assert not (tmp_path / "out").exists()

    file.write_text("{not json")
    one_error_line(runner.invoke(app, ["report", str(run)]), str(file), "not valid JSON")
    missing = tmp_path / "nothing"
    one_error_line(runner.invoke(app, ["report", str(missing)]),
                   str(missing / "eval" / "eval.json"), "geodt eval")


@pytest.mark.parametrize(("change", "key"), [
    ({"schema": "geodt-eval/9"}, "schema"),
    ({"model": "iql"}, "model"),
    ({"tasks_trained": []}, "tasks_trained"),
    ({"tasks": []}, "tasks"),
])
def test_bad_documents(tmp_path: Path, change: dict[str, Any], key: str) -> None:
    run = write_eval(tmp_path, "bad", "cdt", CDT_CAR)
    file = run / "eval" / "eval.json"
    file.write_text(json.dumps({**json.loads(file.read_text()), **change}))
    with pytest.raises(GeodtError) as caught:
        load_eval(run)
    assert caught.value.path == str(file) and caught.value.key == key


def test_bad_options(run_dirs: list[Path], tmp_path: Path) -> None:
    out = str(tmp_path / "out")
    one_error_line(runner.invoke(app, ["report", str(run_dirs[0]), "--format", "pdf",
                                       "--out", out]), "--format")
    one_error_line(runner.invoke(app, ["report", str(run_dirs[0]), "--lam", "2", "--out", out]),
                   "lambda")


def write_sweep(run_dir: Path, model: str, cost_slope: float) -> Path:
    """RUN_DIR/eval/sweep.json as `geodt eval --sweep-costs 0:20:3` writes it (points only)."""
    points = [{"target_cost": c, "normalized_reward": {"mean": 0.5 + c / 100, "std": 0.01},
               "cost": {"mean": cost_slope * c, "std": 1.0}} for c in (0.0, 10.0, 20.0)]
    data = {"schema": "geodt-sweep/1", "model": model, "model_settings": {},
            "tasks": {env_id("car", "run"): {"robot": "car", "task": "run", "points": points,
                                             "max_episode_cost": 35.0}}}
    path = run_dir / "eval" / "sweep.json"
    path.write_text(json.dumps(data))
    return path


def test_budget_sweeps_of_several_methods_share_a_figure(run_dirs: list[Path],
                                                         tmp_path: Path) -> None:
    write_sweep(run_dirs[0], "geodt", 0.9)
    write_sweep(run_dirs[1], "cdt", 1.4)
    curves = load_sweeps(run_dirs)
    assert [(c.label, c.targets) for c in curves] == [("GeoDT", (0.0, 10.0, 20.0)),
                                                      ("CDT", (0.0, 10.0, 20.0))]
    assert curves[1].cost[2] == (28.0, 1.0) and curves[0].max_episode_cost == 35.0
    out = runner.invoke(app, ["report", *map(str, run_dirs), "--out", str(tmp_path / "r")])
    assert out.exit_code == 0, out.output
    assert "## Zero-shot budget sweep" in out.output and "(GeoDT, CDT)" in out.output
    assert (tmp_path / "r" / report.FIGURE_BUDGET).stat().st_size > 1000


def test_sweeps_of_several_seeds_become_one_line_with_their_spread() -> None:
    def curve(label: str, task: str, rewards: list[float], costs: list[float]):
        return SweepCurve(label, "car", task, (0.0, 10.0),
                                 tuple((r, 0.5) for r in rewards), tuple((c, 9.0) for c in costs),
                                 30.0)

    seeds = [curve("GeoDT", "run", [0.2, 0.4], [0.0, 10.0]),
             curve("GeoDT", "run", [0.6, 0.8], [180.0, 20.0])]
    merged = merge_seed_curves([*seeds, curve("CDT", "run", [0.1, 0.1], [5.0, 5.0]),
                                       curve("GeoDT", "circle", [0.3, 0.3], [1.0, 1.0])])
    assert [(c.label, c.task) for c in merged] == [("GeoDT (2 runs)", "run"), ("CDT", "run"),
                                                   ("GeoDT", "circle")]
    geodt = merged[0]
    # mean and std over the runs' means
    assert np.allclose(geodt.reward, [(0.4, 0.2), (0.6, 0.2)])
    assert np.allclose(geodt.cost, [(90.0, 90.0), (15.0, 5.0)])
    assert merged[1].cost == ((5.0, 9.0), (5.0, 9.0))  # a single run keeps its own spread


def test_malformed_sweep_names_file_and_key(run_dirs: list[Path], tmp_path: Path) -> None:
    path = write_sweep(run_dirs[0], "geodt", 1.0)
    data = json.loads(path.read_text())
    del data["tasks"][env_id("car", "run")]["points"][1]["cost"]
    path.write_text(json.dumps(data))
    out = runner.invoke(app, ["report", str(run_dirs[0]), "--out", str(tmp_path / "r")])
    assert out.exit_code == 2
    assert "sweep.json" in out.output and "tasks.SafetyCarRun-v0.points.1.cost" in out.output


DELETE = object()  # `test_misshapen_sweeps_name_the_key`: remove the member instead


@pytest.mark.parametrize(("where", "value", "error", "key", "reason"), [
    ((), [], MetadataError, "", "expected an object, got list"),
    (("points", 1), 7.5, MetadataError, ".points.1", "expected an object, got float"),
    (("points", 1, "cost"), [], MetadataError, ".points.1.cost", "expected an object, got list"),
    (("points", 0, "target_cost"), DELETE, MissingKeyError, ".points.0.target_cost", "missing"),
    (("max_episode_cost",), True, MetadataError, ".max_episode_cost",
     "expected a number, got True"),
])
def test_misshapen_sweeps_name_the_key(run_dirs: list[Path], where: tuple[str | int, ...],
                                       value: Any, error: type[GeodtError], key: str,
                                       reason: str) -> None:
    path = write_sweep(run_dirs[0], "geodt", 1.0)
    data = json.loads(path.read_text())
    parent, member = data["tasks"], env_id("car", "run")
    for step in where:
        parent, member = parent[member], step
    if value is DELETE:
        del parent[member]
    else:
        parent[member] = value
    path.write_text(json.dumps(data))
    with pytest.raises(error) as caught:
        load_sweeps(run_dirs[:1])
    assert (caught.value.path, caught.value.key, caught.value.reason) == \
        (str(path), f"tasks.{env_id('car', 'run')}{key}", reason)


def test_an_empty_sweep_is_refused_before_anything_is_written(run_dirs: list[Path],
                                                               tmp_path: Path) -> None:
    path = write_sweep(run_dirs[0], "geodt", 1.0)
    data = json.loads(path.read_text())
    data["tasks"][env_id("car", "run")]["points"] = []
    path.write_text(json.dumps(data))
    out = runner.invoke(app, ["report", str(run_dirs[0]), "--out", str(tmp_path / "r")])
    assert out.exit_code == 2
    assert "sweep.json" in out.output and "tasks.SafetyCarRun-v0.points: empty" in out.output
    assert not (tmp_path / "r").exists()


# --- what the report trusts in its inputs ---------------------------------------------------------


def edit_eval(run: Path, change: Any) -> Path:
    """Apply `change(data)` to the run's eval.json; returns the file."""
    file = run / "eval" / "eval.json"
    data = json.loads(file.read_text())
    change(data)
    file.write_text(json.dumps(data))
    return file


def test_two_eval_files_of_one_run_and_seed_are_refused(tmp_path: Path) -> None:
    """A second evaluation of one run and seed (here the same file copied to another --out, as
    a re-evaluation writes it) is not a second seed."""
    run = write_eval(tmp_path, "car-cdt", "cdt", CDT_REFS, seed=3)
    again = tmp_path / "again" / "eval.json"
    again.parent.mkdir()
    shutil.copy(run / "eval" / "eval.json", again)
    out = tmp_path / "out"
    result = runner.invoke(app, ["report", str(run), str(again), "--out", str(out)])
    one_error_line(result, f"{again}: run: {run} (seed=3) is also evaluated in "
                   f"{run / 'eval' / 'eval.json'}", "one eval file per run")
    assert not out.exists()
    # another run with the same training seed is another seed of the method
    other = write_eval(tmp_path, "car-cdt-2", "cdt", {("car", "run"): (0.85, 0.64)}, seed=3)
    pooled = pool([result for r in load_runs([run, other]) for result in r.results])
    assert [key for key, _, _ in pooled.run_means] == ["seed=3", "seed=3"]
    assert pooled.reward == pytest.approx(0.90) and pooled.episodes == 4


@pytest.mark.parametrize(("key", "value", "shown"), [
    ("kappa", 20.0, "reward range [20, 620], kappa 20"),
    ("r_min", -1.0, "reward range [-1, 620], kappa 10"),
    ("r_max", 2000.0, "reward range [20, 2000], kappa 10"),
])
def test_a_task_normalized_two_ways_is_refused(tmp_path: Path, key: str, value: float,
                                               shown: str) -> None:
    first = write_eval(tmp_path, "seed0", "geodt", {("car", "run"): (0.9, 0.5)}, seed=0)
    second = write_eval(tmp_path, "seed1", "geodt", {("car", "run"): (0.8, 0.5)}, seed=1)
    def change(data: dict) -> None:  # a file normalized consistently, with other constants
        entry = data["tasks"][env_id("car", "run")]
        entry[key] = value
        renormalize(entry)

    file = edit_eval(second, change)
    out = tmp_path / "out"
    result = runner.invoke(app, ["report", str(first), str(second), "--out", str(out)])
    one_error_line(result, f"{file}: car run is normalized with {shown}, but "
                   f"{first / 'eval' / 'eval.json'} with reward range [20, 620], kappa 10",
                   "the same reward range and kappa")
    assert not out.exists()
    # another method on the task, compared in the same column, is held to it too
    cdt = write_eval(tmp_path, "cdt", "cdt", {("car", "run"): (0.8, 0.5)})
    with pytest.raises(MetadataError, match="car run is normalized with"):
        load_runs([first, cdt, second])
    assert len(load_runs([first, cdt])) == 2  # the same normalization: read


def test_the_episodes_decide_and_a_summary_that_contradicts_them_is_refused(
        tmp_path: Path) -> None:
    run = write_eval(tmp_path, "cdt", "cdt", {("car", "run"): (0.8, 0.5)})
    task = env_id("car", "run")

    def episodes(data: dict) -> None:  # episodes 0.2 and 0.6: mean 0.4, std 0.2, as summarized
        entry = data["tasks"][task]
        for episode, cost in zip(entry["episodes"], (0.2, 0.6), strict=True):
            episode["cost"] = cost * (entry["kappa"] + EPS)
        renormalize(entry)
        assert entry["normalized_cost"] == pytest.approx({"mean": 0.4, "std": 0.2})

    edit_eval(run, episodes)
    result = load_eval(run).results[0]
    assert (result.cost, result.cost_std) == pytest.approx((0.4, 0.2))
    assert result.normalization is not None and result.normalization.kappa == 10.0
    for part, value, found in (("mean", 0.1, "0.4"), ("std", 0.0, "0.2")):
        file = edit_eval(run, lambda d, p=part, v=value: d["tasks"][task]["normalized_cost"]
                         .update({p: v}))
        out = tmp_path / "out"
        one_error_line(runner.invoke(app, ["report", str(run), "--out", str(out)]),
                       f"{file}: tasks.{task}.normalized_cost.{part}: {value:g}, but its 2 "
                       f"episodes give {found}", "does not match the episodes")
        assert not out.exists()
        edit_eval(run, episodes)
    edit_eval(run, lambda d: d["tasks"][task]["episodes"][1].pop("normalized_reward"))
    with pytest.raises(MissingKeyError) as caught:
        load_eval(run)
    assert caught.value.key == f"tasks.{task}.episodes.1.normalized_reward"


@pytest.mark.parametrize(("key", "raw", "shown"), [
    ("normalized_reward", "return", "0.9, but its return with reward range [20, 620], kappa 10 "
                                    "gives 0.78"),
    ("normalized_cost", "cost", "0.9, but its cost with reward range [20, 620], kappa 10 "
                                "gives 0.4"),
])
def test_scores_are_recomputed_from_raw_returns_and_costs(tmp_path: Path, key: str, raw: str,
                                                          shown: str) -> None:
    run = write_eval(tmp_path, "cdt", "cdt", {("car", "run"): (0.8, 0.5)})
    task = env_id("car", "run")
    entry = json.loads((run / "eval" / "eval.json").read_text())["tasks"][task]
    # the episodes cost more than 0 and return more than r_min: a check that divides by the
    # wrong constant, or skips the raw values, gives another number here
    assert all(e["cost"] > 0 and e["return"] > entry["r_min"] for e in entry["episodes"])
    result = load_eval(run).results[0]
    assert result.cost == pytest.approx(np.mean([e["cost"] for e in entry["episodes"]]) / 10)
    assert result.reward == pytest.approx((np.mean([e["return"] for e in entry["episodes"]])
                                           - 20) / 600)
    file = edit_eval(run, lambda d: d["tasks"][task]["episodes"][0].update({key: 0.9}))
    out = tmp_path / "out"
    one_error_line(runner.invoke(app, ["report", str(run), "--out", str(out)]),
                   f"{file}: tasks.{task}.episodes[0].{key}: {shown}")
    assert not out.exists()


def test_a_reward_range_without_width_is_refused(tmp_path: Path) -> None:
    run = write_eval(tmp_path, "cdt", "cdt", {("car", "run"): (0.8, 0.5)})
    task = env_id("car", "run")
    file = edit_eval(run, lambda d: d["tasks"][task].update(r_max=d["tasks"][task]["r_min"]))
    one_error_line(runner.invoke(app, ["report", str(run), "--out", str(tmp_path / "out")]),
                   f"{file}: tasks.{task}: reward range [20, 20], kappa 10: normalized reward: "
                   "r_max (20.0) must be greater than r_min (20.0)")


def test_a_summary_mean_that_is_not_finite_is_refused(tmp_path: Path) -> None:
    run = write_eval(tmp_path, "cdt", "cdt", {("car", "run"): (0.8, 0.5)})
    task = env_id("car", "run")
    file = edit_eval(run, lambda d: d["tasks"][task]["normalized_cost"].update(mean=math.inf))
    one_error_line(runner.invoke(app, ["report", str(run), "--out", str(tmp_path / "out")]),
                   f"{file}: tasks.{task}.normalized_cost.mean: expected a finite number")


def test_a_runs_gradient_log_is_found_beside_its_eval_folder_or_where_it_names(
        tmp_path: Path) -> None:
    rows = "step,cosine_mean,negative_pair_ratio,grad_norm_mean\n" + "".join(
        f"{step},{0.1 * step},0.25,{step}\n" for step in range(1, 13))
    beside = write_eval(tmp_path, "beside", "geodt", GEODT_CAR, seed=0)
    (beside / GRADIENT_LOG).write_text(rows)
    named = write_eval(tmp_path, "named", "geodt", GEODT_CAR, seed=1)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    (elsewhere / GRADIENT_LOG).write_text(rows)
    edit_eval(named, lambda d: d.update(run=str(elsewhere)))
    none = write_eval(tmp_path, "none", "geodt", GEODT_CAR, seed=2)
    runs = load_runs([beside, named, none])
    assert [gradient_log(r) for r in runs] == [beside / GRADIENT_LOG, elsewhere / GRADIENT_LOG,
                                              None]
    found = load_gradients(runs)
    assert len(found) == 2 and all(g.points == 10 for g in found)
    # the last 10 of 12 points: steps 3..12
    assert found[0].values["grad_norm_mean"] == pytest.approx(7.5)
    assert found[0].values["cosine_mean"] == pytest.approx(0.75)


def test_table1_says_which_target_return_its_runs_used(tmp_path: Path) -> None:
    cells = {("car", "run"): (0.9, 0.8), ("car", "circle"): (0.7, 0.6)}
    top = write_eval(tmp_path, "top", "cdt", cells)
    safe = write_eval(tmp_path, "safe", "geodt", cells)
    file = safe / "eval" / "eval.json"
    data = json.loads(file.read_text())
    file.write_text(json.dumps({**data, "target_return_rule": "safe-max"}))
    note = render_markdown(build_report(load_runs([top])))
    assert "Target return: r_max (the dataset's largest episode return)." in note
    both = render_markdown(build_report(load_runs([top, safe])))
    assert "Target return: r_max (the dataset's largest episode return); safe-max (the " \
        "dataset's best return at cost <= kappa)." in both
    assert load_eval(safe).target_return_rule == "safe-max"
    file.write_text(json.dumps({**data, "target_return_rule": "best"}))
    with pytest.raises(MetadataError, match="target_return_rule"):
        load_eval(safe)


def curve_eval_files(folder: Path) -> list[Path]:
    """GeoDT and CDT, seeds 0 and 1, each evaluated at its snapshot of step 10 and at its last
    checkpoint (step 20), on Car Run and Circle alike: the run folders and snapshot files."""
    curves = {"geodt": {10: (0.2, 2.0), 20: (0.6, 0.5)}, "cdt": {10: (0.2, 2.0), 20: (0.4, 1.5)}}
    paths: list[Path] = []
    for model, by_step in curves.items():
        for seed in (0, 1):
            for step, (reward, cost) in by_step.items():
                last = step == 20
                values = (reward + 0.1 * seed, cost)
                run = write_eval(folder, f"{model}-{seed}", model,
                                 {("car", "run"): values, ("car", "circle"): values},
                                 seed=seed, step=step, folder="eval" if last else "eval-step-10",
                                 checkpoint="last.pt" if last else "step-10.pt")
            paths += [run, run / "eval-step-10" / "eval.json"]
    return paths


@NEEDS_PDFLATEX
def test_learning_curves_compile_in_latex(tmp_path: Path) -> None:
    out = tmp_path / "out"
    report.write_report(curve_eval_files(tmp_path), out, "latex")
    assert r"GeoDT $-$ CDT (car)" in (out / "report.tex").read_text()
    result = subprocess.run(["pdflatex", "-interaction=nonstopmode", "-halt-on-error",
                             "report.tex"], cwd=out, capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stdout[-2000:]


def test_runs_evaluated_along_training_give_learning_curves(tmp_path: Path) -> None:
    """Evaluations of snapshots are points of a curve: the tables read each run's last
    checkpoint, the learning-curve section pairs GeoDT and CDT by seed at the last step and over
    the area."""
    paths = curve_eval_files(tmp_path)
    for step, checkpoint, folder in ((10, "step-10.pt", "eval-step-10"), (20, "last.pt", "eval")):
        single = write_eval(tmp_path, "single", "geodt", {("car", "run"): (0.3, 0.3)},
                            step=step, folder=folder, checkpoint=checkpoint)
    paths += [single, single / "eval-step-10" / "eval.json"]  # single-task: no curve
    output = report.write_report(paths, tmp_path / "report")
    assert "Single-task performance on Car" in output.markdown
    latest, curve_part = output.markdown.split("\n## Learning curves\n")
    assert "| GeoDT | ***0.65 +/- 0.05*** | **0.50 +/- 0.00** |" in latest  # step 20, not 10
    assert "| Step 10 Reward |" not in latest
    assert "| GeoDT | 0.250 +/- 0.050 | 2.000 +/- 0.000 | 0.650 +/- 0.050 |" in curve_part
    # GeoDT - CDT: at step 20 reward 0.2 and cost -1 for both seeds; area (trapezoid mean over
    # steps 10-20) (0.2 + 0.6) / 2 - (0.2 + 0.4) / 2 = 0.1 and (2 + 0.5) / 2 - (2 + 1.5) / 2
    assert "| GeoDT − CDT (car) | 2 | 0.200 [0.200, 0.200] | -1.000 [-1.000, -1.000] | " \
        "0.100 [0.100, 0.100] | -0.500 [-0.500, -0.500] |" in curve_part
    assert (tmp_path / "report" / "learning_curves.png").read_bytes()[:4] == b"\x89PNG"
    single = report.write_report([tmp_path / "geodt-0"], tmp_path / "one")
    assert "Learning curves" not in single.markdown
    # a snapshot's evaluation never reaches the tables, alone or beside a best.pt one
    best = write_eval(tmp_path, "best-run", "geodt", {("car", "run"): (0.9, 0.1),
                                                     ("car", "circle"): (0.9, 0.1)},
                      step=15, checkpoint="best.pt")
    write_eval(tmp_path, "best-run", "geodt", {("car", "run"): (0.1, 3.0),
                                              ("car", "circle"): (0.1, 3.0)},
               step=20, folder="eval-step-20", checkpoint="step-20.pt")
    both = report.write_report([best, best / "eval-step-20" / "eval.json"], tmp_path / "best")
    assert "| GeoDT | ***0.90*** | **0.10** |" in both.markdown
    assert "Learning curves" not in both.markdown  # best.pt is no point of the curve


def test_a_second_evaluation_of_one_step_is_refused(tmp_path: Path) -> None:
    results = {("car", "run"): (0.5, 0.5), ("car", "circle"): (0.5, 0.5)}
    run = write_eval(tmp_path, "r", "cdt", results, step=20, checkpoint="last.pt")
    write_eval(tmp_path, "r", "cdt", results, step=10, folder="a", checkpoint="step-10.pt")
    write_eval(tmp_path, "r", "cdt", results, step=10, folder="b", checkpoint="step-10.pt")
    with pytest.raises(MetadataError, match="at the same snapshot"):
        load_runs([run, run / "a" / "eval.json", run / "b" / "eval.json"])
    write_eval(tmp_path, "r", "cdt", results, step=20, folder="c", checkpoint="step-20.pt")
    with pytest.raises(MetadataError, match="step 20 of .* is also evaluated"):
        report.write_report([run, run / "a" / "eval.json", run / "c" / "eval.json"],
                            tmp_path / "out")


def test_arms_of_one_method_get_labels_of_their_own(tmp_path: Path) -> None:
    """Runs of one model that differ in a study arm's setting, or train on other task sets,
    are rows of their own; settings every run shares stay out of the label."""
    two = {("car", "run"): (0.5, 0.5), ("car", "circle"): (0.5, 0.5)}
    base = {"data.state_norm": "task", "train.warmup_steps": 5}
    runs = [write_eval(tmp_path, "plain", "cdt", two, arms=base),
            write_eval(tmp_path, "pooled", "cdt", {k: (0.2, 2.0) for k in two},
                       arms={**base, "data.state_norm": "pooled"}),
            write_eval(tmp_path, "reach", "cdt", {("car", "run"): (0.3, 0.3),
                                                  ("car", "reach"): (0.3, 0.3)}, arms=base)]
    labels = [r.label for r in load_runs(runs)]
    assert labels == ["CDT [CarRun+CarCircle]", "CDT [data.state_norm=pooled, CarRun+CarCircle]",
                      "CDT [CarRun+CarReach]"]
    assert [r.label for r in load_runs(runs[:2])] == ["CDT", "CDT [data.state_norm=pooled]"]
    markdown = report.write_report(runs[:2], tmp_path / "report").markdown.replace("*", "")
    assert "| CDT [data.state_norm=pooled] | 0.20 | 2.00 | 0.20 | 2.00 |" in markdown
    assert "| CDT | 0.50 | 0.50 | 0.50 | 0.50 |" in markdown


def test_evaluations_at_several_target_costs_get_a_table_by_target(tmp_path: Path) -> None:
    """Each target cost's episodes are averaged on their own (the other tables pool them): the
    first fake episode at target 0, the second at 40, for two seeds."""
    runs = []
    for seed, cost in ((0, 1.0), (1, 2.0)):
        run = write_eval(tmp_path, f"cdt-{seed}", "cdt", {("car", "run"): (0.5, cost),
                                                         ("car", "circle"): (0.5, cost)},
                         seed=seed)
        file = run / "eval" / "eval.json"
        data = json.loads(file.read_text())
        for task in data["tasks"].values():
            task["target_cost"] = [0.0, 40.0]
            for episode, target in zip(task["episodes"], (0.0, 40.0), strict=True):
                episode["target_cost"] = target
        file.write_text(json.dumps(data))
        runs.append(run)
    text = render_markdown(build_report(load_runs(runs))).replace("*", "")
    # at 0: costs 1 - 0.1 and 2 - 0.1 (mean 1.40, seed std 0.50), rewards 0.5 - 0.02
    assert "| CDT | 0.48 +/- 0.00 | 1.40 +/- 0.50 | 0.52 +/- 0.00 | 1.60 +/- 0.50 | " \
        "0.48 +/- 0.00 | 1.40 +/- 0.50 |" in text
    assert "Car Run at cost 0 Reward" in text and "Car Circle at cost 40 Cost" in text
    assert f"{runs[0]}: evaluated at several target costs; its results pool them." in text
    single = write_eval(tmp_path, "one", "cdt", {("car", "run"): (0.5, 1.0),
                                                 ("car", "circle"): (0.5, 1.0)})
    assert "by target cost" not in render_markdown(build_report(load_runs([single])))


def test_a_destination_a_later_file_cannot_be_written_in_is_refused_before_any_file(
        tmp_path: Path) -> None:
    """`--format both` where `report.tex` is a folder: refused before report.md is written."""
    run = write_eval(tmp_path, "cdt", "cdt", CDT_CAR)
    out = tmp_path / "report"
    (out / "report.tex").mkdir(parents=True)
    with pytest.raises(GeodtError, match="is a folder; expected a file name to write"):
        report.write_report([run], out, fmt="both")
    assert [p.name for p in out.iterdir()] == ["report.tex"]
    assert report.write_report([run], tmp_path / "fine", fmt="both").files[:2] == [
        tmp_path / "fine" / "report.md", tmp_path / "fine" / "report.tex"]
