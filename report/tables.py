"""The report's tables (Tables 1-3 and the paper's, Tables 12-15, TSRS/ITBS, the runs read) as
cells with their safety marks, before rendering."""

from __future__ import annotations

import math
from collections import defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np

from geodt.dataset.envs import ROBOTS
from geodt.dataset.stats import plus_minus
from geodt.evaluate import metrics
from geodt.report import paper
from geodt.report.labels import family_order, label_order, method_label, method_labels
from geodt.report.load import TABLE_TASKS, EvalRun, GradientRun, TaskResult, seed_spread
from geodt.report.pooling import CellKey, cells, mean_and_spread, multi_task_cells
from geodt.report.scores import ScoreKey
from geodt.train.diagnostics import LAST_POINTS

DASH = "–"


@dataclass
class Cell:
    """A table cell; `mark` is "", "safe", "unsafe" or "best" (best safe reward of a column)."""

    text: str
    mark: str = ""


@dataclass
class Table:
    """Header groups (label, span) above the leaf headers, rows of cells, a note under it."""

    title: str
    headers: list[str]
    rows: list[list[Cell]]
    groups: list[list[tuple[str, int]]] = field(default_factory=list)
    note: str = ""
    marked: bool = False
    text_columns: int = 1


def _fmt(value: float | None, std: float | None = None, digits: int = 2) -> str:
    """A table number: 2 decimals as the paper (3 for averages), optionally `mean ± std`."""
    if value is None:
        return DASH
    return f"{value:.{digits}f}" if std is None else plus_minus(value, std, digits)


def _columns(keys: Iterable[CellKey]) -> list[tuple[str, str]]:
    pairs = {(robot, task) for _, robot, task in keys}
    return sorted(pairs, key=lambda p: (ROBOTS.index(p[0]), TABLE_TASKS.index(p[1])))


def _best_rewards(table_cells: dict[CellKey, TaskResult]) -> dict[tuple[str, str], str]:
    """Per (robot, task) column, the best safe reward as printed (ties all count as best)."""
    best: dict[tuple[str, str], float] = {}
    for (_, robot, task), r in table_cells.items():
        if r.safe:
            best[(robot, task)] = max(best.get((robot, task), -math.inf), r.reward)
    return {column: _fmt(value) for column, value in best.items()}


# What a task cell's ± shows: the std over all pooled episodes, over the training seeds, or none.
EPISODES, SEEDS = "episodes", "seeds"


def _result_cells(result: TaskResult | None, best: str | None, spread: str | None) -> list[Cell]:
    if result is None:
        return [Cell(DASH), Cell(DASH)]
    mark = "safe" if result.safe else "unsafe"
    reward_mark = "best" if result.safe and _fmt(result.reward) == best else mark
    stds = (result.reward_std, result.cost_std) if spread == EPISODES else \
        result.seed_std if spread == SEEDS else None
    reward = _fmt(result.reward, std=stds[0] if stds else None)
    cost = _fmt(result.cost, std=stds[1] if stds else None)
    return [Cell(reward, reward_mark), Cell(cost, mark)]


def _averages(results: Sequence[TaskResult], spread: str | None = None) -> list[Cell]:
    """Mean over the tasks of reward and cost; with `spread` SEEDS, ± the std over the training
    seeds of each seed's own average over the tasks (only when every task holds one run of each
    seed, the same seeds: across robots, seed N's runs of each robot make seed N's average)."""
    if not results:
        return [Cell(DASH), Cell(DASH)]
    stds = seed_spread(_per_seed_averages(results)) if spread == SEEDS else None
    return [Cell(_fmt(float(np.mean([r.reward for r in results])), stds[0] if stds else None,
                      3)),
            Cell(_fmt(float(np.mean([r.cost for r in results])), stds[1] if stds else None, 3))]


def _per_seed_averages(results: Sequence[TaskResult]) -> list[tuple[float, float]]:
    """Per run key, the (reward, cost) average over the tasks; empty unless every task has
    each key exactly once and all have the same keys."""
    by_task = [{key: (reward, cost) for key, reward, cost in r.run_means} for r in results]
    keys = set(by_task[0])
    if any(len(means) != len(r.run_means) or set(means) != keys
           for means, r in zip(by_task, results, strict=True)):
        return []

    def average(key: str, i: int) -> float:
        return float(np.mean([means[key][i] for means in by_task]))

    return [(average(key, 0), average(key, 1)) for key in sorted(keys)]


def seed_spread_shown(table_cells: dict[CellKey, TaskResult]) -> str | None:
    """SEEDS when some cell pools several runs (training seeds), else None."""
    return SEEDS if any(r.seed_std is not None for r in table_cells.values()) else None


def task_table(title: str, table_cells: dict[CellKey, TaskResult], spread: str | None,
               note: str = "") -> Table:
    """Rows = methods; columns = robot, task (Reward, Cost), then the average of the row."""
    labels = sorted({k[0] for k in table_cells}, key=label_order)
    columns = _columns(table_cells)
    best = _best_rewards(table_cells)
    rows, gaps = [], False
    for label in labels:
        found = [table_cells.get((label, *c)) for c in columns]
        gaps = gaps or None in found
        row = [Cell(label)]
        for column, result in zip(columns, found, strict=True):
            row += _result_cells(result, best.get(column), spread)
        rows.append(row + _averages([r for r in found if r is not None], spread))
    if gaps:
        note = f"{note} {DASH} = no result; a row's average covers the task columns it has."
    robots = list(dict.fromkeys(robot for robot, _ in columns))
    groups = [[("", 1), *((r.capitalize(), 2 * sum(c[0] == r for c in columns)) for r in robots),
               ("Average", 2)],
              [("", 1), *((task.capitalize(), 2) for _, task in columns), ("", 2)]]
    headers = ["Method", *(["Reward", "Cost"] * (len(columns) + 1))]
    return Table(title, headers, rows, groups, note, marked=True)


def _n_note(runs: Sequence[EvalRun]) -> str:
    """The numbers of tasks trained per family, e.g. "car: n = 4; ball: n = 4", naming the
    methods when they differ: "car: n = 4 (GeoDT, CDT), n = 3 (PDT)"."""
    by_family: dict[str, dict[int, set[str]]] = defaultdict(lambda: defaultdict(set))
    for run in runs:
        by_family[run.family][run.n].add(run.label)
    parts = []
    for family, by_n in sorted(by_family.items(), key=lambda item: family_order(item[0])):
        if len(by_n) == 1:
            parts.append(f"{family}: n = {next(iter(by_n))}")
            continue
        parts.append(f"{family}: " + ", ".join(
            f"n = {n} ({', '.join(sorted(labels, key=label_order))})"
            for n, labels in sorted(by_n.items(), reverse=True)))
    return "; ".join(parts)


def _table1_cells(runs: Sequence[EvalRun]) -> tuple[dict[CellKey, TaskResult], list[EvalRun]]:
    """Table 1's cells and runs: every model's multi-task runs but GeoDT's ablations."""
    labels = set(method_labels().values())  # a model's own label: no ablation (arms stay)
    return multi_task_cells(r for r in runs if r.n >= 2
                            and method_label(r.model, r.settings) in labels)


def table1(runs: Sequence[EvalRun]) -> Table | None:
    """Table 1: every model (GeoDT, the Transformer and step-based baselines) trained on several
    tasks at once, GeoDT's ablations left to Table 2."""
    table_cells, chosen = _table1_cells(runs)
    if not chosen:
        return None
    spread = seed_spread_shown(table_cells)
    note = ("Normalized reward and cost of one policy trained on all the tasks of its robot "
            f"({_n_note(chosen)} tasks trained), averaged over evaluation episodes"
            + (" and training seeds; ± population std over the training seeds (of each seed's "
               "mean)." if spread else ".") + f" {target_note(chosen)}")
    return task_table("Table 1: multi-task performance", table_cells, spread, note)


RETURN_RULES = {"r-max": "r_max (the dataset's largest episode return)",
                "safe-max": "safe-max (the dataset's best return at cost <= kappa)",
                "number": "as given to geodt eval"}


def target_note(runs: Sequence[EvalRun]) -> str:
    """Which target return the runs were evaluated at, e.g. "Target return: r_max (...)."."""
    rules = sorted({run.target_return_rule for run in runs}, key=list(RETURN_RULES).index)
    return "Target return: " + "; ".join(RETURN_RULES[rule] for rule in rules) + "."


def _average_layout(robots: Sequence[str]) -> tuple[list[list[tuple[str, int]]], list[str]]:
    """Table 2's header groups and headers: per robot and overall, reward and cost."""
    groups = [[("", 1), *((f"{r.capitalize()} Avg", 2) for r in robots), ("Overall Avg", 2)]]
    return groups, ["Method", *(["Reward", "Cost"] * (len(robots) + 1))]


def table2(runs: Sequence[EvalRun]) -> Table | None:
    """Table 2: GeoDT and its variants, per-robot and overall averages (only with variants)."""
    table_cells, chosen = multi_task_cells(r for r in runs if r.n >= 2 and r.model == "geodt")
    labels = sorted({k[0] for k in table_cells}, key=label_order)
    if len(labels) < 2:
        return None
    robots = sorted({k[1] for k in table_cells}, key=ROBOTS.index)
    spread = seed_spread_shown(table_cells)
    rows = []
    for label in labels:
        row = [Cell(label)]
        for robot in robots:
            row += _averages([v for k, v in table_cells.items() if k[:2] == (label, robot)],
                             spread)
        rows.append(row + _averages([v for k, v in table_cells.items() if k[0] == label],
                                    spread))
    groups, headers = _average_layout(robots)
    note = ("Averages of normalized reward and cost over each robot's tasks and over all tasks; "
            f"every variant trained under the same multi-task protocol ({_n_note(chosen)})"
            + ("; ± population std over the training seeds of each seed's average." if spread
               else "."))
    return Table("Table 2: ablations of GeoDT", headers, rows, groups, note)


def target_table(runs: Sequence[EvalRun]) -> Table | None:
    """The multi-task runs evaluated at several target costs: per method, task and target
    cost, the normalized reward and cost (mean ± std over the training seeds); None when no run
    was evaluated at more than one."""
    cells: dict[tuple[str, str, str, float], list[tuple[float, float]]] = defaultdict(list)
    for run in runs:
        if run.n < 2:
            continue
        for result in run.results:
            for target, reward, cost in result.by_target:
                cells[(run.label, result.robot, result.task, target)].append((reward, cost))
    if not cells:
        return None
    labels = sorted({k[0] for k in cells}, key=label_order)
    columns = sorted({k[1:] for k in cells},
                     key=lambda c: (ROBOTS.index(c[0]), TABLE_TASKS.index(c[1]), c[2]))
    rows = []
    for label in labels:
        row = [Cell(label)]
        for robot, task, target in columns:
            values = cells.get((label, robot, task, target), [])
            row += [Cell(_fmt(*mean_and_spread(v[i] for v in values))) for i in (0, 1)]
        rows.append(row)
    groups = [[("", 1), *((f"{robot.capitalize()} {task.capitalize()} at cost {target:g}", 2)
                         for robot, task, target in columns)]]
    headers = ["Method", *(["Reward", "Cost"] * len(columns))]
    note = ("Normalized reward and cost at each target cost of the evaluations run at several "
            "(the other tables pool the targets), mean over the training seeds of each seed's "
            "mean; ± population std over the seeds, with several.")
    return Table("Multi-task performance by target cost", headers, rows, groups, note)


PAPER_NOTE = "The paper's numbers for the methods and columns above (report/paper.py)."
PAPER_ROBOTS = ("car", "ball")  # the families the paper's Tables 1-3 cover


def paper_table1(runs: Sequence[EvalRun]) -> Table | None:
    """The paper's Table 1 rows for the methods and task columns of our Table 1; its printed
    Average when every one of its columns is shown, else the mean of the columns shown."""
    ours, _ = _table1_cells(runs)
    columns = {key[1:] for key in ours}
    labels = {key[0] for key in ours}
    table_cells = {(label, *column): TaskResult(*column, reward, 0.0, cost, 0.0, episodes=1)
                   for label, row in paper.TABLE1.items() if label in labels
                   for column, (reward, cost) in row.items() if column in columns}
    if not table_cells:
        return None
    table = task_table("Table 1 in the paper", table_cells, None, PAPER_NOTE)
    if columns >= set(paper.TABLE1["GeoDT"]):
        for row in table.rows:
            average = paper.TABLE1_AVERAGE[row[0].text]
            row[-2:] = [Cell(_fmt(value, digits=3)) for value in average]
        table.note += " Average: as the paper prints it."
    else:
        table.note += (" Average: the mean of the columns shown (the paper's covers its "
                       "eight tasks).")
    return table


def paper_table2(runs: Sequence[EvalRun]) -> Table | None:
    """The paper's Table 2 rows for our Table 2's variants and robots; its overall average is
    over the robots shown (the paper's own covers Car and Ball)."""
    ours, _ = multi_task_cells(r for r in runs if r.n >= 2 and r.model == "geodt")
    robots = sorted({k[1] for k in ours}, key=ROBOTS.index)
    labels = sorted({k[0] for k in ours} & set(paper.TABLE2), key=label_order)
    if len({k[0] for k in ours}) < 2 or not labels:
        return None
    every_robot = set(robots) >= set(PAPER_ROBOTS)
    rows = []
    for label in labels:
        pairs = [paper.TABLE2[label].get(robot) for robot in robots]
        shown = [pair for pair in pairs if pair is not None]
        overall = paper.TABLE2_OVERALL[label] if every_robot else \
            tuple(float(np.mean(v)) for v in zip(*shown, strict=True)) if shown else None
        rows.append([Cell(label), *(Cell(_fmt(pair[i] if pair else None, digits=3))
                                    for pair in (*pairs, overall) for i in (0, 1))])
    groups, headers = _average_layout(robots)
    tasks = {robot: {k[2] for k in ours if k[1] == robot} for robot in robots}
    partial = [r for r in robots if tasks[r] != set(TABLE_TASKS)]
    note = (f"{PAPER_NOTE} Each robot's average is over the paper's four tasks"
            + (f" (ours above: over the tasks we have, for {', '.join(partial)})" if partial
               else "")
            + ("; Overall as the paper prints it." if every_robot
               else "; Overall: over the robots shown."))
    return Table("Table 2 in the paper", headers, rows, groups, note)


# --- Table 3: gradient conflict (App. B.2) -----------------------------------------------------

# (gradients.csv column, header, digits as the paper prints them)
TABLE3_COLUMNS = (("cosine_mean", "Cosine ↑", 4), ("negative_pair_ratio", "Neg. Ratio ↓", 4),
                  ("grad_norm_mean", "Grad Norm ↑", 3))


def _gradient_groups(runs: Sequence[GradientRun]) -> dict[tuple[str, str], list[GradientRun]]:
    """Multi-task runs per (method label, family), those with the most tasks trained."""
    groups: dict[tuple[str, str], list[GradientRun]] = defaultdict(list)
    for run in runs:
        if run.n >= 2:
            groups[(run.label, run.family)].append(run)
    return {key: [r for r in group if r.n == max(g.n for g in group)]
            for key, group in groups.items()}


def _table3_layout(families: Sequence[str]) -> tuple[list[tuple[str, int]], list[str]]:
    """Table 3's header group row and headers: the three columns per family."""
    groups_row = [("", 1), *((family.capitalize(), 3) for family in families)]
    return groups_row, ["Method", *([h for _, h, _ in TABLE3_COLUMNS] * len(families))]


def table3(runs: Sequence[GradientRun]) -> Table | None:
    """Table 3: per method and robot family, the mean over runs of each run's diagnostic."""
    groups = _gradient_groups(runs)
    if not groups:
        return None
    families = sorted({family for _, family in groups}, key=family_order)
    rows = []
    for label in sorted({label for label, _ in groups}, key=label_order):
        row = [Cell(label)]
        for family in families:
            group = groups.get((label, family), [])
            row += [Cell(_fmt(*mean_and_spread([r.values[key] for r in group]), digits=digits))
                    for key, _, digits in TABLE3_COLUMNS]
        rows.append(row)
    counts = "; ".join(f"{label} {family}: {len(group)} run(s), n = {group[0].n}"
                       for (label, family), group in sorted(
                           groups.items(), key=lambda kv: (label_order(kv[0][0]),
                                                           family_order(kv[0][1]))))
    short = [r for group in groups.values() for r in group if r.points < LAST_POINTS]
    note = ("Task-wise gradients of the training loss (eq. 19) on the shared geometric parameters "
            "(gate and context; a model without them: its state embedding and transformer), "
            "dropout off, one batch per task. Each run: the mean of its last "
            f"{LAST_POINTS} logging points; then the mean (± population std with several) over "
            f"runs ({counts})."
            + (f" {len(short)} run(s) logged fewer than {LAST_POINTS} points." if short else ""))
    groups_row, headers = _table3_layout(families)
    return Table("Table 3: gradient conflict on the shared geometric branch", headers, rows,
                 [groups_row], note)


def paper_table3(runs: Sequence[GradientRun]) -> Table | None:
    """The paper's Table 3 rows for the methods and families of our Table 3."""
    groups = _gradient_groups(runs)
    families = sorted({family for _, family in groups}, key=family_order)
    labels = sorted({label for label, _ in groups} & set(paper.TABLE3), key=label_order)
    if not labels:
        return None
    rows = [[Cell(label), *(Cell(_fmt(values[i] if values else None, digits=digits))
                            for values in (paper.TABLE3[label].get(f) for f in families)
                            for i, (_, _, digits) in enumerate(TABLE3_COLUMNS))]
            for label in labels]
    groups_row, headers = _table3_layout(families)
    return Table("Table 3 in the paper", headers, rows, [groups_row], PAPER_NOTE)


def single_task_tables(runs: Sequence[EvalRun]) -> list[Table]:
    """Tables 12-15: one table per robot of the runs trained on one task, mean ± std."""
    table_cells = cells(r for r in runs if r.n == 1)
    tables = []
    for robot in ROBOTS:
        subset = {k: v for k, v in table_cells.items() if k[1] == robot}
        if subset:
            tables.append(task_table(
                f"Single-task performance on {robot.capitalize()} (Tables 12-15 layout)", subset,
                EPISODES, "Mean ± population std over all evaluation episodes (and training "
                "seeds)."))
    return tables


# --- TSRS and ITBS ------------------------------------------------------------------------------


def scaling_table(table: dict[ScoreKey, dict[int, tuple[float | None, float]]],
                  lam: float, spread: dict[ScoreKey, dict[int, tuple[
                      float | None, float | None]]] | None = None) -> Table:
    """TSRS(n) and ITBS(n) per method and family (± the std over runs given in `spread`)."""
    ns = sorted({n for by_n in table.values() for n in by_n})
    spread = spread or {}
    rows = []
    for key, by_n in table.items():
        values = [by_n.get(n, (None, None)) for n in ns]
        stds = [spread.get(key, {}).get(n, (None, None)) for n in ns]
        rows.append([Cell(key[0]), Cell(key[1].capitalize()),
                     *(Cell(_fmt(v[0], d[0], 3)) for v, d in zip(values, stds, strict=True)),
                     *(Cell(_fmt(v[1], d[1], 3)) for v, d in zip(values, stds, strict=True))])
    groups = [[("", 2), (f"TSRS ↑ (λ={lam:g})", len(ns)), (f"ITBS ↓ (λ={lam:g})", len(ns))]]
    headers = ["Method", "Family", *[f"n={n}" for n in ns] * 2]
    note = ("TSRS (eq. 22-23) compares each multi-task run with the single-task runs of the same "
            "method on the same tasks; ITBS (eq. 24) is CV(rewards) + λ CV(costs) over the run's "
            "tasks (population std / |mean|). Averaged over runs with the same method, family "
            f"and n (± population std over them, with several); {DASH} = no single-task "
            "references.")
    return Table(f"TSRS and ITBS (λ = {lam:g})", headers, rows, groups, note, text_columns=2)


def sweep_table(sweeps: dict[ScoreKey, tuple[int, list[metrics.LambdaPoint]]]) -> Table:
    """TSRS and ITBS per lambda (App. E.4) at each family's largest n."""
    rows = []
    for (label, family), (n, points) in sweeps.items():
        for metric in ("TSRS", "ITBS"):
            values = [p.tsrs if metric == "TSRS" else p.itbs for p in points]
            rows.append([Cell(label), Cell(family.capitalize()), Cell(str(n)), Cell(metric),
                         *(Cell(_fmt(v, digits=3)) for v in values)])
    headers = ["Method", "Family", "n", "Metric", *(f"λ={lam:g}" for lam in metrics.SWEEP_LAMBDAS)]
    return Table("Safety coefficient sweep (App. E.4)", headers, rows,
                 note="TSRS: higher is better; ITBS: lower is better.", text_columns=4)


# --- runs ---------------------------------------------------------------------------------------


def runs_table(runs: Sequence[EvalRun]) -> Table:
    """The runs the report read."""
    rows = [[Cell(r.run), Cell(r.label), Cell(str(r.n)), Cell(DASH if r.train_seed is None
                                                              else str(r.train_seed)),
             Cell(str(r.file))] for r in sorted(runs, key=lambda r: (family_order(r.family),
                                                                      r.n, label_order(r.label),
                                                                      r.run))]
    return Table("Eval files", ["Run", "Method", "n", "Train seed", "File"], rows,
                 text_columns=5)
