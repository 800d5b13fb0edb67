"""`pipeline demo`."""

from __future__ import annotations

import typer

from pipeline.cli.app import app
from pipeline.cli.common import handles_errors, out_console, workspace_of
from pipeline.clip.check import TOP_K, CheckResult
from pipeline.demo import DemoConfig, run_demo

DEFAULTS = DemoConfig()
FOCUS_EXAMPLE = "weather=fog"


def _print_check(check: CheckResult) -> None:
    per = ", ".join(f"{a} {v:.2f}" for a, v in check.per_attribute().items())
    untrained = " (clip_untrained: true)" if check.clip_untrained else ""
    out_console.print(
        f"clip check {check.clip}{untrained} on {check.split} ({check.frames} frames): "
        f"mean AUROC {check.mean:.3f} ({per})",
        highlight=False,
    )
    if FOCUS_EXAMPLE in check.examples:
        top = "; ".join(check.examples[FOCUS_EXAMPLE])
        attribute, value = FOCUS_EXAMPLE.split("=")
        (row,) = [r for r in check.rows if (r.attribute, r.value) == (attribute, value)]
        out_console.print(
            f"  top concepts of {FOCUS_EXAMPLE} frames: {top}; {row.top_k_share:.0%} of them "
            f"have a statement naming {value} in their own top {TOP_K}",
            highlight=False,
        )


@app.command("demo")
@handles_errors
def demo_command(
    ctx: typer.Context,
    segments: int = typer.Option(DEFAULTS.segments, help="Synthetic segments to generate."),
    seconds: float = typer.Option(DEFAULTS.seconds, help="Length of each segment in seconds."),
    seed: int = typer.Option(DEFAULTS.seed, help="Generator and perturbation seed."),
    workers: int = typer.Option(DEFAULTS.workers, help="Worker processes."),
    scene_segments: int = typer.Option(
        DEFAULTS.scene_segments, help="Short segments of the CLIP training dataset."
    ),
    clip_epochs: int = typer.Option(DEFAULTS.clip_epochs, help="Epochs of CLIP training."),
) -> None:
    """Run every stage end to end on synthetic data and print the result tables."""
    config = DemoConfig(
        segments=segments,
        seconds=seconds,
        seed=seed,
        workers=workers,
        scene_segments=scene_segments,
        clip_epochs=clip_epochs,
    )
    summary = run_demo(workspace_of(ctx), config=config)
    for kind, artefact in summary.ids.items():
        out_console.print(f"{kind}: {artefact}", highlight=False)
    out_console.print(f"dataset folder: {summary.dataset.path}", highlight=False)
    for check in summary.clip_checks:
        _print_check(check)
    if summary.clip_untrained:
        out_console.print(
            "clip_untrained: true (concept scores of an untrained CLIP mean nothing)",
            highlight=False,
        )
    report = summary.report
    out_console.print(f"\nreport: {report.path}", highlight=False)
    out_console.print(f"page: {report.page} (open it in a browser)\n", highlight=False)
    out_console.print(report.table1, highlight=False, markup=False, soft_wrap=True)
    out_console.print(report.table2, highlight=False, markup=False, soft_wrap=True)
    out_console.print(
        f'\npipeline query "{summary.query}"\n', highlight=False, markup=False, soft_wrap=True
    )
    out_console.print(summary.query_result, highlight=False, markup=False, soft_wrap=True)
