"""Training losses as named terms, so later stages (DRIVE) can add terms to the same sum.

Targets are compared in the model's normalised units; a target that is NaN (no lead, padding,
missing CAN) is masked out, never zero-filled.
"""

from __future__ import annotations

import torch
from torch import Tensor

from training.model import SIGNALS, ModelOutput

RMSE_EPS = 1e-8


def masked_rmse(pred: Tensor, target: Tensor) -> Tensor:
    """Root mean squared error over the entries where target is finite (0 when there are none)."""
    mask = torch.isfinite(target)
    count = mask.sum()
    if count == 0:
        return pred.sum() * 0.0
    diff = torch.where(mask, pred - torch.nan_to_num(target), torch.zeros_like(pred))
    return torch.sqrt((diff**2).sum() / count + RMSE_EPS)


def supervised_terms(output: ModelOutput, targets: Tensor) -> dict[str, Tensor]:
    """RMSE of each head against its normalised target; targets [B, T, 3] in SIGNALS order."""
    return {
        name: masked_rmse(pred, targets[..., SIGNALS.index(name)])
        for name, pred in output.predictions.items()
    }


def weighted_sum(terms: dict[str, Tensor], weights: dict[str, float]) -> Tensor:
    """sum(weights[name] * term) over the weighted terms; a missing term is an error."""
    return sum(weights[name] * terms[name] for name in weights)
