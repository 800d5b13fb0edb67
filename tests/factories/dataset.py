"""A small, honest stand-in for `pipeline prepare`'s output: a published "dataset" artefact.

Shards follow pipeline/prepare/format.py (FRAME_SCHEMA, shard names, rows ordered by segment
then frame), with synthetic 224x224 JPEG frames, a couple of segments per split and
meta/info.json. Used by the embed tests and bench/embed.py, which need a dataset in seconds.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable, Iterable

import cv2
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.core.workspace import Workspace, artifact_id, write_json_atomic
from pipeline.prepare import format as fmt

FRAME_SIZE = 224
CORRUPT_JPEG = b"\xff\xd8\xff\xe0 this is not a jpeg"


def synthetic_frame(rng: np.random.Generator, size: int = FRAME_SIZE) -> np.ndarray:
    """A BGR road-like frame: a sky/road gradient and a few coloured boxes."""
    ramp = np.linspace(0, 255, size, dtype=np.float32)[:, None, None]
    base = rng.uniform(0.3, 1.0, size=3).astype(np.float32)
    frame = np.broadcast_to(ramp * base, (size, size, 3)).astype(np.uint8).copy()
    for _ in range(3):
        x, y = rng.integers(0, size - 40, size=2)
        w, h = rng.integers(10, 40, size=2)
        colour = tuple(int(c) for c in rng.integers(0, 256, size=3))
        cv2.rectangle(frame, (int(x), int(y)), (int(x + w), int(y + h)), colour, -1)
    return frame


def _split_rows(
    split: str, frames: int, segments: int, seed: int, corrupt: set[int], rng: np.random.Generator
) -> dict[str, list]:
    rows: dict[str, list] = {f.name: [] for f in fmt.FRAME_SCHEMA}
    per_segment = -(-frames // segments)
    for row in range(frames):
        segment, frame_index = divmod(row, per_segment)
        route = f"f{seed:04d}{split[:2]}|2018-0{segment % 9 + 1}-01--10-00-00"
        ok, jpeg = cv2.imencode(".jpg", synthetic_frame(rng), [cv2.IMWRITE_JPEG_QUALITY, 90])
        assert ok
        values = {
            "segment_id": f"{route}/{segment}",
            "route_id": route,
            "chunk": 1,
            "frame_index": frame_index,
            "source_frame_index": frame_index * 5,
            "t_boot": 100.0 + frame_index * 0.25,
            "image": CORRUPT_JPEG if row in corrupt else jpeg.tobytes(),
            "steering_angle_deg": float(rng.normal(0, 5)),
            "speed_mps": float(rng.uniform(10, 30)),
            "lead_distance_m": float(rng.uniform(5, 80)),
            "lead_rel_speed_mps": float(rng.normal(0, 2)),
            "can_covered": True,
            "split": split,
            "scene": None,
        }
        for key, value in values.items():
            rows[key].append(value)
    return rows


def make_dataset(
    ws: Workspace,
    *,
    frames_per_split: int | dict[str, int] = 6,
    seed: int = 0,
    corrupt_jpeg_rows: Iterable[tuple[str, int]] = (),
    shards_per_split: int = 2,
    segments_per_split: int = 2,
) -> str:
    """Publish a synthetic prepared dataset and return its id.

    frames_per_split: one count for every split, or split -> count (0 leaves a split out).
    corrupt_jpeg_rows: (split, row) pairs whose image bytes are not a decodable JPEG.
    """
    counts = (
        dict(frames_per_split)
        if isinstance(frames_per_split, dict)
        else dict.fromkeys(fmt.SPLITS, frames_per_split)
    )
    corrupt = list(corrupt_jpeg_rows)
    params = {
        "factory": "tests.dataset_factory",  # its first module name: kept, so ids stay
        "frames": counts,
        "seed": seed,
        "corrupt": sorted(corrupt),
        "shards": shards_per_split,
        "segments": segments_per_split,
    }
    rng = np.random.default_rng(seed)

    def split_table(split: str) -> pa.Table | None:
        frames = counts[split]
        if not frames:
            return None
        bad = {row for name, row in corrupt if name == split}
        return pa.table(
            _split_rows(split, frames, segments_per_split, seed, bad, rng), schema=fmt.FRAME_SCHEMA
        )

    return publish_dataset(ws, params, list(counts), split_table, shards=shards_per_split)


def publish_dataset(
    ws: Workspace,
    params: dict,
    splits: list[str],
    split_table: Callable[[str], pa.Table | None],
    *,
    shards: int = 1,
) -> str:
    """Publish a prepared dataset (shards, meta/info.json, card) of each split's table; its id.

    The one publisher of every test dataset: split_table(split) gives a split's rows in
    FRAME_SCHEMA (None leaves the split out), called in the order of splits.
    """
    dataset_id = artifact_id(fmt.KIND, {}, params, fmt.SCHEMA_VERSION)
    if ws.exists(fmt.KIND, dataset_id):
        return dataset_id
    with ws.publishing(
        fmt.KIND, dataset_id, inputs={}, parameters=params, schema_version=fmt.SCHEMA_VERSION
    ) as (staging, manifest):
        (staging / fmt.DATA_DIR).mkdir()
        written = {}
        for split in splits:
            table = split_table(split)
            if table is None:
                continue
            frames = table.num_rows
            bounds = np.linspace(0, frames, min(shards, frames) + 1).astype(int)
            for index, (start, stop) in enumerate(itertools.pairwise(bounds)):
                name = fmt.shard_name(split, index, len(bounds) - 1)
                pq.write_table(table.slice(start, stop - start), staging / name)
            written[split] = {"frames": frames, "shards": len(bounds) - 1}
        (staging / fmt.META_DIR).mkdir()
        info = {
            "id": dataset_id,
            "frames": sum(w["frames"] for w in written.values()),
            "splits": written,
        }
        write_json_atomic(staging / fmt.INFO, info)
        (staging / fmt.CARD).write_text("# Synthetic test dataset\n")
        manifest.extra = {"splits": written}
    return dataset_id
