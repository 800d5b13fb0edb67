"""A `--finetune-clip` run's own CLIP: the run's image tower, and the split re-encoded with it.

Such a run's g reads CLIP embeddings made by its fine-tuned tower, not the cached ones, so its
evaluation (clean, P1, P3, PGD) and its model selection on validation go through the pixel
path with that tower. The re-encoded split (clean frames and every P1 sigma, embed's loader
ring and noise) is a `noisy_clip` artefact keyed by the run and checkpoint epoch.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np
import torch

from pipeline import embed
from pipeline.clip_models import ClipModel
from pipeline.workspace import Workspace
from training.checkpoints import tower_state
from training.data import SplitData, batches
from training.drive_views import PixelView, load_view_clip
from training.inputs import TrainInputs
from training.p3 import encoded_split


def tuned_clip(
    ws: Workspace, inputs: TrainInputs, payload: dict[str, Any], device: str
) -> ClipModel | None:
    """The run's CLIP with its fine-tuned image tower loaded, or None for a run without one."""
    state = tower_state(payload)
    if not state:
        return None
    clip = load_view_clip(inputs, ws, device, train_tower=False)
    clip.model.visual.load_state_dict(state)
    return clip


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
        sigma: np.load(folder / embed.image_file(split, sigma), mmap_mode="r")
        for sigma in (None, *sigmas)
    }


@torch.no_grad()
def reencoded(data: SplitData, view: PixelView, batch_size: int) -> SplitData:
    """The split with its image embeddings recomputed by the view's CLIP (validation of a
    --finetune-clip run, whose tower moves every epoch)."""
    images = np.zeros(data.images.shape, np.float32)
    for batch in batches(data, batch_size):
        encoded = view.embed(view.start(batch), batch.valid).cpu().numpy()
        for row, index in enumerate(batch.indices):
            images[data.rows_of(index)] = encoded[row, : int(data.lengths[index])]
    return replace(data, images=images)
