"""`pipeline concepts diff`: line-level differences between two sets, word-level within lines."""

from __future__ import annotations

import difflib
from dataclasses import dataclass, field

from concept_sets.registry import load_set
from pipeline.core.workspace import Workspace


@dataclass(frozen=True)
class WordChange:
    """A run of words replaced within one line ('' for none on that side)."""

    old: str
    new: str


@dataclass(frozen=True)
class LineChange:
    """A changed, removed or added line, with 1-based line numbers on each side."""

    kind: str  # "changed", "removed" or "added"
    line_a: int | None
    line_b: int | None
    old: str | None
    new: str | None
    words: list[WordChange] = field(default_factory=list)


@dataclass(frozen=True)
class SetDiff:
    """Every difference between set a and set b."""

    a: str
    b: str
    size_a: int
    size_b: int
    changes: list[LineChange]

    def count(self, kind: str) -> int:
        return sum(change.kind == kind for change in self.changes)


def word_changes(old: str, new: str) -> list[WordChange]:
    """The word runs that differ between two lines."""
    a, b = old.split(), new.split()
    matcher = difflib.SequenceMatcher(None, a, b, autojunk=False)
    return [
        WordChange(" ".join(a[i1:i2]), " ".join(b[j1:j2]))
        for tag, i1, i2, j1, j2 in matcher.get_opcodes()
        if tag != "equal"
    ]


def line_changes(a: list[str], b: list[str]) -> list[LineChange]:
    """Line differences; replaced blocks pair up line by line, the rest are removed or added."""
    changes = []
    matcher = difflib.SequenceMatcher(None, a, b, autojunk=False)
    for tag, i1, i2, j1, j2 in matcher.get_opcodes():
        if tag == "equal":
            continue
        paired = min(i2 - i1, j2 - j1)
        for offset in range(paired):
            old, new = a[i1 + offset], b[j1 + offset]
            words = word_changes(old, new)
            changes.append(LineChange("changed", i1 + offset + 1, j1 + offset + 1, old, new, words))
        for i in range(i1 + paired, i2):
            changes.append(LineChange("removed", i + 1, None, a[i], None))
        for j in range(j1 + paired, j2):
            changes.append(LineChange("added", None, j + 1, None, b[j]))
    return changes


def diff_sets(ws: Workspace, a: str, b: str) -> SetDiff:
    """Compare two registered sets."""
    set_a, set_b = load_set(ws, a), load_set(ws, b)
    changes = line_changes(set_a.statements, set_b.statements)
    return SetDiff(set_a.id, set_b.id, len(set_a.statements), len(set_b.statements), changes)
