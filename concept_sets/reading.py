"""Reading statement files: strict UTF-8, one statement a line, bad input named by line.

Blank lines are skipped and repeated statements dropped, each with a recorded warning; bytes
that are not UTF-8, control characters, statements over the length limit and files without a
statement are errors, because keeping or cutting them would change what the set means.
"""

from __future__ import annotations

import logging
import unicodedata
from dataclasses import dataclass, field
from pathlib import Path

from concept_sets.layout import MAX_CHARS
from concept_sets.text import normalise
from pipeline.core.errors import InputDataError, NotFoundError

log = logging.getLogger(__name__)
BOM = "\ufeff"
SHOWN_LINES = 5


@dataclass
class ParsedStatements:
    """Statements read from a file, the 1-based source line of each, and what was skipped."""

    statements: list[str] = field(default_factory=list)
    lines: list[int] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)


def decode_line(raw: bytes, source: str, number: int) -> str:
    """One line as text, or an error naming the line and the first bad byte."""
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InputDataError(
            f"{source} line {number} is not UTF-8 (byte 0x{raw[exc.start]:02x} at column "
            f"{exc.start + 1}); save the file as UTF-8"
        ) from None


def has_control_characters(text: str) -> bool:
    """True when text holds a control or format character that would hide in a statement."""
    return any(unicodedata.category(ch).startswith("C") for ch in text)


def parse_statements(data: bytes, source: str, *, max_chars: int = MAX_CHARS) -> ParsedStatements:
    """Parse file bytes into normalised statements, recording skipped lines as warnings."""
    parsed = ParsedStatements()
    seen: dict[str, int] = {}
    too_long: list[str] = []
    parts = data.split(b"\n")
    for number, raw in enumerate(parts, start=1):
        if number == len(parts) and not raw:
            break  # the newline that ends the last line
        text = decode_line(raw.rstrip(b"\r"), source, number)
        if number == 1:
            text = text.removeprefix(BOM)
        statement = normalise(text)
        if not statement:
            parsed.warnings.append(f"line {number}: blank, skipped")
            continue
        if has_control_characters(statement):
            raise InputDataError(f"{source} line {number} holds a control character; remove it")
        if len(statement) > max_chars:
            too_long.append(f"line {number} ({len(statement)} characters)")
            continue
        key = statement.casefold()
        if key in seen:
            parsed.warnings.append(f"line {number}: repeats line {seen[key]}, dropped")
            continue
        seen[key] = number
        parsed.statements.append(statement)
        parsed.lines.append(number)
    if too_long:
        shown = ", ".join(too_long[:SHOWN_LINES]) + (" ..." if len(too_long) > SHOWN_LINES else "")
        raise InputDataError(
            f"{source}: {len(too_long)} statement(s) over the {max_chars}-character limit "
            f"({shown}); shorten them so the text encoder does not cut them"
        )
    if not parsed.statements:
        raise InputDataError(f"{source} holds no statements (one statement a line is expected)")
    for warning in parsed.warnings:
        log.warning("%s: %s", source, warning)
    return parsed


def read_statements_file(path: Path, *, max_chars: int = MAX_CHARS) -> ParsedStatements:
    """Parse a statement file on disk."""
    if not path.is_file():
        raise NotFoundError(f"no concept file {path}")
    return parse_statements(path.read_bytes(), str(path), max_chars=max_chars)
