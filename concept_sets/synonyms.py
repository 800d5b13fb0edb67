"""Same-part-of-speech WordNet synonyms for one word, keeping plural and case.

A word's part of speech comes from WordNet's own index: of the parts of speech in which the word
(for nouns, its singular) is a lemma, the most frequent by WordNet's tagged-sense counts, ties
going to noun, verb, adjective, adverb in that order; synonyms come from that part of speech
only. Nouns may be plural (the synonym is made plural too, and checked by reading it back);
verbs, adjectives and adverbs must be in their base form, since only plural is reproduced. A
synonym is a single lower-case word of a synset that holds the word, differs from it, and is
not a stop word, number or negation.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from concept_sets.text import PROTECTED_WORDS
from concept_sets.wordnet import WordNet

POS_ORDER = ("n", "v", "a", "r")  # noun, verb, adjective (with satellites), adverb
SINGLE_WORD = re.compile(r"[a-z]{2,}")
PLURAL_SUFFIXES = ("s", "x", "z", "ch", "sh")


@dataclass(frozen=True)
class Synonym:
    """A replacement form for a word, its part of speech and the synset that lists it."""

    form: str
    pos: str
    synset: str


def apply_case(original: str, form: str) -> str:
    """Give form the case pattern of original (lower, Capitalised or UPPER)."""
    if len(original) > 1 and original.isupper():
        return form.upper()
    if original[0].isupper():
        return form[0].upper() + form[1:]
    return form


class SynonymFinder:
    """Looks up synonyms in one WordNet, caching per word."""

    def __init__(self, wordnet: WordNet) -> None:
        self.reader = wordnet.reader
        self.cache: dict[str, list[Synonym]] = {}
        self.irregular_plurals = self.read_irregular_plurals()

    def read_irregular_plurals(self) -> dict[str, str]:
        """Singular -> plural from WordNet's noun exception list."""
        plurals: dict[str, str] = {}
        with self.reader.open("noun.exc") as fh:
            for line in fh:
                plural, *singulars = line.split()
                for singular in singulars:
                    plurals.setdefault(singular, plural)
        return plurals

    def synonyms(self, word: str) -> list[Synonym]:
        """Synonyms of a word (any case) in its first part of speech that has some."""
        key = word.lower()
        if key not in self.cache:
            self.cache[key] = self.lookup(key)
        return [Synonym(apply_case(word, s.form), s.pos, s.synset) for s in self.cache[key]]

    def lookup(self, word: str) -> list[Synonym]:
        if word in PROTECTED_WORDS or not SINGLE_WORD.fullmatch(word):
            return []
        readings = []
        for pos in POS_ORDER:
            base = self.reader.morphy(word, pos) if pos == "n" else word
            synsets = self.lemma_synsets(base, pos) if base else []
            if synsets:
                count = sum(
                    lemma.count() for s in synsets for lemma in s.lemmas() if lemma.name() == base
                )
                readings.append((-count, POS_ORDER.index(pos), pos, base, synsets))
        if not readings:
            return []
        _, _, pos, base, synsets = min(readings)
        return self.candidates(word, base, pos, synsets)

    def lemma_synsets(self, base: str, pos: str) -> list:
        """Synsets of this part of speech in which base itself is a lemma."""
        synsets = self.reader.synsets(base, pos)
        return [s for s in synsets if any(lemma.name() == base for lemma in s.lemmas())]

    def candidates(self, word: str, base: str, pos: str, synsets: list) -> list[Synonym]:
        """Distinct synonym forms in WordNet's order, plural where the word is plural."""
        plural = pos == "n" and base != word
        found: dict[str, Synonym] = {}
        for synset in synsets:
            for lemma in synset.lemmas():
                name = lemma.name()
                if name == base or not SINGLE_WORD.fullmatch(name) or name in PROTECTED_WORDS:
                    continue
                form = self.pluralise(name) if plural else name
                if form and form != word and form not in found:
                    found[form] = Synonym(form, pos, synset.name())
        return list(found.values())

    def pluralise(self, noun: str) -> str | None:
        """The plural of a noun, or None when WordNet would not read it back as that noun."""
        if noun in self.irregular_plurals:
            plural = self.irregular_plurals[noun]
        elif noun.endswith(PLURAL_SUFFIXES):
            plural = noun + "es"
        elif noun.endswith("y") and noun[-2:-1] not in "aeiou":
            plural = noun[:-1] + "ies"
        else:
            plural = noun + "s"
        return plural if self.reader.morphy(plural, "n") == noun else None
