"""`pipeline concepts filter`: the clean-up applied to a registered set, as a new set."""

from __future__ import annotations

from dataclasses import dataclass

from concept_sets.cleanup import clean_statements
from concept_sets.layout import MAX_CHARS, NEAR_DUPLICATE_OVERLAP, OP_FILTER
from concept_sets.registry import PublishedSet, load_set, publish_set
from pipeline.errors import InputDataError
from pipeline.workspace import Workspace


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
    name: str | None = None,
) -> FilterResult:
    """Clean a set (length, duplicates, near-duplicates by token overlap) into a new set."""
    parent = load_set(ws, ref)
    items = [(s, {"parent_line": i}) for i, s in enumerate(parent.statements, start=1)]
    cleaned = clean_statements(items, max_chars=max_chars, overlap=overlap)
    if not cleaned.statements:
        raise InputDataError(f"filtering set {parent.id} would drop every statement")
    dropped = cleaned.dropped_records()
    published = publish_set(
        ws,
        cleaned.statements,
        operation=OP_FILTER,
        parent=parent.id,
        parameters={"max_chars": max_chars, "overlap": overlap, "similarity": "token_overlap"},
        provenance=cleaned.origins,
        details={"dropped": dropped},
        name=name,
    )
    return FilterResult(parent.id, published, dropped)
