"""`pipeline query`: read-only SQL over the results views, three formats, one-line errors."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from pipeline.cli import app
from pipeline.core.errors import UsageError
from pipeline.core.workspace import Workspace
from pipeline.results.query import format_result, run_query
from tests.factories.results import DCG, DRIVE, metric_rows, write_sample

runner = CliRunner()


@pytest.fixture
def ws(tmp_path) -> Workspace:
    ws = Workspace(tmp_path / "ws")
    write_sample(ws)
    return ws


def _query(ws: Workspace, *args: str):
    return runner.invoke(app, ["--workspace", str(ws.root), "query", *args])


def test_select_in_each_format(ws):
    sql = (
        "select run_id, count(*) as n from metrics where perturbation = 'p1' group by 1 order by 1"
    )
    expected = len([r for r in metric_rows(DCG) if r["perturbation"] == "p1"])
    as_json = _query(ws, sql, "--format", "json")
    assert as_json.exit_code == 0, as_json.output
    assert json.loads(as_json.output) == [
        {"run_id": DCG, "n": expected},
        {"run_id": DRIVE, "n": expected},
    ]
    as_csv = _query(ws, sql, "--format", "csv")
    assert as_csv.output.splitlines() == ["run_id,n", f"{DCG},{expected}", f"{DRIVE},{expected}"]
    table = _query(ws, sql)
    lines = table.output.splitlines()
    assert lines[0].split() == ["run_id", "n"] and lines[-1] == "(2 rows)"


def test_joins_topk_with_concept_statements(ws):
    found = run_query(
        ws,
        "select statement, count(*) from concept_topk t join concepts c"
        " on c.set_id = t.concept_set and c.concept_index = t.concept_index"
        " where rank = 1 group by 1 order by 1",
    )
    assert {row[0] for row in found.rows} <= {
        "a photo of a truck",
        "a photo of a curve",
        "a photo of rain",
    }
    assert sum(row[1] for row in found.rows) == 8


@pytest.mark.parametrize(
    "sql",
    [
        "create table x as select 1",
        "insert into metrics select * from metrics",
        "copy (select * from metrics) to 'out.csv'",
        "select 1; drop view metrics",
        "attach 'other.db' as other",
        "set enable_external_access = true",
    ],
)
def test_writes_are_refused(ws, sql, tmp_path):
    result = _query(ws, sql)
    assert result.exit_code == 2, result.output
    assert "refused: pipeline query is read-only" in result.output
    assert len(result.output.strip().splitlines()) == 1
    assert not list(tmp_path.rglob("out.csv")) and not list(tmp_path.rglob("other.db"))


def test_files_outside_results_are_unreachable(ws, tmp_path):
    (tmp_path / "secret.csv").write_text("a\n1\n")
    result = _query(ws, f"select * from read_csv('{tmp_path / 'secret.csv'}')")
    assert result.exit_code == 2 and "Permission Error" in result.output


def test_syntax_error_is_one_line_exit_2(ws):
    result = _query(ws, "selec * form metrics")
    assert result.exit_code == 2
    assert result.output.strip().startswith("error: SQL error: Parser Error: syntax error")
    assert len(result.output.strip().splitlines()) == 1


def test_unknown_table_and_format(ws):
    result = _query(ws, "select * from nope")
    assert result.exit_code == 2 and "nope" in result.output
    assert len(result.output.strip().splitlines()) == 1
    bad = _query(ws, "select 1", "--format", "xml")
    assert bad.exit_code == 2 and "--format must be one of table, csv, json" in bad.output


def test_json_turns_nan_into_null(ws):
    found = run_query(ws, "select 'nan'::double as x")
    assert json.loads(format_result(found, "json")) == [{"x": None}]


def test_json_refuses_repeated_column_names_instead_of_dropping_one(ws):
    found = run_query(ws, "select 1 as a, 2 as a, 3 as b")
    with pytest.raises(UsageError, match="a appears more than once"):
        format_result(found, "json")
    assert format_result(found, "csv").splitlines() == ["a,a,b", "1,2,3"]


@pytest.mark.parametrize("command", [["query", "select 1"], ["report"]])
def test_a_workspace_without_results_exits_3_naming_it(tmp_path, command):
    typo = tmp_path / "TYPO"
    result = runner.invoke(app, ["--workspace", str(typo), *command])
    assert result.exit_code == 3, result.output
    lines = result.output.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: no evaluation results yet")
    assert str(typo) in lines[0].replace("\n", "")
    assert not typo.exists()


def test_sql_from_a_file_or_stdin_may_start_with_a_comment(ws, tmp_path):
    sql = "-- runs per stage\nselect stage, count(*) as n from runs group by stage order by stage"
    path = tmp_path / "q.sql"
    path.write_text(sql)
    from_file = _query(ws, "-f", str(path), "--format", "csv")
    assert from_file.exit_code == 0, from_file.output
    assert from_file.output.splitlines() == ["stage,n", "dcg,1", "drive,1"]
    from_stdin = runner.invoke(
        app, ["--workspace", str(ws.root), "query", "-", "--format", "csv"], input=sql
    )
    assert from_stdin.exit_code == 0 and from_stdin.output == from_file.output


@pytest.mark.parametrize(
    ("args", "code", "needle"),
    [
        (["-f", "missing.sql"], 3, "no such file"),
        (["select 1", "-f", "q.sql"], 2, "one of them"),
        ([], 2, "one of them"),
    ],
)
def test_sql_sources_are_checked(ws, tmp_path, monkeypatch, args, code, needle):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "q.sql").write_text("select 1")
    result = _query(ws, *args)
    assert result.exit_code == code and needle in result.output
    assert len(result.output.strip().splitlines()) == 1
