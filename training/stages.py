"""`pipeline train` as one library call: DCG, DRIVE from a finished DCG run, or both in a row.

`train_all` is the one place that chains the stages (DCG, then DRIVE from that run); the
command's default stage and the demo both call it. `train` adds what the command takes: the
preset, a settings file (training/settings.py) and the options given, in rising precedence.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from pipeline.core.errors import UsageError
from pipeline.core.workspace import Workspace
from training import runs
from training.dcg.config import DCGConfig
from training.dcg.train import RunResult, read_saved, train_dcg
from training.drive.config import DriveConfig
from training.drive.train import DriveResult, train_drive
from training.inputs import resolve_inputs, text_embeddings
from training.settings import RUN_DEFAULTS, STAGES, Settings, read_settings, stage_configs

DRIVE_SUFFIX = "-drive"


@dataclass
class TrainOutcome:
    """The runs one `pipeline train` made or found (None for a stage it did not run)."""

    dcg: RunResult | None = None
    drive: DriveResult | None = None


def train_all(
    ws: Workspace,
    *,
    dcg: DCGConfig,
    drive: DriveConfig,
    dataset: str | None = None,
    embeddings: str | None = None,
    concepts: str = RUN_DEFAULTS["concepts"],
    resume: str | None = None,
    name: str | None = None,
    drive_name: str | None = None,
) -> TrainOutcome:
    """Train DCG, then DRIVE from that run; names default to NAME and NAME-drive.

    DRIVE's settings, and its k against the concept set, are checked before DCG trains.
    """
    drive.validate(_planned_concepts(ws, dataset, embeddings, concepts, resume))
    first = train_dcg(
        ws,
        dataset=dataset,
        embeddings=embeddings,
        concepts=concepts,
        config=dcg,
        resume=resume,
        name=name,
    )
    if drive_name is None and name:
        drive_name = f"{name}{DRIVE_SUFFIX}"
    second = train_drive(ws, from_run=first.run_id, config=drive, name=drive_name)
    return TrainOutcome(first, second)


def _planned_concepts(
    ws: Workspace, dataset: str | None, embeddings: str | None, concepts: str, resume: str | None
) -> int:
    """How many concepts the DCG run will score, from its inputs' text cache (no training)."""
    if resume is not None:
        text_id = read_saved(runs.find_run(ws, resume).path).inputs.text_embeddings
    else:
        inputs = resolve_inputs(ws, dataset=dataset, embeddings=embeddings, concepts=concepts)
        text_id = inputs.text_embeddings
    return text_embeddings(ws, text_id).shape[0]


def train(
    ws: Workspace,
    *,
    stage: str | None = None,
    preset: str | None = None,
    config_file: Path | None = None,
    settings: dict[str, Any] | None = None,
    dataset: str | None = None,
    embeddings: str | None = None,
    concepts: str | None = None,
    from_run: str | None = None,
    resume: str | None = None,
    name: str | None = None,
) -> TrainOutcome:
    """Run the chosen stage(s); None means "not given": the settings file's value, else default.

    settings: DCG and DRIVE settings by field name (an optimiser one applies to both stages),
    overriding the file's, which override the preset's.
    """
    file = read_settings(config_file) if config_file is not None else Settings()
    given = {
        "stage": stage,
        "preset": preset,
        "dataset": dataset,
        "embeddings": embeddings,
        "concepts": concepts,
        "from_run": from_run,
    }
    run = {k: v if v is not None else file.run.get(k, RUN_DEFAULTS[k]) for k, v in given.items()}
    if run["stage"] not in STAGES:
        raise UsageError(f"--stage must be one of {', '.join(STAGES)}, not {run['stage']!r}")
    if resume and run["stage"] == "drive":
        raise UsageError(
            "--resume continues a DCG run; an interrupted DRIVE run resumes when you rerun the "
            "same train --stage drive command"
        )
    dcg, drive = stage_configs(run["preset"], file, settings or {})
    if run["stage"] == "drive":
        return TrainOutcome(
            drive=train_drive(ws, from_run=run["from_run"], config=drive, name=name)
        )
    inputs = {k: run[k] for k in ("dataset", "embeddings", "concepts")}
    if run["stage"] == "dcg":
        return TrainOutcome(train_dcg(ws, **inputs, config=dcg, resume=resume, name=name))
    return train_all(ws, dcg=dcg, drive=drive, **inputs, resume=resume, name=name)
