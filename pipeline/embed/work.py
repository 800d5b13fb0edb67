"""The embed stage's work items: batch-aligned row ranges of a dataset shard.

A worker (this process, or a Ray actor per GPU or CPU slice) holds the CLIP model once and
writes each range's rows straight into the split's fp16 memory maps in the staging folder.
Ranges start on batch boundaries of their shard, so every frame is encoded in the same batch
as in a single-process run and the arrays are byte-identical whichever engine ran them.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.clip.models import ClipModel, load_clip
from pipeline.clip.source import ClipSource
from pipeline.core.workspace import Workspace
from pipeline.embed import stage
from pipeline.embed.cache import image_file
from pipeline.embed.loader import FrameRing, allocate_ring, ring_slots

BATCHES_PER_ITEM = 32  # at most 32 batches per work item: a progress step, and a retry's loss
ITEMS_PER_SPLIT = 8  # a small split still gets this many items, so that several workers share it


@dataclass(frozen=True)
class Chunk:
    """Rows [start, stop) of shard `index` of a split, whose first row is `offset` in the split."""

    split: str
    index: int
    shard: Path
    offset: int
    start: int
    stop: int

    @property
    def rows(self) -> int:
        return self.stop - self.start

    @property
    def marker(self) -> str:
        """The progress file that records this range as finished."""
        return f"{self.split}-{self.index:05d}-{self.start:010d}.json"


def plan_chunks(split: str, shards: Sequence[Path], sizes: Sequence[int], batch: int) -> list:
    """The split's work items, in row order, each a whole number of batches of its shard."""
    batches = -(-sum(sizes) // batch)
    step = batch * max(1, min(BATCHES_PER_ITEM, batches // ITEMS_PER_SPLIT))
    chunks, offset = [], 0
    for index, (shard, size) in enumerate(zip(shards, sizes, strict=True)):
        for start in range(0, size, step):
            chunks.append(Chunk(split, index, shard, offset, start, min(size, start + step)))
        offset += size
    return chunks


class Embedder:
    """A worker's state: the model, its decoding workers and a frame ring per batch size."""

    def __init__(self, clip: ClipModel, workers: int):
        self.clip = clip
        self.workers = workers
        self.rings: dict[tuple[int, int], FrameRing] = {}

    def ring(self, batch: int, sigmas: int) -> FrameRing:
        """The frame ring for this batch size and noise count, allocated on first use."""
        key = (batch, sigmas)
        if key not in self.rings:
            self.rings[key] = allocate_ring(
                slots=ring_slots(self.workers),
                batch_size=batch,
                sigmas=sigmas,
                preprocess=self.clip.preprocess,
                standardised=self.clip.device.type == "cpu",
            )
        return self.rings[key]


@dataclass
class EmbedderSetup:
    """How a worker builds its Embedder; the driver's loaded model travels only in-process."""

    source: ClipSource
    device: str
    workspace: Path | None  # None only with a model, which then never leaves this process
    workers: int | None
    model: ClipModel | None = field(default=None, repr=False)

    def __call__(self) -> Embedder:
        clip = self.model or load_clip(
            self.source, device=self.device, ws=Workspace(self.workspace)
        )
        return Embedder(clip, stage.loader_workers(self.workers, clip.device))

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "model": None}  # a remote worker loads its own copy


def embed_chunk(
    embedder: Embedder, staging: Path, chunk: Chunk, sigmas: Sequence[float], batch: int
) -> dict:
    """Embed one range into the split's arrays; returns its progress record (invalid rows)."""
    arrays = {
        sigma: np.load(staging / image_file(chunk.split, sigma), mmap_mode="r+")
        for sigma in (None, *sigmas)
    }
    ring = embedder.ring(batch, len(sigmas))
    found = stage._embed_shard(
        embedder.clip,
        chunk.shard,
        arrays,
        chunk.offset,
        sigmas,
        ring,
        embedder.workers,
        lambda rows: None,
        span=(chunk.start, chunk.stop),
    )
    return {
        "marker": chunk.marker,
        "rows": chunk.rows,
        "invalid": {str(k): v for k, v in found.items()},
    }
