"""Results tables: schemas, replace-per-key appends, schema refusal, and the DuckDB views.

`metric_rows` and `write_sample` make small hand-made results (two runs, DCG and DRIVE) that the
query and report tests share.
"""

from __future__ import annotations

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from pipeline.core.errors import InputDataError
from pipeline.core.workspace import Workspace
from pipeline.results import tables as res
from tests.factories.results import DCG, DRIVE, metric_rows, write_sample


def test_replace_rows_replaces_only_the_matching_run_and_split(tmp_path):
    ws = Workspace(tmp_path)
    res.replace_rows(ws, "metrics", metric_rows(DCG) + metric_rows(DRIVE))
    res.replace_rows(ws, "metrics", metric_rows(DCG, split="validation"))
    total = res.replace_rows(ws, "metrics", metric_rows(DCG, scale=2.0))
    table = res.read_table(ws, "metrics").to_pylist()
    per_run = len(metric_rows(DCG))
    assert total == len(table) == 3 * per_run
    dcg_test = [r for r in table if r["run_id"] == DCG and r["split"] == "test"]
    assert len(dcg_test) == per_run and max(r["value"] for r in dcg_test) == 2.0 * 9.0
    assert len([r for r in table if r["run_id"] == DRIVE]) == per_run
    assert not list(res.results_dir(ws).glob(".*tmp*"))


def test_tables_carry_the_schema_and_version(tmp_path):
    ws = Workspace(tmp_path)
    write_sample(ws)
    res.replace_rows(ws, "predictions", res.PREDICTIONS_SCHEMA.empty_table())
    res.replace_rows(ws, "clip_check", res.CLIP_CHECK_SCHEMA.empty_table())
    res.replace_rows(ws, "study_summary", res.STUDY_SUMMARY_SCHEMA.empty_table())
    for name, spec in res.TABLES.items():
        path = res.table_path(ws, name)
        schema = pq.read_schema(path)
        assert schema.remove_metadata().equals(spec.schema), name
        assert schema.metadata[res.VERSION_KEY] == str(res.SCHEMA_VERSION).encode()


def test_a_file_of_another_schema_is_refused(tmp_path):
    ws = Workspace(tmp_path)
    res.results_dir(ws).mkdir(parents=True)
    pq.write_table(pa.table({"run_id": ["x"]}), res.table_path(ws, "metrics"))
    with pytest.raises(InputDataError, match="another results schema"):
        res.replace_rows(ws, "metrics", metric_rows(DCG))
    with pytest.raises(InputDataError, match="another results schema"):
        res.connect(ws)
    same_version = pa.schema([("run_id", pa.string())]).with_metadata(
        {res.VERSION_KEY: str(res.SCHEMA_VERSION).encode()}
    )
    pq.write_table(pa.table({"run_id": ["x"]}, schema=same_version), res.table_path(ws, "metrics"))
    with pytest.raises(InputDataError, match="columns run_id; this tool writes run_id, split"):
        res.connect(ws)


def test_views_exist_even_without_files_and_summary_averages_draws(tmp_path):
    ws = Workspace(tmp_path)
    con = res.connect(ws)
    for name in (*res.TABLES, "metric_summary"):
        assert con.execute(f"select count(*) from {name}").fetchone() == (0,)
    con.close()
    write_sample(ws)
    con = res.connect(ws)
    value, std, draws = con.execute(
        "select value, std, draws from metric_summary where run_id = ? and perturbation = 'p3'"
        " and task = 'angle'",
        [DCG],
    ).fetchone()
    assert (value, draws) == (pytest.approx(5.5), 2) and std == pytest.approx(0.7071, abs=1e-3)


def test_condition_names():
    assert res.condition_name("clean", 0.0) == "clean"
    assert res.condition_name("p1", 0.08) == "p1:0.08"
    assert res.condition_name("p3", 0.01, 2) == "p3:0.01#2"


def test_a_narrower_re_evaluation_keeps_the_conditions_it_did_not_recompute(tmp_path):
    ws = Workspace(tmp_path)
    res.replace_rows(ws, "metrics", metric_rows("r1"))
    again = [
        row
        for row in metric_rows("r1", scale=10.0)
        if (row["perturbation"], row["level"], row["draw"]) in {("p1", 0.03, 0), ("p3", 0.01, 0)}
    ]
    res.replace_rows(ws, "metrics", again)
    rows = res.read_table(ws, "metrics").to_pylist()
    conditions = {(r["perturbation"], r["level"], r["draw"]) for r in rows}
    assert conditions == {("clean", 0.0, 0), ("p1", 0.03, 0), ("p1", 0.08, 0), ("p3", 0.01, 0)}

    def key(row):
        return row["perturbation"], row["level"], row["draw"], row["task"], row["metric"]

    first, second = ({key(r): r["value"] for r in table} for table in (metric_rows("r1"), again))
    for row in rows:
        assert row["value"] == second.get(key(row), first[key(row)])


def test_a_version_1_table_with_bias_rows_asks_for_a_rerun(tmp_path):
    """Version 1 called |mean error| `bias`; its rows would mix meanings with today's names."""
    ws = Workspace(tmp_path)
    res.replace_rows(ws, "metrics", metric_rows(DCG))
    path = res.table_path(ws, "metrics")
    table = pq.read_table(path)
    old = table.schema.with_metadata({res.VERSION_KEY: b"1"})
    pq.write_table(table.cast(old), path)
    with pytest.raises(
        InputDataError, match=r"version 1, this tool writes 2\); move it away and run"
    ):
        res.connect(ws)
