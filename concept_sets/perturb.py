"""Seeded WordNet synonym perturbation of a concept set (the DRIVE study's P2).

For a rate r and a set of k statements, exactly round(r * k) statements (Python's round) get one
content word replaced by a same-part-of-speech WordNet synonym (see `synonyms`). The seed fixes
one draw order over the statements; they are tried in that order, and one with no replaceable
word is passed over for the next, so the count stays exact. Each statement's word and synonym
come from a generator seeded by (seed, line), so a smaller rate changes a subset of the
statements a larger rate changes (barring a synonym skipped because it would repeat another
statement), and the result is the same on any machine with the same WordNet (see `seeding`).
The template "a photo of", stop words, numbers and parts of hyphenated or apostrophised words
are never replaced, and a synonym must keep its article ("a"/"an") right.
"""

from __future__ import annotations

import logging
import math
import re
from collections.abc import Sequence
from dataclasses import asdict, dataclass

from concept_sets.layout import BASE, KIND, MAX_CHARS, OP_PERTURB, SCHEMA_VERSION
from concept_sets.registry import find_derived, load_set, publish_set
from concept_sets.seeding import permutation, pick, seeded
from concept_sets.synonyms import Synonym, SynonymFinder
from concept_sets.text import template_end
from concept_sets.wordnet import data_digest, load_wordnet, locate_wordnet
from pipeline.core.errors import InputDataError, UsageError
from pipeline.core.workspace import Workspace, artifact_id, check_name

log = logging.getLogger(__name__)

# Bumped when the same inputs would give different statements.
ALGORITHM = 1
DEFAULT_RATE = 0.1
WORD_RE = re.compile(r"[A-Za-z]+")
JOINERS = frozenset("-'’_0123456789")
ARTICLES = frozenset({"a", "an"})
VOWELS = frozenset("aeiou")


@dataclass(frozen=True)
class Change:
    """One replaced word: 1-based line, the words, part of speech and the listing synset."""

    line: int
    old: str
    new: str
    pos: str
    synset: str
    before: str
    after: str


@dataclass(frozen=True)
class Perturbation:
    """The perturbed statements, the changes, and the 1-based lines passed over."""

    statements: list[str]
    changes: list[Change]
    passed_over: list[int]


@dataclass(frozen=True)
class PerturbResult:
    """One perturbed set as the command reports it."""

    rate: float
    seed: int
    parent: str
    id: str
    changed: int
    size: int
    cache_hit: bool
    name: str | None


def replacement_count(rate: float, k: int) -> int:
    """round(rate * k), refusing a rate outside (0, 1) or one that changes nothing."""
    if not (isinstance(rate, int | float) and math.isfinite(rate) and 0 < rate < 1):
        raise UsageError(f"rate {rate} is outside (0, 1); use e.g. 0.05, 0.1 or 0.15")
    count = round(rate * k)
    if count == 0:
        raise UsageError(
            f"rate {rate} of {k} statements rounds to 0 changes; use a rate above {0.5 / k:.4f}"
        )
    return count


def replaceable_words(statement: str) -> list[re.Match]:
    """Whole letter words after the template that are not parts of compounds."""
    start = template_end(statement)
    words = []
    for match in WORD_RE.finditer(statement, start):
        before = statement[match.start() - 1] if match.start() > 0 else " "
        after = statement[match.end()] if match.end() < len(statement) else " "
        if before not in JOINERS and after not in JOINERS:
            words.append(match)
    return words


def article_fits(statement: str, start: int, form: str) -> bool:
    """False when form would follow "a" but start with a vowel, or follow "an" but not."""
    previous = statement[:start].split()[-1:]
    if previous and previous[0].lower() in ARTICLES:
        return (previous[0].lower() == "an") == (form[0].lower() in VOWELS)
    return True


def options(
    statement: str, finder: SynonymFinder, taken: set[str]
) -> list[tuple[re.Match, list[Synonym]]]:
    """Each replaceable word with the synonyms that keep the statement valid.

    A synonym is kept when its article still fits, it repeats no statement and it stays within
    the length limit.
    """
    found = []
    for match in replaceable_words(statement):
        keep = []
        for synonym in finder.synonyms(match.group()):
            after = statement[: match.start()] + synonym.form + statement[match.end() :]
            fits = article_fits(statement, match.start(), synonym.form)
            if fits and after.casefold() not in taken and len(after) <= MAX_CHARS:
                keep.append(synonym)
        if keep:
            found.append((match, keep))
    return found


def perturb_statements(
    statements: Sequence[str], *, rate: float, seed: int, finder: SynonymFinder
) -> Perturbation:
    """Replace one word in exactly round(rate * k) statements (see the module docstring)."""
    count = replacement_count(rate, len(statements))
    result = list(statements)
    taken = {s.casefold() for s in statements}
    changes: list[Change] = []
    passed_over: list[int] = []
    for index in permutation(seed, "order", len(statements)):
        if len(changes) == count:
            break
        found = options(statements[index], finder, taken)
        if not found:
            passed_over.append(index + 1)
            continue
        rng = seeded(seed, "line", index)
        match, synonyms = found[pick(rng, len(found))]
        synonym = synonyms[pick(rng, len(synonyms))]
        before = statements[index]
        after = before[: match.start()] + synonym.form + before[match.end() :]
        taken.add(after.casefold())
        result[index] = after
        changes.append(
            Change(
                index + 1, match.group(), synonym.form, synonym.pos, synonym.synset, before, after
            )
        )
    if len(changes) < count:
        raise InputDataError(
            f"only {len(changes)} of {len(statements)} statements have a word WordNet can "
            f"replace, and rate {rate} needs {count}; use a lower rate or a larger set"
        )
    changes.sort(key=lambda c: c.line)
    return Perturbation(result, changes, passed_over)


def chosen_rates(rate: float | None, rates: Sequence[float] | None) -> list[float]:
    """The rates to make: --rate, --rates, or the default 0.1."""
    if rate is not None and rates:
        raise UsageError("give --rate or --rates, not both")
    chosen = list(rates) if rates else [DEFAULT_RATE if rate is None else rate]
    repeated = sorted({r for r in chosen if chosen.count(r) > 1})
    if repeated:
        raise UsageError(f"rate {repeated[0]} is given more than once")
    return chosen


def alias_for(name: str | None, rate: float, several: bool) -> str | None:
    """The name for one rate's set: the name itself, or name-<rate> when there are several."""
    if name is None:
        return None
    return f"{name}-{rate:g}" if several else name


def perturb_sets(
    ws: Workspace,
    *,
    source: str = BASE,
    rate: float | None = None,
    rates: Sequence[float] | None = None,
    seed: int = 0,
    name: str | None = None,
) -> list[PerturbResult]:
    """Make one perturbed set per rate from source (default: the shipped highway set)."""
    chosen = chosen_rates(rate, rates)
    if name is not None:
        check_name(name)
    parent = load_set(ws, source)
    k = len(parent.statements)
    for r in chosen:
        replacement_count(r, k)
    wordnet_source = locate_wordnet()
    digest = data_digest(wordnet_source)
    wordnet = finder = None
    results = []
    for r in chosen:
        alias = alias_for(name, r, len(chosen) > 1)
        params = {"rate": r, "seed": seed, "count": round(r * k), "algorithm": ALGORITHM}
        derivation = artifact_id(
            f"{KIND}-derivation",
            {"parent": parent.id},
            {"operation": OP_PERTURB, **params, "wordnet": digest},
            SCHEMA_VERSION,
        )
        existing = find_derived(ws, derivation)
        if existing is not None:
            if alias is not None:
                ws.set_alias(KIND, alias, existing)
            results.append(
                PerturbResult(r, seed, parent.id, existing, params["count"], k, True, alias)
            )
            continue
        if finder is None:
            wordnet = load_wordnet(wordnet_source)
            finder = SynonymFinder(wordnet)
        made = perturb_statements(parent.statements, rate=r, seed=seed, finder=finder)
        published = _publish_perturbed(ws, parent, made, params, derivation, wordnet, alias)
        log.debug("perturbed %s at rate %g (seed %d): %s", parent.id, r, seed, published)
        changed = len({c.line for c in made.changes})
        results.append(PerturbResult(r, seed, parent.id, published, changed, k, False, alias))
    return results


def _publish_perturbed(ws, parent, made, params: dict, derivation: str, wordnet, alias) -> str:
    """Publish one perturbed set with its per-line provenance and changes; returns its id."""
    changed = {c.line for c in made.changes}
    k = len(parent.statements)
    return publish_set(
        ws,
        made.statements,
        operation=OP_PERTURB,
        parent=parent.id,
        parameters=params,
        provenance=[{"parent_line": i, "changed": i in changed} for i in range(1, k + 1)],
        details={
            "changes": [asdict(c) for c in made.changes],
            "passed_over": made.passed_over,
            "wordnet": wordnet.describe(),
            "derivation": derivation,
        },
        name=alias,
    ).id
