"""DRIVE's dependability terms: Ci, Si (top-k concept surrogates) and Co, So (output divergences).

Concept vectors are [B, T, k] (g or g~ of a frame), predictions are the heads' normalised
outputs {target: [B, T]}; `valid` [B, T] marks real (not padded) frames, and every term is a
mean over the valid frames.

- Ci = topk_l1(g(x), g~(x), k1), Si = topk_l1(g~(x), g~(x + eps), k2): per frame, the paper's
  surrogate for 1 - V_k (which is not differentiable), (||a_Sa - b_Sa||_1 + ||a_Sb - b_Sb||_1)
  / 2k with S_a, S_b the two vectors' top-k index sets, each set summed on its own (a concept
  in both sets counts twice). The index sets are chosen without gradient; the gradient flows
  through the selected values of both vectors. The caller chooses the scale: the paper's
  g(x) = cos(image, statement) (`cos`, the default: concepts / logit_scale) or DCG's
  bottleneck input 100 x cos (`logit`).
- Co = divergence(f~(g~(x)), f(g(x))), So = divergence(f~(g~(x)), f~(g~(x + eps))), with
  `l1` (mean absolute difference, the default) or `mse`, averaged over the heads.
"""

from __future__ import annotations

import torch
from torch import Tensor


def topk_mask(scores: Tensor, k: int) -> Tensor:
    """Boolean [..., concepts]: True at each row's k highest scores."""
    index = scores.detach().topk(k, dim=-1).indices
    return torch.zeros_like(scores, dtype=torch.bool).scatter_(-1, index, True)


def masked_mean(values: Tensor, valid: Tensor) -> Tensor:
    """Mean of per-frame values [B, T] over the valid frames (0 when there are none)."""
    count = valid.sum()
    if count == 0:
        return values.sum() * 0.0
    return torch.where(valid, values, torch.zeros_like(values)).sum() / count


def topk_l1(a: Tensor, b: Tensor, k: int, valid: Tensor) -> Tensor:
    """(sum over T_k(a) + sum over T_k(b)) of |a_i - b_i|, over 2k, averaged over valid frames."""
    gap = (a - b).abs()
    zero = torch.zeros_like(gap)
    own = torch.where(topk_mask(a, k), gap, zero).sum(-1)
    other = torch.where(topk_mask(b, k), gap, zero).sum(-1)
    return masked_mean((own + other) / (2 * k), valid)


def divergence(a: dict[str, Tensor], b: dict[str, Tensor], valid: Tensor, kind: str) -> Tensor:
    """Mean over heads of the per-frame L1 or squared difference, over the valid frames."""
    terms = []
    for name, pred in a.items():
        diff = pred - b[name]
        terms.append(masked_mean(diff.abs() if kind == "l1" else diff**2, valid))
    return torch.stack(terms).mean()


@torch.no_grad()
def topk_overlap(a: Tensor, b: Tensor, k: int, valid: Tensor) -> Tensor:
    """V_k = |T_k(a) & T_k(b)| / k averaged over the valid frames (a 0-d tensor)."""
    shared = (topk_mask(a, k) & topk_mask(b, k)).sum(-1).float() / k
    return masked_mean(shared, valid)


def dependability_terms(
    losses: tuple[str, ...],
    *,
    valid: Tensor,
    k1: int,
    k2: int,
    kind: str,
    student: tuple[Tensor, dict[str, Tensor]],
    teacher: tuple[Tensor, dict[str, Tensor]] | None = None,
    perturbed: tuple[Tensor, dict[str, Tensor]] | None = None,
    divisor: float = 1.0,
) -> dict[str, Tensor]:
    """The chosen terms from (concepts, predictions) of the student on x, the teacher on x and
    the student on x + eps (teacher needed for ci/co, perturbed for si/so); Ci and Si see the
    concept vectors divided by `divisor` (the logit scale for the paper's cosine scale)."""
    concepts, predictions = student
    concepts = concepts / divisor
    terms: dict[str, Tensor] = {}
    if "ci" in losses:
        terms["ci"] = topk_l1(teacher[0] / divisor, concepts, k1, valid)
    if "si" in losses:
        terms["si"] = topk_l1(concepts, perturbed[0] / divisor, k2, valid)
    if "co" in losses:
        terms["co"] = divergence(predictions, teacher[1], valid, kind)
    if "so" in losses:
        terms["so"] = divergence(predictions, perturbed[1], valid, kind)
    return terms
