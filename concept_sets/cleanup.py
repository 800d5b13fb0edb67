"""Label-free-CBM style clean-up shared by `generate` and `filter`.

In order: normalise whitespace, drop blanks, drop statements over the length limit, drop exact
duplicates (case-insensitive), drop near-duplicates of a statement already kept. Every drop is
recorded with its reason, so a clean-up never changes a set silently. Near-duplicates are judged
by a similarity function of two statements, token overlap by default; a caller with text
embeddings can pass a cosine instead.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass, field

from concept_sets.layout import MAX_CHARS, NEAR_DUPLICATE_OVERLAP
from concept_sets.text import normalise, token_overlap
from pipeline.core.errors import UsageError

Similarity = Callable[[str, str], float]


@dataclass(frozen=True)
class Dropped:
    """One statement the clean-up removed, where it came from, and why."""

    statement: str
    origin: dict
    reason: str


@dataclass
class Cleaned:
    """Kept statements with their origins, in order, and the drops with reasons."""

    statements: list[str] = field(default_factory=list)
    origins: list[dict] = field(default_factory=list)
    dropped: list[Dropped] = field(default_factory=list)

    def dropped_records(self) -> list[dict]:
        """The drops as manifest-ready dicts."""
        return [{"statement": d.statement, "reason": d.reason, **d.origin} for d in self.dropped]


def check_limits(max_chars: int, overlap: float) -> None:
    """Refuse clean-up limits that make no sense."""
    if max_chars < 1:
        raise UsageError(f"--max-chars must be at least 1, not {max_chars}")
    if not 0 < overlap <= 1:
        raise UsageError(f"--overlap must be in (0, 1], not {overlap}")


def clean_statements(
    items: Iterable[tuple[str, dict]],
    *,
    max_chars: int = MAX_CHARS,
    overlap: float = NEAR_DUPLICATE_OVERLAP,
    similarity: Similarity = token_overlap,
    limit: int | None = None,
) -> Cleaned:
    """Clean (statement, origin) pairs in order; stop once `limit` statements are kept."""
    check_limits(max_chars, overlap)
    result = Cleaned()
    seen: dict[str, int] = {}
    for raw, origin in items:
        if limit is not None and len(result.statements) >= limit:
            break
        statement = normalise(raw)
        reason = None
        if not statement:
            reason = "blank"
        elif len(statement) > max_chars:
            reason = f"over the length limit ({len(statement)} > {max_chars} characters)"
        elif statement.casefold() in seen:
            reason = f"duplicate of kept statement {seen[statement.casefold()]}"
        else:
            reason = near_duplicate_reason(statement, result.statements, overlap, similarity)
        if reason:
            result.dropped.append(Dropped(statement or raw, origin, reason))
            continue
        result.statements.append(statement)
        result.origins.append(origin)
        seen[statement.casefold()] = len(result.statements)
    return result


def near_duplicate_reason(
    statement: str, kept: list[str], overlap: float, similarity: Similarity
) -> str | None:
    """Why statement is a near-duplicate of a kept one (1-based), or None."""
    for number, other in enumerate(kept, start=1):
        score = similarity(statement, other)
        if score >= overlap:
            return f"near-duplicate of kept statement {number} (overlap {score:.2f})"
    return None
