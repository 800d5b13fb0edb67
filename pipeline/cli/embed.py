"""`pipeline embed`."""

from __future__ import annotations

from pathlib import Path

import typer

from pipeline.cli.app import app
from pipeline.cli.cluster import CLUSTER_PANEL, distributor_option, ray_address_option
from pipeline.cli.common import (
    DATA_PANEL,
    MODEL_PANEL,
    OUTPUT_PANEL,
    default_of,
    handles_errors,
    out_console,
    workspace_of,
)
from pipeline.embed.cache import parse_sigmas
from pipeline.embed.stage import (
    DEFAULT_BATCH,
    DEFAULT_CLIP,
    DEFAULT_NOISE,
    MAX_GPU_WORKERS,
    EmbedResult,
    embed,
)


def _print_result(result: EmbedResult) -> None:
    state = "cache hit" if result.cache_hit else "embedded"
    untrained = " (clip_untrained: true)" if result.clip_untrained else ""
    out_console.print(f"{state}: embeddings {result.image_id}", highlight=False)
    out_console.print(f"dataset: {result.dataset_id}", highlight=False)
    out_console.print(f"clip: {result.clip}{untrained}", highlight=False)
    frames = ", ".join(f"{split} {rows}" for split, rows in result.frames.items())
    out_console.print(f"frames: {frames}", highlight=False)
    for set_id, text_id in result.text_ids.items():
        out_console.print(f"text: concepts {set_id} -> embeddings {text_id}", highlight=False)


@app.command("embed")
@handles_errors
def embed_command(
    ctx: typer.Context,
    dataset: str = typer.Option(
        default_of(embed, "dataset"),
        help="Prepared dataset: id, name or 'latest'.",
        rich_help_panel=DATA_PANEL,
    ),
    clip: str = typer.Option(
        DEFAULT_CLIP,
        help="NAME[:PRETRAINED], tiny (offline, untrained), local-dir:PATH or clip:ID.",
        rich_help_panel=MODEL_PANEL,
    ),
    clip_checkpoint: Path | None = typer.Option(
        None,
        help="Local CLIP state dict for the --clip architecture.",
        rich_help_panel=MODEL_PANEL,
    ),
    concepts: list[str] | None = typer.Option(
        None,
        help="Concept set id or name, repeatable (default: every registered set).",
        rich_help_panel=DATA_PANEL,
    ),
    noise: str = typer.Option(
        ",".join(map(str, DEFAULT_NOISE)),
        help="Pixel noise sigmas, comma-separated, or 'none'.",
        rich_help_panel=DATA_PANEL,
    ),
    batch_size: int = typer.Option(
        DEFAULT_BATCH, help="Frames per batch.", rich_help_panel=OUTPUT_PANEL
    ),
    workers: int | None = typer.Option(
        None,
        help="JPEG decoding workers (0: in-process; default: 0 on CPU, up to "
        f"{MAX_GPU_WORKERS} on GPU).",
        rich_help_panel=OUTPUT_PANEL,
    ),
    device: str = typer.Option(
        default_of(embed, "device"),
        help="auto | cpu | cuda | cuda:N.",
        rich_help_panel=OUTPUT_PANEL,
    ),
    name: str | None = typer.Option(
        None, help="Alias for the image embeddings.", rich_help_panel=OUTPUT_PANEL
    ),
    distributor: str = distributor_option(),
    ray_address: str | None = ray_address_option(),
    ray_cpus_per_actor: float = typer.Option(
        default_of(embed, "ray_cpus_per_actor"),
        help="Ray: CPUs per model actor where there is no GPU for each.",
        rich_help_panel=CLUSTER_PANEL,
    ),
) -> None:
    """CLIP embeddings of every frame (clean and noisy) and of each concept set, cached."""
    result = embed(
        workspace_of(ctx),
        dataset=dataset,
        clip=clip,
        clip_checkpoint=clip_checkpoint,
        concepts=concepts or None,
        noise=parse_sigmas(noise),
        batch_size=batch_size,
        workers=workers,
        device=device,
        name=name,
        distributor=distributor,
        ray_address=ray_address,
        ray_cpus_per_actor=ray_cpus_per_actor,
    )
    _print_result(result)
