"""`pipeline demo`."""

from __future__ import annotations

import typer

from pipeline.cli import app
from pipeline.cli.common import handles_errors, out_console, workspace_of
from pipeline.demo import DemoConfig, run_demo

DEFAULTS = DemoConfig()


@app.command("demo")
@handles_errors
def demo_command(
    ctx: typer.Context,
    segments: int = typer.Option(DEFAULTS.segments, help="Synthetic segments to generate."),
    seconds: float = typer.Option(DEFAULTS.seconds, help="Length of each segment in seconds."),
    seed: int = typer.Option(DEFAULTS.seed, help="Generator and perturbation seed."),
    workers: int = typer.Option(DEFAULTS.workers, help="Worker processes."),
) -> None:
    """Run every stage end to end on synthetic data and print the result tables."""
    config = DemoConfig(segments=segments, seconds=seconds, seed=seed, workers=workers)
    summary = run_demo(workspace_of(ctx), config=config)
    for kind, artefact in summary.ids.items():
        out_console.print(f"{kind}: {artefact}", highlight=False)
    out_console.print(f"dataset folder: {summary.dataset.path}", highlight=False)
    if summary.clip_untrained:
        out_console.print(
            "clip_untrained: true (concept scores of an untrained CLIP mean nothing)",
            highlight=False,
        )
    report = summary.report
    out_console.print(f"\nreport: {report.path}\n", highlight=False)
    out_console.print(report.table1, highlight=False, markup=False, soft_wrap=True)
    out_console.print(report.table2, highlight=False, markup=False, soft_wrap=True)
    out_console.print(
        f'\npipeline query "{summary.query}"\n', highlight=False, markup=False, soft_wrap=True
    )
    out_console.print(summary.query_result, highlight=False, markup=False, soft_wrap=True)
