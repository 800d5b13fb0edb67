"""Re-encode a prepared split through another CLIP with embed's own loader ring, noise and
preprocessing: the published entry point for P3's noisy CLIP and a --finetune-clip run's tower
(training.evaluate.reencode caches the results)."""

from __future__ import annotations

import shutil
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from pipeline.clip.models import ClipModel
from pipeline.embed.cache import image_file, normalise_sigmas
from pipeline.embed.stage import DEFAULT_BATCH, PROGRESS_DIR, _embed_split, loader_workers


def encode_split(
    clip: ClipModel,
    folder: Path,
    dataset: Path,
    split: str,
    *,
    batch_size: int = DEFAULT_BATCH,
    workers: int | None = None,
    sigmas: Sequence[float] = (),
) -> np.ndarray:
    """One split's frames (and their P1-noisy copies) through `clip`, written under
    folder/image/ as embed writes a cache; returns the clean array memory-mapped."""
    workers = loader_workers(workers, clip.device)
    _embed_split(clip, folder, dataset, split, normalise_sigmas(sigmas), batch_size, workers)
    shutil.rmtree(folder / PROGRESS_DIR, ignore_errors=True)
    return np.load(folder / image_file(split), mmap_mode="r")
