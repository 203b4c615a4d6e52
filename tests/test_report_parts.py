"""The report's small parts, each alone: method labels and their order, the order of robot
families, the paper's numbers (each table agrees with the others where the paper's own
arithmetic ties them), and the markdown and LaTeX renderings of hand-made tables."""

from __future__ import annotations

import numpy as np
import pytest

from geodt.report import paper
from geodt.report.document import Report, Section
from geodt.report.labels import family_order, label_order, method_label
from geodt.report.render import (
    LATEX_LEGEND,
    MARKDOWN_LEGEND,
    latex_table,
    markdown_table,
    render_latex,
    render_markdown,
    tex,
)
from geodt.report.tables import Cell, Table

# --- labels --------------------------------------------------------------------------------------


def test_labels_sort_by_model_row_then_by_how_many_ablations_then_which() -> None:
    labels = ["Mystery", "CDT", "GeoDT w/o feasibility weighting, w/o prototype",
              "GeoDT w/o prototype", "GeoDT w/o feasibility weighting", "GeoDT", "PDT"]
    assert sorted(labels, key=label_order) == [
        "GeoDT", "GeoDT w/o feasibility weighting", "GeoDT w/o prototype",
        "GeoDT w/o feasibility weighting, w/o prototype", "CDT", "PDT", "Mystery"]


def test_a_label_of_no_known_model_sorts_after_every_known_one() -> None:
    assert label_order("Aardvark") > label_order("BC-Safe") > label_order("GeoDT")


def test_families_sort_by_their_robots_in_order_an_unknown_robot_last() -> None:
    assert family_order("car+ball") == (0, 1) and family_order("ball+car") == (1, 0)
    assert family_order("ball") > family_order("car")
    assert family_order("boat") == (4,)


def test_ablation_parts_and_prototype_counts_name_geodt_runs_only() -> None:
    """A setting named like one of GeoDT's ablations leaves another model's label alone."""
    for model, label in (("pdt", "PDT"), ("cdt", "CDT"), ("bc_all", "BC-All")):
        assert method_label(model, {"prototypes": 0, "decomposition": False,
                                    "lambda_bal": 0.5}) == label


# --- the paper's numbers -------------------------------------------------------------------------


def _family_mean(method: str, robot: str) -> tuple[float, float]:
    cells = [paper.TABLE1[method][(robot, task)] for task in ("run", "circle", "reach", "gather")]
    reward, cost = np.mean(cells, axis=0)
    return float(reward), float(cost)


@pytest.mark.parametrize("method", sorted(paper.TABLE1))
def test_table1_averages_are_the_means_of_their_eight_cells(method: str) -> None:
    """Within 0.011: the paper's own averages are up to 0.01 off the mean of its cells (CDT's
    cost 0.836, its cells' mean 0.846); a reward and cost swapped in a cell moves it more."""
    cells = list(paper.TABLE1[method].values())
    assert len(cells) == 8
    assert np.mean(cells, axis=0) == pytest.approx(paper.TABLE1_AVERAGE[method], abs=0.011)


def test_table2_geodt_row_is_table1s_car_and_ball_averages() -> None:
    for robot in ("car", "ball"):
        assert _family_mean("GeoDT", robot) == pytest.approx(paper.TABLE2["GeoDT"][robot],
                                                             abs=0.002)
    assert paper.TABLE2_OVERALL["GeoDT"] == paper.TABLE1_AVERAGE["GeoDT"]


@pytest.mark.parametrize("method", sorted(paper.TABLE2))
def test_table2_overall_is_the_mean_of_car_and_ball(method: str) -> None:
    """Within 0.01: the paper's w/o L_geo overall reward (0.659) is 0.009 off its own mean."""
    mean = np.mean([paper.TABLE2[method]["car"], paper.TABLE2[method]["ball"]], axis=0)
    assert mean == pytest.approx(paper.TABLE2_OVERALL[method], abs=0.01)


# --- rendering -----------------------------------------------------------------------------------


def grouped_table() -> Table:
    """Two header levels over four number columns; each mark once, a "|" and a "<=" in it."""
    cells = [Cell("GeoDT"), Cell("0.70 ± 0.01", "safe"), Cell("0.5|1", "best"),
             Cell("1.2", "unsafe"), Cell("x")]
    return Table("Table X", ["Method", "Reward", "Cost", "Reward", "Cost"], [cells],
                 groups=[[("", 1), ("Car", 4)], [("", 1), ("Run", 2), ("Circle", 2)]],
                 note="costs <= 1 are safe", marked=True)


def plain_table(text_columns: int = 1) -> Table:
    return Table("Plain", ["A", "B", "C"], [[Cell("a"), Cell("b"), Cell("c")]],
                 text_columns=text_columns)


def test_a_markdown_table_flattens_its_groups_escapes_bars_and_marks_its_cells() -> None:
    assert markdown_table(grouped_table()).splitlines() == [
        "### Table X", "",
        "| Method | Car Run Reward | Car Run Cost | Car Circle Reward | Car Circle Cost |",
        "|---|---|---|---|---|",
        "| GeoDT | **0.70 +/- 0.01** | ***0.5\\|1*** | 1.2 | x |",
        "", f"Note: costs <= 1 are safe {MARKDOWN_LEGEND}"]


def test_an_unmarked_markdown_table_has_no_legend_and_no_note_without_one() -> None:
    assert markdown_table(plain_table()).splitlines() == [
        "### Plain", "", "| A | B | C |", "|---|---|---|", "| a | b | c |"]


def test_a_latex_table_has_spanning_group_rows_with_their_rules_and_marked_cells() -> None:
    assert latex_table(grouped_table()).splitlines() == [
        r"\begin{table}[H]", r"\centering", r"\caption*{Table X}",
        r"\resizebox{\ifdim\width>\linewidth\linewidth\else\width\fi}{!}{%",
        r"\begin{tabular}{lcccc}", r"\toprule",
        r" & \multicolumn{4}{c}{Car} \\", r"\cmidrule(lr){2-5}",
        r" & \multicolumn{2}{c}{Run} & \multicolumn{2}{c}{Circle} \\",
        r"\cmidrule(lr){2-3} \cmidrule(lr){4-5}",
        r"Method & Reward & Cost & Reward & Cost \\", r"\midrule",
        r"GeoDT & \textbf{0.70 $\pm$ 0.01} & \textcolor{blue}{\textbf{0.5$|$1}} & "
        r"\textcolor{gray}{1.2} & x \\",
        r"\bottomrule", r"\end{tabular}}",
        r"\par\smallskip{\footnotesize costs $\leq$ 1 are safe " + LATEX_LEGEND + "}",
        r"\end{table}"]


@pytest.mark.parametrize(("text_columns", "spec"), [(1, "lcc"), (2, "llc")])
def test_a_latex_table_without_groups_or_note_has_its_text_columns_left(text_columns: int,
                                                                         spec: str) -> None:
    assert latex_table(plain_table(text_columns)).splitlines() == [
        r"\begin{table}[H]", r"\centering", r"\caption*{Plain}",
        r"\resizebox{\ifdim\width>\linewidth\linewidth\else\width\fi}{!}{%",
        rf"\begin{{tabular}}{{{spec}}}", r"\toprule", r"A & B & C \\", r"\midrule",
        r"a & b & c \\", r"\bottomrule", r"\end{tabular}}", r"\end{table}"]


def one_section_report() -> Report:
    return Report(lam=0.5, scaling={}, sweeps={}, sections=[Section(
        "S", tables=[plain_table()], notes=["n1", "n_2 <= 3"], figures=[("f.png", "Cap")])])


def test_a_markdown_report_has_its_sections_tables_figures_and_notes_in_order() -> None:
    text = render_markdown(one_section_report())
    assert text == ("# GeoDT report\n\nNormalized scores from `geodt eval`; TSRS and ITBS with "
                    "λ = 0.5.\n\n## S\n\n" + markdown_table(plain_table()) +
                    "\n\n![Cap](f.png)\n\n- n1\n- n_2 <= 3\n")


def test_a_latex_report_has_its_figures_and_notes_escaped() -> None:
    text = render_latex(one_section_report())
    assert text.startswith("\\documentclass{article}\n\n") and text.endswith("\\end{document}\n")
    assert "\\subsection*{S}\n\n" + latex_table(plain_table()) + "\n\n" in text
    assert (r"\begin{figure}[H]\centering\includegraphics[width=\linewidth]{f.png}"
            r"\caption*{Cap}\end{figure}") in text
    assert r"\begin{itemize}\item n1" "\n" r"\item n\_\allowbreak{}2 $\leq$ 3\end{itemize}" \
        in text
    assert r"with $\lambda = 0.5$." in text


def test_tex_escapes_every_special_character_and_writes_l_geo_as_the_papers() -> None:
    assert tex("a&b%c$d#e{f}g~h^i\\j") == (r"a\&b\%c\$d\#e\{f\}g\textasciitilde{}h"
                                           r"\textasciicircum{}i\textbackslash{}j")
    assert tex("w/o L_geo <= 1 − 2 < 3 > 4 λ ↑↓") == (
        r"w/\allowbreak{}o $\mathcal{L}_{geo}$ $\leq$ 1 $-$ 2 $<$ 3 $>$ 4 $\lambda$ "
        r"$\uparrow$$\downarrow$")


def test_a_header_level_without_labels_draws_no_rule() -> None:
    """A level of unlabelled spans is one row of empty cells with no rule line under it."""
    table = Table("T", ["A", "B", "C"], [[Cell("a"), Cell("b"), Cell("c")]],
                  groups=[[("", 1), ("", 2)]])
    assert latex_table(table).splitlines()[6:8] == [r" & \multicolumn{2}{c}{} \\",
                                                    r"A & B & C \\"]
