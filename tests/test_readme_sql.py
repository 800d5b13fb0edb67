"""Every SQL block of the README runs as written against the evaluated toy workspace.

`sql` blocks run in a plain DuckDB (the user's own shell), `pipeline query "..."` lines of the
`sh` blocks through the CLI, and the `python` blocks that use duckdb as they are; each must
return rows. Paths `workspace/...` point at the toy workspace, `<id>` at its dataset, and the
paper's top-10 at the toy's top-K (its concept set has 8 statements).
"""

from __future__ import annotations

import re
import shlex
import shutil
from pathlib import Path

import duckdb
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from pipeline.cli import app
from pipeline.core.workspace import Workspace
from tests.factories.evaluation import K, eval_toy
from training.evaluate.grid import EvalGrid
from training.evaluate.stage import evaluate_run

README = Path(__file__).resolve().parents[1] / "README.md"
BLOCK = re.compile(r"^```(\w+)\n(.*?)^```", re.S | re.M)
QUERY = re.compile(r'pipeline query "(.*?)"([^\n]*)', re.S)
runner = CliRunner()


def _blocks(language: str) -> list[str]:
    return [body for lang, body in BLOCK.findall(README.read_text()) if lang == language]


@pytest.fixture(scope="module")
def evaluated(tmp_path_factory) -> tuple[Workspace, str]:
    """A copy of the evaluation toy with its DCG and DRIVE run evaluated, and its dataset id."""
    toy = eval_toy()
    root = tmp_path_factory.mktemp("readme") / "workspace"
    shutil.copytree(toy.ws.root, root)
    ws = Workspace(root)
    grid = EvalGrid(p3_draws=2, ks=(K,), p3_scope="head")
    for run in (toy.dcg, toy.drive):
        evaluate_run(ws, run, grid=grid)
    (dataset,) = [m.id for m in ws.manifests("dataset")]
    return ws, dataset


def _local(text: str, ws: Workspace, dataset: str) -> str:
    text = text.replace("'workspace/", f"'{ws.root}/").replace("<id>", dataset)
    return text.replace("k = 10", f"k = {K}")


def test_readme_has_the_blocks_this_test_runs():
    assert len(_blocks("sql")) >= 2
    assert len(QUERY.findall("\n".join(_blocks("sh")))) >= 4


def test_every_sql_block_runs_in_plain_duckdb(evaluated):
    ws, dataset = evaluated
    for body in _blocks("sql"):
        con = duckdb.connect()
        statements = con.extract_statements(_local(body, ws, dataset))
        for statement in statements[:-1]:
            con.execute(statement)
        rows = con.execute(statements[-1]).fetchall()
        assert rows, body


def test_readme_join_keeps_ablations_apart(evaluated):
    """The raw-DuckDB join names each run: two runs give rows for two run ids."""
    ws, dataset = evaluated
    body = next(b for b in _blocks("sql") if "join runs" in b)
    con = duckdb.connect()
    statements = con.extract_statements(_local(body, ws, dataset))
    for statement in statements[:-1]:
        con.execute(statement)
    cursor = con.execute(statements[-1])
    columns = [d[0] for d in cursor.description]
    runs = {row[columns.index("run_id")] for row in cursor.fetchall()}
    assert len(runs) == 2


def test_every_pipeline_query_of_the_readme_runs(evaluated, tmp_path, monkeypatch):
    ws, _ = evaluated
    monkeypatch.chdir(tmp_path)
    for sql, rest in QUERY.findall("\n".join(_blocks("sh"))):
        args = shlex.split(rest)
        query = _local(sql, ws, "")
        result = runner.invoke(app, ["--workspace", str(ws.root), "query", query, *args])
        assert result.exit_code == 0, (sql, result.output)
        if "--output" in args:
            written = pq.read_table(tmp_path / args[args.index("--output") + 1])
            assert written.num_rows > 0, sql
        elif "csv" in args:
            assert len(result.output.splitlines()) > 1, sql
        else:
            assert not result.output.rstrip().endswith("(0 rows)"), (sql, result.output)


def test_python_duckdb_blocks_run(evaluated):
    ws, dataset = evaluated
    for body in _blocks("python"):
        if "import duckdb" not in body:
            continue
        scope: dict = {}
        exec(_local(body, ws, dataset), scope)
        assert len(scope["df"]) > 0, body
