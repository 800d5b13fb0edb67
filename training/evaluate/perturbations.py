"""The evaluation's perturbations: level checks, P2's perturbed sets, P3's parameter noise, PGD.

- P1 (image noise) reads the cached noisy image embeddings; nothing to compute here.
- P2 (concept-set synonyms) swaps in the text embeddings of a synonym perturbation of the
  run's concept set, found by its `parent` and `rate` in the concept registry.
- P3 adds N(0, sigma^2) to every trained parameter (buffers such as the concept text
  embeddings, CLIP's logit scale and the signal statistics are not trained and stay put), one
  seeded draw at a time, each parameter's noise seeded by its name; with scope `model` CLIP's
  towers are perturbed too and the inputs re-encoded (training.evaluate.p3).
- PGD attacks the evaluated model in embedding space with DRIVE's own attack
  (training.drive.objective.attack over training.drive.pgd): it maximises Si + So, the change
  of the top-k concepts and of the outputs between x and x + delta, within an L2 ball of radius
  eps around each frame's L2-normalised embedding, from a random start (Si and So have no
  gradient at 0).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import replace

import numpy as np
import torch

from concept_sets.layout import KIND as CONCEPTS_KIND
from concept_sets.layout import OP_PERTURB
from pipeline.core.errors import NotFoundError
from pipeline.core.workspace import Workspace
from training.data import SplitData, batches
from training.drive.config import PERTURBED, DriveConfig
from training.drive.objective import attack
from training.drive.views import EmbeddingView
from training.evaluate.p3 import draw_seed, noisy_copy
from training.model import DCGModel

EMBEDDING = "embedding"
# The training attack's settings an evaluation attack keeps (eps and norm: embedding space only).
PGD_FIELDS = ("pgd_steps", "pgd_alpha", "pgd_init", "divergence", "concept_scale")
# The ones kept only from an embedding-space training attack.
EMBEDDING_FIELDS = ("pgd_eps", "pgd_norm", "pgd_step")


def perturbed_sets(ws: Workspace, base: str, rates: Sequence[float]) -> dict[float, str]:
    """For each rate, the newest synonym perturbation of concept set `base` at that rate."""
    found: dict[float, str] = {}
    for manifest in ws.manifests(CONCEPTS_KIND):
        extra = manifest.extra
        if extra.get("operation") != OP_PERTURB or extra.get("parent") != base:
            continue
        rate = extra.get("parameters", {}).get("rate")
        for wanted in rates:
            if rate is not None and math.isclose(rate, wanted, abs_tol=1e-9):
                found[wanted] = manifest.id
    missing = [r for r in rates if r not in found]
    if missing:
        listed = ",".join(f"{r:g}" for r in missing)
        raise NotFoundError(
            f"concept set {base} has no synonym perturbation at rate {listed}; run pipeline "
            f"concepts perturb --from {base} --rates {listed}, then pipeline embed, or pass "
            "--p2 none"
        )
    return found


def with_parameter_noise(model: DCGModel, sigma: float, seed: int, draw: int) -> DCGModel:
    """A copy of the model with N(0, sigma^2) added to every parameter (P3), seeded per draw
    and per parameter name (training.evaluate.p3)."""
    return noisy_copy(model, sigma, draw_seed(seed, sigma, draw))


def attack_config(saved: dict, eps: float | None, k: int) -> DriveConfig:
    """The PGD a run is attacked with: its own training attack's steps, step size, start,
    divergence and concept scale (DCG: DRIVE's defaults), in embedding space, at eps (default:
    the run's eps, norm and step form when it trained in embedding space, else 0.08 with
    per-frame L2 steps), with Si's top-k size k."""
    drive = saved.get("drive") or {}
    chosen = {name: drive[name] for name in PGD_FIELDS if name in drive}
    if drive.get("pgd_space", EMBEDDING) == EMBEDDING:
        chosen.update({name: drive[name] for name in EMBEDDING_FIELDS if name in drive})
    if eps is not None:
        chosen["pgd_eps"] = eps
    # embedding space with per-frame steps unless the run's own embedding-space attack says else
    base = replace(DriveConfig(), pgd_space=EMBEDDING, pgd_step=None)
    return replace(base, **chosen, pgd_space=EMBEDDING, k1=k, k2=k).validate()


def adversarial_images(
    model: DCGModel, data: SplitData, config: DriveConfig, *, seed: int, batch_size: int
) -> np.ndarray:
    """The split's embeddings plus DRIVE's PGD perturbation against `model` ([n, d] float32)."""
    device = model.g.text.device
    adversarial = np.array(data.images, dtype=np.float32)
    generator = torch.Generator().manual_seed(seed)
    for batch in batches(data, batch_size):
        moved = batch.to(device)
        view = EmbeddingView()
        delta = attack(model, view, moved.images, moved, PERTURBED, config, generator)
        for row, index in enumerate(batch.indices):
            steps = int(data.lengths[index])
            adversarial[data.rows_of(index)] += delta[row, :steps].cpu().numpy()
    return adversarial
