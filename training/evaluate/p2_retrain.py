"""P2 as the paper runs it (`--p2 retrain`): retrain on each synonym-perturbed concept set.

A DCG run gets a fresh DCG per perturbed set (same data, config and seed). A DRIVE run gets a
fresh DCG on the perturbed set and then a DRIVE fine-tuned from it with the run's own DRIVE
settings; that fresh DCG is its teacher for the teacher overlap. Every run is content-addressed,
so a second evaluation (or a DCG and a DRIVE run that share the DCG config) reuses them.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace

from pipeline.core.errors import NotFoundError, UsageError
from pipeline.core.workspace import Workspace
from training.dcg.config import config_from_dict
from training.dcg.train import load_trained, train_dcg
from training.drive.config import drive_config_from_dict
from training.model import DCGModel

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class Retrained:
    """The model retrained on one perturbed set, and its teacher (DRIVE: the fresh DCG)."""

    model: DCGModel
    teacher: DCGModel | None


def on_device(config, device: str):
    """A DCG or DRIVE config whose optimiser settings name this device."""
    return replace(config, optim=replace(config.optim, device=device))


def retrain(
    ws: Workspace,
    *,
    run_id: str,
    saved: dict,
    teacher_config: dict | None,
    inputs,
    sets: dict[float, str],
    device: str,
) -> dict[float, Retrained]:
    """Per rate, the run's recipe retrained on that rate's concept set (see module docstring).

    teacher_config: a DRIVE run's DCG parent config (None when the parent run is gone).
    """
    stage = saved.get("stage")
    if stage not in ("dcg", "drive"):
        raise UsageError(f"--p2 retrain needs a DCG or DRIVE run; run {run_id} is a {stage} run")
    drive = None
    if stage == "drive":
        if teacher_config is None:
            raise NotFoundError(
                f"--p2 retrain for DRIVE run {run_id} retrains its DCG parent "
                f"{saved.get('teacher')}, which is gone; restore it or use --p2 swap"
            )
        drive = on_device(drive_config_from_dict(saved["drive"]), device)
    config = on_device(config_from_dict(teacher_config or saved["config"]), device)
    found = {}
    for rate, set_id in sets.items():
        dcg = train_dcg(
            ws, dataset=inputs.dataset, embeddings=inputs.embeddings, concepts=set_id, config=config
        )
        fresh = load_trained(ws, dcg.run_id, device=device).model
        log.info("P2 retrain at rate %g: DCG run %s on set %s", rate, dcg.run_id, set_id)
        if drive is None:
            found[rate] = Retrained(fresh, None)
            continue
        from training.drive.train import train_drive  # drive imports evaluation's neighbours

        student = train_drive(ws, from_run=dcg.run_id, config=drive)
        log.info("P2 retrain at rate %g: DRIVE run %s from it", rate, student.run_id)
        found[rate] = Retrained(load_trained(ws, student.run_id, device=device).model, fresh)
    return found
