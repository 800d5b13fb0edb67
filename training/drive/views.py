"""Where DRIVE's perturbation lives: on the cached image embedding, or on the frame pixels.

A view turns a batch into its clean point x (`start`) and any point near it into image
embeddings (`embed`); PGD perturbs x. The embedding view's x is the cached, L2-normalised CLIP
embedding itself. The pixel view's x is the decoded frames on the [0, 1] scale, and `embed`
runs them through the CLIP image encoder the cache was made with (slow on CPU: meant for GPU).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol

import pyarrow as pa
import torch
from torch import Tensor, nn

from pipeline.clip.models import ClipModel, load_clip
from pipeline.clip.source import resolve_clip
from pipeline.core.errors import InputDataError
from pipeline.core.workspace import Workspace
from pipeline.embed import cache
from pipeline.prepare import format as fmt
from training.data import Batch, SplitData
from training.inputs import TrainInputs, dataset_path


class View(Protocol):
    """What DRIVE and its attack need from a perturbation space."""

    event_dims: int  # trailing dims of x that make one frame's point of the ball
    bounded: bool  # x + delta must stay in [0, 1] (pixels)

    def start(self, batch: Batch) -> Tensor: ...

    def embed(self, x: Tensor, valid: Tensor) -> Tensor: ...


class EmbeddingView:
    """x is the cached image embedding [B, T, d]; a perturbation is added to it directly."""

    event_dims = 1
    bounded = False

    def start(self, batch: Batch) -> Tensor:
        return batch.images

    def embed(self, x: Tensor, valid: Tensor) -> Tensor:
        return x


@dataclass
class PixelView:
    """x is the batch's decoded frames [B, T, 3, H, W] in [0, 1]; embed runs CLIP on them."""

    clip: ClipModel
    data: SplitData
    frames: pa.Array
    event_dims = 3
    bounded = True

    def start(self, batch: Batch) -> Tensor:
        """Decode the batch's frames as the image cache did (torchvision), padding as zeros."""
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", category=DeprecationWarning, module="torchvision")
            from torchvision.io import ImageReadMode, decode_jpeg

            return self._decode(batch, decode_jpeg, ImageReadMode.RGB)

    def _decode(self, batch: Batch, decode_jpeg, mode) -> Tensor:
        height, width = self.clip.preprocess.size
        steps = batch.valid.shape[1]
        pixels = torch.zeros(len(batch.indices), steps, 3, height, width)
        for row, index in enumerate(batch.indices):
            rows = self.data.rows_of(index)
            for step, frame in enumerate(range(rows.start, rows.stop)):
                if not self.data.image_ok[frame]:
                    continue
                data = torch.frombuffer(self.frames[frame].as_buffer(), dtype=torch.uint8)
                rgb = decode_jpeg(data, mode=mode).float() / 255
                pixels[row, step] = self.clip.preprocess.resize(rgb)
        return pixels.to(batch.images.device)

    def embed(self, x: Tensor, valid: Tensor) -> Tensor:
        out = x.new_zeros(*valid.shape, self.clip.source.model_cfg["embed_dim"])
        out[valid] = self.clip.encode_images(self.clip.preprocess.normalise(x[valid]))
        return out


def load_view_clip(inputs: TrainInputs, ws: Workspace, device: str, train_tower: bool):
    """The CLIP model the run's image cache was made with, checked by identity; frozen unless
    train_tower (then only its image tower trains)."""
    detail = ws.manifest(cache.KIND, inputs.embeddings).extra.get("clip_detail") or {}
    checkpoint = detail.get("checkpoint")
    source = resolve_clip(inputs.clip, None if checkpoint is None else Path(checkpoint), ws=ws)
    if source.identity() != inputs.clip_identity:
        raise InputDataError(
            f"CLIP {inputs.clip} now resolves to other weights than the ones that made "
            f"embeddings {inputs.embeddings}; pixel-space PGD needs the same model"
        )
    clip = load_clip(source, device=device, ws=ws)
    for name, p in clip.model.named_parameters():
        p.requires_grad_(train_tower and name.startswith("visual."))
    return clip


def pixel_view(ws: Workspace, inputs: TrainInputs, data: SplitData, clip: ClipModel) -> PixelView:
    """A pixel view over one split: its JPEG column (in memory) and the CLIP model."""
    table = fmt.read_split(dataset_path(ws, inputs), data.split, ["image"])
    return PixelView(clip, data, table.column("image").combine_chunks())


def image_tower(clip: ClipModel) -> nn.Module:
    """The part of CLIP that --finetune-clip trains."""
    return clip.model.visual
