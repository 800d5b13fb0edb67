"""`pipeline clip train` and `pipeline clip check`."""

from __future__ import annotations

import math
from pathlib import Path

import typer
from rich.table import Table

from pipeline.cli.app import app
from pipeline.cli.common import (
    DATA_PANEL,
    MODEL_PANEL,
    OPTIMISER_PANEL,
    OUTPUT_PANEL,
    default_of,
    handles_errors,
    out_console,
    workspace_of,
)
from pipeline.clip.check import TOP_K, CheckResult, check_clip
from pipeline.clip.train import ClipTrainResult, train_clip
from pipeline.clip.train_config import LR_FROM_SCRATCH, LR_PRETRAINED, TrainConfig

clip_app = typer.Typer(
    help="Train a CLIP on (frame, caption) pairs and check its concept scores.",
    no_args_is_help=True,
)
app.add_typer(clip_app, name="clip")
DEFAULTS = TrainConfig()


def _fmt(value: float) -> str:
    return "n/a" if value is None or math.isnan(value) else f"{value:.3f}"


def _share(value: float) -> str:
    return "n/a" if math.isnan(value) else f"{value:.0%}"


def _print_train(result: ClipTrainResult) -> None:
    state = "cache hit" if result.cache_hit else "trained"
    out_console.print(f"{state}: clip {result.clip_id}", highlight=False)
    out_console.print(f"dataset: {result.dataset_id}; init: {result.init}", highlight=False)
    frames = ", ".join(f"{split} {n}" for split, n in result.frames.items())
    out_console.print(f"frames: {frames}; {result.seconds:.0f} s of training", highlight=False)
    table = Table("epoch", "train loss", "val loss", "val i2t", "val t2i", "logit scale")
    for row in result.metrics:
        table.add_row(
            str(row["epoch"]),
            _fmt(row["train_loss"]),
            _fmt(row["val_loss"]),
            _fmt(row["val_image_to_text"]),
            _fmt(row["val_text_to_image"]),
            f"{row['logit_scale']:.1f}",
        )
    out_console.print(table)
    out_console.print(f"use it with: --clip {result.spec}", highlight=False)


def _print_check(result: CheckResult) -> None:
    untrained = " (clip_untrained: true)" if result.clip_untrained else ""
    out_console.print(f"clip: {result.clip}{untrained}", highlight=False)
    out_console.print(
        f"concepts: {result.concepts}; dataset: {result.dataset}; split: {result.split} "
        f"({result.frames} frames)",
        highlight=False,
    )
    table = Table(
        "attribute",
        "value",
        "AUROC",
        "n_pos",
        "n_neg",
        "routes +/-",
        "statements",
        f"in top {TOP_K}",
        "headline",
    )
    for row in result.rows:
        table.add_row(
            row.attribute,
            row.value,
            _fmt(row.auroc),
            str(row.n_pos),
            str(row.n_neg),
            f"{row.pos_routes}/{row.neg_routes}",
            str(row.statements),
            _share(row.top_k_share),
            "yes" if row.headline else "",
        )
    out_console.print(table)
    summary = ", ".join(f"{a} {_fmt(v)}" for a, v in result.per_attribute().items())
    out_console.print(f"per attribute: {summary}", highlight=False)
    out_console.print(f"mean AUROC: {_fmt(result.mean)}", highlight=False)
    for key, statements in result.examples.items():
        out_console.print(f"top concepts of {key} frames: {'; '.join(statements)}", highlight=False)
    out_console.print(f"stored in: {result.results_path}", highlight=False, soft_wrap=True)


@clip_app.command("train")
@handles_errors
def train_command(
    ctx: typer.Context,
    dataset: str = typer.Option(
        default_of(train_clip, "dataset"),
        help="Prepared dataset: id, name or 'latest'.",
        rich_help_panel=DATA_PANEL,
    ),
    init: str = typer.Option(
        default_of(train_clip, "init"),
        help="tiny, NAME[:PRETRAINED], an open_clip folder, clip:ID.",
        rich_help_panel=MODEL_PANEL,
    ),
    captions: Path | None = typer.Option(
        None,
        help="Caption file (.parquet/.csv: segment_id, frame_index, caption); default: scene "
        "captions.",
        rich_help_panel=DATA_PANEL,
    ),
    epochs: int = typer.Option(
        DEFAULTS.epochs, help="Passes over the training frames.", rich_help_panel=OPTIMISER_PANEL
    ),
    batch_size: int = typer.Option(
        DEFAULTS.batch_size, help="Pairs per contrastive batch.", rich_help_panel=OPTIMISER_PANEL
    ),
    lr: float | None = typer.Option(
        None,
        help=f"Peak learning rate (default: {LR_FROM_SCRATCH:g} from a random init, "
        f"{LR_PRETRAINED:g} from trained weights).",
        rich_help_panel=OPTIMISER_PANEL,
    ),
    weight_decay: float = typer.Option(
        DEFAULTS.weight_decay, help="AdamW weight decay.", rich_help_panel=OPTIMISER_PANEL
    ),
    warmup: float = typer.Option(
        DEFAULTS.warmup,
        help="Share of the steps spent warming up.",
        rich_help_panel=OPTIMISER_PANEL,
    ),
    seed: int = typer.Option(
        DEFAULTS.seed, help="Seed of captions and batch order.", rich_help_panel=OPTIMISER_PANEL
    ),
    frame_stride: int = typer.Option(
        DEFAULTS.frame_stride,
        help="Train on every Nth frame of a segment.",
        rich_help_panel=DATA_PANEL,
    ),
    views: str = typer.Option(
        ",".join(DEFAULTS.views),
        help="Caption views, one loss each: all or an attribute; VIEW@SHARE joins after that "
        "share of the epochs (scene captions only).",
        rich_help_panel=DATA_PANEL,
    ),
    mirror: bool = typer.Option(
        DEFAULTS.mirror,
        help="Train on each frame and its mirror image (curve swapped).",
        rich_help_panel=DATA_PANEL,
    ),
    device: str = typer.Option(
        default_of(train_clip, "device"),
        help="auto | cpu | cuda | cuda:N.",
        rich_help_panel=OUTPUT_PANEL,
    ),
    name: str | None = typer.Option(
        None, help="Alias for the trained CLIP.", rich_help_panel=OUTPUT_PANEL
    ),
) -> None:
    """Contrastive training of an open_clip model; publishes it for --clip clip:ID.

    \f
    Long only because typer declares each option in the signature; the body builds and calls.
    """
    result = train_clip(
        workspace_of(ctx),
        dataset=dataset,
        init=init,
        captions=captions,
        config=TrainConfig(
            epochs=epochs,
            batch_size=batch_size,
            lr=lr,
            weight_decay=weight_decay,
            warmup=warmup,
            seed=seed,
            frame_stride=frame_stride,
            views=tuple(v.strip() for v in views.split(",") if v.strip()),
            mirror=mirror,
        ),
        device=device,
        name=name,
    )
    _print_train(result)


@clip_app.command("check")
@handles_errors
def check_command(
    ctx: typer.Context,
    clip: str = typer.Option(
        default_of(check_clip, "clip"), help="tiny, NAME[:PRETRAINED], local-dir:PATH or clip:ID."
    ),
    clip_checkpoint: Path | None = typer.Option(
        None, help="Local CLIP state dict for the --clip architecture."
    ),
    concepts: str = typer.Option(
        default_of(check_clip, "concepts"), help="Concept set id or name."
    ),
    dataset: str = typer.Option(
        default_of(check_clip, "dataset"), help="Prepared dataset: id, name or 'latest'."
    ),
    split: str = typer.Option(default_of(check_clip, "split"), help="train | validation | test."),
    device: str = typer.Option(
        default_of(check_clip, "device"), help="auto | cpu | cuda | cuda:N."
    ),
) -> None:
    """AUROC per scene attribute of the concept scores; printed and stored in the results."""
    result = check_clip(
        workspace_of(ctx),
        clip=clip,
        clip_checkpoint=clip_checkpoint,
        concepts=concepts,
        dataset=dataset,
        split=split,
        device=device,
    )
    _print_check(result)
