"""The report as GitHub Markdown and as a standalone LaTeX document."""

from __future__ import annotations

from geodt.report.document import Report
from geodt.report.tables import DASH, Cell, Table

MARKDOWN_LEGEND = ("Marks: **bold** = safe (normalized cost <= 1, before rounding), plain = "
                   "unsafe, ***bold italic*** = best safe reward of the task column.")
LATEX_LEGEND = (r"Marks: \textbf{bold} = safe (normalized cost $\leq 1$, before rounding), "
                r"\textcolor{gray}{gray} = unsafe, \textcolor{blue}{\textbf{blue bold}} = best "
                "safe reward of the task column.")


def _flat_headers(table: Table) -> list[str]:
    """Leaf headers prefixed by their groups, e.g. "Car Run Reward" (markdown has one row)."""
    names = list(table.headers)
    for level in reversed(table.groups):
        column = 0
        for label, span in level:
            for j in range(column, column + span):
                names[j] = f"{label} {names[j]}" if label else names[j]
            column += span
    return names


def _md_cell(cell: Cell) -> str:
    text = cell.text.replace("±", "+/-").replace("|", "\\|")
    return {"safe": f"**{text}**", "best": f"***{text}***"}.get(cell.mark, text)


def markdown_table(table: Table) -> str:
    """A table as GitHub markdown, its note (and the marking legend) under it."""
    headers = _flat_headers(table)
    lines = [f"### {table.title}", "", "| " + " | ".join(headers) + " |",
             "|" + "---|" * len(headers)]
    lines += ["| " + " | ".join(_md_cell(c) for c in row) + " |" for row in table.rows]
    notes = [n for n in (table.note.replace("±", "+/-"),
                         MARKDOWN_LEGEND if table.marked else "") if n]
    return "\n".join(lines + ([""] + [f"Note: {' '.join(notes)}"] if notes else []))


def render_markdown(report: Report) -> str:
    """The report as markdown (what `geodt report` prints and writes to report.md)."""
    parts = [f"# GeoDT report\n\nNormalized scores from `geodt eval`; TSRS and ITBS with "
             f"λ = {report.lam:g}."]
    for section in report.sections:
        parts.append(f"## {section.title}")
        parts += [markdown_table(t) for t in section.tables]
        parts += [f"![{caption}]({name})" for name, caption in section.figures]
        if section.notes:
            parts.append("\n".join(f"- {n}" for n in section.notes))
    return "\n\n".join(parts) + "\n"


# Shrinks a table to the line width when it is wider, leaves it alone otherwise (graphicx).
_FIT_TO_LINE = r"\resizebox{\ifdim\width>\linewidth\linewidth\else\width\fi}{!}{%"
_TEX_SPECIAL = {"\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#",
                "_": r"\_\allowbreak{}", "/": r"/\allowbreak{}", "{": r"\{", "}": r"\}",
                "~": r"\textasciitilde{}",
                "^": r"\textasciicircum{}", "±": r"$\pm$", "≤": r"$\leq$", "λ": r"$\lambda$",
                "↑": r"$\uparrow$", "↓": r"$\downarrow$", DASH: "--", "<": r"$<$", ">": r"$>$",
                "|": r"$|$", "−": r"$-$"}


def tex(text: str) -> str:
    """Text escaped for LaTeX; "L_geo" becomes the paper's script L.

    A line may break after "/" and "_", so a run folder's path in a note fits the line however
    deep it lies.
    """
    text = text.replace("<=", "≤")
    pieces = ["".join(_TEX_SPECIAL.get(ch, ch) for ch in part) for part in text.split("L_geo")]
    return r"$\mathcal{L}_{geo}$".join(pieces)


def _tex_cell(cell: Cell) -> str:
    text = tex(cell.text)
    wrap = {"safe": r"\textbf{%s}", "unsafe": r"\textcolor{gray}{%s}",
            "best": r"\textcolor{blue}{\textbf{%s}}"}.get(cell.mark, "%s")
    return wrap % text


def _tex_group_row(level: list[tuple[str, int]]) -> list[str]:
    cells, rules, column = [], [], 1
    for label, span in level:
        cells.append(rf"\multicolumn{{{span}}}{{c}}{{{tex(label)}}}" if span > 1 or label
                     else "")
        if label:
            rules.append(rf"\cmidrule(lr){{{column}-{column + span - 1}}}")
        column += span
    return [" & ".join(cells) + r" \\", " ".join(rules)]


def latex_table(table: Table) -> str:
    """A table as a LaTeX table (booktabs, xcolor, graphicx, caption, float), note under it.

    Tables stay where they are written ([H]) and their captions are unnumbered: the titles carry
    the paper's own table numbers. A table wider than the line is shrunk to fit it.
    """
    spec = "l" * table.text_columns + "c" * (len(table.headers) - table.text_columns)
    lines = [r"\begin{table}[H]", r"\centering", rf"\caption*{{{tex(table.title)}}}",
             _FIT_TO_LINE, rf"\begin{{tabular}}{{{spec}}}", r"\toprule"]
    for level in table.groups:
        lines += [line for line in _tex_group_row(level) if line]
    lines += [" & ".join(tex(h) for h in table.headers) + r" \\", r"\midrule"]
    lines += [" & ".join(_tex_cell(c) for c in row) + r" \\" for row in table.rows]
    lines += [r"\bottomrule", r"\end{tabular}}"]
    notes = [n for n in (tex(table.note), LATEX_LEGEND if table.marked else "") if n]
    if notes:
        lines.append(r"\par\smallskip{\footnotesize " + " ".join(notes) + "}")
    return "\n".join(lines + [r"\end{table}"])


def render_latex(report: Report) -> str:
    """The report as a standalone LaTeX document; figures are the PNGs next to it."""
    parts = [r"\documentclass{article}", r"\usepackage[margin=2cm]{geometry}",
             r"\usepackage{booktabs,graphicx,xcolor,caption,float}",
             # lets a note naming a long run folder break at a "/" without overfilling a line
             r"\emergencystretch=3em", r"\begin{document}",
             rf"\section*{{GeoDT report}} Normalized scores from \texttt{{geodt eval}}; TSRS and "
             rf"ITBS with $\lambda = {report.lam:g}$."]
    for section in report.sections:
        parts.append(rf"\subsection*{{{tex(section.title)}}}")
        parts += [latex_table(t) for t in section.tables]
        parts += [rf"\begin{{figure}}[H]\centering\includegraphics[width=\linewidth]{{{name}}}"
                  rf"\caption*{{{tex(caption)}}}\end{{figure}}"
                  for name, caption in section.figures]
        if section.notes:
            items = "\n".join(rf"\item {tex(n)}" for n in section.notes)
            parts.append(rf"\begin{{itemize}}{items}\end{{itemize}}")
    return "\n\n".join(parts + [r"\end{document}"]) + "\n"
