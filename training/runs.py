"""Run artefacts (kind "run"): ids, the folder layout, config.json, finding a run to resume.

    runs/<id>/config.json          stage, run id, input ids, config, model spec, CLIP facts
    runs/<id>/checkpoints/best.pt  the model with the lowest validation loss
    runs/<id>/checkpoints/last.pt  the state after the last finished epoch (with optimiser)
    runs/<id>/metrics.parquet      one row per finished epoch
    runs/<id>/manifest.json        the workspace manifest; `extra` holds the run summary

While training, the folder is the run's staging folder (runs/.staging/<id>/); it is published
under its id when the last epoch finishes.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from pipeline.core.errors import InputDataError, NotFoundError, UsageError
from pipeline.core.workspace import STAGING, Workspace, artifact_id, write_json_atomic

KIND = "run"
SCHEMA_VERSION = 2  # 2: per-head `bias` columns became mean_error and abs_mean_error
CONFIG_FILE = "config.json"
METRICS_FILE = "metrics.parquet"
CHECKPOINT_DIR = "checkpoints"
BEST_CHECKPOINT = f"{CHECKPOINT_DIR}/best.pt"
LAST_CHECKPOINT = f"{CHECKPOINT_DIR}/last.pt"


def run_id(stage: str, inputs: dict[str, str], params: dict) -> str:
    """The content id of a run: its stage, input ids, hyperparameters and seed."""
    return artifact_id(KIND, inputs, {"stage": stage, **params}, SCHEMA_VERSION)


def write_config(run_dir: Path, config: dict) -> None:
    """Write a run's config.json atomically."""
    run_dir.mkdir(parents=True, exist_ok=True)
    write_json_atomic(run_dir / CONFIG_FILE, config)


def read_config(run_dir: Path) -> dict:
    """A run's config.json, or an InputDataError naming the damaged file."""
    path = run_dir / CONFIG_FILE
    if not path.is_file():
        raise NotFoundError(f"{run_dir} has no {CONFIG_FILE}; it is not a training run")
    try:
        return json.loads(path.read_text())
    except ValueError:
        raise InputDataError(f"{path} is not valid JSON") from None


@dataclass(frozen=True)
class RunRef:
    """A run found by id, prefix, name or 'latest': published (finished) or still staging."""

    id: str
    path: Path
    finished: bool


def find_run(ws: Workspace, ref: str) -> RunRef:
    """A published run, else an unfinished one in staging (by id or unique id prefix)."""
    try:
        artefact = ws.resolve(KIND, ref)
        return RunRef(artefact, ws.path(KIND, artefact), True)
    except NotFoundError:
        pass
    staging = ws.kind_dir(KIND) / STAGING
    found = sorted(p.name for p in staging.glob(f"{ref}*") if (p / CONFIG_FILE).is_file())
    if len(found) > 1:
        raise UsageError(f"run prefix {ref!r} is ambiguous: {', '.join(found)}")
    if not found:
        raise NotFoundError(f"no run {ref!r}, finished or unfinished, in workspace {ws.root}")
    return RunRef(found[0], staging / found[0], False)
