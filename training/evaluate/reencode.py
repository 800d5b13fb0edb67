"""Splits re-encoded through another CLIP: P3's noisy CLIP, a --finetune-clip run's own tower.

Each is a workspace artefact of kind `noisy_clip` keyed by (dataset, split) and what made the
CLIP (its identity plus the noise draw or the tuned run), encoded with embed's DataLoader ring,
noise and preprocessing, so DCG and DRIVE runs that share a CLIP share the result.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.clip.models import ClipModel
from pipeline.core.workspace import Workspace, artifact_id
from pipeline.embed import cache
from pipeline.embed.reencode import encode_split
from training.inputs import TrainInputs, dataset_path

KIND = "noisy_clip"
SCHEMA_VERSION = 1


def encoded_split(
    ws: Workspace,
    inputs: TrainInputs,
    clip: ClipModel,
    split: str,
    params: dict,
    *,
    sigmas: tuple[float, ...] = (),
) -> Path:
    """The folder of a `noisy_clip` artefact: the split (and P1 sigmas) through this CLIP,
    keyed by the dataset, split and `params`; encoded on the first call only."""
    key = {"dataset": inputs.dataset, "split": split}
    artefact = artifact_id(KIND, key, params, SCHEMA_VERSION)
    if not ws.exists(KIND, artefact):
        with ws.publishing(
            KIND, artefact, inputs=key, parameters=params, schema_version=SCHEMA_VERSION, wait=True
        ) as (staging, manifest):
            if not ws.exists(KIND, artefact):  # else another run encoded it while this one waited
                encode_split(clip, staging, dataset_path(ws, inputs), split, sigmas=sigmas)
                manifest.extra = {"content": cache.IMAGE, "split": split, **params}
    return ws.path(KIND, artefact)


def tuned_split(
    ws: Workspace,
    inputs: TrainInputs,
    clip: ClipModel,
    *,
    tag: str,
    split: str,
    sigmas: tuple[float, ...],
) -> dict[float | None, np.ndarray]:
    """The split's frames (None) and P1-noisy frames (each sigma) through the tuned tower."""
    params = {"clip": clip.source.identity(), "tuned": tag, "sigmas": list(sigmas)}
    folder = encoded_split(ws, inputs, clip, split, params, sigmas=sigmas)
    return {
        sigma: np.load(folder / cache.image_file(split, sigma), mmap_mode="r")
        for sigma in (None, *sigmas)
    }
