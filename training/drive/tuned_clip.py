"""A `--finetune-clip` run's own CLIP: its fine-tuned image tower, and a split re-encoded by it.

Such a run's g reads CLIP embeddings made by its fine-tuned tower, not the cached ones, so its
evaluation (clean, P1, P3, PGD; training.evaluate.reencode caches the split) and its model
selection on validation go through the pixel path with that tower.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Any

import numpy as np
import torch

from pipeline.clip.models import ClipModel
from pipeline.core.workspace import Workspace
from training.checkpoints import tower_state
from training.data import SplitData, batches
from training.drive.views import PixelView, load_view_clip
from training.inputs import TrainInputs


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
