"""Statement text: normalisation, word tokens, stop words and token overlap.

Shared by the reader, the clean-up, the perturbation and the scene-term matcher, so that every
part of the package agrees on what a word and a content word are.
"""

from __future__ import annotations

import functools
import re
import unicodedata
from importlib import resources

from concept_sets.layout import DATA_PACKAGE, NUMBER_WORDS_FILE, STOP_WORDS_FILE, TEMPLATE

# Whole words made of letters, digits and inner hyphens ("two-lane", "stop-and-go").
TOKEN_RE = re.compile(r"[a-z0-9]+(?:-[a-z0-9]+)*")
TEMPLATE_RE = re.compile(r"^\s*" + r"\s+".join(map(re.escape, TEMPLATE.split())) + r"\b", re.I)


def word_list(filename: str) -> frozenset[str]:
    """A whitespace-separated word list shipped in the package's data folder."""
    return frozenset(resources.files(DATA_PACKAGE).joinpath(filename).read_text().split())


STOP_WORDS = word_list(STOP_WORDS_FILE)
NUMBER_WORDS = word_list(NUMBER_WORDS_FILE)
# Negations count as content (they flip meaning) but are never replaced by a synonym.
NEGATIONS = frozenset({"no", "not", "nor", "never", "without"})
# Words a perturbation never touches.
PROTECTED_WORDS = STOP_WORDS | NUMBER_WORDS | NEGATIONS


def normalise(statement: str) -> str:
    """NFC Unicode with whitespace collapsed and trimmed: the form a set's id is computed on."""
    return " ".join(unicodedata.normalize("NFC", statement).split())


def template_end(statement: str) -> int:
    """Character offset just past a leading "a photo of" template, or 0 when there is none."""
    match = TEMPLATE_RE.match(statement)
    return match.end() if match else 0


@functools.lru_cache(maxsize=8192)
def content_tokens(statement: str) -> frozenset[str]:
    """Lower-cased tokens after the template, without stop words: what a statement is about."""
    body = statement[template_end(statement) :].lower()
    return frozenset(t for t in TOKEN_RE.findall(body) if t not in STOP_WORDS)


def token_overlap(a: str, b: str) -> float:
    """Jaccard overlap of two statements' content tokens (1.0 for the same content)."""
    ta, tb = content_tokens(a), content_tokens(b)
    if not ta and not tb:
        return 1.0
    return len(ta & tb) / len(ta | tb)
