"""DRIVE's validation figures: the four terms under a seeded attack, and top-k overlaps.

Every epoch records them (EpochMetrics, fit's hook); the finished run's manifest keeps the
summary of the best epoch's student beside the teacher's, including overlap under the cached
image noise."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from pipeline.embed import cache
from training.data import SplitData, batches
from training.dcg import train as dcg
from training.drive.config import LOSS_NAMES, PERTURBED, DriveConfig
from training.drive.losses import topk_overlap
from training.drive.objective import attack, concept_divisor, config_terms
from training.drive.tuned_clip import reencoded
from training.drive.views import View
from training.inputs import VALIDATION
from training.loop import validation_metrics
from training.model import DCGModel

TOTAL = "val_drive_loss"


VAL_SEED_OFFSET = 7919  # the validation attack's own generator: same start every epoch


def dependability_metrics(
    model: DCGModel,
    teacher: DCGModel,
    data: SplitData,
    view: View,
    config: DriveConfig,
    *,
    seed: int,
) -> dict[str, float]:
    """All four terms and the top-k overlaps (teacher vs model on x; model on x vs x + PGD)
    over a split, frame-weighted, under an attack on Si + So with its own seeded generator."""
    was_training = model.training
    model.eval()
    generator = torch.Generator().manual_seed(seed)
    sums = dict.fromkeys((*LOSS_NAMES, "topk_teacher", "topk_pgd"), 0.0)
    frames = 0
    device = teacher.g.text.device
    for batch in batches(data, config.optim.batch_size):
        batch = batch.to(device)
        x = view.start(batch)
        delta = attack(model, view, x, batch, PERTURBED, config, generator)
        with torch.no_grad():
            clean = model(view.embed(x, batch.valid), batch.signals, batch.valid)
            moved = model(view.embed(x + delta, batch.valid), batch.signals, batch.valid)
            reference = teacher(batch.images, batch.signals, batch.valid)
        found = config_terms(
            config,
            LOSS_NAMES,
            batch.valid,
            student=clean,
            teacher=reference,
            perturbed=moved,
            divisor=concept_divisor(model, config),
        )
        found["topk_teacher"] = topk_overlap(
            reference.concepts, clean.concepts, config.k1, batch.valid
        )
        found["topk_pgd"] = topk_overlap(clean.concepts, moved.concepts, config.k2, batch.valid)
        count = int(batch.valid.sum())
        frames += count
        for name, value in found.items():
            sums[name] += float(value) * count
    model.train(was_training)
    return {name: value / max(frames, 1) for name, value in sums.items()}


@dataclass
class EpochMetrics:
    """fit's epoch_metrics hook: validation dependability and the DRIVE total.

    With --finetune-clip the validation loss and metrics (and so the model selection) are
    recomputed on the split re-encoded by the student's own, moving image tower.
    """

    teacher: DCGModel
    data: SplitData
    view: View
    config: DriveConfig
    weights: dict[str, float]

    def __call__(self, model: DCGModel, row: dict) -> dict[str, float]:
        seed = self.config.optim.seed + VAL_SEED_OFFSET
        own: dict[str, float] = {}
        if self.config.finetune_clip:
            data = reencoded(self.data, self.view, self.config.optim.batch_size)
            own = validation_metrics(model, data, self.weights, self.teacher.g.text.device)
        found = dependability_metrics(
            model, self.teacher, self.data, self.view, self.config, seed=seed
        )
        val_loss = own.get("val_loss", row["val_loss"])
        total = val_loss + sum(self.config.weight(t) * found[t] for t in self.config.active)
        return {**own, **{f"val_{k}": v for k, v in found.items()}, TOTAL: total}


@torch.no_grad()
def noise_overlap(model: DCGModel, clean: SplitData, noisy: SplitData, k: int) -> float:
    """V_k between g(x) and g(x_sigma) over the frames of a split whose image decoded."""
    keep = torch.from_numpy(clean.image_ok)
    device = model.g.text.device
    total, frames = 0.0, 0
    for start in range(0, clean.rows, 4096):
        rows = slice(start, start + 4096)
        a = model.g(torch.from_numpy(np.asarray(clean.images[rows], np.float32)).to(device))
        b = model.g(torch.from_numpy(np.asarray(noisy.images[rows], np.float32)).to(device))
        ok = keep[rows].to(device)
        count = int(ok.sum())
        total += float(topk_overlap(a, b, k, ok)) * count
        frames += count
    return total / max(frames, 1)


def dependability_summary(ws, inputs, student, teacher, val, view, config) -> dict:
    """The manifest's dependability figures: student vs teacher under attack and cached noise."""
    seed = config.optim.seed + VAL_SEED_OFFSET
    mine = dependability_metrics(student, teacher, val, view, config, seed=seed)
    theirs = dependability_metrics(teacher, teacher, val, view, config, seed=seed)
    noise = {}
    sigmas = ws.manifest(cache.KIND, inputs.embeddings).extra.get("sigmas", [])
    for sigma in sigmas:
        noisy = dcg.load_data(ws, inputs, VALIDATION, student.spec.max_steps, sigma)
        noise[f"{sigma:g}"] = {
            "student": noise_overlap(student, val, noisy, config.k2),
            "teacher": noise_overlap(teacher, val, noisy, config.k2),
        }
    return {
        "split": VALIDATION,
        "k1": config.k1,
        "k2": config.k2,
        "topk_teacher": mine["topk_teacher"],
        "pgd": {
            "space": config.pgd_space,
            "norm": config.pgd.ball,
            "eps": config.pgd_eps,
            "student": mine["topk_pgd"],
            "teacher": theirs["topk_pgd"],
        },
        "noise": noise,
        "terms": {t: mine[t] for t in LOSS_NAMES},
    }
