"""The `curves` view: every run's per-epoch training metrics in one long table.

Each published run folder holds `metrics.parquet`, one row per epoch with columns that differ
by stage (DRIVE adds its loss terms and overlaps). The view stacks them as
(run_id, stage, epoch, metric, value), one row per run, epoch and numeric column, so a query
can compare curves across runs without knowing which columns each stage writes.
"""

from __future__ import annotations

import json
import logging

import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.core.workspace import KIND_DIRS, STAGING, Workspace, reading
from pipeline.results.tables import RUN_CONFIG_FILE, RUN_METRICS_FILE

log = logging.getLogger(__name__)

CURVES_SCHEMA = pa.schema(
    [
        pa.field("run_id", pa.string(), nullable=False),
        pa.field("stage", pa.string()),
        pa.field("epoch", pa.int32(), nullable=False),
        pa.field("metric", pa.string(), nullable=False),
        pa.field("value", pa.float64()),
    ]
)


def _stage(folder) -> str | None:
    """The stage a run's config.json names (None when it cannot be read)."""
    try:
        return json.loads((folder / RUN_CONFIG_FILE).read_text()).get("stage")
    except (OSError, ValueError):
        return None


def _numeric(field: pa.Field) -> bool:
    kind = field.type
    return pa.types.is_floating(kind) or pa.types.is_integer(kind) or pa.types.is_boolean(kind)


def _long_rows(run_id: str, stage: str | None, table: pa.Table) -> list[dict]:
    """One row per epoch and numeric column (booleans as 0/1) of one run's metrics."""
    epochs = table.column("epoch").to_pylist()
    rows = []
    for field in table.schema:
        if field.name == "epoch" or not _numeric(field):
            continue
        for epoch, value in zip(epochs, table.column(field.name).to_pylist(), strict=True):
            number = None if value is None else float(value)
            rows.append(
                {
                    "run_id": run_id,
                    "stage": stage,
                    "epoch": epoch,
                    "metric": field.name,
                    "value": number,
                }
            )
    return rows


def curves_table(ws: Workspace) -> pa.Table:
    """Every published run's per-epoch metrics, long format (see CURVES_SCHEMA)."""
    folder = ws.root / KIND_DIRS["run"]
    rows: list[dict] = []
    files = sorted(folder.glob(f"*/{RUN_METRICS_FILE}")) if folder.is_dir() else []
    for path in files:
        if path.parent.name == STAGING:
            continue
        with reading(path):
            table = pq.read_table(path)
        if "epoch" not in table.column_names:
            log.warning("%s has no epoch column; left out of the curves view", path)
            continue
        rows += _long_rows(path.parent.name, _stage(path.parent), table)
    return pa.Table.from_pylist(rows, schema=CURVES_SCHEMA)
