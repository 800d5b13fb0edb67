"""`pipeline concepts ...`: list, show, import, export, diff, filter, generate, perturb."""

from __future__ import annotations

from pathlib import Path

import typer

from concept_sets.diff import SetDiff, diff_sets
from concept_sets.exchange import export_set, import_set
from concept_sets.filtering import filter_set
from concept_sets.generate import DEFAULT_COUNT, generate_set
from concept_sets.layout import BASE, MAX_CHARS, NEAR_DUPLICATE_OVERLAP
from concept_sets.llm import DEFAULT_KEY_ENV
from concept_sets.perturb import DEFAULT_RATE, perturb_sets
from concept_sets.registry import list_sets, load_set
from pipeline.cli.app import app
from pipeline.cli.common import default_of, handles_errors, out_console, parse_list, workspace_of

concepts_app = typer.Typer(
    help="Versioned concept sets: shipped, imported, generated, filtered and perturbed.",
    no_args_is_help=True,
)
app.add_typer(concepts_app, name="concepts")

NAME_HELP = "Name (alias) for the new set."
MAX_CHARS_HELP = "Drop statements longer than this many characters."
OVERLAP_HELP = "Drop a statement whose content-word overlap with a kept one is at least this."


def _state(published) -> str:
    """How a stage's first line names a published set: made, or found (a cache hit)."""
    return "cache hit" if published.cache_hit else "made"


def say(text: str) -> None:
    """Print one line as it is (no markup, no highlighting, no wrapping)."""
    out_console.print(text, markup=False, highlight=False, soft_wrap=True)


def print_dropped(dropped: list[dict]) -> None:
    """Print the statements a command dropped, each with its reason."""
    for record in dropped:
        say(f"  dropped: {record['statement']!r}: {record['reason']}")


def print_diff(diff: SetDiff) -> None:
    """Print a set diff: removed, added and changed lines (with the words that changed)."""
    say(f"--- concepts {diff.a} ({diff.size_a} statements)")
    say(f"+++ concepts {diff.b} ({diff.size_b} statements)")
    for change in diff.changes:
        if change.kind == "removed":
            say(f"- {change.line_a}: {change.old}")
        elif change.kind == "added":
            say(f"+ {change.line_b}: {change.new}")
        else:
            words = "; ".join(f"{w.old or '∅'} -> {w.new or '∅'}" for w in change.words)
            say(f"~ {change.line_a} -> {change.line_b}: {change.new}   [{words}]")
    say(
        f"{diff.count('changed')} changed, {diff.count('removed')} removed, "
        f"{diff.count('added')} added"
    )


@concepts_app.command("list")
@handles_errors
def list_command(ctx: typer.Context) -> None:
    """Every registered set (the shipped ones are registered on first use)."""
    for concept_set in list_sets(workspace_of(ctx)):
        names = ",".join(concept_set.names) or "-"
        parent = concept_set.parent or "-"
        say(
            f"{concept_set.id}  {len(concept_set.statements):4d}  {concept_set.operation:9s}  "
            f"parent {parent}  names {names}  {concept_set.manifest.created_at}"
        )


@concepts_app.command("show")
@handles_errors
def show_command(
    ctx: typer.Context,
    ref: str = typer.Argument(BASE, help="Set id, id prefix, name, 'latest' or 'base'."),
) -> None:
    """A set's provenance and numbered statements."""
    concept_set = load_set(workspace_of(ctx), ref)
    extra = concept_set.manifest.extra
    say(f"concepts {concept_set.id}  names {','.join(concept_set.names) or '-'}")
    say(f"operation {concept_set.operation}  parent {concept_set.parent or '-'}")
    say(f"parameters {extra.get('parameters', {})}")
    for number, statement in enumerate(concept_set.statements, start=1):
        say(f"{number:4d}  {statement}")


@concepts_app.command("import")
@handles_errors
def import_command(
    ctx: typer.Context,
    file: Path = typer.Argument(..., help="UTF-8 text file, one statement a line."),
    name: str | None = typer.Option(None, help=NAME_HELP),
) -> None:
    """Register a statement file as a set."""
    result = import_set(workspace_of(ctx), file, name=name)
    say(
        f"{_state(result.published)}: concepts {result.published.id} "
        f"({result.published.size} statements, {len(result.warnings)} warnings recorded in its "
        "manifest)"
    )


@concepts_app.command("export")
@handles_errors
def export_command(
    ctx: typer.Context,
    ref: str = typer.Argument(..., help="Set id, id prefix, name, 'latest' or 'base'."),
    output: Path | None = typer.Option(
        None, "--output", "-o", help="File to write (default: stdout)."
    ),
) -> None:
    """A set as plain text, one statement a line."""
    result = export_set(workspace_of(ctx), ref, output=output)
    if output is None:
        typer.echo(result.text, nl=False)
    else:
        say(f"concepts {result.id} -> {output}")


@concepts_app.command("diff")
@handles_errors
def diff_command(
    ctx: typer.Context,
    a: str = typer.Argument(..., help="First set."),
    b: str = typer.Argument(..., help="Second set."),
) -> None:
    """Line-level differences, with the words that changed in each changed line."""
    print_diff(diff_sets(workspace_of(ctx), a, b))


@concepts_app.command("filter")
@handles_errors
def filter_command(
    ctx: typer.Context,
    ref: str = typer.Argument(..., help="Set to clean."),
    max_chars: int = typer.Option(MAX_CHARS, help=MAX_CHARS_HELP),
    overlap: float = typer.Option(NEAR_DUPLICATE_OVERLAP, help=OVERLAP_HELP),
    clip: str | None = typer.Option(
        None, help="Judge near-duplicates by this CLIP's text-embedding cosine (e.g. tiny)."
    ),
    name: str | None = typer.Option(None, help=NAME_HELP),
) -> None:
    """Drop over-long, duplicate and near-duplicate statements into a new set."""
    result = filter_set(
        workspace_of(ctx), ref, max_chars=max_chars, overlap=overlap, clip=clip, name=name
    )
    print_dropped(result.dropped)
    say(
        f"{_state(result.published)}: concepts {result.published.id} from {result.parent} "
        f"({result.published.size} kept, {len(result.dropped)} dropped)"
    )


@concepts_app.command("generate")
@handles_errors
def generate_command(
    ctx: typer.Context,
    count: int = typer.Option(DEFAULT_COUNT, help="Statements to make."),
    seed: int = typer.Option(
        default_of(generate_set, "seed"), help="Seed of the template order (and the LLM request)."
    ),
    llm_url: str | None = typer.Option(
        None, help="OpenAI-compatible base URL, e.g. http://127.0.0.1:8000/v1 (default: templates)."
    ),
    llm_model: str | None = typer.Option(None, help="Model name for --llm-url."),
    llm_key_env: str = typer.Option(DEFAULT_KEY_ENV, help="Environment variable with the key."),
    max_chars: int = typer.Option(MAX_CHARS, help=MAX_CHARS_HELP),
    overlap: float = typer.Option(NEAR_DUPLICATE_OVERLAP, help=OVERLAP_HELP),
    name: str | None = typer.Option(None, help=NAME_HELP),
) -> None:
    """A new set from the seeded template generator or an LLM, cleaned up."""
    result = generate_set(
        workspace_of(ctx),
        count=count,
        seed=seed,
        llm_url=llm_url,
        llm_model=llm_model,
        llm_key_env=llm_key_env,
        max_chars=max_chars,
        overlap=overlap,
        name=name,
    )
    print_dropped(result.dropped)
    say(
        f"{_state(result.published)}: concepts {result.published.id} "
        f"({result.published.size} statements from {result.generator}, "
        f"{len(result.dropped)} dropped)"
    )


@concepts_app.command("perturb")
@handles_errors
def perturb_command(
    ctx: typer.Context,
    rate: float | None = typer.Option(
        None, help=f"Share of statements to reword (default: {DEFAULT_RATE:g})."
    ),
    rates: str | None = typer.Option(None, help="Several rates, e.g. 0.05,0.1,0.15."),
    seed: int = typer.Option(default_of(perturb_sets, "seed"), help="Seed of the draws."),
    source: str = typer.Option(
        BASE, "--from", help="Set to perturb; base is the shipped highway set."
    ),
    name: str | None = typer.Option(None, help="Name (name-RATE when there are several rates)."),
) -> None:
    """Replace one word with a WordNet synonym in exactly round(rate * k) statements."""
    results = perturb_sets(
        workspace_of(ctx),
        source=source,
        rate=rate,
        rates=parse_list(rates, float, "--rates") if rates else None,
        seed=seed,
        name=name,
    )
    for result in results:
        state = "cache hit" if result.cache_hit else "made"
        say(
            f"{state}: concepts {result.id}  rate {result.rate:g} seed {result.seed} from "
            f"{result.parent}: {result.changed} of {result.size} statements changed"
        )
