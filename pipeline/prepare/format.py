"""The prepared-dataset format: paths, columns, size caps and the reader later stages use.

A prepared dataset is the workspace artefact `datasets/<id>/` (kind "dataset"):
`data/{split}-{i:05d}-of-{n:05d}.parquet` shards with one row per kept frame (4 fps), ordered
by segment then frame, plus `meta/` (info, stats, segments, rejects) and a `README.md` card.
The frame is stored as the Hugging Face `datasets` Image feature (a struct of JPEG `bytes` and
`path`, with the feature metadata `datasets` writes), so `load_dataset` yields PIL images;
row groups hold ROW_GROUP_ROWS frames, as the Hub's own image datasets do. Schema 1 stored
the JPEG as plain binary; such datasets are refused with a "prepare again" error.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.comma2k19 import layout
from pipeline.core.errors import InputDataError, NotFoundError
from pipeline.core.workspace import Workspace, reading

SCHEMA_VERSION = 2
KIND = "dataset"
DATA_DIR = "data"
META_DIR = "meta"
INFO = "meta/info.json"
STATS = "meta/stats.json"
SEGMENTS = "meta/segments.parquet"
REJECTS = "meta/rejects.parquet"
CARD = "README.md"
RESPLIT = "resplit"  # info.json key of a re-split: source dataset, split seed, unit and shares
SPLITS = ("train", "validation", "test")
SHARD_MAX_BYTES = 500 * 1024 * 1024
ROW_GROUP_ROWS = 100
IMAGE = "image"
# The `datasets` Image feature's storage: the encoded file and an optional path (we keep none).
IMAGE_TYPE = pa.struct([pa.field("bytes", pa.binary()), pa.field("path", pa.string())])
HF_METADATA_KEY = b"huggingface"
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
        pa.field(IMAGE, IMAGE_TYPE),  # nullable, as `datasets` declares the Image feature
        pa.field("steering_angle_deg", pa.float32()),
        pa.field("speed_mps", pa.float32()),
        pa.field("lead_distance_m", pa.float32()),
        pa.field("lead_rel_speed_mps", pa.float32()),
        pa.field("can_covered", pa.bool_(), nullable=False),
        pa.field("split", pa.string(), nullable=False),
        pa.field("scene", SCENE_TYPE),
    ]
)
_HF_DTYPES = {pa.string(): "string", pa.bool_(): "bool", pa.binary(): "binary"}


def hf_feature(name: str, kind: pa.DataType) -> dict:
    """One column as `datasets` describes it in its Parquet metadata (Image, Value or dict)."""
    if name == IMAGE:
        return {"_type": "Image"}
    if pa.types.is_struct(kind):
        return {f.name: hf_feature(f.name, f.type) for f in kind}
    return {"dtype": _HF_DTYPES.get(kind, str(kind)), "_type": "Value"}


def hf_features(schema: pa.Schema) -> dict:
    """The `features` mapping of a schema, as `datasets.Features.to_dict()` writes it."""
    return {f.name: hf_feature(f.name, f.type) for f in schema}


FRAME_SCHEMA = FRAME_SCHEMA.with_metadata(
    {HF_METADATA_KEY: json.dumps({"info": {"features": hf_features(FRAME_SCHEMA)}}).encode()}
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


def image_frame(jpeg: bytes) -> dict:
    """One frame's value of the image column (the Image feature's struct)."""
    return {"bytes": jpeg, "path": None}


def image_bytes(column: pa.Array | pa.ChunkedArray) -> pa.BinaryArray:
    """The encoded JPEGs of an image column, one per row (null where a row has none)."""
    if isinstance(column, pa.ChunkedArray):
        column = column.combine_chunks() if column.num_chunks else pa.array([], IMAGE_TYPE)
    return column.field("bytes")


def check_shard(shard: Path, parquet: pq.ParquetFile) -> None:
    """Refuse a shard of another dataset schema (schema 1 stored the frames as plain binary)."""
    schema = parquet.schema_arrow
    if IMAGE in schema.names and schema.field(IMAGE).type != IMAGE_TYPE:
        raise InputDataError(
            f"dataset {shard.parent.parent.name} was prepared with an older dataset schema "
            f"(frames as {schema.field(IMAGE).type}, this tool reads schema {SCHEMA_VERSION}); "
            "run pipeline prepare again"
        )


def iter_split(
    directory: Path, split: str, columns: list[str] | None = None, batch_rows: int = 256
) -> Iterator[pa.RecordBatch]:
    """Stream one split's rows in dataset order, a record batch at a time."""
    shards = split_shards(directory, split)
    if not shards:
        raise NotFoundError(f"dataset {directory.name} has no {split!r} split")
    for shard in shards:
        try:
            parquet = pq.ParquetFile(shard)
            check_shard(shard, parquet)
            yield from parquet.iter_batches(batch_size=batch_rows, columns=columns)
        except (OSError, pa.ArrowInvalid) as exc:
            raise InputDataError(f"{shard}: unreadable shard ({exc})") from None


def read_split(directory: Path, split: str, columns: list[str]) -> pa.Table:
    """One split's columns as a table (leave out `image` unless you need the pixels)."""
    return pa.Table.from_batches(list(iter_split(directory, split, columns)))


def read_rows(
    parquet: pq.ParquetFile, start: int, stop: int, columns: list[str] | None = None
) -> pa.Table:
    """Rows [start, stop) of a shard, reading only the row groups that hold them."""
    groups, first, row = [], None, 0
    for group in range(parquet.num_row_groups):
        size = parquet.metadata.row_group(group).num_rows
        if row < stop and row + size > start:
            groups.append(group)
            first = row if first is None else first
        row += size
    table = parquet.read_row_groups(groups, columns=columns)
    return table.slice(start - (first or 0), stop - start)


def read_info(directory: Path) -> dict:
    """A dataset's meta/info.json (what prepare, a merge or a re-split recorded)."""
    path = directory / INFO
    with reading(path):
        return json.loads(path.read_text())


def resplit_source(directory: Path) -> str | None:
    """The dataset a re-split copied its rows from (None for one made by prepare, or no info)."""
    if not (directory / INFO).is_file():
        return None
    return read_info(directory).get(RESPLIT, {}).get("source")
