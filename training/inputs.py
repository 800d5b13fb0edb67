"""Resolve and check what a training run reads: dataset, image cache, concept set, text cache.

The image cache must come from the dataset, and the concept set's text embeddings from the
same CLIP model (name, architecture, weights) as the image cache; anything else is refused.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from concept_sets import registry as concept_registry
from pipeline.core.errors import InputDataError, NotFoundError
from pipeline.core.workspace import Workspace
from pipeline.embed import cache, readers
from pipeline.prepare import format as fmt

VALIDATION = "validation"
TRAIN = "train"


@dataclass(frozen=True)
class TrainInputs:
    """The ids a run was made from and the model facts it needs from their manifests."""

    dataset: str
    embeddings: str
    concepts: str
    text_embeddings: str
    clip: str
    clip_identity: dict
    clip_untrained: bool
    logit_scale: float

    def ids(self) -> dict[str, str]:
        """The input ids that enter the run id."""
        return {
            "dataset": self.dataset,
            "embeddings": self.embeddings,
            "concepts": self.concepts,
            "text_embeddings": self.text_embeddings,
        }

    def to_dict(self) -> dict:
        return asdict(self)


def _image_cache(ws: Workspace, dataset: str | None, embeddings: str | None) -> tuple[str, str]:
    """(dataset id, image cache id): either given, or the newest cache of the chosen dataset."""
    if embeddings is not None:
        image_id = readers.resolve_image_cache(ws, embeddings)
        made_from = ws.manifest(cache.KIND, image_id).inputs["dataset"]
        dataset_id = ws.resolve(fmt.KIND, dataset) if dataset is not None else made_from
        if made_from != dataset_id:
            raise InputDataError(
                f"embeddings {image_id} were made from dataset {made_from}, not {dataset_id}; "
                f"run pipeline embed --dataset {dataset_id}"
            )
        return dataset_id, image_id
    dataset_id = ws.resolve(fmt.KIND, dataset or "latest")
    caches = [
        m.id
        for m in ws.manifests(cache.KIND)
        if m.extra.get("content") == cache.IMAGE and m.inputs.get("dataset") == dataset_id
    ]
    if not caches:
        raise NotFoundError(
            f"dataset {dataset_id} has no image embeddings; "
            f"run pipeline embed --dataset {dataset_id}"
        )
    return dataset_id, caches[-1]


def _text_cache(ws: Workspace, image_id: str, concepts: str) -> tuple[str, str]:
    """(concept set id, text cache id) made with the image cache's CLIP model."""
    image = ws.manifest(cache.KIND, image_id)
    if ws.exists(cache.KIND, concepts):
        text = ws.manifest(cache.KIND, concepts)
        if text.extra.get("content") == cache.TEXT:
            _same_model(text.extra, image.extra, text.inputs["concepts"], image_id)
            return text.inputs["concepts"], text.id
    set_id = concept_registry.resolve_set(ws, concepts)
    others = [
        m
        for m in ws.manifests(cache.KIND)
        if m.extra.get("content") == cache.TEXT and m.inputs.get("concepts") == set_id
    ]
    matching = [m for m in others if m.extra["clip_identity"] == image.extra["clip_identity"]]
    if not matching and others:
        _same_model(others[-1].extra, image.extra, set_id, image_id)
    return set_id, readers.text_cache_for(ws, image_id, set_id)


def _same_model(text: dict, image: dict, set_id: str, image_id: str) -> None:
    if text["clip_identity"] != image["clip_identity"]:
        raise InputDataError(
            f"concept set {set_id} was embedded with CLIP {text['clip']} but image embeddings "
            f"{image_id} with {image['clip']}: concept scores would compare different models; "
            f"run pipeline embed --clip {image['clip']} --concepts {set_id}"
        )


def resolve_inputs(
    ws: Workspace,
    *,
    dataset: str | None = None,
    embeddings: str | None = None,
    concepts: str = "base",
) -> TrainInputs:
    """Turn the user's references into checked ids (see the module docstring)."""
    dataset_id, image_id = _image_cache(ws, dataset, embeddings)
    set_id, text_id = _text_cache(ws, image_id, concepts)
    extra = ws.manifest(cache.KIND, image_id).extra
    for split in (TRAIN, VALIDATION):
        if split not in extra["splits"] or not extra["splits"][split]["rows"]:
            raise InputDataError(
                f"dataset {dataset_id} has no {split!r} split (or it is empty); DCG needs train "
                "and validation: prepare it with a non-zero share for both, e.g. "
                "--split 0.8,0.1,0.1"
            )
    return TrainInputs(
        dataset=dataset_id,
        embeddings=image_id,
        concepts=set_id,
        text_embeddings=text_id,
        clip=extra["clip"],
        clip_identity=extra["clip_identity"],
        clip_untrained=bool(extra.get("clip_untrained", False)),
        logit_scale=float(extra["logit_scale"]),
    )


def dataset_path(ws: Workspace, inputs: TrainInputs) -> Path:
    """The prepared dataset's folder of a run's inputs."""
    return ws.path(fmt.KIND, inputs.dataset)


def split_images(ws: Workspace, inputs: TrainInputs, split: str, sigma: float | None = None):
    """A split's fp16 image embeddings as a read-only memory map, plus the valid-row mask."""
    array = readers.load_image_embeddings(ws, inputs.embeddings, split, sigma).numpy()
    valid = readers.load_index(ws, inputs.embeddings, split).column("valid").to_numpy()
    return array, np.asarray(valid, dtype=bool)


def text_embeddings(ws: Workspace, text_id: str) -> torch.Tensor:
    """A text cache's [k, d] embeddings as float32 (a copy: small)."""
    return readers.load_text_embeddings(ws, text_id).float().clone()
