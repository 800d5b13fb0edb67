"""Reading an embedding cache back: resolve a cache, memory-map its arrays, read its row index."""

from __future__ import annotations

import math
import warnings
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from concept_sets import registry as concept_registry
from pipeline.core.errors import NotFoundError, UsageError
from pipeline.core.workspace import LATEST, Workspace, damaged, reading
from pipeline.embed.cache import (
    IMAGE,
    KIND,
    STATEMENTS_FILE,
    TEXT,
    TEXT_FILE,
    image_file,
    index_file,
    sigma_tag,
    text_cache_id,
)

if TYPE_CHECKING:
    import torch


def resolve_image_cache(ws: Workspace, ref: str = LATEST) -> str:
    """The id of an image cache from an id, prefix, name or 'latest' (newest image cache)."""
    if ref == LATEST:
        found = [m for m in ws.manifests(KIND) if m.extra.get("content") == IMAGE]
        if not found:
            raise NotFoundError(f"no image embeddings in workspace {ws.root}; run pipeline embed")
        return found[-1].id
    artefact = ws.resolve(KIND, ref)
    if ws.manifest(KIND, artefact).extra.get("content") != IMAGE:
        raise UsageError(f"embeddings {artefact} hold text embeddings, not frames")
    return artefact


def text_cache_for(ws: Workspace, image_ref: str, concepts_ref: str) -> str:
    """The id of a concept set's text cache made with the same model as an image cache."""
    manifest = ws.manifest(KIND, resolve_image_cache(ws, image_ref))
    set_id = concept_registry.resolve_set(ws, concepts_ref)
    artefact = text_cache_id(set_id, manifest.extra["clip_identity"])
    if not ws.exists(KIND, artefact):
        raise NotFoundError(
            f"concept set {set_id} has no text embeddings for model {manifest.extra['clip']}; "
            f"run pipeline embed --clip {manifest.extra['clip']} --concepts {set_id}"
        )
    return artefact


def _mmap_tensor(path: Path) -> torch.Tensor:
    """A read-only memory map of an .npy file as a tensor, without a copy (do not write to it)."""
    import torch

    with reading(path):
        array = np.load(path, mmap_mode="r")
    if array.ndim != 2:
        raise damaged(path, f"a {array.ndim}-D array, not [rows, width]")
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*not writable.*")
        return torch.from_numpy(array)


def load_image_embeddings(
    ws: Workspace, ref: str, split: str, sigma: float | None = None
) -> torch.Tensor:
    """A split's fp16 [n, d] image embeddings (clean, or at a noise sigma), memory-mapped."""
    artefact = resolve_image_cache(ws, ref)
    extra = ws.manifest(KIND, artefact).extra
    if split not in extra["splits"]:
        raise NotFoundError(f"embeddings {artefact} have no {split!r} split")
    if sigma is not None:
        match = [s for s in extra["sigmas"] if math.isclose(s, sigma, abs_tol=1e-9)]
        if not match:
            known = ", ".join(map(sigma_tag, extra["sigmas"])) or "none"
            raise NotFoundError(f"embeddings {artefact} have no noise sigma {sigma} ({known})")
        sigma = match[0]
    return _mmap_tensor(ws.path(KIND, artefact) / image_file(split, sigma))


def load_index(ws: Workspace, ref: str, split: str) -> pa.Table:
    """A split's row index (segment_id, frame_index, row, valid, reason)."""
    artefact = resolve_image_cache(ws, ref)
    path = ws.path(KIND, artefact) / index_file(split)
    if not path.is_file():
        raise NotFoundError(f"embeddings {artefact} have no {split!r} split")
    with reading(path):
        return pq.read_table(path)


def load_text_embeddings(ws: Workspace, ref: str) -> torch.Tensor:
    """A text cache's fp16 [k, d] statement embeddings, memory-mapped."""
    artefact = ws.resolve(KIND, ref)
    if ws.manifest(KIND, artefact).extra.get("content") != TEXT:
        raise UsageError(f"embeddings {artefact} hold frames, not text embeddings")
    return _mmap_tensor(ws.path(KIND, artefact) / TEXT_FILE)


def logit_scale(ws: Workspace, ref: str) -> float:
    """CLIP's logit scale for the model that made an image or text cache."""
    return float(ws.manifest(KIND, ws.resolve(KIND, ref)).extra["logit_scale"])


def read_statements(ws: Workspace, text_ref: str) -> list[str]:
    """The statements a text cache embedded, in its row order."""
    path = ws.path(KIND, text_ref) / STATEMENTS_FILE
    with reading(path):
        return path.read_text(encoding="utf-8").splitlines()
