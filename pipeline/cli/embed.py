"""`pipeline embed`."""

from __future__ import annotations

from pathlib import Path

import typer

from pipeline.cli.app import app
from pipeline.cli.common import handles_errors, out_console, workspace_of
from pipeline.embed.cache import parse_sigmas
from pipeline.embed.stage import DEFAULT_BATCH, DEFAULT_CLIP, DEFAULT_NOISE, EmbedResult, embed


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
    dataset: str = typer.Option("latest", help="Prepared dataset: id, name or 'latest'."),
    clip: str = typer.Option(
        DEFAULT_CLIP,
        help="NAME[:PRETRAINED], tiny (offline, untrained), local-dir:PATH or clip:ID.",
    ),
    clip_checkpoint: Path | None = typer.Option(
        None, help="Local CLIP state dict for the --clip architecture."
    ),
    concepts: list[str] | None = typer.Option(
        None, help="Concept set id or name, repeatable (default: every registered set)."
    ),
    noise: str = typer.Option(
        ",".join(map(str, DEFAULT_NOISE)), help="Pixel noise sigmas, comma-separated, or 'none'."
    ),
    batch_size: int = typer.Option(DEFAULT_BATCH, help="Frames per batch."),
    workers: int | None = typer.Option(
        None, help="JPEG decoding workers (0: in-process) [0 on CPU, up to 8 on GPU]."
    ),
    device: str = typer.Option("auto", help="auto | cpu | cuda."),
    name: str | None = typer.Option(None, help="Alias for the image embeddings."),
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
    )
    _print_result(result)
