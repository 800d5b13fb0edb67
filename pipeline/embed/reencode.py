"""Re-encode a prepared split through another CLIP with embed's own loader ring, noise and
preprocessing: the published entry point for P3's noisy CLIP and a --finetune-clip run's tower
(training.evaluate.reencode caches the results)."""

from __future__ import annotations

import shutil
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from pipeline.clip.models import ClipModel
from pipeline.core.distribute import LocalDistributor
from pipeline.embed.cache import image_file, normalise_sigmas
from pipeline.embed.stage import DEFAULT_BATCH, PROGRESS_DIR, _embed_splits
from pipeline.embed.work import EmbedderSetup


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
    folder/image/ as embed writes a cache; returns the clean array memory-mapped. Runs in this
    process (the caller may itself be a P3 worker), with this very model: a noisy CLIP cannot
    be reloaded from its source."""
    setup = EmbedderSetup(clip.source, str(clip.device), None, workers, clip)
    dim = clip.source.model_cfg["embed_dim"]
    engine = LocalDistributor(1)
    _embed_splits(
        engine, setup, folder, dataset, [split], normalise_sigmas(sigmas), dim, batch_size
    )
    shutil.rmtree(folder / PROGRESS_DIR, ignore_errors=True)
    return np.load(folder / image_file(split), mmap_mode="r")
