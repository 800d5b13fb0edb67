"""One dataset shard's frames by row, decoded and with their seeded noisy copies (embed's input)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TYPE_CHECKING, Any

import pyarrow as pa
import pyarrow.parquet as pq

from pipeline.clip.models import FramePreprocess, decode_jpeg
from pipeline.core.errors import InputDataError
from pipeline.core.workspace import reading
from pipeline.embed.cache import noise_seed
from pipeline.prepare import format as fmt

if TYPE_CHECKING:
    from pathlib import Path

    import torch

SHARD_COLUMNS = ("segment_id", "frame_index", "image")


class FrameDataset:
    """One shard's frames by row: the decoded frame (uint8 CHW RGB) and its noisy copies.

    Batched by `pipeline.embed.loader`, whose workers run this decoding and noise.
    """

    def __init__(
        self,
        images: pa.Array,
        segment_ids: list[str],
        frame_indices: list[int],
        sigmas: Sequence[float],
        preprocess: FramePreprocess,
    ):
        self.images = images
        self.segment_ids = segment_ids
        self.frame_indices = frame_indices
        self.sigmas = tuple(sigmas)
        self.preprocess = preprocess

    def __len__(self) -> int:
        return len(self.segment_ids)

    def __getitem__(self, i: int) -> dict[str, Any]:
        import torch

        height, width = self.preprocess.size
        chw = decode_jpeg(self.images[i].as_buffer())
        if chw is None:
            return {
                "clean": torch.zeros(3, height, width, dtype=torch.uint8),
                "noisy": torch.zeros(len(self.sigmas), 3, height, width),
                "valid": False,
            }
        clean = self.preprocess.resize_uint8(chw)
        return {"clean": clean, "noisy": self.noisy(chw, i), "valid": True}

    def noisy(self, chw: torch.Tensor, i: int) -> torch.Tensor:
        """The frame with each sigma's seeded Gaussian noise, clamped, at the model's size."""
        import torch

        height, width = self.preprocess.size
        if not self.sigmas:
            return torch.zeros(0, 3, height, width)
        pixels = chw.float() / 255
        out = []
        for sigma in self.sigmas:
            generator = torch.Generator().manual_seed(
                noise_seed(sigma, self.segment_ids[i], self.frame_indices[i])
            )
            noise = torch.randn(pixels.shape, generator=generator)
            out.append(self.preprocess.resize(noise.mul_(sigma).add_(pixels).clamp_(0.0, 1.0)))
        return torch.stack(out)


def load_shard(path: Path, span: tuple[int, int] | None = None) -> pa.Table:
    """A shard's embedding columns, all rows or rows [start, stop) (reading only their groups)."""
    with reading(path):
        missing = sorted(set(SHARD_COLUMNS) - set(pq.read_schema(path).names))
        if missing:
            raise InputDataError(f"{path}: not a dataset shard (no {', '.join(missing)} column)")
        fmt.check_shard(path, pq.ParquetFile(path))
        if span is None:
            return pq.read_table(path, columns=list(SHARD_COLUMNS))
        return fmt.read_rows(pq.ParquetFile(path), *span, columns=list(SHARD_COLUMNS))


def shard_rows(path: Path) -> int:
    """Rows in a dataset shard (from its footer)."""
    with reading(path):
        return pq.ParquetFile(path).metadata.num_rows
