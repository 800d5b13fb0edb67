"""DRIVE's per-batch objective: PGD on the student, then L_init plus the weighted terms.

Ci and Si are computed on the config's concept scale (the paper's cosine: g / logit_scale by
default); the student's clean and perturbed passes share one dropout mask (training.drive.
dropout), so So is 0 at eps = 0; each batch records the attack objective at its start point and
after its last step (`pgd_start`, `pgd_end`).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from training.data import Batch
from training.drive.config import COS, PERTURBED, DriveConfig
from training.drive.dropout import SharedMask
from training.drive.losses import dependability_terms, topk_overlap
from training.drive.pgd import pgd
from training.drive.views import View
from training.losses import supervised_terms
from training.model import DCGModel


def concept_divisor(model: DCGModel, config: DriveConfig) -> float:
    """What Ci and Si divide g by: the logit scale (the paper's cos g) or 1 (logit scale)."""
    return float(model.g.logit_scale) if config.concept_scale == COS else 1.0


def config_terms(
    config: DriveConfig,
    terms: tuple[str, ...],
    valid: Tensor,
    *,
    divisor: float = 1.0,
    student: tuple[Tensor, dict[str, Tensor]],
    teacher: tuple[Tensor, dict[str, Tensor]] | None = None,
    perturbed: tuple[Tensor, dict[str, Tensor]] | None = None,
) -> dict[str, Tensor]:
    """dependability_terms with the config's top-k sizes (k1, k2) and output divergence."""
    return dependability_terms(
        terms,
        divisor=divisor,
        valid=valid,
        k1=config.k1,
        k2=config.k2,
        kind=config.divergence,
        student=student,
        teacher=teacher,
        perturbed=perturbed,
    )


def attack(
    model: DCGModel,
    view: View,
    x: Tensor,
    batch: Batch,
    terms: tuple[str, ...],
    config: DriveConfig,
    generator: torch.Generator | None = None,
    trace: dict[str, float] | None = None,
) -> Tensor:
    """PGD on the student (in eval mode) maximising the sum of the perturbation terms (trace:
    the objective at the start point and after the last step)."""
    was_training = model.training
    model.eval()
    divisor = concept_divisor(model, config)
    with torch.no_grad():
        reference = model(view.embed(x, batch.valid), batch.signals, batch.valid)

    def objective(delta: Tensor) -> Tensor:
        moved = model(view.embed(x + delta, batch.valid), batch.signals, batch.valid)
        found = config_terms(
            config, terms, batch.valid, student=reference, perturbed=moved, divisor=divisor
        )
        return torch.stack(list(found.values())).sum()

    delta = pgd(
        objective,
        tuple(x.shape),
        config.pgd,
        event_dims=view.event_dims,
        generator=generator,
        keep=batch.valid,
        base=x if view.bounded else None,
        device=x.device,
        trace=trace,
    )
    model.train(was_training)
    return delta


@dataclass
class DriveLoss:
    """The loss_fn for fit: L_init terms plus the active dependability terms and diagnostics.

    With no active term (every lambda 0 or `--losses none`) it computes exactly DCG's
    supervised loss, touching no random state: DRIVE is then continued DCG training.
    """

    teacher: DCGModel
    config: DriveConfig
    view: View

    def __call__(self, model: DCGModel, batch: Batch) -> dict[str, Tensor]:
        active = self.config.active
        x = self.view.start(batch)
        mask = SharedMask(x.device)
        output = model(self.view.embed(x, batch.valid), batch.signals, batch.valid)
        terms = supervised_terms(output, model.normalise(batch.targets))
        if not active:
            return terms
        teacher = perturbed = None
        if {"ci", "co"} & set(active):
            with torch.no_grad():
                teacher = self.teacher(batch.images, batch.signals, batch.valid)
        chosen = tuple(t for t in PERTURBED if t in active)
        if chosen:
            trace: dict[str, float] = {}
            delta = attack(model, self.view, x, batch, chosen, self.config, trace=trace)
            terms.update({f"pgd_{k}": torch.tensor(v) for k, v in trace.items()})
            with mask.replay():  # the clean pass's dropout masks: So is 0 at eps = 0
                moved = self.view.embed(x + delta, batch.valid)
                perturbed = model(moved, batch.signals, batch.valid)
        terms.update(
            config_terms(
                self.config,
                active,
                batch.valid,
                divisor=concept_divisor(model, self.config),
                student=output,
                teacher=teacher,
                perturbed=perturbed,
            )
        )
        if teacher is not None:
            terms["topk_teacher"] = topk_overlap(
                teacher.concepts, output.concepts, self.config.k1, batch.valid
            )
        if perturbed is not None:
            terms["topk_pgd"] = topk_overlap(
                output.concepts, perturbed.concepts, self.config.k2, batch.valid
            )
        return terms
