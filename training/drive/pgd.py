"""Projected gradient ascent on a per-frame perturbation inside an eps-ball.

A perturbation has shape [B, T, *event] (event: the embedding width, or 3 x H x W pixels);
each frame's slice is one point of the ball, L2 (radius eps over the slice) or L-infinity
(eps per coordinate). A step moves along the normalised gradient (L2) or its sign (L-inf), by
alpha, then projects back onto the ball, and with pixel bounds also back into [0, 1].

Start: `random` (uniform in the ball; the default) or `zero`. The DRIVE objectives Si and So
are 0 with zero gradient at eps = 0, so a zero start never moves: it exists for objectives
whose gradient at 0 is informative.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import Tensor

from training.drive.config import PGDConfig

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
) -> Tensor:
    """A perturbation of `shape` that increases objective(delta) (a scalar), detached.

    keep [B, T]: frames that may be perturbed (padding stays 0). base: the clean pixels, so
    base + delta stays in [0, 1].
    """
    norm = config.ball
    if config.init == "random":
        delta = random_start(shape, config.eps, norm, event_dims, generator).to(device)
    else:
        delta = torch.zeros(shape, device=device)
    mask = None if keep is None else keep.view(*keep.shape, *([1] * event_dims)).to(delta.dtype)

    def constrain(d: Tensor) -> Tensor:
        d = project(d, config.eps, norm, event_dims)
        if base is not None:
            d = (base + d).clamp(0.0, 1.0) - base
        return d if mask is None else d * mask

    delta = constrain(delta)
    for _ in range(config.steps):
        delta.requires_grad_(True)
        (grad,) = torch.autograd.grad(objective(delta), delta)
        with torch.no_grad():
            delta = constrain(delta + config.alpha * ascent_direction(grad, norm, event_dims))
    return delta.detach()
