"""`pipeline concepts filter`: the clean-up applied to a registered set, as a new set."""

from __future__ import annotations

from dataclasses import dataclass

from concept_sets.cleanup import Similarity, clean_statements
from concept_sets.layout import MAX_CHARS, NEAR_DUPLICATE_OVERLAP, OP_FILTER
from concept_sets.registry import PublishedSet, check_name, load_set, publish_set
from pipeline.core.errors import InputDataError
from pipeline.core.workspace import Workspace


@dataclass(frozen=True)
class FilterResult:
    """The parent id, the filtered set, and each dropped statement with its reason."""

    parent: str
    published: PublishedSet
    dropped: list[dict]


def filter_set(
    ws: Workspace,
    ref: str,
    *,
    max_chars: int = MAX_CHARS,
    overlap: float = NEAR_DUPLICATE_OVERLAP,
    clip: str | None = None,
    name: str | None = None,
) -> FilterResult:
    """Clean a set (length, duplicates, near-duplicates) into a new set.

    Near-duplicates are judged by token overlap, or with `clip` by the cosine of that CLIP's
    text embeddings; `overlap` is the threshold of whichever is used.
    """
    if name is not None:
        check_name(name)
    parent = load_set(ws, ref)
    items = [(s, {"parent_line": i}) for i, s in enumerate(parent.statements, start=1)]
    similarity = clip_cosine(ws, clip, parent.statements) if clip else None
    extra = {"similarity": similarity} if similarity else {}
    cleaned = clean_statements(items, max_chars=max_chars, overlap=overlap, **extra)
    if not cleaned.statements:
        raise InputDataError(f"filtering set {parent.id} would drop every statement")
    dropped = cleaned.dropped_records()
    published = publish_set(
        ws,
        cleaned.statements,
        operation=OP_FILTER,
        parent=parent.id,
        parameters={
            "max_chars": max_chars,
            "overlap": overlap,
            "similarity": f"clip_cosine:{clip}" if clip else "token_overlap",
        },
        provenance=cleaned.origins,
        details={"dropped": dropped},
        name=name,
    )
    return FilterResult(parent.id, published, dropped)


def clip_cosine(ws: Workspace, clip: str, statements: list[str]) -> Similarity:
    """Cosine of two statements' text embeddings under a CLIP (any spec `pipeline embed` takes)."""
    import torch

    from pipeline.clip.models import load_clip

    model = load_clip(clip, ws=ws)
    cache: dict[str, torch.Tensor] = {}

    def vector(statement: str) -> torch.Tensor:
        if statement not in cache:
            with torch.inference_mode():
                cache[statement] = model.encode_texts([statement])[0]
        return cache[statement]

    with torch.inference_mode():
        cache.update(zip(statements, model.encode_texts(statements), strict=True))
    return lambda a, b: float(vector(a) @ vector(b))
