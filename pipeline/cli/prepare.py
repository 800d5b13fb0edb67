"""`pipeline prepare`, `pipeline prepare-merge` and `pipeline prepare-resplit`."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

import typer

from pipeline.cli.app import app
from pipeline.cli.cluster import distributor_option, ray_address_option
from pipeline.cli.common import (
    DATA_PANEL,
    OUTPUT_PANEL,
    default_of,
    handles_errors,
    out_console,
    parse_list,
    workspace_of,
)
from pipeline.core.distribute import DISTRIBUTORS
from pipeline.prepare.align import GRID_STARTS
from pipeline.prepare.resplit import resplit
from pipeline.prepare.segment import SPLIT_UNITS, PrepareConfig
from pipeline.prepare.sources import SOURCES, SourceSpec
from pipeline.prepare.stage import PrepareResult, merge_parts, prepare
from pipeline.prepare.video import RESIZE_MODES

DEFAULTS = PrepareConfig()
SOURCE = SourceSpec()
FRAMES, FILTERS, SPLIT = "Frames", "Filters", "Split"


def _print_result(result: PrepareResult) -> None:
    state = "cache hit" if result.cache_hit else "prepared"
    out_console.print(f"{state}: {result.kind} {result.dataset_id}", highlight=False)
    out_console.print(f"path: {result.path}", highlight=False)
    if result.frames:
        frames = ", ".join(f"{k} {v}" for k, v in result.frames.items())
        out_console.print(f"frames: {frames}", highlight=False)
        rejected = ", ".join(f"{k} {v}" for k, v in result.rejected.items()) or "none"
        out_console.print(f"rejected segments: {rejected}", highlight=False)
    if result.read_errors:
        out_console.print(
            f"warning: {len(result.read_errors)} segment(s) could not be read (bad CRC, truncated "
            "member or I/O error): the source copy is damaged; re-download it",
            highlight=False,
        )


@app.command("prepare")
@handles_errors
def prepare_command(
    ctx: typer.Context,
    source: Literal[SOURCES] = typer.Option(
        SOURCE.kind, help="Where the segments come from.", rich_help_panel=DATA_PANEL
    ),
    path: Path | None = typer.Option(
        None, help="Chunk zip (zip) or extracted tree (dir).", rich_help_panel=DATA_PANEL
    ),
    chunks: str = typer.Option(
        ",".join(map(str, SOURCE.chunks)),
        help="Hub chunk numbers, comma-separated.",
        rich_help_panel=DATA_PANEL,
    ),
    revision: str | None = typer.Option(
        None, help="Hub revision (default: main).", rich_help_panel=DATA_PANEL
    ),
    segments: int = typer.Option(
        SOURCE.segments, help="Synthetic: number of segments.", rich_help_panel=DATA_PANEL
    ),
    seed: int = typer.Option(
        SOURCE.seed, help="Synthetic: generator seed.", rich_help_panel=DATA_PANEL
    ),
    seconds: float = typer.Option(
        SOURCE.seconds, help="Synthetic: segment length in seconds.", rich_help_panel=DATA_PANEL
    ),
    fps: float = typer.Option(DEFAULTS.fps, help="Kept frames per second.", rich_help_panel=FRAMES),
    segment_steps: int = typer.Option(
        DEFAULTS.segment_steps, help="Steps kept per segment.", rich_help_panel=FRAMES
    ),
    min_steps: int | None = typer.Option(
        None, help="Reject shorter segments (default: --segment-steps).", rich_help_panel=FILTERS
    ),
    size: int = typer.Option(
        DEFAULTS.size, help="Output frame side in pixels.", rich_help_panel=FRAMES
    ),
    resize: Literal[RESIZE_MODES] = typer.Option(
        DEFAULTS.resize, help="squash: DCG's, the whole frame.", rich_help_panel=FRAMES
    ),
    jpeg_quality: int = typer.Option(
        DEFAULTS.jpeg_quality, help="JPEG quality 1-100.", rich_help_panel=FRAMES
    ),
    grid_start: Literal[GRID_STARTS] = typer.Option(
        DEFAULTS.grid_start,
        help="covered: the grid starts at the first frame after every log began.",
        rich_help_panel=FRAMES,
    ),
    lead_lateral_m: float = typer.Option(
        DEFAULTS.lead_lateral_m, help="Lead lane half-width.", rich_help_panel=FRAMES
    ),
    lead_max_age_s: float = typer.Option(
        DEFAULTS.lead_max_age_s, help="Max radar track age.", rich_help_panel=FRAMES
    ),
    lead_max_distance_m: float = typer.Option(
        DEFAULTS.lead_max_distance_m,
        help="Radar tracks farther than this are no lead.",
        rich_help_panel=FRAMES,
    ),
    can_max_gap_s: float = typer.Option(
        DEFAULTS.can_max_gap_s,
        help="Max CAN sample gap, and how long the last sample is held.",
        rich_help_panel=FRAMES,
    ),
    max_frame_mismatch: int = typer.Option(
        DEFAULTS.max_frame_mismatch,
        help="Reject segments with this many fewer decoded frames than frame times.",
        rich_help_panel=FILTERS,
    ),
    max_frame_offset_s: float = typer.Option(
        DEFAULTS.max_frame_offset_s,
        help="Reject segments whose kept frame is this far off grid.",
        rich_help_panel=FILTERS,
    ),
    max_zero_speed_share: float = typer.Option(
        DEFAULTS.max_zero_speed_share, rich_help_panel=FILTERS
    ),
    max_no_lead_share: float = typer.Option(DEFAULTS.max_no_lead_share, rich_help_panel=FILTERS),
    max_uncovered_share: float = typer.Option(
        DEFAULTS.max_uncovered_share, rich_help_panel=FILTERS
    ),
    split_by: Literal[SPLIT_UNITS] = typer.Option(
        DEFAULTS.split_by, help="segment: DCG's split.", rich_help_panel=SPLIT
    ),
    split: str = typer.Option(
        ",".join(f"{v:g}" for v in DEFAULTS.split_fractions),
        help="train,validation,test shares.",
        rich_help_panel=SPLIT,
    ),
    split_seed: int = typer.Option(
        DEFAULTS.split_seed, help="Seed of the split.", rich_help_panel=SPLIT
    ),
    workers: int = typer.Option(
        default_of(prepare, "workers"),
        help="Worker processes over segments (the CPUs of a local Ray instance).",
        rich_help_panel=OUTPUT_PANEL,
    ),
    num_shards: int = typer.Option(
        default_of(prepare, "num_shards"),
        help="Prepare only part i of N (see prepare-merge).",
        rich_help_panel=OUTPUT_PANEL,
    ),
    shard_index: int = typer.Option(
        default_of(prepare, "shard_index"),
        help="Which part (0-based) with --num-shards.",
        rich_help_panel=OUTPUT_PANEL,
    ),
    name: str | None = typer.Option(
        None, help="Alias for the dataset.", rich_help_panel=OUTPUT_PANEL
    ),
    distributor: Literal[DISTRIBUTORS] = distributor_option(),
    ray_address: str | None = ray_address_option(),
) -> None:
    """Comma2k19 (hub, zip, folder or synthetic) to a prepared dataset of Parquet shards.

    \f
    Long only because typer declares each option in the signature; the body builds and calls.
    """
    config = PrepareConfig(
        fps=fps,
        segment_steps=segment_steps,
        min_steps=segment_steps if min_steps is None else min_steps,
        size=size,
        resize=resize,
        jpeg_quality=jpeg_quality,
        grid_start=grid_start,
        lead_lateral_m=lead_lateral_m,
        lead_max_age_s=lead_max_age_s,
        lead_max_distance_m=lead_max_distance_m,
        can_max_gap_s=can_max_gap_s,
        max_frame_mismatch=max_frame_mismatch,
        max_frame_offset_s=max_frame_offset_s,
        max_zero_speed_share=max_zero_speed_share,
        max_no_lead_share=max_no_lead_share,
        max_uncovered_share=max_uncovered_share,
        split_by=split_by,
        split_fractions=tuple(parse_list(split, float, "--split")),
        split_seed=split_seed,
    )
    spec = SourceSpec(
        kind=source,
        path=path,
        chunks=tuple(parse_list(chunks, int, "--chunks")),
        revision=revision,
        segments=segments,
        seed=seed,
        seconds=seconds,
        workers=workers,
    )
    result = prepare(
        workspace_of(ctx),
        source=spec,
        config=config,
        workers=workers,
        num_shards=num_shards,
        shard_index=shard_index,
        name=name,
        distributor=distributor,
        ray_address=ray_address,
    )
    _print_result(result)


@app.command("prepare-merge")
@handles_errors
def prepare_merge_command(
    ctx: typer.Context,
    parts: list[str] = typer.Argument(..., help="Part ids made with --num-shards."),
    name: str | None = typer.Option(None, help="Alias for the dataset."),
) -> None:
    """Join the parts prepared on several machines into one dataset."""
    _print_result(merge_parts(workspace_of(ctx), parts=parts, name=name))


@app.command("prepare-resplit")
@handles_errors
def prepare_resplit_command(
    ctx: typer.Context,
    dataset: str = typer.Option("latest", help="Dataset id, name or latest to re-split."),
    split_seed: int = typer.Option(..., help="The new split seed (prepare's --split-seed)."),
    name: str | None = typer.Option(None, help="Alias for the re-split dataset."),
) -> None:
    """Re-split a dataset's rows with another split seed, copying them (no video decoded)."""
    result = resplit(workspace_of(ctx), dataset=dataset, split_seed=split_seed, name=name)
    state = "cache hit" if result.cache_hit else "prepared"
    out_console.print(f"{state}: dataset {result.dataset_id}", highlight=False)
    frames = ", ".join(f"{k} {v}" for k, v in result.frames.items())
    origin = f"re-split of {result.source}, split seed {result.split_seed}"
    out_console.print(f"{origin}; frames: {frames}", highlight=False)
