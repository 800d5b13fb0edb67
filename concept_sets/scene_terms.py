"""Which concept statements name which scene attribute value (for `clip check` AUROC).

The mapping is the shipped `data/scene_terms.json`: "attribute=value" -> phrases. It works on
any set, not only the shipped ones, by matching the phrases against the statements.
"""

from __future__ import annotations

import functools
import json
import re
from importlib import resources

from concept_sets.layout import DATA_PACKAGE, SCENE_TERMS_FILE


@functools.lru_cache(maxsize=1)
def scene_terms() -> dict[str, list[str]]:
    """The shipped mapping "attribute=value" -> phrases that name it."""
    text = resources.files(DATA_PACKAGE).joinpath(SCENE_TERMS_FILE).read_text(encoding="utf-8")
    return json.loads(text)["terms"]


def phrase_pattern(phrase: str) -> re.Pattern:
    """A whole-word, case-insensitive pattern (hyphens count as part of a word)."""
    return re.compile(r"(?<![\w-])" + re.escape(phrase) + r"(?![\w-])", re.I)


def statement_values(statement: str, terms: dict[str, list[str]]) -> set[str]:
    """The attribute values a statement names; within an attribute the longest phrase wins."""
    spans: dict[str, list[tuple[int, int, str]]] = {}
    for key, phrases in terms.items():
        attribute = key.split("=", 1)[0]
        for phrase in phrases:
            for match in phrase_pattern(phrase).finditer(statement):
                spans.setdefault(attribute, []).append((match.start(), match.end(), key))
    named = set()
    for found in spans.values():
        for start, end, key in found:
            inside_longer = any(
                s <= start and end <= e and (e - s) > (end - start) for s, e, _ in found
            )
            if not inside_longer:
                named.add(key)
    return named


def statements_naming(
    statements: list[str], terms: dict[str, list[str]] | None = None
) -> dict[str, list[int]]:
    """For each "attribute=value", the 0-based indices of the statements that name it."""
    terms = terms or scene_terms()
    found: dict[str, list[int]] = {key: [] for key in terms}
    for index, statement in enumerate(statements):
        for key in statement_values(statement, terms):
            found[key].append(index)
    return found
