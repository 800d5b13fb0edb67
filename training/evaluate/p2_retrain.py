"""P2 as the paper runs it (`--p2 retrain`): retrain on each synonym-perturbed concept set.

A DCG run gets a fresh DCG per perturbed set (same data, config and seed). A DRIVE run gets a
fresh DCG on the perturbed set and then a DRIVE fine-tuned from it with the run's own DRIVE
settings; that fresh DCG is its teacher for the teacher overlap. Each perturbed set is one
distributor job (training/evaluate/tasks.retrain_set), so a pool or a Ray cluster trains them
side by side. Every run is content-addressed, so a second evaluation (or a DCG and a DRIVE run
that share the DCG config) reuses them.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, replace

from pipeline.core.distribute import Distributor
from pipeline.core.errors import NotFoundError, UsageError
from pipeline.core.workspace import Workspace
from training.dcg.config import config_from_dict
from training.dcg.train import load_trained
from training.drive.config import drive_config_from_dict
from training.evaluate import tasks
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


def _recipe(run_id: str, saved: dict, teacher_config: dict | None, device: str) -> tuple:
    """The (DCG config, DRIVE config or None) that retrain the run; refuses what cannot be."""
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
    return on_device(config_from_dict(teacher_config or saved["config"]), device), drive


def retrain(
    ws: Workspace,
    *,
    run_id: str,
    saved: dict,
    teacher_config: dict | None,
    inputs,
    sets: dict[float, str],
    device: str,
    engine: Distributor,
) -> dict[float, Retrained]:
    """Per rate, the run's recipe retrained on that rate's concept set, one engine job a set.

    teacher_config: a DRIVE run's DCG parent config (None when the parent run is gone).
    """
    config, drive = _recipe(run_id, saved, teacher_config, device)
    rates = {set_id: rate for rate, set_id in sets.items()}
    found: dict[float, Retrained] = {}

    def trained(ids: tuple[str, str, str | None]) -> None:
        set_id, dcg_id, drive_id = ids
        rate = rates[set_id]
        log.info("P2 retrain at rate %g: DCG run %s on set %s", rate, dcg_id, set_id)
        fresh = load_trained(ws, dcg_id, device=device).model
        if drive_id is None:
            found[rate] = Retrained(fresh, None)
            return
        log.info("P2 retrain at rate %g: DRIVE run %s from it", rate, drive_id)
        found[rate] = Retrained(load_trained(ws, drive_id, device=device).model, fresh)

    data = (ws.root, inputs.dataset, inputs.embeddings)
    jobs = [(*data, set_id, config, drive) for set_id in sets.values()]
    engine.map(tasks.retrain_set, jobs, on_result=trained)
    return found
