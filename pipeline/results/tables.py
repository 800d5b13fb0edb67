"""The results tables: Parquet files under `<workspace>/results/` and the DuckDB views over them.

    results/runs.parquet          one row per evaluated run (key: run_id)
    results/metrics.parquet       long format, one figure per row (key: run_id, split)
    results/predictions.parquet   one row per frame, task and condition (key: run_id, split)
    results/concept_topk.parquet  one row per frame, condition and rank (key: run_id, split)
    results/concepts.parquet      statements by concept-set id (key: set_id)
    results/clip_check.parquet    `pipeline clip check` AUROCs by attribute value
                                  (key: clip, concepts, dataset, split)
    results/study_summary.parquet `pipeline study`: means over seeds with intervals (key: study_id)

Writing a table replaces the rows whose key matches the new rows and keeps the rest, through a
temporary file and a rename, so a re-evaluation never duplicates rows and readers never see
half a file. Each file carries its schema version in the Parquet metadata; a file of another
schema is refused rather than silently mixed. `connect` opens an in-memory DuckDB whose views
(`runs`, `metrics`, `predictions`, `concept_topk`, `concepts`, `clip_check`,
`study_summary`, `metric_summary`) read these
files, with file access outside results/ disabled and the configuration locked.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from pipeline.core.errors import InputDataError
from pipeline.core.workspace import LOCKS, Workspace, atomic_path, file_lock, reading

log = logging.getLogger(__name__)

SCHEMA_VERSION = 2  # 2: `bias` became mean_error (signed) and abs_mean_error
RESULTS_DIR = "results"
VERSION_KEY = b"pipeline.results.schema_version"
KEY_SEPARATOR = "\x1f"

# Values of the `perturbation` column.
CLEAN = "clean"
P1 = "p1"
P2 = "p2"
P2_RETRAIN = "p2_retrain"
P3 = "p3"
PGD = "pgd"
PERTURBATIONS = (CLEAN, P1, P2, P2_RETRAIN, P3, PGD)
# Values of the `task` and `metric` columns of `metrics`.
CONCEPTS_TASK = "concepts"
REGRESSION_METRICS = ("mae", "mean_error", "abs_mean_error", "rmse")
OVERLAP = "overlap"
TEACHER_OVERLAP = "teacher_overlap"

_CONDITION = [
    pa.field("condition", pa.string(), nullable=False),
    pa.field("perturbation", pa.string(), nullable=False),
    pa.field("level", pa.float64(), nullable=False),
    pa.field("draw", pa.int32(), nullable=False),
]
_FRAME = [
    pa.field("segment_id", pa.string(), nullable=False),
    pa.field("frame_index", pa.int32(), nullable=False),
]

RUNS_SCHEMA = pa.schema(
    [
        pa.field("run_id", pa.string(), nullable=False),
        pa.field("stage", pa.string(), nullable=False),
        pa.field("task", pa.string()),
        pa.field("losses", pa.string()),
        pa.field("dataset", pa.string()),
        pa.field("embeddings", pa.string()),
        pa.field("concepts", pa.string()),
        pa.field("text_embeddings", pa.string()),
        pa.field("clip", pa.string()),
        pa.field("clip_untrained", pa.bool_()),
        pa.field("parent_run", pa.string()),
        pa.field("seed", pa.int64()),
        pa.field("preset", pa.string()),
        pa.field("hyperparameters", pa.string()),
        pa.field("protocol", pa.string()),
        pa.field("best_epoch", pa.int32()),
        pa.field("epochs", pa.int32()),
        pa.field("train_seconds", pa.float64()),
        pa.field("split", pa.string()),
        pa.field("eval_seconds", pa.float64()),
        pa.field("evaluated_at", pa.timestamp("us", tz="UTC")),
    ]
)
METRICS_SCHEMA = pa.schema(
    [
        pa.field("run_id", pa.string(), nullable=False),
        pa.field("split", pa.string(), nullable=False),
        pa.field("perturbation", pa.string(), nullable=False),
        pa.field("level", pa.float64(), nullable=False),
        pa.field("draw", pa.int32(), nullable=False),
        pa.field("task", pa.string(), nullable=False),
        pa.field("metric", pa.string(), nullable=False),
        pa.field("k", pa.int32()),
        pa.field("value", pa.float64()),
        pa.field("n", pa.int64(), nullable=False),
    ]
)
PREDICTIONS_SCHEMA = pa.schema(
    [
        pa.field("run_id", pa.string(), nullable=False),
        pa.field("split", pa.string(), nullable=False),
        *_CONDITION,
        *_FRAME,
        pa.field("task", pa.string(), nullable=False),
        pa.field("target", pa.float32()),
        pa.field("prediction", pa.float32()),
    ]
)
CONCEPT_TOPK_SCHEMA = pa.schema(
    [
        pa.field("run_id", pa.string(), nullable=False),
        pa.field("split", pa.string(), nullable=False),
        *_CONDITION,
        *_FRAME,
        pa.field("concept_set", pa.string(), nullable=False),
        pa.field("rank", pa.int16(), nullable=False),
        pa.field("concept_index", pa.int32(), nullable=False),
        pa.field("score", pa.float32(), nullable=False),
    ]
)
CONCEPTS_SCHEMA = pa.schema(
    [
        pa.field("set_id", pa.string(), nullable=False),
        pa.field("concept_index", pa.int32(), nullable=False),
        pa.field("statement", pa.string(), nullable=False),
        pa.field("operation", pa.string()),
        pa.field("parent", pa.string()),
        pa.field("rate", pa.float64()),
    ]
)
CLIP_CHECK_SCHEMA = pa.schema(
    [
        pa.field("clip", pa.string(), nullable=False),
        pa.field("clip_untrained", pa.bool_()),
        pa.field("concepts", pa.string(), nullable=False),
        pa.field("dataset", pa.string(), nullable=False),
        pa.field("split", pa.string(), nullable=False),
        pa.field("attribute", pa.string()),
        pa.field("value", pa.string()),
        pa.field("headline", pa.bool_()),
        pa.field("auroc", pa.float64()),
        pa.field("n_pos", pa.int64()),
        pa.field("n_neg", pa.int64()),
        pa.field("pos_routes", pa.int64()),
        pa.field("neg_routes", pa.int64()),
        pa.field("statements", pa.int64()),
        pa.field("top_k_share", pa.float64()),
        pa.field("checked_at", pa.timestamp("ms", tz="UTC")),
    ]
)
# `pipeline study`: one figure per row (kind: cell, paired, instability_reduction, mae_ratio,
# baseline), mean over seeds and its 95 % interval.
STUDY_SUMMARY_SCHEMA = pa.schema(
    [
        pa.field("study_id", pa.string(), nullable=False),
        pa.field("kind", pa.string(), nullable=False),
        pa.field("model", pa.string(), nullable=False),
        pa.field("perturbation", pa.string(), nullable=False),
        pa.field("level", pa.float64(), nullable=False),
        pa.field("task", pa.string(), nullable=False),
        pa.field("metric", pa.string(), nullable=False),
        pa.field("k", pa.int32()),
        pa.field("n", pa.int64(), nullable=False),
        pa.field("mean", pa.float64()),
        pa.field("low", pa.float64()),
        pa.field("high", pa.float64()),
    ]
)


@dataclass(frozen=True)
class TableSpec:
    """One results table: its file name, schema and the columns a rewrite replaces by."""

    name: str
    schema: pa.Schema
    key: tuple[str, ...]
    writer: str = "pipeline evaluate"

    @property
    def file(self) -> str:
        return f"{self.name}.parquet"

    @property
    def fix(self) -> str:
        """What to do about an unusable file of this table."""
        return f"move it away and run {self.writer} again"


# A re-evaluation replaces the conditions it recomputed (every draw of them) and keeps the rest.
CONDITION_KEY = ("run_id", "split", "perturbation", "level")
TABLES = {
    spec.name: spec
    for spec in (
        TableSpec("runs", RUNS_SCHEMA, ("run_id",)),
        TableSpec("metrics", METRICS_SCHEMA, CONDITION_KEY),
        TableSpec("predictions", PREDICTIONS_SCHEMA, CONDITION_KEY),
        TableSpec("concept_topk", CONCEPT_TOPK_SCHEMA, CONDITION_KEY),
        TableSpec("concepts", CONCEPTS_SCHEMA, ("set_id",)),
        TableSpec(
            "clip_check",
            CLIP_CHECK_SCHEMA,
            ("clip", "concepts", "dataset", "split"),
            "pipeline clip check",
        ),
        TableSpec("study_summary", STUDY_SUMMARY_SCHEMA, ("study_id",), "pipeline study"),
    )
}
# Mean, spread and range over P3's draws (one draw elsewhere): what the report reads.
SUMMARY_VIEW = """
create view metric_summary as
select run_id, split, perturbation, level, task, metric, k,
       avg(value) as value, coalesce(stddev_samp(value), 0) as std,
       min(value) as min, max(value) as max, count(*) as draws, min(n) as n
from metrics
group by all
"""


def condition_name(perturbation: str, level: float, draw: int = 0) -> str:
    """The `condition` text of a row: 'clean', 'p1:0.08', 'p3:0.01#2' (draw 2), 'pgd:0.08'."""
    if perturbation == CLEAN:
        return CLEAN
    text = f"{perturbation}:{level:g}"
    return f"{text}#{draw}" if perturbation == P3 else text


def results_dir(ws: Workspace) -> Path:
    """The workspace's results folder."""
    return ws.root / RESULTS_DIR


def table_path(ws: Workspace, name: str) -> Path:
    """The Parquet file of one results table."""
    return results_dir(ws) / TABLES[name].file


def _with_version(schema: pa.Schema) -> pa.Schema:
    return schema.with_metadata({VERSION_KEY: str(SCHEMA_VERSION).encode()})


def read_table(ws: Workspace, name: str) -> pa.Table:
    """A results table as Arrow (empty with the right schema when the file does not exist)."""
    spec = TABLES[name]
    path = table_path(ws, name)
    if not path.is_file():
        return spec.schema.empty_table()
    check_schema(path, spec)
    with reading(path, spec.fix):
        return pq.read_table(path).replace_schema_metadata(None)


def check_schema(path: Path, spec: TableSpec) -> None:
    """Refuse a results file written with another schema (it would mix meanings), or unreadable."""
    with reading(path, spec.fix):
        schema = pq.read_schema(path)
    version = (schema.metadata or {}).get(VERSION_KEY)
    if version != str(SCHEMA_VERSION).encode():
        why = f"version {(version or b'?').decode()}, this tool writes {SCHEMA_VERSION}"
    elif not schema.remove_metadata().equals(spec.schema):
        why = f"columns {', '.join(schema.names)}; this tool writes {', '.join(spec.schema.names)}"
    else:
        return
    raise InputDataError(f"{path} was written with another results schema ({why}); {spec.fix}")


def _keys(table: pa.Table, columns: Sequence[str]) -> pa.Array:
    """One string per row joining the key columns (vectorised, for is_in)."""
    parts = [pc.cast(table.column(c), pa.string()) for c in columns]
    if len(parts) == 1:
        return parts[0].combine_chunks()
    return pc.binary_join_element_wise(*parts, KEY_SEPARATOR).combine_chunks()


def conform(rows: pa.Table | list[dict], schema: pa.Schema) -> pa.Table:
    """Rows as a table of exactly the schema (columns in order, types cast)."""
    if isinstance(rows, list):
        return pa.Table.from_pylist(rows, schema=schema)
    missing = [f.name for f in schema if f.name not in rows.column_names]
    if missing:
        raise ValueError(f"rows lack columns {missing}")
    return rows.select(schema.names).cast(schema)


def replace_rows(ws: Workspace, name: str, rows: pa.Table | list[dict]) -> int:
    """Write rows into a table, replacing existing rows with the same key; returns the row count.

    The caller holds `results_lock(ws)` when it writes several tables that belong together.
    """
    spec = TABLES[name]
    new = conform(rows, spec.schema)
    old = read_table(ws, name)
    if old.num_rows:
        stale = pc.is_in(_keys(old, spec.key), value_set=_keys(new, spec.key).unique())
        old = old.filter(pc.invert(stale))
    merged = pa.concat_tables([old, new]) if old.num_rows else new
    path = table_path(ws, name)
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        pq.write_table(merged.cast(_with_version(spec.schema)), tmp)
    log.debug("results %s: %d new rows, %d in all", name, new.num_rows, merged.num_rows)
    return merged.num_rows


def results_lock(ws: Workspace):
    """The lock every writer of the results tables holds; writes are short, so others wait."""
    return file_lock(ws.root / LOCKS / "results.lock", "the results tables", wait=True)


def _sql_text(value: str) -> str:
    return "'" + value.replace("'", "''") + "'"


def connect(ws: Workspace):
    """An in-memory DuckDB with one view per results table, unable to touch other files.

    Tables without a file yet are empty views of the right columns. External access is
    switched off except for results/, and the configuration is locked against change.
    """
    import duckdb

    con = duckdb.connect(":memory:")
    folder = results_dir(ws)
    for name, spec in TABLES.items():
        path = table_path(ws, name)
        if path.is_file():
            check_schema(path, spec)
            con.execute(f"create view {name} as select * from read_parquet({_sql_text(str(path))})")
        else:
            con.register(f"_{name}_empty", spec.schema.empty_table())
            con.execute(f"create view {name} as select * from _{name}_empty")
    con.execute(SUMMARY_VIEW)
    con.execute(f"set allowed_directories=[{_sql_text(str(folder) + os.sep)}]")
    con.execute("set enable_external_access=false")
    con.execute("set autoinstall_known_extensions=false")
    con.execute("set autoload_known_extensions=false")
    con.execute("set lock_configuration=true")
    return con
