"""Projected gradient ascent on a perturbation inside an eps-ball, in one of three step forms.

A perturbation has shape [B, T, *event] (event: the embedding width, or 3 x H x W pixels);
each frame's slice is one point of the ball, L2 (radius eps over the slice) or L-infinity
(eps per coordinate). Step forms (`--pgd-step`):

- `paper`: the paper's eps_p = proj(eps_{p-1} + alpha * mean over the batch of the raw
  gradient): ONE perturbation [*event] shared by every frame of the batch, moved by the raw
  (unnormalised) gradient of the objective, which is a mean over the frames.
- `sign` (Madry's L-inf step): each frame's own perturbation moves by alpha * sign(gradient).
- `l2`: each frame's own perturbation moves by alpha along its L2-normalised gradient.

Without --pgd-step the ball picks the form (l2: `l2`, linf: `sign`). After each step the
perturbation is projected back onto the ball, and with pixel bounds also back into [0, 1].
`trace` receives the objective at the start point and after the last step.

Start: `random` (uniform in the ball; the default) or `zero`. The DRIVE objectives Si and So
are 0 with zero gradient at eps = 0, so a zero start never moves: it exists for objectives
whose gradient at 0 is informative.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor

from training.drive.config import PAPER, PGDConfig

GRAD_EPS = 1e-12


def frame_norms(delta: Tensor, event_dims: int, norm: str) -> Tensor:
    """Each frame's L2 or L-inf norm, shaped to broadcast against delta."""
    flat = delta.flatten(-event_dims)
    values = flat.norm(dim=-1) if norm == "l2" else flat.abs().amax(dim=-1)
    return values.view(*values.shape, *([1] * event_dims))


def project(delta: Tensor, eps: float, norm: str, event_dims: int) -> Tensor:
    """The nearest point of each frame's eps-ball (L2: rescale; L-inf: clamp)."""
    if norm == "linf":
        return delta.clamp(-eps, eps)
    scale = (eps / frame_norms(delta, event_dims, "l2").clamp_min(GRAD_EPS)).clamp(max=1.0)
    return delta * scale


def random_start(
    shape: tuple[int, ...],
    eps: float,
    norm: str,
    event_dims: int,
    generator: torch.Generator | None,
) -> Tensor:
    """A point drawn uniformly from each frame's eps-ball."""
    if norm == "linf":
        return (torch.rand(shape, generator=generator) * 2 - 1) * eps
    direction = torch.randn(shape, generator=generator)
    direction = direction / frame_norms(direction, event_dims, "l2").clamp_min(GRAD_EPS)
    size = math.prod(shape[-event_dims:])
    radius = torch.rand(shape[:-event_dims], generator=generator) ** (1.0 / size)
    return direction * eps * radius.view(*radius.shape, *([1] * event_dims))


def ascent_direction(grad: Tensor, norm: str, event_dims: int) -> Tensor:
    """The steepest-ascent unit step for the ball's norm: normalised gradient or its sign."""
    if norm == "linf":
        return grad.sign()
    return grad / frame_norms(grad, event_dims, "l2").clamp_min(GRAD_EPS)


def pgd(
    objective: Callable[[Tensor], Tensor],
    shape: tuple[int, ...],
    config: PGDConfig,
    *,
    event_dims: int,
    generator: torch.Generator | None = None,
    keep: Tensor | None = None,
    base: Tensor | None = None,
    device: torch.device | str = "cpu",
    trace: dict[str, float] | None = None,
) -> Tensor:
    """A perturbation of `shape` that increases objective(delta) (a scalar), detached.

    keep [B, T]: frames that may be perturbed (padding stays 0). base: the clean pixels, so
    base + delta stays in [0, 1]. trace: filled with the objective at the start and the end.
    """
    norm, shared = config.ball, config.form == PAPER
    point = (*([1] * (len(shape) - event_dims)), *shape[-event_dims:]) if shared else shape
    if config.init == "random":
        delta = random_start(point, config.eps, norm, event_dims, generator).to(device)
    else:
        delta = torch.zeros(point, device=device)
    mask = None if keep is None else keep.view(*keep.shape, *([1] * event_dims)).to(delta.dtype)

    def frames(d: Tensor) -> Tensor:
        """The per-frame perturbation: broadcast when shared, inside [0, 1], padding at 0."""
        d = d.expand(shape) if shared else d
        if base is not None:
            d = (base + d).clamp(0.0, 1.0) - base
        return d if mask is None else d * mask

    def constrain(d: Tensor) -> Tensor:
        """Onto the ball; a per-frame perturbation also into [0, 1] with padding at 0."""
        d = project(d, config.eps, norm, event_dims)
        return d if shared else frames(d)

    delta = constrain(delta)
    for number in range(config.steps):
        delta.requires_grad_(True)
        value = objective(frames(delta))
        if trace is not None and number == 0:
            trace["start"] = float(value.detach())
        (grad,) = torch.autograd.grad(value, delta)
        with torch.no_grad():
            step = grad if shared else ascent_direction(grad, norm, event_dims)
            delta = constrain(delta + config.alpha * step)
    delta = frames(delta.detach())
    if trace is not None:
        with torch.no_grad():
            trace["end"] = float(objective(delta))
        trace.setdefault("start", trace["end"])
    return delta
