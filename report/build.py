"""`geodt report`: the paper's result tables and figures from `geodt eval` result files.

Reads `RUN_DIR/eval/eval.json` (schema `geodt-eval/1`) of each run and builds:

- Table 1: multi-task runs (n >= 2 tasks trained) of GeoDT, CDT and PDT, one row per method,
  columns by robot (car, ball, drone, ant) then task (run, circle, reach, gather), normalized
  reward and cost, and their averages over the task columns shown. Per method and robot the runs
  with the most tasks are used.
- Table 2: the GeoDT variants (ablations, Table 2 of the paper): per-robot and overall averages.
- Table 3: the gradient-conflict diagnostic (App. B.2) of the multi-task runs that logged it
  (`RUN_DIR/gradients.csv`, `--set train.gradient_diagnostic=true`): mean pairwise cosine,
  negative-pair ratio and gradient norm, each run the mean of its last 10 logging points, then the
  mean over the runs (training seeds) of a method and robot.
- Tables 12-15: single-task runs (n = 1), one table per robot, mean ± std.
- TSRS(n) and ITBS(n) (eq. 22-24) per method and robot, a lambda sweep (App. E.4) at the largest
  n, and the Figure 2 and Figure 5 style plots.
- Figure 3 style: the zero-shot budget sweeps of the runs that have `eval/sweep.json` (written by
  `geodt eval --sweep-costs`), all methods on the same axes per task.
- Learning curves, when multi-task runs are evaluated at their snapshots (eval files of
  `step-N.pt`, with `checkpoint_step`) besides their last checkpoint: per method and step the
  mean ± std over seeds of the average normalized reward and cost, GeoDT minus each other method
  seed-paired at the last step and over the curve's area with bootstrap intervals
  (report/curves.py), and their figure. The other tables never read a snapshot's evaluation.

Runs with the same method label on the same task (several training seeds) are pooled into the
mean and population std of all their episodes (each run weighted by its episode count). Reading
refuses a second eval file of one run and seed, a task normalized with two reward ranges or
kappas, and a summary its episodes contradict (`load.load_runs`).
Tasks a run was evaluated on but not trained on are left out.
"""

from __future__ import annotations

import json
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from geodt.core.atomic import write_text_atomic
from geodt.evaluate import metrics
from geodt.evaluate.runner import check_destination
from geodt.report.curves import (
    curve_points,
    curve_tables,
    plot_learning_curves,
    reference_comparisons,
)
from geodt.report.document import Report, Section
from geodt.report.figures import plot_budget_sweep, plot_scaling, plot_sweep
from geodt.report.labels import label_order
from geodt.report.load import (
    EvalRun,
    GradientRun,
    SweepCurve,
    load_gradients,
    load_runs,
    load_sweeps,
    table_evaluations,
)
from geodt.report.render import render_latex, render_markdown
from geodt.report.scores import (
    RunScore,
    lambda_sweeps,
    scaling,
    scaling_spread,
    score_runs,
    sweep_gaps,
)
from geodt.report.tables import (
    paper_table1,
    paper_table2,
    paper_table3,
    runs_table,
    scaling_table,
    single_task_tables,
    sweep_table,
    table1,
    table2,
    table3,
    target_table,
)

FORMATS = ("markdown", "latex", "both")
DEFAULT_OUT = Path("runs/report")
FIGURE_BUDGET = "budget_sweep.png"
FIGURE_SCALING = "tsrs_itbs_vs_n.png"
FIGURE_SWEEP = "tsrs_itbs_vs_lambda.png"
FIGURE_LEARNING = "learning_curves.png"


def _setting_notes(runs: Sequence[EvalRun]) -> list[str]:
    """Settings that differ between runs pooled under one method label."""
    notes = []
    by_label: dict[str, list[EvalRun]] = defaultdict(list)
    for run in runs:
        by_label[run.label].append(run)
    for label in sorted(by_label, key=label_order):
        group = by_label[label]
        keys = sorted({k for r in group for k in r.settings})
        for key in keys:
            values = sorted({json.dumps(r.settings.get(key)) for r in group})
            if len(values) > 1:
                notes.append(f"{label}: runs pooled under this label differ in {key} "
                             f"({', '.join(values)}).")
    return notes


def _run_notes(runs: Sequence[EvalRun], scores: Sequence[RunScore]) -> list[str]:
    notes = []
    for s in scores:
        if s.missing:
            notes.append(f"TSRS skipped for {s.run.run} ({s.run.label}, n={s.run.n}): no "
                         f"single-task {s.run.label} reference for {', '.join(s.missing)}.")
        if s.out_of_range:
            notes.append(f"TSRS of {s.run.run} ({s.run.label}, n={s.run.n}) is not a "
                         f"meaningful score: on {', '.join(s.out_of_range)} a negative "
                         "normalized value puts its relative change (eq. 23) outside [-1, 1]; "
                         "eq. 23 assumes values >= 0.")
    notes += sweep_gaps(scores)
    for run in runs:
        if len(run.results) < run.n:
            notes.append(f"{run.run}: evaluated on {len(run.results)} of its {run.n} trained "
                         "tasks; left out of TSRS and ITBS.")
        if run.pooled_targets:
            notes.append(f"{run.run}: evaluated at several target costs; its results pool them.")
    return notes + _setting_notes(runs)


def build_report(runs: Sequence[EvalRun], lam: float = metrics.DEFAULT_LAMBDA,
                 curves: Sequence[SweepCurve] = (),
                 gradients: Sequence[GradientRun] = (), with_paper: bool = False,
                 along: Sequence[EvalRun] = ()) -> Report:
    """The tables, notes and figure data of a set of runs (and of their budget sweeps and
    gradient diagnostics); `with_paper` puts the paper's Tables 1-3 after ours. `along`: every
    evaluation, snapshots' too, for the learning curves (`runs`: the tables' ones)."""
    metrics.check_lambda(lam)
    scores = score_runs(runs, lam)
    scale, sweeps = scaling(scores), lambda_sweeps(scores)
    ours_and_paper = ((table1, paper_table1), (table2, paper_table2))
    performance = [t for make, make_paper in ours_and_paper
                   for t in (make(runs), make_paper(runs) if with_paper else None)
                   if t is not None]
    by_target = target_table(runs)
    performance += [by_target] if by_target else []
    sections = [Section("Multi-task performance", performance)] if performance else []
    conflict = table3(gradients)
    if conflict:
        tables = [conflict, paper_table3(gradients) if with_paper else None]
        sections.append(Section("Gradient conflict (App. B.2)", [t for t in tables if t]))
    singles = single_task_tables(runs)
    if singles:
        sections.append(Section("Single-task performance", singles))
    if scale:
        sections.append(Section("Scaling robustness", [scaling_table(scale, lam,
                                                                     scaling_spread(scores)),
                                                       sweep_table(sweeps)], figures=[
            (FIGURE_SCALING, "TSRS and ITBS vs the number of tasks n (Figure 2 style)"),
            (FIGURE_SWEEP, "TSRS and ITBS vs λ at the largest n (Figure 5 style)")]))
    if curves:
        methods = ", ".join(dict.fromkeys(c.label for c in curves))
        sections.append(Section("Zero-shot budget sweep", notes=[
            f"From the runs' sweep.json ({methods}): normalized reward and episode cost against "
            "the target cost, mean ± std over seeds; dashed: the dataset's largest episode cost; "
            "black: the ideal y = x."],
            figures=[(FIGURE_BUDGET, "Reward and cost vs target cost (Figure 3 style)")]))
    learning = curve_points(along)
    if learning:
        comparisons, unpaired = reference_comparisons(learning)
        sections.append(Section("Learning curves", curve_tables(learning, comparisons), notes=[
            "From the multi-task runs' evaluations of their snapshots and last checkpoints: the "
            "average normalized reward and cost over each run's tasks, mean ± std over training "
            "seeds; the other tables never read a snapshot's evaluation.", *unpaired],
            figures=[(FIGURE_LEARNING, "Reward and cost vs training step, ± std over seeds")]))
    sections.append(Section("Runs read", [runs_table(runs)], _run_notes(runs, scores)))
    return Report(lam, sections, scale, sweeps, list(curves), learning)


@dataclass
class ReportOutput:
    """What `write_report` produced: the markdown text and the files written."""

    markdown: str
    files: list[Path]


def write_report(run_dirs: Sequence[str | Path], out: str | Path = DEFAULT_OUT,
                 fmt: str = "markdown", lam: float = metrics.DEFAULT_LAMBDA,
                 with_paper: bool = False) -> ReportOutput:
    """Read the runs' eval results; write report.md and/or report.tex and the PNGs to `out`
    (`with_paper`: the paper's Tables 1-3 after ours)."""
    if fmt not in FORMATS:
        raise ValueError(f"--format: {fmt!r}; expected one of {', '.join(FORMATS)}")
    metrics.check_lambda(lam)
    evaluations = load_runs(run_dirs)
    runs = table_evaluations(evaluations)
    report = build_report(runs, lam, load_sweeps(run_dirs), load_gradients(runs), with_paper,
                          along=evaluations)
    out = Path(out)
    markdown = render_markdown(report)
    check_destination(out, *report_files(report, fmt))  # before any file is written
    files = []
    if fmt in ("markdown", "both"):
        write_text_atomic(out / "report.md", markdown)
        files.append(out / "report.md")
    if fmt in ("latex", "both"):
        write_text_atomic(out / "report.tex", render_latex(report))
        files.append(out / "report.tex")
    if report.scaling:
        files += [plot_scaling(report.scaling, out / FIGURE_SCALING),
                  plot_sweep(report.sweeps, out / FIGURE_SWEEP)]
    if report.curves:
        files.append(plot_budget_sweep(report.curves, out / FIGURE_BUDGET))
    if report.learning:
        files.append(plot_learning_curves(report.learning, out / FIGURE_LEARNING))
    return ReportOutput(markdown, files)


def report_files(report: Report, fmt: str) -> list[str]:
    """The names `write_report` writes into its folder, in the order it writes them."""
    names = [name for name, wanted in (("report.md", fmt in ("markdown", "both")),
                                       ("report.tex", fmt in ("latex", "both"))) if wanted]
    names += [FIGURE_SCALING, FIGURE_SWEEP] if report.scaling else []
    names += [FIGURE_BUDGET] if report.curves else []
    return names + ([FIGURE_LEARNING] if report.learning else [])
