"""The results tables: Parquet files in generations under `<workspace>/results/`, and DuckDB views.

    results/current -> generations/g000007     the pointer: a symbolic link
    results/generations/g000007/runs.parquet          one row per evaluated run (key: run_id)
                               /metrics.parquet       one figure per row (key: run_id, split)
                               /predictions.parquet   one row per frame, head and condition
                               /concept_topk.parquet  one row per frame, condition and rank
                               /concepts.parquet      statements by concept-set id (key: set_id)
                               /clip_check.parquet    `pipeline clip check` AUROCs by attribute
                               /study_summary.parquet `pipeline study` (key: study_id)

A write (`publish`) builds a whole new generation in a staging folder: the tables it updates
(rows whose key matches the new rows are replaced, the rest kept) and hard links to the ones it
does not; then it renames the folder into place and switches the one pointer, the link
`current`, by a rename (outside tools read `results/current/<table>.parquet`). Readers follow
the pointer, so they only ever see a complete set of tables: a failure (a full disk, a kill)
part-way leaves the previous generation current and whole. Each file
carries its schema version in the Parquet metadata; a file of another schema, or the flat
layout of older schemas (tables directly in results/), is refused rather than silently mixed.
`connect` opens an in-memory DuckDB whose views (`runs`, `metrics`, `predictions`,
`concept_topk`, `concepts`, `clip_check`, `study_summary`, `metric_summary`) read the current
generation and `curves` every run's per-epoch metrics, with file access outside the generation
disabled and the configuration locked.
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path, PurePosixPath

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from pipeline.core.errors import InputDataError, NotFoundError
from pipeline.core.workspace import LOCKS, Workspace, damaged, file_lock, reading
from pipeline.results.schema import (
    CLIP_CHECK_SCHEMA,
    CONCEPT_TOPK_SCHEMA,
    CONCEPTS_SCHEMA,
    METRICS_SCHEMA,
    PREDICTIONS_SCHEMA,
    RUNS_SCHEMA,
    STUDY_SUMMARY_SCHEMA,
)

log = logging.getLogger(__name__)

# 3 (ecosystem): names that do not clash across joined tables (runs.train_task, runs.eval_split,
# metrics.head, predictions.head); 3 (robustness): generations behind a pointer and `bias` split
# into mean_error / abs_mean_error, with runs.protocol. 4: both at once (neither 3 is read).
SCHEMA_VERSION = 4
RESULTS_DIR = "results"
CURRENT = "current"
GENERATIONS = "generations"
GENERATION = re.compile(r"g\d{6}")
STAGING_PREFIX = ".staging-"
KEEP_GENERATIONS = 2  # the current one and the one before, which a reader may still have open
VERSION_KEY = b"pipeline.results.schema_version"
KEY_SEPARATOR = "\x1f"
# A training run's own files that the `curves` view reads (training.runs names them from here).
RUN_CONFIG_FILE = "config.json"
RUN_METRICS_FILE = "metrics.parquet"

# Values of the `perturbation` column.
CLEAN = "clean"
P1 = "p1"
P2 = "p2"
P2_RETRAIN = "p2_retrain"
P3 = "p3"
PGD = "pgd"
PERTURBATIONS = (CLEAN, P1, P2, P2_RETRAIN, P3, PGD)
# Values of the `head` and `metric` columns of `metrics`.
CONCEPTS_TASK = "concepts"
REGRESSION_METRICS = ("mae", "mean_error", "abs_mean_error", "rmse")
OVERLAP = "overlap"
TEACHER_OVERLAP = "teacher_overlap"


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
select run_id, split, perturbation, level, head, metric, k,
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


def current_generation(ws: Workspace) -> Path | None:
    """The folder of the current generation of tables, or None before the first write."""
    folder = results_dir(ws)
    pointer = folder / CURRENT
    if pointer.is_dir() and not pointer.is_symlink():
        return pointer  # a copy that followed the link (shutil.copytree, cp -L) holds the tables
    if not pointer.is_symlink():
        flat = sorted(p.name for p in folder.glob("*.parquet")) if folder.is_dir() else []
        if flat:
            raise InputDataError(
                f"{folder} holds results tables in the flat layout of older results schemas "
                f"({', '.join(flat)}); this tool reads schema {SCHEMA_VERSION}: move {folder} "
                "away and run pipeline evaluate again"
            )
        return None
    fix = f"move {folder} away and run pipeline evaluate again"
    target = PurePosixPath(os.readlink(pointer))
    if len(target.parts) != 2 or target.parts[0] != GENERATIONS:
        raise damaged(pointer, f"points at {target}, not a generation", fix)
    generation = folder / GENERATIONS / target.name
    if not GENERATION.fullmatch(target.name) or not generation.is_dir():
        raise damaged(pointer, f"its generation {target} is missing", fix)
    return generation


def _point_at(folder: Path, name: str) -> None:
    """Switch the `current` link to a generation in one rename (readers see old or new).

    A copied folder in the link's place (its tables are already in the new generation) is
    removed first, so the workspace goes back to the link layout.
    """
    link = folder / f".{CURRENT}.tmp{os.getpid()}"
    link.unlink(missing_ok=True)
    os.symlink(f"{GENERATIONS}/{name}", link)
    copied = folder / CURRENT
    if copied.is_dir() and not copied.is_symlink():
        shutil.rmtree(copied)
    os.replace(link, copied)


def table_path(ws: Workspace, name: str) -> Path:
    """The file of a table in the current generation (NotFoundError before any results)."""
    generation = current_generation(ws)
    if generation is None:
        raise NotFoundError(
            f"no evaluation results yet in workspace {ws.root}; run pipeline evaluate first"
        )
    return generation / TABLES[name].file


def _with_version(schema: pa.Schema) -> pa.Schema:
    return schema.with_metadata({VERSION_KEY: str(SCHEMA_VERSION).encode()})


def _read_file(path: Path | None, spec: TableSpec) -> pa.Table:
    if path is None or not path.is_file():
        return spec.schema.empty_table()
    check_schema(path, spec)
    with reading(path, spec.fix):
        return pq.read_table(path).replace_schema_metadata(None)


def read_table(ws: Workspace, name: str) -> pa.Table:
    """A table of the current generation (empty with the right schema when it has none)."""
    generation = current_generation(ws)
    return _read_file(generation and generation / TABLES[name].file, TABLES[name])


def check_schema(path: Path, spec: TableSpec) -> None:
    """Refuse a results file written with another schema (it would mix meanings), or unreadable."""
    with reading(path, spec.fix):
        schema = pq.read_schema(path)
    version = (schema.metadata or {}).get(VERSION_KEY)
    fix = spec.fix
    if version != str(SCHEMA_VERSION).encode():
        why = f"version {(version or b'?').decode()}, this tool writes {SCHEMA_VERSION}"
        # every table of an older generation is old too: the whole results folder goes
        fix = f"move {_results_folder(path)} away and run {spec.writer} again"
    elif not schema.remove_metadata().equals(spec.schema):
        why = f"columns {', '.join(schema.names)}; this tool writes {', '.join(spec.schema.names)}"
    else:
        return
    raise InputDataError(f"{path} was written with another results schema ({why}); {fix}")


def _results_folder(path: Path) -> Path:
    """The results folder above a table file of a generation (its own folder otherwise)."""
    generation = path.parent
    return generation.parent.parent if generation.parent.name == GENERATIONS else generation


def _keys(table: pa.Table, columns: Sequence[str]) -> pa.Array:
    """One string per row joining the key columns (vectorised, for is_in)."""
    parts = [pc.cast(table.column(c), pa.string()) for c in columns]
    if len(parts) == 1:
        return parts[0].combine_chunks()
    return pc.binary_join_element_wise(*parts, KEY_SEPARATOR).combine_chunks()


def conform(rows: pa.Table | list[dict], schema: pa.Schema) -> pa.Table:
    """Rows as a table of exactly the schema (columns in order, types cast)."""
    if isinstance(rows, list):
        unknown = sorted({key for row in rows for key in row} - set(schema.names))
        if unknown:
            raise ValueError(f"rows have columns the schema lacks: {unknown}")
        return pa.Table.from_pylist(rows, schema=schema)
    missing = [f.name for f in schema if f.name not in rows.column_names]
    if missing:
        raise ValueError(f"rows lack columns {missing}")
    return rows.select(schema.names).cast(schema)


def _merged(spec: TableSpec, old_path: Path | None, rows: pa.Table | list[dict]) -> pa.Table:
    """The old rows whose key the new rows do not have, then the new rows."""
    new = conform(rows, spec.schema)
    old = _read_file(old_path, spec)
    if old.num_rows:
        stale = pc.is_in(_keys(old, spec.key), value_set=_keys(new, spec.key).unique())
        old = old.filter(pc.invert(stale))
    return pa.concat_tables([old, new]) if old.num_rows else new


def _link_or_copy(source: Path, target: Path) -> None:
    """A hard link (generations never change a file in place), else a copy."""
    try:
        os.link(source, target)
    except OSError:
        shutil.copyfile(source, target)


def _generations(folder: Path) -> list[Path]:
    found = folder.glob("g*") if folder.is_dir() else []
    return sorted(p for p in found if GENERATION.fullmatch(p.name))


def _build(staging: Path, current: Path | None, tables: dict) -> dict[str, int]:
    """Write the updated tables and link the others into a new generation's staging folder."""
    counts = {}
    for name, spec in TABLES.items():
        old_path = current / spec.file if current else None
        if name in tables:
            merged = _merged(spec, old_path, tables[name])
            pq.write_table(merged.cast(_with_version(spec.schema)), staging / spec.file)
            counts[name] = merged.num_rows
            log.debug("results %s: %d rows", name, merged.num_rows)
        elif old_path is not None and old_path.is_file():
            _link_or_copy(old_path, staging / spec.file)
    return counts


def publish(ws: Workspace, tables: dict[str, pa.Table | list[dict]]) -> dict[str, int]:
    """Write several tables as one new generation, switched in by one rename; rows per table.

    Holds the results lock; a failure part-way removes the staging folder and leaves the
    previous generation current and complete.
    """
    unknown = sorted(set(tables) - set(TABLES))
    if unknown:
        raise ValueError(f"unknown results tables {unknown}")
    with results_lock(ws):
        current = current_generation(ws)
        folder = results_dir(ws) / GENERATIONS
        folder.mkdir(parents=True, exist_ok=True)
        for stale in folder.glob(f"{STAGING_PREFIX}*"):  # a killed writer's
            shutil.rmtree(stale, ignore_errors=True)
        existing = _generations(folder)
        name = f"g{int(existing[-1].name[1:]) + 1 if existing else 1:06d}"
        staging = folder / f"{STAGING_PREFIX}{name}"
        staging.mkdir()
        try:
            counts = _build(staging, current, tables)
            os.replace(staging, folder / name)
        finally:
            shutil.rmtree(staging, ignore_errors=True)
        _point_at(results_dir(ws), name)
        for old in _generations(folder)[:-KEEP_GENERATIONS]:
            with contextlib.suppress(OSError):
                shutil.rmtree(old)
    log.debug("results generation %s: %s", name, ", ".join(sorted(tables)))
    return counts


def replace_rows(ws: Workspace, name: str, rows: pa.Table | list[dict]) -> int:
    """Publish one table's rows (replacing rows with the same key); returns its row count."""
    return publish(ws, {name: rows})[name]


def results_lock(ws: Workspace):
    """The lock every writer of the results tables holds; writes are short, so others wait."""
    return file_lock(ws.root / LOCKS / "results.lock", "the results tables", wait=True)


def _sql_text(value: str) -> str:
    return "'" + value.replace("'", "''") + "'"


def connect(ws: Workspace):
    """An in-memory DuckDB with one view per results table, unable to touch other files.

    Tables without a file in the current generation are empty views of the right columns; a
    workspace without results is a NotFoundError naming it. External access is switched off
    except for the generation's folder, and the configuration is locked against change.
    """
    import duckdb

    generation = current_generation(ws)
    if generation is None:
        raise NotFoundError(
            f"no evaluation results yet in workspace {ws.root}; run pipeline evaluate (or "
            "pipeline clip check) first, or check --workspace"
        )
    con = duckdb.connect(":memory:")
    for name, spec in TABLES.items():
        path = generation / spec.file
        if path.is_file():
            check_schema(path, spec)
            con.execute(f"create view {name} as select * from read_parquet({_sql_text(str(path))})")
        else:
            con.register(f"_{name}_empty", spec.schema.empty_table())
            con.execute(f"create view {name} as select * from _{name}_empty")
    con.execute(SUMMARY_VIEW)
    from pipeline.results.curves import curves_table

    con.register("_curves", curves_table(ws))
    con.execute("create view curves as select * from _curves")
    con.execute(f"set allowed_directories=[{_sql_text(str(generation) + os.sep)}]")
    con.execute("set enable_external_access=false")
    con.execute("set autoinstall_known_extensions=false")
    con.execute("set autoload_known_extensions=false")
    con.execute("set lock_configuration=true")
    return con
