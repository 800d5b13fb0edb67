"""`pipeline demo`: every stage end to end on synthetic data on a laptop CPU.

prepare (synthetic) -> clip train (the tiny CLIP, on a second synthetic dataset of many short
segments from many routes, so that every scene attribute varies) -> clip check (untrained and
trained, on that dataset's test routes) -> concepts perturb (5/10/15 %) -> embed (the trained
CLIP) -> DCG -> DRIVE and its ablation -> evaluate -> report -> a DuckDB query. Every stage is
content-addressed, so a second demo reuses what the first one made.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

from concept_sets.perturb import perturb_sets
from concept_sets.registry import resolve_set
from pipeline.clip.check import CheckResult, check_clip
from pipeline.clip.train import ClipTrainResult, train_clip
from pipeline.clip.train_config import TrainConfig
from pipeline.core.workspace import Workspace
from pipeline.embed.stage import embed
from pipeline.prepare.segment import PrepareConfig
from pipeline.prepare.sources import SourceSpec
from pipeline.prepare.stage import PrepareResult, prepare
from pipeline.results.query import format_result, run_query
from pipeline.results.report import Report, build_report
from training.dcg.config import preset_config
from training.drive.config import drive_config

log = logging.getLogger(__name__)

DEMO_NAME = "demo"
SCENES_NAME = "demo-scenes"
SCENE_SPLITS = (0.75, 0.05, 0.2)
STUDY_RATES = (0.05, 0.1, 0.15)
# Table 2: row A is the DCG itself; "control" is DRIVE's extra epochs without its losses.
ABLATION = {"control": (), "A+Ci+Si": ("ci", "si"), "A+Co+So": ("co", "so")}
DEMO_QUERY = (
    "select r.stage, r.losses, m.perturbation, m.level, m.task, m.metric, m.k, "
    "round(avg(m.value), 3) as value, sum(m.n) as n "
    "from metrics m join runs r using (run_id) "
    "where m.perturbation = 'p1' and m.metric in ('mae', 'overlap') "
    "group by all order by r.stage, r.losses, m.task, m.metric, m.level"
)


@dataclass(frozen=True)
class DemoConfig:
    """Size of the demo: enough data for the models to learn, small enough for a few minutes."""

    segments: int = 16
    seconds: float = 60.0
    seed: int = 0
    workers: int = 2
    clip: str = "tiny"
    scene_segments: int = 200
    scene_seconds: float = 4.0
    clip_epochs: int = TrainConfig.epochs


@dataclass
class DemoSummary:
    """What the demo made: every id, the report and the query it ran."""

    dataset: PrepareResult
    ids: dict[str, str] = field(default_factory=dict)
    report: Report | None = None
    query: str = DEMO_QUERY
    query_result: str = ""
    clip_untrained: bool = True
    clip_checks: list[CheckResult] = field(default_factory=list)


def run_demo(ws: Workspace, *, config: DemoConfig | None = None) -> DemoSummary:
    """Run every stage on a synthetic dataset and return what each made."""
    config = config or DemoConfig()
    source = SourceSpec(
        kind="synthetic",
        segments=config.segments,
        seed=config.seed,
        seconds=config.seconds,
        workers=config.workers,
    )
    steps = min(PrepareConfig.segment_steps, round(config.seconds * PrepareConfig.fps))
    dataset = prepare(
        ws,
        source=source,
        config=PrepareConfig(segment_steps=steps, min_steps=steps),
        workers=config.workers,
        name=DEMO_NAME,
    )
    summary = DemoSummary(dataset, ids={"dataset": dataset.dataset_id})
    trained = _scene_clip(ws, config, summary)
    base = resolve_set(ws, "base")
    perturbed = perturb_sets(ws, source=base, rates=STUDY_RATES, seed=config.seed)
    summary.ids["concepts"] = base
    summary.ids.update({f"concepts p2 {p.rate:g}": p.id for p in perturbed})
    embedded = embed(
        ws,
        dataset=dataset.dataset_id,
        clip=trained.spec,
        concepts=[base, *(p.id for p in perturbed)],
        name=DEMO_NAME,
    )
    summary.clip_untrained = embedded.clip_untrained
    summary.ids["embeddings"] = embedded.image_id
    from training.drive.train import train_drive  # torch loads only when the demo trains
    from training.evaluate.stage import evaluate
    from training.stages import train_all

    trained_runs = train_all(
        ws,
        dcg=preset_config("demo"),
        drive=drive_config("demo"),
        dataset=dataset.dataset_id,
        embeddings=embedded.image_id,
        concepts=base,
        name="demo-dcg",
        drive_name="demo-drive",
    )
    dcg, drive = trained_runs.dcg, trained_runs.drive
    summary.ids["dcg"] = dcg.run_id
    summary.ids["drive"] = drive.run_id
    runs = [dcg.run_id, drive.run_id]
    for row, losses in ABLATION.items():
        ablated = train_drive(ws, from_run=dcg.run_id, config=drive_config("demo", losses=losses))
        summary.ids[f"drive {row}"] = ablated.run_id
        runs.append(ablated.run_id)
    split = "test" if dataset.frames.get("test") else "validation"
    evaluate(ws, runs=runs, split=split)
    summary.report = build_report(ws, runs=runs, split=split)
    summary.query_result = format_result(run_query(ws, DEMO_QUERY), "table")
    return summary


def prepare_scenes(
    ws: Workspace,
    *,
    segments: int,
    seed: int,
    seconds: float,
    splits: tuple[float, float, float],
    workers: int,
    name: str | None = None,
) -> PrepareResult:
    """A synthetic dataset of short segments from many routes, frames without a lead kept.

    What CLIP training and `clip check` need: every scene attribute varies over many routes.
    """
    steps = max(1, round(seconds * PrepareConfig.fps))
    return prepare(
        ws,
        source=SourceSpec(
            kind="synthetic", segments=segments, seed=seed, seconds=seconds, workers=workers
        ),
        config=PrepareConfig(
            segment_steps=steps,
            min_steps=max(1, steps // 2),
            max_no_lead_share=1.0,
            split_fractions=splits,
        ),
        workers=workers,
        name=name,
    )


def _scene_clip(ws: Workspace, config: DemoConfig, summary: DemoSummary) -> ClipTrainResult:
    """Train the demo's CLIP on a varied scenes dataset and check it before and after training."""
    scenes = prepare_scenes(
        ws,
        segments=config.scene_segments,
        seed=config.seed + 1,
        seconds=config.scene_seconds,
        splits=SCENE_SPLITS,
        workers=config.workers,
        name=SCENES_NAME,
    )
    trained = train_clip(
        ws,
        dataset=scenes.dataset_id,
        init=config.clip,
        config=TrainConfig(epochs=config.clip_epochs, seed=config.seed),
        name=DEMO_NAME,
    )
    summary.ids["scenes dataset"] = scenes.dataset_id
    summary.ids["clip"] = trained.clip_id
    split = "test" if scenes.frames.get("test") else "train"
    summary.clip_checks = [
        check_clip(ws, clip=spec, dataset=scenes.dataset_id, split=split)
        for spec in (config.clip, trained.spec)
    ]
    return trained
