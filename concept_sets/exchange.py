"""Import statement files into the registry and export sets back to plain text."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from concept_sets.layout import OP_IMPORT
from concept_sets.reading import read_statements_file
from concept_sets.registry import PublishedSet, load_set, publish_set
from pipeline.core.workspace import Workspace


@dataclass(frozen=True)
class ImportResult:
    """The registered set and the warnings recorded while reading the file."""

    published: PublishedSet
    warnings: list[str]


@dataclass(frozen=True)
class ExportResult:
    """The exported set's id and its text (also written to `path` when one was given)."""

    id: str
    text: str
    path: Path | None


def import_set(ws: Workspace, path: Path, *, name: str | None = None) -> ImportResult:
    """Register a UTF-8 file of one statement a line as a set."""
    parsed = read_statements_file(path)
    provenance = [{"source": path.name, "line": line} for line in parsed.lines]
    published = publish_set(
        ws,
        parsed.statements,
        operation=OP_IMPORT,
        parameters={"file": path.name},
        provenance=provenance,
        details={"warnings": parsed.warnings},
        name=name,
    )
    return ImportResult(published, parsed.warnings)


def export_set(ws: Workspace, ref: str, *, output: Path | None = None) -> ExportResult:
    """A set as text, one statement a line; written to output when given."""
    concept_set = load_set(ws, ref)
    text = "\n".join(concept_set.statements) + "\n"
    if output is not None:
        output.write_text(text, encoding="utf-8")
    return ExportResult(concept_set.id, text, output)
