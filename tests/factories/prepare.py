"""Prepare helpers: a small PrepareConfig, a dir-source prepare, its rows, the CLI with options."""

from __future__ import annotations

from pathlib import Path

import pyarrow.parquet as pq
from typer.testing import CliRunner

from pipeline.cli import app
from pipeline.core.workspace import Workspace
from pipeline.prepare import format as fmt
from pipeline.prepare.segment import PrepareConfig
from pipeline.prepare.sources import SourceSpec
from pipeline.prepare.stage import prepare

# Short sequences, leads optional, a route split that fills every split of a 3-route tree.
SMALL = PrepareConfig(
    segment_steps=16, min_steps=4, max_no_lead_share=1.0, split_fractions=(0.5, 0.25, 0.25)
)
runner = CliRunner()


def prepare_dir(ws: Workspace, tree: Path, config: PrepareConfig = SMALL, **kw):
    """`prepare` of a raw tree (source dir) with the small config."""
    return prepare(ws, source=SourceSpec(kind="dir", path=tree), config=config, **kw)


def prepare_with_options(workspace: Path, *args: str):
    """`pipeline prepare --source dir --path . ARGS` through the CLI, for option checks."""
    return runner.invoke(
        app, ["-w", str(workspace), "prepare", "--source", "dir", "--path", ".", *args]
    )


def dataset_rows(result) -> list[dict]:
    """A prepared dataset's rows, every split, ordered by segment and frame."""
    tables = [pq.read_table(p) for s in fmt.SPLITS for p in fmt.split_shards(result.path, s)]
    rows = [r for t in tables for r in t.to_pylist()]
    return sorted(rows, key=lambda r: (r["segment_id"], r["frame_index"]))
