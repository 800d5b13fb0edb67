"""One dropout mask for two forward passes: replay the random state of the first for the second.

DRIVE's So compares the student on x with the student on x + eps, both in training mode; with
independent dropout masks So is not 0 even at eps = 0, and it would train the heads against
dropout noise rather than the perturbation. `SharedMask` captures the random state before the
clean pass and replays it for the perturbed pass (same shapes, same ops: the same masks), then
puts the stream back where it was, so nothing after sees a repeated stream.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import torch


def _capture(device: torch.device) -> tuple[torch.Tensor, torch.Tensor | None]:
    cuda = torch.cuda.get_rng_state(device) if device.type == "cuda" else None
    return torch.get_rng_state(), cuda


def _restore(device: torch.device, state: tuple[torch.Tensor, torch.Tensor | None]) -> None:
    cpu, cuda = state
    torch.set_rng_state(cpu)
    if cuda is not None:
        torch.cuda.set_rng_state(cuda, device)


class SharedMask:
    """Made just before the clean pass; `replay()` wraps the pass that must reuse its masks."""

    def __init__(self, device: torch.device | str) -> None:
        self.device = torch.device(device)
        self.state = _capture(self.device)

    @contextmanager
    def replay(self) -> Iterator[None]:
        """Run the block from the captured state, then resume the stream from before it."""
        after = _capture(self.device)
        _restore(self.device, self.state)
        try:
            yield
        finally:
            _restore(self.device, after)
