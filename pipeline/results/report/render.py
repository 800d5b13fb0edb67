"""A report table as Markdown, CSV (full precision, std in its own column) and LaTeX booktabs."""

from __future__ import annotations

import csv
import io
import re

from pipeline.results.report.data import Figure
from pipeline.results.report.tables import Table

DASH = "–"
LATEX_SPECIAL = {
    "\\": r"\textbackslash{}",
    "&": r"\&",
    "%": r"\%",
    "$": r"\$",
    "#": r"\#",
    "_": r"\_",
    "{": r"\{",
    "}": r"\}",
    "~": r"\textasciitilde{}",
    "^": r"\textasciicircum{}",
}
LATEX_SYMBOLS = {"σ": r"$\sigma$", "ε": r"$\varepsilon$", "–": "--", "±": r"$\pm$", "∩": r"$\cap$"}


def cell_text(figure: Figure | None, sep: str = " ± ") -> str:
    """'1.234', '1.234 ± 0.056' over several draws, or the dash."""
    if figure is None:
        return DASH
    if figure.draws > 1:
        return f"{figure.value:.3f}{sep}{figure.std:.3f}"
    return f"{figure.value:.3f}"


def column_titles(table: Table) -> list[str]:
    """One flat title per data column: the group prefixed when there are several groups."""
    several = len(table.groups) > 1
    return [f"{g} {table.header(m)}" if several else table.header(m) for g, m in table.columns()]


def _flat_cells(table: Table, row: int) -> list[Figure | None]:
    return [table.cells[row][table.groups.index(g)][m] for g, m in table.columns()]


def markdown(table: Table) -> str:
    """A Markdown table with its legend under it; '|' inside a cell is escaped."""

    def line(cells: list[str]) -> str:
        return "| " + " | ".join(c.replace("|", "\\|") for c in cells) + " |"

    header = [table.stub, *column_titles(table)]
    lines = [line(header), "|" + "|".join(["---"] + ["---:"] * (len(header) - 1)) + "|"]
    for i, label in enumerate(table.rows):
        lines.append(line([label, *(cell_text(f) for f in _flat_cells(table, i))]))
    legend = [f"- {text}" for text in table.legend]
    return "\n".join([f"## {table.title}", "", *lines, "", *legend])


def to_csv(table: Table) -> str:
    """Numbers at full precision; a column with several draws gets a '<title> std' twin."""
    titles = column_titles(table)
    spread = [
        any(
            (f := _flat_cells(table, r)[c]) is not None and f.draws > 1
            for r in range(len(table.rows))
        )
        for c in range(len(titles))
    ]
    header = [table.stub]
    for title, has_std in zip(titles, spread, strict=True):
        header += [title, f"{title} std"] if has_std else [title]
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(header)
    for r, label in enumerate(table.rows):
        row = [label]
        for f, has_std in zip(_flat_cells(table, r), spread, strict=True):
            row.append("" if f is None else f"{f.value:.6g}")
            if has_std:
                row.append("" if f is None or f.draws < 2 else f"{f.std:.6g}")
        writer.writerow(row)
    return buffer.getvalue()


def latex_text(text: str) -> str:
    """Text with LaTeX's special characters escaped; V_10, σ, ε, ± as math, – as a dash."""
    parts = re.split(r"V_(\d+|k)", text)
    escaped = []
    for i, part in enumerate(parts):
        if i % 2:
            escaped.append(f"$V_{{{part}}}$")
            continue
        part = "".join(LATEX_SPECIAL.get(ch, ch) for ch in part)
        for symbol, command in LATEX_SYMBOLS.items():
            part = part.replace(symbol, command)
        escaped.append(part)
    return "".join(escaped)


def latex(table: Table) -> str:
    """A booktabs tabular: model groups over their metric columns, the legend as a footnote."""
    n = len(table.metrics)
    lines = [
        "% " + latex_text(table.title) + " (needs \\usepackage{booktabs})",
        "\\begin{tabular}{l" + "r" * len(table.columns()) + "}",
        "\\toprule",
    ]
    if len(table.groups) > 1:
        groups = [f"\\multicolumn{{{n}}}{{c}}{{{latex_text(g)}}}" for g in table.groups]
        lines.append(" & " + " & ".join(groups) + " \\\\")
        rules = [
            f"\\cmidrule(lr){{{2 + i * n}-{1 + (i + 1) * n}}}" for i in range(len(table.groups))
        ]
        lines.append(" ".join(rules))
    titles = [latex_text(table.header(m)) for _, m in table.columns()]
    lines.append(" & ".join([latex_text(table.stub), *titles]) + " \\\\")
    lines.append("\\midrule")
    for r, label in enumerate(table.rows):
        cells = [latex_text(cell_text(f)) for f in _flat_cells(table, r)]
        lines.append(" & ".join([latex_text(label), *cells]) + " \\\\")
    lines += ["\\bottomrule", "\\end{tabular}", ""]
    lines += [f"% {latex_text(text)}" for text in table.legend]
    return "\n".join(lines) + "\n"
