"""Procedural driving scenes written as real Comma2k19 segments (`--source synthetic`).

Each segment gets an HEVC video, boot-clock frame times with jitter, CAN speed and steering on
their own ~83 Hz clocks, a radar track list (lead, adjacent-lane traffic, roadside clutter) and
`scene.json` with the rendered scene's attributes per frame. The signals are smooth random
processes of a route's time, so consecutive segments of one route continue each other.
"""

from __future__ import annotations

import logging
import math
import os
import shutil
import time
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path

from pipeline.core.errors import PipelineError, UsageError
from pipeline.core.pools import run_in_pool
from pipeline.core.progress import progress_bar
from pipeline.core.workspace import Workspace, artifact_id
from pipeline.synthetic.plan import CHUNK_DIR, PlannedSegment, plan_segments
from pipeline.synthetic.segment import render_segment

log = logging.getLogger(__name__)

SCHEMA_VERSION = 2  # 2: some segments' CAN and radar logs start after the first frame
PARTIAL_DIR = ".partial"
# Upper bounds that keep a typo from planning a run of days: Comma2k19 has about 2,000
# one-minute segments.
MAX_SEGMENTS = 20_000
MAX_SECONDS = 600.0


@dataclass(frozen=True)
class SyntheticResult:
    """The published raw artefact: its id, the tree root (holds Chunk_1/) and segment count."""

    raw_id: str
    root: Path
    segments: int
    cache_hit: bool


def _render_planned(staging: Path, index: int, planned: PlannedSegment) -> int:
    """Render one segment into a temp folder in staging, then rename it into the tree."""
    partial = staging / PARTIAL_DIR / f"{index:06d}.tmp"
    if partial.exists():
        shutil.rmtree(partial)
    render_segment(partial, planned.spec)
    final = staging / planned.relpath
    final.parent.mkdir(parents=True, exist_ok=True)
    os.replace(partial, final)
    return planned.spec.frames


def _validate(segments: int, seed: int, seconds: float, workers: int) -> None:
    if not isinstance(segments, int) or not 1 <= segments <= MAX_SEGMENTS:
        raise UsageError(
            f"--segments must be a whole number in 1..{MAX_SEGMENTS}, not {segments!r}"
        )
    if not isinstance(seed, int) or seed < 0:
        raise UsageError(f"--seed must be a whole number >= 0, got {seed!r}")
    finite = isinstance(seconds, (int, float)) and math.isfinite(seconds)
    if not (finite and 0 < seconds <= MAX_SECONDS):
        raise UsageError(f"--seconds must be a number in (0, {MAX_SECONDS:g}], got {seconds!r}")
    if not isinstance(workers, int) or workers < 1:
        raise UsageError(f"--workers must be a whole number >= 1, got {workers!r}")


def generate_synthetic(
    ws: Workspace, *, segments: int, seed: int, seconds: float = 60.0, workers: int = 1
) -> SyntheticResult:
    """The synthetic raw tree for these parameters: reused if published, else rendered."""
    _validate(segments, seed, seconds, workers)
    params = {"source": "synthetic", "segments": segments, "seed": seed, "seconds": float(seconds)}
    raw_id = artifact_id("raw", {}, params, SCHEMA_VERSION)
    root = ws.path("raw", raw_id)
    if ws.exists("raw", raw_id):
        log.info("cache hit: synthetic raw %s at %s", raw_id, root)
        return SyntheticResult(raw_id, root, segments, cache_hit=True)
    plan = plan_segments(segments, seed, float(seconds))
    with ws.publishing(
        "raw", raw_id, inputs={}, parameters=params, schema_version=SCHEMA_VERSION
    ) as (staging, manifest):
        todo = [(i, p) for i, p in enumerate(plan) if not (staging / p.relpath).is_dir()]
        if len(todo) < len(plan):
            log.info(
                "resuming: %d of %d segments already rendered", len(plan) - len(todo), len(plan)
            )
        _render_all(staging, todo, total=len(plan), workers=workers)
        shutil.rmtree(staging / PARTIAL_DIR, ignore_errors=True)
        manifest.extra = {
            "source": "synthetic",
            "chunks": [CHUNK_DIR],
            "segments": [p.segment_id for p in plan],
            "routes": len({p.route_id for p in plan}),
        }
    log.info("synthetic raw %s: %d segments at %s", raw_id, segments, root)
    return SyntheticResult(raw_id, root, segments, cache_hit=False)


def _render_all(
    staging: Path, todo: list[tuple[int, PlannedSegment]], *, total: int, workers: int
) -> None:
    """Render the missing segments, in this process or a pool, with a progress bar."""
    started, frames = time.monotonic(), 0
    with progress_bar("synthetic segments", total) as bar:
        bar.update(0, completed=total - len(todo))

        def done(count: int) -> None:
            nonlocal frames
            frames += count
            rate = frames / max(time.monotonic() - started, 1e-9)
            bar.update(0, advance=1, rate=f"{rate:.0f} frames/s")

        if workers == 1 or len(todo) <= 1:
            for index, planned in todo:
                done(_render_planned(staging, index, planned))
            return
        jobs = [(staging, i, p) for i, p in todo]
        try:
            run_in_pool(_render_planned, jobs, workers=min(workers, len(todo)), on_result=done)
        except BrokenProcessPool:
            raise PipelineError(
                "a synthetic render worker died (out of memory?); rerun to resume, "
                "or use fewer --workers"
            ) from None
