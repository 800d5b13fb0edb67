"""The prepared-dataset format: paths, columns, size caps and the reader later stages use.

A prepared dataset is the workspace artefact `datasets/<id>/` (kind "dataset"):
`data/{split}-{i:05d}-of-{n:05d}.parquet` shards with one row per kept frame (4 fps), ordered
by segment then frame, plus `meta/` (info, stats, segments, rejects) and a `README.md` card.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.comma2k19 import layout
from pipeline.core.errors import InputDataError, NotFoundError
from pipeline.core.workspace import Workspace

SCHEMA_VERSION = 1
KIND = "dataset"
DATA_DIR = "data"
META_DIR = "meta"
INFO = "meta/info.json"
STATS = "meta/stats.json"
SEGMENTS = "meta/segments.parquet"
REJECTS = "meta/rejects.parquet"
CARD = "README.md"
SPLITS = ("train", "validation", "test")
SHARD_MAX_BYTES = 500 * 1024 * 1024
ROW_GROUP_MAX_BYTES = 100 * 1024 * 1024
SIGNALS = ("steering_angle_deg", "speed_mps", "lead_distance_m", "lead_rel_speed_mps")

SCENE_TYPE = pa.struct(
    [pa.field(name, pa.string()) for name in layout.SCENE_VALUES]
    + [pa.field(name, pa.int32()) for name in layout.SCENE_INT_FIELDS]
    + [pa.field(name, pa.bool_()) for name in layout.SCENE_BOOL_FIELDS]
)
FRAME_SCHEMA = pa.schema(
    [
        pa.field("segment_id", pa.string(), nullable=False),
        pa.field("route_id", pa.string(), nullable=False),
        pa.field("chunk", pa.int32(), nullable=False),
        pa.field("frame_index", pa.int32(), nullable=False),
        pa.field("source_frame_index", pa.int32(), nullable=False),
        pa.field("t_boot", pa.float64(), nullable=False),
        pa.field("image", pa.binary(), nullable=False),
        pa.field("steering_angle_deg", pa.float32()),
        pa.field("speed_mps", pa.float32()),
        pa.field("lead_distance_m", pa.float32()),
        pa.field("lead_rel_speed_mps", pa.float32()),
        pa.field("can_covered", pa.bool_(), nullable=False),
        pa.field("split", pa.string(), nullable=False),
        pa.field("scene", SCENE_TYPE),
    ]
)
SEGMENT_SCHEMA = pa.schema(
    [
        pa.field("segment_id", pa.string()),
        pa.field("route_id", pa.string()),
        pa.field("chunk", pa.int32()),
        pa.field("split", pa.string()),
        pa.field("steps", pa.int32()),
        pa.field("decoded_frames", pa.int32()),
        pa.field("frame_times", pa.int32()),
        pa.field("zero_speed_share", pa.float32()),
        pa.field("no_lead_share", pa.float32()),
        pa.field("uncovered_share", pa.float32()),
    ]
)
REJECT_SCHEMA = pa.schema(
    [
        pa.field("segment_id", pa.string()),
        pa.field("reason", pa.string()),
        pa.field("detail", pa.string()),
    ]
)


def shard_name(split: str, index: int, count: int) -> str:
    """Hugging Face style shard file name, relative to the dataset folder."""
    return f"{DATA_DIR}/{split}-{index:05d}-of-{count:05d}.parquet"


def split_shards(dataset_dir: Path, split: str) -> list[Path]:
    """The shard files of one split, in row order."""
    return sorted((dataset_dir / DATA_DIR).glob(f"{split}-*-of-*.parquet"))


def dataset_dir(ws: Workspace, ref: str) -> Path:
    """Folder of a published dataset given an id, name or 'latest'."""
    return ws.path(KIND, ws.resolve(KIND, ref))


def iter_split(
    directory: Path, split: str, columns: list[str] | None = None, batch_rows: int = 256
) -> Iterator[pa.RecordBatch]:
    """Stream one split's rows in dataset order, a record batch at a time."""
    shards = split_shards(directory, split)
    if not shards:
        raise NotFoundError(f"dataset {directory.name} has no {split!r} split")
    for shard in shards:
        try:
            yield from pq.ParquetFile(shard).iter_batches(batch_size=batch_rows, columns=columns)
        except (OSError, pa.ArrowInvalid) as exc:
            raise InputDataError(f"{shard}: unreadable shard ({exc})") from None


def read_split(directory: Path, split: str, columns: list[str]) -> pa.Table:
    """One split's columns as a table (leave out `image` unless you need the pixels)."""
    return pa.Table.from_batches(list(iter_split(directory, split, columns)))
