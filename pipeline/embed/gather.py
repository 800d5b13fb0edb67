"""The image cache of a dataset whose frames another cache already holds (a re-split's).

A re-split (pipeline/prepare/resplit.py) holds the same frames as its source in other splits.
A frame's clean embedding depends on the frame alone, and its noisy ones on the frame and the
noise seed of (sigma, segment_id, frame_index) (`cache.noise_seed`), so the source cache's rows,
gathered by frame identity into the re-split's row order, are what a fresh embed would compute
(up to the float rounding of being encoded in another batch). The gathered cache has the id a
fresh embed of the dataset with the source cache's model, preprocessing and noise would have:
`pipeline embed --dataset <re-split>` finds it, and makes it itself (without loading the model)
when the source's cache exists.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.core.disk import preallocate
from pipeline.core.errors import InputDataError, UsageError
from pipeline.core.workspace import Workspace, artifact_id, reading
from pipeline.embed.cache import (
    DTYPE,
    IMAGE,
    INDEX_SCHEMA,
    KIND,
    image_cache_id,
    image_file,
    index_file,
)
from pipeline.prepare import format as fmt

if TYPE_CHECKING:
    from pipeline.clip.source import ClipSource

log = logging.getLogger(__name__)


def source_cache(
    ws: Workspace, dataset: str, clip: ClipSource, sigmas: Sequence[float]
) -> str | None:
    """The image cache of a re-split's source under the same model and noise, if it exists."""
    root = fmt.resplit_source(ws.path(fmt.KIND, dataset))
    if root is None:
        return None
    candidate = image_cache_id(root, clip, sigmas)
    return candidate if ws.exists(KIND, candidate) else None


def _source_rows(folder: Path, splits: list[str]) -> dict[tuple[str, int], tuple[str, int]]:
    """(segment_id, frame_index) -> (split, row) over every split of a cache's index."""
    where = {}
    for split in splits:
        with reading(folder / index_file(split)):
            index = pq.read_table(folder / index_file(split), columns=["segment_id", "frame_index"])
        keys = zip(index["segment_id"].to_pylist(), index["frame_index"].to_pylist(), strict=True)
        where.update({key: (split, row) for row, key in enumerate(keys)})
    return where


def _gather(
    source: Path, staging: Path, dataset: Path, split: str, where: dict, sigmas: list[float]
) -> dict:
    """Write one split's arrays and index from its frames' source rows; its row counts."""
    keys_table = fmt.read_split(dataset, split, ["segment_id", "frame_index"])
    segments = keys_table["segment_id"].to_pylist()
    frames = keys_table["frame_index"].to_pylist()
    keys = list(zip(segments, frames, strict=True))
    missing = [key for key in keys if key not in where]
    if missing:
        raise InputDataError(
            f"image cache {source.name} lacks {len(missing)} frames of dataset {dataset.name} "
            f"(first {missing[0][0]} frame {missing[0][1]}); embed it: pipeline embed "
            f"--dataset {dataset.name}"
        )
    from_split = np.array([where[key][0] for key in keys], dtype=object)
    rows = np.array([where[key][1] for key in keys], dtype=np.int64)
    parts = {s: np.flatnonzero(from_split == s) for s in sorted(set(from_split))}
    valid, reasons = _validity(source, parts, rows)
    for sigma in (None, *sigmas):
        arrays = {s: _array(source / image_file(s, sigma)) for s in parts}
        path = staging / image_file(split, sigma)
        path.parent.mkdir(parents=True, exist_ok=True)
        dim = next(iter(arrays.values())).shape[1]
        out = np.lib.format.open_memmap(path, mode="w+", dtype=DTYPE, shape=(len(keys), dim))
        preallocate(path)
        for s, mine in parts.items():
            out[mine] = arrays[s][rows[mine]]
        out.flush()
        del out
    index = pa.table(
        {
            "segment_id": pa.array(segments, pa.string()),
            "frame_index": pa.array(frames, pa.int32()),
            "row": pa.array(range(len(keys)), pa.int64()),
            "valid": pa.array(valid),
            "reason": pa.array(reasons, pa.string()),
        },
        schema=INDEX_SCHEMA,
    )
    (staging / index_file(split)).parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(index, staging / index_file(split))
    return {"rows": len(keys), "invalid": int((~valid).sum())}


def _validity(source: Path, parts: dict[str, np.ndarray], rows: np.ndarray):
    """Each gathered row's validity and reason, from the source index of its split."""
    valid = np.zeros(len(rows), bool)
    reasons: list[str | None] = [None] * len(rows)
    for split, mine in parts.items():
        with reading(source / index_file(split)):
            picked = pq.read_table(source / index_file(split)).take(pa.array(rows[mine]))
        valid[mine] = picked["valid"].to_numpy(zero_copy_only=False)
        for i, reason in zip(mine, picked["reason"].to_pylist(), strict=True):
            reasons[i] = reason
    return valid, reasons


def _array(path: Path) -> np.ndarray:
    """A source cache's array, memory-mapped read-only."""
    with reading(path):
        return np.load(path, mmap_mode="r")


def gather_image_cache(ws: Workspace, source_cache: str, dataset: str) -> str:
    """The image cache of `dataset` gathered from `source_cache`'s rows (cached); its id."""
    manifest = ws.manifest(KIND, source_cache)
    if manifest.extra.get("content") != IMAGE:
        raise UsageError(f"embeddings {source_cache} hold text embeddings, not frames")
    artefact = artifact_id(KIND, {"dataset": dataset}, manifest.parameters, manifest.schema_version)
    if ws.exists(KIND, artefact):
        return artefact
    source = ws.path(KIND, source_cache)
    where = _source_rows(source, list(manifest.extra["splits"]))
    folder = ws.path(fmt.KIND, dataset)
    sigmas = list(manifest.extra.get("sigmas", []))
    with ws.publishing(
        KIND,
        artefact,
        inputs={"dataset": dataset},
        parameters=manifest.parameters,
        schema_version=manifest.schema_version,
    ) as (staging, out):
        counts = {}
        for split in fmt.SPLITS:
            if fmt.split_shards(folder, split):
                counts[split] = _gather(source, staging, folder, split, where, sigmas)
        out.extra = {**manifest.extra, "dataset": dataset, "splits": counts}
        out.extra["gathered_from"] = source_cache
    log.info("gathered image cache %s from %s", artefact, source_cache)
    return artefact
