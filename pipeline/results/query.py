"""`pipeline query`: read-only SQL over the results views, printed as a table, CSV or JSON.

Only SELECT statements run (WITH ... SELECT, DESCRIBE and SUMMARIZE count as SELECT); anything
that could write (CREATE, COPY, INSERT, ATTACH, SET, PRAGMA, ...) is refused before it runs, and
the connection itself cannot reach files outside results/ (see results.connect).
"""

from __future__ import annotations

import csv
import io
import json
import math
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pipeline.core.errors import NotFoundError, UsageError
from pipeline.core.workspace import Workspace
from pipeline.results import tables as results

FORMATS = ("table", "csv", "json")
STDIN = "-"
MAX_CELL = 60


@dataclass(frozen=True)
class QueryResult:
    """The columns and rows a query returned."""

    columns: list[str]
    rows: list[tuple]


def one_line(message: str) -> str:
    """DuckDB's message without its caret drawing, on one line."""
    lines = [line.strip() for line in str(message).splitlines()]
    kept = [line for line in lines if line and not line.startswith("LINE ") and set(line) != {"^"}]
    return " ".join(kept)


def _statements(con, sql: str) -> list:
    import duckdb

    try:
        statements = con.extract_statements(sql)
    except duckdb.Error as exc:
        raise UsageError(f"SQL error: {one_line(exc)}") from None
    if not statements:
        raise UsageError("no SQL statement given")
    return statements


def sql_text(sql: str | None = None, file: Path | None = None) -> str:
    """The SQL to run: the argument, stdin for '-', or a file's text (exactly one of them)."""
    if (sql is None) == (file is None):
        raise UsageError("give the SQL as an argument, '-' for stdin, or --file FILE (one of them)")
    if file is None:
        return sys.stdin.read() if sql == STDIN else sql
    try:
        return file.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise NotFoundError(f"--file {file}: no such file") from None
    except UnicodeDecodeError as exc:
        raise UsageError(f"--file {file} is not UTF-8 text ({exc.reason})") from None


def run_query(ws: Workspace, sql: str | None = None, *, file: Path | None = None) -> QueryResult:
    """Run SELECT statements over the results views; the last statement's rows come back.

    The SQL comes from `sql`, stdin (sql '-') or `file`, so a query that starts with a `--`
    comment or is too long for an argument can still be given.
    """
    import duckdb

    text = sql_text(sql, file)
    con = results.connect(ws)
    try:
        statements = _statements(con, text)
        refused = [s for s in statements if s.type != duckdb.StatementType.SELECT]
        if refused:
            kind = refused[0].type.name
            raise UsageError(
                f"refused: pipeline query is read-only and runs SELECT statements only, not {kind}"
            )
        try:
            for statement in statements[:-1]:
                con.execute(statement)
            cursor = con.execute(statements[-1])
            columns = [d[0] for d in cursor.description]
            return QueryResult(columns, cursor.fetchall())
        except duckdb.Error as exc:
            raise UsageError(f"SQL error: {one_line(exc)}") from None
    finally:
        con.close()


def _plain(value: Any) -> Any:
    """A JSON-friendly value: NaN and infinities become null, the rest as JSON knows it."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (str, int, float, bool)) or value is None:
        return value
    return str(value)


def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return f"{value:.6g}"
    text = str(value)
    return text if len(text) <= MAX_CELL else text[: MAX_CELL - 1] + "…"


def format_result(result: QueryResult, fmt: str = "table") -> str:
    """The rows as an aligned text table, CSV (with header) or a JSON list of objects."""
    if fmt not in FORMATS:
        raise UsageError(f"--format must be one of {', '.join(FORMATS)}, not {fmt!r}")
    if fmt == "json":
        repeated = sorted({c for c in result.columns if result.columns.count(c) > 1})
        if repeated:
            raise UsageError(
                f"--format json needs distinct column names; {', '.join(repeated)} appears more "
                "than once (rename with AS)"
            )
        records = [dict(zip(result.columns, map(_plain, row), strict=True)) for row in result.rows]
        return json.dumps(records, indent=2, ensure_ascii=False)
    if fmt == "csv":
        buffer = io.StringIO()
        writer = csv.writer(buffer, lineterminator="\n")
        writer.writerow(result.columns)
        writer.writerows(["" if v is None else v for v in row] for row in result.rows)
        return buffer.getvalue().rstrip("\n")
    cells = [[_cell(v) for v in row] for row in result.rows]
    widths = [max([len(c), *(len(r[i]) for r in cells)]) for i, c in enumerate(result.columns)]
    lines = ["  ".join(c.ljust(w) for c, w in zip(result.columns, widths, strict=True)).rstrip()]
    lines.append("  ".join("-" * w for w in widths))
    lines += [
        "  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)).rstrip() for row in cells
    ]
    lines.append(f"({len(cells)} row{'' if len(cells) == 1 else 's'})")
    return "\n".join(lines)
