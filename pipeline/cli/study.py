"""`pipeline study`: DCG and DRIVE over seeds, with intervals and stability curves."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import typer

from pipeline.cli.app import app
from pipeline.cli.cluster import distributor_option, ray_address_option
from pipeline.cli.common import DATA_PANEL, handles_errors, out_console, parse_list, workspace_of
from pipeline.core.distribute import DISTRIBUTORS
from pipeline.core.errors import IncompleteError
from training.evaluate.grid import P3_MODEL, EvalGrid, check_scope
from training.study.config import DEFAULT_MIN_TEST_ROUTES, DEFAULT_SWEEP, PRESETS, StudyConfig

SWEEP_TEXT = ",".join(f"{s:g}" for s in DEFAULT_SWEEP)


@app.command("study")
@handles_errors
def study_command(
    ctx: typer.Context,
    dataset: str | None = typer.Option(
        None, help="Dataset id or name.", rich_help_panel=DATA_PANEL
    ),
    embeddings: str | None = typer.Option(
        None, help="Image cache id or name.", rich_help_panel=DATA_PANEL
    ),
    concepts: str = typer.Option("base", help="Concept set.", rich_help_panel=DATA_PANEL),
    seeds: int | None = typer.Option(None, help="Training seeds (default: the preset's)."),
    preset: str = typer.Option("demo", help=f"{' | '.join(PRESETS)}."),
    ablation: bool = typer.Option(False, help="Also Table 2's DRIVE loss subsets per seed."),
    split_seeds: int = typer.Option(1, help="Route splits: the dataset, then re-splits."),
    workers: int = typer.Option(1, help="Seeds trained in parallel processes."),
    min_test_routes: int = typer.Option(
        DEFAULT_MIN_TEST_ROUTES, help="Refuse a test split with fewer routes."
    ),
    sweep: str = typer.Option(SWEEP_TEXT, help="P1 sigmas of the stability curves."),
    config_file: Path | None = typer.Option(
        None,
        "--config",
        help="TOML or JSON DCG/DRIVE settings (as pipeline train reads), over the preset's.",
    ),
    k: str = typer.Option("10", help="Top-k sizes of the overlap, comma-separated."),
    p3_scope: str = typer.Option(
        P3_MODEL, help="P3 perturbs the whole model, CLIP included (model) or the run's (head)."
    ),
    distributor: Literal[DISTRIBUTORS] = distributor_option(),
    ray_address: str | None = ray_address_option(),
) -> None:
    """Train and evaluate DCG and DRIVE over seeds; print Table 1 with 95 % intervals.

    \f
    Long only because typer declares each option in the signature; the body builds and calls.
    """
    from training.study.stage import run_study  # torch loads only when a study runs
    from training.study.text import paired_sentences, table1

    study = StudyConfig(
        dataset=dataset,
        embeddings=embeddings,
        concepts=concepts,
        seeds=seeds,
        preset=preset,
        ablation=ablation,
        split_seeds=split_seeds,
        workers=workers,
        min_test_routes=min_test_routes,
        sweep=tuple(parse_list(sweep, float, "--sweep")),
    )
    if config_file is not None:
        study = study.with_file(config_file)
    grid = EvalGrid(ks=tuple(parse_list(k, int, "--k")), p3_scope=check_scope(p3_scope))
    result = run_study(
        workspace_of(ctx), study, grid=grid, distributor=distributor, ray_address=ray_address
    )
    state = "cache hit" if result.cache_hit else "made"
    out_console.print(f"{state}: study {result.study_id}", highlight=False)
    for flag in result.flags:
        out_console.print(f"[yellow]flag:[/yellow] {flag}", highlight=False)
    for line in [*table1(result.rows), "", *paired_sentences(result.rows)]:
        out_console.print(line, highlight=False, soft_wrap=True)
    if not result.complete:
        failed = "; ".join(result.failed)
        raise IncompleteError(f"study {result.study_id} is incomplete: {failed}")
