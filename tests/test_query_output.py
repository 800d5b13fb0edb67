"""`pipeline query --output FILE`, the `curves` view and the environment a manifest records."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from pipeline.core import environment
from pipeline.core.workspace import Workspace
from pipeline.results.query import run_query
from tests.factories.results import DCG, DRIVE, metric_rows, query_cli, write_sample

SQL = "select run_id, count(*) as n from metrics group by 1 order by 1"


@pytest.fixture
def ws(tmp_path) -> Workspace:
    ws = Workspace(tmp_path / "ws")
    write_sample(ws)
    return ws


def test_output_in_each_format(ws, tmp_path):
    expected = [tuple(r) for r in run_query(ws, SQL).rows]
    for name in ("out.csv", "out.json", "out.parquet"):
        result = query_cli(ws, SQL, "--output", str(tmp_path / name))
        assert result.exit_code == 0, result.output
        assert f"wrote 2 rows to {tmp_path / name}" in result.output
    csv_lines = (tmp_path / "out.csv").read_text().splitlines()
    assert csv_lines == ["run_id,n", *(f"{r},{n}" for r, n in expected)]
    assert [tuple(d.values()) for d in json.loads((tmp_path / "out.json").read_text())] == expected
    table = pq.read_table(tmp_path / "out.parquet")
    assert table.column_names == ["run_id", "n"]
    assert [tuple(r.values()) for r in table.to_pylist()] == expected
    n = len(metric_rows(DCG))
    assert expected == [(DCG, n), (DRIVE, len(metric_rows(DRIVE)))]


def test_output_refuses_existing_file_unless_force(ws, tmp_path):
    target = tmp_path / "out.csv"
    target.write_text("keep me\n")
    refused = query_cli(ws, SQL, "--output", str(target))
    assert refused.exit_code != 0
    assert "exists; pass --force" in refused.output and len(refused.output.splitlines()) == 1
    assert target.read_text() == "keep me\n"
    forced = query_cli(ws, SQL, "--output", str(target), "--force")
    assert forced.exit_code == 0 and target.read_text().startswith("run_id,n")


@pytest.mark.parametrize(
    ("name", "extra", "message"),
    [
        ("out.xlsx", [], "unknown extension '.xlsx'"),
        ("out", [], "unknown extension '(none)'"),
        ("out.csv", ["--format", "json"], "--format json does not match"),
        ("missing/out.csv", [], "does not exist"),
    ],
)
def test_output_bad_values_are_one_line(ws, tmp_path, name, extra, message):
    result = query_cli(ws, SQL, "--output", str(tmp_path / name), *extra)
    assert result.exit_code != 0 and message in result.output, result.output
    assert len(result.output.strip().splitlines()) == 1


def test_parquet_output_refuses_repeated_names(ws, tmp_path):
    result = query_cli(ws, "select 1 as a, 2 as a", "--output", str(tmp_path / "o.parquet"))
    assert result.exit_code != 0 and "distinct column names" in result.output


def test_curves_view_stacks_each_runs_epochs(ws):
    """Two runs' metrics.parquet with different columns: one row per epoch and metric."""
    import pyarrow as pa

    for run, stage, extra in (("a" * 16, "dcg", {}), ("b" * 16, "drive", {"val_si": [0.5, 0.25]})):
        folder = ws.kind_dir("run") / run
        folder.mkdir(parents=True)
        (folder / "config.json").write_text(json.dumps({"stage": stage}))
        columns = {"epoch": [1, 2], "val_loss": [1.0, 0.5], "best": [True, True], **extra}
        pq.write_table(pa.table(columns), folder / "metrics.parquet")
    rows = run_query(ws, "select * from curves order by run_id, metric, epoch").rows
    assert rows == [
        ("a" * 16, "dcg", 1, "best", 1.0),
        ("a" * 16, "dcg", 2, "best", 1.0),
        ("a" * 16, "dcg", 1, "val_loss", 1.0),
        ("a" * 16, "dcg", 2, "val_loss", 0.5),
        ("b" * 16, "drive", 1, "best", 1.0),
        ("b" * 16, "drive", 2, "best", 1.0),
        ("b" * 16, "drive", 1, "val_loss", 1.0),
        ("b" * 16, "drive", 2, "val_loss", 0.5),
        ("b" * 16, "drive", 1, "val_si", 0.5),
        ("b" * 16, "drive", 2, "val_si", 0.25),
    ]


def test_curves_view_is_empty_without_runs(ws):
    assert run_query(ws, "select count(*) from curves").rows == [(0,)]


def test_manifest_records_code_commit_python_and_host(tmp_path):
    ws = Workspace(tmp_path / "ws")
    with ws.publishing("concepts", "c" * 16, inputs={}, parameters={}, schema_version=1) as (
        staging,
        _,
    ):
        (staging / "concepts.txt").write_text("a photo of a car\n")
    recorded = ws.manifest("concepts", "c" * 16).environment
    head = subprocess.run(
        ["git", "rev-parse", "HEAD"],
        cwd=Path(environment.__file__).resolve().parents[2],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    assert recorded["git_commit"] == head and isinstance(recorded["git_dirty"], bool)
    assert recorded["python"] == ".".join(map(str, sys.version_info[:3]))
    assert recorded["cpu"]
    if "torch" in sys.modules:
        import torch

        assert recorded["torch"] == torch.__version__ and recorded["cuda"] == torch.version.cuda
        assert isinstance(recorded["gpus"], list)
