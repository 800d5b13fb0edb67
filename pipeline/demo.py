"""`pipeline demo`: every stage that exists, end to end, on synthetic data on a laptop CPU."""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import duckdb

from pipeline import dataset_format as fmt
from pipeline.prepare import PrepareResult, prepare
from pipeline.prepare_segment import PrepareConfig
from pipeline.sources import SourceSpec
from pipeline.workspace import Workspace

log = logging.getLogger(__name__)

DEMO_NAME = "demo"


@dataclass(frozen=True)
class DemoConfig:
    """Size of the demo: enough data for the models to learn, small enough for a few minutes."""

    segments: int = 16
    seconds: float = 60.0
    seed: int = 0
    workers: int = 2


@dataclass
class DemoSummary:
    """What the demo made, and the query it ran over the prepared frames."""

    dataset: PrepareResult
    query: str = ""
    query_result: str = ""
    ids: dict[str, str] = field(default_factory=dict)


def frames_query(dataset_dir: str) -> str:
    """A DuckDB query over the prepared shards: frames, lead coverage and speed per split."""
    return (
        "select split, count(distinct segment_id) as segments, count(*) as frames, "
        "round(avg(speed_mps), 2) as mean_speed_mps, "
        "round(avg(case when lead_distance_m is null then 0 else 1 end), 3) as lead_share, "
        "round(avg(abs(steering_angle_deg)), 2) as mean_abs_steering_deg "
        f"from read_parquet('{dataset_dir}/{fmt.DATA_DIR}/*.parquet') group by split order by split"
    )


def run_demo(ws: Workspace, *, config: DemoConfig | None = None) -> DemoSummary:
    """Prepare a synthetic dataset, then run each later stage on it."""
    config = config or DemoConfig()
    dataset = prepare(
        ws,
        source=SourceSpec(
            kind="synthetic",
            segments=config.segments,
            seed=config.seed,
            seconds=config.seconds,
            workers=config.workers,
        ),
        config=PrepareConfig(),
        workers=config.workers,
        name=DEMO_NAME,
    )
    summary = DemoSummary(dataset, ids={"dataset": dataset.dataset_id})
    summary.query = frames_query(str(dataset.path))
    summary.query_result = str(duckdb.sql(summary.query))
    return summary
