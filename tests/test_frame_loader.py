"""The embed stage's batch ring: slots stay intact while in use, pixels, invalid frames, errors."""

from __future__ import annotations

import time

import pytest
import torch

from pipeline.clip.models import FramePreprocess
from pipeline.core.errors import UsageError
from pipeline.embed.loader import PREFETCH, allocate_ring, frame_batches, ring_slots

PREPROCESS = FramePreprocess(
    size=(8, 8),
    mean=(0.5, 0.4, 0.3),
    std=(0.2, 0.25, 0.3),
    interpolation="bicubic",
    resize_mode="squash",
)
SIGMAS = 2


def frame(i: int) -> dict:
    """Frame i: every clean pixel is i % 251, its noisy copies i / 1000 and i / 1000 + 0.5."""
    noisy = torch.stack([torch.full((3, 8, 8), i / 1000 + k / 2) for k in range(SIGMAS)])
    clean = torch.full((3, 8, 8), i % 251, dtype=torch.uint8)
    return {"clean": clean, "noisy": noisy, "valid": i % 7 != 3}


FRAMES = [frame(i) for i in range(61)]


def ring(workers: int, standardised: bool, batch_size: int = 4):
    return allocate_ring(
        slots=ring_slots(workers),
        batch_size=batch_size,
        sigmas=SIGMAS,
        preprocess=PREPROCESS,
        standardised=standardised,
    )


@pytest.mark.parametrize("workers", [0, 2])
def test_a_slot_is_not_refilled_while_the_caller_still_reads_it(workers):
    buffers = ring(workers, standardised=False)
    rows = 0
    for item in frame_batches(FRAMES, buffers, workers=workers):
        time.sleep(0.02)  # every worker runs as far ahead as the loader lets it
        count = len(item["valid"])
        expected = torch.stack([FRAMES[rows + j]["clean"] for j in range(count)])
        assert torch.equal(buffers.clean[item["slot"], :count], expected)
        noisy = torch.stack([FRAMES[rows + j]["noisy"] for j in range(count)])
        assert torch.equal(buffers.noisy[item["slot"], :count], noisy)
        assert item["valid"] == [FRAMES[rows + j]["valid"] for j in range(count)]
        rows += count
    assert rows == len(FRAMES)


def test_standardised_slots_hold_the_models_normalised_pixels():
    buffers = ring(1, standardised=True, batch_size=5)
    for batch, item in enumerate(frame_batches(FRAMES[:10], buffers, workers=1)):
        assert item["slot"] == batch % buffers.slots
        start = 5 * batch
        clean = torch.stack([f["clean"] for f in FRAMES[start : start + 5]])
        noisy = torch.stack([f["noisy"] for f in FRAMES[start : start + 5]])
        assert buffers.clean.dtype == torch.float32
        torch.testing.assert_close(buffers.clean[item["slot"]], PREPROCESS.normalise(clean))
        torch.testing.assert_close(buffers.noisy[item["slot"]], PREPROCESS.normalise(noisy))


def test_a_ring_smaller_than_the_loaders_lookahead_is_refused():
    small = allocate_ring(
        slots=PREFETCH * 2, batch_size=4, sigmas=0, preprocess=PREPROCESS, standardised=True
    )
    with pytest.raises(ValueError, match="too small"):
        frame_batches(FRAMES, small, workers=2)


def test_shared_memory_exhaustion_says_what_to_lower(monkeypatch):
    def full(self):
        raise RuntimeError("unable to write to file </torch_1>: No space left on device (28)")

    monkeypatch.setattr(torch.Tensor, "share_memory_", full)
    with pytest.raises(UsageError, match="lower --workers or --batch-size"):
        ring(2, standardised=True)
