"""The CLIP embedding cache: image embeddings of every dataset frame and text embeddings per set.

Two kinds of artefact, both of workspace kind "embeddings" (`extra.content` tells them apart):

- Image caches, keyed by dataset id, the model identity (name, architecture, weights hash),
  its preprocessing and the noise spec:
    image/{split}.npy               fp16 [n_frames, d], L2-normalised, in dataset row order
    image/{split}-noise{sigma}.npy  the same frames with Gaussian pixel noise of that sigma
    index/{split}.parquet           segment_id, frame_index, row, valid, reason
- Text caches, keyed by concept-set id and the model identity only:
    text.npy                        fp16 [k, d], L2-normalised, one row per statement
    statements.txt                  the statements, in the same order
  Separate artefacts keep image caches (the expensive part) reusable when sets change, and
  let any image cache find its text caches from its recorded model identity.

Both manifests record `logit_scale` and `clip_untrained` in `extra`. Noise is N(0, sigma^2) on
the decoded [0, 1] frame pixels, clamped, seeded per (sigma, segment_id, frame_index), so it
does not depend on batch size or workers. A corrupt JPEG gets valid=false with its reason and
a zero vector. Interrupted runs resume per dataset shard from the staging folder.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from concept_sets import registry as concept_registry
from concept_sets.layout import KIND as CONCEPTS_KIND
from pipeline.clip.models import ClipModel, load_clip
from pipeline.clip.source import resolve_clip
from pipeline.core.disk import preallocate
from pipeline.core.distribute import (
    LOCAL,
    Distributor,
    DistributorSpec,
    check_spec,
    open_distributor,
)
from pipeline.core.errors import InputDataError, UsageError
from pipeline.core.progress import progress_bar
from pipeline.core.workspace import LATEST, Workspace, check_name, reading, write_json_atomic
from pipeline.embed.cache import (
    DTYPE,
    IMAGE,
    INDEX_SCHEMA,
    JPEG_UNDECODABLE,
    KIND,
    SCHEMA_VERSION,
    image_cache_id,
    image_file,
    image_params,
    index_file,
    model_extra,
    normalise_sigmas,
    text_cache_id,
)
from pipeline.embed.frames import FrameDataset, load_shard, shard_rows
from pipeline.embed.gather import gather_image_cache, source_cache
from pipeline.embed.loader import FrameRing, frame_batches
from pipeline.embed.text import embed_statements
from pipeline.prepare import format as fmt

if TYPE_CHECKING:
    import torch

    from pipeline.embed.work import EmbedderSetup

log = logging.getLogger(__name__)

PROGRESS_DIR = ".progress"
DEFAULT_CLIP = "ViT-B-32:openai"
DEFAULT_NOISE = (0.03, 0.08, 0.10)
DEFAULT_BATCH = 64
MAX_GPU_WORKERS = 8


@dataclass(frozen=True)
class EmbedResult:
    """What `pipeline embed` made or found: the ids, and which ones this call computed."""

    dataset_id: str
    image_id: str
    text_ids: dict[str, str]
    clip: str
    clip_untrained: bool
    computed: list[str] = field(default_factory=list)
    frames: dict[str, int] = field(default_factory=dict)

    @property
    def cache_hit(self) -> bool:
        return not self.computed


def _open_arrays(staging: Path, split: str, rows: int, dim: int, sigmas: Sequence[float]):
    """The split's output arrays as writable memory maps, created on the first visit.

    Every block is reserved here (a full disk is an OSError now), before the workers of
    work.embed_chunk write through their own maps of these files.
    """
    arrays = {}
    for sigma in (None, *sigmas):
        path = staging / image_file(split, sigma)
        path.parent.mkdir(parents=True, exist_ok=True)
        if rows == 0:
            np.save(path, np.zeros((0, dim), DTYPE))
            continue
        existing = None
        if path.is_file():
            existing = np.load(path, mmap_mode="r+")
            if existing.shape != (rows, dim) or existing.dtype != DTYPE:
                existing = None
        if existing is None:
            existing = np.lib.format.open_memmap(path, mode="w+", dtype=DTYPE, shape=(rows, dim))
        preallocate(path)
        arrays[sigma] = existing
    return arrays


def _encode_batch(clip: ClipModel, ring: FrameRing, item: dict, sigmas: Sequence[float]):
    """Embeddings [b, 1 + len(sigmas), d] of a batch in its ring slot; invalid frames stay zero."""
    import torch

    valid = torch.tensor(item["valid"], dtype=torch.bool)
    every = bool(valid.all())
    count = len(valid)
    views = [ring.clean[item["slot"], :count, None]]  # [b, v, 3, H, W]
    if sigmas:
        views.append(ring.noisy[item["slot"], :count])
    out = torch.zeros(count, 1 + len(sigmas), clip.source.model_cfg["embed_dim"])
    column = 0
    for view in views:
        pixels = view if every else view[valid]
        frames, width = pixels.shape[:2]
        if frames:
            pixels = pixels.flatten(0, 1)
            if not ring.standardised:
                pixels = clip.preprocess.normalise(pixels.to(clip.device))
            encoded = clip.encode_images(pixels).view(frames, width, -1)
            out[slice(None) if every else valid, column : column + width] = encoded.cpu()
        column += width
    return out


def _embed_shard(
    clip: ClipModel,
    shard: Path,
    arrays: dict,
    offset: int,
    sigmas: Sequence[float],
    ring: FrameRing,
    workers: int,
    advance,
    span: tuple[int, int] | None = None,
) -> dict[int, str]:
    """Embed one shard (or its rows span) into rows offset.. of the arrays.

    Returns the invalid rows (numbered within the shard) and their reasons.
    """
    import torch

    table = load_shard(shard, span)
    dataset = FrameDataset(
        fmt.image_bytes(table.column("image")),
        table.column("segment_id").to_pylist(),
        table.column("frame_index").to_pylist(),
        sigmas,
        clip.preprocess,
    )
    batches = frame_batches(dataset, ring, workers=workers)
    keys = (None, *sigmas)
    invalid: dict[int, str] = {}
    start = span[0] if span else 0
    with torch.inference_mode():
        for item in batches:
            embeddings = _encode_batch(clip, ring, item, sigmas).numpy().astype(DTYPE)
            stop = start + len(embeddings)
            for view, key in enumerate(keys):
                arrays[key][offset + start : offset + stop] = embeddings[:, view]
            for local in np.flatnonzero(~np.array(item["valid"])):
                invalid[start + int(local)] = JPEG_UNDECODABLE
            advance(stop - start)
            start = stop
    for array in arrays.values():
        array.flush()
    return invalid


def _write_index(staging: Path, dataset: Path, split: str, invalid: dict[int, str]) -> None:
    keys = fmt.read_split(dataset, split, ["segment_id", "frame_index"])
    rows = keys.num_rows
    reasons = [invalid.get(row) for row in range(rows)]
    table = pa.table(
        {
            "segment_id": keys.column("segment_id"),
            "frame_index": keys.column("frame_index"),
            "row": pa.array(range(rows), pa.int64()),
            "valid": pa.array([r is None for r in reasons]),
            "reason": pa.array(reasons, pa.string()),
        },
        schema=INDEX_SCHEMA,
    )
    path = staging / index_file(split)
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path)


def _embed_splits(
    engine: Distributor,
    setup: EmbedderSetup,
    staging: Path,
    dataset: Path,
    splits: Sequence[str],
    sigmas: Sequence[float],
    dim: int,
    batch_size: int,
) -> dict[str, dict]:
    """Embed the splits in batch-aligned row ranges, skipping those an interrupted run finished.

    Every split's ranges go to one pool of workers, so a Ray cluster starts its actors once
    and keeps them all busy, whatever the size of each split.
    """
    from pipeline.embed import work  # work imports this module for the per-range code

    progress = staging / PROGRESS_DIR
    progress.mkdir(exist_ok=True)
    plans, todo = {}, []
    for split in splits:
        shards = fmt.split_shards(dataset, split)
        sizes = [shard_rows(shard) for shard in shards]
        rows = sum(sizes)
        _open_arrays(staging, split, rows, dim, sigmas)  # the workers write their rows here
        batch = max(1, min(batch_size, rows))
        plans[split] = (rows, work.plan_chunks(split, shards, sizes, batch))
        todo += [(c, batch) for c in plans[split][1] if not (progress / c.marker).is_file()]
    total = sum(rows for rows, _ in plans.values())
    remaining = sum(chunk.rows for chunk, _ in todo)
    if remaining < total:
        log.info("embed: %d of %d frames done by an earlier run", total - remaining, total)
    started, computed = time.perf_counter(), 0
    with progress_bar("embed " + ",".join(splits), total) as bar:
        bar.update(0, completed=total - remaining)

        def done(record: dict) -> None:
            nonlocal computed
            write_json_atomic(progress / record.pop("marker"), record)
            computed += record["rows"]
            elapsed = time.perf_counter() - started
            bar.update(0, advance=record["rows"], rate=f"{computed / elapsed:.0f} frames/s")

        jobs = [(staging, chunk, sigmas, batch) for chunk, batch in todo]
        engine.map_actors(setup, work.embed_chunk, jobs, on_result=done, gpu=setup.device != "cpu")
    return {split: _finish_split(staging, dataset, split, *plan) for split, plan in plans.items()}


def _finish_split(staging: Path, dataset: Path, split: str, rows: int, chunks: list) -> dict:
    """Check every range's progress record and write the split's index (invalid frames)."""
    invalid: dict[int, str] = {}
    for chunk in chunks:
        marker = staging / PROGRESS_DIR / chunk.marker
        with reading(marker):
            record = json.loads(marker.read_text())
        if record["rows"] != chunk.rows:
            raise InputDataError(f"{chunk.shard} changed while it was being embedded; rerun")
        invalid.update({chunk.offset + int(k): v for k, v in record["invalid"].items()})
    _write_index(staging, dataset, split, invalid)
    if invalid:
        log.warning("%s: %d frames could not be decoded (valid=false)", split, len(invalid))
    return {"rows": rows, "invalid": len(invalid)}


def embed_images(
    ws: Workspace,
    dataset_id: str,
    clip: ClipModel,
    sigmas: Sequence[float] = DEFAULT_NOISE,
    *,
    batch_size: int = DEFAULT_BATCH,
    workers: int | None = None,
    distributor: DistributorSpec | None = None,
    device: str | None = None,
) -> str:
    """Compute and publish the image cache of a dataset (resuming a staged run); returns its id.

    distributor: where the row ranges run (default: here, with `clip`); a remote worker loads
    its own copy of the model on `device` (default: clip's device).
    """
    sigmas = normalise_sigmas(sigmas)
    artefact = image_cache_id(dataset_id, clip.source, sigmas)
    if ws.exists(KIND, artefact):
        return artefact
    dataset = ws.path(fmt.KIND, dataset_id)
    splits = [s for s in fmt.SPLITS if fmt.split_shards(dataset, s)]
    if not splits:
        raise InputDataError(f"dataset {dataset_id} has no shards under {fmt.DATA_DIR}/")
    with ws.publishing(
        KIND,
        artefact,
        inputs={"dataset": dataset_id},
        parameters=image_params(clip.source, sigmas),
        schema_version=SCHEMA_VERSION,
    ) as (staging, manifest):
        from pipeline.embed.work import EmbedderSetup

        setup = EmbedderSetup(clip.source, device or str(clip.device), ws.root, workers, clip)
        dim = clip.source.model_cfg["embed_dim"]
        with open_distributor(distributor or DistributorSpec(), ws.root) as engine:
            counts = _embed_splits(engine, setup, staging, dataset, splits, sigmas, dim, batch_size)
        shutil.rmtree(staging / PROGRESS_DIR, ignore_errors=True)
        manifest.extra = {
            **model_extra(clip),
            "content": IMAGE,
            "dataset": dataset_id,
            "splits": counts,
            "sigmas": list(sigmas),
        }
    return artefact


def _concept_set_ids(ws: Workspace, refs: Sequence[str] | None) -> list[str]:
    """The ids of the chosen sets; none chosen means every registered set (shipped included)."""
    if refs is None:
        concept_registry.register_base_sets(ws)
        return [m.id for m in ws.manifests(CONCEPTS_KIND)]
    return list(dict.fromkeys(concept_registry.resolve_set(ws, ref) for ref in refs))


def loader_workers(workers: int | None, device: torch.device) -> int:
    """Decoding workers: as asked, else 0 on CPU (the model uses every core), up to 8 on GPU."""
    if workers is not None:
        return workers
    return 0 if device.type == "cpu" else max(1, min(MAX_GPU_WORKERS, (os.cpu_count() or 2) - 1))


def _check_options(batch_size: int, workers: int | None) -> None:
    if batch_size < 1:
        raise UsageError(f"--batch-size {batch_size}: must be at least 1")
    if workers is not None and workers < 0:
        raise UsageError(f"--workers {workers}: must be 0 (decode in-process) or more")


def embed(
    ws: Workspace,
    *,
    dataset: str = LATEST,
    clip: str = DEFAULT_CLIP,
    clip_checkpoint: Path | None = None,
    concepts: Sequence[str] | None = None,
    noise: Sequence[float] = DEFAULT_NOISE,
    batch_size: int = DEFAULT_BATCH,
    workers: int | None = None,
    device: str = "auto",
    name: str | None = None,
    distributor: str = LOCAL,
    ray_address: str | None = None,
    ray_cpus_per_actor: float = 1.0,
) -> EmbedResult:
    """Embed a dataset's frames (clean and noisy) and concept sets; cached pieces are reused.

    A re-split whose source has the image cache gets that cache's rows gathered (gather.py).
    concepts=None embeds every registered concept set. The model is built only when something
    is missing, so a repeat with the same arguments does no model work. distributor `ray`
    embeds the row ranges on one actor per GPU (or per ray_cpus_per_actor CPUs) of a cluster.
    """
    _check_options(batch_size, workers)
    engine = DistributorSpec(
        kind=distributor, workers=None, address=ray_address, cpus_per_actor=ray_cpus_per_actor
    )
    check_spec(engine)
    if name is not None:
        check_name(name)
    sigmas = normalise_sigmas(noise)
    dataset_id = ws.resolve(fmt.KIND, dataset)
    source = resolve_clip(clip, clip_checkpoint, ws=ws)
    set_ids = _concept_set_ids(ws, concepts)
    image_id = image_cache_id(dataset_id, source, sigmas)
    text_ids = {sid: text_cache_id(sid, source.identity()) for sid in set_ids}
    missing_text = {sid: tid for sid, tid in text_ids.items() if not ws.exists(KIND, tid)}
    statements = {
        sid: concept_registry.load_statements(ws, sid, min_size=1) for sid in missing_text
    }
    computed = []
    reusable = source_cache(ws, dataset_id, source, sigmas)
    if reusable is not None and not ws.exists(KIND, image_id):
        gather_image_cache(ws, reusable, dataset_id)  # a re-split: its source's rows, no model
        computed.append(image_id)
    if missing_text or not ws.exists(KIND, image_id):
        model = load_clip(source, device=device, ws=ws)
        log.info("model %s on %s (untrained: %s)", source.name, model.device, source.untrained)
        for sid, tid in missing_text.items():
            embed_statements(ws, sid, statements[sid], model)
            computed.append(tid)
        if not ws.exists(KIND, image_id):
            embed_images(
                ws,
                dataset_id,
                model,
                sigmas,
                batch_size=batch_size,
                workers=workers,
                distributor=engine,
                device=device,
            )
            computed.append(image_id)
    else:
        log.info("cache hit: embeddings %s", image_id)
    if name:
        ws.set_alias(KIND, name, image_id)
    splits = ws.manifest(KIND, image_id).extra["splits"]
    frames = {split: splits[split]["rows"] for split in fmt.SPLITS if split in splits}
    return EmbedResult(
        dataset_id, image_id, text_ids, source.name, source.untrained, computed, frames
    )
