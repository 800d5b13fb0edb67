"""The embedding cache's contract: its kind, file layout, index schema, noise spec and content ids.

Image caches and text caches are both workspace kind "embeddings" (`extra.content` tells them
apart); the layout is described in pipeline/embed/stage.py. Every stage that reads or writes a
cache takes its names and ids from here.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Sequence
from typing import TYPE_CHECKING

import numpy as np
import pyarrow as pa

from pipeline.core.errors import UsageError
from pipeline.core.workspace import artifact_id

if TYPE_CHECKING:
    from pipeline.clip.models import ClipModel
    from pipeline.clip.source import ClipSource


SCHEMA_VERSION = 1


KIND = "embeddings"


IMAGE = "image"


TEXT = "text"


IMAGE_DIR = "image"


INDEX_DIR = "index"


TEXT_FILE = "text.npy"


STATEMENTS_FILE = "statements.txt"


DTYPE = np.float16


NOISE_SEED = 0


NOISE_SPACE = "decoded frame pixels in [0, 1], before resize; clamped"


INDEX_SCHEMA = pa.schema(
    [
        pa.field("segment_id", pa.string()),
        pa.field("frame_index", pa.int32()),
        pa.field("row", pa.int64()),
        pa.field("valid", pa.bool_()),
        pa.field("reason", pa.string()),
    ]
)


JPEG_UNDECODABLE = "jpeg_undecodable"


def sigma_tag(sigma: float) -> str:
    """How a sigma appears in file names: 0.03 -> '0.03', 0.1 -> '0.1'."""
    return f"{sigma:g}"


def image_file(split: str, sigma: float | None = None) -> str:
    """Path of a split's image array inside an image cache (clean, or with noise sigma)."""
    suffix = "" if sigma is None else f"-noise{sigma_tag(sigma)}"
    return f"{IMAGE_DIR}/{split}{suffix}.npy"


def index_file(split: str) -> str:
    """Path of a split's row index inside an image cache."""
    return f"{INDEX_DIR}/{split}.parquet"


def parse_sigmas(text: str) -> tuple[float, ...]:
    """Parse `--noise` ('0.03,0.08' or 'none'): distinct sigmas in (0, 1], ascending."""
    if text.strip().lower() in ("", "none"):
        return ()
    try:
        sigmas = [float(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise UsageError(f"--noise {text!r}: give comma-separated sigmas, e.g. 0.03,0.08") from None
    return normalise_sigmas(sigmas)


def normalise_sigmas(sigmas: Sequence[float]) -> tuple[float, ...]:
    """Distinct, rounded, ascending sigmas; each must lie in (0, 1] on the [0, 1] pixel scale."""
    bad = [s for s in sigmas if not (math.isfinite(s) and 0 < s <= 1)]
    if bad:
        raise UsageError(f"noise sigma {bad[0]} is outside (0, 1] (the pixel scale is [0, 1])")
    return tuple(sorted({round(float(s), 6) for s in sigmas}))


def noise_seed(sigma: float, segment_id: str, frame_index: int) -> int:
    """The noise seed of one frame at one sigma: independent of batches and workers."""
    text = f"{NOISE_SEED}|{sigma_tag(sigma)}|{segment_id}|{frame_index}"
    return int.from_bytes(hashlib.sha256(text.encode()).digest()[:8], "little") >> 1


def image_cache_id(dataset_id: str, source: ClipSource, sigmas: Sequence[float]) -> str:
    """Content id of the image cache of a dataset under a model, preprocessing and noise."""
    return artifact_id(KIND, {"dataset": dataset_id}, image_params(source, sigmas), SCHEMA_VERSION)


def image_params(source: ClipSource, sigmas: Sequence[float]) -> dict:
    """An image cache's id parameters: model identity, preprocessing and the noise spec."""
    noise = {"sigmas": list(sigmas), "seed": NOISE_SEED, "space": NOISE_SPACE}
    return {
        "content": IMAGE,
        "clip": source.identity(),
        "preprocess": source.preprocess,
        "noise": noise,
    }


def text_cache_id(concept_set_id: str, clip_identity: dict) -> str:
    """Content id of a concept set's text embeddings under a model (see ClipSource.identity)."""
    params = {"content": TEXT, "clip": clip_identity}
    return artifact_id(KIND, {"concepts": concept_set_id}, params, SCHEMA_VERSION)


def model_extra(clip: ClipModel) -> dict:
    """What every cache's manifest records about the model that made it (`extra`)."""
    return {
        "clip": clip.source.name,
        "clip_identity": clip.source.identity(),
        "clip_untrained": clip.untrained,
        "clip_detail": clip.source.detail,
        "logit_scale": clip.logit_scale,
        "dim": clip.source.model_cfg["embed_dim"],
    }
