"""Results tables: schemas, replace-per-key appends, schema refusal, and the DuckDB views.

`metric_rows` and `write_sample` make small hand-made results (two runs, DCG and DRIVE) that the
query and report tests share.
"""

from __future__ import annotations

import errno
import os
import shutil

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from pipeline.core.errors import InputDataError, NotFoundError
from pipeline.core.workspace import Workspace
from pipeline.results import tables as res
from tests.factories.results import DCG, DRIVE, metric_rows, run_row, write_sample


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
    res.replace_rows(ws, "metrics", metric_rows(DCG))
    path = res.table_path(ws, "metrics")
    path.unlink()
    pq.write_table(pa.table({"run_id": ["x"]}), path)
    with pytest.raises(InputDataError, match="another results schema"):
        res.replace_rows(ws, "metrics", metric_rows(DCG))
    with pytest.raises(InputDataError, match="another results schema"):
        res.connect(ws)
    same_version = pa.schema([("run_id", pa.string())]).with_metadata(
        {res.VERSION_KEY: str(res.SCHEMA_VERSION).encode()}
    )
    path.unlink()
    pq.write_table(pa.table({"run_id": ["x"]}, schema=same_version), path)
    with pytest.raises(InputDataError, match="columns run_id; this tool writes run_id, split"):
        res.connect(ws)


@pytest.mark.parametrize("version", [b"1", b"2", b"3"])
def test_the_flat_layout_of_older_schemas_is_refused_in_one_line(tmp_path, version):
    """1, 2 and ecosystem's 3 (renamed columns) kept every table directly in results/."""
    ws = Workspace(tmp_path)
    res.results_dir(ws).mkdir(parents=True)
    flat = pa.table({"run_id": ["x"]}).replace_schema_metadata({res.VERSION_KEY: version})
    pq.write_table(flat, res.results_dir(ws) / "metrics.parquet")
    for call in (lambda: res.connect(ws), lambda: res.replace_rows(ws, "runs", [])):
        with pytest.raises(InputDataError, match="flat layout of older results schemas") as caught:
            call()
        assert "\n" not in str(caught.value) and "move" in str(caught.value)


def test_a_workspace_without_results_is_not_found_naming_it(tmp_path):
    ws = Workspace(tmp_path / "TYPO")
    with pytest.raises(NotFoundError, match=r"no evaluation results yet in workspace .*TYPO"):
        res.connect(ws)


def test_views_exist_for_tables_without_files_and_summary_averages_draws(tmp_path):
    ws = Workspace(tmp_path)
    res.replace_rows(ws, "clip_check", [])
    con = res.connect(ws)
    for name in (*res.TABLES, "metric_summary"):
        assert con.execute(f"select count(*) from {name}").fetchone() == (0,)
    con.close()
    write_sample(ws)
    con = res.connect(ws)
    value, std, draws = con.execute(
        "select value, std, draws from metric_summary where run_id = ? and perturbation = 'p3'"
        " and head = 'angle'",
        [DCG],
    ).fetchone()
    assert (value, draws) == (pytest.approx(5.5), 2) and std == pytest.approx(0.7071, abs=1e-3)


def _counts(ws: Workspace) -> dict:
    con = res.connect(ws)
    try:
        runs = {r for (r,) in con.execute("select run_id from runs").fetchall()}
        metric_runs = {r for (r,) in con.execute("select distinct run_id from metrics").fetchall()}
        tables = {n: con.execute(f"select count(*) from {n}").fetchone()[0] for n in res.TABLES}
    finally:
        con.close()
    return {"runs": runs, "metric_runs": metric_runs, "rows": tables}


def test_a_failure_between_two_tables_leaves_the_previous_generation_whole(tmp_path, monkeypatch):
    ws = Workspace(tmp_path)
    write_sample(ws)
    before = _counts(ws)
    pointer = os.readlink(res.results_dir(ws) / res.CURRENT)
    real_write = pq.write_table
    written = []

    def full_disk_after_one(table, where, *args, **kwargs):
        if written:
            raise OSError(errno.ENOSPC, "No space left on device", str(where))
        written.append(where)
        real_write(table, where, *args, **kwargs)

    monkeypatch.setattr(res.pq, "write_table", full_disk_after_one)
    third = "third00000000003"
    with pytest.raises(OSError, match="No space left"):
        res.publish(
            ws,
            {"metrics": metric_rows(third), "runs": [run_row(third, "dcg")]},
        )
    monkeypatch.undo()
    assert written, "the first table was written before the failure"
    assert os.readlink(res.results_dir(ws) / res.CURRENT) == pointer
    assert _counts(ws) == before and third not in before["metric_runs"]
    assert before["metric_runs"] <= before["runs"]
    generations = res.results_dir(ws) / res.GENERATIONS
    assert not list(generations.glob(f"{res.STAGING_PREFIX}*"))

    res.publish(ws, {"metrics": metric_rows(third), "runs": [run_row(third, "dcg")]})
    after = _counts(ws)
    assert after["metric_runs"] == after["runs"] == before["runs"] | {third}
    assert after["rows"]["concept_topk"] == before["rows"]["concept_topk"]  # linked, not lost
    assert len(list(generations.glob("g*"))) == res.KEEP_GENERATIONS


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
        return row["perturbation"], row["level"], row["draw"], row["head"], row["metric"]

    first, second = ({key(r): r["value"] for r in table} for table in (metric_rows("r1"), again))
    for row in rows:
        assert row["value"] == second.get(key(row), first[key(row)])


@pytest.mark.parametrize("version", [1, 2, 3])
def test_a_table_of_an_earlier_version_asks_to_move_results_away(tmp_path, version):
    """1 called |mean error| `bias`; either 2 (generations with `bias`, or mean_error without
    generations) lacks the other's change, and 3 (generations with runs.task, metrics.task) the
    renamed columns of 4: their rows would mix meanings with today's."""
    ws = Workspace(tmp_path)
    res.replace_rows(ws, "metrics", metric_rows(DCG))
    path = res.table_path(ws, "metrics")
    table = pq.read_table(path)
    old = table.schema.with_metadata({res.VERSION_KEY: str(version).encode()})
    path.unlink()
    pq.write_table(table.cast(old), path)
    expected = rf"version {version}, this tool writes {res.SCHEMA_VERSION}\); move .*results away"
    for call in (lambda: res.connect(ws), lambda: res.replace_rows(ws, "metrics", [])):
        with pytest.raises(InputDataError, match=expected) as caught:
            call()
        assert "\n" not in str(caught.value)


def test_a_generation_without_runs_protocol_is_refused(tmp_path):
    """A version-2 generation from before runs.protocol (and mean_error) is not read as today's."""
    ws = Workspace(tmp_path)
    write_sample(ws)
    path = res.table_path(ws, "runs")
    old = pa.schema([f for f in res.RUNS_SCHEMA if f.name != "protocol"])
    table = pq.read_table(path).drop_columns(["protocol"]).cast(old)
    path.unlink()
    pq.write_table(table.replace_schema_metadata({res.VERSION_KEY: b"2"}), path)
    with pytest.raises(InputDataError, match=r"runs\.parquet was written with another results"):
        res.connect(ws)


def test_results_copied_through_the_link_are_read_and_written_on(tmp_path):
    source = Workspace(tmp_path / "source")
    res.replace_rows(source, "metrics", metric_rows(DCG))
    copy = Workspace(tmp_path / "copy")
    shutil.copytree(res.results_dir(source), res.results_dir(copy))  # follows `current`
    assert not (res.results_dir(copy) / res.CURRENT).is_symlink()
    assert {r["run_id"] for r in res.read_table(copy, "metrics").to_pylist()} == {DCG}
    res.replace_rows(copy, "metrics", metric_rows(DRIVE))
    assert (res.results_dir(copy) / res.CURRENT).is_symlink()
    assert {r["run_id"] for r in res.read_table(copy, "metrics").to_pylist()} == {DCG, DRIVE}
