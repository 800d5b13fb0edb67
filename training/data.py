"""Sequence data for training: one sample is one segment of cached image embeddings + signals.

The embedding array of a split is a memory map aligned row by row with the split's dataset
rows; a sample copies only its own segment's rows. Signals are float32 in `model.SIGNALS`
order with NaN where a value is missing (no lead), so losses and metrics can mask them.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from pipeline.core.errors import InputDataError
from pipeline.prepare import format as fmt
from training.model import SIGNALS

SIGNAL_COLUMNS = {
    "angle": "steering_angle_deg",
    "distance": "lead_distance_m",
    "speed": "speed_mps",
}
KEY_COLUMNS = ("segment_id", "frame_index")


@dataclass
class SplitData:
    """One split: embeddings [n, d] (memory-mapped), signals [n, 3], segment boundaries."""

    split: str
    images: np.ndarray
    signals: np.ndarray
    segment_ids: list[str]
    frame_index: np.ndarray
    starts: np.ndarray
    lengths: np.ndarray
    image_ok: np.ndarray

    def __len__(self) -> int:
        return len(self.starts)

    @property
    def rows(self) -> int:
        return len(self.signals)

    def rows_of(self, i: int) -> slice:
        """The dataset rows of segment i."""
        return slice(int(self.starts[i]), int(self.starts[i] + self.lengths[i]))

    def segment(self, i: int) -> tuple[Tensor, Tensor, Tensor]:
        """Segment i's image embeddings [T, d] (float32), signals [T, 3] and targets [T, 3].

        Targets are the signals with NaN on frames whose image could not be decoded.
        """
        rows = self.rows_of(i)
        images = torch.from_numpy(np.asarray(self.images[rows], dtype=np.float32))
        signals = torch.from_numpy(self.signals[rows])
        ok = torch.from_numpy(self.image_ok[rows])
        return images, signals, torch.where(ok[:, None], signals, float("nan"))


def segment_bounds(segment_ids: Sequence[str], frame_index: np.ndarray) -> tuple[np.ndarray, ...]:
    """Start row and length of each segment; rows must be ordered by segment then frame."""
    ids = np.asarray(segment_ids, dtype=object)
    if len(ids) == 0:
        return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
    change = np.flatnonzero(ids[1:] != ids[:-1]) + 1
    starts = np.concatenate([[0], change]).astype(np.int64)
    lengths = np.diff(np.concatenate([starts, [len(ids)]])).astype(np.int64)
    if len(set(ids[starts])) != len(starts):
        raise InputDataError("dataset rows are not grouped by segment (a segment appears twice)")
    steps = np.diff(frame_index)
    inside = np.ones(len(steps), dtype=bool)
    inside[starts[1:] - 1] = False
    if np.any(steps[inside] <= 0):
        raise InputDataError("dataset rows are not ordered by frame_index within a segment")
    return starts, lengths


def read_signals(dataset_dir: Path, split: str) -> tuple[np.ndarray, list[str], np.ndarray]:
    """A split's signals [n, 3] (NaN = missing), segment id per row and frame index per row."""
    columns = [*KEY_COLUMNS, *(SIGNAL_COLUMNS[name] for name in SIGNALS)]
    table = fmt.read_split(dataset_dir, split, columns)
    signals = np.stack(
        [
            table.column(SIGNAL_COLUMNS[name]).to_numpy(zero_copy_only=False).astype(np.float32)
            for name in SIGNALS
        ],
        axis=1,
    )
    frames = table.column("frame_index").to_numpy(zero_copy_only=False).astype(np.int64)
    return signals, table.column("segment_id").to_pylist(), frames


def load_split(
    dataset_dir: Path,
    split: str,
    images: np.ndarray,
    max_steps: int,
    image_ok: np.ndarray | None = None,
) -> SplitData:
    """Join a split's signals with its embedding array, checking row alignment and lengths."""
    signals, segment_ids, frames = read_signals(dataset_dir, split)
    image_ok = np.ones(len(signals), dtype=bool) if image_ok is None else image_ok
    if images.shape[0] != len(signals) or len(image_ok) != len(signals):
        raise InputDataError(
            f"the {split} embeddings have {images.shape[0]} rows but the dataset split has "
            f"{len(signals)}; re-run `pipeline embed` for this dataset"
        )
    starts, lengths = segment_bounds(segment_ids, frames)
    if len(starts) and lengths.max() > max_steps:
        raise InputDataError(
            f"a {split} segment has {lengths.max()} steps, more than the model's {max_steps}"
        )
    return SplitData(split, images, signals, segment_ids, frames, starts, lengths, image_ok)


def signal_stats(signals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-signal mean and std over the finite values (std 1 where it would be 0 or undefined)."""
    mean = np.zeros(signals.shape[1], dtype=np.float32)
    std = np.ones(signals.shape[1], dtype=np.float32)
    for i in range(signals.shape[1]):
        values = signals[:, i][np.isfinite(signals[:, i])]
        if len(values):
            mean[i] = values.mean()
            std[i] = values.std() if values.std() > 1e-6 else 1.0
    return mean, std


@dataclass
class Batch:
    """Padded segments: images [B, T, d], signals and targets [B, T, 3], valid [B, T].

    Signals feed the telemetry input; targets are what the loss compares (NaN = masked).
    """

    images: Tensor
    signals: Tensor
    targets: Tensor
    valid: Tensor
    indices: list[int]

    def to(self, device: torch.device) -> Batch:
        moved = (t.to(device) for t in (self.images, self.signals, self.targets, self.valid))
        return Batch(*moved, self.indices)


def collate(data: SplitData, indices: Sequence[int]) -> Batch:
    """Stack the given segments, padding to the longest."""
    items = [data.segment(i) for i in indices]
    steps = max(images.shape[0] for images, _, _ in items)
    images = torch.zeros(len(items), steps, data.images.shape[1])
    signals = torch.full((len(items), steps, len(SIGNALS)), float("nan"))
    targets = signals.clone()
    valid = torch.zeros(len(items), steps, dtype=torch.bool)
    for row, (img, sig, tgt) in enumerate(items):
        images[row, : len(img)] = img
        signals[row, : len(sig)] = sig
        targets[row, : len(tgt)] = tgt
        valid[row, : len(img)] = True
    return Batch(images, signals, targets, valid, list(indices))


def batches(
    data: SplitData, batch_size: int, order: Sequence[int] | None = None
) -> Iterator[Batch]:
    """Batches of segments in the given order (dataset order by default)."""
    order = list(range(len(data))) if order is None else list(order)
    for start in range(0, len(order), batch_size):
        yield collate(data, order[start : start + batch_size])


def epoch_order(segments: int, seed: int, epoch: int) -> list[int]:
    """The shuffled training order of one epoch: a function of seed and epoch only (resumable)."""
    generator = torch.Generator().manual_seed(seed * 100_003 + epoch)
    return torch.randperm(segments, generator=generator).tolist()
