"""A split's captioned frames for CLIP training, decoded once at the model's input size."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from pipeline.clip.captions import CaptionSource, FrameCaptions, frame_captions
from pipeline.clip.models import ClipModel, FramePreprocess, decode_jpeg
from pipeline.core.progress import progress_bar
from pipeline.prepare import format as fmt

log = logging.getLogger(__name__)


ROW_COLUMNS = ["segment_id", "frame_index", "image", "scene"]


@dataclass
class TrainFrames:
    """One split's decoded frames (uint8 [n, 3, H, W] at the model's size) and their captions."""

    pixels: Any
    captions: FrameCaptions

    def __len__(self) -> int:
        return len(self.captions)


def _decode(images: pa.ChunkedArray, preprocess: FramePreprocess, what: str):
    """Decode a split's JPEGs once into uint8 [n, 3, H, W] at the model size, and valid flags."""
    import torch

    height, width = preprocess.size
    pixels = torch.zeros(len(images), 3, height, width, dtype=torch.uint8)
    valid = np.zeros(len(images), dtype=bool)
    with progress_bar(f"decode {what}", len(images)) as bar:
        for row, jpeg in enumerate(images.to_pylist()):
            decoded = decode_jpeg(jpeg or b"")
            frame = None if decoded is None else preprocess.resize_uint8(decoded)
            if frame is not None:
                pixels[row], valid[row] = frame, True
            bar.update(0, completed=row + 1)
    return pixels, valid


def load_frames(
    directory: Path,
    split: str,
    clip: ClipModel,
    source: CaptionSource,
    *,
    seed: int,
    frame_stride: int = 1,
) -> TrainFrames:
    """A split's captioned, decodable frames (every frame_stride-th frame of each segment)."""
    table = fmt.read_split(directory, split, ROW_COLUMNS)
    if frame_stride > 1:
        strided = table.column("frame_index").to_numpy() % frame_stride == 0
        table = table.filter(pa.array(strided))
    captions = frame_captions(table, source, seed)
    captioned = np.array(captions.has_caption(), dtype=bool)
    table = table.filter(pa.array(captioned))
    captions = captions.subset(np.flatnonzero(captioned).tolist())
    pixels, valid = _decode(table.column("image"), clip.preprocess, split)
    if not valid.all():
        log.warning("%s: %d frames could not be decoded; left out", split, int((~valid).sum()))
    rows = np.flatnonzero(valid)
    left_out = len(captioned) - len(rows)
    if left_out:
        log.info("%s: %d of %d frames have no caption or image", split, left_out, len(captioned))
    if valid.all():
        return TrainFrames(pixels, captions)
    return TrainFrames(pixels[rows], captions.subset(rows.tolist()))
