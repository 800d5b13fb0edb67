"""Text caches: a concept set's statements through CLIP's text tower, published as embeddings."""

from __future__ import annotations

import numpy as np

from pipeline.clip.models import ClipModel
from pipeline.core.errors import InputDataError
from pipeline.core.workspace import Workspace
from pipeline.embed.cache import (
    DTYPE,
    KIND,
    SCHEMA_VERSION,
    STATEMENTS_FILE,
    TEXT,
    TEXT_FILE,
    model_extra,
    text_cache_id,
)

TEXT_BATCH = 256


def embed_statements(
    ws: Workspace, concept_set_id: str, statements: list[str], clip: ClipModel
) -> str:
    """Compute and publish one concept set's text embeddings; returns the text cache id."""
    import torch

    if not statements:
        raise InputDataError(f"concept set {concept_set_id} has no statements; embed needs >= 1")
    artefact = text_cache_id(concept_set_id, clip.source.identity())
    if ws.exists(KIND, artefact):
        return artefact
    with torch.inference_mode():
        chunks = [
            clip.encode_texts(statements[i : i + TEXT_BATCH]).cpu()
            for i in range(0, len(statements), TEXT_BATCH)
        ]
    params = {"content": TEXT, "clip": clip.source.identity()}
    with ws.publishing(
        KIND,
        artefact,
        inputs={"concepts": concept_set_id},
        parameters=params,
        schema_version=SCHEMA_VERSION,
        wait=True,
    ) as (staging, manifest):
        np.save(staging / TEXT_FILE, torch.cat(chunks).numpy().astype(DTYPE))
        (staging / STATEMENTS_FILE).write_text("\n".join(statements) + "\n", encoding="utf-8")
        manifest.extra = {
            **model_extra(clip),
            "content": TEXT,
            "concept_set": concept_set_id,
            "statements": len(statements),
        }
    return artefact
