"""DRIVE's per-batch objective: PGD on the student, then L_init plus the weighted terms."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from training.data import Batch
from training.drive.config import PERTURBED, DriveConfig
from training.drive.losses import dependability_terms, topk_overlap
from training.drive.pgd import pgd
from training.drive.views import View
from training.losses import supervised_terms
from training.model import DCGModel


def config_terms(
    config: DriveConfig,
    terms: tuple[str, ...],
    valid: Tensor,
    *,
    student: tuple[Tensor, dict[str, Tensor]],
    teacher: tuple[Tensor, dict[str, Tensor]] | None = None,
    perturbed: tuple[Tensor, dict[str, Tensor]] | None = None,
) -> dict[str, Tensor]:
    """dependability_terms with the config's top-k sizes (k1, k2) and output divergence."""
    return dependability_terms(
        terms,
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
) -> Tensor:
    """PGD on the student (in eval mode) maximising the sum of the perturbation terms."""
    was_training = model.training
    model.eval()
    with torch.no_grad():
        reference = model(view.embed(x, batch.valid), batch.signals, batch.valid)

    def objective(delta: Tensor) -> Tensor:
        moved = model(view.embed(x + delta, batch.valid), batch.signals, batch.valid)
        found = config_terms(config, terms, batch.valid, student=reference, perturbed=moved)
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
            delta = attack(model, self.view, x, batch, chosen, self.config)
            moved = self.view.embed(x + delta, batch.valid)
            perturbed = model(moved, batch.signals, batch.valid)
        terms.update(
            config_terms(
                self.config,
                active,
                batch.valid,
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
