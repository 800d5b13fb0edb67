"""The concept-set registry in the workspace: content ids, publishing, names and loading.

A set's id is `workspace.artifact_id("concepts", {}, {"statements_sha256": S}, SCHEMA_VERSION)`
where S is the sha256 of the canonical JSON of the normalised statements in order. The id thus
depends on the content alone: the same statements give the same id on any machine, whatever
operation or parent made them. The manifest's `parameters` hold exactly that digest, so anyone
can recompute the id; `extra` holds the provenance (operation, parent, parameters, seed,
per-line provenance, the operation's details). When an operation makes content that already
exists, the existing artefact (and its first provenance) is kept.

The shipped sets are registered on first use under the names `highway` and `quick`; `base`
means the shipped highway set.
"""

from __future__ import annotations

import hashlib
import logging
from dataclasses import dataclass, field
from importlib import resources

from concept_sets.layout import (
    BASE,
    BASE_SET,
    DATA_PACKAGE,
    KIND,
    MAX_CHARS,
    OP_SHIPPED,
    RESERVED_NAMES,
    SCHEMA_VERSION,
    SHIPPED_SETS,
    STATEMENTS_FILE,
)
from concept_sets.reading import has_control_characters, parse_statements
from concept_sets.text import normalise
from pipeline.core import workspace
from pipeline.core.errors import InputDataError, UsageError
from pipeline.core.workspace import Manifest, Workspace, artifact_id, canonical_json

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class ConceptSet:
    """A registered set: its id, statements in order, manifest and the names pointing at it."""

    id: str
    statements: list[str]
    manifest: Manifest
    names: list[str] = field(default_factory=list)

    @property
    def operation(self) -> str:
        return self.manifest.extra.get("operation", "")

    @property
    def parent(self) -> str | None:
        return self.manifest.extra.get("parent")


@dataclass(frozen=True)
class PublishedSet:
    """The outcome of publishing: the id, the size, and whether the set was there already."""

    id: str
    size: int
    cache_hit: bool


def statements_sha256(statements: list[str]) -> str:
    """sha256 of the canonical JSON of the statement list."""
    return hashlib.sha256(canonical_json(list(statements)).encode()).hexdigest()


def set_id(statements: list[str]) -> str:
    """The content id of a statement list (normalise first; see the module docstring)."""
    params = {"statements_sha256": statements_sha256(statements)}
    return artifact_id(KIND, {}, params, SCHEMA_VERSION)


def validate_statements(statements: list[str], *, max_chars: int = MAX_CHARS) -> None:
    """Refuse a list that breaks a set's invariants (every producer must satisfy them)."""
    if not statements:
        raise InputDataError("a concept set needs at least one statement")
    seen: dict[str, int] = {}
    for number, statement in enumerate(statements, start=1):
        if statement != normalise(statement) or not statement:
            raise InputDataError(f"statement {number} is blank or not normalised: {statement!r}")
        if has_control_characters(statement):
            raise InputDataError(f"statement {number} holds a control character")
        if len(statement) > max_chars:
            raise InputDataError(f"statement {number} is over the {max_chars}-character limit")
        key = statement.casefold()
        if key in seen:
            raise InputDataError(f"statement {number} repeats statement {seen[key]}")
        seen[key] = number


def check_name(name: str) -> None:
    """Refuse names that cannot be aliases or that the shipped sets own."""
    workspace.check_name(name)
    if name in RESERVED_NAMES:
        raise UsageError(f"the name {name!r} belongs to a shipped set; choose another")


def publish_set(
    ws: Workspace,
    statements: list[str],
    *,
    operation: str,
    parent: str | None = None,
    parameters: dict | None = None,
    provenance: list[dict] | None = None,
    details: dict | None = None,
    name: str | None = None,
) -> PublishedSet:
    """Register statements as a set (a no-op when the content exists) and optionally name it."""
    if name is not None:
        check_name(name)
    validate_statements(statements)
    if provenance is not None and len(provenance) != len(statements):
        raise ValueError("provenance needs one entry per statement")
    sha = statements_sha256(statements)
    artefact = set_id(statements)
    cache_hit = ws.exists(KIND, artefact)
    if not cache_hit:
        params = {"statements_sha256": sha}
        with ws.publishing(
            KIND, artefact, inputs={}, parameters=params, schema_version=SCHEMA_VERSION, wait=True
        ) as (staging, manifest):
            (staging / STATEMENTS_FILE).write_text("\n".join(statements) + "\n", encoding="utf-8")
            manifest.extra = {
                "operation": operation,
                "parent": parent,
                "parameters": parameters or {},
                "count": len(statements),
                "provenance": provenance or [],
                **(details or {}),
            }
    if name is not None:
        ws.set_alias(KIND, name, artefact)
    log.debug("concept set %s (%d statements, cache hit: %s)", artefact, len(statements), cache_hit)
    return PublishedSet(artefact, len(statements), cache_hit)


def register_base_sets(ws: Workspace) -> dict[str, str]:
    """Register the shipped sets under their names; returns name -> id."""
    ids = {}
    for set_name, filename in SHIPPED_SETS.items():
        data = resources.files(DATA_PACKAGE).joinpath(filename).read_bytes()
        parsed = parse_statements(data, f"shipped set {filename}")
        artefact = set_id(parsed.statements)
        if ws.exists(KIND, artefact) and ws.aliases().get(KIND, {}).get(set_name) == artefact:
            ids[set_name] = artefact
            continue
        provenance = [{"source": filename, "line": line} for line in parsed.lines]
        published = publish_set(
            ws,
            parsed.statements,
            operation=OP_SHIPPED,
            parameters={"file": filename},
            provenance=provenance,
            details={"warnings": parsed.warnings},
        )
        ws.set_alias(KIND, set_name, published.id)
        ids[set_name] = published.id
    return ids


def resolve_set(ws: Workspace, ref: str = BASE) -> str:
    """The id for an id, id prefix, name, 'latest', or 'base' (the shipped highway set)."""
    if ref in RESERVED_NAMES:
        return register_base_sets(ws)[BASE_SET if ref == BASE else ref]
    return ws.resolve(KIND, ref)


def names_of(ws: Workspace, artefact: str) -> list[str]:
    """Every name that points at an id."""
    table = ws.aliases().get(KIND, {})
    return sorted(name for name, target in table.items() if target == artefact)


def load_set(ws: Workspace, ref: str = BASE) -> ConceptSet:
    """Load a set, refusing one whose statements file no longer matches its id."""
    artefact = resolve_set(ws, ref)
    manifest = ws.manifest(KIND, artefact)
    path = ws.path(KIND, artefact) / STATEMENTS_FILE
    statements = path.read_text(encoding="utf-8").splitlines()
    if statements_sha256(statements) != manifest.parameters.get("statements_sha256"):
        raise InputDataError(
            f"{path} was edited after it was registered, so it no longer matches id {artefact}; "
            "register the edited file with `pipeline concepts import` instead"
        )
    return ConceptSet(artefact, statements, manifest, names_of(ws, artefact))


def load_statements(ws: Workspace, ref: str = BASE, *, min_size: int = 1) -> list[str]:
    """The statements of a set, in order; refuse a set smaller than min_size (e.g. a top-k)."""
    concept_set = load_set(ws, ref)
    if len(concept_set.statements) < min_size:
        raise UsageError(
            f"concept set {concept_set.id} has {len(concept_set.statements)} statements, fewer "
            f"than the {min_size} needed; use a larger set or a smaller top-k"
        )
    return concept_set.statements


def list_sets(ws: Workspace) -> list[ConceptSet]:
    """Every registered set, oldest first (the shipped sets are registered first)."""
    register_base_sets(ws)
    return [load_set(ws, manifest.id) for manifest in ws.manifests(KIND)]


def find_derived(ws: Workspace, derivation: str) -> str | None:
    """The id of a set made earlier by the same derivation key, if it is still there."""
    for manifest in reversed(ws.manifests(KIND)):
        if manifest.extra.get("derivation") == derivation:
            return manifest.id
    return None
