"""`pipeline concepts generate`: a seeded template generator, or an LLM, then the clean-up.

The template generator fills every template of `data/templates.json` with every combination of
its slots, orders the combinations by a seeded permutation and keeps the first `count` that pass
the clean-up; the same templates, count and seed give the same set anywhere.
"""

from __future__ import annotations

import functools
import hashlib
import itertools
import json
import re
import string
from dataclasses import dataclass
from importlib import resources

from concept_sets.cleanup import clean_statements
from concept_sets.layout import (
    DATA_PACKAGE,
    MAX_CHARS,
    NEAR_DUPLICATE_OVERLAP,
    OP_GENERATE,
    TEMPLATES_FILE,
)
from concept_sets.llm import DEFAULT_KEY_ENV, ask_llm
from concept_sets.registry import PublishedSet, check_name, publish_set
from concept_sets.seeding import permutation
from pipeline.core.errors import InputDataError, UsageError
from pipeline.core.workspace import Workspace

DEFAULT_COUNT = 100
ARTICLE_RE = re.compile(r"\b([Aa]) (?=[aeiouAEIOU])")


@dataclass(frozen=True)
class GenerateResult:
    """The generated set, where its statements came from, and what the clean-up dropped."""

    published: PublishedSet
    generator: str
    requested: int
    dropped: list[dict]


@functools.lru_cache(maxsize=1)
def template_spec() -> tuple[dict, str]:
    """The shipped slots and templates, and the sha256 of their file."""
    data = resources.files(DATA_PACKAGE).joinpath(TEMPLATES_FILE).read_bytes()
    return json.loads(data), hashlib.sha256(data).hexdigest()


def fix_articles(text: str) -> str:
    """Turn "a" before a vowel into "an"."""
    return ARTICLE_RE.sub(r"\1n ", text)


def template_candidates(spec: dict) -> list[tuple[str, dict]]:
    """Every filled template with its origin, in a fixed order."""
    filled = []
    for index, template in enumerate(spec["templates"]):
        names = [field for _, field, _, _ in string.Formatter().parse(template) if field]
        for values in itertools.product(*(spec["slots"][name] for name in names)):
            slots = dict(zip(names, values, strict=True))
            filled.append((fix_articles(template.format(**slots)), {"template": index, **slots}))
    return filled


def check_llm_options(llm_url: str | None, llm_model: str | None) -> None:
    """--llm-url and --llm-model go together."""
    if bool(llm_url) != bool(llm_model):
        raise UsageError("give --llm-url and --llm-model together (or neither, for templates)")


def generate_set(
    ws: Workspace,
    *,
    count: int = DEFAULT_COUNT,
    seed: int = 0,
    llm_url: str | None = None,
    llm_model: str | None = None,
    llm_key_env: str = DEFAULT_KEY_ENV,
    max_chars: int = MAX_CHARS,
    overlap: float = NEAR_DUPLICATE_OVERLAP,
    name: str | None = None,
) -> GenerateResult:
    """Generate up to `count` cleaned statements and register them as a set."""
    if count < 1:
        raise UsageError(f"--count must be at least 1, not {count}")
    if name is not None:
        check_name(name)
    check_llm_options(llm_url, llm_model)
    limits = {"max_chars": max_chars, "overlap": overlap}
    if llm_url:
        reply = ask_llm(llm_url, llm_model, count=count, seed=seed, key_env=llm_key_env)
        items = [(s, {"llm_line": number}) for s, number in reply.statements]
        generator, source = "llm", reply.record
    else:
        spec, sha = template_spec()
        candidates = template_candidates(spec)
        items = [candidates[i] for i in permutation(seed, "generate", len(candidates))]
        generator, source = "templates", {"templates_sha256": sha}
    cleaned = clean_statements(items, limit=count, **limits)
    if not cleaned.statements:
        raise InputDataError(f"the {generator} generator gave no statement that passed clean-up")
    if generator == "templates" and len(cleaned.statements) < count:
        raise UsageError(
            f"the templates make only {len(cleaned.statements)} distinct statements; "
            f"ask for at most that many"
        )
    dropped = cleaned.dropped_records()
    published = publish_set(
        ws,
        cleaned.statements,
        operation=OP_GENERATE,
        parameters={"generator": generator, "count": count, "seed": seed, **limits},
        provenance=cleaned.origins,
        details={"source": source, "dropped": dropped},
        name=name,
    )
    return GenerateResult(published, generator, count, dropped)
