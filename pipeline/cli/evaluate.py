"""`pipeline evaluate`, `pipeline query` and `pipeline report`."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import typer

from pipeline.cli.app import app
from pipeline.cli.cluster import (
    CLUSTER_DEFAULTS,
    CLUSTER_PANEL,
    distributor_option,
    ray_address_option,
)
from pipeline.cli.common import (
    DATA_PANEL,
    OUTPUT_PANEL,
    PGD_PANEL,
    handles_errors,
    out_console,
    parse_list,
    workspace_of,
)
from pipeline.core.distribute import DISTRIBUTORS
from pipeline.core.errors import UsageError
from pipeline.results.query import FORMATS
from training.drive.config import DriveConfig
from training.evaluate.grid import (
    DEFAULT_BATCH,
    DEFAULT_DEVICE,
    DEFAULT_K,
    DEFAULT_P1,
    DEFAULT_P2,
    DEFAULT_P3,
    DEFAULT_SPLIT,
    EvalGrid,
)

LEVELS = "comma-separated or 'none' to skip (default: the paper's"
GRID = "Perturbation grid"
GRID_DEFAULTS = EvalGrid()


def _tuple(values: tuple) -> str:
    """A default tuple as the option takes it: 0.03,0.08,0.1."""
    return ",".join(f"{v:g}" for v in values)


def _levels(text: str | None, option: str) -> tuple[float, ...] | None:
    """None keeps the grid's default; 'none' skips the perturbation."""
    if text is None:
        return None
    if text.strip().lower() == "none":
        return ()
    return tuple(parse_list(text, float, option))


def _p2(text: str | None) -> dict:
    """--p2 is rates or 'none', a mode (swap | retrain), or MODE:RATES."""
    if text is None or text.strip().lower() == "none":
        return {} if text is None else {"p2": ()}
    mode, _, rates = text.partition(":") if text[:1].isalpha() else ("", "", text)
    chosen = {"p2_mode": mode} if mode else {}
    if rates:
        chosen["p2"] = _levels(rates, "--p2")
    return chosen


@app.command("evaluate")
@handles_errors
def evaluate_command(
    ctx: typer.Context,
    run: list[str] | None = typer.Option(
        None,
        "--run",
        help="Run id, prefix or name (repeatable; default: latest DCG and DRIVE).",
        rich_help_panel=DATA_PANEL,
    ),
    split: str = typer.Option(
        DEFAULT_SPLIT, help="Dataset split to evaluate on.", rich_help_panel=DATA_PANEL
    ),
    p1: str | None = typer.Option(
        None, help=f"P1 image-noise sigmas, {LEVELS}: {_tuple(DEFAULT_P1)}).", rich_help_panel=GRID
    ),
    p2: str | None = typer.Option(
        None,
        help=f"P2 synonym rates, {LEVELS}: {_tuple(DEFAULT_P2)}); 'retrain' or 'retrain:RATES' "
        "trains a fresh DCG per perturbed set (a DRIVE run: then DRIVE from it) instead of "
        "swapping its text embeddings in (the report's 'transfer').",
        rich_help_panel=GRID,
    ),
    p3: str | None = typer.Option(
        None, help=f"P3 parameter sigmas, {LEVELS}: {_tuple(DEFAULT_P3)}).", rich_help_panel=GRID
    ),
    p3_draws: int = typer.Option(
        GRID_DEFAULTS.p3_draws, help="Seeded draws per P3 sigma.", rich_help_panel=GRID
    ),
    p3_scope: str = typer.Option(
        GRID_DEFAULTS.p3_scope,
        help="P3 perturbs the whole model, CLIP's towers included, re-encoding frames and "
        "statements (model, the paper's) or only the run's own parameters (head).",
        rich_help_panel=GRID,
    ),
    pgd: bool = typer.Option(
        GRID_DEFAULTS.pgd,
        "--pgd/--no-pgd",
        help="Embedding-space PGD attack.",
        rich_help_panel=PGD_PANEL,
    ),
    pgd_eps: float | None = typer.Option(
        None,
        help=f"PGD radius (default: the run's training eps, else {DriveConfig.pgd_eps:g}).",
        rich_help_panel=PGD_PANEL,
    ),
    k: str | None = typer.Option(
        None,
        help=f"Top-k sizes for the overlap, comma-separated (default: {_tuple(DEFAULT_K)}, "
        "capped at the run's concept count).",
        rich_help_panel=GRID,
    ),
    seed: int = typer.Option(
        GRID_DEFAULTS.seed, help="Seed of the P3 draws and the PGD start.", rich_help_panel=GRID
    ),
    device: str = typer.Option(
        DEFAULT_DEVICE, help="auto | cpu | cuda | cuda:N.", rich_help_panel=OUTPUT_PANEL
    ),
    batch_size: int = typer.Option(
        DEFAULT_BATCH, help="Segments per batch.", rich_help_panel=OUTPUT_PANEL
    ),
    workers: int = typer.Option(
        CLUSTER_DEFAULTS.workers,
        help="Processes for the P2 retrains (the CPUs of a local Ray instance).",
        rich_help_panel=CLUSTER_PANEL,
    ),
    distributor: Literal[DISTRIBUTORS] = distributor_option(),
    ray_address: str | None = ray_address_option(),
) -> None:
    """Evaluate runs clean and under P1/P2/P3/PGD; write the results tables.

    \f
    Long only because typer declares each option in the signature; the body builds and calls.
    """
    from training.evaluate.stage import evaluate  # torch loads only when a command evaluates

    if batch_size < 1:
        raise UsageError(f"--batch-size {batch_size}: must be at least 1")
    given = {
        "p1": _levels(p1, "--p1"),
        **_p2(p2),
        "p3": _levels(p3, "--p3"),
        "p3_draws": p3_draws,
        "p3_scope": p3_scope,
        "pgd_eps": pgd_eps,
        "ks": tuple(parse_list(k, int, "--k")) if k is not None else None,
    }
    grid = EvalGrid(pgd=pgd, seed=seed, **{n: v for n, v in given.items() if v is not None})
    found = evaluate(
        workspace_of(ctx),
        runs=run,
        split=split,
        grid=grid,
        device=device,
        batch_size=batch_size,
        workers=workers,
        distributor=distributor,
        ray_address=ray_address,
    )
    for result in found:
        untrained = " (clip_untrained: true)" if result.clip_untrained else ""
        out_console.print(
            f"evaluated: run {result.run_id} ({result.stage}) on {result.split} "
            f"in {result.seconds:.1f} s{untrained}",
            highlight=False,
        )
        for line in result.lines():
            out_console.print(line, highlight=False, soft_wrap=True)


@app.command("query")
@handles_errors
def query_command(
    ctx: typer.Context,
    sql: str | None = typer.Argument(
        None, help="A SELECT over the results views; '-' reads it from stdin."
    ),
    file: Path | None = typer.Option(
        None, "--file", "-f", help="Read the SQL from a file (for long queries or -- comments)."
    ),
    format: Literal[FORMATS] | None = typer.Option(
        None, "--format", help="How to print the rows [default: table, or --output's]."
    ),
    output: Path | None = typer.Option(
        None, "--output", "-o", help="Write the rows to FILE.csv, FILE.parquet or FILE.json."
    ),
    force: bool = typer.Option(False, "--force", help="Overwrite an existing --output file."),
) -> None:
    """Read-only SQL (DuckDB) over the results tables."""
    from pipeline.results.query import query_to

    typer.echo(query_to(workspace_of(ctx), sql, file=file, fmt=format, output=output, force=force))


@app.command("report")
@handles_errors
def report_command(
    ctx: typer.Context,
    runs: str | None = typer.Option(None, "--runs", help="Run ids or prefixes, comma-separated."),
    split: str = typer.Option("test", help="Split whose results to report."),
    k: int | None = typer.Option(
        None, help="Top-k size to report (default: 10, else the smallest evaluated)."
    ),
    frames: int | None = typer.Option(
        None, help="Frames in the page's frame browser, a seeded sample [default: 24]."
    ),
    segments: int | None = typer.Option(
        None, help="Test segments in the page's segment view [default: 3]."
    ),
    study: str | None = typer.Option(
        None, help="A study's id or name: its tables with intervals and stability curves."
    ),
) -> None:
    """Table 1 and 2 (Markdown, CSV, LaTeX), plots and index.html under results/report/."""
    if study is not None:
        _study_report(ctx, study)
        return
    from pipeline.results.report import build_report

    chosen = parse_list(runs, str, "--runs") if runs else None
    counts = {"frames": frames, "segments": segments}
    report = build_report(
        workspace_of(ctx),
        runs=chosen,
        split=split,
        k=k,
        **{name: value for name, value in counts.items() if value is not None},
    )
    if report.clip_untrained:
        out_console.print("clip_untrained: true (CLIP had no pretrained weights)", highlight=False)
    out_console.print(f"report: {report.path}", highlight=False)
    out_console.print(f"page: {report.page} (open it in a browser)", highlight=False)
    out_console.print(f"runs: {', '.join(report.runs)}", highlight=False)
    typer.echo(report.table1)
    typer.echo(report.table2)


def _study_report(ctx: typer.Context, study: str) -> None:
    """`pipeline report --study ID`: write and print the study's report."""
    from training.study.report import build_study_report

    report = build_study_report(workspace_of(ctx), study)
    out_console.print(f"report: {report.path}", highlight=False)
    typer.echo(report.table1)
    if report.table2:
        typer.echo(report.table2)
