"""Batches of decoded frames for the embed stage, through a reused ring of batch buffers.

DataLoader workers decode each batch (frames from any dataset of per-frame dicts, such as
`pipeline.embed.frames.FrameDataset`) straight into slot `b % slots` of a ring of batch buffers
allocated once (shared memory when there are workers), and the main process reads the slot in
place. The default per-batch collate instead creates a new shared-memory segment per batch,
copies into it and makes the main process fault in every page on first touch: that cost the
tiny CLIP about 15 % over a bare encode loop on a CPU. Refilling a slot is safe because the
DataLoader sends a new batch to a worker only when it hands one to the caller, so at most
`PREFETCH * workers` batches are ahead of the one in use; the ring has one slot more.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from pipeline.clip.models import FramePreprocess
from pipeline.core.errors import UsageError

if TYPE_CHECKING:
    import torch

PREFETCH = 2


@dataclass(frozen=True)
class FrameRing:
    """Reused batch buffers: clean [slots, batch, 3, H, W] and noisy [slots, batch, sigmas, ...].

    Standardised rings hold float pixels ready for the model (CPU models, normalised in the
    workers); otherwise clean is uint8 and noisy is float in [0, 1], normalised on the device.
    """

    clean: torch.Tensor
    noisy: torch.Tensor
    preprocess: FramePreprocess
    standardised: bool

    @property
    def slots(self) -> int:
        return self.clean.shape[0]

    @property
    def batch_size(self) -> int:
        return self.clean.shape[1]


def allocate_ring(
    *, slots: int, batch_size: int, sigmas: int, preprocess: FramePreprocess, standardised: bool
) -> FrameRing:
    """A ring in shared memory when more than one slot (that is, workers) will use it."""
    import torch

    size = (3, *preprocess.size)
    clean_dtype = torch.float32 if standardised else torch.uint8
    clean = torch.empty((slots, batch_size, *size), dtype=clean_dtype)
    noisy = torch.empty((slots, batch_size, sigmas, *size))
    if slots > 1:
        try:
            clean.share_memory_()
            noisy.share_memory_()
        except RuntimeError as exc:
            megabytes = (clean.nbytes + noisy.nbytes) / 2**20
            raise UsageError(
                f"could not allocate {megabytes:.0f} MiB of shared memory for the decoding "
                f"workers ({exc}); lower --workers or --batch-size, or enlarge /dev/shm"
            ) from None
    return FrameRing(clean=clean, noisy=noisy, preprocess=preprocess, standardised=standardised)


class RingBatches:
    """DataLoader items that are whole batches: batch b is decoded into ring slot b % slots.

    An item is {"slot": int, "valid": list of n bools}; the pixels are ring.clean[slot, :n] and
    ring.noisy[slot, :n]. Undecodable frames are zero and valid=false. Items hold no tensors:
    each tensor would travel back through its own shared-memory file descriptor.
    """

    def __init__(self, frames: Sequence[dict[str, Any]], ring: FrameRing):
        self.frames = frames
        self.ring = ring

    def __len__(self) -> int:
        return -(-len(self.frames) // self.ring.batch_size)

    def __getitem__(self, batch: int) -> dict[str, Any]:
        slot = batch % self.ring.slots
        start = batch * self.ring.batch_size
        rows = range(start, min(len(self.frames), start + self.ring.batch_size))
        clean = self.ring.clean[slot, : len(rows)]
        noisy = self.ring.noisy[slot, : len(rows)]
        valid = []
        for j, row in enumerate(rows):
            item = self.frames[row]
            clean[j].copy_(item["clean"])
            noisy[j].copy_(item["noisy"])
            valid.append(item["valid"])
        if self.ring.standardised:
            self.ring.preprocess.standardise_(clean, 1 / 255)
            self.ring.preprocess.standardise_(noisy, 1.0)
        return {"slot": slot, "valid": valid}


def ring_slots(workers: int) -> int:
    """One slot in use by the caller plus every batch the DataLoader may have in flight."""
    return PREFETCH * workers + 1


def frame_batches(
    frames: Sequence[dict[str, Any]], ring: FrameRing, *, workers: int
) -> torch.utils.data.DataLoader:
    """Batches of the ring's size through the ring, decoded by `workers` processes (0: here)."""
    import torch

    if ring.slots < ring_slots(workers):
        raise ValueError(f"a ring of {ring.slots} slots is too small for {workers} workers")
    return torch.utils.data.DataLoader(
        RingBatches(frames, ring),
        batch_size=None,
        num_workers=workers,
        prefetch_factor=PREFETCH if workers else None,
    )
